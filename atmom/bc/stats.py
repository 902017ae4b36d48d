"""Paired comparisons of trained models, a study-wide multiple-comparison correction, and sizing.

Every row of an experiment trains the same seeds ``1..M`` (same initialisation, minibatch stream
and evaluation starts), so two rows are compared through the per-seed differences
``d_i = a_i - b_i`` of a per-model metric (:func:`paired_comparison`):

* the interval: the BCa bootstrap of the ``d_i`` (:func:`atmom.bc.evaluate.bootstrap_difference`);
* no difference: the paired t-test, ``t = mean(d) / (sd(d) / sqrt(M))`` on ``M - 1`` df;
* equivalence within ``±margin``: the two one-sided tests (TOST; D. J. Schuirmann, "A comparison
  of the two one-sided tests procedure ...", J. Pharmacokinet. Biopharm. 15(6), 1987),
  ``p_equiv = max(p(mean > -margin), p(mean < +margin))``.

The p-values of all a study's claims are adjusted together with Holm's step-down procedure (S.
Holm, "A simple sequentially rejective multiple test procedure", Scand. J. Statist. 6(2), 1979),
which keeps the family-wise error rate at ``alpha`` without assuming the claims independent:
``p~_(j) = max_{i <= j} min(1, (m - i + 1) p_(i))`` over the sorted ``p_(1) <= ... <= p_(m)``.
Sizing (:func:`models_needed`): a 95 % interval of half-width ``h`` on a mean difference whose
per-seed differences have SD ``s`` needs ``M = ceil((z s / h)^2)`` seeds, ``z = Phi^-1(0.975)``.

Replicates (:func:`pool_runs`): ``R`` runs' estimates ``y_r`` with standard errors ``s_r``, as the
mean, SD and t interval on ``R - 1`` df of the ``y_r`` (each run one draw), and as the
random-effects estimate of DerSimonian and Laird ("Meta-analysis in clinical trials", Control.
Clin. Trials 7(3), 1986): ``w_r = 1 / s_r^2``, Cochran's ``Q = sum w_r (y_r - y_w)^2`` about the
weighted mean ``y_w``, ``tau^2 = max(0, (Q - (R - 1)) / (sum w_r - sum w_r^2 / sum w_r))``,
weights ``1 / (s_r^2 + tau^2)``, a normal interval; ``Q`` against chi-square on ``R - 1`` df, and
``I^2 = max(0, (Q - (R - 1)) / Q)`` (Higgins and Thompson, "Quantifying heterogeneity in a
meta-analysis", Stat. Med. 21(11), 2002).

Datasets, models and starts (:func:`hierarchical_comparison`): 0/1 outcomes ``y[d, i, r]`` of
dataset replicate ``d`` of ``D``, training seed ``i`` of ``M`` (one model per arm: a pair), start
``r`` of ``R``, through ``z = y_a - y_b = delta + u_d + v_di + w_s + e`` with variances
(:class:`Components`) ``tau^2``, ``sigma_m^2``, ``sigma_s^2`` (the start's effect on the
difference) and ``sigma_e^2`` (mostly Bernoulli noise). Starts are ``"nested"`` (fresh per pair:
:func:`atmom.bc.evaluate.fresh_keys`) or ``"crossed"`` (every model of a dataset on the same
``R``). The estimate is the mean of the dataset means; interval, test and TOST are t ones on:

* ``D >= 2``: ``s^2 / D`` of the dataset means on ``D - 1`` df, unbiased whatever the design
  within datasets (a multi-stage bootstrap adds the within-dataset variance twice: A. C. Davison
  and D. V. Hinkley, "Bootstrap methods and their application", 1997, sec. 3.8);
* ``D = 1``, nested: ``s^2 / M`` of the pair means on ``M - 1`` df (the paired t-test);
* ``D = 1``, crossed: from the two-way mean squares ``MS_m``, ``MS_s``, ``MS_e``,
  ``sigma_m^2 = (MS_m - MS_e) / R`` and ``sigma_s^2 = (MS_s - MS_e) / M`` truncated at 0,
  ``Var = sigma_m^2 / M + sigma_s^2 / R + MS_e / (M R)`` on Satterthwaite's df (the two-way
  bootstrap of A. B. Owen, Ann. Appl. Stat. 1(2), 2007, counts the residual thrice: P.
  McCullagh, "Resampling and exchangeable arrays", Bernoulli 6(2), 2000).

Power (:func:`power`): the estimate normal with variance ``(tau^2 + sigma_m^2 / M + sigma_s^2 /
R' + sigma_e^2 / (M R)) / D`` (``R' = R`` crossed, ``M R`` nested; no ``tau^2`` for ``D = 1``),
its variance estimate that times ``chi^2_df / df``, the rejection probability integrated over it,
at Holm's first-step level ``alpha / k``: a lower bound on each claim's power under Holm.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import scipy.special
import scipy.stats

from atmom.bc.evaluate import bootstrap_difference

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
      point, low, high: the mean difference and its ``confidence`` BCa bootstrap interval.
      p: two-sided p-value of "mean difference = 0" (paired t-test).
      p_equiv: TOST p-value of "|mean difference| >= margin", ``None`` without a margin.
      n: number of seeds (pairs; over all datasets).
      se, df: the estimate's standard error and degrees of freedom (:func:`hierarchical_comparison`
        only, else ``None``).
      per_dataset: each dataset's own comparison (:func:`hierarchical_comparison`).
    """

    point: float
    low: float
    high: float
    p: float
    p_equiv: float | None
    n: int
    se: float | None = None
    df: float | None = None
    per_dataset: tuple = ()

    @property
    def half_width(self) -> float:
        return (self.high - self.low) / 2

    def to_dict(self) -> dict:
        out = {"point": self.point, "ci": [self.low, self.high], "half_width": self.half_width,
               "p": self.p, "p_equiv": self.p_equiv, "n": self.n}
        if self.se is not None:
            out.update(se=self.se, df=self.df, per_dataset=[c.to_dict() for c in self.per_dataset])
        return out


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
    if d.size < 2 or np.ptp(d) == 0:
        diff = float(d.mean()) - mu
        if alternative == "two-sided":
            return 1.0 if diff == 0 else 0.0
        holds = diff > 0 if alternative == "greater" else diff < 0
        return 0.0 if holds else 1.0
    return float(scipy.stats.ttest_1samp(d, mu, alternative=alternative).pvalue)


