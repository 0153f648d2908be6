"""Atomic file writes: a reader, or a process killed mid-write, sees the old file or the new one, never part."""

from __future__ import annotations

import contextlib
import os
import pathlib
import tempfile


def atomic_write_text(path: str | os.PathLike, text: str, *, encoding: str = "utf-8") -> pathlib.Path:
    """Write `text` to a temporary file beside `path`, fsync it, then `os.replace` it over `path`.

    The parent folder is created if needed. On any failure (e.g. ENOSPC) the temporary file is removed and
    `path` keeps its previous content. Returns `path`."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)
        with os.fdopen(fd, "w", encoding=encoding) as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path
