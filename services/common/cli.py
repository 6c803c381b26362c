"""Command-line argument types that the services' CLIs share."""

from __future__ import annotations

import argparse
from pathlib import Path


def source_arg(text: str) -> tuple[str, Path]:
    """``FORMAT:PATH`` (a command-line argument) -> (format, Path); the path may itself contain ':'."""
    fmt, sep, path = text.partition(":")
    if not sep or not fmt or not path:
        raise argparse.ArgumentTypeError(f"expected FORMAT:PATH, got {text!r}")
    return fmt, Path(path)
