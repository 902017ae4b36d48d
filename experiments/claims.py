"""The paper's claims as checkable, paired comparisons, and their verdicts.

A :class:`Claim` compares two arms ``a`` and ``b``, each ``(mix index, row key)`` of one
experiment, on one metric: ``a > b`` (kind ``"greater"``) or ``|a - b| < margin`` (kind
``"equivalent"``). Every arm trains the same seeds ``1..M``, so model ``i`` of ``a`` and model ``i``
of ``b`` share their initialisation and data order, and the comparison is paired over seeds
(:func:`atmom.bc.stats.paired_comparison`). Verdicts are Holm-adjusted across a whole study, one
family per ``family`` (``"primary"``: the paper's statements on success; ``"secondary"``: the same
comparisons on other metrics, and controls; ``"exploratory"``: reported with their unadjusted p,
no Holm and no verdict): :func:`verdicts`.

Metrics, per model, oriented so that larger is better:

* ``success``: the primary success rate over the model's evaluation runs;
* ``success_last_step``: the task's success flag at the end of the budget;
* ``val_nll``, ``action_mse``: offline, on the held-out expert pairs (lower is better, so negated);
* ``median_k``: the median over parameter leaves of the dof factor k of the model's last record,
  compared with the constant ``reference`` (``b`` is then ``None``).

With dataset replicates or fresh starts (conditions with a ``replicates`` section, from
``experiments.runner.conditions``) a claim is estimated over datasets, the models paired by seed
within each, and starts (:func:`atmom.bc.stats.hierarchical_comparison`: nested with fresh
starts, crossed with shared ones), on the 0/1 outcome of every run for the success metrics and
on per-model values for the others; the per-dataset estimates are kept beside the pooled one,
with the claim's own variance components, from which :func:`verdicts` reports its power at
Holm's first step (:data:`POWER_EFFECT`, and TOST at a true 0).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from experiments.config import condition_key

KINDS = ("greater", "equivalent")
# metric -> sign that makes larger better
METRICS = {"success": 1.0, "success_last_step": 1.0, "val_nll": -1.0, "action_mse": -1.0,
           "median_k": 1.0}
FAMILIES = ("primary", "secondary", "exploratory")
# Success points within which two arms count as equivalent, and the half-width the decisive
# preset sizes every primary comparison for.
MARGIN = 0.05
HALF_WIDTH = 0.05
ALPHA = 0.05
# The true difference whose power a hierarchical claim reports (success points), beside TOST's at
# a true 0 within its margin.
POWER_EFFECT = 0.05


@dataclasses.dataclass(frozen=True)
class Claim:
    """A checkable reading of the paper.

    ``a`` and ``b`` are ``(mix index, row key)`` into the experiment's config (a negative index
    counts from the last mix), so a claim survives overriding the mix sizes; ``b`` is ``None``
    when ``a`` is compared with the constant ``reference``. ``paper_lines`` are the line numbers
    of the statement in the paper's source (at_momentum_iros2021.tex); ``central`` claims are
    sized and trained first by the decisive preset.
    """

    text: str
    a: tuple[int, str]
    b: tuple[int, str] | None
    kind: str = "greater"
    metric: str = "success"
    paper_lines: str = ""
    central: bool = False
    family: str = "primary"
    margin: float = MARGIN
    reference: float | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"claim kind must be one of {KINDS}, got {self.kind!r}")
        if self.metric not in METRICS:
            raise ValueError(f"claim metric must be one of {tuple(METRICS)}, got {self.metric!r}")
        if self.family not in FAMILIES:
            raise ValueError(f"claim family must be one of {FAMILIES}, got {self.family!r}")
        if (self.b is None) == (self.reference is None):
            raise ValueError("a claim compares a with either an arm b or a reference value")

    def arms(self) -> list[tuple[int, str]]:
        return [self.a] if self.b is None else [self.a, self.b]

    def resolved(self, n_mixes: int) -> Claim:
        """The claim with negative mix indices turned into positive ones."""
        def fix(arm):
            if arm is None:
                return None
            i, row = arm
            j = i + n_mixes if i < 0 else i
            if not 0 <= j < n_mixes:
                raise ValueError(f"claim {self.text!r} refers to mix {i}; this run has {n_mixes}")
            return (j, row)

        return dataclasses.replace(self, a=fix(self.a), b=fix(self.b))


def per_model(entry: dict, metric: str) -> np.ndarray:
    """A condition's per-model values of ``metric``, oriented larger-is-better (NaN: missing)."""
    sign = METRICS[metric]
    if metric in ("success", "success_last_step"):
        values = entry[metric]["per_model"]
    elif metric == "val_nll":
        values = entry["val_nll"]["best"]
    elif metric == "action_mse":
        values = entry["action_mse"]["per_seed"]
    else:
        if "dof" not in entry:
            raise ValueError(f"{entry['key']} has no dof record (record_dof is off)")
        values = entry["dof"]["median_k_last_per_seed"]
    return sign * np.asarray([math.nan if v is None else v for v in values], float)


