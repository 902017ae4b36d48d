"""Behavioral cloning as one pure function of a PRNG key, vmapped over seeds.

``make_train(config, data) -> train(key)`` builds the whole run: mini-batch sampling, state-noise
augmentation, the Gaussian NLL step, periodic validation with best-model selection and the dof
trace of t-momentum optimizers, all inside ``lax.scan``. Many seeds train at once with
``jax.jit(jax.vmap(train))(seed_keys(seeds))``. ``make_train_fn(config, dims) -> train(key,
arrays)`` is the same run with the data as an argument (:class:`TrainArrays`), so one compiled
program serves every dataset of a shape. ``make_train_many(configs, data)`` trains several configs
(e.g. the paper's four optimizers) in one scan, each iteration stepping one model of each.

Training step ``t`` (batch ``B``, noise scale ``eta``), after the paper's BC recipe:

    i_1..i_B ~ U{0..N-1} (with replacement),      s~_b = s_{i_b} + eta * eps_b,  eps_b ~ N(0, I)
    L(theta) = 1/B sum_b -log pi_theta(a_{i_b} | s~_b),     theta <- optimizer(grad L)

The noise is added in raw observation units (before normalisation), as the paper writes it,
``s + eta * N(0, 1)``.

Each optimizer step is one call of ``step(net, opt_state, batch)`` (:mod:`atmom.bc.step`): the
built-in one, or a plug-in given as ``make_train(..., step=...)`` (e.g. ``atmom_cpu``'s C++
kernel, which this module never imports). :mod:`atmom.bc.fit` runs the program in chunks.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from atmom.bc.arrays import TrainArrays, dims_of, train_arrays
from atmom.bc.policy import Policy, gaussian_nll
from atmom.bc.step import Batch, StepFn, batch_nll, make_step
from atmom.bc.step_trace import StepTrace, make_tracer  # noqa: F401 (train.StepTrace)
from atmom.optim.optimizers import (
    OPTIMIZER_REGISTRY,
    PER_EXAMPLE,
    dof_factors,
    optimizer_by_name,
)

# Every name a TrainConfig accepts: the optimizer registry's (optax's and atmom's).
OPTIMIZER_NAMES = tuple(OPTIMIZER_REGISTRY)

# Root of the training PRNG streams; each seed's key is fold_in(root, seed), and each purpose
# (initialisation, data sampling) folds in its own constant so the streams never overlap.
TRAIN_ROOT = 20_210_928
_INIT, _DATA = 0, 1


def _is_int(x) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a BC run except the data and the seeds.

    Attributes:
      optimizer: a name of :data:`OPTIMIZER_NAMES` (``"adam"``, ``"t_adam"``, ``"at_adam"``, ...:
        ``atmom.optim.optimizers.OPTIMIZER_REGISTRY``), or any ``optax.GradientTransformation``
        (which carries its own ``learning_rate`` and hyperparameters).
      optimizer_kwargs: extra keyword arguments of the named optimizer, e.g. ``{"k_dof": 1.0}`` for
        t-Adam or ``{"k_init": 1.0, "dof_decay": 0.999}`` for At-Adam.
      learning_rate: Adam's usual default (Kingma & Ba, 2015); with LayerNorm after every layer the
        5x100 net trains stably at this rate with all four of the paper's optimizers.
      batch_size: mini-batch size, sampled with replacement (the paper uses 32).
      num_steps: optimizer steps; a multiple of ``eval_every``.
      obs_noise: eta of the state-noise augmentation ``s + eta * N(0, 1)`` in raw units.
      eval_every: steps between validation NLL evaluations (and best-model updates).
      log_dof_every: steps between records of the t-momentum dof factors; divides ``eval_every``.
      chunk_size: steps per jitted call in ``fit`` (progress and checkpoints happen between
        chunks); a multiple of ``eval_every``. The last chunk may be shorter.
      val_batch_size: validation samples per forward pass; bounds memory when many seeds are
        vmapped over a large validation set (passes never exceed 512 samples, which run faster
        on a CPU; see ``_VAL_PASS``).
      hidden_sizes, log_std_min, log_std_max: the policy network (see ``atmom.bc.policy``).
      per_example_grads: the built-in step hands the optimizer one gradient per sample of the
        mini-batch (every leaf with a leading batch axis ``B``, from ``jax.vmap(jax.grad)``),
        and the transformation reduces them (``"per_example_t_adam"``, ``"per_example_at_adam"``
        or a custom ``optimizer`` built for it). Default False: the gradient of the batch mean.
    """

    optimizer: str | optax.GradientTransformation = "adam"
    optimizer_kwargs: Mapping[str, float] = dataclasses.field(default_factory=dict)
    learning_rate: float = 1e-3
    batch_size: int = 32
    num_steps: int = 10_000
    obs_noise: float = 0.0
    eval_every: int = 500
    log_dof_every: int = 100
    chunk_size: int = 5_000
    val_batch_size: int = 4096
    hidden_sizes: tuple[int, ...] = (100,) * 5
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    per_example_grads: bool = False

    def __post_init__(self):
        object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
        object.__setattr__(
            self, "optimizer_kwargs", MappingProxyType(dict(sorted(self.optimizer_kwargs.items())))
        )
        if not (isinstance(self.learning_rate, int | float) and 0 < self.learning_rate < math.inf):
            raise ValueError(f"learning_rate must be a positive finite number, got "
                             f"{self.learning_rate!r}")
        for name in ("batch_size", "num_steps", "eval_every", "log_dof_every", "chunk_size",
                     "val_batch_size"):
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        for a, b in (("num_steps", "eval_every"), ("eval_every", "log_dof_every"),
                     ("chunk_size", "eval_every")):
            if getattr(self, a) % getattr(self, b):
                raise ValueError(f"{a} ({getattr(self, a)}) must be a multiple of {b} "
                                 f"({getattr(self, b)})")
        if not (isinstance(self.obs_noise, int | float) and 0 <= self.obs_noise < math.inf):
            raise ValueError(f"obs_noise must be a finite number >= 0, got {self.obs_noise!r}")
        if not isinstance(self.per_example_grads, bool):
            raise ValueError(f"per_example_grads must be a bool, got {self.per_example_grads!r}")
        # Policy validates the network fields; build one now so bad ones fail at config time.
        self.policy(1, 1)
        if isinstance(self.optimizer, optax.GradientTransformation):
            if self.optimizer_kwargs:
                raise ValueError("optimizer_kwargs only apply to a named optimizer")
            return
        if not isinstance(self.optimizer, str):
            raise ValueError(f"optimizer must be a name or an optax.GradientTransformation, got "
                             f"{type(self.optimizer).__name__}")
        if self.optimizer not in OPTIMIZER_NAMES:
            known = ", ".join(OPTIMIZER_NAMES)
            raise ValueError(f"unknown optimizer {self.optimizer!r}; known: {known} (or pass an "
                             "optax.GradientTransformation)")
        allowed = set(inspect.signature(optimizer_by_name(self.optimizer)).parameters)
        allowed.discard("learning_rate")
        if unknown := sorted(set(self.optimizer_kwargs) - allowed):
            raise ValueError(f"optimizer_kwargs {unknown} are not arguments of {self.optimizer}; "
                             f"allowed: {sorted(allowed)}")
        # A batch optimizer handed per-example gradients would broadcast them silently.
        if (self.optimizer in PER_EXAMPLE) != self.per_example_grads:
            raise ValueError(f"optimizer {self.optimizer!r} needs per_example_grads="
                             f"{self.optimizer in PER_EXAMPLE}")
        try:
            # The optimizer checks its own hyperparameters (ranges, types) when built.
            self.make_optimizer()
        except (TypeError, ValueError) as e:
            raise ValueError(f"bad optimizer_kwargs for {self.optimizer}: {e}") from e

    def __hash__(self):  # the kwargs mapping as sorted items, so that configs key caches
        return hash(tuple((k, tuple(v.items()) if isinstance(v, Mapping) else v)
                          for k, v in vars(self).items()))

    def policy(self, obs_dim: int, action_dim: int) -> Policy:
        """The policy this config trains, for data of the given dimensions."""
        return Policy(obs_dim, action_dim, self.hidden_sizes, self.log_std_min, self.log_std_max)

    def make_optimizer(self) -> optax.GradientTransformation:
        if isinstance(self.optimizer, optax.GradientTransformation):
            return self.optimizer
        factory = optimizer_by_name(self.optimizer)
        return factory(learning_rate=self.learning_rate, **self.optimizer_kwargs)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able description (a custom transformation is named only by its type)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["optimizer_kwargs"] = dict(self.optimizer_kwargs)
        out["hidden_sizes"] = list(self.hidden_sizes)
        if not self.per_example_grads:
            # Left out at its default, so that runs described before the field existed keep
            # their descriptions and fingerprints (atmom.bc.fit, the experiments' stored rows).
            del out["per_example_grads"]
        if not isinstance(self.optimizer, str):
            out["optimizer"] = f"custom:{type(self.optimizer).__name__}"
        return out


