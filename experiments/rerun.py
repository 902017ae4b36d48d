"""Do two runs of the same rows agree? Experiments' arms from two result folders, paired by seed.

On these tasks one model's success behaves like a random draw once float rounding changes (another
machine, another number of models in one vmap, or a GPU's run-to-run choice of kernels), while an
arm's mean over many models should move only within its interval. Two runs of the same rows -- the
same data, seeds and training settings -- measure both. This module reads the row files of both
(``<DIR>/<experiment>/rows/``, as the runner writes them; where a run kept only its results
JSON, ``<DIR>/<experiment>.json``, its merged conditions) and reports

- per arm (mix, row) both runs share: success and best validation NLL in each, the second minus
  the first paired by seed (95 % BCa), the per-seed Pearson correlation between the runs, and the
  share of seeds whose success rate is the same in both;
- per claim on success: its difference (``a - b``) in each run and the change of that difference,
  paired by seed over the seeds all four arms share (:func:`experiments.length_effect.
  claim_changes`);
- with ``--verdicts``, per claim: each run's own verdict on all the models its arms have, judged
  as a decisive study would judge it (:func:`experiments.study.interim`: Holm across the claims
  judged in that folder, among the experiments compared), and whether the two verdicts agree.

::

    python -m experiments.rerun FIRST_DIR SECOND_DIR [--experiment NAME ...] [--verdicts] [--out F]

Without ``--experiment`` every experiment with rows in both folders is compared. An arm whose
training settings differ between the folders is an error (that is another comparison:
:mod:`experiments.length_effect` for the training length). Exploratory: no multiple-comparison
correction.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from atmom.cli import report_main
from experiments.claims import format_difference
from experiments.length_effect import (
    METRICS,
    _ci,
    claim_changes,
    emit,
    load_arms,
    metric_change,
)
from experiments.specs import SPECS

LABELS = ("first", "second")


def _correlation(a: list[float], b: list[float]) -> float | None:
    """Pearson's r, or None with fewer than 3 seeds or a constant side."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 3 or a.std() == 0 or b.std() == 0:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def compare_runs(name: str, first: dict, second: dict) -> dict:
    """The comparison of experiment ``name``'s arms in two runs (:func:`load_arms` of each)."""
    if name not in SPECS:
        raise ValueError(f"unknown experiment {name!r}; known: {', '.join(SPECS)}")
    shared = sorted(set(first) & set(second))
    if not shared:
        raise ValueError(f"{name}: the two runs share no arm")
    arms = []
    for key in shared:
        if first[key]["train_config"] != second[key]["train_config"]:
            raise ValueError(f"{name} {key[0]}/{key[1]}: the runs' training settings differ "
                             "(not a rerun of the same rows)")
        row = {"mix": key[0], "row": key[1], "label": second[key]["optimizer_label"]}
        for metric in METRICS:
            record, va, vb = metric_change(first[key], second[key], metric, LABELS)
            record["r"] = _correlation(va, vb)
            if metric == "success":
                record["same"] = float(np.mean(np.equal(va, vb))) if va else None
            row[metric] = record
        arms.append(row)
    return {"experiment": name, "arms": arms,
            "claims": claim_changes(name, first, second, LABELS)}


def study_verdicts(folder: str, names: list[str]) -> list[dict]:
    """The claims of experiments ``names`` judged on the rows in ``folder`` as a decisive
    study (:func:`experiments.study.interim`; claims whose arms are missing come as "not run")."""
    from experiments import study  # JAX: 2.6 s on a 2-core CPU; this module imports without it

    return study.interim([(SPECS[n], SPECS[n].config("decisive", out=folder)) for n in names])


def _verdict_side(r: dict) -> dict:
    if r["verdict"] == "not run":
        return {"verdict": "not run"}
    return {k: r[k] for k in ("verdict", "difference", "ci_95", "n_models", "p_holm")}


def _judged(side: dict | None) -> bool:
    return side is not None and side["verdict"] != "not run"


def compare_verdicts(first: list[dict], second: list[dict]) -> dict[str, list[dict]]:
    """Per experiment, its claims' verdicts in two runs (:func:`study_verdicts` of each), in
    the first run's order; a claim listed by one run only has None on the other side, and
    ``same`` is whether both judged it and gave one verdict."""
    key = lambda r: (r["experiment"], r["text"])  # noqa: E731
    in_second = {key(r): r for r in second}
    out: dict[str, list[dict]] = {}
    for r in first:
        other = in_second.pop(key(r), None)
        a = _verdict_side(r)
        b = None if other is None else _verdict_side(other)
        out.setdefault(r["experiment"], []).append(
            {"text": r["text"], "metric": r.get("metric"), "first": a, "second": b,
             "same": _judged(a) and _judged(b) and a["verdict"] == b["verdict"]})
    for r in in_second.values():
        out.setdefault(r["experiment"], []).append(
            {"text": r["text"], "metric": r.get("metric"), "first": None,
             "second": _verdict_side(r), "same": False})
    return out


