"""atmom.bc.stats: paired comparisons, Holm's correction, verdicts and sizing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from atmom.bc import stats


def test_holm_by_hand():
    # Sorted: 0.005, 0.01, 0.03, 0.04, times 4, 3, 2, 1 = 0.02, 0.03, 0.06, 0.04; the running
    # maximum makes the last 0.06. Back in input order:
    got = stats.holm([0.01, 0.04, 0.03, 0.005])
    np.testing.assert_allclose(got, [0.03, 0.06, 0.06, 0.02])
    assert stats.holm([0.5, 0.9]).tolist() == [1.0, 1.0]
    assert stats.holm([]).size == 0


def test_holm_rejects_bad_p():
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        stats.holm([0.1, 1.5])


def test_models_needed_by_hand():
    # (1.959964 * 0.2 / 0.05)^2 = 61.46 -> 62
    assert stats.models_needed(0.2) == 62
    assert stats.models_needed(0.0) == 10
    assert stats.models_needed(0.2, half_width=0.1, minimum=1) == 16
    with pytest.raises(ValueError, match="half_width"):
        stats.models_needed(0.2, half_width=0)


def test_sizing_reaches_its_half_width():
    rng = np.random.default_rng(0)
    sd = 0.25
    n = stats.models_needed(sd, half_width=0.05)
    a = rng.binomial(10, 0.6, n) / 10
    b = np.clip(a - 0.1 + rng.normal(0, sd, n), 0, 1)
    c = stats.paired_comparison(a, b, n_boot=2000)
    assert c.n == n
    assert 0.03 < c.half_width < 0.07


def test_paired_comparison_matches_t_test_by_hand():
    a = np.array([0.9, 0.8, 0.7, 1.0, 0.6])
    b = np.array([0.5, 0.6, 0.7, 0.6, 0.4])
    d = a - b
    c = stats.paired_comparison(a, b, margin=0.05, n_boot=2000)
    assert c.point == pytest.approx(d.mean())
    assert c.low < c.point < c.high
    t = d.mean() / (d.std(ddof=1) / math.sqrt(d.size))
    from scipy import stats as sps

    assert c.p == pytest.approx(2 * sps.t.sf(abs(t), d.size - 1))
    # Far from equivalent within 5 points: TOST does not reject.
    assert c.p_equiv > 0.5


def test_constant_differences_are_decided_exactly():
    c = stats.paired_comparison([1.0, 1.0, 1.0], [1.0, 1.0, 1.0], margin=0.05)
    assert (c.point, c.low, c.high, c.p, c.p_equiv) == (0.0, 0.0, 0.0, 1.0, 0.0)
    c = stats.paired_comparison([1.0, 1.0], [0.0, 0.0])
    assert c.p == 0.0 and c.p_equiv is None


def test_bad_pairs_are_one_line_errors():
    with pytest.raises(ValueError, match="same non-zero length"):
        stats.paired_comparison([1.0, 0.0], [1.0])
    with pytest.raises(ValueError, match="non-finite"):
        stats.paired_comparison([1.0, np.nan], [1.0, 0.0])
    with pytest.raises(ValueError, match="margin"):
        stats.paired_comparison([1.0, 0.0], [1.0, 0.0], margin=-1)


def _comparison(rng, delta, n=400, sd=0.2, margin=0.05):
    a = rng.uniform(0.3, 0.7, n)
    return stats.paired_comparison(a + delta + rng.normal(0, sd, n), a, margin=margin,
                                   n_boot=1000)


def test_verdicts():
    rng = np.random.default_rng(1)
    big_gain, big_loss, nothing, unclear = (_comparison(rng, 0.15), _comparison(rng, -0.15),
                                            _comparison(rng, 0.0), _comparison(rng, 0.05, n=30))
    comps = [big_gain, big_loss, nothing, unclear]
    assert stats.verdicts(comps) == ["reproduced", "contradicted", "equivalent", "inconclusive"]
    # The same comparisons read as equivalence claims.
    assert stats.verdicts(comps, kinds=["equivalent"] * 4) == [
        "contradicted", "contradicted", "reproduced", "inconclusive"]


def test_holm_makes_a_study_more_careful():
    # A claim that passes alone (p < 0.05) fails once many null claims share the family.
    rng = np.random.default_rng(2)
    alone = None
    for _ in range(200):
        c = _comparison(rng, 0.04, n=60, margin=None)
        if 0.01 < c.p < 0.05:
            alone = c
            break
    assert alone is not None
    assert stats.verdicts([alone]) == ["reproduced"]
    nulls = [stats.Comparison(0.0, -0.1, 0.1, 0.9, None, 60)] * 9
    assert stats.verdicts([alone, *nulls])[0] == "inconclusive"


def test_too_few_models_are_inconclusive():
    # Two models, all at 100 % in both arms: the tests decide exactly, the verdict does not.
    c = stats.paired_comparison([1.0, 1.0], [1.0, 1.0], margin=0.05)
    assert c.p_equiv == 0.0
    assert stats.verdicts([c], kinds=["equivalent"]) == ["inconclusive"]
    assert stats.verdicts([c], kinds=["equivalent"], min_models=2) == ["reproduced"]
    big = stats.paired_comparison(np.ones(9), np.zeros(9))
    assert stats.verdicts([big]) == ["inconclusive"]
    assert stats.verdicts([big], min_models=9) == ["reproduced"]


def test_verdicts_reject_bad_kinds():
    c = stats.Comparison(0.1, 0.05, 0.15, 0.01, None, 10)
    with pytest.raises(ValueError, match="unknown claim kind"):
        stats.verdicts([c], kinds=["less"])
    with pytest.raises(ValueError, match="1 comparisons"):
        stats.verdicts([c], kinds=["greater", "greater"])


def test_pool_runs_by_hand():
    # y = 0, 2, 4 with unit errors: Q = 8 on 2 df, so tau^2 = (8 - 2) / (3 - 3/3) = 3, every
    # random-effects weight 1/4, I^2 = 6/8, and P(chi2_2 > 8) = exp(-4).
    p = stats.pool_runs([0.0, 2.0, 4.0], [1.0, 1.0, 1.0])
    t975_2df = 4.302652729911275
    assert p.runs == 3 and p.mean == 2.0 and p.sd == pytest.approx(2.0)
    assert (p.t_low, p.t_high) == pytest.approx((2 - t975_2df * 2 / math.sqrt(3),
                                                 2 + t975_2df * 2 / math.sqrt(3)))
    assert p.q == pytest.approx(8.0) and p.tau == pytest.approx(math.sqrt(3))
    assert p.pooled == pytest.approx(2.0) and p.i2 == pytest.approx(0.75)
    half = 1.959963984540054 / math.sqrt(3 * 0.25)
    assert (p.pooled_low, p.pooled_high) == pytest.approx((2 - half, 2 + half))
    assert p.p_heterogeneity == pytest.approx(math.exp(-4))
    # Two runs closer than their errors: Q = 0.05 < 1 df, so no between-run variance and the
    # pooled estimate is the inverse-variance mean (1 + 1.5/4) / 1.25 = 1.1.
    p = stats.pool_runs([1.0, 1.5], [1.0, 2.0])
    assert p.tau == 0.0 and p.i2 == 0.0 and p.q == pytest.approx(0.05)
    assert p.pooled == pytest.approx(1.1)
    assert p.pooled_high - p.pooled == pytest.approx(1.959963984540054 / math.sqrt(1.25))
    assert p.p_heterogeneity == pytest.approx(math.erfc(math.sqrt(0.05 / 2)))


def test_pool_runs_rejects_bad_input():
    for points, ses, match in [([1.0], [1.0], "at least 2 runs"),
                               ([1.0, 2.0], [1.0], "one length"),
                               ([1.0, 2.0], [1.0, 0.0], "ses finite and > 0"),
                               ([1.0, math.nan], [1.0, 1.0], "must be finite")]:
        with pytest.raises(ValueError, match=match):
            stats.pool_runs(points, ses)