# ----------------------------------------------------------------------------------------- seeds


def seed_keys(seeds: Sequence[int]) -> jax.Array:
    """One training key per integer seed, ``fold_in(PRNGKey(TRAIN_ROOT), seed)``: shape (n, 2).

    The key of a seed does not depend on the other seeds, so a single model re-run alone matches
    its run inside any batch.
    """
    seeds = _check_seeds(seeds)
    root = jax.random.PRNGKey(TRAIN_ROOT)
    return jax.vmap(lambda s: jax.random.fold_in(root, s))(jnp.asarray(seeds, dtype=jnp.uint32))


def _check_seeds(seeds: Sequence[int]) -> list[int]:
    seeds = list(seeds)
    if not seeds:
        raise ValueError("seeds is empty; need at least one seed")
    if not all(_is_int(s) and 0 <= s < 2**32 for s in seeds):
        raise ValueError(f"seeds must be ints in [0, 2**32), got {seeds}")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds has duplicates: {seeds}")
    return [int(s) for s in seeds]


# Most validation samples per forward pass. XLA's CPU backend hands a pass of a few thousand
# samples of many vmapped models to one library call for the whole network, which ran 3x slower
# than passes of 128-1000 samples (50 models, 2 000 samples: 2.3 s against 0.7-0.8 s); the
# passes give the same per-sample NLL to float32 rounding.
_VAL_PASS = 512