def _verdict_cell(side: dict | None, metric: str | None) -> str:
    if side is None:
        return "–"
    if side["verdict"] == "not run":
        return "not run"
    return (f"{format_difference(metric, side['difference'], side['ci_95'])}, "
            f"n={side['n_models']}: **{side['verdict']}**")


def _num(v: float | None, fmt: str) -> str:
    return "n/a" if v is None else format(v, fmt)


def _pct(v: float | None) -> float | None:
    return None if v is None else 100 * v


def format_markdown(payloads: list[dict]) -> str:
    out = ["Two runs of the same rows, paired by seed (95 % BCa; r: per-seed Pearson correlation "
           "between the runs; same: share of seeds with equal success)", "",
           "| experiment | mix | row | models | success % first | second | change (points) | "
           "r | same | best val NLL first | second | change | r |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in payloads:
        for a in p["arms"]:
            su, nl = a["success"], a["val_nll"]
            out.append(
                f"| {p['experiment']} | {a['mix']} | {a['label']} | {su['n']} | "
                f"{_num(_pct(su['first']), '.1f')} | {_num(_pct(su['second']), '.1f')} | "
                f"{_ci(su['change'], 100)} | {_num(su['r'], '.2f')} | "
                f"{_num(su['same'], '.2f')} | {_num(nl['first'], '.2f')} | "
                f"{_num(nl['second'], '.2f')} | {_ci(nl['change'], 1)} | {_num(nl['r'], '.2f')} |")
    claims = [(p["experiment"], c) for p in payloads for c in p["claims"]]
    if claims:
        out += ["", "| experiment | claim | models | difference, first run | second run | change |",
                "|---|---|---|---|---|---|"]
        for name, c in claims:
            out.append(f"| {name} | {c['text']} | {c['n']} | {_ci(c['first'], 100)} | "
                       f"{_ci(c['second'], 100)} | {_ci(c['change'], 100)} |")
    verdicts = [(p["experiment"], v) for p in payloads for v in p.get("verdicts", ())]
    if verdicts:
        both = [v for _, v in verdicts if _judged(v["first"]) and _judged(v["second"])]
        out += ["", "Each run's own verdicts (all the models of its arms; Holm across the claims "
                f"judged in each run): the same in {sum(v['same'] for v in both)} of "
                f"{len(both)} claims judged in both", "",
                "| experiment | claim | first run | second run | same |", "|---|---|---|---|---|"]
        for name, v in verdicts:
            cells = [_verdict_cell(s, v["metric"]) for s in (v["first"], v["second"])]
            out.append(f"| {name} | {v['text']} | {cells[0]} | {cells[1]} | "
                       f"{'yes' if v['same'] else 'no'} |")
    return "\n".join(out)


def _experiments_in(folder: str) -> set[str]:
    return {n for n in SPECS if os.path.isdir(os.path.join(folder, n, "rows"))
            or os.path.isfile(os.path.join(folder, f"{n}.json"))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.rerun",
                                description=__doc__.splitlines()[0])
    p.add_argument("first", help="result folder of one run")
    p.add_argument("second", help="result folder of the other run")
    p.add_argument("--experiment", nargs="+", choices=sorted(SPECS), default=None,
                   help="compare these (default: every experiment with rows in both folders)")
    p.add_argument("--verdicts", action="store_true",
                   help="also judge each run's claims as a decisive study and compare verdicts")
    p.add_argument("--out", help="also write the comparison as JSON to this file")
    return report_main(p, argv, lambda args: _main(p, args), writes=lambda args: args.out)


def _main(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    for folder in (args.first, args.second):
        if not os.path.isdir(folder):
            p.error(f"{folder} is not a folder")
    names = args.experiment
    if names is None:
        names = sorted(_experiments_in(args.first) & _experiments_in(args.second))
        if not names:
            p.error(f"no experiment has rows in both {args.first} and {args.second}")
    try:
        payloads = [compare_runs(n, load_arms(args.first, n), load_arms(args.second, n))
                    for n in names]
    except ValueError as e:
        p.error(str(e))
    if args.verdicts:
        by_name = compare_verdicts(study_verdicts(args.first, names),
                                   study_verdicts(args.second, names))
        for payload in payloads:
            payload["verdicts"] = by_name.get(payload["experiment"], [])
    return emit(p, args.out, payloads, format_markdown(payloads))


if __name__ == "__main__":
    sys.exit(main())
