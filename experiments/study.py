"""The decisive preset: models per arm sized from a pilot, so that every claim gets an answer.

For the claims of all experiments of a study together, central claims first:

1. a pilot of ``pilot`` models (seeds ``1..pilot``) trains both arms of the claim (rows already
   stored are reused);
2. the SD of the claim's per-seed difference ``a_i - b_i`` gives the models per arm for a 95 %
   interval of half-width ``half_width`` (:func:`atmom.bc.stats.models_needed`), at least the
   pilot and at most ``max_models`` (the budget cap);
3. both arms train the missing seeds (``pilot + 1 ..``, the pilot's models are kept), and the
   claim's comparison is complete before the next claim starts.

Secondary claims (other metrics, controls) are not sized: they use the models their arms have.
Rows no claim compares (figure context, extra rows) get the pilot. Every unit of work is a row
file (``experiments.runner.run_units``), so an interrupted study resumes where it stopped and
a rerun decides the same sizes from the same pilot files.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Sequence

import numpy as np

from atmom._io import atomic_write_text
from atmom.cli import report_main
from experiments import ALL_NAMES, results, runner
from experiments import claims as claimlib
from experiments.claims import Claim
from experiments.config import ExperimentConfig
from experiments.specs import SPECS

# The budget cap's default: models per arm.
MAX_MODELS = 256


def _arm_count(ctx: runner.Context, arm: tuple[int, str]) -> int:
    chunks = ctx.done.get(arm, {})
    return max((last for _, last in chunks), default=0)


def _chain_stored(ctx: runner.Context, i: int, row, n: int) -> tuple[int, int]:
    """Load the arm's stored chunks that continue its seeds without a gap, up to seed ``n``;
    ``(the last seed it has, chunks loaded)``. A study resumed with another pilot size (an
    earlier run's chunks 1-12, now a pilot of 24) then trains seeds 13-24 only, not 1-24 again."""
    have, loaded = _arm_count(ctx, (i, row.key)), 0
    if ctx.force:
        return have, loaded
    for first, last in results.stored_seed_ranges(ctx.cfg.out, ctx.cfg.name,
                                                  ctx.cfg.mixes[i].label, row.key):
        if first == have + 1 and last <= n and ctx.load_stored(i, row, (first, last)):
            have, loaded = last, loaded + 1
    return have, loaded


def _extend(ctx: runner.Context, arms: Sequence[tuple[int, str]], n: int, desc: str) -> None:
    """Train every arm up to seed ``n`` (the missing seeds as one further chunk), after the
    stored chunks that continue it."""
    units, loaded = [], 0
    for i, key in arms:
        row = next(r for r in ctx.cfg.rows if r.key == key)
        have, k = _chain_stored(ctx, i, row, n)
        loaded += k
        if have < n:
            units.append((i, row, (have + 1, n)))
    runner.log_skipped(ctx, desc, loaded, loaded + len(units))
    if units:
        runner.run_units(ctx, units, desc=desc)


def _pilot_sd(ctx: runner.Context, claim: Claim, pilot: int) -> float:
    """The SD of the claim's per-seed difference over the pilot's seeds."""
    conds = runner.conditions(ctx)
    a, b, _, _ = claimlib.paired_values(claim, ctx.cfg.mixes, conds)
    d = (a - b)[:pilot]
    d = d[np.isfinite(d)]
    return float(np.std(d, ddof=1)) if d.size > 1 else math.nan


def size_claim(sd: float, *, pilot: int, max_models: int, half_width: float) -> tuple[int, int]:
    """``(models needed, models used)`` per arm for a claim whose pilot difference has SD ``sd``:
    the needed count for the half-width, used as at least the pilot and at most the cap."""
    from atmom.bc import stats  # scipy.stats: 1.25 s beyond JAX on a 2-core CPU, not at import

    needed = pilot if not math.isfinite(sd) else int(stats.models_needed(
        sd, half_width=half_width, minimum=10))
    return needed, min(max(needed, pilot), max_models)


def run_study(items: Sequence[tuple[object, ExperimentConfig]], *, progress: bool = True,
              force: bool = False, max_models: int | None = None, pilot: int | None = None,
              half_width: float = claimlib.HALF_WIDTH,
              cache: runner.Cache | None = None) -> dict[str, dict]:
    """Run the decisive preset over ``(spec, config)`` items; returns the payloads by name."""
    cache = runner.Cache() if cache is None else cache
    max_models = MAX_MODELS if max_models is None else max_models
    timers = {}
    contexts, claims = {}, []
    for spec, cfg in items:
        p = cfg.seeds if pilot is None else pilot
        if max_models < p:
            raise ValueError(f"--max-models {max_models} is below the pilot's {p} models")
        timers[cfg.name] = runner.timer()
        contexts[cfg.name] = (spec, runner.prepare(cfg, cache, progress=progress, force=force), p)
        claims += [(cfg.name, c) for c in spec.claims_for(cfg)]
    # Central primary claims first, then the other primary ones, then the secondary ones.
    order = sorted(claims, key=lambda nc: (nc[1].family != "primary", not nc[1].central))
    sizing = {name: [] for name in contexts}
    for k, (name, claim) in enumerate(order, 1):
        _, ctx, p = contexts[name]
        desc = f"{name} claim {k}/{len(order)}"
        arms = claim.arms()
        _extend(ctx, arms, p, desc)
        record = {"text": claim.text, "family": claim.family, "central": claim.central,
                  "pilot_models": p}
        if claim.family == "primary":
            sd = _pilot_sd(ctx, claim, p)
            needed, used = size_claim(sd, pilot=p, max_models=max_models, half_width=half_width)
            _extend(ctx, arms, used, desc)
            record.update(pilot_sd=sd if math.isfinite(sd) else None, models_needed=needed,
                          models_per_arm=used, capped=needed > used)
            runner.log(progress, f"[{name}] {claim.text}: pilot SD {sd:.3g} -> {needed} models "
                                 f"per arm needed, {used} trained"
                                 + (" (capped by --max-models)" if needed > used else ""))
        sizing[name].append(record)
    payloads = {}
    for name, (spec, ctx, p) in contexts.items():
        # Rows no claim compares: the pilot, for the figure.
        _extend(ctx, [(i, r.key) for i in range(len(ctx.cfg.mixes)) for r in ctx.cfg.rows], p,
                f"{name} figure rows")
        extra = {"decisive": {"pilot_models": p, "max_models": max_models,
                              "half_width_target": half_width, "claims": sizing[name]}}
        payloads[name] = runner.assemble(ctx, spec.claims_for(ctx.cfg), spec.title,
                                         timers[name](), extra=extra)
    return payloads


# ------------------------------------------------------------------------------ interim report


def load_rows(ctx: runner.Context) -> int:
    """Load into ``ctx.done`` every row file of ``ctx``'s experiment that was computed under its
    current identity (nothing is trained); returns how many were loaded."""
    n = 0
    for i, mix in enumerate(ctx.cfg.mixes):
        for row in ctx.cfg.rows:
            stored = results.stored_seed_ranges(ctx.cfg.out, ctx.cfg.name, mix.label, row.key)
            n += sum(ctx.load_stored(i, row, seeds) for seeds in stored)
    return n


def interim(items: Sequence[tuple[object, ExperimentConfig]],
            cache: runner.Cache | None = None) -> list[dict]:
    """The claims of a study whose arms have rows on disk, judged on the seeds both arms share,
    Holm across the judged claims only; claims whose arms are missing are listed as not run.
    For a study stopped (or still running) part way: what it can say so far."""
    cache = runner.Cache() if cache is None else cache
    judged, pending = [], []
    for spec, cfg in items:
        ctx = runner.Context(cfg, cache, progress=False, force=False)
        load_rows(ctx)
        conds = runner.conditions(ctx)
        for claim in spec.claims_for(cfg):
            keys = claimlib.arm_keys(claim, cfg.mixes)
            if all(k in conds for k in keys):
                judged.append(dict(claimlib.compare(claim, cfg.mixes, conds),
                                   experiment=cfg.name))
            else:
                pending.append({"experiment": cfg.name, "text": claim.text,
                                "family": claim.family, "missing": [k for k in keys
                                                                    if k not in conds]})
    verdicts = claimlib.verdicts(judged, scope="interim") if judged else []
    return [*verdicts, *({**p, "verdict": "not run"} for p in pending)]


def interim_markdown(rows: Sequence[dict]) -> str:
    lines = ["| experiment | claim | family | A − B (95 % CI) | half-width | models | verdict |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["verdict"] == "not run":
            lines.append(f"| {r['experiment']} | {r['text']} | {r['family']} | – | – | – | "
                         f"not run (missing {', '.join(r['missing'])}) |")
            continue
        scale = 100 if r["metric"].startswith("success") else 1  # success in points
        lines.append(f"| {r['experiment']} | {r['text']} | {r['family']} | "
                     f"{claimlib.format_difference(r['metric'], r['difference'], r['ci_95'])} | "
                     f"{scale * r['half_width']:.3g} | {r['n_models']} | **{r['verdict']}** |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m experiments.study --out DIR [--only NAME ...]``: the interim report of a
    decisive study in ``DIR`` (written to ``DIR/interim.md`` and ``DIR/interim.json``)."""
    p = argparse.ArgumentParser(prog="python -m experiments.study",
                                description="Judge what a decisive study has computed so far.")
    p.add_argument("--out", required=True, help="the study's result folder")
    p.add_argument("--only", nargs="+", choices=ALL_NAMES, default=list(ALL_NAMES))

    def folder(args) -> str:  # checked before its lock is taken in it
        if not os.path.isdir(args.out):
            p.error(f"--out {args.out} does not exist")
        return args.out

    return report_main(p, argv, _main, writes=folder)


def _main(args) -> int:
    items = [(SPECS[n], SPECS[n].config("decisive", out=args.out)) for n in args.only]
    rows = interim(items)
    atomic_write_text(os.path.join(args.out, "interim.json"),
                      json.dumps(rows, indent=1, default=float))
    text = interim_markdown(rows)
    atomic_write_text(os.path.join(args.out, "interim.md"), text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