# ------------------------------------------------------------------------------------- the loop


class TrainState(NamedTuple):
    """The scan carry of one seed: everything a resumed run needs."""

    net: Any
    opt_state: Any
    data_key: jax.Array
    step: jax.Array  # int32: optimizer steps done
    best_net: Any
    best_val_nll: jax.Array
    best_step: jax.Array  # int32; 0 while no validation has happened yet


class Metrics(NamedTuple):
    """Curves over validation intervals: at ``step[i]``, the mean training loss of the interval
    ending there and the validation NLL of the parameters after it."""

    step: jax.Array
    train_loss: jax.Array
    val_nll: jax.Array


class TrainResult(NamedTuple):
    """Output of ``train(key)`` (and of ``fit``, with a leading seed axis on every leaf).

    ``params``/``best_params`` are full policy parameters (network + normalisation statistics).
    ``dof``/``dof_step`` are the per-leaf dof factors k of t-momentum recorded every
    ``log_dof_every`` steps (a pytree of ``(n_records,)`` arrays), None for optimizers without.
    If no validation NLL was finite, ``best_params`` are the initial ones and ``best_step`` is 0.
    ``trace`` is the :class:`StepTrace` of every step with ``make_train(..., trace_steps=True)``,
    else None.
    """

    params: Any
    best_params: Any
    best_step: jax.Array
    best_val_nll: jax.Array
    metrics: Metrics
    dof_step: jax.Array | None
    dof: Any
    trace: Any = None  # StepTrace or None; Any so that the API reference resolves it


