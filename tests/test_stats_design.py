"""atmom.bc.stats over datasets, models and starts: the estimators by hand, then their coverage,
bias and power against studies simulated from the model's own equations (not the estimators').

The simulated study (:func:`simulate`): arm b succeeds with probability
``p_b = BASE + g_d + h_di + s`` and arm a with ``p_a = p_b + delta + u_d + v_di + w``, ``d`` the
dataset, ``i`` the training seed (the pair), ``s`` and ``w`` the start's effects; every effect is
uniform with mean 0 and a given SD, and each run is an independent Bernoulli draw. Nested starts:
one start per (dataset, pair, run), the pair's two arms on it; crossed starts: one per
(dataset, run), every model of the dataset on it. The true variance components of ``y_a - y_b``
follow by the law of total variance (:func:`true_components`).

Coverage bands: ``n`` simulated studies give the share of intervals holding the truth with a
binomial SD of ``sqrt(0.95 * 0.05 / n)``; the bands are about 3.5 such SDs (0.038 at n = 400,
0.012 at n = 4000), where a 95 % interval's own approximations (normal means of bounded outcomes,
Satterthwaite's df) stay well inside.
"""

from __future__ import annotations

import glob
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as sps

from atmom.bc import stats

BASE = 0.5


def simulate(rng, n, *, datasets, models, runs, starts, delta=0.0, sd=None):
    """``n`` studies' outcomes ``(a, b)``, each ``[n, D, M, R]`` (module docstring); ``sd`` maps
    the effect names g, h, s (arm b's level) and u, v, w (the difference) to their SDs."""
    sd = sd or {}

    def effect(name, shape):
        half = math.sqrt(3) * sd.get(name, 0.0)  # U(-h, h) has variance h^2 / 3
        return rng.uniform(-half, half, shape)

    shape = (n, datasets, models, runs)
    start = shape if starts == "nested" else (n, datasets, 1, runs)
    pb = BASE + effect("g", (n, datasets, 1, 1)) + effect("h", (n, datasets, models, 1)) \
        + effect("s", start)
    pa = pb + delta + effect("u", (n, datasets, 1, 1)) + effect("v", (n, datasets, models, 1)) \
        + effect("w", start)
    assert pa.min() >= 0 and pa.max() <= 1 and pb.min() >= 0 and pb.max() <= 1
    return ((rng.random(shape) < pa).astype(float),
            (rng.random(pb.shape) < np.broadcast_to(pb, shape)).astype(float))


def true_components(delta, sd) -> stats.Components:
    """The variance components of ``y_a - y_b`` under :func:`simulate`: ``u, v, w`` are the
    dataset, pair and start components; given the probabilities the two runs are independent
    Bernoulli draws, so the rest is ``E p_a (1 - p_a) + E p_b (1 - p_b)``, and
    ``E p (1 - p) = mu (1 - mu) - Var p``."""
    var_b = sum(sd.get(k, 0.0) ** 2 for k in "ghs")
    var_a = var_b + sum(sd.get(k, 0.0) ** 2 for k in "uvw")
    mu_a = BASE + delta
    run = BASE * (1 - BASE) - var_b + mu_a * (1 - mu_a) - var_a
    return stats.Components(sd.get("u", 0.0) ** 2, sd.get("v", 0.0) ** 2, sd.get("w", 0.0) ** 2,
                            run)


def true_variance(c, *, datasets, models, runs, starts):
    """Variance of the mean of ``y_a - y_b`` over the design, from the equations above."""
    start = c.start / runs if starts == "crossed" else c.start / (models * runs)
    return (c.dataset + c.model / models + start + c.run / (models * runs)) / datasets


def judge(a, b, starts, margin=None):
    return [stats.hierarchical_comparison(x, y, starts=starts, margin=margin)
            for x, y in zip(a, b, strict=True)]


def coverage(comps, truth):
    return float(np.mean([c.low <= truth <= c.high for c in comps]))


