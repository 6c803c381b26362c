"""Command-line argument types and the progress bar that the services' CLIs share."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

#: Seconds between two refreshes of a progress bar written to a file or a pipe rather than a terminal.
LOG_REFRESH_S = 30.0


def source_arg(text: str) -> tuple[str, Path]:
    """``FORMAT:PATH`` (a command-line argument) -> (format, Path); the path may itself contain ':'."""
    fmt, sep, path = text.partition(":")
    if not sep or not fmt or not path:
        raise argparse.ArgumentTypeError(f"expected FORMAT:PATH, got {text!r}")
    return fmt, Path(path)


def progress_bar(**kwargs) -> tqdm:
    """A tqdm bar (``kwargs`` as tqdm's) that refreshes every ``LOG_REFRESH_S`` seconds where standard error
    is not a terminal, so that a log file gets a line now and then instead of one per step."""
    if not sys.stderr.isatty():
        kwargs.setdefault("mininterval", LOG_REFRESH_S)
    return tqdm(**kwargs)
