"""Behavioral cloning as one pure function of a PRNG key, vmapped over seeds.

``make_train(config, data) -> train(key)`` builds the whole run: mini-batch sampling, state-noise
augmentation, the Gaussian NLL step, periodic validation with best-model selection and the dof
trace of t-momentum optimizers, all inside ``lax.scan``. Many seeds train at once with
``jax.jit(jax.vmap(train))(seed_keys(seeds))``. ``make_train_many(configs, data)`` trains several
configs (e.g. the paper's four optimizers) in one scan, each iteration stepping one model of each.

``atmom.bc.fit.fit(config, data, seeds)`` runs the same computation in chunks, with checkpoints
(see :mod:`atmom.bc.fit`): all randomness of step ``t`` is ``fold_in(data_key, t)``, so nothing
depends on where a run was cut.

Training step ``t`` (batch ``B``, noise scale ``eta``), after the paper's BC recipe:

    i_1..i_B ~ U{0..N-1} (with replacement),      s~_b = s_{i_b} + eta * eps_b,  eps_b ~ N(0, I)
    L(theta) = 1/B sum_b -log pi_theta(a_{i_b} | s~_b),     theta <- optimizer(grad L)

The noise is added in raw observation units (before normalisation), as the paper writes it,
``s + eta * N(0, 1)``: eta = 0.03 for qbchain, 0 for D'Claw.

Why one module of over 600 lines: the config, the data checks, the program's pieces and the scan
loop are one jit program, and a change to any of them (a field of ``TrainConfig``, the sampling,
the loop's outputs) must change the others with it; what stands apart lives beside it
(:mod:`atmom.bc.fit` chunks and checkpoints, :mod:`atmom.bc.step_trace` the step traces).
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import math
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from atmom.bc.fused_step import make_fused_step
from atmom.bc.fused_step import unsupported_reason as fused_unsupported
from atmom.bc.policy import Policy, gaussian_nll, normalization_stats
from atmom.bc.step_trace import StepTrace, make_tracer  # noqa: F401 (atmom.bc.train.StepTrace)
from atmom.optim.optimizers import (
    OPTIMIZER_REGISTRY,
    dof_factors,
    optimizer_by_name,
)

# Every name a TrainConfig accepts: the optimizer registry's (optax's and atmom's).
OPTIMIZER_NAMES = tuple(OPTIMIZER_REGISTRY)
# TrainConfig.grad_kernel's values: XLA's autodiff (None), atmom.bc.cpu_grad's gradient kernel
# ("cpu") or its whole step, gradients and optimizer update in one call ("cpu_step").
GRAD_KERNELS = (None, "cpu", "cpu_step")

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
      optimizer: a name of :data:`OPTIMIZER_NAMES` (``atmom.optim.optimizers.OPTIMIZER_REGISTRY``:
        ``"adam"``, ``"t_adam"``, ``"at_adam"``, ``"adaterm"``, the t-momentum family, optax's
        ``"sgd"``, ``"radam"``, ...), or any ``optax.GradientTransformation`` (then
        ``learning_rate`` and ``optimizer_kwargs`` are not used: the transformation carries its
        own).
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
      fused_step: run each optimizer step (forward, NLL, backward and update) as Pallas kernels
        that keep the gradients on chip (:mod:`atmom.bc.fused_step`) instead of XLA's ops: on a
        GPU it moves about half the bytes per step. Same state and results to float32
        rounding; only for the named optimizers ``"adam"``, ``"t_adam"`` and ``"at_adam"``. Off
        a GPU it runs in Pallas' interpreter, correct but slow.
      grad_kernel: ``"cpu"`` computes each step's loss and gradients with a hand-fused C++ kernel
        (:mod:`atmom.bc.cpu_grad`, one XLA custom call for all vmapped models) instead of XLA's
        autodiff; the optimizer stays in optax. About twice XLA's speed per CPU second for the
        network's passes on a CPU; results equal to float32 rounding. Needs JAX's CPU backend, an
        x86-64 CPU with AVX2 and FMA, and g++, which builds the kernel on first use.
        ``"cpu_step"`` also applies the optimizer's update in the same call, to each model while
        its gradients are in the core's caches (``atmom.bc.cpu_grad.make_step``): only for the
        named optimizers ``"adam"``, ``"t_adam"`` and ``"at_adam"`` (as ``fused_step``), the
        same state and results to float32 rounding. Default ``None``: XLA's autodiff.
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
    fused_step: bool = False
    grad_kernel: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
        object.__setattr__(
            self, "optimizer_kwargs", MappingProxyType(dict(sorted(self.optimizer_kwargs.items())))
        )
        if isinstance(self.optimizer, str):
            if self.optimizer not in OPTIMIZER_NAMES:
                raise ValueError(
                    f"unknown optimizer {self.optimizer!r}; known: {', '.join(OPTIMIZER_NAMES)} "
                    "(or pass an optax.GradientTransformation)"
                )
            params = inspect.signature(optimizer_by_name(self.optimizer)).parameters
            allowed = set(params) - {"learning_rate"}
            unknown = sorted(set(self.optimizer_kwargs) - allowed)
            if unknown:
                raise ValueError(
                    f"optimizer_kwargs {unknown} are not arguments of {self.optimizer}; "
                    f"allowed: {sorted(allowed)}"
                )
        elif isinstance(self.optimizer, optax.GradientTransformation):
            if self.optimizer_kwargs:
                raise ValueError("optimizer_kwargs only apply to a named optimizer")
        else:
            raise ValueError(
                f"optimizer must be a name or an optax.GradientTransformation, got "
                f"{type(self.optimizer).__name__}"
            )
        if not (isinstance(self.learning_rate, int | float) and self.learning_rate > 0):
            raise ValueError(f"learning_rate must be a positive number, got {self.learning_rate!r}")
        if not math.isfinite(self.learning_rate):
            raise ValueError(f"learning_rate must be finite, got {self.learning_rate!r}")
        for name in ("batch_size", "num_steps", "eval_every", "log_dof_every", "chunk_size",
                     "val_batch_size"):
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.num_steps % self.eval_every:
            raise ValueError(
                f"num_steps ({self.num_steps}) must be a multiple of eval_every ({self.eval_every})"
            )
        if self.eval_every % self.log_dof_every:
            raise ValueError(
                f"log_dof_every ({self.log_dof_every}) must divide eval_every ({self.eval_every})"
            )
        if self.chunk_size % self.eval_every:
            raise ValueError(
                f"chunk_size ({self.chunk_size}) must be a multiple of eval_every "
                f"({self.eval_every})"
            )
        if not (isinstance(self.obs_noise, int | float) and 0 <= self.obs_noise < math.inf):
            raise ValueError(f"obs_noise must be a finite number >= 0, got {self.obs_noise!r}")
        if not isinstance(self.fused_step, bool):
            raise ValueError(f"fused_step must be a bool, got {self.fused_step!r}")
        if self.fused_step:
            reason = fused_unsupported(self.optimizer, self.optimizer_kwargs)
            if reason is not None:
                raise ValueError(reason)
        if self.grad_kernel not in GRAD_KERNELS:
            raise ValueError(f"grad_kernel must be one of {GRAD_KERNELS}, got {self.grad_kernel!r}")
        if self.grad_kernel is not None and self.fused_step:
            raise ValueError("grad_kernel and fused_step both replace the gradient step: pick one")
        if self.grad_kernel == "cpu_step":
            from atmom.bc.cpu_grad import step_unsupported  # importing builds nothing

            reason = step_unsupported(self.optimizer, self.optimizer_kwargs)
            if reason is not None:
                raise ValueError(reason + " (grad_kernel='cpu' runs any optimizer)")
        # Policy validates the network fields; build one now so bad ones fail at config time.
        self.policy(1, 1)
        if isinstance(self.optimizer, str):
            try:
                # The optimizer checks its own hyperparameters (ranges, types) when built.
                self.make_optimizer()
            except (TypeError, ValueError) as e:
                raise ValueError(f"bad optimizer_kwargs for {self.optimizer}: {e}") from e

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
        if self.grad_kernel is None:
            # Left out at its default, so that runs described before the field existed keep
            # their descriptions and fingerprints (atmom.bc.fit, the experiments' stored rows).
            del out["grad_kernel"]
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


# ------------------------------------------------------------------------------------------ data


# Most validation samples per forward pass. XLA's CPU backend hands a pass of a few thousand
# samples of many vmapped models to one library call for the whole network, which ran 3x slower
# than passes of 128-1000 samples (50 models, 2 000 samples: 2.3 s against 0.7-0.8 s); the
# passes give the same per-sample NLL to float32 rounding.
_VAL_PASS = 512


class _Arrays(NamedTuple):
    obs: jax.Array
    actions: jax.Array
    val_obs: jax.Array
    val_actions: jax.Array
    obs_mean: jax.Array
    obs_std: jax.Array
    # Per-sample weights (N,) of the training NLL, or None for the plain mean; atmom.bc.bcnd
    # sets them between its rounds.
    weights: jax.Array | None = None


def check_data(data) -> tuple[int, int]:
    """Validate a dataset (any object with ``obs``, ``actions``, ``val_obs``, ``val_actions``);
    returns ``(obs_dim, action_dim)``."""
    arrays = {}
    for name in ("obs", "actions", "val_obs", "val_actions"):
        if not hasattr(data, name):
            raise ValueError(f"data has no attribute {name!r}")
        x = np.asarray(getattr(data, name))
        if x.ndim != 2:
            raise ValueError(f"data.{name} must be 2-D (N, dim), got shape {x.shape}")
        if x.shape[0] == 0:
            raise ValueError(f"data.{name} is empty")
        if not np.issubdtype(x.dtype, np.number) or np.issubdtype(x.dtype, np.complexfloating):
            raise ValueError(f"data.{name} must be real numbers, got dtype {x.dtype}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"data.{name} has NaN or infinite values")
        arrays[name] = x
    for a, b in (("obs", "actions"), ("val_obs", "val_actions")):
        if arrays[a].shape[0] != arrays[b].shape[0]:
            raise ValueError(
                f"data.{a} and data.{b} differ in length: {arrays[a].shape[0]} vs "
                f"{arrays[b].shape[0]}"
            )
    for a, b in (("obs", "val_obs"), ("actions", "val_actions")):
        if arrays[a].shape[1] != arrays[b].shape[1]:
            raise ValueError(
                f"data.{a} and data.{b} differ in dimension: {arrays[a].shape[1]} vs "
                f"{arrays[b].shape[1]}"
            )
    return arrays["obs"].shape[1], arrays["actions"].shape[1]


def _device_arrays(data) -> _Arrays:
    obs_mean, obs_std = normalization_stats(data.obs)
    return _Arrays(
        obs=jnp.asarray(data.obs, jnp.float32),
        actions=jnp.asarray(data.actions, jnp.float32),
        val_obs=jnp.asarray(data.val_obs, jnp.float32),
        val_actions=jnp.asarray(data.val_actions, jnp.float32),
        obs_mean=jnp.asarray(obs_mean),
        obs_std=jnp.asarray(obs_std),
    )


def data_fingerprint(data) -> str:
    """SHA-256 over the dataset's four arrays (shapes, dtypes and bytes)."""
    h = hashlib.sha256()
    for name in ("obs", "actions", "val_obs", "val_actions"):
        x = np.ascontiguousarray(np.asarray(getattr(data, name), np.float32))
        h.update(f"{name}{x.shape}".encode())
        h.update(x.tobytes())
    return h.hexdigest()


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


