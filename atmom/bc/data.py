"""The demonstration dataset: on-disk format, validation, and the training mix of an experiment.

A dataset is one HDF5 file in robomimic's layout, so robomimic's loaders (and plain ``h5py``) read
it without atmom::

    /                       attrs: schema_version (int 2), task (str), metadata (JSON str),
                            metadata_sha256 (hex str of the metadata's SHA-256)
    /data                   attrs: total (int, number of (s, a) pairs), num_episodes (int),
                            env_args (JSON str: env_name, type, env_kwargs),
                            obs_keys (JSON str: the obs key names in concatenation order)
    /data/demo_<i>/obs/<key>       float32 (T, w)   slice of the observation before step t
    /data/demo_<i>/next_obs/<key>  float32 (T, w)   optional: the observation after step t
    /data/demo_<i>/actions         float32 (T, da)  operator action at step t
    /data/demo_<i>/rewards         float32 (T,)     optional: the env's reward for step t
    /data/demo_<i>/dones           int64   (T,)     1 at the episode's last step, else 0
    /data/demo_<i>/deviation       bool    (T,)     step t was an amateur deviation
    /data/demo_<i>/states          float32 (T, dq)  optional: simulator state (qpos) before step t
                    attrs: num_samples (int T), success (bool), operator ("expert"|"amateur")
    /mask/<key>             bytes (n,)  demo names in the split: expert, amateur, train_expert,
                                        valid_expert, and robomimic's train (train_expert +
                                        amateur) and valid (= valid_expert)

The observation vector is split into named keys (:data:`OBS_KEYS` for the project's tasks, one key
``obs`` otherwise); reading concatenates them in the order of ``obs_keys``. Episodes are numbered in
the order they were written. ``metadata`` holds what made the file (task config, generator config,
seed, package version); this module only requires it to be JSON.

Schema version 1 (before robomimic's obs groups: ``obs`` one (T, ds) array, no ``env_args``,
``dones`` or ``train``/``valid`` masks) is still read. :func:`read_robomimic` reads any file in
robomimic's layout, e.g. one written by another tool.

Identical inputs give identical bytes: no timestamps are stored (``track_times=False``) and the
HDF5 format version is pinned, so "same seed → same file" can be checked with a hash. Arrays carry
Fletcher-32 checksums (chunked storage) and the format's metadata is checksummed, so damage is
detected on read.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from atmom._extras import needs_extra
from atmom._io import atomic_path
from atmom.cli import check_terminated

with needs_extra("bc", __name__):
    import h5py

SCHEMA_VERSION = 2
# Versions this reader understands (1: the flat ``obs`` array of the first format).
READABLE_VERSIONS = (1, 2)
OPERATORS = ("expert", "amateur")
MASK_KEYS = ("expert", "amateur", "train_expert", "valid_expert")
# robomimic's conventional split names (its ``train.hdf5_filter_key`` / validation filter key).
ROBOMIMIC_MASK_KEYS = ("train", "valid")
# Pinned so the bytes do not depend on the HDF5 library's default format version.
_LIBVER = ("v110", "v110")
# Fletcher-32 checksums on every array, so a damaged file fails to read instead of loading noise
# (the v110 format already checksums its metadata); no timestamps, so bytes are reproducible.
_DSET = {"track_times": False, "fletcher32": True}
# (observation, action) dims of the project's tasks (envs' observation_size, action_size; a test
# keeps them equal), so that a file is checked against its task without importing the physics.
TASK_DIMS = {"qbchain_pick_drop": (12, 4), "dclaw_turn": (27, 9)}
# The named slices of each task's observation vector, in order: (key, width). They follow the
# envs' ``_obs`` (envs/qbchain.py: qpos[:4], qvel[:4], actuator_force[:4]; envs/dclaw.py: the 9
# finger qpos and qvel, then target, cos, sin; valve angle, cos, sin; valve velocity; the success
# flag; the signed angle error). Kept here so this module needs no physics import.
OBS_KEYS = {
    "qbchain_pick_drop": (("joint_pos", 4), ("joint_vel", 4), ("actuator_force", 4)),
    "dclaw_turn": (
        ("joint_pos", 9),
        ("joint_vel", 9),
        ("valve_target", 3),
        ("valve_angle", 3),
        ("valve_vel", 1),
        ("valve_success", 1),
        ("angle_error", 1),
    ),
}
# robomimic's ``env_args["type"]`` for the project's tasks: MJX/Brax envs, none of robomimic's own
# env types, so robomimic trains on the file with rollouts off; ``envs.make(env_name,
# **env_kwargs)`` (or Brax's ``get_environment``) builds the env.
ENV_TYPE = "brax"
# The CLIs' short task names (envs.ALIASES).
TASK_ALIASES = {"qbchain": "qbchain_pick_drop", "dclaw": "dclaw_turn"}
# Larger magnitudes square to inf in float32 (sqrt of its max, 1.8e19), so normalisation statistics
# and the network's LayerNorm would overflow on them.
MAX_ABS_VALUE = float(np.sqrt(np.finfo(np.float32).max))
# How to make a file of the current version from an old one.
_REGENERATE = "regenerate it with `python -m envs.demos --task TASK --out PATH`"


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


def _demo_name(i: int) -> str:
    return f"demo_{i}"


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


def _robomimic_masks(masks: Mapping[str, tuple[int, ...]]) -> dict[str, tuple[int, ...]]:
    """robomimic's ``train`` (every demo a model may train on) and ``valid`` splits."""
    return {
        "train": tuple(sorted(masks["train_expert"] + masks["amateur"])),
        "valid": tuple(masks["valid_expert"]),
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


def obs_keys_for(task: str, obs_dim: int) -> tuple[tuple[str, int], ...]:
    """The named obs slices a file of ``task`` gets: :data:`OBS_KEYS`, else one key ``obs``."""
    keys = OBS_KEYS.get(canonical_task(task))
    if keys is not None and sum(w for _, w in keys) == obs_dim:
        return keys
    return (("obs", obs_dim),)


def _check_obs_keys(obs_keys, obs_dim: int) -> tuple[tuple[str, int], ...]:
    try:
        keys = tuple((str(k), int(w)) for k, w in obs_keys)
    except (TypeError, ValueError):
        raise DatasetError(f"obs_keys must be (name, width) pairs, got {obs_keys!r}") from None
    names = [k for k, _ in keys]
    if not keys or len(set(names)) != len(names) or any(not k or "/" in k for k in names):
        raise DatasetError(f"obs_keys need distinct non-empty names without '/', got {names}")
    if any(w < 1 for _, w in keys) or sum(w for _, w in keys) != obs_dim:
        raise DatasetError(
            f"obs_keys widths {[w for _, w in keys]} must be positive and add up to the "
            f"observation dim {obs_dim}"
        )
    return keys


def _default_env_args(task: str, metadata: Mapping[str, Any]) -> dict[str, Any]:
    """robomimic's env description: for the project's tasks, ``envs.make(env_name, **env_kwargs)``
    with the keyword arguments the generator passed (its metadata's ``generator.env_config``)."""
    if canonical_task(task) not in TASK_DIMS:
        return {"env_name": task, "type": None, "env_kwargs": {}}
    generator = metadata.get("generator")
    kwargs = generator.get("env_config") if isinstance(generator, Mapping) else None
    return {
        "env_name": canonical_task(task),
        "type": ENV_TYPE,
        "env_kwargs": dict(kwargs) if isinstance(kwargs, Mapping) else {},
    }


def _env_args_json(env_args: Mapping[str, Any]) -> str:
    if not isinstance(env_args, Mapping) or not isinstance(env_args.get("env_name"), str):
        raise DatasetError(f"env_args must be a mapping with a string env_name, got {env_args!r}")
    if "type" not in env_args or not isinstance(env_args.get("env_kwargs"), Mapping):
        raise DatasetError("env_args needs 'type' and an 'env_kwargs' mapping (robomimic's keys)")
    try:
        return json.dumps(dict(env_args), sort_keys=True)
    except TypeError as err:
        raise DatasetError(f"env_args is not JSON-serialisable: {err}") from None


def write(
    path: str | os.PathLike,
    episodes: Sequence[Episode],
    metadata: Mapping[str, Any],
    *,
    n_valid_expert: int = 0,
    obs_keys: Sequence[tuple[str, int]] | None = None,
    env_args: Mapping[str, Any] | None = None,
) -> None:
    """Write ``episodes`` to ``path`` atomically (temporary file in the same folder, then rename).

    Args:
      path: destination ``.hdf5`` file; an existing file is replaced only once the new one is
        complete.
      episodes: the demonstrations, in the order they get numbered.
      metadata: JSON-serialisable; must contain ``task`` (str).
      n_valid_expert: how many expert episodes (the last ones) form the validation split.
      obs_keys: ``(name, width)`` slices of the observation, stored as ``obs/<name>``; default
        :func:`obs_keys_for` the task.
      env_args: robomimic's ``{"env_name", "type", "env_kwargs"}``; default: the task with
        ``type`` :data:`ENV_TYPE` and the generator's env config (project tasks), else
        ``type`` ``None``.
    """
    episodes = tuple(episodes)
    if "task" not in metadata or not isinstance(metadata["task"], str):
        raise DatasetError("metadata must contain 'task' (a string)")
    task = metadata["task"]
    _check_shapes(episodes, task=task)
    try:
        meta_json = json.dumps(dict(metadata), sort_keys=True)
    except TypeError as err:
        raise DatasetError(f"metadata is not JSON-serialisable: {err}") from None
    ds = episodes[0].obs.shape[1]
    keys = _check_obs_keys(obs_keys_for(task, ds) if obs_keys is None else obs_keys, ds)
    env_json = _env_args_json(_default_env_args(task, metadata) if env_args is None else env_args)
    masks = make_masks(episodes, n_valid_expert)
    masks.update(_robomimic_masks(masks))
    bounds = np.cumsum([0] + [w for _, w in keys])

    # Never leave a half-written file behind, whatever interrupts the write (atmom._io).
    with atomic_path(path, suffix=".hdf5") as tmp:
        with h5py.File(tmp, "w", libver=_LIBVER) as f:
            f.attrs["schema_version"] = np.int64(SCHEMA_VERSION)
            f.attrs["task"] = task
            f.attrs["metadata"] = meta_json
            # Root attributes escape HDF5's own checksums; guard the metadata ourselves.
            f.attrs["metadata_sha256"] = hashlib.sha256(meta_json.encode()).hexdigest()
            data = f.create_group("data")
            data.attrs["total"] = np.int64(sum(e.num_samples for e in episodes))
            data.attrs["num_episodes"] = np.int64(len(episodes))
            data.attrs["env_args"] = env_json
            data.attrs["obs_keys"] = json.dumps([k for k, _ in keys])
            for i, e in enumerate(episodes):
                # A SIGTERM whose exception Python dropped (see atmom.cli) still stops the write.
                check_terminated()
                g = data.create_group(_demo_name(i))
                for group, x in (("obs", e.obs), ("next_obs", e.next_obs)):
                    if x is None:
                        continue
                    og = g.create_group(group)
                    for j, (k, _) in enumerate(keys):
                        og.create_dataset(k, data=x[:, bounds[j] : bounds[j + 1]], **_DSET)
                g.create_dataset("actions", data=e.actions, **_DSET)
                if e.rewards is not None:
                    g.create_dataset("rewards", data=e.rewards, **_DSET)
                dones = np.zeros(e.num_samples, np.int64)
                dones[-1] = 1
                g.create_dataset("dones", data=dones, **_DSET)
                g.create_dataset("deviation", data=e.deviation, **_DSET)
                if e.states is not None:
                    g.create_dataset("states", data=e.states, **_DSET)
                g.attrs["num_samples"] = np.int64(e.num_samples)
                g.attrs["success"] = np.bool_(e.success)
                g.attrs["operator"] = e.operator
            mask = f.create_group("mask")
            for key in (*MASK_KEYS, *ROBOMIMIC_MASK_KEYS):
                names = np.array([_demo_name(i).encode() for i in masks[key]], dtype="S16")
                mask.create_dataset(key, data=names, **_DSET)
        check_terminated()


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


def _get(node, key: str, path: str):
    if key not in node:
        raise DatasetError(f"{path}: missing {node.name.rstrip('/')}/{key}")
    return node[key]


def _attr(node, key: str, path: str):
    if key not in node.attrs:
        raise DatasetError(f"{path}: {node.name} is missing attribute {key!r}")
    value = node.attrs[key]
    return value.decode() if isinstance(value, bytes) else value


def _open(path: str | os.PathLike):
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: no such dataset file")
    try:
        return path, h5py.File(path, "r")
    except OSError as err:
        raise DatasetError(
            f"{path}: not a readable HDF5 file (truncated or corrupt?): {err}"
        ) from None


def _guarded(path: str, f, fn):
    try:
        with f:
            return fn()
    except DatasetError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as err:
        # h5py raises these when a chunk of an otherwise opened file is damaged.
        raise DatasetError(f"{path}: corrupt dataset: {err}") from None


def read(path: str | os.PathLike, task: str | None = None) -> Dataset:
    """Read and validate a dataset file; ``task`` (if given) must match the file's task.

    Files of schema version 1 (flat ``obs``) read too.

    Raises:
      DatasetError: the file is missing, truncated or corrupt, has an unknown schema version,
        lacks a key, has inconsistent shapes, or belongs to another task.
    """
    path, f = _open(path)
    return _guarded(path, f, lambda: _read_open(f, path, task))


def _is_flag(x) -> bool:
    """A bool, or 0/1 stored as integers (what other HDF5 writers make of booleans)."""
    x = np.asarray(x)
    if x.dtype == np.bool_:
        return True
    return np.issubdtype(x.dtype, np.integer) and bool(np.all((x == 0) | (x == 1)))


def _check_raw(arrays: Mapping[str, np.ndarray], success, operator) -> None:
    """What Episode's conversions would hide: strings or complex numbers parsed as floats, a 0.3
    flag becoming True."""
    for name in ("obs", "actions", "states", "rewards", "next_obs"):
        if name in arrays and not np.issubdtype(np.asarray(arrays[name]).dtype, np.floating):
            raise DatasetError(f"{name} must be floating point, got dtype {arrays[name].dtype}")
    if not _is_flag(arrays["deviation"]):
        raise DatasetError(
            f"deviation must be booleans, got dtype {np.asarray(arrays['deviation']).dtype}"
        )
    if np.ndim(success) != 0 or not _is_flag(success):
        raise DatasetError(f"attribute success must be a boolean, got {success!r}")
    if not isinstance(operator, str):
        raise DatasetError(f"attribute operator must be a string, got {operator!r}")


def _concat_obs(g, group: str, keys: Sequence[str], path: str) -> np.ndarray:
    """The observation vector of ``g/<group>/<key>...`` in ``keys`` order, each key (T,) or
    (T, w); the arrays' dtype is kept so that a non-float key is caught by ``_check_raw``."""
    og = _get(g, group, path)
    if not isinstance(og, h5py.Group):
        raise DatasetError(f"{path}: {og.name} must be a group of obs keys")
    parts = []
    for k in keys:
        x = _get(og, k, path)[()]
        if x.ndim == 1:
            x = x[:, None]
        if x.ndim != 2:
            raise DatasetError(
                f"{path}: {og.name}/{k} has shape {x.shape}; only (T,) or (T, w) keys are read "
                "(choose low-dimensional obs keys)"
            )
        if parts and x.shape[0] != parts[0].shape[0]:
            raise DatasetError(f"{path}: {og.name}/{k} has {x.shape[0]} steps, not {len(parts[0])}")
        parts.append(x)
    if any(not np.issubdtype(x.dtype, np.floating) for x in parts):
        bad = next(x.dtype for x in parts if not np.issubdtype(x.dtype, np.floating))
        raise DatasetError(f"{path}: {og.name}: {group} must be floating point, got dtype {bad}")
    return np.concatenate(parts, axis=1)


def _read_obs_keys(data, path: str) -> list[str]:
    raw = _attr(data, "obs_keys", path)
    try:
        keys = json.loads(raw)
    except (json.JSONDecodeError, TypeError):
        raise DatasetError(f"{path}: /data attribute obs_keys is not a JSON list") from None
    if not (isinstance(keys, list) and keys and all(isinstance(k, str) for k in keys)):
        raise DatasetError(f"{path}: /data attribute obs_keys must list the obs key names")
    return keys


def _read_open(f: h5py.File, path: str, task: str | None) -> Dataset:
    version = _attr(f, "schema_version", path)
    if int(version) not in READABLE_VERSIONS:
        raise DatasetError(
            f"{path}: schema version {int(version)} not supported (this reader: "
            f"{', '.join(map(str, READABLE_VERSIONS))}); {_REGENERATE}"
        )
    version = int(version)
    file_task = str(_attr(f, "task", path))
    if task is not None and canonical_task(task) != file_task:
        raise DatasetError(f"{path}: dataset is for task {file_task!r}, expected {task!r}")
    meta_json = _attr(f, "metadata", path)
    if hashlib.sha256(meta_json.encode()).hexdigest() != _attr(f, "metadata_sha256", path):
        raise DatasetError(f"{path}: metadata does not match its checksum (corrupt file)")
    try:
        metadata = json.loads(meta_json)
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path}: metadata attribute is not valid JSON: {err}") from None
    if not isinstance(metadata, dict) or metadata.get("task") != file_task:
        raise DatasetError(f"{path}: task attribute {file_task!r} disagrees with the metadata")
    data = _get(f, "data", path)
    n = int(_attr(data, "num_episodes", path))
    obs_keys = None
    if version >= 2:
        obs_keys = _read_obs_keys(data, path)
        try:
            env_args = json.loads(_attr(data, "env_args", path))
        except (json.JSONDecodeError, TypeError):
            raise DatasetError(f"{path}: /data attribute env_args is not valid JSON") from None
        if not isinstance(env_args, dict) or env_args.get("env_name") != canonical_task(
            file_task
        ):
            raise DatasetError(f"{path}: /data env_args do not name the file's task {file_task!r}")
    episodes = []
    for i in range(n):
        g = _get(data, _demo_name(i), path)
        # Fetched outside the try below: their errors already name the file.
        arrays = {k: _get(g, k, path)[()] for k in ("actions", "deviation")}
        if version == 1:
            arrays["obs"] = _get(g, "obs", path)[()]
        else:
            arrays["obs"] = _concat_obs(g, "obs", obs_keys, path)
            if set(_get(g, "obs", path)) != set(obs_keys):
                raise DatasetError(f"{path}: {g.name}/obs keys differ from /data obs_keys")
            if "next_obs" in g:
                arrays["next_obs"] = _concat_obs(g, "next_obs", obs_keys, path)
            if "rewards" in g:
                arrays["rewards"] = g["rewards"][()]
            dones = _get(g, "dones", path)[()]
            want = np.zeros(len(dones), np.int64)
            want[-1:] = 1
            if dones.shape != (len(arrays["actions"]),) or not np.array_equal(dones, want):
                raise DatasetError(f"{path}: {g.name}/dones must be 0 except 1 at the last step")
        if "states" in g:
            arrays["states"] = g["states"][()]
        success, operator = _attr(g, "success", path), _attr(g, "operator", path)
        try:
            _check_raw(arrays, success, operator)
            e = Episode(
                obs=arrays["obs"],
                actions=arrays["actions"],
                deviation=arrays["deviation"],
                success=bool(success),
                operator=operator,
                states=arrays.get("states"),
                rewards=arrays.get("rewards"),
                next_obs=arrays.get("next_obs"),
            )
        except DatasetError as err:
            raise DatasetError(f"{path}: {g.name}: {err}") from None
        if int(_attr(g, "num_samples", path)) != e.num_samples:
            raise DatasetError(f"{path}: {g.name} num_samples disagrees with its arrays")
        episodes.append(e)
    _check_shapes(episodes, path, file_task)
    if int(_attr(data, "total", path)) != sum(e.num_samples for e in episodes):
        raise DatasetError(f"{path}: /data total disagrees with the episodes")
    mask_group = _get(f, "mask", path)
    masks = {}
    for key in MASK_KEYS + (ROBOMIMIC_MASK_KEYS if version >= 2 else ()):
        masks[key] = _mask_indices(mask_group, key, {_demo_name(j): j for j in range(n)}, path)
    for key, kind in (("expert", "expert"), ("amateur", "amateur")):
        if any(episodes[j].operator != kind for j in masks[key]):
            raise DatasetError(f"{path}: mask/{key} lists a non-{kind} episode")
    if set(masks["train_expert"]) | set(masks["valid_expert"]) != set(masks["expert"]):
        raise DatasetError(f"{path}: train_expert and valid_expert do not cover mask/expert")
    if set(masks["train_expert"]) & set(masks["valid_expert"]):
        raise DatasetError(f"{path}: train_expert and valid_expert overlap")
    if version >= 2:
        for key, want in _robomimic_masks(masks).items():
            if masks.pop(key) != want:
                raise DatasetError(f"{path}: mask/{key} disagrees with the atmom splits")
    return Dataset(task=file_task, metadata=metadata, episodes=tuple(episodes), masks=masks)


