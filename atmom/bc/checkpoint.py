"""Checkpoints of training runs with orbax: a pytree of arrays plus JSON metadata per step.

Layout: ``<directory>/<step>/{arrays,meta}``, managed by one ``orbax.checkpoint.CheckpointManager``
per folder: :class:`Checkpointer` keeps it open for a run (``fit``), the module functions open
one for a single call. Orbax writes each step into a temporary directory and renames it when
complete. The tree is stored as it is (arrays named by their path) and restored into the
structure of a caller-given ``like`` tree after the paths, shapes and dtypes recorded in the
step's metadata are checked against it. Orbax does not notice a changed byte, so each step holds
the SHA-256 of every array and, beside it, a manifest of its files' sizes and digests
(``files.sha256.json``), checked before orbax reads anything: a damaged step raises
:class:`DamagedCheckpointError` naming the newest intact step, which ``fallback=True`` restores.
"""

from __future__ import annotations

import errno
import glob
import hashlib
import json
import logging
import os
import shutil
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np

from atmom._extras import needs_extra
from atmom._io import atomic_write_bytes, file_sha256, writing

with needs_extra("bc", __name__):
    import orbax.checkpoint as ocp

# 3: the tree as it is, each array's path, dtype and shape in the metadata. 2: a flat tree
# (leaf_00000 ...) with per-array SHA-256. 1: no digests. All read.
FORMAT_VERSION = 3
_READABLE = (1, 2, 3)
MANIFEST = "files.sha256.json"
# Older steps are only a fallback: keep the latest two.
_MAX_TO_KEEP = 2
# Bytes a step needs beyond its arrays' (orbax's metadata, the manifest), checked before saving.
_HEADROOM = 1 << 20


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or does not belong to the run restoring it."""


class DamagedCheckpointError(CheckpointError):
    """A checkpoint step's files or arrays are not what was written (truncated, changed, missing);
    ``intact_step`` is the newest older step that verifies, or None."""

    def __init__(self, message: str, step: int, intact_step: int | None = None):
        super().__init__(message)
        self.step, self.intact_step = step, intact_step


def _manager(directory: str | os.PathLike, *, create: bool) -> ocp.CheckpointManager:
    # Synchronous: "save returned" must mean "on disk", or resume could see a half-written run.
    options = ocp.CheckpointManagerOptions(max_to_keep=_MAX_TO_KEEP, create=create,
                                           enable_async_checkpointing=False)
    return ocp.CheckpointManager(os.path.abspath(directory), options=options,
                                 item_names=("arrays", "meta"))


class Checkpointer:
    """The checkpoints of one folder through one orbax ``CheckpointManager``, open until
    :meth:`close` (or the end of a ``with`` block). ``create=False`` opens an existing folder only
    (:class:`CheckpointError` if it is missing)."""

    def __init__(self, directory: str | os.PathLike, *, create: bool = True):
        self.directory = os.path.abspath(os.fspath(directory))
        if not create and not os.path.isdir(self.directory):
            raise CheckpointError(f"no checkpoint directory {os.fspath(directory)}")
        self._mngr: ocp.CheckpointManager | None = _manager(self.directory, create=create)

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:  # idempotent
        if self._mngr is not None:
            mngr, self._mngr = self._mngr, None
            mngr.close()

    @property
    def manager(self) -> ocp.CheckpointManager:
        if self._mngr is None:
            raise CheckpointError(f"the checkpointer of {self.directory} is closed")
        return self._mngr

    def reload(self) -> None:
        """Re-read the folder's steps (after another process or :func:`quarantine` moved some)."""
        self.manager.reload()

    def latest_step(self) -> int | None:
        """The newest complete step, or None when there is none."""
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        """Every complete step, oldest first."""
        return sorted(self.manager.all_steps())

    def save(self, step: int, tree, meta: Mapping[str, Any]) -> None:
        """Write ``tree`` (a pytree of arrays; None leaves are kept as None) and ``meta``
        (JSON-able) as step ``step``; returns once it is on disk with its manifest."""
        _save(self.manager, self.directory, step, tree, meta)

    def restore(self, like, *, expect: Mapping[str, Any] | None = None, step: int | None = None,
                check: Callable[[Mapping[str, Any]], str | None] | None = None,
                fallback: bool = False) -> tuple[Any, dict[str, Any]]:
        """As the module function :func:`restore`, through this object's manager."""
        return _restore(self.manager, self.directory, like, expect, step, check, fallback)

    def quarantine(self, step: int) -> str:
        """As the module function :func:`quarantine`; the manager then forgets the step."""
        dst = quarantine(self.directory, step)
        self.reload()
        return dst