def _dof_fn(tx: optax.GradientTransformation, net_shapes) -> Callable | None:
    """``(opt_state, net) -> dof pytree`` (one k per network leaf), or None when the optimizer
    keeps no dof factor."""
    state_shapes = jax.eval_shape(tx.init, net_shapes)
    if jax.eval_shape(dof_factors, state_shapes) is None:
        return None
    return lambda opt_state, net: dof_factors(opt_state, like=net)


class _Program(NamedTuple):
    """The pieces of one config's run; ``make_train``, ``make_train_many`` and ``fit`` assemble
    them, and :func:`_run_blocks` drives one or several of them through the same loop."""

    config: TrainConfig
    policy: Policy
    arrays: _Arrays
    init: Callable  # key -> TrainState
    # (_Arrays, TrainState) -> (obs, actions[, weights]): the mini-batch of this step, with its
    # samples' weights when the arrays carry some.
    sample: Callable
    # (_Arrays, TrainState, obs, actions[, weights]) -> (TrainState, loss, StepTrace or None)
    update: Callable
    record: Callable  # TrainState -> dof pytree or None
    validate: Callable  # (_Arrays, TrainState, loss sums, dof) -> (TrainState, _Chunk)
    finish: Callable  # (TrainState, _Chunk over all blocks, _Arrays) -> TrainResult

    @property
    def batch_source(self) -> tuple:
        """What the mini-batch of a step depends on besides the state's key and step: programs
        equal in this, stepped in lockstep from the same key, draw the same batches."""
        return (self.config.batch_size, float(self.config.obs_noise))

    def step(self, arr: _Arrays, state: TrainState):
        """One optimizer step: ``(TrainState, loss)``."""
        state, loss, _ = self.update(arr, state, *self.sample(arr, state))
        return state, loss

    def run_blocks(self, state: TrainState, arr: _Arrays, n_blocks: int):
        (state,), (chunk,) = _run_blocks((self,), (state,), (arr,), n_blocks)
        return state, chunk


