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


def plan(configs: Sequence) -> dict:
    """What running ``configs`` from nothing computes, with chunks padded as on a GPU
    (``pad_models`` ``"auto"`` as ``"pow2"``): per experiment its training calls, model-steps
    (padding models included) and evaluated env-steps; the distinct compiled programs (training:
    one per row config, shape, replicates stacked and models; evaluation: one per env, models
    and key shape; demo rollouts: one per task variant and batch size); the dataset files and
    the fewest env-steps their generation takes (every episode to its budget, in whole
    batches)."""
    # envs (MuJoCo, Brax): 5.3 s beyond JAX on a 2-core CPU, not at import
    from envs.tasks import get as get_task

    programs = {"training": set(), "evaluation": set(), "demo rollouts": set()}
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
        experiments.append(row)
    demo_steps = 0
    for g, budget in datasets.values():
        programs["demo rollouts"].add((g.task, repr(sorted(g.env_config.items())), g.batch_size))
        episodes = g.n_expert + g.n_amateur
        demo_steps += -(-episodes // g.batch_size) * g.batch_size * budget
    return {"experiments": experiments, "programs": {k: len(v) for k, v in programs.items()},
            "datasets": len(datasets), "demo_env_steps": demo_steps}


def dry_run(configs: Sequence) -> str:
    """:func:`plan` as text."""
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
    return "\n".join(lines)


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
