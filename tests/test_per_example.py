"""Per-example t-Adam / At-Adam (atmom.optim.per_example): against a float64 transcription of its
equations (tests/per_example_reference.py), its batch-of-one reduction to t-Adam / At-Adam
(Algorithm 1), Adam on the batch mean at k = inf, an outlier demonstration, and its guards."""

from __future__ import annotations

import doctest
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from algorithm1 import heavy_stream
from per_example_reference import contaminated_stream, per_example_adam

import atmom
from atmom.optim import per_example

SHAPES = [(3,), (2, 4), ()]
INF = float("inf")


@functools.cache
def _runner(factory: str, per_ex: bool):
    """A jitted replay of ``atmom.<factory>(*hparams)`` over a fixed gradient stream (leaves
    ``(steps, [B,] *shape)``), from zero params; the hyperparameters are traced, so one compile
    serves every value. Returns the trajectories of params, W, z_mean, z_var, k and, for the
    per-example transforms, the examples' weights."""

    def run(hparams, grads):
        tx = getattr(atmom, factory)(*hparams)
        p0 = [jnp.zeros(g.shape[2:] if per_ex else g.shape[1:]) for g in grads]

        def step(carry, g):
            p, s = carry
            u, new = tx.update(list(g), s, p)
            p = optax.apply_updates(p, u)
            inner = new[0]
            w = (atmom.per_example_weights(list(g), s, new, eps=hparams[3]) if per_ex
                 else jnp.zeros(()))
            zeros = jnp.zeros_like(inner.k)
            return (p, new), (p, inner.weight_sum, getattr(inner, "z_mean", zeros),
                              getattr(inner, "z_var", zeros), inner.k, w)

        return jax.lax.scan(step, (p0, tx.init(p0)), grads)[1]

    jitted = jax.jit(run)
    return lambda hparams, grads: jax.tree.map(
        np.asarray, jitted(jnp.asarray(hparams, jnp.float32), [jnp.asarray(g) for g in grads]))


