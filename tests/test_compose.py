"""Static checks of docker-compose.yml and the Dockerfiles (no Docker engine runs here).

Every service's command names a module that exists, every build context and
Dockerfile exists and copies paths that exist and that .dockerignore lets into
the build context, env variables are fields of the service's Settings, ports
agree with the commands, and healthchecks are there.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import re
from pathlib import Path

import pytest
import yaml

from tests.support import REPO

COMPOSE = REPO / "docker-compose.yml"
SETTINGS = {"SYNTH_": "services.synth.config", "INFER_": "services.infer.config", "TRAIN_": "services.train.config"}
HEALTHCHECKED = ("redis", "synth-api", "infer")
#: Paths that must never reach a build context (``.dockerignore``): history, the venv, training output,
#: the torch weights, none of which any image needs.
KEPT_OUT = (".git/HEAD", ".venv/bin/python", "var/recipes/x", "models/default/weights.pt",
            "shared/__pycache__/camera.cpython-311.pyc")


def load_compose(path: Path = COMPOSE) -> dict:
    return yaml.safe_load(path.read_text())


def check_compose(compose: dict, repo: Path = REPO) -> list[str]:
    """All problems found in a parsed compose file; empty when it is sound."""
    problems: list[str] = []
    services = compose.get("services", {})
    for name in ("redis", "synth-api", "synth-worker", "train", "infer"):
        if name not in services:
            problems.append(f"service {name} missing")
    for name, svc in services.items():
        build = svc.get("build")
        dockerfile = None
        if build:
            context = repo / build.get("context", ".")
            dockerfile = context / build.get("dockerfile", "Dockerfile")
            if not context.is_dir():
                problems.append(f"{name}: build context {context} missing")
            if not dockerfile.is_file():
                problems.append(f"{name}: Dockerfile {dockerfile} missing")
            else:
                problems += [f"{name}: {p}" for p in check_dockerfile(dockerfile, context)]
        command = svc.get("command") or []
        if dockerfile is not None and dockerfile.is_file() and not command:
            command = entrypoint_of(dockerfile)
        problems += [f"{name}: {p}" for p in check_command(command)]
        for port in svc.get("ports", []):
            container = str(port).split(":")[-1]
            if "--port" in command and command[command.index("--port") + 1] != container:
                problems.append(f"{name}: port {port} does not match --port in its command")
        for key in env_of(svc, compose):
            prefix = key.split("_", 1)[0] + "_"
            if prefix in SETTINGS:
                fields = settings_fields(SETTINGS[prefix])
                if key[len(prefix):].lower() not in fields:
                    problems.append(f"{name}: env {key} is not a field of {SETTINGS[prefix]}.Settings")
        if name in HEALTHCHECKED and "healthcheck" not in svc:
            problems.append(f"{name}: no healthcheck")
        for dep, cond in (svc.get("depends_on") or {}).items():
            if dep not in services:
                problems.append(f"{name}: depends on unknown service {dep}")
            elif cond.get("condition") == "service_healthy" and "healthcheck" not in services[dep]:
                problems.append(f"{name}: waits for {dep} to be healthy, but {dep} has no healthcheck")
    for vol in (v.split(":")[0] for s in services.values() for v in s.get("volumes", [])):
        if not vol.startswith((".", "/")) and vol not in (compose.get("volumes") or {}):
            problems.append(f"named volume {vol} not declared")
    return problems


def env_of(svc: dict, compose: dict) -> list[str]:
    env = svc.get("environment") or {}
    return list(env) if isinstance(env, dict) else [e.split("=", 1)[0] for e in env]


def settings_fields(module: str) -> set[str]:
    return set(importlib.import_module(module).Settings.model_fields)


def check_command(command: list[str]) -> list[str]:
    """The module a command starts must exist (and a uvicorn app attribute too)."""
    if not command:
        return []
    if command[0] == "uvicorn":
        module, _, attr = command[1].partition(":")
        if importlib.util.find_spec(module) is None:
            return [f"uvicorn module {module} not found"]
        if not hasattr(importlib.import_module(module), attr):
            return [f"{module} has no attribute {attr}"]
    elif command[:2] == ["python", "-m"] and importlib.util.find_spec(command[2]) is None:
        return [f"module {command[2]} not found"]
    return []


def entrypoint_of(dockerfile: Path) -> list[str]:
    m = re.search(r"^ENTRYPOINT\s+(\[.*\])", dockerfile.read_text(), re.M)
    return yaml.safe_load(m.group(1)) if m else []


def check_dockerfile(dockerfile: Path, context: Path) -> list[str]:
    """Every COPY source exists, and every file under it is let into the build context by .dockerignore."""
    rules = dockerignore_rules(context / ".dockerignore")
    problems = []
    for line in dockerfile.read_text().splitlines():
        if line.startswith("COPY "):
            for src in line.split()[1:-1]:
                path = context / src
                if not path.exists():
                    problems.append(f"{dockerfile.name} copies missing {src}")
                    continue
                files = [path] if path.is_file() else [
                    f for f in path.rglob("*") if f.is_file() and "__pycache__" not in f.parts]
                problems += [f"{dockerfile.name} copies {f.relative_to(context)}, which .dockerignore leaves out"
                             for f in files if ignored(f.relative_to(context).as_posix(), rules)]
    return problems


def dockerignore_rules(path: Path) -> list[tuple[bool, re.Pattern]]:
    """The rules of a .dockerignore in order, each (exception, regex of its path pattern); none when absent.

    Docker's syntax: ``#`` comments, ``!`` exceptions, patterns cleaned and taken from the context's root,
    ``*`` and ``?`` within one path segment, ``**`` over any number of segments (zero too).
    """
    if not path.is_file():
        return []
    rules = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        exception = line.startswith("!")
        pattern = os.path.normpath(line.removeprefix("!").strip()).lstrip("/")
        regex = re.escape(pattern).replace(r"\*\*/", "(.*/)?").replace(r"\*\*", ".*")
        regex = regex.replace(r"\*", "[^/]*").replace(r"\?", "[^/]")
        rules.append((exception, re.compile(regex + "$")))
    return rules


def ignored(rel: str, rules: list[tuple[bool, re.Pattern]]) -> bool:
    """Whether Docker leaves the context path ``rel`` (posix, relative) out: the last rule that matches it
    or one of its parent folders decides."""
    parts = rel.split("/")
    paths = ["/".join(parts[:i]) for i in range(1, len(parts) + 1)]
    left_out = False
    for exception, regex in rules:
        if any(regex.match(p) for p in paths):
            left_out = not exception
    return left_out


def requirements_of(path: Path) -> set[str]:
    """Package names in a requirements file, following -r includes."""
    names = set()
    for line in path.read_text().splitlines():
        line = line.split("#")[0].strip()
        if line.startswith("-r"):
            names |= requirements_of(path.parent / line[2:].strip())
        elif line:
            names.add(re.split(r"[<>=\[ ;]", line)[0].lower())
    return names


def test_compose_is_sound():
    assert check_compose(load_compose()) == []


def test_infer_image_has_no_torch():
    text = (REPO / "services/infer/Dockerfile").read_text()
    assert "requirements/infer.txt" in text and "train.txt" not in text
    assert not {"torch", "scikit-learn"} & requirements_of(REPO / "requirements/infer.txt")


def test_synth_worker_scales():
    assert load_compose()["services"]["synth-worker"]["deploy"]["replicas"] >= 2


def test_dockerignore_keeps_out_what_no_image_needs():
    rules = dockerignore_rules(REPO / ".dockerignore")
    assert [p for p in KEPT_OUT if not ignored(p, rules)] == []


@pytest.mark.parametrize(("rules", "path", "left_out"), [
    (["*", "!shared/"], "shared/camera.py", False),  # an exception lets a folder's files back in
    (["*", "!shared/"], "README.md", True),
    (["*", "!shared/"], ".git/HEAD", True),  # hidden paths match * too
    (["*", "!models/default/model.onnx"], "models/default/weights.pt", True),
    (["*", "!models/default/model.onnx"], "models/default/model.onnx", False),
    (["**/__pycache__"], "__pycache__/a.pyc", True),  # ** spans zero folders
    (["**/__pycache__"], "shared/x/__pycache__/a.pyc", True),
    (["/var"], "var/logs/a.log", True),  # a leading / is the context's root
    (["s?ared"], "shared/a.py", True),
    (["s*"], "x/shared", False),  # * stays within one segment, from the root
    (["!shared", "*"], "shared/a.py", True),  # the last matching rule decides
    (["# a comment", "*.md"], "README.md", True),
])
def test_dockerignore_matching_known_answers(tmp_path, rules, path, left_out):
    (tmp_path / ".dockerignore").write_text("\n".join(rules) + "\n")
    assert ignored(path, dockerignore_rules(tmp_path / ".dockerignore")) is left_out


@pytest.mark.parametrize(("ignore", "problems"), [
    ("*\n!shared/\n", []),
    ("*\n", ["Dockerfile copies shared/a.py, which .dockerignore leaves out"]),
    ("*\n!shared/\nshared/*.py\n", ["Dockerfile copies shared/a.py, which .dockerignore leaves out"]),
    ("", []),  # no .dockerignore: the whole context goes
])
def test_dockerfile_copy_left_out_is_caught(tmp_path, ignore, problems):
    (tmp_path / "shared").mkdir()
    (tmp_path / "shared" / "a.py").write_text("")
    (tmp_path / "Dockerfile").write_text("FROM python:3.11-slim\nCOPY shared/ shared/\n")
    if ignore:
        (tmp_path / ".dockerignore").write_text(ignore)
    assert check_dockerfile(tmp_path / "Dockerfile", tmp_path) == problems


@pytest.mark.parametrize("breakage", ["command", "build", "env"])
def test_broken_compose_is_caught(breakage):
    compose = load_compose()
    svc = compose["services"]["synth-worker"]
    if breakage == "command":
        svc["command"] = ["python", "-m", "services.synth.no_such_worker"]
    elif breakage == "build":
        svc["build"]["dockerfile"] = "services/synth/Dockerfile.missing"
    else:
        svc["environment"] = {"SYNTH_NO_SUCH_SETTING": "1"}
    assert check_compose(compose) != []