def _batch_groups(progs: Sequence[_Program]) -> tuple[int, ...]:
    """For each program, the index of the first program that draws the same mini-batches."""
    first: dict = {}
    return tuple(first.setdefault(p.batch_source, i) for i, p in enumerate(progs))


def _run_blocks(progs: Sequence[_Program], states: tuple, arrs: tuple, n_blocks: int,
                share_batches: bool = False):
    """Run ``n_blocks`` validation blocks of every program in one ``lax.scan``.

    Each iteration of the innermost scan steps every program's model once, so several configs'
    independent work sits side by side in one loop body, where the runtime can overlap it. All
    programs share ``eval_every`` and ``log_dof_every`` (checked by the callers). Returns the
    final states and one ``_Chunk`` per program, each with a leading ``n_blocks`` axis.

    ``share_batches`` is the caller's promise that every state started from the same key and the
    arrays hold the same data (``make_train_many``): programs of equal ``batch_source`` then
    draw identical mini-batches, so each distinct one is sampled once per step and handed to
    all of them (the same numbers, computed once instead of once per config).
    """
    cfg = progs[0].config
    records_per_block = cfg.eval_every // cfg.log_dof_every
    groups = _batch_groups(progs) if share_batches else tuple(range(len(progs)))

    def one(states, _):
        batches = {g: progs[g].sample(arrs[g], states[g]) for g in sorted(set(groups))}
        out = [p.update(a, s, *batches[g])
               for p, a, s, g in zip(progs, arrs, states, groups, strict=True)]
        # Traces are None unless requested: an empty output, so the default loop is unchanged.
        return tuple(s for s, _, _ in out), (tuple(x[1] for x in out), tuple(x[2] for x in out))

    def record(states, _):
        states, (losses, traces) = jax.lax.scan(one, states, None, length=cfg.log_dof_every)
        dofs = tuple(p.record(s) for p, s in zip(progs, states, strict=True))
        return states, (tuple(jnp.sum(x) for x in losses), dofs, traces)

    def block(states, _):
        states, (loss_sums, dofs, traces) = jax.lax.scan(record, states, None,
                                                         length=records_per_block)
        out = [
            p.validate(a, s, ls, d)
            for p, a, s, ls, d in zip(progs, arrs, states, loss_sums, dofs, strict=True)
        ]
        # (records, steps per record, ...) -> (eval_every, ...): the block's steps in order.
        traces = [jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), t) for t in traces]
        chunks = tuple(c._replace(trace=t) for (_, c), t in zip(out, traces, strict=True))
        return tuple(s for s, _ in out), chunks

    return jax.lax.scan(block, tuple(states), None, length=n_blocks)