def _stats():
    """:mod:`atmom.bc.stats`, imported on first use: with JAX and SciPy's stats it costs 3 s on a
    2-core CPU, which reading the claims (experiments.specs) does without."""
    from atmom.bc import stats

    return stats


def arm_keys(claim: Claim, mixes: Sequence) -> list[str]:
    """The condition keys (``mix/row``) of the claim's arms, ``a`` first."""
    return [condition_key(mixes[i].label, row) for i, row in claim.arms()]


def format_difference(metric: str, difference: float, ci_95: Sequence[float]) -> str:
    """``+d (+lo, +hi)`` to 3 significant digits, success metrics in points."""
    k = 100 if metric.startswith("success") else 1
    lo, hi = ci_95
    return f"{k * difference:+.3g} ({k * lo:+.3g}, {k * hi:+.3g})"


def paired_values(claim: Claim, mixes: Sequence, conditions: dict[str, dict]):
    """``(a values, b values, key a, key b)`` over the seeds both arms trained (seeds 1..n)."""
    keys = arm_keys(claim, mixes)
    for key in keys:
        if key not in conditions:
            raise ValueError(f"claim {claim.text!r} refers to {key!r}, not a condition of this run")
    a = per_model(conditions[keys[0]], claim.metric)
    if claim.b is None:
        return a, np.full_like(a, claim.reference), keys[0], None
    b = per_model(conditions[keys[1]], claim.metric)
    n = min(len(a), len(b))  # arms may hold more models than the claim needs (decisive preset)
    return a[:n], b[:n], keys[0], keys[1]


def compare(claim: Claim, mixes: Sequence, conditions: dict[str, dict], *, seed: int = 0) -> dict:
    """The claim's paired comparison, without a verdict (that needs the study: :func:`verdicts`);
    over datasets, models and starts where the conditions have replicates."""
    stats = _stats()

    claim = claim.resolved(len(mixes))
    keys = arm_keys(claim, mixes)
    if keys[0] in conditions and "replicates" in conditions[keys[0]]:
        return _compare_hierarchical(claim, keys, conditions)
    a, b, key_a, key_b = paired_values(claim, mixes, conditions)
    ok = np.isfinite(a) & np.isfinite(b)
    # An equivalence margin in success points; the other metrics have no such scale here.
    margin = claim.margin if claim.metric in ("success", "success_last_step") else None
    c = stats.paired_comparison(a[ok], b[ok], margin=margin, seed=seed)
    sign = METRICS[claim.metric]
    return {
        "text": claim.text,
        "kind": claim.kind,
        "metric": claim.metric,
        "family": claim.family,
        "central": claim.central,
        "paper_lines": claim.paper_lines,
        "a": key_a,
        "b": key_b,
        "reference": claim.reference,
        "margin": margin,
        # In the metric's own units (a val_nll in nats, not negated).
        "value_a": float(sign * np.mean(a[ok])) if ok.any() else None,
        "value_b": float(sign * np.mean(b[ok])) if ok.any() else None,
        "n_models": int(c.n),
        # Oriented larger-is-better: a positive difference favours a.
        "difference": float(c.point),
        "ci_95": [float(c.low), float(c.high)],
        "half_width": float((c.high - c.low) / 2),
        "p": float(c.p),
        "p_equiv": None if c.p_equiv is None else float(c.p_equiv),
        "per_seed_difference_sd": float(np.std(a[ok] - b[ok], ddof=1)) if ok.sum() > 1 else None,
    }


