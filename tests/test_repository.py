"""The repository as a user gets it: no folder of the machine it was built on, no word of how it was
built, and every file that the README and docs link to is there."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest

from tests.support import REPO

#: Folders of a build machine at the top of its file system (work, root, home, tmp, ...), as they would
#: begin a path.
HOST_PATH = re.compile(r"(?<![\w.~$-])/(?:work|root|home|tmp|Users|mnt|scratch)/[\w.$-]")
#: Words of the development process: numbered sessions, rounds, attempts or periods, and the
#: machinery that kept training state in the tree.
PROCESS_WORDS = re.compile(r"(?<![a-z])(?:sessions?|rounds?|attempts?|periods?)[ _-]?\d+"
                           r"|--att[e]mpt\b|\b(?:un)?p[a]rk(?:ed|ing|s)?\b|recipes/default/c[a]rry|c[a]rry\.json",
                           re.IGNORECASE)
#: What a file name may not be made of (a benchmark output named after when it ran, say).
PROCESS_NAME = re.compile(r"session|round|attempt|period|c[a]rry|p[a]rk", re.IGNORECASE)
#: A markdown link or image: ``[text](target)``.
LINK = re.compile(r"\]\(([^)\s]+)\)")


def tracked_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
    return [Path(p) for p in out.decode().split("\0") if p]


def tracked_text() -> dict[Path, str]:
    """{path relative to the repository: text} of every tracked file that is text (UTF-8, no NUL)."""
    texts = {}
    for rel in tracked_files():
        path = REPO / rel
        if not path.is_file():  # deleted in the working tree, not yet in the index
            continue
        data = path.read_bytes()
        if b"\0" in data:
            continue
        try:
            texts[rel] = data.decode("utf-8")
        except UnicodeDecodeError:
            continue
    return texts


def hits(pattern: re.Pattern, texts: dict[Path, str]) -> list[str]:
    return [f"{rel}:{text.count(chr(10), 0, m.start()) + 1}: {m.group(0)!r}"
            for rel, text in texts.items() for m in pattern.finditer(text)]


def top(folder: str, rest: str) -> str:
    """``/FOLDER/REST``, built at run time so that this file holds no such path itself."""
    return "/" + folder + "/" + rest


def numbered(word: str, n: int, sep: str = " ") -> str:
    """``WORD N``, built at run time so that this file holds no such words itself."""
    return f"{word}{sep}{n}"


def test_the_patterns_catch_what_they_are_for():
    for text in (top("work", "main/var/x"), "--run-dir " + top("root", "runs/a"), "lsp:" + top("tmp", "data"),
                 "'" + top("home", "me/x'")):
        assert HOST_PATH.search(text), text
    for text in ("models/default/x", "http://127.0.0.1:8000/estimate", "$RECIPE_ROOT/train", "a/work/b",
                 "~/work/x", "/srv/recipe", "var/tmp/x"):
        assert not HOST_PATH.search(text), text
    for text in (numbered("session", 39), numbered("round", 46), numbered("_session", 52, ""),
                 numbered("attempt", 5), numbered("Rounds", 20), "extend --" + "attempt" + " 2", "p" + "ark the run",
                 "unp" + "arked", "recipes/default/" + "carry/x", numbered("period", 3)):
        assert PROCESS_WORDS.search(text), text
    for text in ("one onnxruntime session", "round(x, 2)", "round-robin", "attempts_left", "a round trip",
                 "carry on", "the park_factor"):
        assert not PROCESS_WORDS.search(text), text


def test_no_tracked_file_names_a_folder_of_the_build_machine():
    assert hits(HOST_PATH, tracked_text()) == []


def test_no_tracked_file_or_file_name_speaks_of_the_development_process():
    assert hits(PROCESS_WORDS, tracked_text()) == []
    assert [str(p) for p in tracked_files() if PROCESS_NAME.search(p.as_posix())] == []


def strings(value: object) -> list[str]:
    """Every string in a JSON value."""
    if isinstance(value, dict):
        return [s for k, v in value.items() for s in (k, *strings(v))]
    if isinstance(value, list):
        return [s for v in value for s in strings(v)]
    return [value] if isinstance(value, str) else []


def test_the_default_models_card_holds_no_absolute_path_and_commands_that_run_from_the_repository():
    card = json.loads((REPO / "models" / "default" / "model.json").read_text())
    absolute = re.compile(r"(?:^|[\s'\"=:])/[\w.-]")
    assert [s for s in strings(card) if absolute.search(s)] == []
    training = card["training"]
    for command in [training["command"], *training["resume_commands"]]:
        assert command.startswith("python -m services.train fit ")
    assert all(line.startswith(("python -m recipes.default.recipe ", "python -m scripts.", "python -m services.train ",
                                "python -m services.train."))
               for line in training["reproduce"])
    assert not PROCESS_WORDS.search(json.dumps(card))


def linked_files() -> list[tuple[Path, str]]:
    """(markdown file, link target) for every relative link of the tracked markdown files."""
    links = []
    for rel, text in tracked_text().items():
        if rel.suffix != ".md":
            continue
        for target in LINK.findall(text):
            if not re.match(r"^(?:[a-z]+:|#)", target):
                links.append((rel, target.split("#")[0]))
    return links


def test_the_readme_and_docs_link_only_to_files_that_exist():
    links = linked_files()
    assert any(rel == Path("README.md") for rel, _ in links) and any(rel.parts[0] == "docs" for rel, _ in links)
    missing = [f"{rel}: {target}" for rel, target in links if not (REPO / rel.parent / target).exists()]
    assert missing == []


@pytest.mark.parametrize("name,limit", [("README.md", 15_000)])
def test_the_readme_stays_short(name, limit):
    assert len((REPO / name).read_bytes()) <= limit


def test_the_tracked_tree_stays_under_60_mb():
    assert sum((REPO / p).stat().st_size for p in tracked_files() if (REPO / p).is_file()) <= 60 * 10**6
