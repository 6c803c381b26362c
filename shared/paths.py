"""Containment of user-supplied paths inside a configured root.

A service that takes paths from a request (a job spec's sources and output)
resolves each one here, so that a spec can neither read nor write outside the
roots it was given. The check is done on the fully resolved path, so ``..``
components and symlinks that lead out of the root are refused alike.
"""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath

from shared.errors import PathOutsideRootError


#: Longest file name most file systems accept (bytes); a longer component makes
#: os calls fail with ENAMETOOLONG, which must be the caller's 422, not a crash.
NAME_MAX = 255


def resolve_under(root: str | os.PathLike, user_path: str, allow_root: bool = True) -> Path:
    """Resolve a relative, user-supplied path inside ``root``.

    root: the configured root folder (need not be resolved yet).
    user_path: a relative POSIX path such as ``"cmu/walk"``; it need not
        exist (an output folder, say).
    allow_root: whether ``"."`` (the root itself) is acceptable.

    Returns the resolved absolute path, with every symlink followed.

    Raises PathOutsideRootError (fields ``path`` and ``reason``) when
    ``user_path`` is empty, absolute, contains a NUL byte or a component
    longer than NAME_MAX bytes, or resolves (after
    ``..`` and symlinks) outside ``root``; also when it resolves to ``root``
    itself and ``allow_root`` is False.
    """
    if not user_path or "\0" in user_path:
        raise PathOutsideRootError(f"invalid path {user_path!r}", path=user_path, reason="empty or NUL")
    if PurePosixPath(user_path).is_absolute() or Path(user_path).is_absolute():
        raise PathOutsideRootError(f"{user_path!r}: absolute paths are not accepted; give a path "
                                   "relative to the configured root", path=user_path, reason="absolute")
    if any(len(part.encode()) > NAME_MAX for part in PurePosixPath(user_path).parts):
        raise PathOutsideRootError(f"{user_path[:80]!r}...: a path component is longer than {NAME_MAX} bytes",
                                   path=user_path[:300], reason="name too long")
    base = Path(root).resolve()
    # strict=False: an output folder does not exist yet, but every existing
    # prefix (and so every symlink on the way) is still resolved.
    resolved = (base / user_path).resolve(strict=False)
    if not resolved.is_relative_to(base):
        raise PathOutsideRootError(f"{user_path!r} resolves outside the configured root",
                                   path=user_path, reason="outside root")
    if resolved == base and not allow_root:
        raise PathOutsideRootError(f"{user_path!r} is the root itself; name a folder inside it",
                                   path=user_path, reason="is root")
    return resolved
