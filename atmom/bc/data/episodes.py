"""Demonstrations in memory: :class:`Episode` and :class:`Dataset` with their validation, the
named splits (:func:`make_masks`), and :func:`from_arrays`, which cuts flat arrays into episodes.
No file input or output here (that is :mod:`atmom.bc.data.hdf5` and :mod:`atmom.bc.data.robomimic`),
so nothing of it needs h5py.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

OPERATORS = ("expert", "amateur")
MASK_KEYS = ("expert", "amateur", "train_expert", "valid_expert")
# The task facts a dataset's metadata may carry, checked against its episodes (task_facts):
# obs_dim, action_dim; obs_keys, the observation's named slices [[name, width], ...] in order;
# action_low, action_high (finite) and obs_low, obs_high (null: unbounded), per component.
FACT_KEYS = ("obs_dim", "action_dim", "obs_keys", "action_low", "action_high", "obs_low",
             "obs_high")
# The facts of the tasks an application registers, under their full and short names, with
# "task" the full name (envs fills it): this package names no task of its own.
TASK_FACTS: dict[str, Mapping[str, Any]] = {}
# Larger magnitudes square to inf in float32 (sqrt of its max, 1.8e19), so normalisation statistics
# and the network's LayerNorm would overflow on them.
MAX_ABS_VALUE = float(np.sqrt(np.finfo(np.float32).max))


class DatasetError(ValueError):
    """A dataset file or its contents are invalid (corrupt, wrong schema, wrong task, ...)."""


def check_values(what: str, x) -> None:
    """One-line :class:`DatasetError` unless ``x`` holds real numbers, at least one per row, all
    finite and within :data:`MAX_ABS_VALUE` (checked before any float32 cast, which would turn
    1e39 into inf or drop an imaginary part); ``what`` names ``x`` in the message."""
    x = np.asarray(x)
    if x.dtype == bool or not np.issubdtype(x.dtype, np.number) or np.iscomplexobj(x):
        raise DatasetError(f"{what} must be real numbers, got {x.dtype}")
    if x.size == 0:
        raise DatasetError(f"{what} is empty (shape {x.shape})")
    if not np.all(np.isfinite(x)):
        raise DatasetError(f"{what} has non-finite (NaN or infinite) values")
    big = float(np.max(np.abs(x)))
    if big > MAX_ABS_VALUE:
        raise DatasetError(f"{what} reach magnitude {big:.3g}, beyond {MAX_ABS_VALUE:.3g} "
                           "(float32 squares overflow)")


@dataclasses.dataclass(frozen=True)
class Episode:
    """One demonstration: ``T`` steps of observation, action and deviation flag; optional
    ``states`` (simulator state, for analysis), ``rewards`` (T,) and ``next_obs`` (T, ds), the
    observation after each step (robomimic's loaders want ``next_obs``, Minari needs both)."""

    obs: np.ndarray
    actions: np.ndarray
    deviation: np.ndarray
    success: bool
    operator: str
    states: np.ndarray | None = None
    rewards: np.ndarray | None = None
    next_obs: np.ndarray | None = None

    def __post_init__(self):
        for name in ("obs", "actions"):
            check_values(f"episode {name}", getattr(self, name))
        obs = np.asarray(self.obs, np.float32)
        actions = np.asarray(self.actions, np.float32)
        deviation = np.asarray(self.deviation, bool)
        if obs.ndim != 2 or actions.ndim != 2 or deviation.ndim != 1:
            raise DatasetError("episode arrays need shapes (T, ds), (T, da), (T,); got obs "
                               f"{obs.shape}, actions {actions.shape}, deviation {deviation.shape}")
        t = obs.shape[0]
        if t == 0:
            raise DatasetError("episode has no steps")
        if actions.shape[0] != t or deviation.shape[0] != t:
            raise DatasetError(f"episode arrays disagree on length: obs {t}, actions "
                               f"{actions.shape[0]}, deviation {deviation.shape[0]}")
        if self.operator not in OPERATORS:
            raise DatasetError(f"operator must be one of {OPERATORS}, got {self.operator!r}")
        for name, x in (("obs", obs), ("actions", actions), ("deviation", deviation),
                        ("success", bool(self.success))):
            object.__setattr__(self, name, x)
        for name, want in (("states", None), ("rewards", (t,)), ("next_obs", obs.shape)):
            x = getattr(self, name)
            if x is None:
                continue
            if want:  # states are for analysis only: their values are not checked
                check_values(f"episode {name}", x)
            x = np.asarray(x, np.float32)
            if (x.shape != want) if want else (x.ndim != 2 or x.shape[0] != t):
                raise DatasetError(f"{name} must have shape {want or f'({t}, dq)'}, got {x.shape}")
            object.__setattr__(self, name, x)

    @property
    def num_samples(self) -> int:
        return int(self.obs.shape[0])


@dataclasses.dataclass(frozen=True)
class Dataset:
    """A dataset in memory: its task, metadata, episodes (file order) and named splits
    (``masks[key]``: indices into ``episodes``)."""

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
        raise DatasetError(f"n_valid_expert={n_valid_expert} must be in [0, {len(expert)}] (expert "
                           "episodes)")
    n_train = len(expert) - n_valid_expert
    return {"expert": expert, "amateur": amateur, "train_expert": expert[:n_train],
            "valid_expert": expert[n_train:]}


def task_name(task: str) -> str:
    """The full name of a registered task's short name (:data:`TASK_FACTS`), else ``task``."""
    facts = TASK_FACTS.get(task) if isinstance(task, str) else None
    return facts["task"] if facts else task


def _check_shapes(episodes: Sequence[Episode], prefix: str = "") -> tuple[int, int]:
    """The episodes' (obs, action) dims, which every episode shares."""
    if not episodes:
        raise DatasetError(f"{prefix}a dataset needs at least one episode")
    ds, da = episodes[0].obs.shape[1], episodes[0].actions.shape[1]
    for i, e in enumerate(episodes):
        if e.obs.shape[1] != ds or e.actions.shape[1] != da:
            raise DatasetError(f"{prefix}episode {i} has obs/action dims "
                               f"{e.obs.shape[1]}/{e.actions.shape[1]}, episode 0 has {ds}/{da}")
    # A file either has a field for every episode or for none, so that a loader asking for it
    # (robomimic's next_obs, Minari's rewards) works on every demo.
    for field in ("rewards", "next_obs"):
        have = [getattr(e, field) is not None for e in episodes]
        if any(have) and not all(have):
            raise DatasetError(f"{prefix}episode {have.index(not have[0])} "
                               f"{'lacks' if have[0] else 'has'} {field}, episode 0 "
                               f"{'has' if have[0] else 'lacks'} it (all episodes or none)")
    return ds, da


def _check_obs_keys(obs_keys, obs_dim: int, prefix: str) -> list[list]:
    try:
        keys = [[str(k), int(w)] for k, w in obs_keys]
    except (TypeError, ValueError):
        raise DatasetError(f"{prefix}obs_keys must be (name, width) pairs, got "
                           f"{obs_keys!r}") from None
    names = [k for k, _ in keys]
    if not keys or len(set(names)) != len(names) or any(not k or "/" in k for k in names):
        raise DatasetError(f"{prefix}obs_keys need distinct non-empty names without '/', "
                           f"got {names}")
    if any(w < 1 for _, w in keys) or sum(w for _, w in keys) != obs_dim:
        raise DatasetError(f"{prefix}obs_keys widths {[w for _, w in keys]} must be positive "
                           f"and add up to the observation dim {obs_dim}")
    return keys


def _check_bounds(facts, kind: str, n: int, arrays, prefix: str) -> None:
    """``arrays`` (episode index, (T, n) array) lie within the facts' ``<kind>_low/high``
    (``None``: unbounded, observations only), compared in float32, the data's precision."""
    if f"{kind}_low" not in facts and f"{kind}_high" not in facts:
        return
    try:
        lo, hi = (np.array([s * np.inf if v is None else v for v in facts.get(f"{kind}_{end}")],
                           np.float32) for s, end in ((-1, "low"), (1, "high")))
    except (TypeError, ValueError):
        lo = hi = np.zeros(0)
    if lo.shape != (n,) or hi.shape != (n,) or not np.all(lo <= hi) or (
            kind == "action" and not np.isfinite([lo, hi]).all()):
        raise DatasetError(f"{prefix}{kind}_low/{kind}_high must be {n} bounds with low <= high"
                           f"{'' if kind == 'obs' else ', finite'}")
    for i, x in arrays:
        if np.any(out := (x < lo) | (x > hi)):
            t, j = np.argwhere(out)[0]
            raise DatasetError(f"{prefix}episode {i} has {kind} component {j} = {x[t, j]:.6g} at "
                               f"step {t}, outside its bounds [{lo[j]:.6g}, {hi[j]:.6g}]")


def _plain(x):
    """``x`` as JSON gives it back (tuples become lists; 4 == 4.0 still), to compare facts."""
    return json.loads(json.dumps(x))


def task_facts(episodes: Sequence[Episode], task: str, metadata: Mapping[str, Any],
               where: str = "", obs_keys=None) -> dict[str, Any]:
    """The task facts (:data:`FACT_KEYS`) of a dataset, checked against its ``episodes``: the
    metadata's and those of ``task`` where it is registered (:data:`TASK_FACTS`), which must
    agree, else the episodes' (their dims; ``obs_keys``, the layout the data came in, else one
    key ``obs``). Any disagreement is a one-line :class:`DatasetError` (prefixed by ``where``).
    """
    prefix = f"{where}: " if where else ""
    ds, da = _check_shapes(episodes, prefix)
    facts = {k: metadata[k] for k in FACT_KEYS if k in metadata}
    for k, v in TASK_FACTS.get(task, {}).items():
        if k in FACT_KEYS and _plain(facts.setdefault(k, v)) != _plain(v):
            raise DatasetError(f"{prefix}metadata {k} {facts[k]} disagrees with task {task}'s {v}")
    want = facts.setdefault("obs_dim", ds), facts.setdefault("action_dim", da)
    if want != (ds, da):
        raise DatasetError(f"{prefix}episodes have obs/action dims {ds}/{da}, task {task} has "
                           f"{want[0]}/{want[1]}")
    keys = facts.setdefault("obs_keys", obs_keys or [["obs", ds]])
    if obs_keys is not None and _plain(keys) != _plain(obs_keys):
        raise DatasetError(f"{prefix}obs keys {obs_keys} differ from the task facts' {keys}")
    facts["obs_keys"] = _check_obs_keys(keys, ds, prefix)
    _check_bounds(facts, "action", da, [(i, e.actions) for i, e in enumerate(episodes)], prefix)
    _check_bounds(facts, "obs", ds, [(i, x) for i, e in enumerate(episodes)
                                     for x in (e.obs, e.next_obs) if x is not None], prefix)
    return facts


def from_arrays(obs, actions, episode_lengths: Sequence[int], *, n_valid_expert: int = 0,
                amateur: Sequence[bool] | None = None, task: str = "custom",
                metadata: Mapping[str, Any] | None = None) -> Dataset:
    """A :class:`Dataset` from flat arrays: ``obs (N, ds)``, ``actions (N, da)``, cut into
    consecutive episodes of ``episode_lengths`` steps (adding up to ``N``). ``amateur[i]`` marks
    episode ``i`` as an amateur's (default: all expert); the last ``n_valid_expert`` expert
    episodes validate. Deviation flags are all False (unknown), ``success`` True."""
    obs, actions = np.asarray(obs), np.asarray(actions)
    lengths = [int(n) for n in episode_lengths]
    if obs.ndim != 2 or actions.ndim != 2 or obs.shape[0] != actions.shape[0]:
        raise DatasetError("obs and actions must be (N, ds) and (N, da) with the same N, got "
                           f"{obs.shape} and {actions.shape}")
    if any(n < 1 for n in lengths) or sum(lengths) != obs.shape[0]:
        raise DatasetError(f"episode_lengths must be positive and add up to {obs.shape[0]} (the "
                           f"number of steps), got {sum(lengths)} in {len(lengths)} episodes")
    flags = [False] * len(lengths) if amateur is None else [bool(a) for a in amateur]
    if len(flags) != len(lengths):
        raise DatasetError(f"amateur has {len(flags)} flags for {len(lengths)} episodes")
    starts = np.cumsum([0, *lengths])
    episodes = tuple(Episode(obs=obs[a:b], actions=actions[a:b], deviation=np.zeros(b - a, bool),
                             success=True, operator="amateur" if flag else "expert")
                     for a, b, flag in zip(starts[:-1], starts[1:], flags, strict=True))
    task = task_name(task)
    registered = TASK_FACTS.get(task, {})
    meta = {"task": task, **{k: v for k, v in registered.items() if k in FACT_KEYS},
            **(dict(metadata) if metadata else {})}
    task_facts(episodes, task, meta)
    return Dataset(task=task, metadata=meta, episodes=episodes,
                   masks=make_masks(episodes, n_valid_expert))