# Effects: arm b's level varies by start a lot (per-start success 36-64 %), the difference less;
# the largest keep every probability in [0.06, 0.98].
LEVEL = {"g": 0.02, "h": 0.05, "s": 0.08}
NESTED = {**LEVEL, "u": 0.015, "v": 0.04, "w": 0.05}
CROSSED_BIG_STARTS = {**LEVEL, "v": 0.03, "w": 0.07}  # one dataset: no u


# ------------------------------------------------------------------------------------ by hand


def test_crossed_variance_by_hand():
    # Two-way ANOVA without replication written out cell by cell.
    z = np.array([[1.0, 0.0, 1.0, 1.0], [0.0, 0.0, 1.0, -1.0], [1.0, 1.0, 1.0, 0.0]])
    m, r = z.shape
    g = sum(sum(row) for row in z) / (m * r)
    rows = [sum(z[i]) / r for i in range(m)]
    cols = [sum(z[i][j] for i in range(m)) / m for j in range(r)]
    ms_m = r * sum((x - g) ** 2 for x in rows) / (m - 1)
    ms_s = m * sum((x - g) ** 2 for x in cols) / (r - 1)
    ms_e = sum((z[i][j] - rows[i] - cols[j] + g) ** 2
               for i in range(m) for j in range(r)) / ((m - 1) * (r - 1))
    assert ms_m > ms_e and ms_s > ms_e  # both components positive here
    var = (ms_m - ms_e) / r / m + (ms_s - ms_e) / m / r + ms_e / (m * r)
    terms = [(ms_m, m - 1), (ms_s, r - 1), (-ms_e, (m - 1) * (r - 1))]
    df = (ms_m + ms_s - ms_e) ** 2 / sum(t**2 / f for t, f in terms)
    c = stats.hierarchical_comparison(z, np.zeros_like(z), starts="crossed", margin=0.5)
    assert c.point == pytest.approx(g) and c.se == pytest.approx(math.sqrt(var))
    assert c.df == pytest.approx(df) and c.n == 3
    t = sps.t(df)
    assert c.p == pytest.approx(2 * t.sf(g / math.sqrt(var)))
    assert c.high - c.point == pytest.approx(t.ppf(0.975) * math.sqrt(var))
    assert c.p_equiv == pytest.approx(max(t.sf((g + 0.5) / c.se), t.cdf((g - 0.5) / c.se)))
    # No start variance beyond the residual: the models-only variance MS_m / (M R).
    flat = z - z.mean(0) + z.mean()
    c = stats.hierarchical_comparison(flat, np.zeros_like(z), starts="crossed")
    assert c.se**2 == pytest.approx(flat.mean(1).var(ddof=1) / m)


def test_one_nested_dataset_is_the_paired_t_test():
    rng = np.random.default_rng(0)
    a, b = (rng.random((12, 5)) < p for p in (0.7, 0.5))
    c = stats.hierarchical_comparison(a, b, margin=0.1)
    old = stats.paired_comparison(a.mean(1), b.mean(1), margin=0.1)
    assert (c.point, c.p, c.p_equiv, c.n) == pytest.approx((old.point, old.p, old.p_equiv, old.n))
    assert c.df == 11 and c.per_dataset == (c._replace(per_dataset=()),)


def test_datasets_pool_by_hand():
    rng = np.random.default_rng(1)
    a = [rng.random((m, 4)) < 0.6 for m in (5, 7, 6)]
    b = [rng.random((m, 4)) < 0.5 for m in (5, 7, 6)]
    c = stats.hierarchical_comparison(a, b, margin=0.05)
    y = [x.mean() - z.mean() for x, z in zip(a, b, strict=True)]
    assert c.point == pytest.approx(np.mean(y)) and c.df == 2 and c.n == 18
    assert c.se == pytest.approx(np.std(y, ddof=1) / math.sqrt(3))
    assert c.high - c.point == pytest.approx(sps.t.ppf(0.975, 2) * c.se)
    assert [d.point for d in c.per_dataset] == pytest.approx(y)
    alone = stats.hierarchical_comparison(a[1], b[1], margin=0.05)
    assert c.per_dataset[1] == alone._replace(per_dataset=())
    d = c.to_dict()
    assert d["df"] == 2 and [x["point"] for x in d["per_dataset"]] == pytest.approx(y)
    # The verdict machinery takes it as it takes a paired comparison.
    assert stats.verdicts([c], min_models=2)[0] in stats.VERDICTS
    # [D, M, R] reads as D datasets.
    two = stats.hierarchical_comparison(np.stack([a[0], a[0]]), np.stack([b[0], 1 - b[0]]))
    assert two.df == 1 and len(two.per_dataset) == 2 and two.n == 10


