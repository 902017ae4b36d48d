"""The demonstration dataset: episodes in memory, the HDF5 file (robomimic's layout), and the
training mix of an experiment. Every name is importable from here; the parts live in:

- :mod:`atmom.bc.data.episodes`: :class:`Episode`, :class:`Dataset`, validation, splits,
  :func:`from_arrays` (flat arrays cut into episodes);
- :mod:`atmom.bc.data.hdf5`: :func:`write` and :func:`read` of the file described below;
- :mod:`atmom.bc.data.robomimic`: :func:`read_robomimic` for any file in robomimic's layout;
- :mod:`atmom.bc.data.training_mix`: :func:`mix` and :class:`TrainingMix`, the arrays training
  takes.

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

The observation vector is split into named keys (the metadata's ``obs_keys``, else one key ``obs``);
reading concatenates them in the order of ``obs_keys``. Episodes are numbered in the order they
were written. ``metadata`` holds what made the file (task config, generator config, seed, package
versions) and may hold the task facts (:data:`FACT_KEYS`: dims, obs keys, action and observation
bounds), which writing and reading check against the episodes, as they check a task that the
application registered in :data:`TASK_FACTS` (``envs`` registers its robots); this package knows
no task by name.

Schema version 1 (before robomimic's obs groups: ``obs`` one (T, ds) array, no ``env_args``,
``dones`` or ``train``/``valid`` masks) is still read, and so are files whose metadata has no task
facts (written before them): their layout is the file's. :func:`read_robomimic` reads any file in
robomimic's layout, e.g. one written by another tool.

Identical inputs give identical bytes: no timestamps are stored (``track_times=False``) and the
HDF5 format version is pinned, so "same seed → same file" can be checked with a hash. Arrays carry
Fletcher-32 checksums (chunked storage) and the format's metadata is checksummed, so damage is
detected on read.
"""

from atmom.bc.data.episodes import (
    FACT_KEYS,
    MASK_KEYS,
    MAX_ABS_VALUE,
    OPERATORS,
    TASK_FACTS,
    Dataset,
    DatasetError,
    Episode,
    from_arrays,
    make_masks,
    task_facts,
    task_name,
)
from atmom.bc.data.hdf5 import READABLE_VERSIONS, ROBOMIMIC_MASK_KEYS, SCHEMA_VERSION, read, write
from atmom.bc.data.robomimic import read_robomimic
from atmom.bc.data.training_mix import TrainingMix, glitch, mix, select_pairs

__all__ = [
    "FACT_KEYS",
    "MASK_KEYS",
    "MAX_ABS_VALUE",
    "OPERATORS",
    "READABLE_VERSIONS",
    "ROBOMIMIC_MASK_KEYS",
    "SCHEMA_VERSION",
    "TASK_FACTS",
    "Dataset",
    "DatasetError",
    "Episode",
    "TrainingMix",
    "from_arrays",
    "make_masks",
    "glitch",
    "mix",
    "read",
    "read_robomimic",
    "select_pairs",
    "task_facts",
    "task_name",
    "write",
]