def latest_step(directory: str | os.PathLike) -> int | None:
    """The newest complete step in ``directory``, or None when there is none (or no directory)."""
    if not os.path.isdir(directory):
        return None
    with Checkpointer(directory, create=False) as c:
        return c.latest_step()


def all_steps(directory: str | os.PathLike) -> list[int]:
    """Every complete step in ``directory``, oldest first (none when there is no directory)."""
    if not os.path.isdir(directory):
        return []
    with Checkpointer(directory, create=False) as c:
        return c.all_steps()


def array_digest(x: np.ndarray) -> str:
    """SHA-256 of an array's dtype, shape and bytes (C order)."""
    x = np.asarray(x)
    h = hashlib.sha256(f"{x.dtype.str}{list(x.shape)}".encode())
    h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()


def _step_files(step_dir: str) -> list[str]:
    rels = (os.path.relpath(os.path.join(root, name), step_dir)
            for root, _, files in os.walk(step_dir) for name in files)
    return sorted(rel for rel in rels if rel != MANIFEST)


def _write_manifest(step_dir: str) -> None:
    paths = {rel: os.path.join(step_dir, rel) for rel in _step_files(step_dir)}
    files = {rel: [os.path.getsize(p), file_sha256(p)] for rel, p in paths.items()}
    atomic_write_bytes(os.path.join(step_dir, MANIFEST),
                       json.dumps({"files": files}, sort_keys=True).encode())


