"""Atomic file writes, the one helper: a reader (another process, a resumed run) sees the old file
or the new one, never a half-written one. ``append_line`` adds one whole line to a log that several
processes write.

``atomic(path)`` opens a temporary file beside ``path`` (same folder, so the final rename stays on
one file system), yields it, then flushes, fsyncs and renames it over ``path``; on an error the
temporary file is removed and ``path`` is left as it was.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import IO


@contextlib.contextmanager
def atomic(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """``with atomic(p) as f: f.write(...)``: ``p`` appears whole on success (mode ``wb`` or ``w``)."""
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic: mode {mode!r}; valid: wb, w")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # a fresh name per writer (pid + random), created exclusively; permissions follow the umask
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, mode.replace("w", "x")) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text(path: str | os.PathLike, text: str) -> Path:
    with atomic(path, "w") as f:
        f.write(text)
    return Path(path)


def copy(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Copy ``src`` to ``dst`` atomically (``dst`` is whole or absent)."""
    with open(src, "rb") as fin, atomic(dst) as fout:
        shutil.copyfileobj(fin, fout)
    return Path(dst)


def append_line(path: str | os.PathLike, line: str) -> Path:
    """Append ``line`` and a newline to ``path`` in one write (O_APPEND keeps lines whole across processes)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, (line.rstrip("\n") + "\n").encode())
    finally:
        os.close(fd)
    return path
