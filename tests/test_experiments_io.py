"""atmom._io: atomic writes keep the old file or land the new one, never leave a temporary."""

from __future__ import annotations

import os

import pytest

from atmom._io import atomic_path, atomic_write_bytes, atomic_write_text


def test_atomic_writes(tmp_path):
    path = tmp_path / "sub" / "x.txt"
    atomic_write_text(path, "old")
    assert path.read_text() == "old" and oct(path.stat().st_mode & 0o777) == "0o644"
    atomic_write_bytes(str(path), b"new")
    assert path.read_bytes() == b"new"
    with atomic_path(tmp_path / "y.h5", suffix=".h5") as tmp:
        assert tmp.endswith(".h5") and os.path.dirname(tmp) == str(tmp_path)
        with open(tmp, "w") as f:
            f.write("written by name")
    assert (tmp_path / "y.h5").read_text() == "written by name"
    assert not [p for p in tmp_path.rglob(".tmp-*")]


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch, error):
    path = tmp_path / "x.txt"
    atomic_write_text(path, "old")

    def boom(*_a, **_k):
        raise error

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(error):
        atomic_write_text(path, "new")
    with pytest.raises(error), atomic_path(path) as tmp, open(tmp, "w") as f:
        f.write("new")
    monkeypatch.undo()
    assert path.read_text() == "old"
    assert list(tmp_path.iterdir()) == [path]