class _Chunk(NamedTuple):
    """What one chunk of validation blocks emits."""

    train_loss: jax.Array  # (blocks,)
    val_nll: jax.Array  # (blocks,)
    dof: Any  # leaves (blocks, records per block) or None
    trace: Any = None  # StepTrace with leaves (blocks, eval_every, ...), or None


class _Program(NamedTuple):
    """The pieces of one config's run, each a pure function of the :class:`TrainArrays` it is
    given; ``make_train_fn``, ``make_train_many`` and ``fit`` assemble them, and
    :func:`_run_blocks` drives one or several of them through the same loop."""

    config: TrainConfig
    policy: Policy
    init: Callable  # key -> TrainState
    sample: Callable  # (TrainArrays, TrainState) -> Batch: the mini-batch of this step
    update: Callable  # (TrainArrays, TrainState, Batch) -> (TrainState, loss, StepTrace or None)
    record: Callable  # TrainState -> dof pytree or None
    validate: Callable  # (TrainArrays, TrainState, loss sums, dof) -> (TrainState, _Chunk)
    finish: Callable  # (TrainState, _Chunk over all blocks, TrainArrays) -> TrainResult

    @property
    def batch_source(self) -> tuple:
        """What the mini-batch of a step depends on besides the state's key and step: programs
        equal in this, stepped in lockstep from the same key, draw the same batches."""
        return (self.config.batch_size, float(self.config.obs_noise))

    def step(self, arr: TrainArrays, state: TrainState):
        """One optimizer step: ``(TrainState, loss)``."""
        state, loss, _ = self.update(arr, state, self.sample(arr, state))
        return state, loss

    def run_blocks(self, state: TrainState, arr: TrainArrays, n_blocks: int):
        (state,), (chunk,) = _run_blocks((self,), (state,), arr, n_blocks)
        return state, chunk


def _run_blocks(progs: Sequence[_Program], states: tuple, arr: TrainArrays, n_blocks: int,
                share_batches: bool = False):
    """Run ``n_blocks`` validation blocks of every program on ``arr`` in one ``lax.scan``.

    Each iteration of the innermost scan steps every program's model once, so several configs'
    independent work sits side by side in one loop body, where the runtime can overlap it. All
    programs share ``eval_every`` and ``log_dof_every`` (checked by the callers). Returns the
    final states and one ``_Chunk`` per program, each with a leading ``n_blocks`` axis.

    ``share_batches`` is the caller's promise that every state started from the same key
    (``make_train_many``): programs of equal ``batch_source`` then draw identical mini-batches,
    so each distinct one is sampled once per step and handed to all of them.
    """
    cfg = progs[0].config
    records_per_block = cfg.eval_every // cfg.log_dof_every
    first: dict = {}
    groups = tuple(first.setdefault(p.batch_source if share_batches else i, i)
                   for i, p in enumerate(progs))

    def one(states, _):
        batches = {g: progs[g].sample(arr, states[g]) for g in sorted(set(groups))}
        out = [p.update(arr, s, batches[g]) for p, s, g in zip(progs, states, groups, strict=True)]
        # Traces are None unless requested: an empty output, so the default loop is unchanged.
        return tuple(s for s, _, _ in out), (tuple(x[1] for x in out), tuple(x[2] for x in out))

    def record(states, _):
        states, (losses, traces) = jax.lax.scan(one, states, None, length=cfg.log_dof_every)
        dofs = tuple(p.record(s) for p, s in zip(progs, states, strict=True))
        return states, (tuple(jnp.sum(x) for x in losses), dofs, traces)

    def block(states, _):
        states, (loss_sums, dofs, traces) = jax.lax.scan(record, states, None,
                                                         length=records_per_block)
        out = [p.validate(arr, s, ls, d)
               for p, s, ls, d in zip(progs, states, loss_sums, dofs, strict=True)]
        # (records, steps per record, ...) -> (eval_every, ...): the block's steps in order.
        traces = [jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), t) for t in traces]
        chunks = tuple(c._replace(trace=t) for (_, c), t in zip(out, traces, strict=True))
        return tuple(s for s, _ in out), chunks

    return jax.lax.scan(block, tuple(states), None, length=n_blocks)


