"""The demonstration dataset: on-disk format, validation, and the training mix of an experiment.

A dataset is one HDF5 file in robomimic's layout (readable with plain ``h5py``, no atmom needed)::

    /                       attrs: schema_version (int), task (str), metadata (JSON str),
                            metadata_sha256 (hex str of the metadata's SHA-256)
    /data                   attrs: total (int, number of (s, a) pairs), num_episodes (int)
    /data/demo_<i>/obs          float32 (T, ds)   observation before step t
    /data/demo_<i>/actions      float32 (T, da)   operator action at step t
    /data/demo_<i>/deviation    bool    (T,)      step t was an amateur deviation
    /data/demo_<i>/states       float32 (T, dq)   optional: simulator state (qpos) before step t
                    attrs: num_samples (int T), success (bool), operator ("expert"|"amateur")
    /mask/<key>             bytes (n,)  demo names in the split: expert, amateur, train_expert,
                                        valid_expert

Episodes are numbered in the order they were written. ``metadata`` holds what made the file (task
config, generator config, seed, package version); this module only requires it to be JSON.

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
import tempfile
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from atmom._extras import needs_extra
from atmom.cli import check_terminated

with needs_extra("bc", __name__):
    import h5py

SCHEMA_VERSION = 1
OPERATORS = ("expert", "amateur")
MASK_KEYS = ("expert", "amateur", "train_expert", "valid_expert")
# Pinned so the bytes do not depend on the HDF5 library's default format version.
_LIBVER = ("v110", "v110")
# Fletcher-32 checksums on every array, so a damaged file fails to read instead of loading noise
# (the v110 format already checksums its metadata); no timestamps, so bytes are reproducible.
_DSET = {"track_times": False, "fletcher32": True}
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


@dataclasses.dataclass(frozen=True)
class Episode:
    """One demonstration: ``T`` steps of observation, action and deviation flag.

    ``states`` is optional simulator state for analysis (figures); learners never need it.
    """

    obs: np.ndarray
    actions: np.ndarray
    deviation: np.ndarray
    success: bool
    operator: str
    states: np.ndarray | None = None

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
            big = float(np.max(np.abs(x)))
            if big > MAX_ABS_VALUE:
                raise DatasetError(
                    f"episode {name} reach magnitude {big:.3g}, beyond {MAX_ABS_VALUE:.3g} "
                    "(float32 squares overflow)"
                )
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


def write(
    path: str | os.PathLike,
    episodes: Sequence[Episode],
    metadata: Mapping[str, Any],
    *,
    n_valid_expert: int = 0,
) -> None:
    """Write ``episodes`` to ``path`` atomically (temporary file in the same folder, then rename).

    Args:
      path: destination ``.hdf5`` file; an existing file is replaced only once the new one is
        complete.
      episodes: the demonstrations, in the order they get numbered.
      metadata: JSON-serialisable; must contain ``task`` (str).
      n_valid_expert: how many expert episodes (the last ones) form the validation split.
    """
    episodes = tuple(episodes)
    if "task" not in metadata or not isinstance(metadata["task"], str):
        raise DatasetError("metadata must contain 'task' (a string)")
    _check_shapes(episodes, task=metadata["task"])
    try:
        meta_json = json.dumps(dict(metadata), sort_keys=True)
    except TypeError as err:
        raise DatasetError(f"metadata is not JSON-serialisable: {err}") from None
    masks = make_masks(episodes, n_valid_expert)

    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".hdf5", dir=folder)
    os.close(fd)
    try:
        # mkstemp makes the file private; a dataset is meant to be shared.
        os.chmod(tmp, 0o644)
        with h5py.File(tmp, "w", libver=_LIBVER) as f:
            f.attrs["schema_version"] = np.int64(SCHEMA_VERSION)
            f.attrs["task"] = metadata["task"]
            f.attrs["metadata"] = meta_json
            # Root attributes escape HDF5's own checksums; guard the metadata ourselves.
            f.attrs["metadata_sha256"] = hashlib.sha256(meta_json.encode()).hexdigest()
            data = f.create_group("data")
            data.attrs["total"] = np.int64(sum(e.num_samples for e in episodes))
            data.attrs["num_episodes"] = np.int64(len(episodes))
            for i, e in enumerate(episodes):
                # A SIGTERM whose exception Python dropped (see atmom.cli) still stops the write.
                check_terminated()
                g = data.create_group(_demo_name(i))
                g.create_dataset("obs", data=e.obs, **_DSET)
                g.create_dataset("actions", data=e.actions, **_DSET)
                g.create_dataset("deviation", data=e.deviation, **_DSET)
                if e.states is not None:
                    g.create_dataset("states", data=e.states, **_DSET)
                g.attrs["num_samples"] = np.int64(e.num_samples)
                g.attrs["success"] = np.bool_(e.success)
                g.attrs["operator"] = e.operator
            mask = f.create_group("mask")
            for key in MASK_KEYS:
                names = np.array([_demo_name(i).encode() for i in masks[key]], dtype="S16")
                mask.create_dataset(key, data=names, **_DSET)
        check_terminated()
        os.replace(tmp, path)
    except BaseException:
        # Never leave a half-written file behind, whatever interrupted us.
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _get(node, key: str, path: str):
    if key not in node:
        raise DatasetError(f"{path}: missing {node.name.rstrip('/')}/{key}")
    return node[key]


def _attr(node, key: str, path: str):
    if key not in node.attrs:
        raise DatasetError(f"{path}: {node.name} is missing attribute {key!r}")
    value = node.attrs[key]
    return value.decode() if isinstance(value, bytes) else value


def read(path: str | os.PathLike, task: str | None = None) -> Dataset:
    """Read and validate a dataset file; ``task`` (if given) must match the file's task.

    Raises:
      DatasetError: the file is missing, truncated or corrupt, has another schema version, lacks a
        key, has inconsistent shapes, or belongs to another task.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: no such dataset file")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise DatasetError(
            f"{path}: not a readable HDF5 file (truncated or corrupt?): {err}"
        ) from None
    try:
        with f:
            return _read_open(f, path, task)
    except DatasetError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as err:
        # h5py raises these when a chunk of an otherwise opened file is damaged.
        raise DatasetError(f"{path}: corrupt dataset: {err}") from None


