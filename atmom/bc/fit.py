"""Resumable training: ``fit(config, data, seeds)`` runs :func:`atmom.bc.train.make_train`'s
computation in chunks (one jitted, vmapped call per chunk), so a long run shows progress, writes
orbax checkpoints between chunks and can resume, bit for bit (all randomness of step ``t`` is
``fold_in(data_key, t)``), but only as the same run (:func:`fingerprint`).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from atmom._extras import needs_extra
from atmom.bc import sharding
from atmom.bc.arrays import check_data, data_fingerprint, dims_of, train_arrays
from atmom.bc.step import StepFn
from atmom.bc.train import (
    TrainConfig,
    TrainResult,
    _check_seeds,
    _Chunk,
    _is_int,
    _program,
    seed_keys,
)
from atmom.cli import check_terminated
from atmom.optim import tmomentum

with needs_extra("bc", __name__):
    from tqdm.auto import tqdm

# Fields of TrainConfig that change how fit splits the work but not its numbers.
_NOT_IDENTITY = ("chunk_size",)


def run_description(config: TrainConfig, data, *, dims: tuple[int, int] | None = None,
                    step: StepFn | None = None) -> dict[str, Any]:
    """What identifies a run (stored in checkpoints, so a mismatch can name what changed): the
    optimizers' maths (:data:`atmom.optim.tmomentum.MATHS`), the config (less ``chunk_size``), the
    data's SHA-256, the optimizer-state layout's and a plug-in ``step``'s name. ``dims``:
    ``check_data(data)``'s result when the caller already checked the data."""
    described = config.to_dict()
    for name in _NOT_IDENTITY:
        del described[name]
    # A plug-in step agrees with the built-in one to float rounding, not bit for bit.
    plug_in = {} if step is None else {
        "step": f"{getattr(step, '__module__', '')}.{getattr(step, '__qualname__', type(step))}"}
    data_digest = data_fingerprint(data)
    layout = _state_layout(config, check_data(data) if dims is None else dims)
    return {**plug_in, "optimizer_maths": tmomentum.MATHS,  # never resumed under other equations
            "config": json.loads(json.dumps(described, sort_keys=True, default=str)),
            "data": data_digest, "state_layout": hashlib.sha256(layout.encode()).hexdigest()}


def _state_layout(config: TrainConfig, dims: tuple[int, int]) -> str:
    obs_dim, action_dim = dims
    net = jax.eval_shape(config.policy(obs_dim, action_dim).init_net, jax.random.PRNGKey(0))
    state = jax.eval_shape(config.make_optimizer().init, net)
    # A custom transformation is known only by type: its state layout tells more of it apart.
    return str(jax.tree.structure(state)) + str([(x.shape, str(x.dtype))
                                                  for x in jax.tree.leaves(state)])


def fingerprint(config: TrainConfig, data) -> str:
    """SHA-256 of :func:`run_description`: a checkpoint is only resumed by the same run."""
    return _digest(run_description(config, data))


def _digest(run: Mapping[str, Any]) -> str:
    """The fingerprint of a run description (:func:`run_description`'s result)."""
    return hashlib.sha256(json.dumps(run, sort_keys=True).encode()).hexdigest()


def _run_mismatch(meta: Mapping[str, Any], fingerprints: Sequence[str],
                  run: Mapping[str, Any]) -> str | None:
    """Why checkpoint metadata ``meta`` is not of the run described by ``run``, or None."""
    if meta.get("fingerprint") in fingerprints:
        return None
    stored = meta.get("run")
    if not isinstance(stored, Mapping):
        return "its fingerprint differs (it predates recording which fields make it up)"
    parts = []
    if stored.get("optimizer_maths") != run["optimizer_maths"]:
        parts.append(f"it was written by other optimizer maths "
                     f"({stored.get('optimizer_maths') or 'atmom 0.1.0'}, not "
                     f"{run['optimizer_maths']}); start a new run")
    old, new = stored.get("config") or {}, run["config"]
    for key in sorted(set(old) | set(new)):
        if old.get(key) != new.get(key):
            parts.append(f"config.{key} {old.get(key)!r} -> {new.get(key)!r}")
    if stored.get("data") != run["data"]:
        parts.append("the data arrays differ")
    if stored.get("step") != run.get("step"):
        parts.append(f"step {stored.get('step')} -> {run.get('step')} (None: the built-in one)")
    if stored.get("state_layout") != run["state_layout"] and not parts:
        parts.append("the optimizer-state layout differs")
    return "its fingerprint differs: " + ("; ".join(parts) or "unknown field")