def test_constant_differences_are_decided_exactly():
    c = stats.hierarchical_comparison(np.ones((3, 2)), np.ones((3, 2)), starts="crossed",
                                      margin=0.05)
    assert (c.point, c.low, c.high, c.p, c.p_equiv, c.se) == (0.0, 0.0, 0.0, 1.0, 0.0, 0.0)


def test_bad_input_is_a_one_line_error():
    for a, b, kw, match in [
        (np.ones((3, 2)), np.ones((3, 3)), {}, "same datasets"),
        (np.ones((1, 2)), np.ones((1, 2)), {}, ">= 2 models"),
        (np.ones((3, 1)), np.ones((3, 1)), {"starts": "crossed"}, ">= 2 runs"),
        (np.ones((3, 2)), np.full((3, 2), np.nan), {}, "non-finite"),
        (np.ones((3, 2)), np.ones((3, 2)), {"starts": "shared"}, "starts must be"),
        (np.ones((3, 2)), np.ones((3, 2)), {"margin": 0}, "margin"),
    ]:
        with pytest.raises(ValueError, match=match):
            stats.hierarchical_comparison(a, b, **kw)
    with pytest.raises(ValueError, match="dataset too"):
        stats.power(stats.Components(math.nan, 0.0, 0.0, 0.5), datasets=5, models=10, runs=10)
    with pytest.raises(ValueError, match="models must be"):
        stats.power(stats.Components(0.0, 0.0, 0.0, 0.5), datasets=1, models=1, runs=10)
    with pytest.raises(ValueError, match="out of reach"):
        stats.models_for_power(stats.Components(0.01, 0.0, 0.0, 0.5), datasets=3, runs=10)


def test_power_in_the_normal_limit_by_hand():
    # One dataset, nested, many models: df ~ M - 1 large, so both powers are the z formulas.
    c = stats.Components(math.nan, 0.002, 0.0, 0.45)
    m, r, k = 20_000, 10, 4
    p = stats.power(c, datasets=1, models=m, runs=r, effect=0.005, margin=0.005, family=k)
    se = math.sqrt(c.model / m + c.run / (m * r))
    level = 0.05 / k
    assert p.se == pytest.approx(se) and p.df == m - 1
    z2, z1 = sps.norm.ppf(1 - level / 2), sps.norm.ppf(1 - level)
    assert p.difference == pytest.approx(sps.norm.cdf(0.005 / se - z2), abs=2e-3)
    assert p.equivalence == pytest.approx(2 * sps.norm.cdf(0.005 / se - z1) - 1, abs=2e-3)


def test_models_for_power_is_the_smallest():
    c = stats.Components(1e-5, 0.002, 0.003, 0.45)
    kw = dict(datasets=8, runs=10, starts="nested", family=3)
    m = stats.models_for_power(c, **kw)
    for models, ok in ((m, True), (m - 1, False)):
        p = stats.power(c, models=models, **kw)
        assert (min(p.difference, p.equivalence) >= 0.8) is ok
    # Both powers asked for: the larger of the two sizes.
    assert m == max(stats.models_for_power(c, margin=None, **kw),
                    stats.models_for_power(c, effect=None, **kw))


# --------------------------------------------------------------------- against simulated studies