def _program(config: TrainConfig, data, arrays: _Arrays | None = None,
             trace_steps: bool = False, *, dims: tuple[int, int] | None = None) -> _Program:
    """The pieces of ``config``'s run on ``data``; ``arrays`` are ``_device_arrays(data)`` when
    the caller already made them (several programs on one dataset then share one copy), and
    ``dims`` ``check_data(data)``'s result when the caller already checked it (the check reads
    every value). ``trace_steps`` makes ``update`` return a :class:`StepTrace` instead of None.

    Over 120 lines because its pieces (sample, update, validate, finish) are closures over one
    set of constants (policy, optimizer, batch size, noise), which keeps each of them a pure
    function of (arrays, state) that ``_run_blocks`` can scan without passing the constants."""
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config must be a TrainConfig, got {type(config).__name__}")
    if not isinstance(trace_steps, bool):
        raise ValueError(f"trace_steps must be a bool, got {trace_steps!r}")
    obs_dim, action_dim = check_data(data) if dims is None else dims
    policy = config.policy(obs_dim, action_dim)
    arrays = _device_arrays(data) if arrays is None else arrays
    tx = config.make_optimizer()
    net_shapes = jax.eval_shape(policy.init_net, jax.random.PRNGKey(0))
    dof_fn = _dof_fn(tx, net_shapes)
    if trace_steps and config.fused_step:
        raise ValueError("trace_steps needs the gradients, which fused_step=True keeps on "
                         "chip: use fused_step=False")
    if trace_steps and config.grad_kernel == "cpu_step":
        raise ValueError("trace_steps needs the gradients, which grad_kernel='cpu_step' keeps "
                         "inside its call: use grad_kernel='cpu'")
    batch, eta = config.batch_size, float(config.obs_noise)
    fused = None
    if config.fused_step:
        fused = make_fused_step(policy, config.optimizer, config.optimizer_kwargs,
                                config.learning_rate, batch)
    kernel_vg = kernel_step = None
    if config.grad_kernel is not None:
        from atmom.bc import cpu_grad  # builds the kernel on first use

        if config.grad_kernel == "cpu_step":
            kernel_step = cpu_grad.make_step(policy, config.optimizer, config.optimizer_kwargs,
                                             config.learning_rate)
        else:
            kernel_vg = cpu_grad.value_and_grad(policy)

    def full(net, arr: _Arrays) -> dict:
        return {"net": net, "obs_mean": arr.obs_mean, "obs_std": arr.obs_std}

    def loss_fn(net, arr, obs, actions, weights):
        return policy.nll(full(net, arr), obs, actions, weights)

    def val_nll(net, arr: _Arrays) -> jax.Array:
        def one(sample):
            obs, actions = sample
            mean, log_std = policy.distribution(full(net, arr), obs)
            return gaussian_nll(mean, log_std, actions)

        # val_batch_size samples per vmapped forward pass bound the memory, and passes of at
        # most _VAL_PASS keep them fast; the ragged last batch is lax.map's own remainder vmap
        # (a second, cheap trace of the MLP).
        nll = jax.lax.map(one, (arr.val_obs, arr.val_actions),
                          batch_size=min(config.val_batch_size, _VAL_PASS))
        return jnp.mean(nll)

    def init(key: jax.Array) -> TrainState:
        init_key = jax.random.fold_in(key, _INIT)
        data_key = jax.random.fold_in(key, _DATA)
        net = policy.init_net(init_key)
        return TrainState(
            net=net,
            opt_state=tx.init(net),
            data_key=data_key,
            step=jnp.zeros((), jnp.int32),
            best_net=net,
            best_val_nll=jnp.full((), jnp.inf, jnp.float32),
            best_step=jnp.zeros((), jnp.int32),
        )

    def batch_indices(arr: _Arrays, state: TrainState):
        """The step's pair indices (with replacement) and its noise key."""
        key = jax.random.fold_in(state.data_key, state.step)
        idx_key, noise_key = jax.random.split(key)
        return jax.random.randint(idx_key, (batch,), 0, arr.obs.shape[0]), noise_key

    tracer = make_tracer(config, data, dof_fn is not None, batch_indices) if trace_steps else None

    def sample(arr: _Arrays, state: TrainState):
        idx, noise_key = batch_indices(arr, state)
        obs, actions = arr.obs[idx], arr.actions[idx]
        if eta > 0:
            obs = obs + eta * jax.random.normal(noise_key, obs.shape, obs.dtype)
        return (obs, actions) if arr.weights is None else (obs, actions, arr.weights[idx])

    def update(arr: _Arrays, state: TrainState, obs, actions, weights=None):
        trace = None
        if fused is not None:
            if weights is not None:
                raise ValueError("fused_step=True has no per-sample weights; use fused_step=False")
            obs = policy.normalize(full(state.net, arr), obs)
            net, opt_state, loss = fused(state.net, state.opt_state, obs, actions)
        elif kernel_step is not None:
            obs = policy.normalize(full(state.net, arr), obs)
            net, opt_state, loss = kernel_step(state.net, state.opt_state, obs, actions, weights)
        else:
            if kernel_vg is not None:
                obs = policy.normalize(full(state.net, arr), obs)
                loss, grads = kernel_vg(state.net, obs, actions, weights)
            else:
                loss, grads = jax.value_and_grad(loss_fn)(state.net, arr, obs, actions, weights)
            updates, opt_state = tx.update(grads, state.opt_state, state.net)
            net = optax.apply_updates(state.net, updates)
            if tracer is not None:
                trace = tracer(arr, state, opt_state, grads, loss)
        return state._replace(net=net, opt_state=opt_state, step=state.step + 1), loss, trace

    def record(state: TrainState):
        return dof_fn(state.opt_state, state.net) if dof_fn is not None else None

    def validate(arr: _Arrays, state: TrainState, loss_sums, dof):
        v = val_nll(state.net, arr)
        # NaN never compares smaller, so a diverged model never becomes the best one.
        better = v < state.best_val_nll
        state = state._replace(
            best_net=jax.tree.map(lambda b, c: jnp.where(better, c, b), state.best_net, state.net),
            best_val_nll=jnp.where(better, v, state.best_val_nll),
            best_step=jnp.where(better, state.step, state.best_step),
        )
        return state, _Chunk(jnp.sum(loss_sums) / config.eval_every, v, dof)

    def finish(state: TrainState, chunk: _Chunk, arr: _Arrays) -> TrainResult:
        n_eval = config.num_steps // config.eval_every
        steps = (jnp.arange(1, n_eval + 1, dtype=jnp.int32)) * config.eval_every
        if dof_fn is not None:
            dof = jax.tree.map(lambda x: x.reshape(-1), chunk.dof)
            n_dof = config.num_steps // config.log_dof_every
            dof_step = jnp.arange(1, n_dof + 1, dtype=jnp.int32) * config.log_dof_every
        else:
            dof, dof_step = None, None
        # (blocks, eval_every, ...) -> (num_steps, ...).
        trace = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), chunk.trace)
        return TrainResult(
            params=full(state.net, arr),
            best_params=full(state.best_net, arr),
            best_step=state.best_step,
            best_val_nll=state.best_val_nll,
            metrics=Metrics(steps, chunk.train_loss, chunk.val_nll),
            dof_step=dof_step,
            dof=dof,
            trace=trace,
        )

    return _Program(config, policy, arrays, init, sample, update, record, validate, finish)