def _mask_indices(mask_group, key: str, index: Mapping[str, int], path: str) -> tuple[int, ...]:
    names = [s.decode() for s in _get(mask_group, key, path)[()]]
    if any(s not in index for s in names):
        raise DatasetError(f"{path}: mask/{key} names an episode that does not exist")
    return tuple(index[s] for s in names)


def _demo_names(data, path: str) -> list[str]:
    """The demos of a robomimic file, in robomimic's order (by the number after ``demo_``)."""
    names = [k for k in data if isinstance(data[k], h5py.Group)]
    try:
        names.sort(key=lambda s: int(s.removeprefix("demo_")))
    except ValueError:
        bad = next(s for s in names if not s.removeprefix("demo_").isdigit())
        raise DatasetError(f"{path}: /data/{bad} is not named demo_<number>") from None
    if not names:
        raise DatasetError(f"{path}: /data holds no demos")
    return names


def read_robomimic(
    path: str | os.PathLike,
    *,
    obs_keys: Sequence[str] | None = None,
    valid_mask: str | None = "valid",
    amateur_mask: str | None = None,
) -> Dataset:
    """Read any HDF5 file in robomimic's layout (``data/demo_<n>/obs/<key>``, ``actions``,
    ``mask/<split>``), e.g. one that another tool wrote, as a :class:`Dataset`.

    Args:
      path: the ``.hdf5`` file.
      obs_keys: obs keys to concatenate, in order; default the file's ``/data`` attribute
        ``obs_keys`` (files written here), else every key of the first demo, sorted (robomimic's
        order). Only (T,) and (T, w) keys are read: pick low-dimensional keys when a file has
        images.
      valid_mask: the split whose demos validate (``valid_expert``); used if the file has it
        when left at its default, required when named; ``None``: no validation split.
      amateur_mask: a split whose demos count as amateur; default none (all expert).

    Episodes follow robomimic's order (by demo number) and are indexed from 0 in that order;
    ``success`` is a demo's ``success`` attribute if present, else True; ``deviation`` its
    ``deviation`` array if present, else all False. ``task`` is ``env_args["env_name"]`` (else
    the file name); ``metadata`` holds ``task``, ``env_args`` and the ``obs_keys`` read.
    """
    path, f = _open(path)
    return _guarded(path, f, lambda: _read_robomimic_open(f, path, obs_keys, valid_mask,
                                                          amateur_mask))


