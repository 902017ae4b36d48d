"""Run the paper's experiments and write ``<out>/summary.md``: every success rate with its 95 %
CIs next to the paper's claims, each judged with Holm's correction across the whole study.

``python -m experiments.reproduce --preset quick`` (minutes on a CPU), ``--preset paper``,
``--preset decisive`` (models per arm sized by a pilot so that each claim's 95 % interval is about
±5 points; hours on a CPU, resumable), or ``--preset v2`` (the v2 study's experiments,
``experiments.specs.V2_SPECS``: every claim across dataset replicates with fresh starts, sizes
fixed in advance; ``--dry-run`` prints what it would compile and compute). ``--only NAME ...``
runs a subset (the learning-rate experiments ``qbchain_lr``, ``dclaw_lr`` run by default only
in the decisive preset, the exploratory dose-response experiments ``qbchain_dose``,
``dclaw_dose`` only when named);
``--summary-only`` rebuilds summary.md from the JSON files already in ``--out``. Every other flag
is an experiment CLI's and applies to every experiment. One process runs everything, so
datasets, environments and compiled evaluators are shared between the experiments; rows already
complete under ``--out`` with the same settings are reused (``--force`` recomputes them).
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Sequence

from atmom._io import atomic_write_text
from atmom.cli import check_writable_folder, guarded, lock_output, quiet
from experiments import (
    ALL_NAMES,
    EXTRA_NAMES,
    NAMES,
    V2_NAMES,
    cli,
    pool,
    results,
    runner,
    study,
    training,
)
from experiments import claims as claimlib
from experiments.config import V2_PRIMARY_FAMILY
from experiments.specs import SPECS


def _pct(x: float) -> str:
    return f"{100 * x:.0f}"


def _ci(pair) -> str:
    return f"[{_pct(pair[0])}, {_pct(pair[1])}]"


def _num(j: dict, x: float | None, signed: bool = False) -> str:
    """A claim's number in its metric's unit: success in % points, others as they are."""
    if x is None:
        return "–"
    sign = "+" if signed else ""
    if j["metric"] in ("success", "success_last_step"):
        return f"{100 * x:{sign}.1f}"
    return f"{x:{sign}.3g}"


def _p_adjusted(j: dict) -> str:
    """A claim's Holm-adjusted p, or its unadjusted one for an exploratory claim."""
    return f"{j['p']:.3g} (unadjusted)" if j["p_holm"] is None else f"{j['p_holm']:.3g}"


def study_claims(results_by_name: dict[str, dict]) -> list[tuple[str, dict]]:
    """Every experiment's judged claims with verdicts recomputed study-wide (Holm across all
    claims of each family of all experiments together; a v2 study's primary family at the size
    its plan declares, :data:`experiments.config.V2_PRIMARY_FAMILY`)."""
    named = [(name, j) for name, r in results_by_name.items() for j in r["claims"]
             if "p" in j]  # files of schema 1 hold no p-values: not part of the study
    v2 = any(r["config"].get("preset") == "v2" for r in results_by_name.values())
    judged = claimlib.verdicts([j for _, j in named], scope="study",
                               family_sizes={"primary": V2_PRIMARY_FAMILY} if v2 else None)
    return [(name, j) for (name, _), j in zip(named, judged, strict=True)]


def _header(any_result: dict, wall_s: float | None) -> list[str]:
    env = any_result["environment"]
    cfg = any_result["config"]
    evaluation = any_result["evaluation"]
    lines = [
        f"Preset `{cfg['preset']}`; JAX {env['versions']['jax']} on "
        f"{', '.join(env['devices'])} ({env['cpu_count']} CPUs; {env['platform']})"
        + (f"; XLA_FLAGS `{env['xla_flags']}`" if env.get("xla_flags") else "")
        + f"; learning rate {cfg.get('learning_rate', 1e-3):g} for every row."
        + (f" Wall time of this run: {wall_s / 60:.1f} min." if wall_s is not None else ""),
        "",
        "Success = the primary success metric, deterministic policy (mean action). Rates in %; "
        f"`boot` = {evaluation['ci_in_figure']} (shown in the figures), `Wilson` = 95 % Wilson "
        "score interval over all runs pooled.",
        "",
        f"Claims: {evaluation.get('ci_claims', '')}. A claim `A > B` is *reproduced* when the "
        "Holm-adjusted paired test finds A above B, *contradicted* when B is above A, "
        "*equivalent* when the difference is shown to be within ±5 points (TOST), else "
        "*inconclusive*; a claim `A ≈ B` is *reproduced* when equivalent. Primary claims (the "
        "paper's statements on success) and secondary ones (other metrics, controls, the "
        "learning-rate experiments) are separate Holm families, each across the whole study. "
        "Differences are oriented so that positive favours A (for NLL and MSE, lower is "
        "better). `±` is the achieved half-width of the 95 % interval.",
        "",
    ]
    return lines


