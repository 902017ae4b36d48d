"""The regime map: where a robust optimizer closes the oracle gap, by contamination and batch size.

At-Adam weights the stream of *batch* gradients; a minibatch of 32 from a dense amateur mix nearly
always holds several flagged pairs, so that stream has no outliers to reject. The map asks where
the method's own regime is: per task and batch size ``B`` one experiment
(``regime_<task>_b<B>``, an :class:`experiments.config.ExperimentConfig` run by
:mod:`experiments.runner`), each with the mixes (:func:`mixes`) of the task's 15 (qbchain) or 10
(D'Claw) expert episodes

* clean, and with sparse glitches on a share ``f`` of the training pairs (:data:`GLITCH_RATES`:
  the action replaced by a uniform draw over the action box, ``atmom.bc.data.glitch``; the rates
  nested within a dataset replicate),
* with the dense amateur at :data:`DENSE_SHARES` of the training pairs (``experiments.dose``),

and the rows Adam, t-Adam (k=1), At-Adam lambda=0.9 and 0.999, AdaTerm, the oracle (Adam without
the flagged pairs: glitches and amateur deviations) and, at ``B > 1``, the per-example transforms
(``pe_t_adam``, ``pe_at_adam_0.999``; at ``B = 1`` they are t-Adam and At-Adam, so they are not
trained there). Scaling rules, one place (:func:`steps`, :func:`learning_rate`): every ``B``
sees the same :data:`EXAMPLES` examples per model, in ``E / B`` steps, with the learning rate
``1e-3 sqrt(B / 32)`` (the square-root rule for adaptive optimizers: S. Malladi, K. Lyu,
A. Panigrahi, S. Arora, "On the SDEs and scaling rules for adaptive gradient algorithms",
NeurIPS 2022); validation every tenth of the run; every row of a ``B`` alike. Design otherwise
the v2 study's (``docs/results/v2/PLAN.md``): its dataset replicates (generator seeds 1..16, read
from :data:`DATASETS`), fresh starts per model, the calibrated env, best-validation parameters.

Per cell ``(B, mix)`` and row (:func:`analyze`): success, validation NLL and action MSE with
hierarchical intervals and the difference from Adam (``experiments.claims``: over datasets,
paired models and nested starts), the oracle gap (oracle - Adam) and the share of it each robust
row closes (:func:`gap_share`, Fieller's interval; "no gap" where the gap's own interval holds
0). Outputs under ``--out``: each experiment's JSON, rows and bar figure; ``regime_<task>.json``
(every number behind the figure, sealed), ``regime_<task>.md`` (the table) and
``figures/regime_<task>.png`` (a heat map per ``B``, :func:`experiments.figures.regime_figure`).

    python -m experiments.regime --dry-run                  # programs, steps, a GPU projection
    python -m experiments.regime --out docs/results/regime  # run (resumable), analyse, draw
    python -m experiments.regime --figure-only --out DIR    # redraw from regime_<task>.json
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import types
from collections.abc import Sequence

import numpy as np

from atmom._io import atomic_path, atomic_write_bytes
from atmom.cli import guarded, lock_output, positive_int, quiet
from atmom.optim.optimizers import PER_EXAMPLE
from experiments import claims as claimlib
from experiments import cli, digests, figures, reproduce, results, runner, training
from experiments import config as cfglib
from experiments import rows as rowtable
from experiments.claims import Claim
from experiments.config import ExperimentConfig, Mix, condition_key
from experiments.runner import CI_CLAIMS_HIERARCHICAL
from experiments.specs import PAPER_FOUR, ExperimentSpec

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# ------------------------------------------------------------------ design (the plan's parameters)
# Examples per model E, the same for every batch size; the reference batch and learning rate the
# others scale from.
EXAMPLES = 32 * 20_000
REFERENCE_BATCH = 32
REFERENCE_LEARNING_RATE = rowtable.DEFAULT_LEARNING_RATE
BATCH_SIZES = (32, 4, 1)
GLITCH_RATES = (0.005, 0.02, 0.08)  # beside f = 0, the clean mix
DENSE_SHARES = (0.25, 0.5)
N_EXPERT = {"qbchain": 15, "dclaw": 10}
# The amateur episodes of the v2 datasets, the pool a dense share is cut from.
N_AMATEUR_POOL = {"qbchain": 34, "dclaw": 14}
TASKS = ("qbchain", "dclaw")
# D'Claw joins once its v2 calibration exists (docs/results/v2/calibration.json).
DEFAULT_TASKS = ("qbchain",)
REPLICATES, MODELS, RUNS = 4, 8, 50
EXTRA_ROWS = ("adaterm", rowtable.ORACLE.key)
# The per-example rows and the batch row each one is at B = 1 (tests/test_per_example.py).
PER_EXAMPLE_BASE = {"pe_t_adam": "t_adam", "pe_at_adam_0.999": "at_adam_0.999"}
ROBUST_ROWS = ("t_adam", "at_adam_0.9", "at_adam_0.999", "adaterm", *PER_EXAMPLE_BASE)
DATASETS = os.path.join(ROOT, "docs", "results", "v2", "datasets")
METRICS = ("success", "val_nll", "action_mse")
CONFIDENCE = 0.95
SCHEMA_VERSION = 1
SECTIONS = {"name": str, "task": str, "design": dict, "cells": list}


def steps(batch_size: int, examples: int = EXAMPLES) -> int:
    """Training steps at ``batch_size``: ``examples / batch_size``, which must be whole and a
    multiple of 10 (ten validation points: ``experiments.training.train_config``)."""
    for name, v in (("batch_size", batch_size), ("examples", examples)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    n, rest = divmod(examples, batch_size)
    if rest or n % 10:
        raise ValueError(f"examples {examples} over batch {batch_size} must give a whole number "
                         f"of steps that is a multiple of 10, got {examples / batch_size:g}")
    return n


def learning_rate(batch_size: int) -> float:
    """``1e-3 sqrt(B / 32)``: the square-root scaling rule (module docstring)."""
    return REFERENCE_LEARNING_RATE * math.sqrt(batch_size / REFERENCE_BATCH)


def mixes(task: str) -> tuple[Mix, ...]:
    """The clean expert mix, its glitch rates, then the dense amateur shares."""
    n, pool = N_EXPERT[task], N_AMATEUR_POOL[task]
    return (Mix(n, 0), *(Mix(n, 0, glitch=f) for f in GLITCH_RATES),
            *(Mix(n, pool, amateur_share=s) for s in DENSE_SHARES))


def extra_rows(batch_size: int) -> tuple[str, ...]:
    """The rows after the paper's four: AdaTerm, the oracle, and at ``B > 1`` the per-example
    transforms."""
    return EXTRA_ROWS + (tuple(PER_EXAMPLE_BASE) if batch_size > 1 else ())


def name(task: str, batch_size: int) -> str:
    return f"regime_{task}_b{batch_size}"


def spec(task: str, batch_size: int, examples: int = EXAMPLES) -> ExperimentSpec:
    """The experiment of ``task`` at ``batch_size`` as data (no claims: the map is read through
    :func:`analyze`)."""
    if task not in TASKS:
        raise ValueError(f"unknown regime task {task!r}; known: {', '.join(TASKS)}")
    n = steps(batch_size, examples)
    shown = "/".join(f"{100 * f:g}" for f in (0, *GLITCH_RATES))
    dense = "/".join(f"{100 * s:g}" for s in DENSE_SHARES)
    return ExperimentSpec(
        name(task, batch_size),
        f"regime map, {task}, batch {batch_size}: {N_EXPERT[task]} experts with {shown} % "
        f"glitches or {dense} % amateur pairs ({n} steps, lr {learning_rate(batch_size):.3g})",
        f"{task}, regime map at batch size {batch_size}: {N_EXPERT[task]} expert episodes, "
        f"clean, with sparse glitches or with the dense amateur; {examples} examples per model.",
        task, mixes(task), PAPER_FOUR, MODELS, RUNS, None,
        fields=(("extra_optimizers", extra_rows(batch_size)),))


def config(task: str, batch_size: int, *, examples: int = EXAMPLES, replicates: int = REPLICATES,
           models: int = MODELS, runs: int = RUNS, out: str = "results",
           **overrides) -> ExperimentConfig:
    """The experiment's config: the v2 preset's design (replicates of the v2 datasets, fresh
    starts, the calibrated env, compact datasets, no padding) with the regime's sizes, steps and
    learning rate, then ``overrides`` (any field)."""
    if not isinstance(replicates, int) or not 1 <= replicates <= len(cfglib.V2.dataset_seeds):
        raise ValueError(f"replicates must be an int in [1, {len(cfglib.V2.dataset_seeds)}] (the "
                         f"v2 datasets), got {replicates!r}")
    fields = dict(steps=steps(batch_size, examples), batch_size=batch_size,
                  learning_rate=learning_rate(batch_size), seeds=models, runs=runs, out=out,
                  dataset_seeds=cfglib.V2.dataset_seeds[:replicates], row_seeds=())
    return spec(task, batch_size, examples).config("v2", **{**fields, **overrides})


def stage_datasets(cfg: ExperimentConfig, source: str | None = DATASETS) -> list[str]:
    """Copy the config's replicate files that ``source`` holds (the v2 datasets) into
    ``<out>/datasets/``, each checked against ``source``'s manifest first (a one-line
    ``ValueError`` if it differs); files already there stay. The runner pins the copies in the
    output's own manifest when it reads them. Returns the names copied."""
    if source is None or not os.path.isdir(source):
        return []
    manifest = digests.read_manifest(source)
    folder, copied = os.path.join(cfg.out, "datasets"), []
    for r in range(len(cfg.dataset_seeds)):
        file = training.dataset_filename(cfg.replicate_dataset(r))
        src, dst = os.path.join(source, file), os.path.join(folder, file)
        if os.path.exists(dst) or not os.path.exists(src):
            continue
        want = manifest.get(file, {}).get("sha256")
        if want is not None and digests.file_sha256(src) != want:
            raise ValueError(f"{src} differs from its folder's manifest (sha256): not copied")
        os.makedirs(folder, exist_ok=True)
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)
        copied.append(file)
    return copied


