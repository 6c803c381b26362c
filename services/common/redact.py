"""Answers name no host paths: paths under a configured root become relative, any other absolute path
is cut to its last component, and command lines are left out."""

from __future__ import annotations

import os
import re
from collections.abc import Iterable
from typing import Any

# An absolute POSIX path (two components or more) standing alone in a text: not inside a word or a URL.
_ABSOLUTE = re.compile(r"(?<![\w.:/~-])/(?:[^\s/'\"(),;:]+/)+([^\s/'\"(),;:]*)")
#: Card members that hold command lines (build-host paths and options), left out of public answers.
COMMAND_KEYS = frozenset({"command", "commands", "resume_commands", "argv"})


def redact_paths(text: str, roots: Iterable[str | os.PathLike] = ()) -> str:
    """``text`` with every path under one of ``roots`` made relative to it and other absolute paths cut
    to their last component ("/srv/x/weights.pt" -> "weights.pt")."""
    for root in sorted({os.fspath(r).rstrip("/") for r in roots if os.fspath(r).rstrip("/")}, key=len,
                       reverse=True):
        text = text.replace(root + "/", "").replace(root, ".")
    return _ABSOLUTE.sub(lambda m: m.group(1) or ".", text)


def public_view(value: Any) -> Any:
    """A JSON value with its command-line members dropped and host paths redacted in every string."""
    if isinstance(value, dict):
        return {k: public_view(v) for k, v in value.items() if k not in COMMAND_KEYS}
    if isinstance(value, list):
        return [public_view(v) for v in value]
    if isinstance(value, str):
        return redact_paths(value)
    return value
