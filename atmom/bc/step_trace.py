"""Step traces: what each optimizer step of a BC run saw (``make_train(..., trace_steps=True)``).

The Student-t weight is recomputed from the gradient and the optimizer states before and after
the step (:func:`atmom.optim.optimizers.student_t_weights`), so tracing adds no state and leaves
the trained parameters bit-identical.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from atmom.optim.optimizers import dof_factors, optimizer_by_name, student_t_weights


class StepTrace(NamedTuple):
    r"""What ``make_train(..., trace_steps=True)`` records at every optimizer step (leading axis:
    the step, 1..num_steps).

    Attributes:
        loss: the mini-batch NLL the step's gradient came from.
        n_deviation: how many of the step's ``batch_size`` sampled pairs (with multiplicity) are
            flagged ``data.deviation`` (an amateur's deviation from the expert behaviour).
        n_amateur: how many are ``data.is_amateur`` (from an amateur's demo), likewise.
        weight: the Student-t weight :math:`w` of each t-momentum leaf in this step,
            ``(n_leaves,)`` in ``jax.tree.leaves`` order; None for optimizers without.
        weight_median: the median of ``weight`` over the leaves; None likewise.
        k: the dof factor :math:`k` (:math:`\nu = k d`) of each leaf that this step's :math:`w`
            used; None likewise.
    """

    loss: jax.Array
    n_deviation: jax.Array
    n_amateur: jax.Array
    weight: jax.Array | None = None
    weight_median: jax.Array | None = None
    k: jax.Array | None = None


# Named optimizers whose state student_t_weights reads (t-Adam, At-Adam and their AdamW forms).
_TRACEABLE = ("t_adam", "at_adam", "t_adamw", "at_adamw")


def _weight_fn(config, has_dof: bool) -> Callable | None:
    """``(grads, old opt state, new opt state) -> w per leaf`` for the step trace, or None for an
    optimizer without t-momentum."""
    if not has_dof:
        return None
    if not (isinstance(config.optimizer, str) and config.optimizer in _TRACEABLE):
        name = config.optimizer if isinstance(config.optimizer, str) else "a custom optimizer"
        raise ValueError(f"trace_steps records the Student-t weight of {', '.join(_TRACEABLE)} "
                         f"only, not of {name}")
    eps = config.optimizer_kwargs.get(
        "eps", inspect.signature(optimizer_by_name(config.optimizer)).parameters["eps"].default)
    return lambda grads, old, new: student_t_weights(grads, old, new, eps=eps)


def make_tracer(config, has_dof: bool, batch_indices: Callable, grad: Callable) -> Callable:
    """``(arrays, old TrainState, new opt state, batch, loss) -> StepTrace`` for the run of
    ``config`` (an ``atmom.bc.train.TrainConfig``): ``batch_indices(arrays, state)`` gives the
    step's pair indices as the trainer samples them, ``grad(net, batch)`` the built-in step's
    gradient, ``has_dof`` whether the optimizer has t-momentum leaves."""
    weight_fn = _weight_fn(config, has_dof)

    def tracer(arr, state, new_opt_state, batch, loss) -> StepTrace:
        if arr.deviation is None or arr.is_amateur is None:
            raise ValueError("trace_steps needs the arrays' pair flags: "
                             "atmom.bc.arrays.train_arrays(data, trace=True)")
        # The same indices as sample() draws for this state (same key, same op).
        idx, _ = batch_indices(arr, state)
        n_dev = jnp.sum(arr.deviation[idx], dtype=jnp.int32)
        n_am = jnp.sum(arr.is_amateur[idx], dtype=jnp.int32)
        if weight_fn is None:
            return StepTrace(loss, n_dev, n_am)
        # The step's gradient again: the same ops on the same inputs, which XLA computes once.
        w = weight_fn(grad(state.net, batch), state.opt_state, new_opt_state)
        return StepTrace(loss, n_dev, n_am, w, jnp.median(w), dof_factors(new_opt_state))

    return tracer
