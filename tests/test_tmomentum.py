"""t-Adam against the authors' PyTorch TAdam (golden file) and At-Adam against an independent
float64 NumPy transcription of Algorithm 1 of Ilboudo et al. (2021) (``tests/algorithm1.py``)."""

from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from algorithm1 import assert_matches, heavy_stream, run_with_stats
from algorithm1 import at_adam as reference_at_adam

import atmom
from atmom.optim import tmomentum

GOLDEN = os.path.join(os.path.dirname(__file__), "data", "tmomentum_golden.npz")


def _replay(tx, init, grads):
    """Parameters after every step when ``tx`` is fed the fixed gradient stream ``grads``."""

    def step(carry, g):
        p, s = carry
        u, s = tx.update(list(g), s, p)
        p = optax.apply_updates(p, u)
        return (p, s), p

    p0 = [jnp.asarray(x) for x in init]
    _, traj = jax.jit(lambda p, gs: jax.lax.scan(step, (p, tx.init(p)), gs))(
        p0, [jnp.asarray(g) for g in grads]
    )
    return [np.asarray(t) for t in traj]


@pytest.fixture(scope="module")
def golden():
    with np.load(GOLDEN) as z:
        return {k: z[k] for k in z.files}


def _golden_case(golden, case):
    n = int(golden["n_leaves"])
    k, lr, b1, b2 = (float(x) for x in golden[f"{case}_hparams"])
    grads = [golden[f"grad_{i}"] for i in range(n)]
    init = [golden[f"init_{i}"] for i in range(n)]
    refs = [golden[f"{case}_traj_{i}"] for i in range(n)]
    return k, lr, b1, b2, grads, init, refs


@pytest.mark.parametrize("case", ["k1", "k5", "k1_b08"])
def test_default_t_adam_matches_authors_tadam(golden, case):
    # No options: the default W <- b1 (W + w) (Algorithm 1 line 11, Eq. tadam_modW) is the
    # authors' TAdam recursion, and so is everything else (eps inside D and outside sqrt(v_hat),
    # previous v in D, W0 = b1/(1-b1), bias corrections). Tolerance: 0.1 % of one step lr, i.e. a
    # few float32 ulps of parameters of order 1 after 300 steps of differently ordered float32
    # arithmetic.
    k, lr, b1, b2, grads, init, refs = _golden_case(golden, case)
    tx = atmom.t_adam(lr, b1=b1, b2=b2, k_dof=k)
    sub = int(golden["subsample"])
    for ours, ref in zip(_replay(tx, init, grads), refs, strict=True):
        np.testing.assert_allclose(ours[sub - 1 :: sub], ref, rtol=1e-6, atol=1e-3 * lr)


def test_tnnls2020_weight_rule_differs_from_authors_code(golden):
    # The original W <- (2 b1 - 1)/b1 W + w is a different algorithm after outliers: it must
    # differ from TAdam by far more than rounding on this stream (else the option would be
    # pointless, and the test above could not tell the two rules apart).
    k, lr, b1, b2, grads, init, refs = _golden_case(golden, "k5")
    ours = _replay(atmom.t_adam(lr, b1=b1, b2=b2, k_dof=k, weight_rule="tnnls2020"), init, grads)
    sub = int(golden["subsample"])
    gap = max(float(np.max(np.abs(o[sub - 1 :: sub] - r))) for o, r in zip(ours, refs, strict=True))
    assert gap > 0.1 * lr


def test_renamed_weight_rules_say_what_to_use():
    with pytest.raises(ValueError, match="renamed: use 'tnnls2020'"):
        atmom.t_adam(1e-3, weight_rule="paper")
    with pytest.raises(ValueError, match="renamed: use 'iros2021'"):
        atmom.at_adam(1e-3, weight_rule="tmomentum")


def test_tnnls2020_rule_needs_b1_above_one_half():
    # (2 b1 - 1) / b1 <= 0 for b1 <= 0.5 would send W to its floor at once.
    with pytest.raises(ValueError, match=r"b1 must be in \(0.5, 1\)"):
        atmom.t_adam(1e-3, b1=0.5, weight_rule="tnnls2020")
    atmom.t_adam(1e-3, b1=0.5)  # the default rule has no such limit


# ------------------------------------------------------------- float64 Algorithm 1 (algorithm1.py)