def _is_flag(x) -> bool:
    """A bool, or 0/1 stored as integers (what other HDF5 writers make of booleans)."""
    x = np.asarray(x)
    if x.dtype == np.bool_:
        return True
    return np.issubdtype(x.dtype, np.integer) and bool(np.all((x == 0) | (x == 1)))


def _check_raw(arrays: Mapping[str, np.ndarray], success, operator) -> None:
    """What Episode's conversions would hide: strings or complex numbers parsed as floats, a 0.3
    flag becoming True."""
    for name in ("obs", "actions", "states"):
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


def _read_open(f: h5py.File, path: str, task: str | None) -> Dataset:
    version = _attr(f, "schema_version", path)
    if int(version) != SCHEMA_VERSION:
        raise DatasetError(
            f"{path}: schema version {int(version)} not supported (this reader: {SCHEMA_VERSION})"
        )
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
    episodes = []
    for i in range(n):
        g = _get(data, _demo_name(i), path)
        # Fetched outside the try below: their errors already name the file.
        arrays = {k: _get(g, k, path)[()] for k in ("obs", "actions", "deviation")}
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
    for key in MASK_KEYS:
        names = [s.decode() for s in _get(mask_group, key, path)[()]]
        try:
            idx = tuple(int(s.removeprefix("demo_")) for s in names)
        except ValueError:
            raise DatasetError(f"{path}: mask/{key} holds a name that is not demo_<i>") from None
        if any(not 0 <= j < n for j in idx):
            raise DatasetError(f"{path}: mask/{key} names an episode that does not exist")
        masks[key] = idx
    for key, kind in (("expert", "expert"), ("amateur", "amateur")):
        if any(episodes[j].operator != kind for j in masks[key]):
            raise DatasetError(f"{path}: mask/{key} lists a non-{kind} episode")
    if set(masks["train_expert"]) | set(masks["valid_expert"]) != set(masks["expert"]):
        raise DatasetError(f"{path}: train_expert and valid_expert do not cover mask/expert")
    if set(masks["train_expert"]) & set(masks["valid_expert"]):
        raise DatasetError(f"{path}: train_expert and valid_expert overlap")
    return Dataset(task=file_task, metadata=metadata, episodes=tuple(episodes), masks=masks)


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
    # In float64: float32 sums of squares overflow long before the values do.
    stats = {}
    for name, x in (("obs", obs), ("act", actions)):
        x64 = x.astype(np.float64)
        stats[name] = (x64.mean(0).astype(np.float32),
                       np.maximum(x64.std(0), 1e-6).astype(np.float32))
        if not all(np.all(np.isfinite(v)) for v in stats[name]):
            raise DatasetError(f"the mix's {name} statistics are not finite in float32")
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
    "MASK_KEYS",
    "SCHEMA_VERSION",
    "TASK_ALIASES",
    "TASK_DIMS",
    "Dataset",
    "DatasetError",
    "Episode",
    "TrainingMix",
    "canonical_task",
    "make_masks",
    "mix",
    "read",
    "write",
]
