"""Any HDF5 file in robomimic's layout (one that another tool wrote, say) read as a
:class:`~atmom.bc.data.episodes.Dataset`: :func:`read_robomimic`. atmom's own files, which carry
more (operators, deviations, splits, checksummed metadata), are read by
:func:`atmom.bc.data.hdf5.read`.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

import numpy as np

from atmom._extras import needs_extra
from atmom.bc.data.episodes import Dataset, DatasetError, _check_shapes
from atmom.bc.data.hdf5 import (
    _attr,
    _concat_obs,
    _episode,
    _get,
    _guarded,
    _key_widths,
    _mask_indices,
    _open,
    _read_env_args,
    _read_obs_keys,
)

with needs_extra("bc", "atmom.bc.data"):
    import h5py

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


def read_robomimic(path: str | os.PathLike, *, obs_keys: Sequence[str] | None = None,
                   valid_mask: str | None = "valid", amateur_mask: str | None = None) -> Dataset:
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

    Episodes are indexed in robomimic's order (by demo number); ``success`` and ``deviation`` are
    a demo's own if present, else True and all False. ``task`` is ``env_args["env_name"]`` (else
    the file name); ``metadata`` holds ``task``, ``env_args`` and the ``obs_keys`` read as
    ``[name, width]`` pairs (a task fact: :func:`~atmom.bc.data.write` keeps the layout).
    """
    path, f = _open(path)
    return _guarded(path, f, lambda: _read_robomimic_open(f, path, obs_keys, valid_mask,
                                                          amateur_mask))


def _read_robomimic_open(f, path, obs_keys, valid_mask, amateur_mask) -> Dataset:
    data = _get(f, "data", path)
    names = _demo_names(data, path)
    env_args = _read_env_args(data, path) if "env_args" in data.attrs else None
    if obs_keys is None:
        obs_keys = (_read_obs_keys(data, path) if "obs_keys" in data.attrs
                    else sorted(_get(data[names[0]], "obs", path)))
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
        recorded = int(_attr(g, "num_samples", path)) if "num_samples" in g.attrs else None
        episodes.append(_episode(g, arrays, success, "expert", recorded, path))
    index = {name: i for i, name in enumerate(names)}
    mask_group = f["mask"] if "mask" in f else {}
    amateur: tuple[int, ...] = ()
    if amateur_mask is not None:
        amateur = _mask_indices(_get(f, "mask", path), amateur_mask, index, path)
        episodes = [dataclasses.replace(e, operator="amateur") if i in amateur else e
                    for i, e in enumerate(episodes)]
    _check_shapes(episodes, f"{path}: ")
    valid: tuple[int, ...] = ()
    if valid_mask is not None and (valid_mask != "valid" or valid_mask in mask_group):
        valid = _mask_indices(_get(f, "mask", path), valid_mask, index, path)
    if set(valid) & set(amateur):
        raise DatasetError(f"{path}: mask/{valid_mask} and mask/{amateur_mask} overlap")
    expert = tuple(i for i in range(len(episodes)) if i not in amateur)
    masks = {"expert": expert, "amateur": tuple(sorted(amateur)),
             "train_expert": tuple(i for i in expert if i not in valid),
             "valid_expert": tuple(sorted(valid))}
    file_task = ((env_args.get("env_name") if isinstance(env_args, dict) else None)
                 or os.path.splitext(os.path.basename(path))[0])
    metadata = {"task": str(file_task), "env_args": env_args,
                "obs_keys": _key_widths(data[names[0]]["obs"], obs_keys)}
    return Dataset(task=str(file_task), metadata=metadata, episodes=tuple(episodes), masks=masks)