def _read_robomimic_open(f, path, obs_keys, valid_mask, amateur_mask) -> Dataset:
    data = _get(f, "data", path)
    names = _demo_names(data, path)
    env_args: Any = None
    if "env_args" in data.attrs:
        try:
            env_args = json.loads(_attr(data, "env_args", path))
        except (json.JSONDecodeError, TypeError):
            raise DatasetError(f"{path}: /data attribute env_args is not valid JSON") from None
    if obs_keys is None:
        if "obs_keys" in data.attrs:
            obs_keys = _read_obs_keys(data, path)
        else:
            obs_keys = sorted(_get(data[names[0]], "obs", path))
    obs_keys = [str(k) for k in obs_keys]
    if not obs_keys:
        raise DatasetError(f"{path}: no obs keys to read")
    episodes = []
    for name in names:
        g = data[name]
        arrays = {"obs": _concat_obs(g, "obs", obs_keys, path),
                  "actions": _get(g, "actions", path)[()]}
        t = arrays["obs"].shape[0]
        arrays["deviation"] = g["deviation"][()] if "deviation" in g else np.zeros(t, bool)
        if "rewards" in g:
            arrays["rewards"] = np.reshape(g["rewards"][()], (-1,))
        if "next_obs" in g and all(k in g["next_obs"] for k in obs_keys):
            arrays["next_obs"] = _concat_obs(g, "next_obs", obs_keys, path)
        if "states" in g and g["states"].ndim == 2:
            arrays["states"] = g["states"][()]
        success = _attr(g, "success", path) if "success" in g.attrs else True
        try:
            _check_raw(arrays, success, "expert")
            e = Episode(
                obs=arrays["obs"],
                actions=arrays["actions"],
                deviation=arrays["deviation"],
                success=bool(success),
                operator="expert",
                states=arrays.get("states"),
                rewards=arrays.get("rewards"),
                next_obs=arrays.get("next_obs"),
            )
        except DatasetError as err:
            raise DatasetError(f"{path}: {g.name}: {err}") from None
        if "num_samples" in g.attrs and int(_attr(g, "num_samples", path)) != e.num_samples:
            raise DatasetError(f"{path}: {g.name} num_samples disagrees with its arrays")
        episodes.append(e)
    index = {name: i for i, name in enumerate(names)}
    mask_group = f["mask"] if "mask" in f else {}
    amateur: tuple[int, ...] = ()
    if amateur_mask is not None:
        amateur = _mask_indices(_get(f, "mask", path), amateur_mask, index, path)
        episodes = [dataclasses.replace(e, operator="amateur") if i in amateur else e
                    for i, e in enumerate(episodes)]
    _check_shapes(episodes, path)
    valid: tuple[int, ...] = ()
    if valid_mask is not None and (valid_mask != "valid" or valid_mask in mask_group):
        valid = _mask_indices(_get(f, "mask", path), valid_mask, index, path)
    if set(valid) & set(amateur):
        raise DatasetError(f"{path}: mask/{valid_mask} and mask/{amateur_mask} overlap")
    expert = tuple(i for i in range(len(episodes)) if i not in amateur)
    masks = {
        "expert": expert,
        "amateur": tuple(sorted(amateur)),
        "train_expert": tuple(i for i in expert if i not in valid),
        "valid_expert": tuple(sorted(valid)),
    }
    file_task = (env_args.get("env_name") if isinstance(env_args, dict) else None) or (
        os.path.splitext(os.path.basename(path))[0]
    )
    metadata = {"task": str(file_task), "env_args": env_args, "obs_keys": obs_keys}
    return Dataset(task=str(file_task), metadata=metadata, episodes=tuple(episodes), masks=masks)


