"""Atomic, durable file writes: a file either keeps its old content or has the new one, never a
part, and once a write returns it survives a power loss.

The data lands in a temporary file beside the target (same folder, so the same filesystem), which
is flushed to the disk (``fsync``), renamed over the target with ``os.replace``, and the folder is
flushed too, so that the rename itself is on the disk. Any exception on the way (a full disk,
Ctrl-C and SIGTERM under ``atmom.cli.guarded``) removes the temporary file and leaves the target
as it was.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator


def fsync_path(path: str) -> None:
    """Flush ``path`` (a file or a folder) to the disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str = "", mode: int = 0o644) -> Iterator[str]:
    """A temporary path beside ``path`` for a writer that wants a file name (imageio, numpy):
    flushed and renamed over ``path`` when the block ends normally, removed when it raises."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=folder)
    os.close(fd)
    try:
        yield tmp
        # mkstemp creates the file 0600; a result file is meant to be read by others too.
        os.chmod(tmp, mode)
        fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, OSError) and err.errno and err.filename in (None, tmp):  # full disk
            raise OSError(err.errno, err.strerror, path) from None  # naming the target
        raise
    fsync_path(folder)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, mode: int = 0o644) -> None:
    """Write ``data`` to ``path`` atomically and durably, creating its folder if needed."""
    with atomic_path(path, mode=mode) as tmp, open(tmp, "wb") as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike, text: str, *, encoding: str = "utf-8",
                      mode: int = 0o644) -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write_bytes`)."""
    atomic_write_bytes(path, text.encode(encoding), mode=mode)