def _check_fraction(name: str, value) -> None:
    if not 0 < value < 1:
        raise ValueError(f"{name} must be in (0, 1), got {value}")


def _check_margin(margin) -> None:
    if margin is not None and not (isinstance(margin, int | float) and 0 < margin < math.inf):
        raise ValueError(f"margin must be a positive finite number or None, got {margin!r}")


def paired_comparison(a, b, *, margin: float | None = None, confidence: float = 0.95,
                      seed: int = 0, n_boot: int = 10_000) -> Comparison:
    """Compare per-seed values ``a[i]`` and ``b[i]`` (same training seed ``i``): mean of ``a - b``,
    its BCa interval, the paired t-test and, with ``margin``, the TOST equivalence test."""
    a, b = _pairs(a, b)
    _check_margin(margin)
    point, low, high = bootstrap_difference(a, b, confidence, n_boot=n_boot, seed=seed,
                                            paired=True)
    d = a - b
    p_equiv = (None if margin is None else
               max(_t_pvalue(d, -margin, "greater"), _t_pvalue(d, margin, "less")))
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
    _check_fraction("alpha", alpha)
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
    if not (math.isfinite(sd_of_differences) and sd_of_differences >= 0):
        raise ValueError(f"sd_of_differences must be finite and >= 0, got {sd_of_differences}")
    if not half_width > 0:
        raise ValueError(f"half_width must be > 0, got {half_width}")
    _check_fraction("confidence", confidence)
    z = scipy.stats.norm.ppf((1 + confidence) / 2)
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
    y, s = np.asarray(points, dtype=np.float64), np.asarray(ses, dtype=np.float64)
    if y.ndim != 1 or y.shape != s.shape:
        raise ValueError(f"points and ses must be 1-D of one length, got {y.shape} and {s.shape}")
    if y.size < 2:
        raise ValueError(f"pooling needs at least 2 runs, got {y.size}")
    if not (np.isfinite(y).all() and np.isfinite(s).all() and (s > 0).all()):
        raise ValueError("points must be finite and ses finite and > 0")
    _check_fraction("confidence", confidence)
    r = y.size
    mean, sd = float(y.mean()), float(y.std(ddof=1))
    t = scipy.stats.t.ppf((1 + confidence) / 2, r - 1) * sd / math.sqrt(r)
    w = 1 / s**2
    q = float(np.sum(w * (y - np.sum(w * y) / np.sum(w)) ** 2))
    tau2 = max(0.0, (q - (r - 1)) / (np.sum(w) - np.sum(w**2) / np.sum(w)))
    w_re = 1 / (s**2 + tau2)
    pooled = float(np.sum(w_re * y) / np.sum(w_re))
    z = scipy.stats.norm.ppf((1 + confidence) / 2) / math.sqrt(np.sum(w_re))
    return RunPool(runs=r, mean=mean, sd=sd, t_low=mean - t, t_high=mean + t, pooled=pooled,
                   pooled_low=pooled - z, pooled_high=pooled + z, tau=math.sqrt(tau2),
                   i2=max(0.0, (q - (r - 1)) / q) if q > 0 else 0.0, q=q,
                   p_heterogeneity=float(scipy.stats.chi2.sf(q, r - 1)))