@pytest.mark.parametrize("n", [400, pytest.param(4000, marks=pytest.mark.slow)])
def test_nested_datasets_cover_and_are_unbiased(n):
    rng = np.random.default_rng(10)
    design = dict(datasets=5, models=20, runs=10, starts="nested")
    a, b = simulate(rng, n, delta=0.05, sd=NESTED, **design)
    comps = judge(a, b, "nested")
    band = 0.038 if n == 400 else 0.012
    assert abs(coverage(comps, 0.05) - 0.95) < band
    truth = true_variance(true_components(0.05, NESTED), **design)
    # se^2 on 4 df has a relative SD of sqrt(2 / 4): its mean over n studies within 4 SEs.
    assert np.mean([c.se**2 for c in comps]) == pytest.approx(truth, rel=4 * math.sqrt(0.5 / n))


def test_pairs_pooled_over_datasets_under_cover():
    # Datasets that move the difference (SD 4 points): one t interval over all 250 pairs, as if
    # they came from one dataset, misses that variance; the datasets' own interval does not.
    rng = np.random.default_rng(14)
    sd = {**LEVEL, "u": 0.04, "v": 0.03, "w": 0.03}
    a, b = simulate(rng, 400, delta=0.05, sd=sd, datasets=5, models=50, runs=10, starts="nested")
    assert abs(coverage(judge(a, b, "nested"), 0.05) - 0.95) < 0.038
    pooled = judge(a.reshape(400, 1, 250, 10), b.reshape(400, 1, 250, 10), "nested")
    assert coverage(pooled, 0.05) < 0.88


@pytest.mark.parametrize("n", [400, pytest.param(4000, marks=pytest.mark.slow)])
def test_crossed_starts_cover_where_models_only_does_not(n):
    # The committed study's design: one dataset, every model on the same 10 starts, whose effect
    # on the difference is large (SD 7 points).
    rng = np.random.default_rng(11)
    design = dict(datasets=1, models=100, runs=10, starts="crossed")
    a, b = simulate(rng, n, delta=0.05, sd=CROSSED_BIG_STARTS, **design)
    a, b = a[:, 0], b[:, 0]
    crossed = judge(a, b, "crossed")
    band = 0.038 if n == 400 else 0.012
    assert abs(coverage(crossed, 0.05) - 0.95) < band
    truth = true_variance(true_components(0.05, CROSSED_BIG_STARTS), **design)
    assert np.mean([c.se**2 for c in crossed]) == pytest.approx(truth, rel=0.1)
    # The models-only intervals (the BCa bootstrap over per-seed differences of the committed
    # study, and its paired t-test) miss the start variance: they under-cover by far.
    nested = judge(a, b, "nested")
    assert coverage(nested, 0.05) < 0.88
    if n == 400:
        bca = [stats.paired_comparison(x.mean(1), y.mean(1), n_boot=1000)
               for x, y in zip(a[:200], b[:200], strict=True)]
        assert coverage(bca, 0.05) < 0.88


@pytest.mark.slow
def test_crossed_starts_within_each_of_several_datasets_cover():
    rng = np.random.default_rng(12)
    sd = {**CROSSED_BIG_STARTS, "u": 0.015}
    a, b = simulate(rng, 2000, delta=0.05, sd=sd, datasets=4, models=30, runs=10,
                    starts="crossed")
    assert abs(coverage(judge(a, b, "crossed"), 0.05) - 0.95) < 0.017


@pytest.mark.parametrize("starts", ["nested", "crossed"])
def test_variance_components_recover_the_truth(starts):
    # 100 datasets x 200 pairs x 20 runs: the estimates' SDs (over 20 such simulations) are
    # 7-10 % (model, start) and 9-15 % (dataset) of the truth; about 3.5 of them allowed.
    rng = np.random.default_rng(13)
    sd = {"g": 0.02, "h": 0.04, "s": 0.06, "u": 0.03, "v": 0.06, "w": 0.04}
    a, b = simulate(rng, 1, delta=0.03, sd=sd, datasets=100, models=200, runs=20, starts=starts)
    got, want = stats.variance_components(a[0], b[0], starts=starts), true_components(0.03, sd)
    assert got.model == pytest.approx(want.model, rel=0.35)
    assert got.dataset == pytest.approx(want.dataset, rel=0.5)
    if starts == "crossed":
        assert got.start == pytest.approx(want.start, rel=0.3)
        assert got.run == pytest.approx(want.run, rel=0.02)
    else:  # a nested pilot measures start + run together
        assert got.start == 0 and got.run == pytest.approx(want.start + want.run, rel=0.02)
    one = stats.variance_components(a[0, 0], b[0, 0], starts=starts)
    assert math.isnan(one.dataset)


