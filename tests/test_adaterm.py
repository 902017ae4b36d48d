"""AdaTerm against a float64 NumPy transcription of its equations, the generic optax battery,
dof adaptation and robustness to outliers."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from optimizer_battery import Case, battery_tests, grad_stream, params, regression_errors, run

import atmom

INF = float("inf")
_TINY32 = float(np.finfo(np.float32).tiny)



def _adaterm_adaptive_bias(learning_rate, k_dof=1.0, dof_decay=0.9):
    # A named signature: optax.inject_hyperparams inspects it to find what it may inject.
    return atmom.adaterm(learning_rate, k_dof=k_dof, dof_decay=dof_decay,
                         adaptive_bias_correction=True)


CASES = {
    "adaterm": Case(atmom.adaterm),
    "adaterm_adaptive_bias": Case(_adaterm_adaptive_bias, (("k_dof", 2.0), ("dof_decay", 0.5))),
}

# Defines test_battery_* here, each parametrized over CASES (see optimizer_battery.py).
globals().update(battery_tests(CASES, fast=("adaterm",)))


# --------------------------------------------------------------- float64 NumPy transcription


def _reference(init, grads, lr, b1, b2, eps, k_min, dof_decay, dof_init, adaptive_bias):
    """AdaTerm written out leaf by leaf in float64, straight from the equations of the paper's
    algorithm (see atmom.optim.adaterm); returns the params after every step and the final dofs."""
    p = [np.asarray(x, np.float64) for x in init]
    m = [np.zeros_like(x) for x in p]
    v = [np.zeros_like(x) for x in p]
    s = [np.full_like(x, eps**2) for x in p]
    nu = [max(k_min + eps, dof_init) for _ in p]
    c1 = [0.0 for _ in p]
    c2 = [0.0 for _ in p]
    traj = []
    for t in range(1, grads[0].shape[0] + 1):
        for i in range(len(p)):
            g = np.asarray(grads[i][t - 1], np.float64)
            dev = (g - m[i]) ** 2
            sig = v[i] + s[i]
            dbar = float(np.mean(dev / sig))
            n = nu[i]
            if math.isinf(n):
                tau, floor = 1.0, np.full_like(g, eps**2)
                new_nu = n
            else:
                w = (n + 1) / (n + dbar)
                w_max = (n + 1) / n
                tau = w / w_max
                floor = np.maximum((dev - dbar * sig) / n, eps**2)
                w_d = w - math.log(max(w, _TINY32))
                w_d_max = max(w_max - math.log(w_max), -math.log(_TINY32))
                tau_d = w_d / w_d_max * (1 - dof_decay)
                target = ((n + 2) / (n + 1) + n) / w_d * (1 - k_min / n) + k_min + eps
                new_nu = (1 - tau_d) * n + tau_d * target
            t1, t2 = tau * (1 - b1), tau * (1 - b2)
            m[i] = (1 - t1) * m[i] + t1 * g
            v[i] = (1 - t2) * v[i] + t2 * dev
            s[i] = (1 - t2) * s[i] + t2 * floor
            nu[i] = new_nu
            c1[i] = (1 - t1) * c1[i] + t1
            c2[i] = (1 - t2) * c2[i] + t2
            bc1, bc2 = (c1[i], c2[i]) if adaptive_bias else (1 - b1**t, 1 - b2**t)
            p[i] = p[i] - lr * (m[i] / bc1) / np.sqrt((v[i] + s[i]) / bc2)
        traj.append([x.copy() for x in p])
    return traj, np.asarray(nu)


REFERENCE_CASES = {
    "defaults": dict(b1=0.9, b2=0.9, eps=1e-5, k_min=1.0, dof_decay=0.9, dof_init=0.0,
                     adaptive_bias=False),
    "adaptive_bias": dict(b1=0.9, b2=0.99, eps=1e-5, k_min=1.0, dof_decay=0.9, dof_init=0.0,
                          adaptive_bias=True),
    "k3_slow_dof": dict(b1=0.8, b2=0.999, eps=1e-4, k_min=3.0, dof_decay=0.99, dof_init=10.0,
                        adaptive_bias=False),
    "fixed_dof": dict(b1=0.9, b2=0.9, eps=1e-5, k_min=2.0, dof_decay=1.0, dof_init=0.0,
                      adaptive_bias=False),
    "infinite_dof": dict(b1=0.9, b2=0.9, eps=1e-5, k_min=INF, dof_decay=0.9, dof_init=0.0,
                         adaptive_bias=False),
}


@pytest.mark.parametrize("case", sorted(REFERENCE_CASES))
def test_matches_float64_transcription(case):
    c = REFERENCE_CASES[case]
    lr, n_steps = 1e-2, 150
    p0 = params()
    leaves, treedef = jax.tree.flatten(p0)
    stream = grad_stream(p0, n_steps, seed=7)
    # A few gross outliers, so that the robust weights, the floor and the dof all act.
    rng = np.random.default_rng(3)
    stream = jax.tree.map(
        lambda g: jnp.where(rng.uniform(size=g.shape[:1]).reshape((-1,) + (1,) * (g.ndim - 1))
                            < 0.1, 50.0 * g, g), stream)
    tx = atmom.adaterm(lr, b1=c["b1"], b2=c["b2"], eps=c["eps"], k_dof=c["k_min"],
                       dof_decay=c["dof_decay"], dof_init=c["dof_init"],
                       adaptive_bias_correction=c["adaptive_bias"])

    def step(carry, g):
        q, s = carry
        u, s = tx.update(g, s, q)
        q = optax.apply_updates(q, u)
        return (q, s), q

    (_, state), traj = jax.jit(lambda q, gs: jax.lax.scan(step, (q, tx.init(q)), gs))(p0, stream)
    ref_traj, ref_nu = _reference([np.asarray(x) for x in leaves],
                                  [np.asarray(g) for g in treedef.flatten_up_to(stream)], lr,
                                  **c)
    ours = treedef.flatten_up_to(traj)
    for i in range(len(leaves)):
        ref = np.stack([r[i] for r in ref_traj])
        # float32 against float64 over 150 steps: agreement to a small fraction of one step.
        np.testing.assert_allclose(np.asarray(ours[i]), ref, rtol=0, atol=2e-4 * lr * 100)
    np.testing.assert_allclose(np.asarray(state[0].k), ref_nu, rtol=1e-3)


def test_infinite_dof_keeps_floor_at_eps_squared():
    p = params()
    _, s = run(atmom.adaterm(1e-2, k_dof=INF, eps=1e-3), p, 20)
    for leaf in jax.tree.leaves(s[0].floor):
        np.testing.assert_allclose(leaf, 1e-6, rtol=1e-6)
    assert bool(jnp.all(jnp.isinf(s[0].k)))


# ----------------------------------------------------------------------------- dof adaptation


def _dof_trace(gaussian: bool, steps=3000):
    """AdaTerm's dof on one 8x8 leaf fed N(0, 1) gradients, optionally with 5 % of the steps
    scaled by 100 (gross outliers); starts at dof_init = 5."""
    p = {"w": jnp.zeros((8, 8))}
    rng = np.random.default_rng(0)
    g = rng.standard_normal((steps, 8, 8))
    if not gaussian:
        g = np.where(rng.uniform(size=(steps, 1, 1)) < 0.05, 100.0 * g, g)
    tx = atmom.scale_by_adaterm(dof_init=5.0)

    def step(s, gi):
        s = tx.update({"w": gi}, s)[1]
        return s, atmom.dof_factors(s)[0]

    _, ks = jax.jit(lambda gs: jax.lax.scan(step, tx.init(p), gs))(jnp.asarray(g, jnp.float32))
    return np.asarray(ks)


def test_dof_rises_on_gaussian_gradients_and_less_with_outliers():
    clean, dirty = _dof_trace(True), _dof_trace(False)
    # Measured (steps 100 / 1000 / 3000): clean 2.68 / 3.54 / 5.64, with outliers 2.60 / 3.05 /
    # 3.58. The early drop is the cold start (v is not bias corrected inside D); afterwards a
    # well-behaved stream raises the dof by at most (1 - dof_decay) / 87.3 per step.
    assert clean[-1] > clean[999] > clean[99], clean[[99, 999, -1]]
    assert clean[-1] > 1.3 * dirty[-1], (clean[-1], dirty[-1])
    assert np.all(dirty >= 1.0) and np.all(np.isfinite(dirty))


# ------------------------------------------------------------------------ robustness is real


@pytest.fixture(scope="module")
def errors():
    return {"adam": regression_errors(optax.adam(1e-2)),
            "adaterm": regression_errors(atmom.adaterm(1e-2))}


@pytest.mark.slow
def test_robust_to_one_sided_outliers(errors):
    ratio = errors["adaterm"]["outliers"] / errors["adam"]["outliers"]
    # Measured (6 seeds, 2000 steps, batch 1, 10 % of +20 outliers): Adam ~2.0, AdaTerm ~0.095,
    # per-seed ratios 0.04 to 0.06.
    assert np.all(ratio < 0.15), ratio
    assert ratio.mean() < 0.1, ratio


def test_converges_on_clean_data(errors):
    # Measured: AdaTerm's clean error ~0.095 vs Adam's ~0.040 (its b2 = 0.9 keeps a noisier
    # scale); both from an initial error ~3.3.
    ours = errors["adaterm"]["clean"]
    assert np.all(ours < 0.2), ours
    assert ours.mean() < 3.0 * errors["adam"]["clean"].mean()


def test_bad_hyperparameters_are_rejected():
    with pytest.raises(ValueError, match="b1"):
        atmom.adaterm(1e-3, b1=1.0)
    with pytest.raises(ValueError, match="b2"):
        atmom.scale_by_adaterm(b2=-0.5)
    with pytest.raises(ValueError, match="eps"):
        atmom.adaterm(1e-3, eps=0.0)
    with pytest.raises(ValueError, match="k_dof"):
        atmom.adaterm(1e-3, k_dof=-1.0)
    with pytest.raises(ValueError, match="dof_decay"):
        atmom.adaterm(1e-3, dof_decay=1.5)
    with pytest.raises(ValueError, match="dof_init"):
        atmom.adaterm(1e-3, dof_init=INF)
    with pytest.raises(ValueError, match="adaptive_bias_correction"):
        atmom.adaterm(1e-3, adaptive_bias_correction=1)


def test_adaterm_state_is_found():
    p = params()
    s = optax.chain(optax.clip_by_global_norm(1.0), atmom.adaterm(1e-3)).init(p)
    assert isinstance(atmom.adaterm_state(s), atmom.ScaleByAdaTermState)
    assert atmom.adaterm_state(optax.adam(1e-3).init(p)) is None
    np.testing.assert_allclose(atmom.dof_factors(s), 1.0 + 1e-5, rtol=1e-6)