STARTS = ("nested", "crossed")


class Components(NamedTuple):
    """Variance components of a paired difference of 0/1 outcomes (module docstring), in squared
    success fractions; ``dataset`` is NaN where a pilot of one dataset could not measure it."""

    dataset: float
    model: float
    start: float
    run: float


def _differences(a, b, starts: str, runs: int = 1) -> list[np.ndarray]:
    """``a - b`` per dataset, each ``[M, R]``, from ``[D, M, R]``, ``[M, R]`` or a sequence of
    ``[M, R]`` arrays (one per dataset, sizes free)."""
    if starts not in STARTS:
        raise ValueError(f"starts must be one of {STARTS}, got {starts!r}")

    def split(x):
        if isinstance(x, list | tuple) and len(x) and np.ndim(x[0]) == 2:
            return [np.asarray(v, dtype=np.float64) for v in x]
        v = np.asarray(x, dtype=np.float64)
        return list(v) if v.ndim == 3 else [v]

    xa, xb = split(a), split(b)
    if [x.shape for x in xa] != [y.shape for y in xb]:
        raise ValueError(f"a and b need the same datasets of the same [models, runs] shapes "
                         f"(paired), got {[x.shape for x in xa]} and {[y.shape for y in xb]}")
    runs = max(runs, 2 if starts == "crossed" else 1)
    for x in xa:
        if x.ndim != 2 or x.shape[0] < 2 or x.shape[1] < runs:
            raise ValueError(f"each dataset needs [models, runs] outcomes of >= 2 models and >= "
                             f"{runs} runs here, got shape {x.shape}")
    if not all(np.isfinite(x).all() for x in xa + xb):
        raise ValueError("a hierarchical comparison got a non-finite outcome")
    return [x - y for x, y in zip(xa, xb, strict=True)]


def _mean_squares(z: np.ndarray) -> tuple[float, float, float]:
    """Two-way ANOVA of ``z [M, R]`` without replication: MS of models, starts and residual."""
    (m, r), g = z.shape, z.mean()
    a, b = z.mean(1) - g, z.mean(0) - g
    e = z - g - a[:, None] - b[None, :]
    return r * (a @ a) / (m - 1), m * (b @ b) / (r - 1), (e * e).sum() / ((m - 1) * (r - 1))


def _crossed_variance(ms, m: int, r: int) -> tuple[float, float]:
    """Variance of a crossed ``[M, R]`` mean from its (observed or expected) mean squares, the
    components truncated at 0, and Satterthwaite's degrees of freedom."""
    c = np.array([ms[0] > ms[2], ms[1] > ms[2], 0.0])
    c[2] = 1 - c[0] - c[1]  # MS_e once, less once per component it was subtracted from
    terms = c * np.array(ms, dtype=np.float64)
    v, dfs = float(terms.sum()), np.array([m - 1, r - 1, (m - 1) * (r - 1)])
    return v / (m * r), (v**2 / float(np.sum(terms**2 / dfs)) if v > 0 else math.inf)