# ------------------------------------------------------------------------------ the oracle gap


def fieller(x, y, confidence: float = CONFIDENCE) -> dict:
    """The ratio ``mean(x) / mean(y)`` of paired units ``(x_u, y_u)`` with Fieller's interval.

    With ``k`` units, means ``x, y``, the covariance of the means ``V = cov(x_u, y_u) / k`` and
    ``t = t_{k-1}`` at ``confidence``, the interval is ``{S: (x - S y)^2 <= t^2 (V_xx - 2 S V_xy
    + S^2 V_yy)}`` (E. C. Fieller, "Some problems in interval estimation", J. R. Stat. Soc. B
    16(2), 1954), the roots of ``a S^2 - 2 b S + c`` with ``a = y^2 - t^2 V_yy``,
    ``b = x y - t^2 V_xy``, ``c = x^2 - t^2 V_xx``. It is a bounded interval exactly when
    ``a > 0``, i.e. when the t interval of ``mean(y)`` excludes 0 (``gap``: True); otherwise
    it is unbounded and none is given. Returns ``point`` (None when ``mean(y) = 0``), ``low``,
    ``high``, ``gap``, the means, the t interval of ``mean(y)`` and the units' count.
    """
    # scipy.special: 0.26 s beyond JAX on a 2-core CPU, not at import
    from scipy.special import stdtrit

    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    k = x.size
    if x.shape != y.shape or x.ndim != 1 or k < 2 or not np.isfinite(x).all() or not (
            np.isfinite(y).all()):
        raise ValueError(f"fieller needs two paired 1-d arrays of >= 2 finite units, got shapes "
                         f"{x.shape} and {y.shape}")
    mx, my = float(x.mean()), float(y.mean())
    v = np.cov(x, y, ddof=1) / k
    t = float(stdtrit(k - 1, (1 + confidence) / 2))
    a = my * my - t * t * v[1, 1]
    out = {"point": mx / my if my != 0 else None, "low": None, "high": None, "gap": a > 0,
           "numerator": mx, "denominator": my,
           "denominator_ci": [my - t * math.sqrt(v[1, 1]), my + t * math.sqrt(v[1, 1])],
           "units": k}
    if a > 0:
        b = mx * my - t * t * v[0, 1]
        c = mx * mx - t * t * v[0, 0]
        r = math.sqrt(max(b * b - a * c, 0.0))  # >= 0 in exact arithmetic: the point is inside
        out["low"], out["high"] = (b - r) / a, (b + r) / a
    return out