POWER_CASES = [  # (design, effect SDs, Holm family): powers between 0.3 and 0.9
    (dict(datasets=5, models=100, runs=10, starts="nested"), {**LEVEL, "u": 0.01, "v": 0.04}, 4),
    (dict(datasets=1, models=200, runs=10, starts="crossed"), {**LEVEL, "v": 0.03, "w": 0.03}, 3),
    (dict(datasets=1, models=150, runs=10, starts="nested"), {**LEVEL, "v": 0.04, "w": 0.05}, 2),
]


@pytest.mark.parametrize("n", [400, pytest.param(4000, marks=pytest.mark.slow)])
@pytest.mark.parametrize("case", range(len(POWER_CASES)))
def test_power_matches_simulated_studies(case, n):
    design, sd, k = POWER_CASES[case]
    rng = np.random.default_rng(20 + case)
    level, starts = 0.05 / k, design["starts"]
    want_diff = stats.power(true_components(0.05, sd), **design, family=k, margin=None)
    want_eq = stats.power(true_components(0.0, sd), **design, family=k, effect=None)
    a, b = simulate(rng, n, delta=0.05, sd=sd, **design)
    found = np.mean([c.p < level and c.point > 0 for c in judge(a, b, starts)])
    a, b = simulate(rng, n, delta=0.0, sd=sd, **design)
    shown = np.mean([c.p_equiv < level for c in judge(a, b, starts, margin=0.05)])
    # Binomial SD at most 0.025 (n = 400) or 0.008 (n = 4000); 3 of them and 0.01 of slack for
    # the normal approximations.
    tol = 3 * 0.5 / math.sqrt(n) + 0.01
    assert 0.25 < want_diff.difference < 0.95 and 0.25 < want_eq.equivalence < 0.95
    assert found == pytest.approx(want_diff.difference, abs=tol)
    assert shown == pytest.approx(want_eq.equivalence, abs=tol)


# ----------------------------------------------------------------------- on the committed study


def test_committed_mixed_set_with_crossed_starts():
    # The central qbchain claim, At-Adam λ=0.999 - Adam on 36E+34A: 75 seeds x the study's 10
    # shared starts (docs/results/decisive/qbchain_mix/rows). Its starts cost it a quarter more SE.
    rows = Path(__file__).parent.parent / "docs/results/decisive/qbchain_mix/rows"

    def runs(opt):
        out = {}
        for f in sorted(glob.glob(str(rows / f"36E+34A__{opt}__seeds*.json"))):
            entry = json.loads(Path(f).read_text())["entry"]
            out.update(zip(entry["seeds"], entry["success_per_run"], strict=True))
        return out

    a, b = runs("at_adam_0.999"), runs("adam")
    seeds = sorted(set(a) & set(b))
    a, b = np.array([a[s] for s in seeds], float), np.array([b[s] for s in seeds], float)
    assert a.shape == (75, 10)
    models_only = stats.hierarchical_comparison(a, b, starts="nested")
    crossed = stats.hierarchical_comparison(a, b, starts="crossed", margin=0.05)
    assert crossed.point == pytest.approx(-0.06)
    assert models_only.se == pytest.approx(0.0293, abs=5e-5) and models_only.p < 0.05
    assert crossed.se == pytest.approx(0.0361, abs=5e-5)
    assert crossed.df == pytest.approx(20.0, abs=0.1)
    assert crossed.p > 0.1 and crossed.low < 0 < crossed.high
