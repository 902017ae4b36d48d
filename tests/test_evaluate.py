"""Tests of atmom.bc.evaluate: batched rollouts on a tiny Brax-API env, and the CI code."""

from __future__ import annotations

import math
import statistics
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State

from atmom.bc import evaluate as ev


class _Pipe(NamedTuple):
    qpos: jax.Array


class _ScalarEnv(Env):
    """The test envs' shared shape: one observation, one action, no physics backend."""

    @property
    def observation_size(self):
        return 1

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "test"


class PointEnv(_ScalarEnv):
    """Test fixture: a 1-D point starting uniformly in [-1, 1]; success when |x| < 0.1.

    With ``terminate=True`` the episode ends on success, and later steps would push the point away
    again, so only a frozen terminal state keeps the success.
    """

    def __init__(self, terminate: bool = False, drift: float = 0.0):
        self.terminate = terminate
        self.drift = drift

    def reset(self, rng):
        x = jax.random.uniform(rng, (1,), minval=-1.0, maxval=1.0)
        return self._state(x, jnp.zeros(()))

    def step(self, state, action):
        # The drift grows with time, so a point that reached the target is later carried away.
        t = state.info["t"]
        x = state.pipeline_state.qpos + jnp.clip(action, -1.0, 1.0) + self.drift * t
        return self._state(x, state.info["t"] + 1)

    def _state(self, x, t):
        succ = (jnp.abs(x[0]) < 0.1).astype(jnp.float32)
        done = succ if self.terminate else jnp.zeros(())
        return State(
            pipeline_state=_Pipe(qpos=x),
            obs=x,
            reward=succ,
            done=done,
            metrics={"success": succ},
            info={"t": jnp.asarray(t, jnp.float32)},
        )


def act(params, obs):
    """Linear deterministic policy a = w x."""
    return params["w"] * obs


@pytest.fixture(scope="module")
def env():
    return PointEnv()


@pytest.fixture(scope="module")
def evaluate_fn(env):
    return ev.make_evaluate(env, act, budget=5, record_qpos=True)


# --------------------------------------------------------------------------- evaluator


def test_shapes_and_outcomes(env, evaluate_fn):
    # Model 0 drives to the target in one step, model 1 never moves, model 2 moves away.
    params = {"w": jnp.array([-1.0, 0.0, 1.0])}
    seeds = list(range(1, 21))
    out = evaluate_fn(params, ev.eval_keys(seeds))
    assert out.success.shape == (3, 20)
    assert out.ever_success.shape == (3, 20)
    assert out.success_steps.shape == (3, 20, 5)
    assert out.qpos.shape == (3, 20, 6, 1)
    assert out.success[0].all()
    starts = np.asarray(out.qpos[1, :, 0, 0])
    np.testing.assert_array_equal(np.asarray(out.success[1]), np.abs(starts) < 0.1)
    assert not out.success[2][np.abs(starts) >= 0.1].any()


def test_same_seeds_same_starts_across_models_and_calls(env, evaluate_fn):
    params = {"w": jnp.array([-0.5, 0.3])}
    a = evaluate_fn(params, ev.eval_keys([3, 4, 5]))
    b = evaluate_fn({"w": jnp.array([0.7])}, ev.eval_keys([3, 4, 5]))
    # Every model sees the same starts; a different parameter set sees them too.
    np.testing.assert_array_equal(a.qpos[0, :, 0], a.qpos[1, :, 0])
    np.testing.assert_array_equal(a.qpos[0, :, 0], b.qpos[0, :, 0])
    # Starts depend on the seed values, not their positions.
    c = evaluate_fn(params, ev.eval_keys([5, 3]))
    np.testing.assert_array_equal(c.qpos[0, 0, 0], a.qpos[0, 2, 0])
    # Different seeds give different starts.
    d = evaluate_fn(params, ev.eval_keys([6, 7, 8]))
    assert not np.allclose(d.qpos[0, :, 0], a.qpos[0, :, 0])


def test_deterministic(env, evaluate_fn):
    params = {"w": jnp.array([-0.37, -0.9])}
    a = evaluate_fn(params, ev.eval_keys(range(1, 9)))
    b = evaluate_fn(params, ev.eval_keys(range(1, 9)))
    np.testing.assert_array_equal(a.qpos, b.qpos)
    np.testing.assert_array_equal(a.success, b.success)