def _rates_table(results_by_name: dict[str, dict]) -> list[str]:
    lines = ["## Success rates", "",
             "| experiment | training set | row | models x runs | success | boot 95 % | "
             "Wilson 95 % | ever succeeded |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in results_by_name.items():
        runs = r["config"]["runs"]
        for c in r["conditions"]:
            s = c["success"]
            models = len(c.get("seeds") or s["per_model"])
            lines.append(
                f"| {name} | {c['mix']} (α={c['alpha']:.2f}) | {c['optimizer_label']} | "
                f"{models} x {runs} | {_pct(s['rate'])} | {_ci(s['bootstrap_95'])} | "
                f"{_ci(s['wilson_95'])} | {_pct(c['ever_success_rate'])} |")
    extra = sorted({c["optimizer_label"] for r in results_by_name.values()
                    for c in r["conditions"] if c.get("extra_row")})
    if extra:
        lines += ["", f"Rows beyond the experiments' own optimizers ({', '.join(extra)}) are "
                  "trained on the same data with the same steps, seeds and evaluation; no claim "
                  "below refers to them."]
    return lines


def _claims_table(results_by_name: dict[str, dict]) -> list[str]:
    lines = ["", "## The paper's claims", "",
             "| experiment | claim | central | paper lines | metric | models x runs | A | B | "
             "A − B (95 % CI) | ± | p (Holm) | verdict |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    old = [name for name, r in results_by_name.items() for j in r["claims"] if "p" not in j]
    for name, j in study_claims(results_by_name):
        runs = results_by_name[name]["config"]["runs"]
        lo, hi = j["ci_95"]
        lines.append(
            f"| {name} | {j['text']} | {'yes' if j['central'] else ''} | "
            f"{j['paper_lines'] or '–'} | {j['metric']} | "
            f"{j['n_models']} x {runs} | {_num(j, j['value_a'])} | "
            f"{_num(j, j['value_b'] if j['b'] else j['reference'])} | "
            f"{_num(j, j['difference'], True)} ({_num(j, lo, True)}, {_num(j, hi, True)}) | "
            f"{_num(j, j['half_width'])} | {_p_adjusted(j)} | **{j['verdict']}** |")
    if old:
        lines += ["", f"Claims of {', '.join(sorted(set(old)))} come from files of results "
                  "schema 1 (no paired test recorded): rerun to judge them."]
    return lines


def _replicate_table(results_by_name: dict[str, dict]) -> list[str]:
    """The claims estimated across dataset replicates (or fresh starts): design, the pooled
    estimate with its t interval, p (Holm), p of TOST, power at Holm's first step, and every
    dataset's own estimate."""
    rows = [(name, j) for name, j in study_claims(results_by_name) if "per_dataset" in j]
    if not rows:
        return []
    lines = ["", "## Claims across dataset replicates", "",
             "Pooled: the mean of the datasets' mean differences, 95 % t interval on its "
             "variance over datasets (`ci_claims`); power: of the two-sided test at a true "
             "difference of 5 points and of TOST at a true 0 within the margin, at the Holm "
             "first-step level of the claim's family, from the claim's own variance components.",
             "", "| experiment | claim | datasets x models x runs (starts) | A − B (95 % CI) | "
             "p (Holm) | p TOST | power 5 pts / TOST | per dataset: seed A − B (95 % CI) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, j in rows:
        d, (lo, hi) = j["design"], j["ci_95"]
        power = j.get("power")
        pw = "–" if not power else (f"{100 * power['difference']:.0f} % / "
                                    f"{100 * power['equivalence']:.0f} %")
        per = "; ".join(f"{p['dataset_seed']}: {_num(j, p['difference'], True)} "
                        f"({_num(j, p['ci_95'][0], True)}, {_num(j, p['ci_95'][1], True)})"
                        for p in j["per_dataset"])
        p_equiv = "–" if j["p_equiv"] is None else f"{j['p_equiv']:.3g}"
        lines.append(f"| {name} | {j['text']} | {d['datasets']} x {d['models']} x {d['runs']} "
                     f"({d['starts']}) | {_num(j, j['difference'], True)} ({_num(j, lo, True)}, "
                     f"{_num(j, hi, True)}) | {_p_adjusted(j)} | {p_equiv} | {pw} | {per} |")
    return lines


def _dof_tables(results_by_name: dict[str, dict]) -> list[str]:
    lines = []
    for name, r in results_by_name.items():
        for c in r["conditions"]:
            if "dof" not in c:
                continue
            lines += [f"### {name}: {c['optimizer_label']} on {c['mix']}", "",
                      "| leaf | median k, first record | median k, last record |",
                      "|---|---|---|"]
            for leaf, v in c["dof"]["leaves"].items():
                m = v["median_over_seeds"]
                lines.append(f"| `{leaf}` | {m[0]:.3g} | {m[-1]:.3g} |")
            lines.append("")
    return ["", "## At-Adam's degrees of freedom", "", *lines] if lines else []


def summary_markdown(results_by_name: dict[str, dict], wall_s: float | None = None) -> str:
    """The summary of a set of result payloads (keyed by experiment name)."""
    lines = ["# Reproduction summary", ""]
    any_result = next(iter(results_by_name.values()), None)
    if any_result is not None:
        lines += _header(any_result, wall_s)
    lines += _rates_table(results_by_name) + _claims_table(results_by_name)
    lines += _replicate_table(results_by_name) + _dof_tables(results_by_name)
    sized = [(name, s) for name, r in results_by_name.items()
             for s in r.get("decisive", {}).get("claims", []) if "models_per_arm" in s]
    if sized:
        lines += ["", "## Decisive preset: models per arm", "",
                  "| experiment | claim | pilot models | pilot SD of the difference | needed | "
                  "trained |", "|---|---|---|---|---|---|"]
        for name, s in sized:
            sd = "–" if s["pilot_sd"] is None else f"{s['pilot_sd']:.3g}"
            lines.append(f"| {name} | {s['text']} | {s['pilot_models']} | {sd} | "
                         f"{s['models_needed']} | {s['models_per_arm']}"
                         + (" (cap)" if s["capped"] else "") + " |")
    timing = ["", "## Timings", "",
              "| experiment | total (s) | training + evaluation in rows (s) |", "|---|---|---|"]
    for name, r in results_by_name.items():
        rows_s = r["timings"].get("rows_compute_s")
        timing.append(f"| {name} | {r['timings']['total_s']:.0f} | "
                      + ("–" if rows_s is None else f"{rows_s:.0f}") + " |")
    return "\n".join(lines + timing) + "\n"


# The dry run's projection on one H100, from measured rates (the pool's work: experiments.pool):
# * training: model-steps/s of one training loop of M models (At-Adam 0.999, the 5x100 net,
#   batch 32; `python benchmarks/scaling.py` on one H100, 2026-12-12, docs/scaling.md), in log M
#   between the points; a pooled call's loops (one per row config) run one after another;
# * evaluation: env-steps/s through atmom.bc.evaluate at E envs (qbchain, JAX physics, the same
#   run), in log E. D'Claw is counted at qbchain's rate: its env step alone is 4x qbchain's at
#   4 096 envs (docs/benchmarks.md, "Env step"), so its figure is an upper bound;
# * compiling: 7 s a training loop (6.6-7.3 s, the same run), 30 s an evaluation program
#   (26-32 s, the same run); a demo rollout program 80 s and 6 s a dataset after it (the first
#   and later qbchain datasets of docs/results/v2/v2_call1.log, one H200).
# Not counted: host work (mixes, row files), measured apart (docs/benchmarks.md).
H100_TRAIN_RATE = {1: 8_124, 64: 247_714, 1_024: 715_879, 4_096: 759_805}
H100_EVAL_RATE = {640: 13_343, 10_240: 80_027, 40_960: 109_599}
H100_COMPILE_S = {"training loop": 7.0, "evaluation": 30.0, "demo rollouts": 80.0}
H100_DATASET_S = 6.0


def rate(table: dict[int, float], n: int) -> float:
    """``table`` (size: rate) at ``n``, linear in log size between its points, flat beyond."""
    sizes = sorted(table)
    if n <= sizes[0] or n >= sizes[-1]:
        return table[sizes[0] if n <= sizes[0] else sizes[-1]]
    lo = max(x for x in sizes if x <= n)
    hi = min(x for x in sizes if x >= n)
    if lo == hi:
        return table[lo]
    w = math.log(n / lo) / math.log(hi / lo)
    return table[lo] + w * (table[hi] - table[lo])


def plan(configs: Sequence) -> dict:
    """What running ``configs`` from nothing computes, with chunks padded as on a GPU
    (``pad_models`` ``"auto"`` as ``"pow2"``), one call per row and mix: per experiment its
    training calls, model-steps (padding models included) and evaluated env-steps; the distinct
    compiled programs (training: one per row config, shape, replicates stacked and models;
    evaluation: one per env, models and key shape; demo rollouts: one per task variant and batch
    size); the dataset files and the fewest env-steps their generation takes (every episode to
    its budget, in whole batches). A replicated experiment (``hierarchical``) runs pooled
    (:mod:`experiments.pool`): its ``pool`` entry says what of it is left (rows already stored
    in its ``out`` count as done) and what that costs on one H100 (:func:`_pooled`)."""
    # envs (MuJoCo, Brax): 5.3 s beyond JAX on a 2-core CPU, not at import
    from envs.tasks import get as get_task

    programs = {"training": set(), "evaluation": set(), "demo rollouts": set()}
    pooled = {"training": set(), "training loops": set(), "evaluation": set()}
    datasets, experiments = {}, []
    for cfg in configs:
        spec = get_task(cfg.task)
        facts = spec.facts()
        dims = (facts["obs_dim"], facts["action_dim"])
        budget = cfg.budget or dict(cfg.dataset.env_config).get("episode_length",
                                                                spec.episode_budget)
        d = len(cfg.dataset_seeds)
        stack, calls = (d, 1) if cfg.hierarchical else (1, d)
        mode = "pow2" if cfg.pad_models == "auto" else cfg.pad_models
        row = {"name": cfg.name, "task": cfg.task, "replicates": d, "steps": cfg.steps,
               "training_calls": 0, "model_steps": 0, "kept_model_steps": 0, "env_steps": 0}
        for i in range(len(cfg.mixes)):
            for r in range(d):
                g = cfg.mix_dataset(i, r)
                datasets[training.dataset_filename(g)] = (g, budget)
            for r in cfg.rows:
                n = cfg.models(r.key, i)
                n_run = training.padded_models(n, mode)
                tc = training.train_config(cfg, r)
                programs["training"].add((tc, dims, stack, n_run, cfg.fixed_pairs, r.method))
                programs["evaluation"].add((cfg.task, repr(sorted(cfg.dataset.env_config.items())),
                                            budget, stack * n_run, cfg.runs, cfg.starts))
                row["training_calls"] += calls
                row["model_steps"] += d * n_run * cfg.steps
                row["kept_model_steps"] += d * n * cfg.steps
                row["env_steps"] += d * n_run * cfg.runs * budget
        if cfg.hierarchical:
            row["pool"] = _pooled(cfg, dims, budget, spec.success_rule, pooled)
        experiments.append(row)
    demo_steps = 0
    for g, budget in datasets.values():
        programs["demo rollouts"].add((g.task, repr(sorted(g.env_config.items())), g.batch_size))
        episodes = g.n_expert + g.n_amateur
        demo_steps += -(-episodes // g.batch_size) * g.batch_size * budget
    return {"experiments": experiments, "programs": {k: len(v) for k, v in programs.items()},
            "pooled_programs": {k: len(v) for k, v in pooled.items()},
            "datasets": len(datasets), "demo_env_steps": demo_steps,
            "dataset_files": {f: g for f, (g, _) in datasets.items()}}


def _pooled(cfg, dims: tuple[int, int], budget: int, success_rule: str, programs: dict) -> dict:
    """The pool's work on ``cfg``'s rows not yet stored under ``cfg.out`` (as
    ``experiments.pool.compute`` lays it out on a GPU): its training calls, model-steps (padding
    included, and of kept models), env-steps, the programs it adds to ``programs``, the rows
    done and to do, and the projected seconds on one H100 of training and evaluation."""
    configs, jobs, done = [], [], 0
    for i in range(len(cfg.mixes)):
        for r in cfg.rows:
            seeds = (1, cfg.models(r.key, i))
            tc = training.train_config(cfg, r)
            for rep in range(len(cfg.dataset_seeds)):
                if runner.is_stored(cfg, i, r, seeds, rep, budget=budget,
                                    success_rule=success_rule):
                    done += 1
                    continue
                if tc not in configs:
                    configs.append(tc)
                jobs.append((configs.index(tc), seeds[1]))
    out = {"rows_done": done, "rows_left": len(jobs), "training_calls": 0, "model_steps": 0,
           "kept_model_steps": 0, "env_steps": 0, "train_s": 0.0, "eval_s": 0.0}
    if not jobs:
        return out
    lay = pool.layout(jobs, cfg.steps, pool.CALL_MODEL_STEPS["gpu"])
    models = sum(n for _, n in jobs)
    chunk = pool.chunk_size(models, cfg.runs, pool.EVAL_ENVS["gpu"])
    evaluated = -(-models // chunk) * chunk
    loops = [u * s for u, s in zip(lay.per_call, lay.block, strict=True)]
    # Fixed pairs: every job's datasets stack in one group (experiments.pool.compute).
    programs["training"].add((tuple(configs), dims, cfg.params, lay.per_call, lay.block,
                              cfg.fixed_pairs))
    programs["training loops"].update((tc, dims, m) for tc, m in zip(configs, loops,
                                                                     strict=True))
    programs["evaluation"].add((cfg.task, repr(sorted(cfg.dataset.env_config.items())), budget,
                                chunk, cfg.runs, cfg.starts))
    out.update(training_calls=lay.calls, model_steps=lay.models() * cfg.steps,
               kept_model_steps=models * cfg.steps, env_steps=evaluated * cfg.runs * budget,
               train_s=lay.calls * sum(m * cfg.steps / rate(H100_TRAIN_RATE, m) for m in loops),
               eval_s=evaluated * cfg.runs * budget / rate(H100_EVAL_RATE, chunk * cfg.runs))
    return out


def dry_run(configs: Sequence) -> str:
    """:func:`plan` as text; for replicated experiments the pool's work and its projection on
    one H100 (the rates above)."""
    p = plan(configs)
    lines = ["| experiment | task | replicates | steps | training calls | model-steps "
             "(kept models) | evaluated env-steps |", "|---|---|---|---|---|---|---|"]
    for e in p["experiments"]:
        lines.append(f"| {e['name']} | {e['task']} | {e['replicates']} | {e['steps']} | "
                     f"{e['training_calls']} | {e['model_steps']:.3g} ({e['kept_model_steps']:.3g})"
                     f" | {e['env_steps']:.3g} |")
    total = {k: sum(e[k] for e in p["experiments"])
             for k in ("training_calls", "model_steps", "kept_model_steps", "env_steps")}
    progs = p["programs"]
    lines += ["", f"compiled programs: {sum(progs.values())} ("
              + ", ".join(f"{v} {k}" for k, v in progs.items()) + ")",
              f"training: {total['training_calls']} calls, {total['model_steps']:.4g} model-steps "
              f"({total['kept_model_steps']:.4g} of kept models; pad_models auto counted as on "
              "a GPU)",
              f"evaluation: {total['env_steps']:.4g} env-steps",
              f"datasets: {p['datasets']} files, at least {p['demo_env_steps']:.3g} env-steps to "
              "generate those not in --out yet"]
    pooled = [(e, c) for e, c in zip(p["experiments"], configs, strict=True) if "pool" in e]
    if pooled:
        lines += ["", *_pool_lines(p, pooled)]
    return "\n".join(lines)


def _pool_lines(p: dict, pooled: list) -> list[str]:
    """The dry run's text of the pooled experiments (:func:`_pooled`) and their projection."""
    lines = ["Replicated experiments run pooled (experiments.pool): what is left, projected on "
             "one H100", "", "| experiment | rows done | rows left | training calls | "
             "model-steps (kept models) | env-steps | training | evaluation |",
             "|---|---|---|---|---|---|---|---|"]
    for e, _ in pooled:
        q = e["pool"]
        lines.append(f"| {e['name']} | {q['rows_done']} | {q['rows_left']} | "
                     f"{q['training_calls']} | {q['model_steps']:.3g} "
                     f"({q['kept_model_steps']:.3g}) | {q['env_steps']:.3g} | "
                     f"{q['train_s'] / 60:.1f} min | {q['eval_s'] / 60:.1f} min |")
    progs = p["pooled_programs"]
    out = pooled[0][1].out  # one --out for the whole run
    missing = {f: g for f, g in p["dataset_files"].items()
               if not os.path.exists(os.path.join(out, "datasets", f))}
    demo_programs = len({(g.task, repr(sorted(g.env_config.items())), g.batch_size)
                         for g in missing.values()})
    compile_s = (H100_COMPILE_S["training loop"] * progs["training loops"]
                 + H100_COMPILE_S["evaluation"] * progs["evaluation"]
                 + H100_COMPILE_S["demo rollouts"] * demo_programs)
    work_s = sum(e["pool"]["train_s"] + e["pool"]["eval_s"] for e, _ in pooled)
    data_s = H100_DATASET_S * max(0, len(missing) - demo_programs)
    lines += ["", f"pooled programs: {progs['training']} training ({progs['training loops']} "
              f"loops), {progs['evaluation']} evaluation; {demo_programs} demo rollouts for "
              f"the {len(missing)} dataset files not in --out",
              f"projected on one H100: {(compile_s + work_s + data_s) / 60:.0f} min = compiling "
              f"{compile_s / 60:.1f} + training and evaluation {work_s / 60:.1f} + datasets "
              f"{data_s / 60:.1f} (rates: experiments.reproduce, H100_*; host work not "
              "counted)"]
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    return guarded("experiments.reproduce", lambda: _main(argv))


def _summary_only(parser, args) -> None:
    given = [f"--{f.replace('_', '-')}" for f in cli._RUN_FLAGS if getattr(args, f) is not None]
    if given:
        parser.error(f"{', '.join(given)} only apply when experiments run, not with "
                     "--summary-only")
    # Summarising reads results already there: never create the folder for it.
    if not os.path.isdir(args.out):
        parser.error(f"--out {args.out} does not exist (--summary-only summarises results there)")
    try:
        check_writable_folder(args.out, "output folder")
    except ValueError as err:
        parser.error(str(err))


def _main(argv: Sequence[str] | None) -> int:
    parser = cli.build_parser("python -m experiments.reproduce", __doc__, study=True)
    args = cli.parse_args(parser, argv)
    quiet(args.quiet)
    default = {"decisive": NAMES + EXTRA_NAMES, "v2": V2_NAMES}.get(args.preset, NAMES)
    names = tuple(args.only) if args.only else default
    known = ALL_NAMES + V2_NAMES
    unknown = [n for n in names if n not in known]
    if unknown:
        parser.error(f"unknown experiment(s) {', '.join(unknown)}; known: {', '.join(known)}")
    t0 = time.perf_counter()
    if args.dry_run:
        if args.summary_only:
            parser.error("--dry-run and --summary-only exclude each other")
        print(dry_run(cli.configs_from_args(parser, args, [(n, SPECS[n].config) for n in names],
                                            check_out=False)))
        return 0
    configs = []
    if args.summary_only:
        _summary_only(parser, args)
    else:
        cli.require_extra(parser, "experiments.reproduce")  # before the output folder exists
        configs = cli.configs_from_args(parser, args, [(n, SPECS[n].config) for n in names])
    with lock_output(args.out):  # one writer per --out, the summary's too
        return _run(parser, args, names, configs, t0)


def _run(parser, args, names, configs, t0: float) -> int:
    if configs:
        cli.enable_compilation_cache(os.path.join(args.out, ".cache", "jax"))
        cache = runner.Cache()
        if args.preset == "decisive":
            study.run_study([(SPECS[c.name], c) for c in configs], progress=not args.quiet,
                            force=args.force, max_models=args.max_models,
                            pilot=args.pilot_models, cache=cache)
        else:
            for cfg in configs:
                SPECS[cfg.name].run(cfg, progress=not args.quiet, cache=cache, force=args.force)
    wall = None if args.summary_only else time.perf_counter() - t0
    try:
        found = results.load_results(args.out, names)
    except results.StoredFileError as err:
        print(f"experiments.reproduce: {err}", file=sys.stderr)
        return 1
    if not found:
        parser.error(f"no results in {args.out!r} to summarise")
    path = os.path.join(args.out, "summary.md")

    atomic_write_text(path, summary_markdown(found, wall))
    runner.log(not args.quiet, f"wrote {path}" + (f" ({wall / 60:.1f} min)" if wall else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
