"""Checkpoints of training runs with orbax: a pytree of arrays plus JSON metadata per step.

Layout: ``<directory>/<step>/{arrays,meta}``, managed by ``orbax.checkpoint.CheckpointManager``.
Orbax writes each step into a temporary directory and renames it when complete, so a crash mid-write
never leaves a step that looks finished. The tree is stored flat (``leaf_00000`` ...), and restored
into the structure of a caller-given ``like`` tree after checking the leaf count, shapes and dtypes;
``expect`` entries are compared with the stored metadata. Any mismatch, a missing step or an
unreadable checkpoint raises one clear error.

Orbax does not notice a changed byte: a flipped bit in an array file restores as a wrong value. So
each step's metadata holds the SHA-256 of every array (checked after reading them), and once the
step is committed a manifest of its files' sizes and digests is written beside it
(``<step>/files.sha256.json``), checked before orbax reads anything: a truncated, missing or changed
file is named in one line instead of failing inside orbax's concurrent reads (whose aborted reads
print a traceback each on stderr). A damaged step raises :class:`CheckpointError` naming the newest
intact step; ``fallback=True`` restores that one instead.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np

from atmom._extras import needs_extra

with needs_extra("bc", __name__):
    import orbax.checkpoint as ocp

# 2: per-array SHA-256 in the metadata. Format 1 steps (no digests) are still read.
FORMAT_VERSION = 2
_READABLE = (1, 2)
MANIFEST = "files.sha256.json"
# Older steps are only a fallback: keep the latest two.
_MAX_TO_KEEP = 2


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or does not belong to the run restoring it."""


class DamagedCheckpointError(CheckpointError):
    """A checkpoint step's files or arrays are not what was written (truncated, changed, missing).

    ``intact_step`` is the newest older step that verifies, or None.
    """

    def __init__(self, message: str, step: int, intact_step: int | None = None):
        super().__init__(message)
        self.step, self.intact_step = step, intact_step


def _manager(directory: str | os.PathLike, *, create: bool) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        max_to_keep=_MAX_TO_KEEP,
        create=create,
        # Synchronous: "save returned" must mean "on disk", or resume could see a half-written run.
        enable_async_checkpointing=False,
    )
    return ocp.CheckpointManager(
        os.path.abspath(directory), options=options, item_names=("arrays", "meta")
    )


def latest_step(directory: str | os.PathLike) -> int | None:
    """The newest complete step in ``directory``, or None when there is none (or no directory)."""
    if not os.path.isdir(directory):
        return None
    with _manager(directory, create=False) as mngr:
        return mngr.latest_step()


def all_steps(directory: str | os.PathLike) -> list[int]:
    """Every complete step in ``directory``, oldest first (none when there is no directory)."""
    if not os.path.isdir(directory):
        return []
    with _manager(directory, create=False) as mngr:
        return sorted(mngr.all_steps())


def _flat(tree) -> dict[str, np.ndarray]:
    leaves = jax.tree.leaves(jax.device_get(tree))
    return {f"leaf_{i:05d}": np.asarray(x) for i, x in enumerate(leaves)}


def array_digest(x: np.ndarray) -> str:
    """SHA-256 of an array's dtype, shape and bytes (C order)."""
    x = np.asarray(x)
    h = hashlib.sha256(f"{x.dtype.str}{list(x.shape)}".encode())
    h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()


