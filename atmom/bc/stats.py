"""Paired comparisons of trained models, a study-wide multiple-comparison correction, and sizing.

Every row of an experiment trains the same seeds ``1..M`` (same initialisation, same minibatch
stream, same evaluation starts), so two rows are compared through the per-seed differences
``d_i = a_i - b_i`` of a per-model metric (a success rate over the model's runs, a validation NLL,
...). For ``M`` seeds:

* the interval of the mean difference is the BCa bootstrap of the ``d_i``
  (:func:`atmom.bc.evaluate.bootstrap_difference` with ``paired=True``);
* the test of "no difference" is the paired t-test, ``t = mean(d) / (sd(d) / sqrt(M))`` with
  ``M - 1`` degrees of freedom (``scipy.stats.ttest_1samp``); with hundreds of models the mean of
  bounded differences is close to normal, and the test only ranks the claims for Holm below;
* the test of equivalence within ``±margin`` is the two one-sided tests (TOST; D. J. Schuirmann,
  "A comparison of the two one-sided tests procedure ...", J. Pharmacokinet. Biopharm. 15(6),
  1987): ``p_equiv = max(p(mean > -margin), p(mean < +margin))``.

A study judges many claims at once, so the p-values of all its claims are adjusted together with
Holm's step-down procedure (S. Holm, "A simple sequentially rejective multiple test procedure",
Scand. J. Statist. 6(2), 1979), which keeps the family-wise error rate at ``alpha`` without
assuming the claims independent: sort the ``m`` p-values ``p_(1) <= ... <= p_(m)`` and take
``p~_(j) = max_{i <= j} min(1, (m - i + 1) p_(i))``.

Sizing: to reach a 95 % interval of half-width ``h`` on a mean difference whose per-seed
differences have standard deviation ``s`` (from a pilot), ``M = ceil((z s / h)^2)`` seeds, with
``z = Phi^-1(0.975)`` (:func:`models_needed`).

Several runs of one claim (replicates: the same experiment run again, where float rounding makes
every model a fresh draw) each give an estimate ``y_r`` with standard error ``s_r`` (the paired
t-test's ``sd(d) / sqrt(M)``). :func:`pool_runs` summarises ``R`` of them two ways:

* each run one draw: the mean of the ``y_r``, their SD, and the t interval with ``R - 1``
  degrees of freedom; it makes no use of the ``s_r`` and so holds whatever varies between runs;
* the random-effects pooled estimate of DerSimonian and Laird ("Meta-analysis in clinical
  trials", Control. Clin. Trials 7(3), 1986): with ``w_r = 1 / s_r^2``, Cochran's
  ``Q = sum w_r (y_r - y_w)^2`` about the weighted mean ``y_w``, the between-run variance
  ``tau^2 = max(0, (Q - (R - 1)) / (sum w_r - sum w_r^2 / sum w_r))``, weights
  ``1 / (s_r^2 + tau^2)`` and a normal interval. ``Q`` against chi-square with ``R - 1`` degrees
  of freedom tests whether the runs differ more than their own errors allow, and
  ``I^2 = max(0, (Q - (R - 1)) / Q)`` (Higgins and Thompson, "Quantifying heterogeneity in a
  meta-analysis", Stat. Med. 21(11), 2002) is the share of their spread that does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

# What a claim can assert about two rows a and b: "greater" (a > b) or "equivalent" (|a - b| <
# margin). Verdicts, study-wide: reproduced, contradicted, equivalent, inconclusive.
KINDS = ("greater", "equivalent")
VERDICTS = ("reproduced", "contradicted", "equivalent", "inconclusive")
# Fewest seeds for a verdict other than inconclusive. With a handful of models the tests below
# rest on a variance they cannot estimate: every model of both arms at 0 % (or 100 %) gives
# constant differences, decided exactly, and would read "equivalent" from two models.
MIN_MODELS = 10


class Comparison(NamedTuple):
    """Paired comparison of two rows: ``mean(a - b)`` over ``n`` seeds.

    Attributes:
      point: the mean difference.
      low, high: its ``confidence`` BCa bootstrap interval.
      p: two-sided p-value of "mean difference = 0" (paired t-test).
      p_equiv: TOST p-value of "|mean difference| >= margin", ``None`` without a margin.
      n: number of seeds (pairs).
    """

    point: float
    low: float
    high: float
    p: float
    p_equiv: float | None
    n: int

    @property
    def half_width(self) -> float:
        return (self.high - self.low) / 2

    def to_dict(self) -> dict:
        return {"point": self.point, "ci": [self.low, self.high], "half_width": self.half_width,
                "p": self.p, "p_equiv": self.p_equiv, "n": self.n}


def _pairs(a, b) -> tuple[np.ndarray, np.ndarray]:
    a, b = (np.asarray(x, dtype=np.float64) for x in (a, b))
    if a.ndim != 1 or b.ndim != 1 or a.size == 0 or a.size != b.size:
        raise ValueError(f"a paired comparison needs two 1-D arrays of the same non-zero length "
                         f"(one value per seed), got shapes {a.shape} and {b.shape}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("a paired comparison got a non-finite per-seed value")
    return a, b


def _t_pvalue(d: np.ndarray, mu: float, alternative: str) -> float:
    """p-value of the one-sample t-test of ``mean(d)`` against ``mu``; constant ``d`` (the t
    statistic is infinite or undefined) is decided exactly."""
    from scipy import stats

    if d.size < 2 or np.ptp(d) == 0:
        diff = float(d.mean()) - mu
        if alternative == "two-sided":
            return 1.0 if diff == 0 else 0.0
        holds = diff > 0 if alternative == "greater" else diff < 0
        return 0.0 if holds else 1.0
    return float(stats.ttest_1samp(d, mu, alternative=alternative).pvalue)


def paired_comparison(a, b, *, margin: float | None = None, confidence: float = 0.95,
                      seed: int = 0, n_boot: int = 10_000) -> Comparison:
    """Compare per-seed values ``a[i]`` and ``b[i]`` (same training seed ``i``): mean of ``a - b``,
    its BCa interval, the paired t-test and, with ``margin``, the TOST equivalence test."""
    from atmom.bc.evaluate import bootstrap_difference

    a, b = _pairs(a, b)
    if margin is not None and not (isinstance(margin, int | float) and 0 < margin < math.inf):
        raise ValueError(f"margin must be a positive finite number or None, got {margin!r}")
    point, low, high = bootstrap_difference(a, b, confidence, n_boot=n_boot, seed=seed,
                                            paired=True)
    d = a - b
    p_equiv = None
    if margin is not None:
        p_equiv = max(_t_pvalue(d, -margin, "greater"), _t_pvalue(d, margin, "less"))
    return Comparison(point=float(point), low=float(low), high=float(high),
                      p=_t_pvalue(d, 0.0, "two-sided"), p_equiv=p_equiv, n=int(d.size))


def holm(p_values: Sequence[float]) -> np.ndarray:
    """Holm-adjusted p-values, in the input's order (module docstring)."""
    p = np.asarray(p_values, dtype=np.float64)
    if p.ndim != 1:
        raise ValueError(f"p_values must be 1-D, got shape {p.shape}")
    if p.size and not ((p >= 0) & (p <= 1)).all():
        raise ValueError("p_values must lie in [0, 1]")
    m = p.size
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    adjusted = np.empty(m)
    adjusted[order] = np.maximum.accumulate(scaled)
    return adjusted