def check_checkpoint_dir(checkpoint_dir, *, create: bool = True) -> None:
    """Raise a one-line ``ValueError`` unless ``checkpoint_dir`` is (or, with ``create``, can be
    made) a writable folder: fit fails before any compute."""
    path = os.fspath(checkpoint_dir)
    if os.path.exists(path) and not os.path.isdir(path):
        raise ValueError(f"checkpoint_dir {path} exists and is not a directory")
    if not create and not os.path.exists(path):
        return
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise ValueError(f"cannot create checkpoint_dir {path}: {e.strerror}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"checkpoint_dir {path} is not writable")


def fit(config: TrainConfig, data, seeds: Sequence[int], *, progress: bool | None = None,
        checkpoint_dir: str | None = None, resume: bool = False, max_chunks: int | None = None,
        mesh: jax.sharding.Mesh | None = None, fallback: bool = False,
        step: StepFn | None = None) -> TrainResult | None:
    """Train one model per seed, vmapped, in chunks of ``config.chunk_size`` steps; the result
    equals ``jax.vmap(make_train(config, data))(seed_keys(seeds))`` to float rounding.

    Between chunks a tqdm bar shows the seeds' mean training loss and validation NLL (``progress``
    ``None``: on a terminal only), and with ``checkpoint_dir`` a checkpoint of all seeds is
    written. ``resume=True`` continues from the latest one there (of the same config, data and
    seeds; ``fallback``: from the newest intact one), bit-identical to an uninterrupted run.
    ``max_chunks`` stops after that many chunks and returns None while the run is unfinished.
    ``mesh`` (``atmom.bc.sharding.seed_mesh()``) splits the seed axis over its devices; a
    checkpoint written under one mesh (or none) resumes under any other. ``step`` replaces the
    built-in optimizer step (as in ``atmom.bc.train.make_train``), on one device only.
    """
    # Imported here: orbax costs 0.55 s to import (on a 2-core CPU), and only fit needs it.
    from atmom.bc import checkpoint as ckpt

    seeds = _check_seeds(seeds)
    if max_chunks is not None and (not _is_int(max_chunks) or max_chunks < 1):
        raise ValueError(f"max_chunks must be a positive int or None, got {max_chunks!r}")
    if resume and checkpoint_dir is None:
        raise ValueError("resume=True needs a checkpoint_dir")
    if not isinstance(fallback, bool) or (fallback and not resume):
        raise ValueError(f"fallback must be a bool and needs resume=True, got {fallback!r}")
    if step is not None and np.size(getattr(mesh, "devices", ())) > 1:
        raise ValueError("a plug-in step runs on one device (XLA cannot split its custom call "
                         "over a mesh): run one fit per device, or leave step unset")
    checkpointer = None
    if checkpoint_dir is not None:
        check_checkpoint_dir(checkpoint_dir, create=not resume)
        if resume and not os.path.isdir(checkpoint_dir):
            raise FileNotFoundError(f"resume=True but {checkpoint_dir} holds no checkpoint")
        # One orbax manager for the whole run, closed however the run ends.
        checkpointer = ckpt.Checkpointer(checkpoint_dir, create=True)
    try:
        return _fit(config, data, seeds, progress, checkpointer, resume, max_chunks, mesh,
                    fallback, step)
    finally:
        if checkpointer is not None:
            checkpointer.close()


def _resume(checkpointer, resume: bool, config: TrainConfig, state_shape, history, seeds,
            check: Callable, fallback: bool):
    """``(state, history, done blocks)`` of the checkpoint to resume from, or None for a fresh
    run (refused where the directory holds checkpoints)."""
    existing = checkpointer.latest_step()
    if not resume:
        if existing is not None:
            raise ValueError(f"{checkpointer.directory} already holds checkpoints (latest step "
                             f"{existing}); pass resume=True to continue that run or choose an "
                             "empty directory")
        return None
    if existing is None:
        raise FileNotFoundError(f"resume=True but {checkpointer.directory} holds no checkpoint")
    restored, stored = checkpointer.restore({"state": state_shape, "history": history},
                                            expect={"seeds": seeds}, check=check, step=existing,
                                            fallback=fallback)
    if stored["step"] != existing:
        # Resumed from an older intact step: the damaged newer ones move aside.
        for newer in checkpointer.all_steps():
            if newer > stored["step"]:
                checkpointer.quarantine(newer)
        existing = stored["step"]
    if existing % config.eval_every:
        raise ValueError(f"checkpoint step {existing} is not a multiple of eval_every "
                         f"({config.eval_every})")
    history = jax.tree.map(np.array, restored["history"])
    return restored["state"], history, existing // config.eval_every


# The jitted pieces of fit's most recent configs, reused by later calls with data of the same
# shapes (tracing the loop costs seconds per call; XLA's cache saves only the compilation).
_PIECES_KEPT = 16
_pieces_cache: OrderedDict[Any, _Pieces] = OrderedDict()


def clear_program_cache() -> None:
    """Drop the jitted training programs :func:`fit` keeps for reuse (and their compiled code)."""
    _pieces_cache.clear()


class _Pieces:
    """The jitted pieces of one config's run under one placement: init, the chunk function (per
    chunk length), finish, and the abstract shapes fit derives from them."""

    def __init__(self, prog, place: _Placement):
        self.prog = prog
        self._place = place  # its shardings depend only on the mesh
        self.init = place.jit(jax.vmap(prog.init), 1)
        self.finish = place.jit(jax.vmap(prog.finish, in_axes=(0, 0, None)), 2, shared=1)
        self._chunks: dict[int, Callable] = {}
        self._shapes: dict[Any, tuple] = {}

    def chunk(self, n: int) -> Callable:
        if n not in self._chunks:
            prog = self.prog
            self._chunks[n] = self._place.jit(
                jax.vmap(lambda s, a: prog.run_blocks(s, a, n), in_axes=(0, None)), 1, shared=1,
                donate_argnums=0)
        return self._chunks[n]

    def shapes(self, keys, arrays, total_blocks: int) -> tuple:
        """``(state, history)`` shapes of a run of ``keys`` seeds over ``total_blocks`` blocks."""
        avals = tuple((x.shape, x.dtype) for x in jax.tree.leaves(arrays))
        k = (keys.shape, total_blocks, avals)  # with weights, avals holds one more leaf
        if k not in self._shapes:
            prog = self.prog
            state_shape = jax.eval_shape(jax.vmap(prog.init), keys)
            chunk_shape = jax.eval_shape(
                jax.vmap(lambda s: prog.run_blocks(s, arrays, total_blocks)[1]), state_shape)
            self._shapes[k] = (state_shape, chunk_shape)
        return self._shapes[k]


def _pieces(config: TrainConfig, dims: tuple[int, int], place: _Placement, step) -> _Pieces:
    """The pieces of ``config``'s run on data of ``dims``, from the cache where possible."""
    key = (config, dims, place.mesh, step)
    try:
        hash(key)
    except TypeError:  # a config that cannot be hashed (a custom transformation's state)
        key = None
    if key is not None and key in _pieces_cache:
        _pieces_cache.move_to_end(key)
        return _pieces_cache[key]
    pieces = _Pieces(_program(config, dims, step), place)
    if key is not None:
        _pieces_cache[key] = pieces
        while len(_pieces_cache) > _PIECES_KEPT:
            _pieces_cache.popitem(last=False)
    return pieces


def _fit(config: TrainConfig, data, seeds: list[int], progress: bool, checkpointer, resume: bool,
         max_chunks: int | None, mesh, fallback: bool, step) -> TrainResult | None:
    """:func:`fit` after its arguments are checked, saving through ``checkpointer`` (or not)."""
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config must be a TrainConfig, got {type(config).__name__}")
    n_seeds = len(seeds)
    place = _Placement(mesh, n_seeds)
    arrays = train_arrays(data)  # checks the data once; the run's description reuses its dims
    dims = dims_of(arrays)
    pieces = _pieces(config, dims, place, step)
    total_blocks = config.num_steps // config.eval_every
    blocks_per_chunk = config.chunk_size // config.eval_every
    keys = seed_keys(seeds)
    # Host-side curves for the whole run; chunks fill them in order.
    state_shape, chunk_shape = pieces.shapes(keys, arrays, total_blocks)
    arrays = place.shared(arrays)
    history = jax.tree.map(lambda x: np.full(x.shape, np.nan, x.dtype), chunk_shape)
    done_blocks = 0
    state = None

    run = run_description(config, data, dims=dims, step=step)
    # _digest, not fingerprint(): that would hash the data again.
    meta = {"fingerprint": _digest(run), "run": run, "seeds": seeds,
            "num_steps": config.num_steps, "eval_every": config.eval_every}
    accepted = (meta["fingerprint"],)
    if checkpointer is not None:
        resumed = _resume(checkpointer, resume, config, state_shape, history, seeds,
                          lambda m: _run_mismatch(m, accepted, run), fallback)
        if resumed is not None:
            state, history, done_blocks = resumed
            state = place.rows(state)
    # From here on the curves hold the padded rows too; checkpoints and the result drop them.
    history = place.pad(history)
    if state is None:
        state = pieces.init(place.rows(keys))

    bar = None
    if progress is not False:
        bar = tqdm(total=config.num_steps, initial=done_blocks * config.eval_every, unit="step",
                   desc=f"{_name(config)} x{n_seeds}", disable=None if progress is None else False)
    chunks_run = 0
    try:
        while done_blocks < total_blocks:
            check_terminated()  # a Ctrl-C Python dropped in the last chunk (see atmom.cli)
            if max_chunks is not None and chunks_run >= max_chunks:
                return None
            n = min(blocks_per_chunk, total_blocks - done_blocks)
            state, out = pieces.chunk(n)(state, arrays)
            out = place.to_host(out)
            sl = slice(done_blocks, done_blocks + n)
            dof = None if out.dof is None else jax.tree.map(lambda h, o, sl=sl: _put(h, o, sl),
                                                            history.dof, out.dof)
            history = _Chunk(_put(history.train_loss, out.train_loss, sl),
                             _put(history.val_nll, out.val_nll, sl), dof)
            done_blocks += n
            chunks_run += 1
            step = done_blocks * config.eval_every
            if checkpointer is not None:
                tree = {"state": place.to_host(state), "history": history}
                checkpointer.save(step, place.unpad(tree), meta)
            if bar is not None:
                bar.update(n * config.eval_every)
                bar.set_postfix(loss=f"{np.nanmean(out.train_loss[:, -1]):.3f}",
                                val_nll=f"{np.nanmean(out.val_nll[:, -1]):.3f}")
    finally:
        if bar is not None:
            bar.close()
    history = place.rows(history)
    return place.unpad(pieces.finish(state, history, arrays))


class _Placement:
    """Where ``fit`` keeps its per-seed rows and shared arrays: the default device, or rows padded
    and split over a mesh and shared arrays replicated on it."""

    def __init__(self, mesh, n_seeds: int):
        self.mesh, self.n_seeds = mesh, n_seeds
        if mesh is None:
            self.n_rows = n_seeds
            return
        if not isinstance(mesh, jax.sharding.Mesh):
            raise ValueError(f"mesh must be a jax.sharding.Mesh or None, got {type(mesh).__name__}")
        self.n_rows = sharding.padded_size(n_seeds, mesh)
        self.row_sharding = sharding.row_sharding(mesh)
        self.shared_sharding = sharding.replicated(mesh)

    def pad(self, tree):
        return tree if self.mesh is None else sharding.pad_rows(tree, self.n_rows)

    def unpad(self, tree):
        return tree if self.mesh is None else sharding.unpad_rows(tree, self.n_seeds)

    def rows(self, tree):
        """Per-seed rows (host or device) as device arrays, padded and split over the mesh."""
        if self.mesh is None:
            return jax.tree.map(jnp.asarray, tree)
        return sharding.put(self.pad(jax.device_get(tree)), self.row_sharding)

    def shared(self, tree):
        return tree if self.mesh is None else sharding.replicate(tree, self.mesh)

    def to_host(self, tree):
        return jax.device_get(tree) if self.mesh is None else sharding.to_host(tree)

    def jit(self, fn: Callable, n_row_args: int, *, shared: int = 0, **kwargs) -> Callable:
        """``jax.jit(fn)``; with a mesh, its first ``n_row_args`` arguments and all outputs split
        over the seed axis, the next ``shared`` arguments replicated."""
        if self.mesh is None:
            return jax.jit(fn, **kwargs)
        in_shardings = (self.row_sharding,) * n_row_args + (self.shared_sharding,) * shared
        return jax.jit(fn, in_shardings=in_shardings, out_shardings=self.row_sharding, **kwargs)


def _put(dst: np.ndarray, src: np.ndarray, sl: slice) -> np.ndarray:
    dst = np.array(dst)
    dst[:, sl] = src
    return dst


def _name(config: TrainConfig) -> str:
    if isinstance(config.optimizer, str):
        kw = ",".join(f"{k}={v}" for k, v in config.optimizer_kwargs.items())
        return f"{config.optimizer}({kw})" if kw else config.optimizer
    return type(config.optimizer).__name__