def make_train(config: TrainConfig, data, *,
               trace_steps: bool = False) -> Callable[[jax.Array], TrainResult]:
    """Build ``train(key) -> TrainResult``: a pure function, jit- and vmap-able over keys.

    ``trace_steps=True`` also records a :class:`StepTrace` of every step in ``result.trace``:
    the mini-batch's deviation-flagged and amateur pair counts (``data.deviation`` and
    ``data.is_amateur`` needed) and, for t-Adam / At-Adam, each leaf's Student-t weight and dof
    factor. It costs a few small reductions and ``num_steps`` records per model; the training
    itself is unchanged (on the CPU the same parameters bit for bit, as the tests check). Off by
    default.

    ``data`` is any object with numpy-like ``obs (N, ds)``, ``actions (N, da)``, ``val_obs`` and
    ``val_actions`` (e.g. ``atmom.bc.data.TrainingMix``). Typical use::

        train = jax.jit(jax.vmap(make_train(config, mix)))
        result = train(seed_keys(range(1, 11)))   # ten models, one compiled program
    """
    prog = _program(config, data, trace_steps=trace_steps)
    n_blocks = config.num_steps // config.eval_every
    arrays = prog.arrays

    def train(key: jax.Array) -> TrainResult:
        state, chunk = prog.run_blocks(prog.init(key), arrays, n_blocks)
        return prog.finish(state, chunk, arrays)

    return train