def verdicts(comparisons: Sequence[Comparison], *, kinds: Sequence[str] | None = None,
             alpha: float = 0.05, min_models: int = MIN_MODELS) -> list[str]:
    """The verdict of each claim of a study, Holm-corrected across all of them.

    ``kinds[i]`` (default all ``"greater"``) says what claim ``i`` asserts of its comparison
    ``a - b``. The difference tests of all claims form one Holm family, the equivalence tests
    (claims whose comparison has a margin) another. For a ``"greater"`` claim: *reproduced* when
    the adjusted difference test rejects and ``point > 0``, *contradicted* when it rejects and
    ``point < 0``, else *equivalent* when the adjusted equivalence test rejects (the rows differ by
    less than the margin), else *inconclusive*. For an ``"equivalent"`` claim: *reproduced* when
    equivalence is shown, *contradicted* when a difference is, else *inconclusive*. A
    comparison of fewer than ``min_models`` seeds is *inconclusive* whatever its tests say (it
    still takes its place in the Holm families).
    """
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    kinds = ["greater"] * len(comparisons) if kinds is None else list(kinds)
    if len(kinds) != len(comparisons):
        raise ValueError(f"{len(kinds)} kinds for {len(comparisons)} comparisons")
    for k in kinds:
        if k not in KINDS:
            raise ValueError(f"unknown claim kind {k!r}; known: {', '.join(KINDS)}")
    p_diff = holm([c.p for c in comparisons])
    with_margin = [i for i, c in enumerate(comparisons) if c.p_equiv is not None]
    p_eq = np.ones(len(comparisons))
    p_eq[with_margin] = holm([comparisons[i].p_equiv for i in with_margin])
    out = []
    for c, kind, pd, pe in zip(comparisons, kinds, p_diff, p_eq, strict=True):
        if c.n < min_models:
            out.append("inconclusive")
            continue
        differs, same = pd < alpha and c.point != 0, pe < alpha
        if kind == "greater":
            out.append("reproduced" if differs and c.point > 0 else
                       "contradicted" if differs else "equivalent" if same else "inconclusive")
        else:
            out.append("reproduced" if same and not differs else
                       "contradicted" if differs else "inconclusive")
    return out