def test_matches_single_model_single_run(env, evaluate_fn):
    params = {"w": jnp.array([-0.37, -0.9, 0.2])}
    seeds = [11, 12, 13, 14]
    out = evaluate_fn(params, ev.eval_keys(seeds))
    # An unbatched python loop gives the same final positions.
    for m in range(3):
        for r, key in enumerate(ev.eval_keys(seeds)):
            s = env.reset(key)
            for _ in range(5):
                s = env.step(s, act({"w": params["w"][m]}, s.obs))
            np.testing.assert_allclose(out.qpos[m, r, -1], s.pipeline_state.qpos, rtol=1e-6)
            assert bool(out.success[m, r]) == bool(s.metrics["success"] > 0.5)


def test_max_envs_groups_models_and_matches_one_batch(env, evaluate_fn):
    # 5 models x 3 runs with at most 7 envs per step: groups of 2 models, the last one padded.
    params = {"w": jnp.array([-0.37, -0.9, 0.2, -1.1, 0.05])}
    keys = ev.eval_keys([21, 22, 23])
    whole = evaluate_fn(params, keys)
    grouped = ev.make_evaluate(env, act, budget=5, record_qpos=True, max_envs=7)(params, keys)
    assert grouped.success.shape == (5, 3) and grouped.qpos.shape == whole.qpos.shape
    np.testing.assert_allclose(grouped.qpos, whole.qpos, rtol=1e-6)
    np.testing.assert_array_equal(grouped.success_steps, whole.success_steps)
    # Fewer envs allowed than runs: one model per group; more than all: one group.
    for max_envs in (1, 1000):
        out = ev.evaluate(env, params, act, [21, 22, 23], budget=5, max_envs=max_envs)
        np.testing.assert_array_equal(out.success, whole.success)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="max_envs"):
            ev.make_evaluate(env, act, budget=5, max_envs=bad)


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_fresh_keys_give_each_model_its_own_starts(env, evaluate_fn):
    keys = ev.fresh_keys([1, 2, 3], 4)
    assert keys.shape == (3, 4, 2)

    def key_set(k):
        return {tuple(x) for x in np.asarray(k).reshape(-1, 2).tolist()}

    # Disjoint across seeds, runs and dataset replicates, and from the shared starts' keys.
    mine = key_set(keys)
    assert len(mine) == 12
    assert not mine & key_set(ev.fresh_keys([1, 2, 3], 4, dataset=1))
    assert not mine & key_set(ev.eval_keys(range(0, 200)))
    # A seed's starts are its own, wherever it sits and whoever else is evaluated.
    np.testing.assert_array_equal(ev.fresh_keys([3, 1], 4)[1], keys[0])
    params = {"w": jnp.array([-0.37, -0.9, 0.2])}
    out = evaluate_fn(params, keys)
    assert out.success.shape == (3, 4) and out.qpos.shape == (3, 4, 6, 1)
    assert not np.allclose(out.qpos[0, :, 0], out.qpos[1, :, 0])
    for m in range(3):  # model m alone on its row of keys, as shared starts
        one = evaluate_fn({"w": params["w"][m:m + 1]}, keys[m])
        np.testing.assert_array_equal(out.qpos[m], one.qpos[0])
        np.testing.assert_array_equal(out.success[m], one.success[0])
    # Groups of 2 models (8 envs of 4 runs), the last padded, give the same.
    grouped = ev.make_evaluate(env, act, budget=5, record_qpos=True, max_envs=8)(params, keys)
    np.testing.assert_allclose(grouped.qpos, out.qpos, rtol=1e-6)
    with pytest.raises(ValueError, match="one row per model"):
        evaluate_fn(params, keys[:2])
    with pytest.raises(ValueError, match="keys must be"):
        evaluate_fn(params, keys[None])
    for bad in ({"runs": 0}, {"runs": 2.0}, {"dataset": -1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ev.fresh_keys([1], **{"runs": 2, **bad})


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_map_in_groups_equals_one_call():
    xs = {"a": jnp.arange(7.0), "b": jnp.arange(14.0).reshape(7, 2)}
    traces = []

    def fn(x):
        traces.append(np.shape(x["a"]))
        return {"s": x["a"] + x["b"].sum(), "b": 2 * x["b"]}

    whole = jax.vmap(fn)(xs)
    for group in (1, 2, 3, 7, 10):
        traces.clear()
        got = ev.map_in_groups(fn, xs, group)
        jax.tree.map(np.testing.assert_array_equal, got, whole)
        # fn is traced once, for one vmapped group: the ragged last group is padded rather than
        # given its own vmap (a second trace and compile of an MJX rollout).
        assert traces == [()], (group, traces)
    # Groups of 2 of the 7 rows (padded to 8): a scan of 4 steps over [4, 2] rows, 2 at a time.
    jaxpr = str(jax.make_jaxpr(lambda t: ev.map_in_groups(fn, t, 2))(xs))
    assert "scan" in jaxpr and "length=4" in jaxpr and "f32[4,2]" in jaxpr
    with pytest.raises(ValueError, match="leading axis"):
        ev.map_in_groups(fn, {"a": jnp.zeros(3), "b": jnp.zeros(4)}, 2)


def test_success_at_end_not_ever(env):
    # Overshooting policy x -> x + clip(-3 x): small starts pass near 0 and then oscillate away.
    # PointEnv declares no rule, so it is judged at the last step.
    fn = ev.make_evaluate(env, act, budget=40)
    out = fn({"w": jnp.array([-3.0])}, ev.eval_keys(range(1, 101)))
    assert not out.success.any()
    np.testing.assert_array_equal(out.success, out.success_last_step)
    assert out.ever_success.any()
    # Success at the end is a subset of success at any step.
    assert (np.asarray(out.ever_success) >= np.asarray(out.success)).all()
    ever = ev.make_evaluate(env, act, budget=40, success_rule="ever")(
        {"w": jnp.array([-3.0])}, ev.eval_keys(range(1, 101)))
    np.testing.assert_array_equal(ever.success, out.ever_success)


class ScriptedEnv(_ScalarEnv):
    """Test fixture: success after step ``t`` is ``script[k, t]``, where ``k`` is the (integer)
    action, so model ``k`` of a stacked policy plays row ``k``; ``broken[k, t]`` turns the physics
    non-finite from step ``t`` on. ``success_rule`` is declared like a task of ``envs`` does."""

    def __init__(self, script, broken, success_rule):
        self.script = jnp.asarray(script, jnp.float32)
        self.broken = jnp.asarray(broken, bool)
        self.success_rule = success_rule

    def reset(self, rng):
        del rng
        return self._state(jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), False)

    def step(self, state, action):
        k = action[0].astype(jnp.int32)
        t = state.info["t"]
        bad = state.metrics["nonfinite"] > 0.5
        return self._state(t + 1, k, bad | self.broken[k, t], self.script[k, t])

    def _state(self, t, k, bad, succ=0.0):
        return State(
            pipeline_state=_Pipe(qpos=jnp.zeros(1)), obs=jnp.zeros(1), reward=jnp.zeros(()),
            done=jnp.zeros(()),
            metrics={"success": jnp.asarray(succ, jnp.float32),
                     "nonfinite": jnp.asarray(bad, jnp.float32)},
            info={"t": t, "k": k},
        )


# Rows: reached then lost; reached at the last step only; never; held from step 1; reached at
# step 1, then the physics went non-finite at step 3.
SCRIPT = [[0, 1, 1, 0, 0], [0, 0, 0, 0, 1], [0, 0, 0, 0, 0], [0, 1, 1, 1, 1], [0, 1, 0, 0, 0]]
BROKEN = [[0] * 5, [0] * 5, [0] * 5, [0] * 5, [0, 0, 0, 1, 0]]


def _scripted(rule, override=None):
    env = ScriptedEnv(SCRIPT, BROKEN, rule)
    fn = ev.make_evaluate(env, lambda p, obs: p["k"] * jnp.ones(1), budget=5,
                          success_rule=override)
    return jax.tree.map(np.asarray, fn({"k": jnp.arange(5.0)}, ev.eval_keys([1, 2])))


def test_success_rules_on_a_scripted_env():
    ever = _scripted("ever")
    np.testing.assert_array_equal(ever.success[:, 0], [True, True, False, True, False])
    np.testing.assert_array_equal(ever.ever_success[:, 0], [True, True, False, True, True])
    np.testing.assert_array_equal(ever.success_last_step[:, 0], [False, True, False, True, False])
    np.testing.assert_array_equal(ever.nonfinite[:, 0], [False] * 4 + [True])
    last = _scripted("last_step")
    np.testing.assert_array_equal(last.success, last.success_last_step)
    np.testing.assert_array_equal(last.ever_success, ever.ever_success)
    # An explicit rule wins over the env's own; every view is [M, R].
    over = _scripted("last_step", override="ever")
    np.testing.assert_array_equal(over.success, ever.success)
    assert over.success.shape == over.success_last_step.shape == over.ever_success.shape == (5, 2)
    with pytest.raises(ValueError, match="success_rule must be one of"):
        _scripted("sometimes")
    with pytest.raises(ValueError, match="success_rule must be one of"):
        ev.score(jnp.zeros((1, 2)), jnp.zeros(1, bool), "final")


def test_tasks_declare_their_rule():
    envs = pytest.importorskip("envs")
    assert ev.success_rule_of(PointEnv()) == ev.DEFAULT_SUCCESS_RULE == "last_step"
    assert tuple(envs.SUCCESS_RULES) == ev.SUCCESS_RULES
    for name in envs.REGISTRY:
        assert envs.get_task(name).success_rule == "ever"
        assert envs.task_class(name).success_rule.fget is not None  # a property of the env


def test_terminated_runs_keep_terminal_success():
    # Once at the target the env says done; the drift would carry the point away if stepped on.
    term = PointEnv(terminate=True, drift=0.5)
    fn = ev.make_evaluate(term, act, budget=6)
    params = {"w": jnp.array([-1.0])}
    out = fn(params, ev.eval_keys(range(1, 11)))
    free = ev.make_evaluate(PointEnv(terminate=False, drift=0.5), act, budget=6)(
        params, ev.eval_keys(range(1, 11))
    )
    assert np.asarray(out.success).all()
    assert not np.asarray(free.success).any() and np.asarray(free.ever_success).all()


def test_evaluate_wrapper_and_bad_input(env):
    out = ev.evaluate(env, {"w": jnp.array([-1.0, -1.0])}, act, [1, 2, 3], budget=3)
    assert out.success.shape == (2, 3) and out.qpos is None
    with pytest.raises(ValueError, match="budget"):
        ev.make_evaluate(env, act, budget=0)
    with pytest.raises(ValueError, match="eval_seeds is empty"):
        ev.eval_keys([])
    with pytest.raises(ValueError, match="duplicates"):
        ev.eval_keys([1, 1])
    with pytest.raises(ValueError, match="stacked"):
        ev.evaluate(env, {"w": jnp.array(1.0)}, act, [1], budget=3)


# --------------------------------------------------------------------------- statistics

# Reference values: scipy.stats.binomtest(k, n).proportion_ci(method="wilson"), 95 %.
WILSON_REF = [
    (8, 10, 0.4901624715366418, 0.9433178485456248),
    (0, 10, 0.0, 0.27753279986288926),
    (10, 10, 0.7224672001371109, 1.0),
    (1, 2, 0.09453120573423074, 0.9054687942657693),
    (37, 100, 0.28182360534324535, 0.4677947041905709),
    (50, 100, 0.4038315303659956, 0.5961684696340044),
]


@pytest.mark.parametrize("k,n,lo,hi", WILSON_REF)
def test_wilson_known_values(k, n, lo, hi):
    got = ev.wilson_interval(k, n)
    np.testing.assert_allclose(got, (lo, hi), rtol=1e-9, atol=1e-12)


def _wilson_formula(k: int, n: int, conf: float) -> tuple[float, float]:
    """The closed form the project computed by hand before it used scipy's."""
    z = statistics.NormalDist().inv_cdf(0.5 + conf / 2.0)
    p, z2n = k / n, z * z / n
    centre = (p + z2n / 2.0) / (1.0 + z2n)
    half = z * math.sqrt(p * (1.0 - p) / n + z2n / (4.0 * n)) / (1.0 + z2n)
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


def test_wilson_equals_the_closed_form():
    rng = np.random.default_rng(0)
    cases = [(0, 1), (1, 1), (0, 10), (10, 10), (8, 10)]
    cases += [(int(k), int(n)) for n in rng.integers(1, 500, 30) for k in [rng.integers(0, n + 1)]]
    for k, n in cases:
        for conf in (0.8, 0.9, 0.95, 0.99):
            np.testing.assert_allclose(ev.wilson_interval(k, n, conf), _wilson_formula(k, n, conf),
                                       rtol=0, atol=1e-12)
    # The exact endpoints at 0/n and n/n, not a round-off away from them.
    assert ev.wilson_interval(0, 7)[0] == 0.0 and ev.wilson_interval(7, 7)[1] == 1.0


def test_wilson_bad_input():
    with pytest.raises(ValueError, match="n must be positive"):
        ev.wilson_interval(0, 0)
    with pytest.raises(ValueError, match="successes"):
        ev.wilson_interval(11, 10)
    with pytest.raises(ValueError, match="confidence"):
        ev.wilson_interval(1, 10, 1.5)


def _old_percentile(x, conf=0.95, n_boot=10_000, seed=0) -> tuple[float, float]:
    """The percentile bootstrap the project computed by hand before it used scipy's."""
    x = np.asarray(x, np.float64)
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(n_boot, x.size))].mean(axis=1)
    lo, hi = np.quantile(means, [(1.0 - conf) / 2.0, (1.0 + conf) / 2.0])
    return float(lo), float(hi)


