"""Does training longer change success? One experiment's rows at two training lengths, paired.

The training-length check (:mod:`experiments.training_length`) found that the expert-validation
NLL keeps falling to 60 000 steps, so the best checkpoint is near the last at any length. Whether
that changes *success*, and the paper's comparisons, needs the same experiment trained at two
lengths: same data, seeds and evaluation seeds, only ``--steps`` differing. This module reads the
row files of both runs (``<DIR>/<experiment>/rows/``, as the runner writes them) and reports

- per arm (mix, row): success and best validation NLL at the longer length minus the shorter,
  paired by training seed;
- per claim of the experiment on success: its difference (``a - b``) at each length, and the
  change of that difference, paired by seed over the seeds all four arms share.

::

    python -m experiments.length_effect --experiment qbchain_mix SHORT_DIR LONG_DIR [--out F]

Exploratory: no multiple-comparison correction; each interval is a 95 % paired BCa bootstrap.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np

from atmom.cli import report_main
from experiments.specs import SPECS

METRICS = ("success", "val_nll")


def _arms_from_results(path: str, name: str) -> dict[tuple[str, str], dict]:
    """The arms of an experiment's results JSON (its ``conditions``, chunks already merged)."""
    try:
        with open(path) as f:
            conditions = json.load(f)["conditions"]
        arms = {(c["mix"], c["optimizer"]): c for c in conditions}
        for c in arms.values():
            missing = [k for k in ("seeds", "success_per_run", "train_config") if k not in c]
            if missing or "best" not in c["val_nll"]:
                raise KeyError(", ".join(missing) or "val_nll.best")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not {name}'s results with per-seed conditions ({e})") from None
    return arms