def _check_program_args(config, dims, step, trace_steps) -> None:
    """One-line errors for bad arguments of :func:`_program`."""
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config must be a TrainConfig, got {type(config).__name__}")
    if not isinstance(trace_steps, bool):
        raise ValueError(f"trace_steps must be a bool, got {trace_steps!r}")
    if not (isinstance(dims, tuple) and len(dims) == 2 and all(_is_int(d) and d > 0 for d in dims)):
        raise ValueError(f"dims must be (obs_dim, action_dim), two positive ints, got {dims!r}")
    if step is not None and not callable(step):
        raise ValueError(f"step must be a function (net, opt_state, batch) -> (net, opt_state, "
                         f"loss), got {type(step).__name__}")
    if step is not None and (config.per_example_grads or trace_steps):
        what = "per_example_grads" if config.per_example_grads else "trace_steps"
        raise ValueError(f"{what} needs the built-in step's gradients, and a step given to the "
                         "trainer replaces it: leave step unset")


def _program(config: TrainConfig, dims: tuple[int, int], step: StepFn | None = None,
             trace_steps: bool = False) -> _Program:
    """The pieces of ``config``'s run on data of ``dims = (obs_dim, action_dim)``, stepping with
    ``step`` (default: :func:`make_step` of the config). ``trace_steps`` makes ``update`` return
    a :class:`StepTrace` instead of None. The pieces are closures over one set of constants
    (policy, optimizer, step, batch size, noise), each a pure function of (arrays, state)."""
    _check_program_args(config, dims, step, trace_steps)
    policy = config.policy(*dims)
    tx = config.make_optimizer()
    if step is None:
        step = make_step(policy, tx, per_example=config.per_example_grads)
    net_shapes = jax.eval_shape(policy.init_net, jax.random.PRNGKey(0))
    has_dof = jax.eval_shape(dof_factors, jax.eval_shape(tx.init, net_shapes)) is not None
    batch, eta = config.batch_size, float(config.obs_noise)

    def full(net, arr: TrainArrays) -> dict:
        return {"net": net, "obs_mean": arr.obs_mean, "obs_std": arr.obs_std}

    def val_nll(net, arr: TrainArrays) -> jax.Array:
        def one(sample):
            obs, actions = sample
            mean, log_std = policy.distribution(full(net, arr), obs)
            return gaussian_nll(mean, log_std, actions)

        # val_batch_size samples per vmapped forward pass bound the memory, and passes of at
        # most _VAL_PASS keep them fast; the ragged last batch is lax.map's own remainder vmap
        # (a second, cheap trace of the MLP).
        nll = jax.lax.map(one, (arr.val_obs, arr.val_actions),
                          batch_size=min(config.val_batch_size, _VAL_PASS))
        if arr.val_weights is None:
            return jnp.mean(nll)
        w = arr.val_weights
        return jnp.sum(jnp.where(w > 0, w * nll, 0.0)) / jnp.sum(w)

    def init(key: jax.Array) -> TrainState:
        net = policy.init_net(jax.random.fold_in(key, _INIT))
        return TrainState(net=net, opt_state=tx.init(net), data_key=jax.random.fold_in(key, _DATA),
                          step=jnp.zeros((), jnp.int32), best_net=net,
                          best_val_nll=jnp.full((), jnp.inf, jnp.float32),
                          best_step=jnp.zeros((), jnp.int32))

    def batch_indices(arr: TrainArrays, state: TrainState):
        """The step's pair indices (with replacement) and its noise key."""
        if arr.obs.shape[-1] != dims[0] or arr.actions.shape[-1] != dims[1]:
            raise ValueError(f"the arrays have dims {dims_of(arr)}; this program is for {dims}")
        key = jax.random.fold_in(state.data_key, state.step)
        idx_key, noise_key = jax.random.split(key)
        return jax.random.randint(idx_key, (batch,), 0, arr.obs.shape[0]), noise_key

    tracer = None
    if trace_steps:
        grad = jax.grad(lambda net, b: batch_nll(policy, net, b))  # the built-in step's own
        tracer = make_tracer(config, has_dof, batch_indices, grad)

    def sample(arr: TrainArrays, state: TrainState) -> Batch:
        idx, noise_key = batch_indices(arr, state)
        obs = arr.obs[idx]
        if eta > 0:
            obs = obs + eta * jax.random.normal(noise_key, obs.shape, obs.dtype)
        weights = None if arr.weights is None else arr.weights[idx]
        return Batch(policy.normalize(full(state.net, arr), obs), arr.actions[idx], weights)

    def update(arr: TrainArrays, state: TrainState, b: Batch):
        net, opt_state, loss = step(state.net, state.opt_state, b)
        trace = None if tracer is None else tracer(arr, state, opt_state, b, loss)
        return state._replace(net=net, opt_state=opt_state, step=state.step + 1), loss, trace

    def record(state: TrainState):
        return dof_factors(state.opt_state, like=state.net) if has_dof else None

    def validate(arr: TrainArrays, state: TrainState, loss_sums, dof):
        v = val_nll(state.net, arr)
        # NaN never compares smaller, so a diverged model never becomes the best one.
        better = v < state.best_val_nll
        state = state._replace(
            best_net=jax.tree.map(lambda b, c: jnp.where(better, c, b), state.best_net, state.net),
            best_val_nll=jnp.where(better, v, state.best_val_nll),
            best_step=jnp.where(better, state.step, state.best_step),
        )
        return state, _Chunk(jnp.sum(loss_sums) / config.eval_every, v, dof)

    def finish(state: TrainState, chunk: _Chunk, arr: TrainArrays) -> TrainResult:
        def every(n: int) -> jax.Array:  # steps n, 2n, ..., num_steps
            return jnp.arange(1, config.num_steps // n + 1, dtype=jnp.int32) * n

        # (blocks, per block, ...) -> (records or steps, ...); no dof or trace: None stays None.
        dof = jax.tree.map(lambda x: x.reshape(-1), chunk.dof)
        trace = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), chunk.trace)
        metrics = Metrics(every(config.eval_every), chunk.train_loss, chunk.val_nll)
        return TrainResult(full(state.net, arr), full(state.best_net, arr), state.best_step,
                           state.best_val_nll, metrics,
                           every(config.log_dof_every) if has_dof else None, dof, trace)

    return _Program(config, policy, init, sample, update, record, validate, finish)