PER_MODEL_CASES = [
    [0.1, 0.5, 0.9, 0.3, 0.7],
    [0.0, 0.0, 0.2, 1.0],
    [0.95, 1.0, 1.0, 0.85, 1.0, 0.9, 1.0, 1.0, 0.7, 1.0],
    [0.0, 1.0],
]


@pytest.mark.parametrize("x", PER_MODEL_CASES)
def test_bootstrap_percentile_matches_the_old_method(x):
    for seed in (0, 3):
        got = ev.bootstrap_interval(x, n_boot=5_000, seed=seed, method="percentile")
        np.testing.assert_allclose(got, _old_percentile(x, n_boot=5_000, seed=seed), atol=1e-12)


@pytest.mark.parametrize("x", PER_MODEL_CASES)
def test_bootstrap_bca_properties(x):
    lo, hi = ev.bootstrap_interval(x)
    m = float(np.mean(x))
    assert 0.0 <= lo <= m <= hi <= 1.0
    assert (lo, hi) == ev.bootstrap_interval(x)  # deterministic given the seed
    # A wider level gives a wider interval (same resamples).
    lo99, hi99 = ev.bootstrap_interval(x, 0.99)
    assert lo99 <= lo and hi <= hi99
    # BCa is not the percentile interval, but they estimate the same quantity: on these samples
    # they differ by less than a third of the percentile interval's width.
    plo, phi = ev.bootstrap_interval(x, method="percentile")
    assert abs(lo - plo) < (phi - plo) / 3 and abs(hi - phi) < (phi - plo) / 3


