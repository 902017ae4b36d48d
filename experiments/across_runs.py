"""What do several runs of one experiment say together? Each claim in every run, and pooled.

A study judges each claim on one run's models, and its intervals treat those models as
independent draws. Replicates of the clean-data experiment showed a claim's estimate moving
between runs by more than one run's interval allows (``docs/results/rerun/``). Given several runs
of one experiment -- the same settings, seeds and sizing rule; other data, machine or rounding --
this module gives, for each of the experiment's claims:

- each run's own estimate on all the models of its arms (:func:`experiments.claims.compare`, no
  verdict), the paired t-test's standard error ``sd(d) / sqrt(M)`` and the models ``M``;
- the runs pooled (:func:`atmom.bc.stats.pool_runs`): the mean over runs with its t interval
  (each run one draw), the DerSimonian-Laird random-effects estimate, the between-run SD ``tau``,
  ``I^2``, and Cochran's Q test of whether the runs differ more than their own errors allow.

A run whose arms lack a claim's rows is left out of that claim. Each folder is read as the
runner writes it (row files, or the results JSON where a run kept no rows:
:func:`experiments.length_effect.load_arms`) and judged with the decisive preset's claims.
Exploratory: the runs share seeds (a model's success is nearly uncorrelated between runs,
``docs/results/rerun/``), and there is no multiple-comparison correction.

::

    python -m experiments.across_runs DIR DIR [DIR ...] --experiment NAME [--out F]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence

from atmom.cli import report_main
from experiments import claims as claimlib
from experiments.claims import format_difference
from experiments.config import condition_key
from experiments.length_effect import emit, load_arms
from experiments.specs import SPECS


def run_claims(folder: str, name: str) -> list[dict]:
    """The claims of experiment ``name`` compared on the arms stored in ``folder`` (those whose
    arms are all there), each with its standard error ``se`` and its arms' training settings."""
    if name not in SPECS:
        raise ValueError(f"unknown experiment {name!r}; known: {', '.join(SPECS)}")
    spec = SPECS[name]
    cfg = spec.config("decisive", out=folder)
    conds = {condition_key(mix, row): e for (mix, row), e in load_arms(folder, name).items()}
    out = []
    for claim in spec.claims_for(cfg):
        keys = claimlib.arm_keys(claim, cfg.mixes)  # claims_for resolved the mix indices
        if not all(k in conds for k in keys):
            continue
        if claim.metric == "median_k" and not all("dof" in conds[k] for k in keys):
            continue  # a run kept without its dof traces
        c = claimlib.compare(claim, cfg.mixes, conds)
        sd = c["per_seed_difference_sd"]
        c["se"] = None if sd is None else sd / math.sqrt(c["n_models"])
        c["train_configs"] = [conds[k]["train_config"] for k in keys]
        out.append(c)
    return out


def across_runs(name: str, runs: Sequence[tuple[str, list[dict]]]) -> dict:
    """Experiment ``name``'s claims over ``runs`` (``(label, run_claims(...))`` each), pooled
    where at least two runs have the claim with a positive standard error."""
    # JAX and scipy.stats: 3.5 s on a 2-core CPU; this module imports without them
    from atmom.bc import stats

    if len(runs) < 2:
        raise ValueError(f"pooling needs at least 2 runs, got {len(runs)}")
    texts: list[str] = []
    by_run = []
    for label, claims in runs:
        by_run.append((label, {c["text"]: c for c in claims}))
        texts += [c["text"] for c in claims if c["text"] not in texts]
    out = []
    for text in texts:
        present = [(label, got[text]) for label, got in by_run if text in got]
        reference = present[0]
        for label, c in present[1:]:
            if c["train_configs"] != reference[1]["train_configs"]:
                raise ValueError(f"{name}: claim {text!r}: {label}'s arms were trained with other "
                                 f"settings than {reference[0]}'s (not a replicate)")
        per_run = [None if text not in got else
                   {"run": label, "difference": got[text]["difference"],
                    "ci_95": got[text]["ci_95"], "se": got[text]["se"],
                    "n_models": got[text]["n_models"]} for label, got in by_run]
        usable = [r for r in per_run if r is not None and r["se"]]
        pool = None
        if len(usable) >= 2:
            pool = stats.pool_runs([r["difference"] for r in usable],
                                   [r["se"] for r in usable])._asdict()
        out.append({"text": text, "metric": reference[1]["metric"],
                    "central": reference[1]["central"], "paper_lines": reference[1]["paper_lines"],
                    "per_run": per_run, "pool": pool})
    return {"experiment": name, "runs": [label for label, _ in runs], "claims": out}


def _scale(metric: str) -> float:
    return 100.0 if metric.startswith("success") else 1.0  # success in points


def format_markdown(payload: dict) -> str:
    runs = payload["runs"]
    out = [f"{payload['experiment']}: each run's estimate on its own models (A − B, 95 % CI, "
           "models; success in points)", "",
           "| claim | " + " | ".join(f"run {i + 1}" for i in range(len(runs))) + " |",
           "|---|" + "---|" * len(runs)]
    for c in payload["claims"]:
        cells = ["–" if r is None else
                 f"{format_difference(c['metric'], r['difference'], r['ci_95'])}, {r['n_models']}"
                 for r in c["per_run"]]
        out.append(f"| {c['text']} | " + " | ".join(cells) + " |")
    out += ["", "Runs: " + "; ".join(f"{i + 1} = `{r}`" for i, r in enumerate(runs)), "",
            "Pooled (exploratory): the mean over runs with its t interval, the random-effects "
            "(DerSimonian-Laird) estimate, the between-run SD tau, I² and Cochran's Q test "
            "of the runs' spread", "",
            "| claim | runs | mean over runs (t 95 %) | SD over runs | random effects (95 %) | "
            "tau | I² | p (Q) |", "|---|---|---|---|---|---|---|---|"]
    for c in payload["claims"]:
        p = c["pool"]
        if p is None:
            out.append(f"| {c['text']} | {sum(r is not None for r in c['per_run'])} | "
                       "– | – | – | – | – | – |")
            continue
        m, k = c["metric"], _scale(c["metric"])
        out.append(f"| {c['text']} | {p['runs']} | "
                   f"{format_difference(m, p['mean'], (p['t_low'], p['t_high']))} | "
                   f"{k * p['sd']:.3g} | "
                   f"{format_difference(m, p['pooled'], (p['pooled_low'], p['pooled_high']))} | "
                   f"{k * p['tau']:.3g} | {100 * p['i2']:.0f} % | {p['p_heterogeneity']:.2g} |")
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.across_runs",
                                description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="+", help="result folders, one per run (at least 2)")
    p.add_argument("--experiment", required=True, choices=sorted(SPECS),
                   help="the experiment the runs share")
    p.add_argument("--out", help="also write the comparison as JSON to this file")
    return report_main(p, argv, lambda args: _main(p, args), writes=lambda args: args.out)


def _main(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if len(args.folders) < 2:
        p.error(f"give at least 2 result folders, got {len(args.folders)}")
    for folder in args.folders:
        if not os.path.isdir(folder):
            p.error(f"{folder} is not a folder")
    try:
        payload = across_runs(args.experiment,
                              [(f, run_claims(f, args.experiment)) for f in args.folders])
    except ValueError as e:
        p.error(str(e))
    return emit(p, args.out, payload, format_markdown(payload))


if __name__ == "__main__":
    sys.exit(main())