def _file_digest(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _step_files(step_dir: str) -> list[str]:
    out = []
    for root, _, files in os.walk(step_dir):
        for name in files:
            rel = os.path.relpath(os.path.join(root, name), step_dir)
            if rel != MANIFEST:
                out.append(rel)
    return sorted(out)


def _write_manifest(step_dir: str) -> None:
    files = {}
    for rel in _step_files(step_dir):
        full = os.path.join(step_dir, rel)
        files[rel] = [os.path.getsize(full), _file_digest(full)]
    tmp = os.path.join(step_dir, f".tmp-{os.getpid()}-{MANIFEST}")
    with open(tmp, "w") as f:
        json.dump({"files": files}, f, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, os.path.join(step_dir, MANIFEST))


def _manifest_problem(step_dir: str) -> str | None:
    """What differs between a step's files and its manifest; None when they agree or when the step
    has no manifest (a run killed between orbax's commit and the manifest; the array digests
    still guard it)."""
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
        if _file_digest(full) != digest:
            return f"file {rel} differs from what was written (SHA-256 mismatch)"
    return None


def save(directory: str | os.PathLike, step: int, tree, meta: Mapping[str, Any]) -> None:
    """Write ``tree`` (arrays) and ``meta`` (JSON-able) as checkpoint ``step``."""
    if not isinstance(step, int) or step < 0:
        raise ValueError(f"step must be a non-negative int, got {step!r}")
    flat = _flat(tree)
    meta = {
        **meta,
        "format_version": FORMAT_VERSION,
        "step": step,
        "array_sha256": [array_digest(flat[k]) for k in sorted(flat)],
    }
    with _manager(directory, create=True) as mngr:
        mngr.save(
            step,
            args=ocp.args.Composite(
                arrays=ocp.args.StandardSave(flat), meta=ocp.args.JsonSave(meta)
            ),
            force=True,
        )
        mngr.wait_until_finished()
    # Every process of a multi-process run calls save (orbax's save is collective) and all see
    # the same files: one manifest, from the primary process, as orbax writes its metadata.
    if jax.process_index() == 0:
        _write_manifest(os.path.join(os.path.abspath(directory), str(step)))


def _first_line(e: BaseException, limit: int = 160) -> str:
    text = (str(e).strip().splitlines() or [""])[0]
    text = text if len(text) <= limit else text[: limit - 3] + "..."
    return f"{type(e).__name__}: {text}"


class _Damage(Exception):
    """Internal: one step failed to verify (message without the step's name)."""


def restore(
    directory: str | os.PathLike,
    like,
    *,
    expect: Mapping[str, Any] | None = None,
    step: int | None = None,
    check: Callable[[Mapping[str, Any]], str | None] | None = None,
    fallback: bool = False,
) -> tuple[Any, dict[str, Any]]:
    """Read checkpoint ``step`` (default: latest) into the structure of ``like``.

    Returns ``(tree, meta)`` with numpy leaves (``meta["step"]`` is the step read). ``like`` may
    hold arrays or shape-dtype structs. ``check(meta)`` may return why the checkpoint does not
    belong to the caller's run (raised as a :class:`CheckpointError`). A damaged step raises
    :class:`DamagedCheckpointError` naming the newest intact older step; with ``fallback=True``
    that step is restored instead (still raising when there is none).
    """
    path = os.fspath(directory)
    if not os.path.isdir(path):
        raise CheckpointError(f"no checkpoint directory {path}")
    with _manager(path, create=False) as mngr:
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
            if intact is None:
                hint = "no older step is intact"
            else:
                hint = f"newest intact step: {intact} (fallback=True resumes from it)"
            raise DamagedCheckpointError(
                f"checkpoint {path} step {step} is damaged: {damage}; {hint}", step, intact
            ) from None


def _restore_step(mngr, path: str, step: int, like, expect, check) -> tuple[Any, dict[str, Any]]:
    problem = _manifest_problem(os.path.join(os.path.abspath(path), str(step)))
    if problem:
        raise _Damage(problem)
    try:
        meta = dict(mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
                    ["meta"])
    except Exception as e:  # noqa: BLE001 - any read failure means the same to the caller
        raise _Damage(f"its metadata is unreadable ({_first_line(e)})") from None
    if meta.get("format_version") not in _READABLE:
        raise CheckpointError(
            f"checkpoint {path} step {step} has format {meta.get('format_version')!r}, "
            f"expected one of {_READABLE}"
        )
    for key, value in (expect or {}).items():
        if meta.get(key) != value:
            raise CheckpointError(
                f"checkpoint {path} step {step} belongs to another run: its {key} is "
                f"{_short(meta.get(key))}, this run's is {_short(value)}"
            )
    if check is not None:
        problem = check(meta)
        if problem:
            raise CheckpointError(
                f"checkpoint {path} step {step} belongs to another run: {problem}"
            )
    leaves, treedef = jax.tree.flatten(like)
    digests = meta.get("array_sha256")
    if meta["format_version"] >= 2 and not isinstance(digests, list):
        raise _Damage("its metadata lacks the arrays' digests")
    if digests is not None and len(digests) != len(leaves):
        raise CheckpointError(
            f"checkpoint {path} step {step} has {len(digests)} arrays, this run has {len(leaves)}"
        )
    try:
        flat = mngr.restore(step, args=ocp.args.Composite(arrays=ocp.args.StandardRestore()))[
            "arrays"
        ]
    except Exception as e:  # noqa: BLE001
        raise _Damage(f"its arrays are unreadable ({_first_line(e)})") from None
    if len(flat) != len(leaves):
        raise CheckpointError(
            f"checkpoint {path} step {step} has {len(flat)} arrays, this run has {len(leaves)}"
        )
    out = []
    for i, ref in enumerate(leaves):
        x = np.asarray(flat[f"leaf_{i:05d}"])
        if x.shape != tuple(ref.shape) or x.dtype != np.dtype(ref.dtype):
            raise CheckpointError(
                f"checkpoint {path} step {step}: array {i} is {x.dtype}{list(x.shape)}, this run "
                f"expects {np.dtype(ref.dtype)}{list(ref.shape)}"
            )
        if digests is not None and array_digest(x) != digests[i]:
            raise _Damage(f"array {i} differs from what was written (SHA-256 mismatch)")
        out.append(x)
    return jax.tree.unflatten(treedef, out), meta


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