def test_bootstrap_interval_known_values():
    # Two-point data {0, 1} x 5 each: the resampled mean is Binomial(10, 1/2)/10, whose 2.5 % and
    # 97.5 % quantiles are 0.2 and 0.8; the sample is symmetric, so BCa corrects nothing there.
    for method in ("percentile", "BCa"):
        lo, hi = ev.bootstrap_interval([0.0] * 5 + [1.0] * 5, n_boot=20_000, method=method)
        assert lo == pytest.approx(0.2) and hi == pytest.approx(0.8)
    # Right-skewed rates: BCa shifts the interval towards the long (upper) tail.
    x = [0.0] * 8 + [0.5, 1.0]
    lo, hi = ev.bootstrap_interval(x)
    plo, phi = ev.bootstrap_interval(x, method="percentile")
    assert lo >= plo and hi > phi
    with pytest.raises(ValueError, match="non-empty"):
        ev.bootstrap_interval([])
    with pytest.raises(ValueError, match="method"):
        ev.bootstrap_interval(x, method="bc")
    with pytest.raises(ValueError, match="n_boot"):
        ev.bootstrap_interval(x, n_boot=0)
    with pytest.raises(ValueError, match="confidence"):
        ev.bootstrap_interval(x, 1.0)


@pytest.mark.parametrize("value", [0.0, 0.4, 1.0])
def test_bootstrap_constant_sample_gives_the_point(value):
    # Every model at the same rate (e.g. all at 100 %): BCa is undefined there; the documented
    # fallback is the point interval, never NaN or a crash, whatever the method.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for method in ev.BOOTSTRAP_METHODS:
            assert ev.bootstrap_interval([value] * 5, method=method) == (value, value)
        assert ev.bootstrap_interval([value], method="BCa") == (value, value)
        assert ev.bootstrap_difference([value] * 3, [0.5] * 3) == pytest.approx((value - 0.5,) * 3)
        assert ev.bootstrap_difference([1.0, 0.5], [0.8, 0.3], paired=True) == \
            pytest.approx((0.2, 0.2, 0.2))


