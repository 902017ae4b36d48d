"""A dataset as the trainer takes it: checked, float32 device arrays with the training set's
normalisation statistics (:class:`TrainArrays`, from :func:`train_arrays`), and its fingerprint.

``atmom.bc.train.make_train_fn(config, dims)`` returns ``train(key, arrays)``: the data are an
argument of the compiled program, so every dataset of the same shapes runs the same program.
"""

from __future__ import annotations

import hashlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from atmom.bc.data.episodes import check_values
from atmom.bc.policy import normalization_stats


class TrainArrays(NamedTuple):
    """A dataset as ``train(key, arrays)`` takes it (:func:`train_arrays` makes one): float32
    training and validation pairs and the training set's normalisation statistics."""

    obs: jax.Array  # (N, ds)
    actions: jax.Array  # (N, da)
    val_obs: jax.Array
    val_actions: jax.Array
    obs_mean: jax.Array  # (ds,)
    obs_std: jax.Array
    # Per-sample weights (N,) of the training NLL, or None for the plain mean (atmom.bc.bcnd).
    weights: jax.Array | None = None
    # The pairs' bool flags (N,) that step traces count; only with trace_steps.
    deviation: jax.Array | None = None
    is_amateur: jax.Array | None = None
    # Per-pair weights (n_val,) of the validation NLL (0: a padding pair), or None for the plain
    # mean: datasets whose validation sets differ in size then share one compiled program.
    val_weights: jax.Array | None = None


def check_data(data) -> tuple[int, int]:
    """Validate a dataset (any object with ``obs``, ``actions``, ``val_obs``, ``val_actions``);
    returns ``(obs_dim, action_dim)``; a one-line ``ValueError`` names the first problem."""
    arrays = {}
    for name in ("obs", "actions", "val_obs", "val_actions"):
        if not hasattr(data, name):
            raise ValueError(f"data has no attribute {name!r}")
        x = np.asarray(getattr(data, name))
        if x.ndim != 2:
            raise ValueError(f"data.{name} must be 2-D (N, dim), got shape {x.shape}")
        # Real, finite, not empty, within MAX_ABS_VALUE (1e20 actions squared overflow float32).
        check_values(f"data.{name}", x)
        arrays[name] = x
    for a, b, axis, what in (("obs", "actions", 0, "length"), ("val_obs", "val_actions", 0,
                             "length"), ("obs", "val_obs", 1, "dimension"),
                             ("actions", "val_actions", 1, "dimension")):
        if arrays[a].shape[axis] != arrays[b].shape[axis]:
            raise ValueError(f"data.{a} and data.{b} differ in {what}: {arrays[a].shape[axis]} "
                             f"vs {arrays[b].shape[axis]}")
    return arrays["obs"].shape[1], arrays["actions"].shape[1]


def train_arrays(data, *, trace: bool = False) -> TrainArrays:
    """``data`` checked (:func:`check_data`) as :class:`TrainArrays`; ``trace`` adds the flags
    ``data.deviation`` and ``data.is_amateur`` that step traces count."""
    check_data(data)
    obs_mean, obs_std = normalization_stats(data.obs)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    flags = {n: jnp.asarray(_pair_flags(data, n)) for n in ("deviation", "is_amateur")} if trace \
        else {}
    return TrainArrays(f32(data.obs), f32(data.actions), f32(data.val_obs), f32(data.val_actions),
                       jnp.asarray(obs_mean), jnp.asarray(obs_std), **flags)


def _pair_flags(data, name: str) -> np.ndarray:
    """``data.<name>`` as a bool vector with one entry per training pair (for step traces)."""
    if not hasattr(data, name):
        raise ValueError(f"trace_steps needs data.{name} (one flag per training pair, as a "
                         "atmom.bc.data.TrainingMix has)")
    flags = np.asarray(getattr(data, name))
    n = np.shape(data.obs)[0]
    if flags.shape != (n,) or flags.dtype != bool:
        raise ValueError(f"data.{name} must be bools of shape ({n},), got {flags.dtype} "
                         f"{flags.shape}")
    return flags


def dims_of(arrays: TrainArrays) -> tuple[int, int]:
    """``(obs_dim, action_dim)`` of a dataset's arrays (stacked ones too)."""
    return arrays.obs.shape[-1], arrays.actions.shape[-1]


def data_fingerprint(data) -> str:
    """SHA-256 over the dataset's four arrays (shapes, dtypes and bytes)."""
    h = hashlib.sha256()
    for name in ("obs", "actions", "val_obs", "val_actions"):
        x = np.ascontiguousarray(np.asarray(getattr(data, name), np.float32))
        h.update(f"{name}{x.shape}".encode())
        h.update(x.tobytes())
    return h.hexdigest()


