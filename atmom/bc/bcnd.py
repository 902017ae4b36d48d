r"""BCND-style iterative reweighting: a label-free robust-BC baseline that is not an optimizer.

Behavioral cloning from noisy demonstrations (Sasaki & Yamashina, ICLR 2021): round
:math:`r = 0, \dots, R-1` trains a fresh policy :math:`\pi_r` on the weighted NLL

.. math::

    L_r(\theta) = \frac{1}{B} \sum_b \omega^{(r)}_{i_b}\,
        \bigl(-\log \pi_\theta(a_{i_b} \mid \tilde s_{i_b})\bigr), \qquad
    \omega^{(0)} \equiv 1, \qquad
    \omega^{(r+1)}_i = N \frac{\pi_r(a_i \mid s_i)}{\sum_j \pi_r(a_j \mid s_j)}

(weights of mean 1, from log-likelihoods with a log-sum-exp; :math:`\pi_r` is the round's best
policy by validation NLL, on the clean observations). Each round is :mod:`atmom.bc.train`'s own
loop with per-sample weights on its NLL. On purpose one policy per round and seed instead of the
paper's ensemble of :math:`K`, and a fixed number of rounds (``docs/beyond.md``, "BCND").

Reference:
    Sasaki, Yamashina, "Behavioral cloning from noisy demonstrations", ICLR 2021.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from atmom.bc.arrays import TrainArrays, dims_of, train_arrays
from atmom.bc.policy import gaussian_nll
from atmom.bc.step import StepFn
from atmom.bc.train import TrainConfig, _program, seed_keys


@dataclasses.dataclass(frozen=True)
class BCNDConfig:
    """BCND: ``rounds`` (>= 1) policies trained in sequence, each with the BC settings of
    ``train`` (but ``chunk_size``: each round is one scan, and the dof trace); round 0 is plain
    BC."""

    rounds: int = 3
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)

    def __post_init__(self):
        if isinstance(self.rounds, bool) or not isinstance(self.rounds, int | np.integer):
            raise ValueError(f"rounds must be an int, got {self.rounds!r}")
        if self.rounds < 1:
            raise ValueError(f"rounds must be >= 1, got {self.rounds}")
        if not isinstance(self.train, TrainConfig):
            raise ValueError(f"train must be an atmom.bc.train.TrainConfig, got "
                             f"{type(self.train).__name__}")

    def to_dict(self) -> dict[str, Any]:
        return {"rounds": int(self.rounds), "train": self.train.to_dict()}


class BCNDResult(NamedTuple):
    """Output of ``train(key)`` (with a leading seed axis from :func:`fit_bcnd`).

    Attributes:
        params, best_params: the last round's final parameters and those of lowest validation NLL.
        best_val_nll: per round, the best validation NLL, ``(rounds,)``.
        weights: the sample weights each round trained with, ``(rounds, N)``; row 0 is all ones.
        next_weights: the weights the last round's best policy gives, ``(N,)``.
        ess: effective sample size fraction :math:`(\\sum\\omega)^2 / (N \\sum \\omega^2)` of each
            row of ``weights``, ``(rounds,)``.
        val_nll: validation NLL every ``eval_every`` steps, ``(rounds, num_steps // eval_every)``.
    """

    params: Any
    best_params: Any
    best_val_nll: jax.Array
    weights: jax.Array
    next_weights: jax.Array
    ess: jax.Array
    val_nll: jax.Array


def normalized_weights(log_lik: jax.Array) -> jax.Array:
    """:math:`N \\operatorname{softmax}(\\log \\pi)`: the likelihoods scaled to mean 1."""
    n = log_lik.shape[0]
    return jnp.exp(log_lik - jax.nn.logsumexp(log_lik) + jnp.log(n)).astype(jnp.float32)


def make_train_fn(config: BCNDConfig, dims: tuple[int, int], *, step: StepFn | None = None
                  ) -> Callable[[jax.Array, TrainArrays], BCNDResult]:
    """Build ``train(key, arrays) -> BCNDResult`` for data of ``dims = (obs_dim, action_dim)``
    (``atmom.bc.arrays.train_arrays``): all rounds in one pure, jit/vmap-able function; ``step``
    replaces the built-in optimizer step, as in ``atmom.bc.train.make_train``."""
    if not isinstance(config, BCNDConfig):
        raise ValueError(f"config must be a BCNDConfig, got {type(config).__name__}")
    tc = config.train
    prog = _program(tc, dims, step)
    n_blocks = tc.num_steps // tc.eval_every

    def log_likelihood(params, arrays):
        # tc.val_batch_size samples per vmapped forward pass bound the memory.
        def one(sample):
            mean, log_std = prog.policy.distribution(params, sample[0])
            return -gaussian_nll(mean, log_std, sample[1])

        return jax.lax.map(one, (arrays.obs, arrays.actions), batch_size=tc.val_batch_size)

    def one_round(key, arrays, weights):
        # atmom.bc.train's loop (sampling, noise, step, validation, best-model selection) on the
        # weighted NLL; the round's best policy gives the next weights, on the clean observations.
        state, chunk = prog.run_blocks(prog.init(key), arrays._replace(weights=weights),
                                       n_blocks)
        result = prog.finish(state, chunk, arrays)
        next_weights = normalized_weights(log_likelihood(result.best_params, arrays))
        return (result.params, result.best_params, result.best_val_nll, result.metrics.val_nll,
                next_weights)

    def train(key: jax.Array, arrays: TrainArrays) -> BCNDResult:
        n = arrays.obs.shape[0]

        def round_body(weights, r):
            out = one_round(jax.random.fold_in(key, r), arrays, weights)
            return out[-1], (*out[:-1], weights)

        last_w, (params, bests, best_nll, curves, used) = jax.lax.scan(
            round_body, jnp.ones((n,), jnp.float32), jnp.arange(config.rounds))
        ess = jnp.sum(used, axis=1) ** 2 / (n * jnp.sum(used * used, axis=1))
        last = lambda tree: jax.tree.map(lambda x: x[-1], tree)
        return BCNDResult(params=last(params), best_params=last(bests), best_val_nll=best_nll,
                          weights=used, next_weights=last_w, ess=ess, val_nll=curves)

    return train


def make_train(config: BCNDConfig, data, *, step: StepFn | None = None
               ) -> Callable[[jax.Array], BCNDResult]:
    """Build ``train(key) -> BCNDResult`` on ``data``: any object with ``obs (N, ds)``,
    ``actions (N, da)``, ``val_obs``, ``val_actions`` (e.g. ``atmom.bc.data.TrainingMix``),
    validated by ``atmom.bc.arrays.check_data``."""
    arrays = train_arrays(data)
    train_on = make_train_fn(config, dims_of(arrays), step=step)
    return lambda key: train_on(key, arrays)


@functools.lru_cache(maxsize=16)
def _compiled(config: BCNDConfig, dims: tuple[int, int], step) -> Callable:
    return jax.jit(jax.vmap(make_train_fn(config, dims, step=step), in_axes=(0, None)))


def fit_bcnd(config: BCNDConfig, data, seeds: Sequence[int], *,
             step: StepFn | None = None) -> BCNDResult:
    """One BCND run per integer seed, jitted and vmapped; keys from ``atmom.bc.train.seed_keys``
    (so seed ``s`` here and in ``atmom.bc.fit.fit`` start from the same root key). The compiled
    program of a recent call serves every dataset of the same shapes."""
    keys = seed_keys(seeds)
    arrays = train_arrays(data)
    try:
        train = _compiled(config, dims_of(arrays), step)
    except TypeError:  # a config that cannot be hashed (a custom transformation's state)
        train = _compiled.__wrapped__(config, dims_of(arrays), step)
    return train(keys, arrays)
