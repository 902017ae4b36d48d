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

import math
from collections.abc import Sequence

import numpy as np

from experiments import claims as claimlib
from experiments import runner
from experiments.claims import Claim
from experiments.config import ExperimentConfig

# The budget cap's default: models per arm.
MAX_MODELS = 256


def _arm_count(ctx: runner.Context, arm: tuple[int, str]) -> int:
    chunks = ctx.done.get(arm, {})
    return max((last for _, last in chunks), default=0)


def _extend(ctx: runner.Context, arms: Sequence[tuple[int, str]], n: int, desc: str) -> None:
    """Train every arm up to seed ``n`` (the missing seeds as one further chunk)."""
    units = []
    for i, key in arms:
        have = _arm_count(ctx, (i, key))
        if have < n:
            row = next(r for r in ctx.cfg.rows if r.key == key)
            units.append((i, row, (have + 1, n)))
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
    from atmom.bc import stats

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
