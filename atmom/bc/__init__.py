"""Behavioral cloning with the optimizers of :mod:`atmom.optim` (needs ``atmom[bc]``).

- :mod:`atmom.bc.policy`: the paper's Gaussian MLP policy and its negative log-likelihood.
- :mod:`atmom.bc.data`: demonstration datasets (in memory; HDF5 files in robomimic's layout),
  splits and the training mix.
- :mod:`atmom.bc.export`: a dataset file as a Minari dataset (needs ``atmom[minari]``).
- :mod:`atmom.bc.train`: ``make_train(config, data)`` -> a pure ``train(key)``; many seeds in one
  jit.
- :mod:`atmom.bc.fit`: the chunked driver with checkpoints (resumable training).
- :mod:`atmom.bc.checkpoint`: orbax checkpoints with a config fingerprint and checksums.
- :mod:`atmom.bc.evaluate`: closed-loop success of trained policies and interval estimates.
- :mod:`atmom.bc.stats`: paired comparisons, Holm's correction across a study, verdicts, sizing.
- :mod:`atmom.bc.sharding`: spreading seeds over devices and processes.
- :mod:`atmom.bc.step`, :mod:`atmom.bc.arrays`: the optimizer step (and a plug-in's contract),
  the data as the trainer takes them.
- :mod:`atmom.bc.bcnd`: the BCND baseline (self-weighted behavioral cloning).
- :mod:`atmom.bc.step_trace`: what each optimizer step of a run saw.

Each submodule is imported on first use (``atmom.bc.policy`` after ``import atmom.bc``), so that
``import atmom.bc`` is cheap and a missing extra fails in one line naming it, when the module
that needs it is reached.
"""

import importlib
import pkgutil

# The public submodules, read from the package's folder (a listing; nothing is imported).
_SUBMODULES = frozenset(m.name for m in pkgutil.iter_modules(__path__)
                        if not m.name.startswith("_"))


def __getattr__(name: str):
    # PEP 562: only called for names not already set, i.e. before the submodule's first import.
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_SUBMODULES})