@pytest.mark.parametrize("factory, hparams", [
    ("per_example_at_adam", (1e-2, 0.9, 0.999, 1e-8, 1.0, 0.9)),
    ("per_example_at_adam", (1e-2, 0.8, 0.99, 1e-8, 2.0, 0.999)),
    ("per_example_t_adam", (1e-2, 0.9, 0.999, 1e-8, 1.0)),
    ("per_example_t_adam", (1e-2, 0.9, 0.999, 1e-8, INF)),
])
def test_matches_float64_transcription(factory, hparams):
    # 60 steps of batches of 8 with 10 % whole-example outliers (x30), leaves of d = 1, 3, 8.
    grads = contaminated_stream(0, SHAPES, 60, 8)
    params, W, z_mean, z_var, k, w = _runner(factory, True)(hparams, grads)
    lr, b1, b2, eps, k0 = hparams[:5]
    ref = per_example_adam(grads, lr, b1, b2, eps, k0, hparams[5] if len(hparams) > 5 else None)
    for i in range(len(SHAPES)):
        np.testing.assert_allclose(W[:, i], ref["W"][i], rtol=1e-4)
        np.testing.assert_allclose(z_mean[:, i], ref["z_mean"][i], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(z_var[:, i], ref["z_var"][i], rtol=1e-4)
        np.testing.assert_allclose(k[:, i], ref["k"][i], rtol=1e-3)
        np.testing.assert_allclose(w[:, :, i], ref["w"][i], rtol=1e-3, atol=1e-30)
        np.testing.assert_allclose(params[i], ref["params"][i], rtol=1e-4, atol=3e-3 * lr)
    # The stream's outliers must matter, or the comparison above would not see the weights.
    if np.isfinite(k0):
        assert np.median(np.stack(ref["w"])[:, 10:]) > 20 * np.stack(ref["w"])[:, 10:].min()


@pytest.mark.parametrize("base, hparams", [
    ("at_adam", (1e-2, 0.9, 0.999, 1e-8, 1.0, 0.9)),
    ("t_adam", (1e-2, 0.9, 0.999, 1e-8, 2.0)),
])
def test_batch_of_one_is_algorithm1(base, hparams):
    # B = 1: s = v, w_bar = w, g_bar = g and V_B = 0, so the transform is t-Adam / At-Adam. The
    # two programs differ only where XLA contracts a multiply-add, so to float rounding.
    grads = heavy_stream(1, SHAPES, 80)
    ours = _runner(f"per_example_{base}", True)(hparams, [g[:, None] for g in grads])
    theirs = _runner(base, False)(hparams, grads)
    for a, b in zip(ours[:5], theirs[:5], strict=True):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_allclose(x, y, rtol=2e-5, atol=1e-7)


def test_infinite_dof_is_adam_on_the_batch_mean():
    grads = contaminated_stream(2, SHAPES, 40, 4)
    ours = _runner("per_example_t_adam", True)((1e-2, 0.9, 0.999, 1e-8, INF), grads)[0]
    adam = _runner("t_adam", False)((1e-2, 0.9, 0.999, 1e-8, INF), [g.mean(1) for g in grads])[0]
    for x, y in zip(ours, adam, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-9)


def test_outliers_in_every_batch_are_rejected_per_example_not_by_batch():
    # Every batch of 32 holds 3 examples shifted by +10 (one-sided, like an amateur's bias): the
    # batch means carry +0.94 and look alike, so batch-level At-Adam weights them all alike and
    # its momentum settles on the contaminated mean; the per-example weights drop the three.
    rng = np.random.default_rng(0)
    steps, batch, d, mu = 400, 32, 10, 0.5
    g = mu + rng.normal(size=(steps, batch, d))
    g[:, :3] += 10.0
    g = jnp.asarray(g, jnp.float32)

    def run(tx, weights, grads):
        p = {"w": jnp.zeros(d)}

        def step(s, gt):
            _, new = tx.update({"w": gt}, s, p)
            return new, weights({"w": gt}, s, new)[..., 0]

        return jax.lax.scan(step, tx.init(p), grads)

    s_pe, w_pe = jax.jit(lambda g: run(atmom.scale_by_per_example_at_adam(),
                                       atmom.per_example_weights, g))(g)
    s_at, w_at = jax.jit(lambda g: run(atmom.scale_by_at_adam(), atmom.student_t_weights, g))(
        g.mean(1))
    bias_pe = float(np.mean(s_pe.mu["w"])) / (1 - 0.9**steps) - mu
    bias_at = float(np.mean(s_at.mu["w"])) / (1 - 0.9**steps) - mu
    shift = 3 / 32 * 10.0
    assert bias_at > 0.8 * shift  # batch-level: barely reacts
    assert abs(bias_pe) < 0.15 * bias_at
    w_pe, w_at = np.asarray(w_pe)[-50:], np.asarray(w_at)[-50:]
    assert w_pe[:, :3].max() < 0.1 * np.median(w_pe[:, 3:])
    assert w_at.max() < 1.5 * w_at.min()  # no batch stands out


@pytest.fixture(scope="module")
def odd_leaves():
    """Params with an int leaf (whose per-example gradient is float0) and an empty leaf, and
    per-example gradients of batch 8."""
    params = {"w": jnp.ones(3), "n": jnp.array(3, jnp.int32), "e": jnp.zeros((0, 4))}

    def loss(p, x):
        return jnp.sum((p["w"] - x) ** 2) + jnp.sum(p["e"])

    xs = jnp.linspace(-2.0, 2.0, 8)[:, None] * jnp.ones((8, 3))
    grads = jax.vmap(jax.grad(loss, allow_int=True), in_axes=(None, 0))(params, xs)
    return params, grads


def test_int_and_empty_leaves_stay_finite_and_still(odd_leaves):
    params, grads = odd_leaves
    tx = atmom.per_example_at_adam(1e-2)

    @jax.jit
    def steps(p, s):
        for _ in range(3):
            u, s = tx.update(grads, s, p)
            p = optax.apply_updates(p, u)
        return p, s

    state = tx.init(params)
    p, s = steps(params, state)
    inner = s[0]
    assert int(p["n"]) == 3 and p["e"].shape == (0, 4) and jnp.all(p["w"] != 1.0)
    for name in ("weight_sum", "z_mean", "z_var", "k"):
        assert np.all(np.isfinite(getattr(inner, name))), name
    # The int and empty leaves keep their initial statistics; the float leaf's moved.
    idx = {path[0].key: i for i, (path, _) in
           enumerate(jax.tree_util.tree_flatten_with_path(params)[0])}
    for name in ("e", "n"):
        assert inner.k[idx[name]] == state[0].k[idx[name]]
    assert inner.k[idx["w"]] != state[0].k[idx["w"]]
    assert jax.tree.structure(atmom.dof_factors(s, like=params)) == jax.tree.structure(params)


def test_batch_gradients_fail_in_one_line(odd_leaves):
    params, grads = odd_leaves
    tx = atmom.optimizer_by_name("per_example_at_adam")(1e-3)
    assert tx is not None and atmom.optimizer_by_name("per_example_t_adam") is \
        atmom.per_example_t_adam
    state = tx.init(params)
    batch_grads = jax.grad(lambda p: jnp.sum(p["w"] ** 2) + jnp.sum(p["e"]))(
        {"w": params["w"], "e": params["e"], "n": jnp.zeros(())})
    with pytest.raises(ValueError, match=r"leading batch axis.*gradient\['e'\] has shape \(0, 4\)"
                                         r" for params of shape \(0, 4\)") as err:
        tx.update(batch_grads, state)
    assert "\n" not in str(err.value)
    mixed = dict(grads, w=jnp.ones((5, 3)))
    with pytest.raises(ValueError, match=r"one batch size B >= 1, got \[5, 8\]"):
        tx.update(mixed, state)


def test_bad_hyperparameters_are_refused():
    with pytest.raises(ValueError, match="k_init must be finite and > 0"):
        atmom.per_example_at_adam(1e-3, k_init=INF)
    with pytest.raises(ValueError, match="dof_decay must be in"):
        atmom.per_example_at_adam(1e-3, dof_decay=1.0)
    with pytest.raises(ValueError, match="k_dof must be > 0"):
        atmom.per_example_t_adam(1e-3, k_dof=0.0)
    with pytest.raises(ValueError, match="b1 must be in"):
        atmom.scale_by_per_example_t_adam(b1=1.0)


def test_vmap_over_seeds_equals_a_loop():
    grads = contaminated_stream(3, [(4,)], 3, 16)[0]  # 3 "seeds" of one batch each
    tx = atmom.per_example_at_adam(1e-2, dof_decay=0.9)
    p = jnp.zeros(4)

    def one(g):
        u, s = tx.update(g, tx.init(p), p)
        return u, s[0].k

    many = jax.jit(jax.vmap(one))(jnp.asarray(grads))
    for i in range(3):
        single = jax.jit(one)(jnp.asarray(grads[i]))
        for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(many), strict=True):
            np.testing.assert_allclose(a, b[i], rtol=1e-6, atol=1e-12)


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_docstring_examples_run():
    result = doctest.testmod(per_example, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
