"""t-momentum SGD / AdaBelief / Yogi / RAdam: optax equivalence at k = inf, the generic battery,
robustness to outliers, the name registry."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from optimizer_battery import Case, battery_tests, params, regression_errors, run

import atmom

INF = float("inf")

# The battery's at_* cases use a fast dof estimate so that k really moves within a short run.
CASES = {
    "t_sgd": Case(atmom.t_sgd, converge_lr=1e-3),
    "at_sgd": Case(atmom.at_sgd, (("dof_decay", 0.99),), converge_lr=1e-3),
    "t_adabelief": Case(atmom.t_adabelief, (("k_dof", 2.0),)),
    "at_adabelief": Case(atmom.at_adabelief, (("dof_decay", 0.99),)),
    "t_yogi": Case(atmom.t_yogi),
    "at_yogi": Case(atmom.at_yogi, (("dof_decay", 0.99),)),
    # Measured on Rosenbrock from a peak lr 1e-2, cosine-decayed: after 20k steps t-RAdam ends
    # 1.8e-3 from the optimum and at-RAdam 1.2e-7 (at-RAdam 6.1e-2 after 10k).
    "t_radam": Case(atmom.t_radam, converge_steps=20_000),
    "at_radam": Case(atmom.at_radam, (("dof_decay", 0.99),), converge_steps=20_000),
}

# Defines test_battery_* here, each parametrized over CASES (see optimizer_battery.py).
# One fixed-k and one adaptive variant in the fast tier (family.py is one code path for all four
# bases); the other six in the full suite.
globals().update(battery_tests(CASES, fast=("t_sgd", "at_yogi")))


# ---------------------------------------------------------------------------- optax equivalence


def _mu_from_zero(tx: optax.GradientTransformation) -> optax.GradientTransformation:
    """``tx`` (an optax Yogi) with its first moment started at 0, as the t-momentum starts it and
    optax >= 0.2.9 does; optax 0.2.5-0.2.8 start it at ``initial_accumulator_value``."""

    def init(p):
        return optax.tree_utils.tree_set(tx.init(p), mu=optax.tree.zeros_like(p))

    return optax.GradientTransformation(init, tx.update)


EQUIVALENT = {
    "sgd": (lambda: atmom.t_sgd(1e-2, momentum=0.9, k_dof=INF),
            lambda: optax.sgd(1e-2, momentum=0.9)),
    "adabelief": (lambda: atmom.t_adabelief(1e-2, k_dof=INF), lambda: optax.adabelief(1e-2)),
    "yogi": (lambda: atmom.t_yogi(1e-2, k_dof=INF), lambda: _mu_from_zero(optax.yogi(1e-2))),
    "radam": (lambda: atmom.t_radam(1e-2, k_dof=INF), lambda: optax.radam(1e-2)),
    "adabelief_b08": (lambda: atmom.t_adabelief(3e-2, b1=0.8, b2=0.99, eps=1e-8, k_dof=INF),
                      lambda: optax.adabelief(3e-2, b1=0.8, b2=0.99, eps=1e-8)),
    "radam_threshold": (lambda: atmom.t_radam(1e-2, b2=0.9, threshold=3.0, k_dof=INF),
                        lambda: optax.radam(1e-2, b2=0.9, threshold=3.0)),
}


@pytest.mark.parametrize("name", sorted(EQUIVALENT))
def test_infinite_dof_is_bitwise_optax(name):
    ours_tx, ref_tx = (f() for f in EQUIVALENT[name])
    p = params()
    ours, s = run(ours_tx, p, 40)
    ref, r = run(ref_tx, p, 40)
    jax.tree.map(np.testing.assert_array_equal, ours, ref)
    # The stored moments too: optax's mu / nu (or the SGD trace) bit for bit.
    ref_mu = r[0].trace if name == "sgd" else r[0].mu
    jax.tree.map(np.testing.assert_array_equal, s[0].mu, ref_mu)
    if name != "sgd":
        jax.tree.map(np.testing.assert_array_equal, s[0].nu, r[0].nu)


def test_yogi_initial_accumulator_and_eps_root_follow_optax():
    p = params()
    ours, _ = run(optax.chain(atmom.scale_by_t_yogi(eps_root=1e-8, initial_accumulator_value=0.1,
                                                    k_dof=INF),
                              optax.scale_by_learning_rate(1e-2)), p, 30)
    ref, _ = run(optax.chain(_mu_from_zero(optax.scale_by_yogi(eps_root=1e-8,
                                                               initial_accumulator_value=0.1)),
                             optax.scale_by_learning_rate(1e-2)), p, 30)
    jax.tree.map(np.testing.assert_array_equal, ours, ref)


def test_sgd_accumulator_dtype_follows_optax():
    p = params()
    ours, s = run(atmom.t_sgd(1e-2, k_dof=INF, accumulator_dtype=jnp.bfloat16), p, 20)
    ref, r = run(optax.sgd(1e-2, momentum=0.9, accumulator_dtype=jnp.bfloat16), p, 20)
    jax.tree.map(np.testing.assert_array_equal, ours, ref)
    assert all(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(s[0].mu))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["t_sgd", "t_adabelief", "t_yogi", "t_radam"])
def test_finite_dof_differs_from_plain(name):
    # The weighting acts: on a heavy-tailed stream k = 1 must not reproduce k = inf.
    factory = getattr(atmom, name)
    p = params()
    lr = 1e-3 if name == "t_sgd" else 1e-2
    a, _ = run(factory(lr), p, 30)
    b, _ = run(factory(lr, k_dof=INF), p, 30)
    diff = max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree.leaves(a),
                                                              jax.tree.leaves(b), strict=True))
    assert diff > 1e-4


@pytest.mark.parametrize("name", ["at_sgd", "at_adabelief", "at_yogi", "at_radam"])
def test_adaptive_dof_moves_and_is_found(name):
    p = params()
    _, s = run(getattr(atmom, name)(1e-3, k_init=1.0, dof_decay=0.9), p, 50)
    k = atmom.dof_factors(s)
    assert k.shape == (3,) and bool(jnp.all(jnp.isfinite(k))) and bool(jnp.all(k > 0))
    assert bool(jnp.all(jnp.abs(k - 1.0) > 1e-3)), k
    assert len(atmom.t_momentum_states(s)) == 1
    assert isinstance(atmom.t_momentum_states(s)[0], atmom.AtMomentumState)


# ------------------------------------------------------------------------ robustness is real


PLAIN = {
    "sgd": (lambda: optax.sgd(1e-3, momentum=0.9), "t_sgd", "at_sgd", 1e-3),
    "adabelief": (lambda: optax.adabelief(1e-2), "t_adabelief", "at_adabelief", 1e-2),
    "yogi": (lambda: optax.yogi(1e-2), "t_yogi", "at_yogi", 1e-2),
    "radam": (lambda: optax.radam(1e-2), "t_radam", "at_radam", 1e-2),
}
# Measured (6 seeds, 2000 steps, batch 1): mean ratio to the plain optimizer with 10 % of +20
# outliers: t_sgd 0.10, at_sgd 0.06, t_adabelief 0.16, t_yogi 0.28, t_radam 0.47 (the largest
# single-seed ratio, t_radam's, 0.73). Bounds leave room for other seeds, not for a tie.
MAX_MEAN_RATIO = {"sgd": 0.3, "adabelief": 0.35, "yogi": 0.5, "radam": 0.65}


@pytest.fixture(scope="module")
def errors():
    cache = {}

    def get(name):
        if name not in cache:
            if name in PLAIN:
                tx = PLAIN[name][0]()
            else:
                plain = next(v for v in PLAIN.values() if name in v[1:3])
                tx = getattr(atmom, name)(plain[3])
            cache[name] = regression_errors(tx)
        return cache[name]

    return get


@pytest.mark.slow
@pytest.mark.parametrize("plain", sorted(PLAIN))
@pytest.mark.parametrize("variant", ["t", "at"])
def test_robust_to_one_sided_outliers(errors, plain, variant):
    name = PLAIN[plain][1 if variant == "t" else 2]
    base = errors(plain)["outliers"]
    ours = errors(name)["outliers"]
    ratio = ours / base
    assert np.all(ratio < 0.85), (name, ratio)
    assert ratio.mean() < MAX_MEAN_RATIO[plain], (name, ratio)


# t-SGD in the fast tier (the family's one code path); the other bases in the full suite.
@pytest.mark.parametrize("plain", [p if p == "sgd" else pytest.param(p, marks=pytest.mark.slow)
                                   for p in sorted(PLAIN)])
def test_converges_on_clean_data(errors, plain):
    # Measured clean means (plain / t): sgd 0.041 / 0.039, adabelief 0.044 / 0.034, yogi
    # 0.026 / 0.062, radam 0.035 / 0.208 (from an initial error ~3.3). The t-momentum's cold
    # start (tiny weights while the variance is still small) costs t-Yogi and t-RAdam, whose
    # early steps are already damped, visible progress in 2000 steps; docs/beyond.md says so.
    base = errors(plain)["clean"]
    ours = errors(PLAIN[plain][1])["clean"]
    bound = 1.25 if plain in ("sgd", "adabelief") else 8.0
    assert ours.mean() <= bound * base.mean(), (ours, base)
    assert np.all(ours < 1.0), ours


# ------------------------------------------------------------------------------ hyperparameters


def test_bad_hyperparameters_are_rejected():
    with pytest.raises(ValueError, match="b1"):
        atmom.t_sgd(1e-2, momentum=1.0)
    with pytest.raises(ValueError, match="b2"):
        atmom.at_adabelief(1e-2, b2=1.5)
    with pytest.raises(ValueError, match="eps"):
        atmom.scale_by_t_yogi(eps=-1.0)
    with pytest.raises(ValueError, match="eps_root"):
        atmom.scale_by_t_radam(eps_root=-1.0)
    with pytest.raises(ValueError, match="initial_accumulator_value"):
        atmom.scale_by_at_yogi(initial_accumulator_value=0.0)
    with pytest.raises(ValueError, match="k_dof"):
        atmom.t_radam(1e-2, k_dof=0.0)
    with pytest.raises(ValueError, match="k_init"):
        atmom.at_sgd(1e-2, k_init=INF)
    with pytest.raises(ValueError, match="dof_decay"):
        atmom.at_radam(1e-2, dof_decay=1.0)
    with pytest.raises(ValueError, match="weight_rule"):
        atmom.t_adabelief(1e-2, weight_rule="torch")


def test_registry_names_every_optimizer():
    p = params()
    for name in atmom.OPTIMIZER_REGISTRY:
        factory = atmom.optimizer_by_name(name)
        kwargs = {"momentum": 0.9} if name == "sgd" else {}
        tx = factory(learning_rate=1e-3, **kwargs)
        assert isinstance(tx, optax.GradientTransformation), name
        jax.eval_shape(tx.init, p)
    for name in ("t_sgd", "at_yogi", "adaterm"):
        assert atmom.optimizer_by_name(name) is getattr(atmom, name)
    with pytest.raises(ValueError, match="unknown optimizer 'lion'"):
        atmom.optimizer_by_name("lion")