def _manifest_problem(step_dir: str) -> str | None:
    """What differs between a step's files and its manifest; None when they agree or when the step
    has no manifest (killed before writing it: the array digests still guard it)."""
    path = os.path.join(step_dir, MANIFEST)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            files = json.load(f)["files"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        return f"its file manifest is unreadable ({type(e).__name__})"
    for rel, (size, digest) in sorted(files.items()):
        full = os.path.join(step_dir, rel)
        if not os.path.isfile(full):
            return f"file {rel} is missing"
        if os.path.getsize(full) != size:
            return f"file {rel} has {os.path.getsize(full)} bytes, {size} were written (truncated?)"
        if file_sha256(full) != digest:
            return f"file {rel} differs from what was written (SHA-256 mismatch)"
    return None


def _leaf_paths(tree) -> list[str]:
    return [jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


def save(directory: str | os.PathLike, step: int, tree, meta: Mapping[str, Any]) -> None:
    """Write ``tree`` (arrays) and ``meta`` (JSON-able) as checkpoint ``step`` (a manager for this
    call only; a run saving often keeps a :class:`Checkpointer`)."""
    with Checkpointer(directory, create=True) as c:
        c.save(step, tree, meta)


def _save(mngr, directory: str, step: int, tree, meta: Mapping[str, Any]) -> None:
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise ValueError(f"step must be a non-negative int, got {step!r}")
    host = jax.tree.map(np.asarray, jax.device_get(tree))
    leaves = jax.tree.leaves(host)
    # The paths and specs are what a restore checks its ``like`` tree against before reading.
    meta = {**meta, "format_version": FORMAT_VERSION, "step": step,
            "array_sha256": [array_digest(x) for x in leaves], "array_paths": _leaf_paths(host),
            "array_specs": [[_dtype_name(x), list(x.shape)] for x in leaves]}
    # Orbax on a full disk fails in many threads, each printing a traceback, and leaves its
    # temporary step folder: so the space is checked first, and a failure removes that folder.
    need = sum(x.nbytes for x in leaves) + _HEADROOM
    if shutil.disk_usage(directory).free < need:
        raise OSError(errno.ENOSPC, f"No space left on device (a checkpoint step needs about "
                      f"{need} bytes)", directory)
    absl = logging.getLogger("absl")
    level = absl.level
    absl.setLevel(logging.CRITICAL)
    tmp = os.path.join(glob.escape(directory), f"{step}.orbax-checkpoint-tmp*")
    try:
        with writing(tmp):
            mngr.save(step, args=ocp.args.Composite(arrays=ocp.args.StandardSave(host),
                                                    meta=ocp.args.JsonSave(meta)), force=True)
            mngr.wait_until_finished()
    except Exception as e:  # noqa: BLE001 - orbax wraps OS errors in ValueError and others
        for path in glob.glob(tmp):
            shutil.rmtree(path, ignore_errors=True)
        if "No space left on device" in str(e) or isinstance(e, OSError) and e.errno in (
                errno.ENOSPC, errno.EDQUOT):
            raise OSError(errno.ENOSPC, "No space left on device", directory) from None
        raise CheckpointError(f"cannot write checkpoint {directory} step {step}: "
                              f"{_first_line(e)}") from None
    finally:
        absl.setLevel(level)
    # Every process of a multi-process run calls save (it is collective): one manifest, from the
    # primary process, as orbax writes its metadata.
    if jax.process_index() == 0:
        _write_manifest(os.path.join(directory, str(step)))


def _first_line(e: BaseException, limit: int = 160) -> str:
    text = (str(e).strip().splitlines() or [""])[0]
    text = text if len(text) <= limit else text[: limit - 3] + "..."
    return f"{type(e).__name__}: {text}"


class _Damage(Exception):
    """Internal: one step failed to verify (message without the step's name)."""


def restore(directory: str | os.PathLike, like, *, expect: Mapping[str, Any] | None = None,
            step: int | None = None, check: Callable[[Mapping[str, Any]], str | None] | None = None,
            fallback: bool = False) -> tuple[Any, dict[str, Any]]:
    """Read checkpoint ``step`` (default: latest) into the structure of ``like`` (arrays or
    shape-dtype structs): ``(tree, meta)`` with numpy leaves, ``meta["step"]`` the step read.

    ``expect`` entries must equal the stored metadata's, and ``check(meta)`` may return why the
    checkpoint is not the caller's run (each a :class:`CheckpointError`). A damaged step raises
    :class:`DamagedCheckpointError`; ``fallback=True`` restores the newest intact older one.
    """
    with Checkpointer(directory, create=False) as c:
        return c.restore(like, expect=expect, step=step, check=check, fallback=fallback)


def _restore(mngr, path: str, like, expect, step, check, fallback) -> tuple[Any, dict[str, Any]]:
    steps = sorted(mngr.all_steps())
    if step is None:
        step = steps[-1] if steps else None
    if step is None or step not in steps:
        raise CheckpointError(f"no checkpoint step {step} in {path}")
    try:
        return _restore_step(mngr, path, step, like, expect, check)
    except _Damage as damage:
        intact = None
        for older in reversed([s for s in steps if s < step]):
            try:
                result = _restore_step(mngr, path, older, like, expect, check)
            except (_Damage, CheckpointError):
                continue
            if fallback:
                return result
            intact = older
            break
        hint = ("no older step is intact" if intact is None else
                f"newest intact step: {intact} (fallback=True resumes from it)")
        raise DamagedCheckpointError(
            f"checkpoint {path} step {step} is damaged: {damage}; {hint}", step, intact
        ) from None


def _restore_step(mngr, path: str, step: int, like, expect, check) -> tuple[Any, dict[str, Any]]:
    if problem := _manifest_problem(os.path.join(path, str(step))):
        raise _Damage(problem)
    try:
        meta = dict(mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
                    ["meta"])
    except Exception as e:  # noqa: BLE001 - any read failure means the same to the caller
        raise _Damage(f"its metadata is unreadable ({_first_line(e)})") from None
    where, version = f"checkpoint {path} step {step}", meta.get("format_version")
    if version not in _READABLE:
        raise CheckpointError(f"{where} has format {version!r}, expected one of {_READABLE}")
    for key, value in (expect or {}).items():
        if meta.get(key) != value:
            raise CheckpointError(f"{where} belongs to another run: its {key} is "
                                  f"{_short(meta.get(key))}, this run's is {_short(value)}")
    if check is not None and (problem := check(meta)):
        raise CheckpointError(f"{where} belongs to another run: {problem}")
    leaves, treedef = jax.tree.flatten(like)
    digests = meta.get("array_sha256")
    if version >= 2 and not isinstance(digests, list):
        raise _Damage("its metadata lacks the arrays' digests")
    if digests is not None and len(digests) != len(leaves):
        raise CheckpointError(f"{where} has {len(digests)} arrays, this run has {len(leaves)}")
    if version >= 3:
        _check_specs(where, meta, like, leaves)
        # The stored tree restored into ``like``'s structure (numpy arrays, as they were saved).
        target = jax.tree.unflatten(treedef, [
            jax.ShapeDtypeStruct(tuple(x.shape), np.dtype(x.dtype)) for x in leaves])
        try:
            tree = mngr.restore(
                step, args=ocp.args.Composite(arrays=ocp.args.StandardRestore(target)))["arrays"]
        except Exception as e:  # noqa: BLE001
            raise _Damage(f"its arrays are unreadable ({_first_line(e)})") from None
        out = [np.asarray(x) for x in jax.tree.leaves(tree)]
        if len(out) != len(leaves):
            raise _Damage(f"{len(out)} arrays were read, {len(leaves)} were written")
    else:
        out = _read_flat(mngr, where, step, leaves)
    for i, (ref, x) in enumerate(zip(leaves, out, strict=True)):
        _check_array(where, i, x.dtype, x.shape, ref)
        if digests is not None and array_digest(x) != digests[i]:
            raise _Damage(f"array {i} differs from what was written (SHA-256 mismatch)")
    return jax.tree.unflatten(treedef, out), meta


def _check_array(where: str, i: int, dtype, shape, ref) -> None:
    # By name: bfloat16 and the other ml_dtypes have no distinct numpy type string.
    stored, ours = str(np.dtype(dtype)) if not isinstance(dtype, str) else dtype, _dtype_name(ref)
    if tuple(shape) != tuple(ref.shape) or stored != ours:
        raise CheckpointError(f"{where}: array {i} is {stored}{list(shape)}, this run "
                              f"expects {ours}{list(ref.shape)}")


def _dtype_name(x) -> str:
    return str(np.dtype(x.dtype))


def _check_specs(where: str, meta: Mapping[str, Any], like, leaves) -> None:
    """Compare the stored arrays' paths, dtypes and shapes with ``like``'s before reading any."""
    paths, specs = meta.get("array_paths"), meta.get("array_specs")
    if not isinstance(paths, list) or not isinstance(specs, list) or len(specs) != len(leaves):
        raise _Damage("its metadata lacks the arrays' paths or shapes")
    for i, (ref, (dtype, shape)) in enumerate(zip(leaves, specs, strict=True)):
        _check_array(where, i, dtype, shape, ref)
    ours = _leaf_paths(like)
    for i, (stored, mine) in enumerate(zip(paths, ours, strict=True)):
        if stored != mine:
            raise CheckpointError(f"{where}: array {i} is {_short(stored)} there, {_short(mine)} "
                                  "in this run's tree")


def _read_flat(mngr, where: str, step: int, leaves) -> list[np.ndarray]:
    """Arrays of a format 1 or 2 step: a flat dict ``leaf_00000`` ... in ``like``'s leaf order."""
    try:
        args = ocp.args.Composite(arrays=ocp.args.StandardRestore())
        flat = mngr.restore(step, args=args)["arrays"]
    except Exception as e:  # noqa: BLE001
        raise _Damage(f"its arrays are unreadable ({_first_line(e)})") from None
    if len(flat) != len(leaves):
        raise CheckpointError(f"{where} has {len(flat)} arrays, this run has {len(leaves)}")
    return [np.asarray(flat[f"leaf_{i:05d}"]) for i in range(len(leaves))]


def quarantine(directory: str | os.PathLike, step: int) -> str:
    """Move step ``step`` aside to ``<directory>/damaged-<step>`` (orbax no longer sees it; nothing
    is deleted), so a run resumed from an older step can write that step number again."""
    src = os.path.join(os.fspath(directory), str(step))
    dst = os.path.join(os.fspath(directory), f"damaged-{step}")
    n = 1
    while os.path.exists(dst):
        n += 1
        dst = os.path.join(os.fspath(directory), f"damaged-{step}.{n}")
    os.rename(src, dst)
    return dst


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."