def _aligned(row: dict, adam: dict, oracle: dict):
    """Per dataset seed present in all three, the ``[M, R]`` outcomes of the models all three
    trained (the first ``M``), with finite values in each."""
    out = {}
    for d in (d for d in adam if d in row and d in oracle):
        m = min(len(row[d]), len(adam[d]), len(oracle[d]))
        xs = [x[d][:m] for x in (row, adam, oracle)]
        ok = np.logical_and.reduce([np.isfinite(x).all(1) for x in xs])
        if ok.sum() >= 2:
            out[d] = [x[ok] for x in xs]
    return out


def gap_share(row: dict, adam: dict, oracle: dict, confidence: float = CONFIDENCE) -> dict:
    """The share of the oracle gap a row closes, ``S = (row - Adam) / (oracle - Adam)``: 0 is
    Adam, 1 the oracle. ``row``, ``adam``, ``oracle``: ``{dataset seed: [models, runs]}`` outcomes
    of one metric (``experiments.claims.replicate_outcomes``), the models of one seed paired.

    The estimate is the ratio of the pooled means (the share of the mean gap; a mean of
    per-dataset ratios would blow up on a dataset whose gap is near 0), with :func:`fieller`'s
    interval over the dataset means of the two paired differences (row - Adam, oracle - Adam),
    on ``D - 1`` degrees of freedom, or with one dataset over its pair means on ``M - 1``: the
    units and degrees of freedom of the claims' hierarchical intervals
    (``atmom.bc.stats.hierarchical_comparison``), whose dataset means carry all the variance of
    models and nested starts, with the covariance of the two differences (they share Adam's
    models). Why Fieller: the interval is bounded exactly when the gap's own t interval
    excludes 0, so "no gap" is one rule for both; the delta method's symmetric interval
    under-covers when the gap is within a few standard errors of 0, the case that matters here;
    a bootstrap over 4 datasets has 35 distinct resamples. Checked against simulations of known
    share (tests/test_regime.py). Returns :func:`fieller`'s result with ``no_gap``,
    ``unit`` (``"dataset"`` or ``"model"``), and each dataset's own share (over its models).
    """
    aligned = _aligned(row, adam, oracle)
    if not aligned:
        raise ValueError("gap_share: no dataset has two models with finite outcomes in the row, "
                         "Adam and the oracle")
    per = []
    for d, (r, a, o) in aligned.items():
        s = fieller((r - a).mean(1), (o - a).mean(1), confidence)
        per.append({"dataset_seed": d, "point": s["point"], "ci_95": _ci(s),
                    "no_gap": not s["gap"], "models": s["units"]})
    if len(aligned) >= 2:
        num = [(r - a).mean() for r, a, _ in aligned.values()]
        gap = [(o - a).mean() for _, a, o in aligned.values()]
        out, unit = fieller(num, gap, confidence), "dataset"
    else:
        ((r, a, o),) = aligned.values()
        num, gap = (r - a).mean(1), (o - a).mean(1)
        out, unit = fieller(num, gap, confidence), "model"
    return {"point": out["point"], "ci_95": _ci(out), "no_gap": not out["gap"],
            "numerator": out["numerator"], "gap": out["denominator"],
            "gap_ci_95": out["denominator_ci"], "unit": unit, "units": out["units"],
            "unit_values": {"numerator": np.asarray(num).tolist(), "gap": np.asarray(gap).tolist()},
            "per_dataset": per}