_LOOP_FIELDS = ("num_steps", "eval_every", "log_dof_every")


def make_train_many(
    configs: Sequence[TrainConfig], data, *, trace_steps: bool = False
) -> Callable[[jax.Array], tuple[TrainResult, ...]]:
    """Build ``train(key) -> (TrainResult, ...)``: several configs trained in one ``lax.scan``.

    Every iteration steps one model of each config, so a comparison (e.g. the paper's four
    optimizers, ``[TrainConfig(optimizer=o, optimizer_kwargs=kw) for o, kw in ...]``) runs as one
    loop whose body holds
    the configs' independent work side by side; on a CPU the runtime overlaps it, where separate
    scans run one op at a time. The configs may differ in anything but ``num_steps``,
    ``eval_every`` and ``log_dof_every`` (optimizer, learning rate, batch size, noise, network),
    and all see the same ``key``, hence the same seeds. Result ``i`` equals
    ``make_train(configs[i], data)(key)`` to float rounding (the compiler may fuse the shared loop
    body differently; on a CPU the parameters come out bit-identical)::

        train = jax.jit(jax.vmap(make_train_many(configs, mix)))
        results = train(seed_keys(range(1, 11)))   # len(configs) results of ten models each

    ``trace_steps``: a :class:`StepTrace` per config, as in :func:`make_train`.
    """
    configs = tuple(configs) if isinstance(configs, Sequence) else configs
    if not isinstance(configs, tuple) or not configs:
        raise ValueError("configs must be a non-empty sequence of TrainConfig")
    for i, c in enumerate(configs):
        if not isinstance(c, TrainConfig):
            raise ValueError(f"configs[{i}] must be a TrainConfig, got {type(c).__name__}")
        for name in _LOOP_FIELDS:
            if getattr(c, name) != getattr(configs[0], name):
                raise ValueError(
                    f"configs must share {name}: configs[0] has {getattr(configs[0], name)}, "
                    f"configs[{i}] has {getattr(c, name)}"
                )
    dims = check_data(data)
    shared = _device_arrays(data)
    progs = tuple(_program(c, data, shared, trace_steps, dims=dims) for c in configs)
    n_blocks = configs[0].num_steps // configs[0].eval_every
    arrays = tuple(p.arrays for p in progs)

    def train(key: jax.Array) -> tuple[TrainResult, ...]:
        states = tuple(p.init(key) for p in progs)
        states, chunks = _run_blocks(progs, states, arrays, n_blocks, share_batches=True)
        return tuple(
            p.finish(s, c, a) for p, s, c, a in zip(progs, states, chunks, arrays, strict=True)
        )

    return train
