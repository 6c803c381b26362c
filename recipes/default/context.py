"""What every step of the recipe works with: the config, the working root, the data and the model folder.

The working state of the recipe (shards, runs, evaluations) lives under ROOT, a folder the user names
(``--root``, default ``$RECIPE_ROOT``, else ``var/recipes/default`` in the repository, which git
ignores); a step run again over the same ROOT resumes from what is there. Nothing of it enters the
repository: only ``export`` (and ``extend`` or ``reexport`` when they ship) write ``models/default/``.
"""

from __future__ import annotations

import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

#: The repository (the recipe's commands run from here; the config's relative paths are relative to it).
REPO = Path(__file__).resolve().parents[2]
CONFIG = Path(__file__).resolve().parent / "config.json"
#: The shipped model's folder, relative to the repository (``repo_commit`` leaves it out).
MODEL_PATH = Path("models") / "default"
#: The default working root, relative to the repository (gitignored).
DEFAULT_ROOT = Path("var") / "recipes" / "default"
#: The environment variable that names the working root in the model card's commands (``services.train.card``).
ROOT_VARIABLE = "RECIPE_ROOT"


@dataclass(frozen=True)
class Recipe:
    """One run of the recipe: its config (``config.json``, as a dict), its working ``root``, the ``data``
    folder its sources are relative to, and the model folder it ships to (``models/default``)."""

    cfg: dict
    root: Path
    data: Path
    model_dir: Path

    def sources(self, specs: list[str]) -> list[tuple[str, Path]]:
        """Config sources ``FORMAT:REL`` -> [(format, DATA/REL)]."""
        return [(fmt, self.data / rel) for fmt, _, rel in (s.partition(":") for s in specs)]

    def repo_path(self, rel: str) -> Path:
        """A path of the config relative to the repository, made absolute."""
        return REPO / rel

    @property
    def held_out_ids(self) -> Path:
        """The held-out photos' ids (config ``synthesis.exclude_ids``): out of every training set, the
        photos ``eval`` measures on."""
        return self.repo_path(self.cfg["synthesis"]["exclude_ids"])

    @property
    def held_out_lsp(self) -> Path:
        """The LSP-format folder of the held-out photos (config ``eval_lsp``, relative to DATA)."""
        return self.data / self.cfg["eval_lsp"]


def load_recipe(root: Path | None = None, data: Path | None = None, model_dir: Path | None = None,
                cfg: dict | None = None) -> Recipe:
    """The recipe over ``root`` (default ``$RECIPE_ROOT``, else DEFAULT_ROOT under the repository) and
    ``data`` (default ``$MOCAP_DATA``, else config ``data`` relative to the repository), shipping to
    ``model_dir`` (default models/default), with config ``cfg`` (default config.json)."""
    cfg = cfg if cfg is not None else json.loads(CONFIG.read_text())
    root = root or Path(os.environ.get(ROOT_VARIABLE) or REPO / DEFAULT_ROOT)
    data = data or Path(os.environ.get("MOCAP_DATA") or REPO / cfg["data"])
    return Recipe(cfg, Path(root).resolve(), Path(data).resolve(), Path(model_dir or REPO / MODEL_PATH).resolve())


def name_root_in_cards(root: Path) -> None:
    """Have the cards exported from now on write paths under ``root`` as ``$RECIPE_ROOT/...`` when it lies
    outside the repository (paths inside it are written relative to it in any case)."""
    if not root.resolve().is_relative_to(REPO):
        os.environ[ROOT_VARIABLE] = str(root.resolve())


def repo_commit(repo: Path = REPO) -> str:
    """The checked-out commit of ``repo`` (short), with ``+changes`` when tracked files differ from it:
    what a step ran.

    models/default is left out of the comparison: it is ``extend``'s input, named in the card by its
    version, and steps run back to back replace it before it is committed.
    """
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True, check=True).stdout.strip()

    try:
        sha = git("rev-parse", "--short=12", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", ".", f":!{MODEL_PATH}")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha + ("+changes" if dirty else "")