def _ci(f: dict) -> list[float] | None:
    return None if f["low"] is None else [f["low"], f["high"]]


# ------------------------------------------------------------------------------ the analysis


def _labels(payload: dict) -> list[str]:
    return [m["label"] for m in payload["config"]["mixes"]]


def _compare(i: int, a: str, b: str | None, metric: str, mixes, conds) -> dict:
    """``a`` against ``b`` (or its level, with ``b`` None) on mix ``i`` over datasets, paired
    models and starts, in the metric's own units (NLL and MSE: lower is better)."""
    claim = Claim(f"{a} - {b}", (i, a), None if b is None else (i, b),
                  reference=0.0 if b is None else None, metric=metric, family="exploratory")
    j = claimlib.compare(claim, mixes, conds)
    sign = claimlib.METRICS[metric]
    lo, hi = sorted(sign * v for v in j["ci_95"])
    out = {"point": sign * j["difference"], "ci_95": [lo, hi], "p": j["p"], "design": j["design"],
           "per_dataset": [{"dataset_seed": p["dataset_seed"],
                            "point": sign * p["difference"],
                            "ci_95": sorted(sign * v for v in p["ci_95"])}
                           for p in j["per_dataset"]]}
    if b is None:
        out.pop("p")
    return out


def _or_none(fn, *args):
    """``fn(*args)``, or None where too few models have finite values (e.g. NLLs of diverged
    models): the cell then shows no number rather than the analysis stopping."""
    try:
        return fn(*args)
    except ValueError:
        return None


def analyze_experiment(payload: dict) -> list[dict]:
    """The cells of one experiment (one batch size): per mix the oracle gap and per row its
    level, its difference from Adam and (robust rows) its share of the gap, for every metric."""
    cfg = payload["config"]
    conds = {c["key"]: c for c in payload["conditions"]}
    labels = _labels(payload)
    mixes = [types.SimpleNamespace(label=m) for m in labels]
    row_keys = [*cfg["optimizers"], *cfg["extra_optimizers"]]
    cells = []
    for i, (m, label) in enumerate(zip(cfg["mixes"], labels, strict=True)):
        have = [r for r in row_keys if condition_key(label, r) in conds]
        cell = {"batch_size": cfg["batch_size"], "mix": label,
                "kind": "glitch" if m.get("glitch") else "dense" if m.get("amateur_share")
                else "clean", "glitch": m.get("glitch", 0.0),
                "amateur_share": m.get("amateur_share", 0.0), "steps": cfg["steps"],
                "learning_rate": cfg["learning_rate"], "gap": {}, "rows": {}}
        both = "adam" in have and rowtable.ORACLE.key in have
        for metric in METRICS:
            if both:
                cell["gap"][metric] = _or_none(_compare, i, rowtable.ORACLE.key, "adam", metric,
                                               mixes, conds)
        for r in have:
            c = conds[condition_key(label, r)]
            entry = {"label": c["optimizer_label"], "n_pairs": c.get("n_pairs"),
                     "level": {}, "vs_adam": {}, "share": {}}
            for metric in METRICS:
                entry["level"][metric] = _or_none(_compare, i, r, None, metric, mixes, conds)
                if r != "adam" and "adam" in have:
                    entry["vs_adam"][metric] = _or_none(_compare, i, r, "adam", metric, mixes,
                                                        conds)
                if both and r in ROBUST_ROWS:
                    out = [claimlib.replicate_outcomes(conds[condition_key(label, k)], metric)
                           for k in (r, "adam", rowtable.ORACLE.key)]
                    entry["share"][metric] = _or_none(gap_share, *out)
            cell["rows"][r] = entry
        cells.append(cell)
    return cells


