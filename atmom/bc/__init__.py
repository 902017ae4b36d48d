"""Behavioral cloning with the optimizers of :mod:`atmom.optim` (needs ``atmom[bc]``): the
policy, the data, ``make_train(config, data)`` (:mod:`atmom.bc.train`), resumable ``fit`` with
checkpoints, evaluation and statistics, sharding over devices, the BCND baseline and step traces.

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