def test_bootstrap_bca_nan_falls_back_to_percentile():
    # One resample: BCa's bias correction is infinite (the resampled mean is on one side of the
    # sample mean), so scipy's BCa is NaN; the documented fallback is the percentile interval of
    # the same resample.
    from scipy import stats

    x = np.array([0.0, 1.0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        raw = stats.bootstrap((x,), np.mean, n_resamples=1, method="BCa",
                              rng=np.random.default_rng(0)).confidence_interval
    assert np.isnan(raw.low)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the replaced NaN leaves no warning behind
        got = ev.bootstrap_interval(x, n_boot=1, seed=0)
    assert got == ev.bootstrap_interval(x, n_boot=1, seed=0, method="percentile")
    assert all(np.isfinite(got))


def test_bootstrap_difference():
    d, lo, hi = ev.bootstrap_difference([1.0, 0.9, 1.0], [0.0, 0.1, 0.0])
    assert d == pytest.approx(0.9333333333)
    assert 0.5 < lo <= d <= hi
    d, lo, hi = ev.bootstrap_difference([0.2, 0.8, 0.5], [0.3, 0.7, 0.5])
    assert lo < 0 < hi
    # Unpaired percentile against the old hand-written method (a's indices, then b's, one stream).
    a, b = np.array([0.9, 0.6, 1.0, 0.8]), np.array([0.2, 0.5, 0.1])
    rng = np.random.default_rng(0)
    da = a[rng.integers(0, a.size, size=(10_000, a.size))].mean(axis=1)
    db = b[rng.integers(0, b.size, size=(10_000, b.size))].mean(axis=1)
    old = np.quantile(da - db, [0.025, 0.975])
    _, lo, hi = ev.bootstrap_difference(a, b, method="percentile")
    # scipy draws each sample's indices in its own order, so the resamples are not the old ones:
    # the two estimates of the same quantiles agree to Monte Carlo error.
    np.testing.assert_allclose((lo, hi), old, atol=0.02)
    with pytest.raises(ValueError, match="same number of models"):
        ev.bootstrap_difference(a, b, paired=True)


def test_bootstrap_difference_paired():
    # Two conditions sharing seeds: seed-to-seed spread that both share (a good or bad
    # initialisation) cancels in the paired difference, so the paired interval is narrow where the
    # unpaired one, blind to the pairing, spans 0.
    base = np.array([0.1, 0.9, 0.3, 0.7, 0.5, 0.2, 0.8, 0.4])
    a, b = base + 0.05, base + np.array([0.0, 0.01, -0.01, 0.0, 0.01, 0.0, -0.01, 0.0])
    d, lo, hi = ev.bootstrap_difference(a, b, paired=True)
    assert d == pytest.approx(np.mean(a - b)) and 0 < lo <= d <= hi
    _, ulo, uhi = ev.bootstrap_difference(a, b, paired=False)
    assert ulo < 0 < uhi
    # Paired = the one-sample bootstrap of the per-seed differences.
    assert (lo, hi) == ev.bootstrap_interval(a - b)
    assert ev.bootstrap_difference(a, b, paired=True, seed=4) == \
        ev.bootstrap_difference(a, b, paired=True, seed=4)


def test_summarize():
    s = np.array([[1, 1, 0, 1], [0, 0, 0, 1]], dtype=bool)
    out = ev.summarize(s)
    assert out.successes == 4 and out.trials == 8 and out.rate == 0.5
    assert out.per_model == [0.75, 0.25]
    assert out.wilson == pytest.approx(ev.wilson_interval(4, 8))
    d = out.to_dict()
    assert set(d) == {"rate", "per_model", "successes", "trials", "wilson_95", "bootstrap_95"}
    with pytest.raises(ValueError, match="models, runs"):
        ev.summarize(np.zeros(3, bool))
