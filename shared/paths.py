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


def check_tree_under(root: str | os.PathLike, top: str | os.PathLike) -> int:
    """Check that ``top`` and everything under it (symlinks followed) resolves inside ``root``.

    root: the configured root folder. top: a file or folder already resolved
    under it (``resolve_under``); one that does not exist is left to the
    loader. Folders reached through symlinks that stay inside the root are
    walked too, each real folder once. Returns how many entries were checked.

    Raises PathOutsideRootError naming the entry relative to the root (never
    the host path it leads to) when a nested symlink leads out of the root.
    """
    base = Path(root).resolve()
    top = Path(top)

    def check(path: Path) -> Path:
        real = path.resolve()
        if not real.is_relative_to(base):
            shown = os.path.relpath(path, base) if path.is_relative_to(base) else path.name
            raise PathOutsideRootError(f"{shown!r} resolves outside the configured root", path=shown,
                                       reason="outside root")
        return real

    if not top.exists():
        return 0
    checked, seen = 1, set()
    stack = [check(top)]
    while stack:
        folder = stack.pop()
        if not folder.is_dir() or folder in seen:
            continue
        seen.add(folder)
        for entry in os.scandir(folder):
            checked += 1
            path = Path(entry.path)
            real = check(path) if entry.is_symlink() else path
            if real.is_dir():
                stack.append(real)
    return checked