def analyze(task: str, payloads: dict[int, dict]) -> dict:
    """The regime map of ``task`` from its experiments' payloads (by batch size): design and
    cells (:func:`analyze_experiment`), largest batch first."""
    if not payloads:
        raise ValueError(f"no regime experiment of {task!r} to analyse")
    cells, design = [], {}
    for b in sorted(payloads, reverse=True):
        p = payloads[b]
        cfg = p["config"]
        cells += analyze_experiment(p)
        design[str(b)] = {"experiment": p["name"], "steps": cfg["steps"],
                          "learning_rate": cfg["learning_rate"], "models": cfg["seeds"],
                          "runs": cfg["runs"], "dataset_seeds": cfg["dataset_seeds"],
                          "rows": [*cfg["optimizers"], *cfg["extra_optimizers"]],
                          "examples": cfg["steps"] * cfg["batch_size"]}
    return {
        "schema": "regime", "regime_schema_version": SCHEMA_VERSION, "name": f"regime_{task}",
        "task": task, "design": {
            "per_batch_size": design,
            "scaling": (f"equal examples per model (steps = E / B); learning rate "
                        f"{REFERENCE_LEARNING_RATE:g} sqrt(B / {REFERENCE_BATCH}) (square-root "
                        "rule, Malladi et al. 2022); validation every tenth of the run"),
            "share": ("(row - Adam) / (oracle - Adam), the ratio of the pooled means; "
                      f"{100 * CONFIDENCE:g} % Fieller interval over dataset means (one dataset: "
                      "pair means), t on units - 1 df; no_gap where the gap's t interval holds 0"),
            "intervals": _intervals(),
            "units": "success as a fraction; NLL in nats per pair and action MSE (lower is "
                     "better); differences row - reference in these units",
        },
        "row_labels": {r: e["label"] for c in cells for r, e in c["rows"].items()},
        "cells": cells,
    }


def _intervals() -> str:
    return CI_CLAIMS_HIERARCHICAL.split(";")[0]


def result_path(out: str, task: str) -> str:
    return os.path.join(out, f"regime_{task}.json")


def write_analysis(out: str, analysis: dict) -> list[str]:
    """Write ``regime_<task>.json`` (sealed), ``regime_<task>.md`` and the figure, each
    atomically, all three rendered before the first is written."""
    task = analysis["task"]
    data, md = results.sealed(analysis), summary_markdown(analysis).encode()
    png = figure(analysis)
    paths = [result_path(out, task), os.path.join(out, f"regime_{task}.md"),
             os.path.join(out, "figures", f"regime_{task}.png")]
    for path, blob in zip(paths, (data, md, png), strict=True):
        atomic_write_bytes(path, blob)
    return paths


def read_analysis(path: str) -> dict:
    """A ``regime_<task>.json`` checked (schema, sections, sha256): one-line errors."""
    return results.read_sealed(path, "regime_schema_version", (SCHEMA_VERSION,), SECTIONS)


# ------------------------------------------------------------------------ table and figure


def _pct(x: float | None, signed: bool = False) -> str:
    return "–" if x is None else f"{100 * x:{'+' if signed else ''}.1f}"


def _share_text(s: dict | None) -> str:
    if s is None or s["point"] is None and not s["no_gap"]:
        return "–"
    if s["no_gap"]:
        return "no gap"
    return f"{s['point']:.2f} [{s['ci_95'][0]:.2f}, {s['ci_95'][1]:.2f}]"


def summary_markdown(analysis: dict) -> str:
    """The map as a table: per batch size, mix and row the success with its interval, the
    difference from Adam, the share of the oracle gap (success, then NLL), NLL and MSE."""
    lines = [f"# Regime map: {analysis['task']}", "",
             f"Scaling: {analysis['design']['scaling']}.", "",
             f"Intervals: {analysis['design']['intervals']}. Share of the oracle gap: "
             f"{analysis['design']['share']}.", "",
             "| B | training set | oracle − Adam, success pts (95 %) | row | success % (95 %) | "
             "− Adam, pts (95 %) | share of gap, success | share of gap, val NLL | "
             "best val NLL | action MSE |", "|---|---|---|---|---|---|---|---|---|---|"]
    def interval(x, signed):
        if x is None:
            return "–"
        lo, hi = x["ci_95"]
        return f"{_pct(x['point'], signed)} ({_pct(lo, signed)}, {_pct(hi, signed)})"

    def value(x):
        return "–" if x is None else f"{x['point']:.3g}"

    for c in analysis["cells"]:
        gap = interval(c["gap"].get("success"), True)
        for e in c["rows"].values():
            lines.append(
                f"| {c['batch_size']} | {c['mix']} | {gap} | {e['label']} | "
                f"{interval(e['level']['success'], False)} | "
                f"{interval(e['vs_adam'].get('success'), True)} | "
                f"{_share_text(e['share'].get('success'))} | "
                f"{_share_text(e['share'].get('val_nll'))} | "
                f"{value(e['level']['val_nll'])} | {value(e['level']['action_mse'])} |")
    return "\n".join(lines) + "\n"


