"""Demonstrations in memory: :class:`Episode` and :class:`Dataset` with their validation, the
named splits (:func:`make_masks`), and :func:`from_arrays`, which cuts flat arrays into episodes.
No file input or output here (that is :mod:`atmom.bc.data.hdf5` and :mod:`atmom.bc.data.robomimic`),
so nothing of it needs h5py.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

OPERATORS = ("expert", "amateur")
MASK_KEYS = ("expert", "amateur", "train_expert", "valid_expert")
# (observation, action) dims of the project's tasks (envs' observation_size, action_size; a test
# keeps them equal), so that a file is checked against its task without importing the physics.
TASK_DIMS = {"qbchain_pick_drop": (12, 4), "dclaw_turn": (27, 9)}
# The CLIs' short task names (envs.ALIASES).
TASK_ALIASES = {"qbchain": "qbchain_pick_drop", "dclaw": "dclaw_turn"}
# Larger magnitudes square to inf in float32 (sqrt of its max, 1.8e19), so normalisation statistics
# and the network's LayerNorm would overflow on them.
MAX_ABS_VALUE = float(np.sqrt(np.finfo(np.float32).max))


class DatasetError(ValueError):
    """A dataset file or its contents are invalid (corrupt, wrong schema, wrong task, ...)."""


def _check_values(name: str, x: np.ndarray) -> None:
    if not np.all(np.isfinite(x)):
        raise DatasetError(f"episode has non-finite {name}")
    big = float(np.max(np.abs(x)))
    if big > MAX_ABS_VALUE:
        raise DatasetError(
            f"episode {name} reach magnitude {big:.3g}, beyond {MAX_ABS_VALUE:.3g} "
            "(float32 squares overflow)"
        )


@dataclasses.dataclass(frozen=True)
class Episode:
    """One demonstration: ``T`` steps of observation, action and deviation flag.

    ``states`` is optional simulator state for analysis (figures); learners never need it.
    ``rewards`` (T,) and ``next_obs`` (T, ds), the observation after each step, are optional too:
    robomimic's loaders want ``next_obs`` by default, Minari's format needs both.
    """

    obs: np.ndarray
    actions: np.ndarray
    deviation: np.ndarray
    success: bool
    operator: str
    states: np.ndarray | None = None
    rewards: np.ndarray | None = None
    next_obs: np.ndarray | None = None

    def __post_init__(self):
        obs = np.asarray(self.obs, np.float32)
        actions = np.asarray(self.actions, np.float32)
        deviation = np.asarray(self.deviation, bool)
        if obs.ndim != 2 or actions.ndim != 2 or deviation.ndim != 1:
            raise DatasetError(
                f"episode arrays need shapes (T, ds), (T, da), (T,); got obs {obs.shape}, "
                f"actions {actions.shape}, deviation {deviation.shape}"
            )
        t = obs.shape[0]
        if t == 0:
            raise DatasetError("episode has no steps")
        if actions.shape[0] != t or deviation.shape[0] != t:
            raise DatasetError(
                f"episode arrays disagree on length: obs {t}, actions {actions.shape[0]}, "
                f"deviation {deviation.shape[0]}"
            )
        if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(actions))):
            raise DatasetError("episode has non-finite observations or actions")
        for name, x in (("obs", obs), ("actions", actions)):
            _check_values(name, x)
        if self.operator not in OPERATORS:
            raise DatasetError(f"operator must be one of {OPERATORS}, got {self.operator!r}")
        object.__setattr__(self, "obs", obs)
        object.__setattr__(self, "actions", actions)
        object.__setattr__(self, "deviation", deviation)
        object.__setattr__(self, "success", bool(self.success))
        if self.states is not None:
            states = np.asarray(self.states, np.float32)
            if states.ndim != 2 or states.shape[0] != t:
                raise DatasetError(f"states must have shape ({t}, dq), got {states.shape}")
            object.__setattr__(self, "states", states)
        if self.rewards is not None:
            rewards = np.asarray(self.rewards, np.float32)
            if rewards.shape != (t,):
                raise DatasetError(f"rewards must have shape ({t},), got {rewards.shape}")
            _check_values("rewards", rewards)
            object.__setattr__(self, "rewards", rewards)
        if self.next_obs is not None:
            next_obs = np.asarray(self.next_obs, np.float32)
            if next_obs.shape != obs.shape:
                raise DatasetError(f"next_obs must have shape {obs.shape}, got {next_obs.shape}")
            _check_values("next_obs", next_obs)
            object.__setattr__(self, "next_obs", next_obs)

    @property
    def num_samples(self) -> int:
        return int(self.obs.shape[0])


@dataclasses.dataclass(frozen=True)
class Dataset:
    """A dataset in memory: its task, metadata, episodes (file order) and named splits.

    ``masks[key]`` holds episode indices into ``episodes``.
    """

    task: str
    metadata: Mapping[str, Any]
    episodes: tuple[Episode, ...]
    masks: Mapping[str, tuple[int, ...]]

    def split(self, key: str) -> tuple[Episode, ...]:
        if key not in self.masks:
            raise DatasetError(f"unknown split {key!r}; have {sorted(self.masks)}")
        return tuple(self.episodes[i] for i in self.masks[key])


def make_masks(episodes: Sequence[Episode], n_valid_expert: int) -> dict[str, tuple[int, ...]]:
    """The standard splits: the last ``n_valid_expert`` expert episodes validate, the rest train."""
    expert = tuple(i for i, e in enumerate(episodes) if e.operator == "expert")
    amateur = tuple(i for i, e in enumerate(episodes) if e.operator == "amateur")
    if not 0 <= n_valid_expert <= len(expert):
        raise DatasetError(
            f"n_valid_expert={n_valid_expert} must be in [0, {len(expert)}] (expert episodes)"
        )
    n_train = len(expert) - n_valid_expert
    return {
        "expert": expert,
        "amateur": amateur,
        "train_expert": expert[:n_train],
        "valid_expert": expert[n_train:],
    }


def canonical_task(task: str) -> str:
    """The full task name of ``task`` (the CLIs' short names are accepted)."""
    return TASK_ALIASES.get(task, task)


def _check_shapes(episodes: Sequence[Episode], where: str = "", task: str | None = None) -> None:
    prefix = f"{where}: " if where else ""
    if not episodes:
        raise DatasetError(f"{prefix}a dataset needs at least one episode")
    ds, da = episodes[0].obs.shape[1], episodes[0].actions.shape[1]
    for i, e in enumerate(episodes):
        if e.obs.shape[1] != ds or e.actions.shape[1] != da:
            raise DatasetError(
                f"{prefix}episode {i} has obs/action dims {e.obs.shape[1]}/{e.actions.shape[1]}, "
                f"episode 0 has {ds}/{da}"
            )
    want = TASK_DIMS.get(canonical_task(task)) if task is not None else None
    if want is not None and (ds, da) != want:
        raise DatasetError(
            f"{prefix}episodes have obs/action dims {ds}/{da}, task {task} has {want[0]}/{want[1]}"
        )
    # A file either has a field for every episode or for none, so that a loader asking for it
    # (robomimic's next_obs, Minari's rewards) works on every demo.
    for field in ("rewards", "next_obs"):
        have = [getattr(e, field) is not None for e in episodes]
        if any(have) and not all(have):
            raise DatasetError(
                f"{prefix}episode {have.index(not have[0])} "
                f"{'lacks' if have[0] else 'has'} {field}, episode 0 "
                f"{'has' if have[0] else 'lacks'} it (all episodes or none)"
            )


def from_arrays(
    obs,
    actions,
    episode_lengths: Sequence[int],
    *,
    n_valid_expert: int = 0,
    amateur: Sequence[bool] | None = None,
    task: str = "custom",
    metadata: Mapping[str, Any] | None = None,
) -> Dataset:
    """A :class:`Dataset` from flat arrays: ``obs (N, ds)``, ``actions (N, da)``, cut into
    consecutive episodes of ``episode_lengths`` steps (adding up to ``N``).

    ``amateur[i]`` marks episode ``i`` as an amateur's (default: all expert); the last
    ``n_valid_expert`` expert episodes form the validation split. Deviation flags are all False
    (unknown), ``success`` True. :func:`mix` then builds the training arrays, and :func:`write`
    saves the episodes in robomimic's layout.
    """
    obs, actions = np.asarray(obs), np.asarray(actions)
    lengths = [int(n) for n in episode_lengths]
    if obs.ndim != 2 or actions.ndim != 2 or obs.shape[0] != actions.shape[0]:
        raise DatasetError(
            f"obs and actions must be (N, ds) and (N, da) with the same N, got {obs.shape} "
            f"and {actions.shape}"
        )
    if any(n < 1 for n in lengths) or sum(lengths) != obs.shape[0]:
        raise DatasetError(
            f"episode_lengths must be positive and add up to {obs.shape[0]} (the number of "
            f"steps), got {sum(lengths)} in {len(lengths)} episodes"
        )
    flags = [False] * len(lengths) if amateur is None else [bool(a) for a in amateur]
    if len(flags) != len(lengths):
        raise DatasetError(f"amateur has {len(flags)} flags for {len(lengths)} episodes")
    starts = np.cumsum([0, *lengths])
    episodes = tuple(
        Episode(
            obs=obs[a:b],
            actions=actions[a:b],
            deviation=np.zeros(b - a, bool),
            success=True,
            operator="amateur" if flag else "expert",
        )
        for a, b, flag in zip(starts[:-1], starts[1:], flags, strict=True)
    )
    _check_shapes(episodes)
    meta = {"task": task, **(dict(metadata) if metadata else {})}
    return Dataset(task=task, metadata=meta, episodes=episodes,
                   masks=make_masks(episodes, n_valid_expert))
