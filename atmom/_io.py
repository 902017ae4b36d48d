"""Atomic, durable file writes: a file either keeps its old content or has the new one, never a
part, and once a write returns it survives a power loss. The data land in a temporary file beside
the target, flushed (``fsync``) and renamed over it, then the folder is flushed; any exception on
the way removes the temporary file and leaves the target as it was.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import os
import shutil
import tempfile
import threading
import uuid
from collections.abc import Iterator

# Paths (glob patterns) being written by this process: atmom.cli removes them when it must exit
# without waiting for their writers (a Ctrl-C during a long compiled call).
_writing: set[str] = set()
_writing_lock = threading.Lock()


@contextlib.contextmanager
def writing(pattern: str) -> Iterator[None]:
    """Mark the paths matching ``pattern`` (a glob) as being written, for the block."""
    with _writing_lock:
        _writing.add(pattern)
    try:
        yield
    finally:
        with _writing_lock:
            _writing.discard(pattern)


def abandon_writes() -> None:
    """Remove every path being written, for an exit that cannot wait for its writers; no writer
    starts or finishes after it (the process is to end next)."""
    _writing_lock.acquire()
    for path in (p for pattern in _writing for p in glob.glob(pattern)):
        with contextlib.suppress(OSError):
            shutil.rmtree(path) if os.path.isdir(path) else os.unlink(path)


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
    prefix = f".tmp-{uuid.uuid4().hex[:8]}-"
    with writing(os.path.join(glob.escape(folder), glob.escape(prefix) + "*")):
        fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=folder)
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
            if isinstance(err, OSError) and err.errno and err.filename in (None, tmp):  # full
                raise OSError(err.errno, err.strerror, path) from None  # disk: name the target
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


def file_sha256(path: str) -> str:
    """The SHA-256 hex digest of the file at ``path``, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