def figure_panels(analysis: dict, metric: str = "success") -> list[dict]:
    """The heat map's numbers, one panel per batch size: its mixes (columns), the oracle gap of
    each (point and interval, in the metric's units), per robust row the share of the gap
    (``None``: the row was not trained at that B) and ``same``: the rows not trained at B = 1
    because they are another row there (the per-example ones)."""
    panels: dict[int, dict] = {}
    for c in analysis["cells"]:
        p = panels.setdefault(c["batch_size"], {"batch_size": c["batch_size"], "mixes": [],
                                                "gap": {}, "shares": {}, "steps": c["steps"],
                                                "same": {}})
        p["mixes"].append(c["mix"])
        g = c["gap"].get(metric)
        p["gap"][c["mix"]] = None if g is None else (g["point"], *g["ci_95"])
        for r in ROBUST_ROWS:
            e = c["rows"].get(r)
            p["shares"].setdefault(r, {})[c["mix"]] = None if e is None else e["share"].get(metric)
            if e is None and c["batch_size"] == 1 and r in PER_EXAMPLE_BASE:
                p["same"][r] = PER_EXAMPLE_BASE[r]  # the per-example row is its batch row here
    return [panels[b] for b in sorted(panels, reverse=True)]


def figure(analysis: dict, metric: str = "success") -> bytes:
    """The regime map's figure from its analysis (a results file's contents)."""
    labels = {r: analysis["row_labels"].get(r) or rowtable.label(r) for r in ROBUST_ROWS}
    per = analysis["design"]["per_batch_size"]
    any_b = next(iter(per.values()))
    title = (f"regime map, {analysis['task']}: share of the oracle gap in {metric} each robust "
             f"row closes (0 = Adam, 1 = oracle); {len(any_b['dataset_seeds'])} datasets x "
             f"{any_b['models']} models x {any_b['runs']} fresh starts, {any_b['examples']} "
             f"examples per model;\ncells: point and {100 * CONFIDENCE:g} % Fieller interval; "
             "hatched: no gap (its interval holds 0)")
    return figures.regime_figure(title, figure_panels(analysis, metric), labels,
                                 "points" if metric == "success" else metric)


# ------------------------------------------------------------------------------ cost
# The projection for one GPU (an estimate; docs/experiments.md, "The regime map"). A training call
# trains one row on one mix, every replicate's models in one program, ``steps`` sequential steps
# of ``t(M, B) = FLOOR + M c(B)`` seconds for its M models:
# * FLOOR and c at batch 32 from the two small-count rates measured for At-Adam 0.999
#   (docs/benchmarks.md): one model 8 737 model-steps/s (one H200), 64 models 247 714 (one H100):
#   t(1) = 114 us, t(64) = 258 us, so FLOOR = 112 us a step and c = 2.29 us a model-step
#   (t(32) = 185 us; the full-size dose rows on one H100 trained 32 models x 20 000 steps in
#   2.2-3.5 s, 110-175 us a step). FLOOR is taken to be the same at every batch size (the scan's
#   per-step launches and small kernels do not shrink with B): the estimate's weakest part;
# * c(B) = c r(B), r(B) the step time at B over that at 32 of the same row on the 2-core CPU
#   (``python benchmarks/regime_step.py --steps 1000 --repeats 2``, 32 models, 2026-12-25):
#   Adam 0.57 at B = 4, 0.30 at 1 (used for Adam and the oracle); At-Adam 0.999 0.63 and 0.53
#   (every other batch row); per-example At-Adam 0.15 at 4;
# * the per-example rows: c(B) x PER_EXAMPLE_COST, their step costing about 5x a batch step at
#   B = 32 on one H200 (14x on the CPU).
# Evaluation: env-steps at 1.1e5 a second (JAX physics, one H100; docs/benchmarks.md); compiling:
# 15 s a training program, 30 s an evaluation program (one H100; experiments.training).
GPU_STEP_FLOOR_S = 112e-6
GPU_MODEL_STEP_S = 2.29e-6
PER_EXAMPLE_COST = 5.0
CPU_STEP_RATIO = {"adam": {32: 1.0, 4: 0.57, 1: 0.30},
                  "t_momentum": {32: 1.0, 4: 0.63, 1: 0.53},
                  "per_example": {32: 1.0, 4: 0.15}}
