"""How big the commits since BASE are as diffs: the figure a submission's size limit is judged on.

    python -m scripts.submission_size BASE [--limit-mib 256] [--repo DIR]

A submission's diffs are added up as text, commit by commit: a changed file counts its old and its
new content, an added file its new one, a removed file its old one, and a file added in one commit and
removed in a later one counts twice. So every replacement of models/default costs twice its size
(about 60 MB), and a parked extend round about 45 MB going in and 45 MB again coming out. Session 19's
submission (four shipped rounds, one carry removed) was refused for going over 256 MiB. Prints a line
per commit, the largest first, and the total; exits 1 when the total is over the limit.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MIB = 1 << 20


def git(*args: str, cwd: Path = REPO, stdin: str | None = None) -> str:
    return subprocess.run(["git", *args], cwd=cwd, input=stdin, capture_output=True, text=True, check=True).stdout


def commit_diff_bytes(commit: str, cwd: Path = REPO) -> int:
    """Bytes of text in ``commit``'s diff against its first parent: old plus new blob sizes per changed file."""
    parent = git("rev-list", "--parents", "-n", "1", commit, cwd=cwd).split()[1:2]
    # --raw gives the old and new blob of each changed path (all zeros for "none"); renames count whole.
    raw = git("diff-tree", "-r", "--no-renames", "--raw", "--no-abbrev",
              *(parent or ["--root"]), commit, cwd=cwd)
    blobs = [b for line in raw.splitlines() if line.startswith(":") for b in line.split()[2:4]]
    blobs = [b for b in blobs if set(b) != {"0"}]
    if not blobs:
        return 0
    sizes = git("cat-file", "--batch-check=%(objectsize)", cwd=cwd, stdin="\n".join(blobs) + "\n")
    return sum(int(s) for s in sizes.split())


def submission_bytes(base: str, cwd: Path = REPO) -> list[tuple[str, int]]:
    """[(commit, diff bytes)] for each commit in BASE..HEAD, oldest first."""
    commits = git("rev-list", "--reverse", f"{base}..HEAD", cwd=cwd).split()
    return [(c, commit_diff_bytes(c, cwd)) for c in commits]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("base", help="the last landed commit (the main the session started from)")
    parser.add_argument("--limit-mib", type=float, default=256.0)
    parser.add_argument("--repo", type=Path, default=REPO)
    args = parser.parse_args(argv)
    rows = submission_bytes(args.base, args.repo)
    total = sum(n for _, n in rows)
    for commit, n in sorted(rows, key=lambda r: -r[1])[:10]:
        print(f"{n / MIB:9.1f} MiB  {git('log', '-1', '--format=%h %s', commit, cwd=args.repo).strip()[:100]}")
    print(f"{total / MIB:9.1f} MiB  in all, {len(rows)} commits (limit {args.limit_mib:g} MiB)")
    return 1 if total > args.limit_mib * MIB else 0


if __name__ == "__main__":
    sys.exit(main())