def replicate_outcomes(entry: dict, metric: str) -> dict[int, np.ndarray]:
    """A replicated condition's outcomes per dataset seed, ``[models, runs]`` oriented
    larger-is-better: every run's 0/1 success for the success metrics, else the per-model value
    as one "run" (NaN: missing)."""
    if metric in ("success", "success_last_step"):
        values = np.asarray(entry[f"{metric}_per_run"], float)
    else:
        values = per_model(entry, metric)[:, None]
    reps = entry["replicates"]
    parts = np.split(values, np.cumsum([r["models"] for r in reps])[:-1])
    return {r["dataset_seed"]: x for r, x in zip(reps, parts, strict=True)}


def _compare_hierarchical(claim: Claim, keys: list[str], conditions: dict[str, dict]) -> dict:
    """:func:`compare` over datasets, paired models and starts (module docstring)."""
    stats = _stats()

    for key in keys:
        if key not in conditions:
            raise ValueError(f"claim {claim.text!r} refers to {key!r}, not a condition of this run")
    xa = replicate_outcomes(conditions[keys[0]], claim.metric)
    xb = (replicate_outcomes(conditions[keys[1]], claim.metric) if claim.b is not None else
          {d: np.full_like(x, claim.reference) for d, x in xa.items()})
    seeds, a, b = [], [], []
    for d in (d for d in xa if d in xb):  # models 1..n on every dataset: the first n pair up
        n = min(len(xa[d]), len(xb[d]))
        ok = np.isfinite(xa[d][:n]).all(1) & np.isfinite(xb[d][:n]).all(1)
        if ok.sum() >= 2:
            seeds, a, b = [*seeds, d], [*a, xa[d][:n][ok]], [*b, xb[d][:n][ok]]
    if not seeds:
        raise ValueError(f"claim {claim.text!r}: no dataset replicate has two models with "
                         "finite values in both arms")
    per_run = a[0].shape[1] > 1
    fresh = conditions[keys[0]].get("starts") == "fresh"
    starts = "crossed" if per_run and not fresh else "nested"
    margin = claim.margin if claim.metric in ("success", "success_last_step") else None
    c = stats.hierarchical_comparison(a, b, starts=starts, margin=margin)
    components = None
    if per_run:
        v = stats.variance_components(a, b, starts=starts)
        components = {k: (None if math.isnan(x) else float(x)) for k, x in v._asdict().items()}
    sign = METRICS[claim.metric]
    pair_means = np.concatenate([x.mean(1) - y.mean(1) for x, y in zip(a, b, strict=True)])
    return {
        "text": claim.text, "kind": claim.kind, "metric": claim.metric, "family": claim.family,
        "central": claim.central, "paper_lines": claim.paper_lines, "a": keys[0],
        "b": keys[1] if claim.b is not None else None, "reference": claim.reference,
        "margin": margin,
        "value_a": float(sign * np.mean(np.concatenate(a))),
        "value_b": float(sign * np.mean(np.concatenate(b))),
        "n_models": int(c.n),
        "difference": float(c.point),
        "ci_95": [float(c.low), float(c.high)],
        "half_width": float(c.half_width),
        "p": float(c.p),
        "p_equiv": None if c.p_equiv is None else float(c.p_equiv),
        "per_seed_difference_sd": float(np.std(pair_means, ddof=1)),
        "se": float(c.se), "df": float(c.df),
        "design": {"datasets": len(seeds), "models": int(min(len(x) for x in a)),
                   "runs": int(a[0].shape[1]), "starts": starts},
        "per_dataset": [{"dataset_seed": d, "difference": float(p.point),
                         "ci_95": [float(p.low), float(p.high)], "n_models": int(p.n)}
                        for d, p in zip(seeds, c.per_dataset, strict=True)],
        "variance_components": components,
    }