@dataclasses.dataclass(frozen=True)
class TrainingMix:
    """The flat (s, a) pairs of one experiment's training set, and the expert validation set.

    ``alpha`` is the amateur share of training pairs (the paper's contamination ratio).
    ``obs_mean``/``obs_std``/``act_mean``/``act_std`` are statistics of the training pairs for
    normalisation (std floored so constant features do not blow up).
    """

    task: str
    obs: np.ndarray
    actions: np.ndarray
    val_obs: np.ndarray
    val_actions: np.ndarray
    is_amateur: np.ndarray
    deviation: np.ndarray
    episode_index: np.ndarray
    alpha: float
    n_expert: int
    n_amateur: int
    n_valid: int
    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_mean: np.ndarray
    act_std: np.ndarray

    def __post_init__(self):
        n = self.obs.shape[0]
        per_pair = ("actions", "is_amateur", "deviation", "episode_index")
        bad = [k for k in per_pair if getattr(self, k).shape[0] != n]
        if self.obs.ndim != 2 or self.actions.ndim != 2 or bad:
            raise ValueError(f"TrainingMix arrays disagree with obs {self.obs.shape}: {bad}")
        if self.val_obs.shape[0] != self.val_actions.shape[0]:
            raise ValueError(
                f"val_obs has {self.val_obs.shape[0]} rows, val_actions {self.val_actions.shape[0]}"
            )
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")

    @property
    def num_pairs(self) -> int:
        return int(self.obs.shape[0])


