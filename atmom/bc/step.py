"""The optimizer step of BC training, and the contract of a plug-in step.

A step is one function ``step(net, opt_state, batch) -> (net, opt_state, loss)`` (:data:`StepFn`)
on a :class:`Batch` of normalised observations; the loss is the batch's mean NLL before the step.
:func:`make_step` builds the built-in one; ``atmom.bc.train.make_train(..., step=...)`` takes any
other with the same contract and the same optimizer state (e.g. ``atmom_cpu.make_step``, a C++
kernel that checks itself against :func:`make_step` before use).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from atmom.bc.policy import Policy


class Batch(NamedTuple):
    """One mini-batch as a step function sees it."""

    obs: jax.Array  # (B, ds), normalised with the training set's statistics
    actions: jax.Array  # (B, da)
    weights: jax.Array | None = None  # (B,) per-sample weights of the NLL, or None


# (net, opt_state, Batch) -> (net, opt_state, loss): one optimizer step, the loss being the batch's
# mean NLL before it.
StepFn = Callable[[Any, Any, Batch], tuple[Any, Any, jax.Array]]


def batch_nll(policy: Policy, net, batch: Batch) -> jax.Array:
    """The mean NLL of ``batch`` (each sample's times its weight, if given) under ``net``."""
    # Identity statistics: the loop has normalised the batch already.
    params = {"net": net, "obs_mean": 0.0, "obs_std": 1.0}
    return policy.nll(params, batch.obs, batch.actions, batch.weights)


def make_step(policy: Policy, tx: optax.GradientTransformation, *,
              per_example: bool = False) -> StepFn:
    """The built-in step: the gradient of :func:`batch_nll` by ``jax.value_and_grad``, then
    ``tx``'s update. ``per_example`` hands ``tx`` each sample's gradient instead (leaves with a
    leading batch axis; ``tx`` reduces them), of its weighted NLL, so that their mean is the
    batch gradient; the loss is still the batch mean."""
    loss = lambda net, batch: batch_nll(policy, net, batch)
    value_and_grad = jax.value_and_grad(loss)
    if per_example:
        one = jax.value_and_grad(lambda net, b: loss(net, jax.tree.map(lambda x: x[None], b)))

        def value_and_grad(net, batch):
            losses, grads = jax.vmap(one, in_axes=(None, 0))(net, batch)
            return jnp.mean(losses), grads

    def step(net, opt_state, batch: Batch):
        value, grads = value_and_grad(net, batch)
        updates, opt_state = tx.update(grads, opt_state, net)
        return optax.apply_updates(net, updates), opt_state, value

    return step