@pytest.mark.parametrize("lam", [0.9, 0.999])
@pytest.mark.parametrize("rule", ["iros2021", "tnnls2020"])
def test_at_adam_matches_float64_algorithm_1(lam, rule):
    # Leaves of d = 1 (where trigamma(1/2) = pi^2/2 is largest), 3, 30 and 12.
    shapes = [(1,), (3,), (6, 5), (2, 2, 3)]
    steps = 150
    lr, b1, b2, eps, k0 = 1e-2, 0.9, 0.999, 1e-8, 1.0
    grads = heavy_stream(11 if lam == 0.9 else 12, shapes, steps)
    kwargs = {} if rule == "iros2021" else {"weight_rule": rule}  # the default is Algorithm 1
    tx = atmom.at_adam(lr, b1=b1, b2=b2, eps=eps, k_init=k0, dof_decay=lam, **kwargs)
    ref = reference_at_adam(grads, lr, b1, b2, eps, k0, lam, rule)
    assert_matches(run_with_stats(tx, grads), ref)


def test_weight_rules_differ_on_the_at_adam_stream():
    # The stream above separates the two W rules (else one test could pass for both).
    grads = heavy_stream(11, [(1,), (3,), (6, 5), (2, 2, 3)], 150)
    a = reference_at_adam(grads, 1e-2, 0.9, 0.999, 1e-8, 1.0, 0.9, "iros2021")
    b = reference_at_adam(grads, 1e-2, 0.9, 0.999, 1e-8, 1.0, 0.9, "tnnls2020")
    assert max(float(np.max(np.abs(x - y))) for x, y in zip(a["W"], b["W"], strict=True)) > 1.0


def test_dof_estimator_step_by_hand():
    # Algorithm 1 lines 3-7 worked by hand for one leaf of d = 4: previous z_mean = 0.5,
    # z_var = 2, D = e^3 (so z = 3 up to eps), lambda = 0.9:
    #   z_var = 0.9 * 2 + 0.9 * 0.1 * (3 - 0.5)^2 = 1.8 + 0.5625 = 2.3625   (line 4)
    #   z_mean = 0.9 * 0.5 + 0.1 * 3 = 0.75                                  (line 5)
    #   b = 2.3625 - trigamma(2) = 2.3625 - (pi^2/6 - 1)                     (line 6)
    #   k = (1 + sqrt(1 + 4 b)) / b                                          (line 7)
    z_mean, z_var, k = tmomentum.aeschliman_step(
        jnp.float32(0.5), jnp.float32(2.0), jnp.float32(math.exp(3.0)),
        tmomentum.trigamma_half(np.asarray([4.0]))[0], 0.9, 1e-8)
    b = 2.3625 - (math.pi**2 / 6.0 - 1.0)
    np.testing.assert_allclose(float(z_var), 2.3625, rtol=1e-6)
    np.testing.assert_allclose(float(z_mean), 0.75, rtol=1e-6)
    np.testing.assert_allclose(float(k), (1.0 + math.sqrt(1.0 + 4.0 * b)) / b, rtol=1e-6)


# ------------------------------------------------------------------------------ core pieces


@pytest.mark.parametrize("k0", [0.1, 1.0, 7.5])
def test_initial_statistics_give_k_init(k0):
    sizes = np.asarray([1.0, 10.0, 1000.0])
    z_var = tmomentum.initial_z_var(k0, sizes)
    b = np.asarray(z_var, np.float64) - tmomentum.trigamma_half(sizes)
    np.testing.assert_allclose((1.0 + np.sqrt(1.0 + 4.0 * b)) / b, k0, rtol=1e-4)


def test_student_t_weight_is_one_for_infinite_dof_and_decreases_with_distance():
    sizes = np.asarray([4.0, 4.0, 4.0])
    d = jnp.asarray([0.0, 4.0, 1e30], jnp.float32)
    np.testing.assert_array_equal(tmomentum.student_t_weight(d, jnp.full(3, jnp.inf), sizes), 1.0)
    w = np.asarray(tmomentum.student_t_weight(d, jnp.ones(3), sizes))
    np.testing.assert_allclose(w[:2], [2.0, 1.0], rtol=1e-6)  # (nu + d)/(nu + D), nu = d = 4
    assert 0.0 <= w[2] < 1e-28


def test_mahalanobis_saturates_instead_of_overflowing():
    g = jnp.asarray([1e30, -1e30], jnp.float32)
    d = tmomentum.mahalanobis_sq(g, jnp.zeros(2), jnp.zeros(2), 1e-8)
    assert np.isfinite(float(d)) and float(d) == np.finfo(np.float32).max
    assert np.isnan(float(tmomentum.mahalanobis_sq(g.at[0].set(jnp.nan), g, g, 1e-8)))


def test_core_rejects_unknown_weight_rule():
    with pytest.raises(ValueError, match="weight_rule must be one of"):
        tmomentum.momentum_coefficients(jnp.ones(1), jnp.ones(1), jnp.ones(1), 0.9, "bogus")