GPU_ENV_STEPS_S = 1.1e5
GPU_COMPILE_S = {"training": 15.0, "evaluation": 30.0, "demo rollouts": 30.0}


def _ratio(kind: str, batch_size: int) -> float:
    """r(B) of the projection: measured at 1, 4 and 32, interpolated in log B between them."""
    table = CPU_STEP_RATIO[kind]
    bs = sorted(table)
    if batch_size in table:
        return table[batch_size]
    lo = max([b for b in bs if b < batch_size], default=bs[0])
    hi = min([b for b in bs if b > batch_size], default=bs[-1])
    if lo == hi:
        return table[lo]
    w = math.log(batch_size / lo) / math.log(hi / lo)
    return table[lo] + w * (table[hi] - table[lo])


def _kind(row: rowtable.Row) -> str:
    if row.optimizer in PER_EXAMPLE:
        return "per_example"
    return "adam" if row.optimizer == "adam" else "t_momentum"


def step_seconds(row: rowtable.Row, batch_size: int, models: int) -> float:
    """The projection's seconds per training step of ``models`` models of ``row`` at
    ``batch_size`` in one program on one GPU (the comment above)."""
    kind = _kind(row)
    c = GPU_MODEL_STEP_S * _ratio(kind, batch_size)
    return GPU_STEP_FLOOR_S + models * c * (PER_EXAMPLE_COST if kind == "per_example" else 1.0)


def projection(configs: Sequence[ExperimentConfig]) -> dict:
    """``experiments.reproduce.plan`` of the configs with per experiment its training calls,
    sequential steps and model-steps, and the projected seconds on one GPU of training (batch
    and per-example rows apart), evaluation and compilation (the comment above)."""
    out = reproduce.plan(configs)
    for e, cfg in zip(out["experiments"], configs, strict=True):
        d = len(cfg.dataset_seeds)
        train = {"batch": 0.0, "per_example": 0.0}
        sequential = 0
        for i in range(len(cfg.mixes)):
            for r in cfg.rows:
                m = d * cfg.models(r.key, i)
                sequential += cfg.steps
                kind = "per_example" if _kind(r) == "per_example" else "batch"
                train[kind] += cfg.steps * step_seconds(r, cfg.batch_size, m)
        e.update(batch_size=cfg.batch_size, models_per_call=d * cfg.seeds,
                 sequential_steps=sequential, train_batch_s=train["batch"],
                 train_per_example_s=train["per_example"],
                 eval_s=e["env_steps"] / GPU_ENV_STEPS_S)
    out["compile_s"] = sum(GPU_COMPILE_S[k] * v for k, v in out["programs"].items())
    out["total_s"] = out["compile_s"] + sum(e["train_batch_s"] + e["train_per_example_s"]
                                            + e["eval_s"] for e in out["experiments"])
    return out


def dry_run(configs: Sequence[ExperimentConfig], source: str | None = DATASETS) -> str:
    """:func:`projection` as text, with the dataset files ``source`` has for the configs."""
    p = projection(configs)
    lines = ["| experiment | B | steps | lr | training calls | sequential steps | model-steps | "
             "env-steps | GPU: train batch rows | per-example rows | evaluation |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for e, cfg in zip(p["experiments"], configs, strict=True):
        lines.append(
            f"| {e['name']} | {e['batch_size']} | {e['steps']} | {cfg.learning_rate:.3g} | "
            f"{e['training_calls']} | {e['sequential_steps']:.3g} | {e['model_steps']:.3g} | "
            f"{e['env_steps']:.3g} | {e['train_batch_s'] / 60:.1f} min | "
            f"{e['train_per_example_s'] / 60:.1f} min | {e['eval_s'] / 60:.1f} min |")
    progs = p["programs"]
    files = {training.dataset_filename(c.replicate_dataset(r))
             for c in configs for r in range(len(c.dataset_seeds))}
    have = {f for f in files if source and os.path.exists(os.path.join(source, f))}
    lines += ["", f"compiled programs: {sum(progs.values())} ("
              + ", ".join(f"{v} {k}" for k, v in progs.items()) + f"), about "
              f"{p['compile_s'] / 60:.0f} min to compile on one GPU",
              f"datasets: {len(files)} files, {len(have)} of them in {source} (copied), "
              f"{len(files) - len(have)} to generate",
              f"projected on one GPU: {p['total_s'] / 60:.0f} min in all (an estimate: the "
              "step-time model in experiments.regime, per experiment above)"]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    return guarded("experiments.regime", lambda: _main(argv))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.regime",
                                description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="+", choices=TASKS, default=list(DEFAULT_TASKS))
    p.add_argument("--batch-sizes", type=positive_int, nargs="+", default=list(BATCH_SIZES),
                   metavar="B")
    p.add_argument("--examples", type=positive_int, default=EXAMPLES,
                   help=f"examples per model, every batch size alike (default {EXAMPLES})")
    p.add_argument("--replicates", type=positive_int, default=REPLICATES,
                   help=f"dataset replicates, the v2 datasets' first N (default {REPLICATES})")
    p.add_argument("--models", type=positive_int, default=MODELS,
                   help=f"models per arm and replicate (default {MODELS})")
    p.add_argument("--runs", type=positive_int, default=RUNS,
                   help=f"fresh evaluation starts per model (default {RUNS})")
    p.add_argument("--out", default="results", help="result folder (default: results/)")
    p.add_argument("--datasets", default=DATASETS,
                   help="the folder whose dataset files (and manifest) are copied into "
                        "OUT/datasets (default: the v2 study's)")
    p.add_argument("--dry-run", action="store_true",
                   help="print the programs, steps and a GPU projection; run nothing")
    p.add_argument("--analyze-only", action="store_true",
                   help="analyse the experiments' JSON files already in --out (no training)")
    p.add_argument("--figure-only", action="store_true",
                   help="redraw figures/regime_<task>.png from regime_<task>.json in --out")
    p.add_argument("--force", action="store_true", help="recompute rows already stored")
    p.add_argument("--quiet", action="store_true", help="no progress lines or bars")
    return p