def claim_power(judged: dict, family: int, alpha: float = ALPHA) -> dict | None:
    """A hierarchical claim's power at Holm's first-step level ``alpha / family`` from its own
    variance components: of the two-sided test at a true :data:`POWER_EFFECT`, and of TOST at a
    true 0 within its margin (``atmom.bc.stats.power``); None without components."""
    stats = _stats()

    comps, design = judged.get("variance_components"), judged.get("design")
    if comps is None or design is None:
        return None
    c = stats.Components(*(math.nan if comps[k] is None else comps[k]
                           for k in stats.Components._fields))
    try:
        p = stats.power(c, datasets=design["datasets"], models=design["models"],
                        runs=design["runs"], starts=design["starts"], effect=POWER_EFFECT,
                        margin=judged.get("margin") or MARGIN, family=family, alpha=alpha)
    except ValueError:  # no variance at all (every run of both arms alike): nothing to say
        return None
    return {"effect": POWER_EFFECT, "level": alpha / family, "difference": float(p.difference),
            "equivalence": float(p.equivalence)}


def verdicts(judged: Sequence[dict], *, alpha: float = ALPHA, scope: str = "study",
             family_sizes: dict[str, int] | None = None) -> list[dict]:
    """``judged`` (from :func:`compare`) with Holm-adjusted p-values and verdicts
    (:func:`atmom.bc.stats.verdicts`), each family adjusted across all of ``judged`` together.

    A ``greater`` claim is *reproduced* when the adjusted test finds ``a`` above ``b``,
    *contradicted* when below, *equivalent* when the two are shown to be within the margin, else
    *inconclusive*; an ``equivalent`` claim is *reproduced* when equivalence is shown,
    *contradicted* when a difference is. A hierarchical claim also gets its ``power`` at its
    family's Holm first-step level (:func:`claim_power`). An ``exploratory`` claim keeps its
    unadjusted p (verdict ``"exploratory"``, power at ``alpha``). ``family_sizes`` declares a
    family's size in advance (a plan's): a study judged before all its claims are in is adjusted
    as if the missing ones had p = 1, so no verdict is easier than the complete study's.
    """
    stats = _stats()

    out = [dict(j) for j in judged]
    for family in FAMILIES:
        idx = [i for i, j in enumerate(out) if j["family"] == family]
        if not idx:
            continue
        if family == "exploratory":
            for i in idx:
                out[i].update(verdict="exploratory", p_holm=None, holm_scope="none (exploratory)")
                if "variance_components" in out[i]:
                    out[i]["power"] = claim_power(out[i], 1, alpha)
            continue
        size = max(len(idx), (family_sizes or {}).get(family, 0))
        comps = [stats.Comparison(out[i]["difference"], *out[i]["ci_95"], out[i]["p"],
                                  out[i]["p_equiv"], out[i]["n_models"]) for i in idx]
        missing = [stats.Comparison(0.0, 0.0, 0.0, 1.0, 1.0, 0)] * (size - len(idx))
        kinds = [out[i]["kind"] for i in idx] + ["greater"] * len(missing)
        words = stats.verdicts(comps + missing, kinds=kinds, alpha=alpha)
        p_holm = stats.holm([c.p for c in comps + missing])
        scope_text = f"{scope}, {family} family of {size} claims" + (
            f" ({size - len(idx)} not yet judged, at p = 1)" if missing else "")
        for i, word, p in zip(idx, words, p_holm, strict=False):
            out[i].update(verdict=word, p_holm=float(p), holm_scope=scope_text)
            if "variance_components" in out[i]:
                out[i]["power"] = claim_power(out[i], size, alpha)
    return out
