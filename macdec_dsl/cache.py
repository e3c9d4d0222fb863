"""cache: the user's own cache folder for macdec (the parser tables, the compiled kernels).

A light module (no AST, no grammar) so that a worker that only runs a compiled kernel need
not import the front end. Nothing is read from a folder someone else could write.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir", "is_private"]


def cache_dir() -> Path | None:
    """The user's own cache folder for macdec, or ``None`` when there is no safe one."""
    if os.environ.get("MACDEC_NO_CACHE"):
        return None
    base = os.environ.get("XDG_CACHE_HOME", "")
    try:
        root = Path(base) if os.path.isabs(base) else Path.home() / ".cache"
    except RuntimeError:  # no home folder
        return None
    return root / "macdec"


def is_private(path: Path) -> bool:
    """Whether ``path`` is the user's own and no one else can write it (POSIX; else trust it)."""
    try:
        info = path.lstat()
    except OSError:
        return False
    if not hasattr(os, "getuid"):
        return True
    return info.st_uid == os.getuid() and not info.st_mode & 0o022