def _pair_stats(obs: np.ndarray, actions: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Mean and floored std of the training pairs' observations and actions (float32)."""
    # In float64: float32 sums of squares overflow long before the values do.
    stats = {}
    for name, x in (("obs", obs), ("act", actions)):
        x64 = x.astype(np.float64)
        stats[name] = (x64.mean(0).astype(np.float32),
                       np.maximum(x64.std(0), 1e-6).astype(np.float32))
        if not all(np.all(np.isfinite(v)) for v in stats[name]):
            raise DatasetError(f"the mix's {name} statistics are not finite in float32")
    return stats


def select_pairs(data: TrainingMix, keep) -> TrainingMix:
    """The mix restricted to the training pairs where ``keep`` (a boolean mask over them) holds.

    The kept pairs stay in their (already shuffled) order; ``alpha``, ``n_expert``, ``n_amateur``
    (episodes with at least one kept pair) and the normalisation statistics are recomputed from
    them, as if the kept pairs were the whole training set. The validation pairs are unchanged.
    """
    keep = np.asarray(keep)
    if keep.dtype != bool or keep.shape != (data.num_pairs,):
        raise ValueError(f"keep must be a boolean mask of shape ({data.num_pairs},), got "
                         f"{keep.dtype} {keep.shape}")
    if not keep.any():
        raise ValueError("select_pairs would keep no training pair")
    obs, actions = data.obs[keep], data.actions[keep]
    is_amateur, episode_index = data.is_amateur[keep], data.episode_index[keep]
    stats = _pair_stats(obs, actions)
    return dataclasses.replace(
        data,
        obs=obs,
        actions=actions,
        is_amateur=is_amateur,
        deviation=data.deviation[keep],
        episode_index=episode_index,
        alpha=float(is_amateur.mean()),
        n_expert=int(np.unique(episode_index[~is_amateur]).size),
        n_amateur=int(np.unique(episode_index[is_amateur]).size),
        obs_mean=stats["obs"][0],
        obs_std=stats["obs"][1],
        act_mean=stats["act"][0],
        act_std=stats["act"][1],
    )


def _flatten(episodes: Sequence[Episode], dims: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    if not episodes:
        return np.zeros((0, dims[0]), np.float32), np.zeros((0, dims[1]), np.float32)
    return (
        np.concatenate([e.obs for e in episodes]),
        np.concatenate([e.actions for e in episodes]),
    )


def mix(
    dataset: Dataset,
    n_expert: int,
    n_amateur: int,
    *,
    seed: int = 0,
    n_valid: int | None = None,
) -> TrainingMix:
    """Build the training mix: the first ``n_expert`` train-expert and first ``n_amateur`` amateur
    episodes, flattened to (s, a) pairs, plus the first ``n_valid`` (default: all) validation
    episodes.

    The training pairs are permuted with ``seed`` (so any prefix is a fair sample of the mix); the
    episodes chosen do not depend on it.
    """
    if not isinstance(dataset, Dataset):
        raise TypeError(
            f"mix needs a Dataset (from atmom.bc.data.read), got {type(dataset).__name__}"
        )
    train_expert, amateur = dataset.split("train_expert"), dataset.split("amateur")
    valid = dataset.split("valid_expert")
    n_valid = len(valid) if n_valid is None else n_valid
    for name, want, have in (
        ("n_expert", n_expert, len(train_expert)),
        ("n_amateur", n_amateur, len(amateur)),
        ("n_valid", n_valid, len(valid)),
    ):
        if not isinstance(want, int | np.integer) or not 0 <= want <= have:
            raise ValueError(f"{name}={want!r} must be an integer in [0, {have}] for this dataset")
    if n_expert + n_amateur == 0:
        raise ValueError("the mix needs at least one episode (n_expert + n_amateur > 0)")
    chosen_idx = dataset.masks["train_expert"][:n_expert] + dataset.masks["amateur"][:n_amateur]
    chosen = [dataset.episodes[i] for i in chosen_idx]
    dims = (chosen[0].obs.shape[1], chosen[0].actions.shape[1])
    obs, actions = _flatten(chosen, dims)
    is_amateur = np.concatenate([np.full(e.num_samples, e.operator == "amateur") for e in chosen])
    deviation = np.concatenate([e.deviation for e in chosen])
    episode_index = np.concatenate(
        [np.full(e.num_samples, i, np.int32) for i, e in zip(chosen_idx, chosen, strict=True)]
    )
    perm = np.random.default_rng(seed).permutation(obs.shape[0])
    val_obs, val_actions = _flatten(valid[:n_valid], dims)
    stats = _pair_stats(obs, actions)
    return TrainingMix(
        task=dataset.task,
        obs=obs[perm],
        actions=actions[perm],
        val_obs=val_obs,
        val_actions=val_actions,
        is_amateur=is_amateur[perm],
        deviation=deviation[perm],
        episode_index=episode_index[perm],
        alpha=float(is_amateur.mean()),
        n_expert=n_expert,
        n_amateur=n_amateur,
        n_valid=n_valid,
        obs_mean=stats["obs"][0],
        obs_std=stats["obs"][1],
        act_mean=stats["act"][0],
        act_std=stats["act"][1],
    )


__all__ = [
    "ENV_TYPE",
    "MASK_KEYS",
    "OBS_KEYS",
    "READABLE_VERSIONS",
    "ROBOMIMIC_MASK_KEYS",
    "SCHEMA_VERSION",
    "TASK_ALIASES",
    "TASK_DIMS",
    "Dataset",
    "DatasetError",
    "Episode",
    "TrainingMix",
    "canonical_task",
    "from_arrays",
    "make_masks",
    "mix",
    "obs_keys_for",
    "read",
    "read_robomimic",
    "select_pairs",
    "write",
]
