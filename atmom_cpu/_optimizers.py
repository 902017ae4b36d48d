"""The optimizers whose update the kernel's step call applies itself (``update=`` of
:func:`atmom_cpu.make_step`): optax's ``"adam"`` and atmom's ``"t_adam"`` and ``"at_adam"``
(:mod:`atmom.optim.optimizers`), with the hyperparameters below, read from the optimizer
factory's own defaults. ``mu_dtype`` must stay ``None`` (the kernel keeps the moments in float32).
The C++ spells the update out; ``make_step`` checks it against the optax update before use.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any, NamedTuple

from atmom.optim import tmomentum
from atmom.optim.optimizers import optimizer_by_name

STEP_OPTIMIZERS = ("adam", "t_adam", "at_adam")
ALLOWED_KWARGS = {
    "adam": frozenset({"b1", "b2", "eps"}),
    "t_adam": frozenset({"b1", "b2", "eps", "k_dof", "weight_rule"}),
    "at_adam": frozenset({"b1", "b2", "eps", "k_init", "dof_decay", "weight_rule"}),
}


class StepHyper(NamedTuple):
    """One optimizer's hyperparameters as Python numbers (``k_dof`` only for t-Adam,
    ``dof_decay`` only for At-Adam; ``k_init`` lives in the optimizer state)."""

    name: str
    lr: float
    b1: float
    b2: float
    eps: float
    k_dof: float | None
    dof_decay: float | None
    weight_rule: str


def unsupported_reason(optimizer: Any, optimizer_kwargs: Mapping[str, Any],
                       what: str = "atmom_cpu's update") -> str | None:
    """Why the step call cannot apply this optimizer's update, or ``None`` when it can."""
    if not isinstance(optimizer, str) or optimizer not in STEP_OPTIMIZERS:
        name = optimizer if isinstance(optimizer, str) else type(optimizer).__name__
        return f"{what} supports the optimizers {STEP_OPTIMIZERS}, not {name!r}"
    extra = sorted(set(optimizer_kwargs) - ALLOWED_KWARGS[optimizer])
    if extra:
        return (f"{what} supports {optimizer} with {sorted(ALLOWED_KWARGS[optimizer])}, "
                f"not {extra}")
    for key, value in optimizer_kwargs.items():
        if key != "weight_rule" and not isinstance(value, int | float):
            return f"{what} needs {key} as a Python number, got {type(value).__name__}"
    return None


def step_hyper(optimizer: str, optimizer_kwargs: Mapping[str, Any], lr: float) -> StepHyper:
    """The hyperparameters of a supported optimizer (see :func:`unsupported_reason`)."""
    params = inspect.signature(optimizer_by_name(optimizer)).parameters
    kw = {name: params[name].default for name in ALLOWED_KWARGS[optimizer]}
    kw.update(optimizer_kwargs)
    weight_rule = kw.get("weight_rule", tmomentum.WEIGHT_RULES[0])  # Adam has none
    tmomentum.check_weight_rule(weight_rule)
    return StepHyper(optimizer, float(lr), float(kw["b1"]), float(kw["b2"]), float(kw["eps"]),
                     float(kw["k_dof"]) if optimizer == "t_adam" else None,
                     float(kw["dof_decay"]) if optimizer == "at_adam" else None, weight_rule)
