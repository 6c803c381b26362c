"""Static checks of the containers: a non-root USER and a HEALTHCHECK in every Dockerfile, a healthcheck
and a restart policy for every compose service, and hashed lock files that the images and ``make setup``
install from. ``docker compose config`` runs too where the compose plugin is installed."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from tests.support import REPO
from tests.test_compose import load_compose, requirements_of

DOCKERFILES = sorted(REPO.glob("services/*/Dockerfile"))
#: image -> the lock it installs from; the train image installs torch from its own index, unlocked.
LOCKED_IMAGES = {"synth": "requirements/lock/synth.txt", "infer": "requirements/lock/infer.txt"}
LOCKS = {"synth": "synth.txt", "infer": "infer.txt", "services": "services.txt"}
LONG_RUNNING_RESTARTS = {"always", "unless-stopped", "on-failure"}


def instructions(dockerfile) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined."""
    text = re.sub(r"\\\n\s*", " ", dockerfile.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.parent.name)
def test_every_image_runs_as_a_non_root_user_with_a_healthcheck(dockerfile):
    steps = instructions(dockerfile)
    users = [arg for word, arg in steps if word == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0"), users
    # USER comes after the last RUN that installs, and before the command.
    assert [w for w, _ in steps].index("USER") > max(i for i, (w, _) in enumerate(steps) if w == "RUN")
    assert any(word == "HEALTHCHECK" and arg.upper() != "NONE" for word, arg in steps)


@pytest.mark.parametrize("image,lock", sorted(LOCKED_IMAGES.items()))
def test_images_install_from_the_hashed_lock(image, lock):
    runs = " ".join(arg for word, arg in instructions(REPO / "services" / image / "Dockerfile") if word == "RUN")
    assert f"--require-hashes -r {lock}" in runs
    assert not re.search(r"-r requirements/(?!lock/)", runs)  # never the bare ranges


def test_make_setup_installs_from_the_hashed_lock():
    assert "--require-hashes -r requirements/lock/services.txt" in (REPO / "Makefile").read_text()


@pytest.mark.parametrize("name,source", sorted(LOCKS.items()))
def test_lock_pins_every_package_with_hashes(name, source):
    text = (REPO / "requirements" / "lock" / f"{name}.txt").read_text()
    entries = re.findall(r"^([A-Za-z0-9_.\-]+)==(\S+)(?: ; [^\\\n]+)?((?:\s*\\\n\s+--hash=sha256:[0-9a-f]{64})+)",
                         text, re.M)  # an environment marker (``; sys_platform != "win32"``) may follow the pin
    pinned = {n.lower().replace("_", "-") for n, _, _ in entries}
    lines = [line for line in text.splitlines() if line and not line.startswith((" ", "#"))]
    assert len(lines) == len(entries), "every requirement is name==version with --hash lines"
    wanted = {n.replace("_", "-") for n in requirements_of(REPO / "requirements" / source)}
    assert wanted <= pinned, wanted - pinned
    assert not re.search(r"--(extra-)?index-url|--find-links|file://", text)


def test_every_compose_service_has_a_healthcheck_and_a_restart_policy():
    services = load_compose()["services"]
    for name, svc in services.items():
        assert "restart" in svc, f"{name}: no restart policy"
        if "profiles" in svc:  # a one-shot job (docker compose run): its image has the HEALTHCHECK
            assert svc["restart"] == "no", name
            continue
        assert svc["restart"] in LONG_RUNNING_RESTARTS, name
        test = svc.get("healthcheck", {}).get("test")
        assert test and test[0] in ("CMD", "CMD-SHELL"), f"{name}: no healthcheck"
    worker = services["synth-worker"]
    assert worker["healthcheck"]["test"][1:] == ["python", "-m", "services.synth.worker", "--check-alive"]
    assert worker["environment"]["SYNTH_ALIVE_FILE"]


@pytest.mark.skipif(shutil.which("docker") is None or subprocess.run(
    ["docker", "compose", "version"], capture_output=True).returncode != 0, reason="no docker compose plugin here")
def test_docker_compose_config_is_valid():
    r = subprocess.run(["docker", "compose", "-f", str(REPO / "docker-compose.yml"), "config", "--quiet"],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
