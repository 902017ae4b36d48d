"""The dataset file: :func:`write` and :func:`read` of atmom's HDF5 file in robomimic's layout
(the layout, its versions and checksums: ``docs/demos.md``, "File format")."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from atmom._extras import needs_extra
from atmom._io import atomic_write_bytes
from atmom.bc.data.episodes import (
    MASK_KEYS,
    Dataset,
    DatasetError,
    Episode,
    make_masks,
    task_facts,
    task_name,
)
from atmom.cli import check_terminated

with needs_extra("bc", "atmom.bc.data"):
    import h5py

SCHEMA_VERSION = 2
# Versions this reader understands (1: the flat ``obs`` array of the first format).
READABLE_VERSIONS = (1, 2)
# robomimic's conventional split names (its ``train.hdf5_filter_key`` / validation filter key).
ROBOMIMIC_MASK_KEYS = ("train", "valid")
# Pinned so the bytes do not depend on the HDF5 library's default format version.
_LIBVER = ("v110", "v110")
# Fletcher-32 checksums on every array, so a damaged file fails to read instead of loading noise
# (the v110 format already checksums its metadata); no timestamps, so bytes are reproducible.
_DSET = {"track_times": False, "fletcher32": True}
# write(..., compress=True): gzip (deterministic) after the byte shuffle, for committed files.
_GZIP = {"compression": "gzip", "compression_opts": 9, "shuffle": True}
# How to make a file of the current version from an old one.
_REGENERATE = "regenerate it with `python -m envs.demos --task TASK --out PATH`"


def _demo_name(i: int) -> str:
    return f"demo_{i}"


def _robomimic_masks(masks: Mapping[str, tuple[int, ...]]) -> dict[str, tuple[int, ...]]:
    """robomimic's ``train`` (every demo a model may train on) and ``valid`` splits."""
    return {"train": tuple(sorted(masks["train_expert"] + masks["amateur"])),
            "valid": tuple(masks["valid_expert"])}


def _env_args_json(env_args: Mapping[str, Any]) -> str:
    if not isinstance(env_args, Mapping) or not isinstance(env_args.get("env_name"), str):
        raise DatasetError(f"env_args must be a mapping with a string env_name, got {env_args!r}")
    if "type" not in env_args or not isinstance(env_args.get("env_kwargs"), Mapping):
        raise DatasetError("env_args needs 'type' and an 'env_kwargs' mapping (robomimic's keys)")
    try:
        return json.dumps(dict(env_args), sort_keys=True)
    except TypeError as err:
        raise DatasetError(f"env_args is not JSON-serialisable: {err}") from None