def load_arms(folder: str, name: str) -> dict[tuple[str, str], dict]:
    """Every arm of experiment ``name`` stored under ``folder``: ``(mix label, row key)`` to its
    entry, seed-range chunks merged in seed order. From the row files
    (``<folder>/<name>/rows/``), or where there are none from the results JSON
    (``<folder>/<name>.json``, whose conditions hold the same merged entries)."""
    # JAX: 2.6 s on a 2-core CPU; this module imports without it
    from experiments import results, runner

    files = sorted(glob.glob(os.path.join(folder, name, "rows", "*.json")))
    if not files:
        path = os.path.join(folder, f"{name}.json")
        if os.path.isfile(path):
            return _arms_from_results(path, name)
        raise ValueError(f"no row files of {name} under {os.path.join(folder, name, 'rows')} "
                         f"and no {path}")
    chunks: dict[tuple[str, str], list[dict]] = {}
    for path in files:
        try:
            with open(path) as f:
                stored = json.load(f)
            entry = stored["entry"]
            version = stored["row_schema_version"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{path}: not a row file ({e})") from None
        if version != results.ROW_SCHEMA_VERSION:
            raise ValueError(f"{path}: row schema {version}, this code reads "
                             f"{results.ROW_SCHEMA_VERSION}")
        chunks.setdefault((entry["mix"], entry["optimizer"]), []).append(entry)
    return {k: runner.merge_chunks(sorted(v, key=lambda e: e["seeds"][0]))
            for k, v in chunks.items()}


def per_seed(entry: dict, metric: str) -> dict[int, float]:
    """Seed -> the model's value: its success rate over its runs, or its best validation NLL."""
    if metric == "success":
        values = np.asarray(entry["success_per_run"], float).mean(axis=1)
    elif metric == "val_nll":
        values = np.asarray(entry["val_nll"]["best"], float)
    else:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    return dict(zip(entry["seeds"], values.tolist(), strict=True))


def steps_of(arms: dict[tuple[str, str], dict]) -> int:
    steps = {e["train_config"]["num_steps"] for e in arms.values()}
    if len(steps) != 1:
        raise ValueError(f"the arms were trained for different lengths: {sorted(steps)}")
    return steps.pop()


def _compare(a: dict[int, float], b: dict[int, float]):
    # JAX and scipy.stats: 3.5 s on a 2-core CPU; this module imports without them
    from atmom.bc.stats import paired_comparison

    seeds = sorted(set(a) & set(b))
    if len(seeds) < 2:
        return None, seeds
    return paired_comparison([a[s] for s in seeds], [b[s] for s in seeds]), seeds


def metric_change(first: dict, second: dict, metric: str,
                  labels: tuple[str, str] = ("short", "long")) -> tuple[dict, list, list]:
    """One arm's ``metric`` in two runs (its entries ``first`` and ``second``), paired by seed:
    ``({labels[0]: mean, labels[1]: mean, "change": second - first, "n": seeds}, first's
    values, second's values)``, the values in the order of the shared seeds."""
    a, b = per_seed(first, metric), per_seed(second, metric)
    comp, seeds = _compare(b, a)
    va, vb = [a[s] for s in seeds], [b[s] for s in seeds]
    record = {labels[0]: float(np.mean(va)) if seeds else None,
              labels[1]: float(np.mean(vb)) if seeds else None,
              "change": comp.to_dict() if comp else None, "n": len(seeds)}
    return record, va, vb


def length_effect(name: str, short: dict, long: dict) -> dict:
    """The comparison of experiment ``name``'s arms ``short`` and ``long`` (:func:`load_arms`)."""
    if name not in SPECS:
        raise ValueError(f"unknown experiment {name!r}; known: {', '.join(SPECS)}")
    steps = (steps_of(short), steps_of(long))
    if steps[0] >= steps[1]:
        raise ValueError(f"the first folder's rows must be the shorter run, got {steps[0]} and "
                         f"{steps[1]} steps")
    arms = []
    for key in sorted(set(short) & set(long)):
        row = {"mix": key[0], "row": key[1], "label": long[key]["optimizer_label"]}
        for metric in METRICS:
            row[metric] = metric_change(short[key], long[key], metric)[0]
        arms.append(row)
    claims = claim_changes(name, short, long)
    return {"experiment": name, "steps": list(steps), "arms": arms, "claims": claims}


def claim_changes(name: str, first: dict, second: dict,
                  labels: tuple[str, str] = ("short", "long")) -> list[dict]:
    """Every success claim of experiment ``name`` whose arms both runs hold: its difference
    (``a - b``) in each run (under ``labels``) and its ``change``, the second's minus the first's,
    paired by seed over the seeds all four arms share."""
    # The paper preset's mixes are the decisive study's; claims_for resolves and labels them.
    cfg = SPECS[name].config("paper")
    claims = []
    for claim in SPECS[name].claims_for(cfg):
        if claim.metric != "success" or claim.b is None:
            continue
        keys = [(cfg.mixes[i].label, r) for i, r in (claim.a, claim.b)]
        if not all(k in first and k in second for k in keys):
            continue
        diffs = {}
        for label, arms_at in zip(labels, (first, second), strict=True):
            a, b = (per_seed(arms_at[k], "success") for k in keys)
            diffs[label] = {s: a[s] - b[s] for s in set(a) & set(b)}
        seeds = sorted(set(diffs[labels[0]]) & set(diffs[labels[1]]))
        record = {"text": claim.text, "paper_lines": claim.paper_lines, "n": len(seeds)}
        for label in labels:
            comp, _ = _compare({s: diffs[label][s] for s in seeds}, {s: 0.0 for s in seeds})
            record[label] = comp.to_dict() if comp else None
        comp, _ = _compare({s: diffs[labels[1]][s] for s in seeds},
                           {s: diffs[labels[0]][s] for s in seeds})
        record["change"] = comp.to_dict() if comp else None
        claims.append(record)
    return claims


def _ci(c: dict | None, scale: float) -> str:
    if c is None:
        return "n/a"
    lo, hi = (scale * v for v in c["ci"])
    return f"{scale * c['point']:+.1f} [{lo:+.1f}, {hi:+.1f}]"


def format_markdown(payload: dict) -> str:
    s, l = payload["steps"]
    out = [f"{payload['experiment']}: {l} against {s} training steps (paired by seed; 95 % BCa)",
           "", f"| mix | row | models | success % at {s} | at {l} | change (points) | "
           f"best val NLL at {s} | at {l} | change |", "|---|---|---|---|---|---|---|---|---|"]
    for a in payload["arms"]:
        su, nl = a["success"], a["val_nll"]
        out.append(f"| {a['mix']} | {a['label']} | {su['n']} | {100 * su['short']:.1f} | "
                   f"{100 * su['long']:.1f} | {_ci(su['change'], 100)} | {nl['short']:.2f} | "
                   f"{nl['long']:.2f} | {_ci(nl['change'], 1)} |")
    if payload["claims"]:
        out += ["", f"| claim | models | difference at {s} | at {l} | change |",
                "|---|---|---|---|---|"]
        for c in payload["claims"]:
            out.append(f"| {c['text']} | {c['n']} | {_ci(c['short'], 100)} | "
                       f"{_ci(c['long'], 100)} | {_ci(c['change'], 100)} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.length_effect",
                                description=__doc__.splitlines()[0])
    p.add_argument("--experiment", required=True, choices=sorted(SPECS))
    p.add_argument("short", help="result folder of the shorter run")
    p.add_argument("long", help="result folder of the longer run")
    p.add_argument("--out", help="also write the comparison as JSON to this file")
    return report_main(p, argv, lambda args: _main(p, args), writes=lambda args: args.out)


def _main(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    try:
        payload = length_effect(args.experiment, load_arms(args.short, args.experiment),
                                load_arms(args.long, args.experiment))
    except ValueError as e:
        p.error(str(e))
    return emit(p, args.out, payload, format_markdown(payload))


def emit(parser: argparse.ArgumentParser, out: str | None, payload, markdown: str) -> int:
    """A comparison CLI's ending: the payload as JSON to ``out`` (atomically; an unwritable path
    is the parser's one-line error), the markdown to stdout."""
    if out:
        # JAX: 2.6 s on a 2-core CPU; this module imports without it
        from atmom._io import atomic_write_text

        try:
            atomic_write_text(out, json.dumps(payload, indent=1))
        except OSError as e:
            parser.error(f"cannot write --out {out}: {e}")
    print(markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