def _within(z: np.ndarray, starts: str) -> tuple[float, float, float]:
    """(mean, its variance, degrees of freedom) of one dataset's differences ``z [M, R]``."""
    if starts == "crossed":
        return (float(z.mean()), *_crossed_variance(_mean_squares(z), *z.shape))
    return float(z.mean()), float(z.mean(1).var(ddof=1)) / len(z), float(len(z) - 1)


def _t_comparison(point, var, df, margin, confidence, n, per_dataset=()) -> Comparison:
    """t interval, two-sided t test and TOST of an estimate; a zero variance decides exactly."""
    se, p_equiv = math.sqrt(var), None
    if se == 0:
        low = high = point
        p = float(point == 0)
        if margin is not None:
            p_equiv = float(abs(point) >= margin)
    else:
        # stdtr and stdtrit: the t distribution's CDF and its inverse.
        h = float(scipy.special.stdtrit(df, (1 + confidence) / 2)) * se
        low, high, p = point - h, point + h, float(2 * scipy.special.stdtr(df, -abs(point) / se))
        if margin is not None:
            p_equiv = float(max(scipy.special.stdtr(df, -(point + margin) / se),
                                scipy.special.stdtr(df, (point - margin) / se)))
    return Comparison(point, low, high, p, p_equiv, int(n), se, float(df), tuple(per_dataset))


def hierarchical_comparison(a, b, *, starts: str = "nested", margin: float | None = None,
                            confidence: float = 0.95) -> Comparison:
    """Arm ``a`` against arm ``b`` over datasets, paired models and starts (module docstring):
    ``a[d][i, r]`` is dataset ``d``'s model of seed ``i`` on start ``r`` (``[D, M, R]``, ``[M, R]``
    for one dataset, or one ``[M, R]`` per dataset). ``per_dataset``: each dataset's own."""
    _check_margin(margin)
    _check_fraction("confidence", confidence)
    zs = _differences(a, b, starts)
    per = [_t_comparison(*_within(z, starts), margin, confidence, len(z)) for z in zs]
    if len(per) == 1:
        return per[0]._replace(per_dataset=tuple(per))
    y = np.array([c.point for c in per])
    return _t_comparison(float(y.mean()), float(y.var(ddof=1)) / y.size, y.size - 1, margin,
                         confidence, sum(c.n for c in per), per)


def variance_components(a, b, *, starts: str = "nested") -> Components:
    """Method-of-moments :class:`Components` of a pilot (outcomes as for
    :func:`hierarchical_comparison`, >= 2 runs per model), averaged over datasets, truncated at 0.
    A nested pilot cannot tell starts from runs (each start meets one pair): ``start`` is 0 and
    ``run`` their sum, all a nested design needs. ``dataset``: ``s^2`` of the dataset means less
    their mean within-dataset variance; NaN for one dataset."""
    zs, rows = _differences(a, b, starts, runs=2), []
    for z in zs:
        if starts == "crossed":
            ms_m, ms_s, ms_e = _mean_squares(z)
            rows.append(((ms_m - ms_e) / z.shape[1], (ms_s - ms_e) / len(z), ms_e))
        else:
            ms_e = z.var(axis=1, ddof=1).mean()
            rows.append((z.mean(1).var(ddof=1) - ms_e / z.shape[1], 0.0, ms_e))
    model, start, run = np.maximum(np.mean(rows, axis=0), 0.0)
    dataset = math.nan
    if len(zs) > 1:
        within = np.mean([_within(z, starts)[1] for z in zs])
        dataset = max(0.0, float(np.var([z.mean() for z in zs], ddof=1) - within))
    return Components(dataset, float(model), float(start), float(run))


