"""The submission-size figure on a real git repository, against sizes counted by hand."""

from __future__ import annotations

import subprocess

from scripts.submission_size import main, submission_bytes


def commit(repo, message: str) -> str:
    subprocess.run(["git", "add", "-A"], cwd=repo, check=True)
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", message], cwd=repo, check=True)
    return subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, check=True, capture_output=True,
                          text=True).stdout.strip()


def test_old_and_new_content_both_count(tmp_path):
    subprocess.run(["git", "init", "-q"], cwd=tmp_path, check=True)
    (tmp_path / "keep.txt").write_bytes(b"k" * 7)
    base = commit(tmp_path, "base")
    (tmp_path / "model.bin").write_bytes(b"a" * 100)
    commit(tmp_path, "add")  # 100 new
    (tmp_path / "model.bin").write_bytes(b"b" * 50)
    commit(tmp_path, "replace")  # 100 old + 50 new
    (tmp_path / "model.bin").unlink()
    (tmp_path / "keep.txt").rename(tmp_path / "moved.txt")
    commit(tmp_path, "remove and move")  # 50 old, and a move counts the file out and in: 7 + 7
    assert [n for _, n in submission_bytes(base, tmp_path)] == [100, 150, 64]
    assert submission_bytes("HEAD", tmp_path) == []


def test_the_limit_sets_the_exit_code(tmp_path, capsys):
    subprocess.run(["git", "init", "-q"], cwd=tmp_path, check=True)
    (tmp_path / "a.txt").write_text("a")
    base = commit(tmp_path, "base")
    (tmp_path / "b.bin").write_bytes(b"b" * (2 << 20))
    commit(tmp_path, "two MiB")
    assert main([base, "--repo", str(tmp_path), "--limit-mib", "2"]) == 0
    assert "2.0 MiB  in all, 1 commits (limit 2 MiB)" in capsys.readouterr().out
    assert main([base, "--repo", str(tmp_path), "--limit-mib", "1.9"]) == 1
