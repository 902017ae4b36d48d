"""t-Adam / At-Adam: the generic optax battery, Adam equivalence, their own API, robustness and
numerical safety."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from optimizer_battery import (
    MIXED_PARAMS,
    Case,
    battery_tests,
    grads,
    params,
    regression_errors,
    run,
)

import atmom

INF = float("inf")

# The battery's at_* cases use a fast dof estimate (lambda = 0.99) so that k really moves within
# a short run; the AdamW variants run with weight decay on, except on the convergence problems
# (decay moves the optimum away from the problem's solution).
CASES = {
    "t_adam": Case(atmom.t_adam, (("k_dof", 1.0),)),
    "at_adam": Case(atmom.at_adam, (("dof_decay", 0.99),)),
    "t_adamw": Case(atmom.t_adamw, (("weight_decay", 1e-2),),
                    converge_hparams=(("weight_decay", 0.0),)),
    "at_adamw": Case(atmom.at_adamw, (("dof_decay", 0.99), ("weight_decay", 1e-3)),
                     converge_hparams=(("dof_decay", 0.99), ("weight_decay", 0.0))),
}

# Defines test_battery_* here (jit stability, lax.cond, dtypes, extra args, inject_hyperparams,
# MultiSteps, map_params, abstract init, vmap = loop, convergence on optax's test problems,
# finite state under any finite gradient, apply_if_finite, NaN propagation), parametrized over
# CASES; see optimizer_battery.py.
# t_adam and at_adam in the fast tier; the AdamW variants (same code, plus decay) in the full one.
globals().update(battery_tests(CASES, fast=("t_adam", "at_adam")))


# ----------------------------------------------------------------------- Adam equivalence


@pytest.mark.parametrize("mu_dtype", [None, jnp.float32])
def test_infinite_dof_is_bitwise_optax_adam(mu_dtype):
    p = params()
    ours, s = run(atmom.t_adam(1e-2, k_dof=INF, mu_dtype=mu_dtype), p, 40)
    ref, r = run(optax.adam(1e-2, mu_dtype=mu_dtype), p, 40)
    jax.tree.map(np.testing.assert_array_equal, ours, ref)
    jax.tree.map(np.testing.assert_array_equal, s[0].mu, r[0].mu)
    jax.tree.map(np.testing.assert_array_equal, s[0].nu, r[0].nu)


def test_infinite_dof_matches_optax_adam_in_bfloat16():
    # bf16 moments: the per-leaf coefficient is cast to bf16 before multiplying, optax multiplies
    # by a weakly typed Python float; both round 1 - b1 to the same bf16 value, so results agree
    # to within one bf16 ulp of the (order 1) parameters.
    p = params(jnp.bfloat16)
    ours = run(atmom.t_adam(1e-2, k_dof=INF), p, 20)[0]
    ref = run(optax.adam(1e-2), p, 20)[0]
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(ref), strict=True):
        np.testing.assert_allclose(np.asarray(a, np.float32), np.asarray(b, np.float32), atol=1e-2)


def test_large_dof_approaches_adam():
    p = params()
    # At step 1 v = 0, so D ~ d g^2 / eps ~ 1e9: nu must dwarf that for w to be ~1.
    near = run(atmom.t_adam(1e-2, k_dof=1e15), p, 30)[0]
    ref = run(optax.adam(1e-2), p, 30)[0]
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-5), near, ref)


def test_adamw_decay_and_mask_follow_optax_adamw():
    # With k = inf the t-Adam direction is Adam's, so t_adamw must equal optax.adamw exactly,
    # including which leaves the mask exempts from decay.
    p = params()
    mask = {"w": True, "b": False, "s": True}
    ours = run(atmom.t_adamw(1e-2, k_dof=INF, weight_decay=0.1, mask=mask), p, 10)[0]
    ref = run(optax.adamw(1e-2, weight_decay=0.1, mask=mask), p, 10)[0]
    jax.tree.map(np.testing.assert_array_equal, ours, ref)


# ------------------------------------------------------------------------------ their own API


def test_state_fields_and_statistics_dtypes():
    p = params(jnp.bfloat16)
    s = atmom.scale_by_at_adam().init(p)
    assert isinstance(s, atmom.ScaleByAtAdamState)
    assert s.count.dtype == jnp.int32
    for field in ("weight_sum", "z_mean", "z_var", "k"):
        vec = getattr(s, field)
        assert vec.dtype == jnp.float32 and vec.shape == (3,), field
    np.testing.assert_array_equal(s.weight_sum, 9.0)  # b1 / (1 - b1)
    np.testing.assert_allclose(s.k, 1.0, rtol=1e-6)
    t = atmom.scale_by_t_adam(k_dof=2.5).init(p)
    assert isinstance(t, atmom.ScaleByTAdamState)
    np.testing.assert_array_equal(t.k, 2.5)


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_mu_dtype_is_respected():
    p = params(jnp.bfloat16)
    tx = atmom.scale_by_at_adam(mu_dtype=jnp.float32)
    s = tx.init(p)
    _, s = tx.update(grads(jax.random.PRNGKey(2), p), s)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(s.mu))
    assert all(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(s.nu))


def test_inject_hyperparams_can_change_k_dof_without_recompiling():
    p = params()
    tx = optax.inject_hyperparams(atmom.t_adam)(learning_rate=1e-2, k_dof=1.0)
    s = tx.init(p)
    g = grads(jax.random.PRNGKey(0), p)
    f = jax.jit(tx.update)
    u1, _ = f(g, s, p)
    s.hyperparams["k_dof"] = jnp.full_like(s.hyperparams["k_dof"], INF)
    u2, _ = f(g, s, p)
    assert f._cache_size() == 1
    pairs = zip(jax.tree.leaves(u1), jax.tree.leaves(u2), strict=True)
    assert not all(bool(jnp.all(a == b)) for a, b in pairs)


def test_dof_factors():
    p = params()
    assert atmom.dof_factors(optax.adam(1e-3).init(p)) is None
    t = atmom.t_adam(1e-3, k_dof=3.0).init(p)
    tree = atmom.dof_factors(t, like=p)
    assert jax.tree.structure(tree) == jax.tree.structure(p)
    assert all(float(x) == 3.0 for x in jax.tree.leaves(tree))
    nested = optax.chain(optax.clip_by_global_norm(1.0), optax.inject_hyperparams(atmom.at_adam)(
        learning_rate=1e-3, k_init=0.5))
    np.testing.assert_allclose(atmom.dof_factors(nested.init(p)), 0.5, rtol=1e-5)
    both = optax.chain(atmom.scale_by_t_adam(), atmom.scale_by_at_adam())
    with pytest.raises(ValueError, match="2 t-momentum states"):
        atmom.dof_factors(both.init(p))
    assert len(atmom.t_momentum_states(both.init(p))) == 2
    with pytest.raises(ValueError, match="leaves"):
        atmom.dof_factors(t, like={"only": 1.0})


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_student_t_weights_pass_the_int_and_empty_leaves_through():
    floats = {"b": MIXED_PARAMS["b"], "w": MIXED_PARAMS["w"]}
    g_floats = grads(jax.random.PRNGKey(5), floats)
    g = {**g_floats, "count": jnp.asarray([1, 2, 3, 4], jnp.int32), "empty": jnp.zeros((0, 3))}
    tx = atmom.scale_by_at_adam(dof_decay=0.9)
    weights = []
    for p, grad in ((MIXED_PARAMS, g), (floats, g_floats)):
        s = tx.init(p)
        _, s = tx.update(grad, s)  # a second step, so that D is not dominated by v = 0
        _, new = tx.update(grad, s)
        weights.append(atmom.student_t_weights(grad, s, new))
    w, w_ref = weights
    # Leaves in order b, count, empty, w.
    np.testing.assert_array_equal(w[1:3], [1.0, 1.0])
    np.testing.assert_allclose(w[jnp.asarray([0, 3])], w_ref, rtol=1e-6)
    assert bool(jnp.all(w_ref < 1))


def test_map_params_leaves_the_statistics_alone():
    tx = atmom.at_adam(1e-2)
    s = tx.init(params())
    mapped = optax.tree.map_params(tx, lambda x: x + 1.0, s)
    np.testing.assert_array_equal(mapped[0].weight_sum, s[0].weight_sum)
    np.testing.assert_array_equal(mapped[0].z_var, s[0].z_var)


def test_bad_hyperparameters_are_rejected():
    with pytest.raises(ValueError, match="b1"):
        atmom.t_adam(1e-3, b1=1.0)
    with pytest.raises(ValueError, match="b2"):
        atmom.at_adam(1e-3, b2=-0.1)
    with pytest.raises(ValueError, match="eps"):
        atmom.scale_by_t_adam(eps=0.0)
    with pytest.raises(ValueError, match="k_dof"):
        atmom.t_adam(1e-3, k_dof=0.0)
    with pytest.raises(ValueError, match="k_init"):
        atmom.at_adam(1e-3, k_init=INF)
    with pytest.raises(ValueError, match="dof_decay"):
        atmom.at_adam(1e-3, dof_decay=1.0)
    with pytest.raises(ValueError, match="weight_rule"):
        atmom.t_adam(1e-3, weight_rule="torch")


@pytest.mark.slow
@pytest.mark.parametrize("scale_by", [atmom.scale_by_t_adam, atmom.scale_by_at_adam])
def test_forced_reduction_matches_auto(scale_by):
    # 70 leaves: "auto" takes the fused path; forcing either path gives the same trajectory.
    p = {f"x{i:02d}": jnp.full((3 + i % 5,), 0.1 * (i % 7)) for i in range(70)}
    auto = run(optax.chain(scale_by(), optax.scale_by_learning_rate(1e-2)), p, 5)[0]
    for reduction in ("per_leaf", "fused"):
        tx = optax.chain(scale_by(reduction=reduction), optax.scale_by_learning_rate(1e-2))
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
                     run(tx, p, 5)[0], auto)
    with pytest.raises(ValueError, match="reduction"):
        scale_by(reduction="segments")


def test_nan_gradient_without_guard_propagates_into_the_state_like_adam():
    # The documented choice: at_adam alone does not mask non-finite gradients (optax.adam does
    # not either); the NaN reaches that leaf's moment and its dof estimate.
    tx = atmom.at_adam(1e-3)
    p = {"m": jnp.zeros((4, 3)), "s": jnp.zeros(())}
    g = {"m": jnp.ones((4, 3)), "s": jnp.asarray(jnp.nan)}
    _, s = tx.update(g, tx.init(p))
    assert bool(jnp.isnan(s[0].mu["s"])) and bool(jnp.isnan(s[0].k[1]))
    assert not bool(jnp.any(jnp.isnan(s[0].mu["m"]))) and bool(jnp.isfinite(s[0].k[0]))


# --------------------------------------------------------------------------------- sharding


_SHARDING_SCRIPT = textwrap.dedent(
    """
    import jax, jax.numpy as jnp, optax, atmom
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    assert jax.device_count() == 8, jax.devices()
    mesh = Mesh(jax.devices(), ("x",))
    shard = NamedSharding(mesh, P("x"))
    params = {"a": jax.device_put(jnp.ones((16, 4)), shard),
              "b": jax.device_put(jnp.ones((8,)), shard)}
    for tx in (atmom.t_adam(1e-2), atmom.at_adam(1e-2)):
        state = jax.jit(tx.init)(params)
        _, state = jax.jit(tx.update)(params, state, params)
        for name in ("mu", "nu"):
            tree = getattr(state[0], name)
            for key in params:
                assert tree[key].sharding.is_equivalent_to(params[key].sharding, 2), (name, key)
        assert state[0].k.shape == (2,)
    print("ok")
    """
)


@pytest.mark.slow
def test_state_sharding_follows_params_on_8_host_devices():
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=8"
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    res = subprocess.run([sys.executable, "-c", _SHARDING_SCRIPT], env=env, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0 and "ok" in res.stdout, res.stderr[-2000:]


# ------------------------------------------------------------------------ robustness is real


@pytest.fixture(scope="module")
def errors():
    txs = {"adam": optax.adam(1e-2), "t_adam": atmom.t_adam(1e-2), "at_adam": atmom.at_adam(1e-2)}
    return {name: regression_errors(tx) for name, tx in txs.items()}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["t_adam", "at_adam"])
def test_robust_to_one_sided_outliers(errors, name):
    ratio = errors[name]["outliers"] / errors["adam"]["outliers"]
    # Measured (6 seeds, 2000 steps): ratios about 0.1; Adam's error ~2 is the +2 bias that 10 %
    # of +20 outliers put on the intercept. Every seed must win by a wide margin.
    assert np.all(ratio < 0.35), ratio
    assert ratio.mean() < 0.25, ratio


@pytest.mark.parametrize("name", ["t_adam", "at_adam"])
def test_no_worse_than_adam_on_clean_data(errors, name):
    adam, ours = errors["adam"]["clean"], errors[name]["clean"]
    # Measured: both at Adam's noise floor (means ~0.04 from an initial error ~3.3); single seeds
    # at that floor scatter by 2x either way, so the per-seed check is convergence, not a ratio.
    assert ours.mean() <= 1.25 * adam.mean(), (ours, adam)
    assert np.all(ours < 0.15), ours


def test_t_momentum_states_through_every_wrapper_in_tree_order():
    # optax.tree_utils' search finds the states through nested wrappers, vmapped states included,
    # keeps tree order and ignores another optimizer's field named k.
    class OtherState(NamedTuple):
        k: jax.Array

    def other():
        return optax.GradientTransformation(lambda p: OtherState(jnp.zeros(3)),
                                            lambda u, s, p=None: (u, s))

    p = params()
    tx = optax.MultiSteps(optax.apply_if_finite(optax.chain(
        other(), optax.inject_hyperparams(atmom.t_adam)(learning_rate=1e-3, k_dof=2.0),
        atmom.scale_by_at_adam(k_init=0.5)), 3), 2)
    found = atmom.t_momentum_states(tx.init(p))
    assert [type(s).__name__ for s in found] == ["ScaleByTAdamState", "ScaleByAtAdamState"]
    with pytest.raises(ValueError, match=r"2 t-momentum states \(.*\[1\].*\[2\]\)"):
        atmom.dof_factors(tx.init(p))
    one = optax.MultiSteps(optax.chain(other(), atmom.at_adam(1e-3, k_init=0.5)), 2)
    batched = jax.vmap(one.init)(jax.tree.map(lambda x: jnp.stack([x, x]), p))
    k = atmom.dof_factors(batched)
    assert k.shape == (2, len(jax.tree.leaves(p)))
    np.testing.assert_allclose(k, 0.5, rtol=1e-5)