def _configs(parser, args) -> list[tuple[str, list[ExperimentConfig]]]:
    out = []
    for task in args.tasks:
        try:
            out.append((task, [config(task, b, examples=args.examples,
                                      replicates=args.replicates, models=args.models,
                                      runs=args.runs, out=args.out)
                               for b in dict.fromkeys(args.batch_sizes)]))
        except ValueError as err:
            parser.error(f"{task}: {err}")
    return out


def _main(argv: Sequence[str] | None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    quiet(args.quiet)
    if sum((args.dry_run, args.analyze_only, args.figure_only)) > 1:
        parser.error("--dry-run, --analyze-only and --figure-only exclude each other")
    if args.figure_only:
        return _redraw(parser, args)
    configs = _configs(parser, args)
    if args.dry_run:
        print(dry_run([c for _, cs in configs for c in cs], args.datasets))
        return 0

    if not args.analyze_only:
        cli.require_extra(parser, "experiments.regime")
    try:
        results.check_out_dir(args.out)
    except ValueError as err:
        parser.error(str(err))
    with lock_output(args.out):
        try:
            for task, cfgs in configs:
                payloads = _load(cfgs) if args.analyze_only else _run(cfgs, args)
                for path in write_analysis(args.out, analyze(task, payloads)):
                    runner.log(not args.quiet, f"wrote {path}")
        except (ValueError, results.StoredFileError) as err:
            print(f"experiments.regime: {err}", file=sys.stderr)
            return 1
    return 0


def run_experiments(cfgs: Sequence[ExperimentConfig], *, source: str | None = DATASETS,
                    progress: bool = True, force: bool = False, cache=None) -> dict[int, dict]:
    """Run each config's experiment (its datasets first copied from ``source``:
    :func:`stage_datasets`), resumable per row; their payloads by batch size."""
    cache, payloads = runner.Cache() if cache is None else cache, {}
    for cfg in cfgs:
        stage_datasets(cfg, source)
        s = spec(cfg.task, cfg.batch_size, cfg.steps * cfg.batch_size)
        payloads[cfg.batch_size] = s.run(cfg, progress=progress, cache=cache, force=force)
    return payloads


def _run(cfgs: list[ExperimentConfig], args) -> dict[int, dict]:
    cli.enable_compilation_cache(os.path.join(args.out, ".cache", "jax"))
    return run_experiments(cfgs, source=args.datasets, progress=not args.quiet,
                           force=args.force)


def _load(cfgs: list[ExperimentConfig]) -> dict[int, dict]:
    found = results.load_results(cfgs[0].out, [c.name for c in cfgs])
    missing = [c.name for c in cfgs if c.name not in found]
    if missing:
        raise ValueError(f"--analyze-only: no {', '.join(f'{n}.json' for n in missing)} in "
                         f"{cfgs[0].out}")
    return {c.batch_size: found[c.name] for c in cfgs}


def _redraw(parser, args) -> int:
    for task in args.tasks:
        path = result_path(args.out, task)
        if not os.path.exists(path):
            parser.error(f"--figure-only: no {path}")
        try:
            png = figure(read_analysis(path))
        except results.StoredFileError as err:
            parser.error(str(err))
        target = os.path.join(args.out, "figures", f"regime_{task}.png")
        atomic_write_bytes(target, png)
        print(f"wrote {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
