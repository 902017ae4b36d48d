"""Run all six experiments and write ``<out>/summary.md``: every success rate with its 95 % CIs
next to the paper's claims, each judged reproduced / inconclusive / contradicted.

``python -m experiments.reproduce --preset quick`` (minutes on a CPU) or ``--preset paper``.
``--only NAME ...`` runs a subset; ``--summary-only`` rebuilds summary.md from the JSON files
already in ``--out``. ``--optimizers NAME ...`` and ``--methods bc bcnd`` add rows to every
experiment (the claims stay the paper's); ``--devices N`` splits seeds and models over N
devices. One process runs everything, so datasets, environments and compiled evaluators are shared
between the experiments.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import os
import sys
import time
from collections.abc import Sequence

from experiments import NAMES, common


def _module(name: str):
    return importlib.import_module(f"experiments.{name}")


def _pct(x: float) -> str:
    return f"{100 * x:.0f}"


def _ci(pair) -> str:
    return f"[{_pct(pair[0])}, {_pct(pair[1])}]"


def summary_markdown(results: dict[str, dict], wall_s: float | None = None) -> str:
    """The summary table of a set of result payloads (keyed by experiment name)."""
    lines = ["# Reproduction summary", ""]
    any_result = next(iter(results.values()), None)
    if any_result is not None:
        env = any_result["environment"]
        evaluation = any_result["evaluation"]
        # Files written before the claims' method was recorded used the independent percentile
        # bootstrap (docs/results_schema.md).
        claim_ci = evaluation.get("ci_claims", "percentile bootstrap, groups resampled apart")
        lines += [
            f"Preset `{any_result['config']['preset']}`; JAX {env['versions']['jax']} on "
            f"{', '.join(env['devices'])} ({env['cpu_count']} CPUs)."
            + (f" Wall time of this run: {wall_s / 60:.1f} min." if wall_s is not None else ""),
            "",
            "Success = the task's success flag at the end of the evaluation budget, deterministic "
            f"policy (mean action). Rates in %; `boot` = {evaluation['ci_in_figure']} "
            "(shown in the figures), `Wilson` = 95 % Wilson score interval over all runs pooled. "
            "A claim `A > B` is *reproduced* when the 95 % bootstrap interval of the difference of "
            f"mean per-model rates ({claim_ci}) lies above 0, *contradicted* when below 0, else "
            "*inconclusive*.",
            "",
        ]
    lines += ["## Success rates", "",
              "| experiment | training set | optimizer | models x runs | success | boot 95 % | "
              "Wilson 95 % | ever succeeded |",
              "|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        cfg = r["config"]
        for c in r["conditions"]:
            s = c["success"]
            lines.append(
                f"| {name} | {c['mix']} (α={c['alpha']:.2f}) | {c['optimizer_label']} | "
                f"{cfg['seeds']} x {cfg['runs']} | {_pct(s['rate'])} | {_ci(s['bootstrap_95'])} | "
                f"{_ci(s['wilson_95'])} | {_pct(c['ever_success_rate'])} |")
    extra = sorted({c["optimizer_label"] for r in results.values() for c in r["conditions"]
                    if c.get("extra_row")})
    if extra:
        lines += ["", f"Rows beyond the experiments' own optimizers ({', '.join(extra)}) are "
                  "trained on the same data with the same steps, seeds and evaluation; no claim "
                  "below refers to them."]
    lines += ["", "## The paper's claims", "",
              "| experiment | claim | A | B | A − B (95 % CI) | verdict |",
              "|---|---|---|---|---|---|"]
    for name, r in results.items():
        for j in r["claims"]:
            lo, hi = j["difference_bootstrap_95"]
            lines.append(
                f"| {name} | {j['text']} | {_pct(j['rate_better'])} | {_pct(j['rate_worse'])} | "
                f"{100 * j['difference']:+.0f} ({100 * lo:+.0f}, {100 * hi:+.0f}) | "
                f"**{j['verdict']}** |")
    dof_lines = []
    for name, r in results.items():
        for c in r["conditions"]:
            if "dof" not in c:
                continue
            dof_lines += [f"### {name}: {c['optimizer_label']} on {c['mix']}", "",
                          "| leaf | median k, first record | median k, last record |",
                          "|---|---|---|"]
            for leaf, v in c["dof"]["leaves"].items():
                m = v["median_over_seeds"]
                dof_lines.append(f"| `{leaf}` | {m[0]:.3g} | {m[-1]:.3g} |")
            dof_lines.append("")
    if dof_lines:
        lines += ["", "## At-Adam's degrees of freedom", "", *dof_lines]
    timing = ["", "## Timings", "", "| experiment | total (s) |", "|---|---|"]
    for name, r in results.items():
        timing.append(f"| {name} | {r['timings']['total_s']:.0f} |")
    return "\n".join(lines + timing) + "\n"


def load_results(out: str, names: Sequence[str] = NAMES) -> dict[str, dict]:
    results = {}
    for name in names:
        path = os.path.join(out, f"{name}.json")
        if os.path.exists(path):
            with open(path) as f:
                results[name] = json.load(f)
    return results


def main(argv: Sequence[str] | None = None) -> int:
    from atmom.cli import guarded

    return guarded("experiments.reproduce", lambda: _main(argv))


# Flags that only matter when experiments run, so an error with --summary-only.
_RUN_FLAGS = ("seeds", "runs", "steps", "params", "optimizers", "methods", "bcnd_rounds",
              "devices")


def _main(argv: Sequence[str] | None) -> int:
    from atmom.cli import check_writable_folder

    p = argparse.ArgumentParser(prog="python -m experiments.reproduce", description=__doc__)
    p.add_argument("--preset", default="quick", help="quick or paper")
    p.add_argument("--out", default="results", help="result folder (default: results/)")
    p.add_argument("--seeds", type=int, default=None, help="models per condition, all experiments")
    p.add_argument("--runs", type=int, default=None, help="evaluation runs per model")
    p.add_argument("--steps", type=int, default=None, help="training steps")
    p.add_argument("--params", choices=("best", "final"), default=None,
                   help="evaluate the best-validation-NLL parameters (default) or the final ones")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME", help="run only these")
    p.add_argument("--summary-only", action="store_true", help="only rebuild summary.md")
    common.add_row_flags(p)
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    args = p.parse_args(argv)
    if args.preset not in common.PRESETS:
        p.error(f"unknown preset {args.preset!r}; choose from {', '.join(common.PRESETS)}")
    for flag in ("seeds", "runs", "steps"):
        v = getattr(args, flag)
        if v is not None and v <= 0:
            p.error(f"--{flag} must be positive, got {v}")
    common.check_row_flags(p, args)
    names = tuple(args.only) if args.only else NAMES
    unknown = [n for n in names if n not in NAMES]
    if unknown:
        p.error(f"unknown experiment(s) {', '.join(unknown)}; known: {', '.join(NAMES)}")
    if args.summary_only:
        given = [f"--{f.replace('_', '-')}" for f in _RUN_FLAGS if getattr(args, f) is not None]
        if given:
            p.error(f"{', '.join(given)} only apply when experiments run, not with --summary-only")
        # Summarising reads results already there: never create the folder for it.
        if not os.path.isdir(args.out):
            p.error(f"--out {args.out} does not exist (--summary-only summarises results there)")
        try:
            check_writable_folder(args.out, "output folder")
        except ValueError as err:
            p.error(str(err))
    overrides = {k: getattr(args, k) for k in ("seeds", "runs", "steps", "params")
                 if getattr(args, k) is not None}
    if not args.summary_only:
        from atmom._extras import MissingExtraError, require

        try:  # before minutes of work, not after them
            require("experiments", "experiments.reproduce")
        except MissingExtraError as err:
            p.error(str(err))
    t0 = time.perf_counter()
    if not args.summary_only:
        configs = []
        for name in names:
            mod = _module(name)
            try:
                base = mod.config(args.preset)
                configs.append((mod, dataclasses.replace(
                    base, out=args.out, **overrides, **common.row_overrides(args, base))))
            except ValueError as err:
                p.error(f"{name}: {err}")
        problem = common.unused_row_flags(args, [cfg for _, cfg in configs])
        if problem:
            p.error(problem)
        try:
            common.check_out_dir(args.out)
        except ValueError as err:
            p.error(str(err))
        common.enable_compilation_cache(os.path.join(args.out, ".cache", "jax"))
        cache = common.Cache()
        for mod, cfg in configs:
            common.run(cfg, mod.claims(cfg), title=mod.TITLE, progress=not args.quiet,
                       cache=cache)
    wall = None if args.summary_only else time.perf_counter() - t0
    results = load_results(args.out, names)
    if not results:
        p.error(f"no results in {args.out!r} to summarise")
    path = os.path.join(args.out, "summary.md")
    common.atomic_write_bytes(path, summary_markdown(results, wall).encode())
    common.log(not args.quiet, f"wrote {path}" + (f" ({wall / 60:.1f} min)" if wall else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
