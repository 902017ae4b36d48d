"""The demonstration dataset: episodes in memory, the HDF5 file (robomimic's layout), and the
training mix of an experiment. Every name is importable from here; the parts live in:

- :mod:`atmom.bc.data.episodes`: :class:`Episode`, :class:`Dataset`, validation, splits,
  :func:`from_arrays` (flat arrays cut into episodes);
- :mod:`atmom.bc.data.hdf5`: :func:`write` and :func:`read` of atmom's file;
- :mod:`atmom.bc.data.robomimic`: :func:`read_robomimic` for any file in robomimic's layout;
- :mod:`atmom.bc.data.training_mix`: :func:`mix` and :class:`TrainingMix`, the arrays training
  takes.

The file is one HDF5 file in robomimic's layout (``/data/demo_<i>/obs/<key>``, ``actions``,
``dones``, ``deviation``, optional ``next_obs``, ``rewards``, ``states``; ``/mask/<split>``),
which robomimic's loaders and plain ``h5py`` read without atmom; its metadata holds what made it
and may hold the task facts (:data:`FACT_KEYS`), which writing and reading check against the
episodes, as they check a task the application registered in :data:`TASK_FACTS`. Identical
inputs give identical bytes, and every array carries a Fletcher-32 checksum. The layout path by
path, its versions and the task facts: ``docs/demos.md``, "File format".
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

__all__ = ["FACT_KEYS", "MASK_KEYS", "MAX_ABS_VALUE", "OPERATORS", "READABLE_VERSIONS",
           "ROBOMIMIC_MASK_KEYS", "SCHEMA_VERSION", "TASK_FACTS", "Dataset", "DatasetError",
           "Episode", "TrainingMix", "from_arrays", "make_masks", "glitch", "mix", "read",
           "read_robomimic", "select_pairs", "task_facts", "task_name", "write"]