def make_train_fn(config: TrainConfig, dims: tuple[int, int], *, step: StepFn | None = None,
                  trace_steps: bool = False) -> Callable[[jax.Array, TrainArrays], TrainResult]:
    """Build ``train(key, arrays) -> TrainResult`` for data of ``dims = (obs_dim, action_dim)``:
    :func:`make_train`'s run with the data (:func:`train_arrays`) as an argument, so that one
    compiled program serves every dataset of the same shapes::

        train = jax.jit(jax.vmap(make_train_fn(config, (12, 4)), in_axes=(0, None)))
        a, b = train(keys, train_arrays(mix_a)), train(keys, train_arrays(mix_b))  # one compile

    ``in_axes=(0, 0)`` trains stacked datasets of equal shapes (replicates) in one program.
    ``step`` and ``trace_steps`` as in :func:`make_train` (traces need arrays with the flags).
    """
    prog = _program(config, dims, step, trace_steps)
    n_blocks = config.num_steps // config.eval_every

    def train(key: jax.Array, arrays: TrainArrays) -> TrainResult:
        state, chunk = prog.run_blocks(prog.init(key), arrays, n_blocks)
        return prog.finish(state, chunk, arrays)

    return train


def make_train_chunks(config: TrainConfig, dims: tuple[int, int], *,
                      step: StepFn | None = None) -> tuple[Callable, Callable]:
    """``(init, run)``: :func:`make_train_fn`'s run cut into pieces of validation blocks, for a
    caller that keeps what the run holds part-way (e.g. the best parameters as of step ``t``):
    ``init(key) -> TrainState`` and ``run(state, arrays, n_blocks) -> (TrainState, curves)``,
    ``curves.val_nll`` one value per block. Chained pieces are the same run (step ``t``'s
    randomness is ``fold_in(data_key, t)``)."""
    prog = _program(config, dims, step)
    return prog.init, prog.run_blocks


