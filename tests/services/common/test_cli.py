"""The shared command-line pieces: FORMAT:PATH arguments and the progress bar."""

from __future__ import annotations

import argparse
import io
import os
from pathlib import Path

import pytest

from services.common import cli


def test_source_arg_splits_at_the_first_colon():
    assert cli.source_arg("lsp:data/lspet") == ("lsp", Path("data/lspet"))
    assert cli.source_arg("bvh:c:/mocap/walk") == ("bvh", Path("c:/mocap/walk"))


@pytest.mark.parametrize("text", ["lspet", ":data", "lsp:", ""])
def test_source_arg_refuses_what_is_not_format_colon_path(text):
    with pytest.raises(argparse.ArgumentTypeError, match="FORMAT:PATH"):
        cli.source_arg(text)


def test_progress_bar_refreshes_seldom_when_standard_error_is_a_file(monkeypatch):
    monkeypatch.setattr("sys.stderr", io.StringIO())
    with cli.progress_bar(total=3, file=io.StringIO()) as bar:
        assert bar.mininterval == cli.LOG_REFRESH_S
    with cli.progress_bar(total=3, file=io.StringIO(), mininterval=1.0) as bar:
        assert bar.mininterval == 1.0  # the caller's choice stands


def test_progress_bar_keeps_tqdm_refresh_on_a_terminal(monkeypatch):
    leader, follower = os.openpty()
    with os.fdopen(follower, "w") as terminal:
        monkeypatch.setattr("sys.stderr", terminal)
        with cli.progress_bar(total=3, file=io.StringIO()) as bar:
            assert bar.mininterval == 0.1  # tqdm's own default
    os.close(leader)