def models_needed(sd_of_differences: float, *, half_width: float = 0.05,
                  confidence: float = 0.95, minimum: int = 10) -> int:
    """Seeds for a ``confidence`` interval of half-width ``half_width`` on a mean difference whose
    per-seed differences have standard deviation ``sd_of_differences`` (normal approximation)."""
    from scipy import stats

    if not (math.isfinite(sd_of_differences) and sd_of_differences >= 0):
        raise ValueError(f"sd_of_differences must be finite and >= 0, got {sd_of_differences}")
    if not half_width > 0:
        raise ValueError(f"half_width must be > 0, got {half_width}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    z = stats.norm.ppf((1 + confidence) / 2)
    return max(int(minimum), math.ceil((z * sd_of_differences / half_width) ** 2))


class RunPool(NamedTuple):
    """Several runs' estimates of one difference, together (:func:`pool_runs`)."""

    runs: int
    mean: float
    sd: float
    t_low: float
    t_high: float
    pooled: float
    pooled_low: float
    pooled_high: float
    tau: float
    i2: float
    q: float
    p_heterogeneity: float


def pool_runs(points: Sequence[float], ses: Sequence[float], *,
              confidence: float = 0.95) -> RunPool:
    """Estimates ``points`` of one difference from several runs, with standard errors ``ses``,
    pooled (module docstring: the t interval over runs and the DerSimonian-Laird estimate)."""
    from scipy import stats

    y = np.asarray(points, dtype=np.float64)
    s = np.asarray(ses, dtype=np.float64)
    if y.ndim != 1 or y.shape != s.shape:
        raise ValueError(f"points and ses must be 1-D of one length, got {y.shape} and {s.shape}")
    if y.size < 2:
        raise ValueError(f"pooling needs at least 2 runs, got {y.size}")
    if not (np.isfinite(y).all() and np.isfinite(s).all() and (s > 0).all()):
        raise ValueError("points must be finite and ses finite and > 0")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    r = y.size
    mean, sd = float(y.mean()), float(y.std(ddof=1))
    t = stats.t.ppf((1 + confidence) / 2, r - 1) * sd / math.sqrt(r)
    w = 1 / s**2
    q = float(np.sum(w * (y - np.sum(w * y) / np.sum(w)) ** 2))
    tau2 = max(0.0, (q - (r - 1)) / (np.sum(w) - np.sum(w**2) / np.sum(w)))
    w_re = 1 / (s**2 + tau2)
    pooled = float(np.sum(w_re * y) / np.sum(w_re))
    z = stats.norm.ppf((1 + confidence) / 2) / math.sqrt(np.sum(w_re))
    return RunPool(runs=r, mean=mean, sd=sd, t_low=mean - t, t_high=mean + t, pooled=pooled,
                   pooled_low=pooled - z, pooled_high=pooled + z, tau=math.sqrt(tau2),
                   i2=max(0.0, (q - (r - 1)) / q) if q > 0 else 0.0, q=q,
                   p_heterogeneity=float(stats.chi2.sf(q, r - 1)))


__all__ = ["KINDS", "MIN_MODELS", "VERDICTS", "Comparison", "RunPool", "holm", "models_needed",
           "paired_comparison", "pool_runs", "verdicts"]
