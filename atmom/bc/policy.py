"""The imitator: a Gaussian MLP policy, its negative log-likelihood loss, and ``act``.

The paper's BC network (Ilboudo, Kobayashi, Sugimoto, IROS 2021): five hidden Linear layers of
100 units, each followed by LayerNorm and ReLU, and a linear head giving the mean ``mu(s)`` and
the diagonal log standard deviation of ``pi(a | s) = N(a; mu(s), diag(sigma(s)^2))``, with
``log sigma = l_min + (l_max - l_min) * (tanh(z) + 1) / 2`` inside ``[l_min, l_max]``. The loss:

    NLL = 1/B sum_b sum_j [ (a_bj - mu_bj)^2 / (2 sigma_bj^2) + log sigma_bj + log(2 pi) / 2 ].

Observations are standardised with training-set statistics that travel with the parameters,
``params = {"net": <flax params>, "obs_mean": (ds,), "obs_std": (ds,)}``; only ``params["net"]``
is given to an optimizer.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from atmom._extras import needs_extra

with needs_extra("bc", __name__):
    import flax.linen as nn

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
# A state dimension whose training spread is below this is (nearly) constant: dividing by its tiny
# std would blow up any noise or drift at test time, so it is only centred (std set to 1).
_MIN_STD = 1e-6


class GaussianMLP(nn.Module):
    """Linear -> LayerNorm -> ReLU blocks, then a head producing ``(mean, log_std)``."""

    hidden_sizes: Sequence[int]
    action_dim: int
    log_std_min: float
    log_std_max: float

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        for width in self.hidden_sizes:
            x = nn.Dense(width)(x)
            x = nn.relu(nn.LayerNorm()(x))
        out = nn.Dense(2 * self.action_dim)(x)
        mean, raw_log_std = jnp.split(out, 2, axis=-1)
        span = self.log_std_max - self.log_std_min
        log_std = self.log_std_min + 0.5 * span * (jnp.tanh(raw_log_std) + 1.0)
        return mean, log_std


def normalization_stats(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and std of training observations ``(N, ds)`` as float32 arrays."""
    obs = np.asarray(obs, dtype=np.float64)
    if obs.ndim != 2 or obs.shape[0] == 0:
        raise ValueError(f"observations must be a non-empty (N, ds) array, got shape {obs.shape}")
    mean, std = obs.mean(axis=0), obs.std(axis=0)
    return mean.astype(np.float32), np.where(std < _MIN_STD, 1.0, std).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class Policy:
    """A Gaussian MLP policy over ``action_dim`` actions from ``obs_dim`` observations; its methods
    are pure functions of ``params`` on one observation ``(ds,)`` or a batch ``(..., ds)``."""

    obs_dim: int
    action_dim: int
    hidden_sizes: tuple[int, ...] = (100,) * 5
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    def __post_init__(self):
        if self.obs_dim < 1 or self.action_dim < 1:
            raise ValueError(f"obs_dim and action_dim must be >= 1, got {self.obs_dim} and "
                             f"{self.action_dim}")
        object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
        sizes = self.hidden_sizes
        if not sizes or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in sizes):
            raise ValueError(f"hidden_sizes must be non-empty positive ints, got {sizes}")
        if not self.log_std_min < self.log_std_max:
            raise ValueError(f"need log_std_min < log_std_max, got {self.log_std_min} >= "
                             f"{self.log_std_max}")

    @property
    def module(self) -> GaussianMLP:
        return GaussianMLP(self.hidden_sizes, self.action_dim, self.log_std_min, self.log_std_max)

    def init_net(self, key: jax.Array) -> dict:
        """Fresh network parameters (flax's default initialisers)."""
        return self.module.init(key, jnp.zeros((self.obs_dim,), jnp.float32))["params"]

    def init(self, key: jax.Array, obs_mean=None, obs_std=None) -> dict:
        """Full policy parameters; statistics default to identity normalisation."""
        mean = jnp.zeros(self.obs_dim) if obs_mean is None else jnp.asarray(obs_mean)
        std = jnp.ones(self.obs_dim) if obs_std is None else jnp.asarray(obs_std)
        if mean.shape != (self.obs_dim,) or std.shape != (self.obs_dim,):
            raise ValueError(f"obs_mean/obs_std must have shape ({self.obs_dim},), got "
                             f"{mean.shape}, {std.shape}")
        return {"net": self.init_net(key), "obs_mean": mean, "obs_std": std}

    def normalize(self, params: dict, obs: jax.Array) -> jax.Array:
        return (obs - params["obs_mean"]) / params["obs_std"]

    def distribution(self, params: dict, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(mean, log_std)`` of the action distribution at raw observations ``obs``."""
        self._check_obs(obs)
        return self.module.apply({"params": params["net"]}, self.normalize(params, obs))

    def nll(self, params: dict, obs: jax.Array, actions: jax.Array,
            weights: jax.Array | None = None) -> jax.Array:
        """Mean over the batch of the per-sample negative log-likelihood of ``actions``; with
        ``weights`` (one per sample) the mean of each sample's NLL times its weight."""
        mean, log_std = self.distribution(params, obs)
        per_sample = gaussian_nll(mean, log_std, actions)
        if weights is not None:
            per_sample = weights * per_sample
        return jnp.mean(per_sample)

    def act(self, params: dict, obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        """The mean action, or a sample from the Gaussian when ``key`` is given."""
        mean, log_std = self.distribution(params, obs)
        if key is None:
            return mean
        return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)

    def _check_obs(self, obs) -> None:
        if obs.ndim < 1 or obs.shape[-1] != self.obs_dim:
            raise ValueError(f"observations must end in dimension {self.obs_dim}, got shape "
                             f"{obs.shape}")


def gaussian_nll(mean: jax.Array, log_std: jax.Array, actions: jax.Array) -> jax.Array:
    """Per-sample NLL of ``actions`` under ``N(mean, diag(exp(log_std)^2))``, summed over the last
    axis."""
    z = (actions - mean) * jnp.exp(-log_std)
    return jnp.sum(0.5 * z * z + log_std + _HALF_LOG_2PI, axis=-1)