def write(path: str | os.PathLike, episodes: Sequence[Episode], metadata: Mapping[str, Any], *,
          n_valid_expert: int = 0, env_args: Mapping[str, Any] | None = None,
          compress: bool = False) -> None:
    """Write ``episodes`` to ``path`` atomically (:mod:`atmom._io`).

    Args:
      path: destination ``.hdf5`` file (an existing one is replaced once the new one is complete).
      episodes: the demonstrations, in the order they get numbered.
      metadata: JSON-serialisable; must contain ``task`` (str); its task facts
        (:data:`~atmom.bc.data.episodes.FACT_KEYS`: dims, ``obs_keys``, bounds), if any, must
        fit the episodes (:func:`~atmom.bc.data.episodes.task_facts`). The observation is
        stored as ``obs/<name>`` per ``obs_keys`` slice (default one key ``obs``).
      n_valid_expert: how many expert episodes (the last ones) form the validation split.
      env_args: robomimic's ``{"env_name", "type", "env_kwargs"}``; default the task, type
        ``None``, no keywords.
      compress: gzip every array (any HDF5 reader decompresses it; the bytes stay reproducible).
    """
    episodes = tuple(episodes)
    if "task" not in metadata or not isinstance(metadata["task"], str):
        raise DatasetError("metadata must contain 'task' (a string)")
    task = metadata["task"]
    try:
        meta_json = json.dumps(dict(metadata), sort_keys=True)
    except TypeError as err:
        raise DatasetError(f"metadata is not JSON-serialisable: {err}") from None
    keys = task_facts(episodes, task, metadata)["obs_keys"]
    env_json = _env_args_json(env_args or {"env_name": task, "type": None, "env_kwargs": {}})
    masks = make_masks(episodes, n_valid_expert)
    masks.update(_robomimic_masks(masks))
    bounds = np.cumsum([0] + [w for _, w in keys])
    dset = {**_DSET, **(_GZIP if compress else {})}

    # Built in memory (the same bytes as on disk), then written atomically (atmom._io): HDF5
    # writing to a full disk leaves its file behind and can crash the process.
    with h5py.File(os.fspath(path), "w", libver=_LIBVER, driver="core", backing_store=False) as f:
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
                    og.create_dataset(k, data=x[:, bounds[j] : bounds[j + 1]], **dset)
            g.create_dataset("actions", data=e.actions, **dset)
            if e.rewards is not None:
                g.create_dataset("rewards", data=e.rewards, **dset)
            dones = np.zeros(e.num_samples, np.int64)
            dones[-1] = 1
            g.create_dataset("dones", data=dones, **dset)
            g.create_dataset("deviation", data=e.deviation, **dset)
            if e.states is not None:
                g.create_dataset("states", data=e.states, **dset)
            g.attrs["num_samples"] = np.int64(e.num_samples)
            g.attrs["success"] = np.bool_(e.success)
            g.attrs["operator"] = e.operator
        mask = f.create_group("mask")
        for key in (*MASK_KEYS, *ROBOMIMIC_MASK_KEYS):
            names = np.array([_demo_name(i).encode() for i in masks[key]], dtype="S16")
            mask.create_dataset(key, data=names, **_DSET)
        f.flush()
        image = f.id.get_file_image()
    check_terminated()
    atomic_write_bytes(path, image)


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
        raise DatasetError(f"{path}: not a readable HDF5 file (truncated or corrupt?): "
                           f"{err}") from None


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
    """Read and validate a dataset file (schema version 2, or 1: flat ``obs``); ``task`` (if
    given) must match the file's task. The episodes are checked against the file's task facts and
    those of its task, if registered (:func:`~atmom.bc.data.episodes.task_facts`).

    Raises:
      DatasetError: the file is missing, truncated or corrupt, has an unknown schema version,
        lacks a key, has inconsistent shapes, disagrees with its task facts, or belongs to
        another task.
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
        raise DatasetError("deviation must be booleans, got dtype "
                           f"{np.asarray(arrays['deviation']).dtype}")
    if np.ndim(success) != 0 or not _is_flag(success):
        raise DatasetError(f"attribute success must be a boolean, got {success!r}")
    if not isinstance(operator, str):
        raise DatasetError(f"attribute operator must be a string, got {operator!r}")


def _episode(g, arrays: dict, success, operator, num_samples: int | None, path: str) -> Episode:
    """The :class:`Episode` of the demo group ``g`` from its ``arrays`` (errors name the demo),
    checked against its recorded ``num_samples`` (None: none recorded)."""
    try:
        _check_raw(arrays, success, operator)
        e = Episode(success=bool(success), operator=operator, **arrays)
    except DatasetError as err:
        raise DatasetError(f"{path}: {g.name}: {err}") from None
    if num_samples is not None and num_samples != e.num_samples:
        raise DatasetError(f"{path}: {g.name} num_samples disagrees with its arrays")
    return e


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
            raise DatasetError(f"{path}: {og.name}/{k} has shape {x.shape}; only (T,) or (T, w) "
                               "keys are read (choose low-dimensional obs keys)")
        if parts and x.shape[0] != parts[0].shape[0]:
            raise DatasetError(f"{path}: {og.name}/{k} has {x.shape[0]} steps, not {len(parts[0])}")
        parts.append(x)
    if any(not np.issubdtype(x.dtype, np.floating) for x in parts):
        bad = next(x.dtype for x in parts if not np.issubdtype(x.dtype, np.floating))
        raise DatasetError(f"{path}: {og.name}: {group} must be floating point, got dtype {bad}")
    return np.concatenate(parts, axis=1)


def _key_widths(obs_group, keys: Sequence[str]) -> list[list]:
    """``[name, width]`` of each obs key of a demo, as read (a (T,) key is one wide)."""
    return [[k, 1 if obs_group[k].ndim == 1 else obs_group[k].shape[1]] for k in keys]


def _read_env_args(data, path: str) -> Any:
    try:
        return json.loads(_attr(data, "env_args", path))
    except (json.JSONDecodeError, TypeError):
        raise DatasetError(f"{path}: /data attribute env_args is not valid JSON") from None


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
        raise DatasetError(f"{path}: schema version {int(version)} not supported (this reader: "
                           f"{', '.join(map(str, READABLE_VERSIONS))}); {_REGENERATE}")
    version = int(version)
    file_task = str(_attr(f, "task", path))
    if task is not None and task_name(task) != task_name(file_task):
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
        env_args = _read_env_args(data, path)
        name = env_args.get("env_name") if isinstance(env_args, dict) else None
        if task_name(name) != task_name(file_task):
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
            last = np.arange(len(dones)) == len(dones) - 1
            if dones.shape != (len(arrays["actions"]),) or not np.array_equal(dones, last):
                raise DatasetError(f"{path}: {g.name}/dones must be 0 except 1 at the last step")
        if "states" in g:
            arrays["states"] = g["states"][()]
        episodes.append(_episode(g, arrays, _attr(g, "success", path), _attr(g, "operator", path),
                                 int(_attr(g, "num_samples", path)), path))
    if obs_keys is not None and n:
        obs_keys = _key_widths(data[_demo_name(0)]["obs"], obs_keys)
    task_facts(episodes, file_task, metadata, path, obs_keys)
    if int(_attr(data, "total", path)) != sum(e.num_samples for e in episodes):
        raise DatasetError(f"{path}: /data total disagrees with the episodes")
    mask_group, index = _get(f, "mask", path), {_demo_name(j): j for j in range(n)}
    masks = {key: _mask_indices(mask_group, key, index, path)
             for key in MASK_KEYS + (ROBOMIMIC_MASK_KEYS if version >= 2 else ())}
    for kind in ("expert", "amateur"):
        if any(episodes[j].operator != kind for j in masks[kind]):
            raise DatasetError(f"{path}: mask/{kind} lists a non-{kind} episode")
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