def make_train(config: TrainConfig, data, *, step: StepFn | None = None,
               trace_steps: bool = False) -> Callable[[jax.Array], TrainResult]:
    """Build ``train(key) -> TrainResult``: a pure function, jit- and vmap-able over keys.

    ``data`` is any object with numpy-like ``obs (N, ds)``, ``actions (N, da)``, ``val_obs`` and
    ``val_actions`` (e.g. ``atmom.bc.data.TrainingMix``). Typical use::

        train = jax.jit(jax.vmap(make_train(config, mix)))
        result = train(seed_keys(range(1, 11)))   # ten models, one compiled program

    ``step`` replaces the built-in optimizer step (:data:`StepFn`; e.g. ``atmom_cpu.make_step``).
    ``trace_steps=True`` also records a :class:`StepTrace` of every step (:mod:`atmom.bc.
    step_trace`; ``data.deviation`` and ``data.is_amateur`` needed); the training is unchanged.
    """
    arrays = train_arrays(data, trace=trace_steps)
    train_on = make_train_fn(config, dims_of(arrays), step=step, trace_steps=trace_steps)
    return lambda key: train_on(key, arrays)


def make_train_many(
    configs: Sequence[TrainConfig], data, *, steps: Sequence[StepFn | None] | None = None,
    trace_steps: bool = False
) -> Callable[[jax.Array], tuple[TrainResult, ...]]:
    """Build ``train(key) -> (TrainResult, ...)``: several configs trained in one ``lax.scan``.

    Every iteration steps one model of each config, so a comparison (e.g. the paper's four
    optimizers) runs as one loop whose body holds the configs' independent work side by side; on
    a CPU the runtime overlaps it, where separate scans run one op at a time. The configs may
    differ in anything but ``num_steps``, ``eval_every`` and ``log_dof_every``, and all see the
    same ``key``, hence the same seeds. Result ``i`` equals ``make_train(configs[i], data)(key)``
    to float rounding (on a CPU the parameters come out bit-identical)::

        train = jax.jit(jax.vmap(make_train_many(configs, mix)))
        results = train(seed_keys(range(1, 11)))   # len(configs) results of ten models each

    ``steps``: one step function (or None) per config, as ``make_train``'s ``step``.
    """
    configs = tuple(configs) if isinstance(configs, Sequence) else configs
    if not isinstance(configs, tuple) or not configs:
        raise ValueError("configs must be a non-empty sequence of TrainConfig")
    for i, c in enumerate(configs):
        if not isinstance(c, TrainConfig):
            raise ValueError(f"configs[{i}] must be a TrainConfig, got {type(c).__name__}")
        for name in ("num_steps", "eval_every", "log_dof_every"):
            if (this := getattr(c, name)) != (first := getattr(configs[0], name)):
                raise ValueError(f"configs must share {name}: configs[0] has {first}, "
                                 f"configs[{i}] has {this}")
    steps = (None,) * len(configs) if steps is None else tuple(steps)
    if len(steps) != len(configs):
        raise ValueError(f"steps has {len(steps)} entries for {len(configs)} configs")
    arrays = train_arrays(data, trace=trace_steps)
    progs = tuple(_program(c, dims_of(arrays), s, trace_steps)
                  for c, s in zip(configs, steps, strict=True))
    n_blocks = configs[0].num_steps // configs[0].eval_every

    def train(key: jax.Array) -> tuple[TrainResult, ...]:
        states = tuple(p.init(key) for p in progs)
        states, chunks = _run_blocks(progs, states, arrays, n_blocks, share_batches=True)
        return tuple(p.finish(s, c, arrays) for p, s, c in zip(progs, states, chunks, strict=True))

    return train