class Power(NamedTuple):
    """``difference``: probability that the two-sided test finds a true ``effect`` (with its
    sign); ``equivalence``: that TOST shows ``|difference| < margin`` at a true 0 (NaN where not
    asked); the design's ``se`` and ``df``."""

    difference: float
    equivalence: float
    se: float
    df: float


_CHI2_GRID = (np.arange(4096) + 0.5) / 4096  # probabilities of the quadrature over chi-square


def power(components: Components, *, datasets: int, models: int, runs: int,
          starts: str = "nested", effect: float | None = 0.05, margin: float | None = 0.05,
          family: int = 1, alpha: float = 0.05) -> Power:
    """Power of a claim of ``datasets`` x ``models`` (per arm and dataset) x ``runs`` at Holm's
    first-step level ``alpha / family`` (module docstring)."""
    for name, v, low in (("datasets", datasets, 1), ("models", models, 2), ("runs", runs, 1),
                         ("family", family, 1)):
        if not isinstance(v, int | np.integer) or isinstance(v, bool) or v < low:
            raise ValueError(f"{name} must be an int >= {low}, got {v!r}")
    if starts not in STARTS or not 0 < alpha < 1:
        raise ValueError(f"starts must be one of {STARTS} and alpha in (0, 1), got {starts!r}, "
                         f"{alpha}")
    _check_margin(margin)
    c, d, m, r = components, int(datasets), int(models), int(runs)
    if any(not math.isfinite(x) or x < 0 for x in c[1:]) or (d > 1 and not c.dataset >= 0):
        raise ValueError(f"components must be finite and >= 0 (dataset too, for {d} datasets: "
                         f"a one-dataset pilot leaves it NaN), got {tuple(c)}")
    if d == 1 and starts == "crossed":
        var, df = _crossed_variance((c.run + r * c.model, c.run + m * c.start, c.run), m, r)
    else:
        start = c.start / r if starts == "crossed" else c.start / (m * r)
        var = ((c.dataset if d > 1 else 0.0) + c.model / m + start + c.run / (m * r)) / d
        df = float(d - 1 if d > 1 else m - 1)
    if not var > 0:
        raise ValueError(f"components {tuple(c)} give the estimate no variance")
    se, level = math.sqrt(var), alpha / family
    s_hat = se * np.sqrt(scipy.stats.chi2.ppf(_CHI2_GRID, df) / df)
    diff = eq = math.nan
    if effect is not None:
        crit = scipy.stats.t.ppf(1 - level / 2, df) * s_hat
        diff = float(np.mean(scipy.stats.norm.sf((crit - abs(effect)) / se)))
    if margin is not None:
        reach = margin - scipy.stats.t.ppf(1 - level, df) * s_hat  # TOST: |estimate| < reach
        eq = float(np.mean(np.clip(2 * scipy.stats.norm.cdf(reach / se) - 1, 0, None)))
    return Power(diff, eq, se, df)


def models_for_power(components: Components, *, datasets: int, runs: int, target: float = 0.8,
                     max_models: int = 100_000, **kwargs) -> int:
    """Fewest models per arm and dataset at which every power :func:`power` is asked for
    (``effect``, ``margin``; other ``kwargs`` as there) reaches ``target``."""
    _check_fraction("target", target)

    def enough(m: int) -> bool:
        p = power(components, datasets=datasets, models=m, runs=runs, **kwargs)
        return all(x >= target for x in (p.difference, p.equivalence) if not math.isnan(x))

    lo, hi = 1, 2
    while not enough(hi):
        if hi >= max_models:
            raise ValueError(f"power {target} is out of reach with {datasets} datasets and "
                             f"{runs} runs up to {max_models} models (more datasets or runs)")
        lo, hi = hi, min(2 * hi, max_models)
    while hi - lo > 1:
        lo, hi = (lo, (lo + hi) // 2) if enough((lo + hi) // 2) else ((lo + hi) // 2, hi)
    return hi


__all__ = ["KINDS", "MIN_MODELS", "STARTS", "VERDICTS", "Comparison", "Components", "Power",
           "RunPool", "hierarchical_comparison", "holm", "models_for_power", "models_needed",
           "paired_comparison", "pool_runs", "power", "variance_components", "verdicts"]
