"""The command line of every experiment and of ``experiments.reproduce``: one parser, one set of
checks, one way to turn flags into configs.

Bad flags end in one ``parser.error`` line (exit 2) before anything is created or run.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import warnings
from collections.abc import Callable, Sequence

import jax

from atmom._extras import MissingExtraError, require
from atmom.cli import guarded, lock_output, positive_int, quiet
from experiments import config as cfglib
from experiments import dose, results, study
from experiments import rows as rowtable
from experiments.config import ExperimentConfig

# Flags that override config fields of the same name.
_FIELD_FLAGS = ("seeds", "runs", "steps", "batch_size", "learning_rate", "params", "impl",
                "grad_kernel", "pad_models", "dataset_seeds", "starts")
_POSITIVE = ("seeds", "runs", "steps", "batch_size", "bcnd_rounds", "devices", "max_models",
             "pilot_models")
# Flags that only matter when experiments run: an error with --summary-only.
_RUN_FLAGS = ("seeds", "runs", "steps", "batch_size", "learning_rate", "params", "optimizers",
              "methods", "bcnd_rounds", "devices", "impl", "max_models", "pilot_models", "skills",
              "grad_kernel", "pad_models", "dataset_seeds", "starts")


def build_parser(prog: str, description: str, *, study: bool = False) -> argparse.ArgumentParser:
    """The parser of an experiment CLI, or with ``study`` of ``experiments.reproduce`` (which adds
    ``--only``, ``--summary-only`` and applies every flag to every experiment)."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--preset", default="quick",
                   help=f"{', '.join(cfglib.PRESETS)} (quick: minutes on a CPU; decisive: "
                        "models per arm sized by a pilot, see docs/experiments.md)")
    p.add_argument("--out", default="results", help="result folder (default: results/)")
    p.add_argument("--seeds", type=int, default=None, help="models per condition (seeds 1..N)")
    p.add_argument("--runs", type=int, default=None, help="evaluation runs per model (1..R)")
    p.add_argument("--steps", type=int, default=None, help="training steps")
    p.add_argument("--batch-size", type=int, default=None, help="minibatch size")
    p.add_argument("--learning-rate", type=float, default=None, metavar="LR",
                   help="learning rate of every row alike "
                        f"(default {rowtable.DEFAULT_LEARNING_RATE:g})")
    p.add_argument("--params", choices=("best", "final"), default=None,
                   help="evaluate the best-validation-NLL parameters (default) or the final ones")
    p.add_argument("--impl", choices=cfglib.IMPLS, default=None,
                   help="MJX implementation of the evaluation envs "
                        "(default jax; warp: MuJoCo Warp)")
    p.add_argument("--grad-kernel", choices=("cpu", "cpu_step"), default=None,
                   help="cpu: every row's loss and gradients from the hand-fused C++ kernel "
                        "(atmom_cpu; needs g++; for a study on a CPU); cpu_step: also "
                        "the Adam, t-Adam and At-Adam updates in that kernel (other rows as "
                        "with cpu). Default: XLA's autodiff")
    p.add_argument("--pad-models", choices=cfglib.PAD_MODELS, default=None,
                   help="pow2: train and evaluate each chunk of models as the next power of two "
                        "(at least 32), the padding models dropped, so chunks of other sizes "
                        "reuse the compiled programs; auto (default): pow2 on a GPU, off on a CPU")
    p.add_argument("--dataset-seeds", type=int, nargs="+", default=None, metavar="S",
                   help="generator seeds of the dataset replicates: every row trains its models "
                        "on each, and claims are estimated across them (default: the preset's; "
                        "seed 0 alone except in the v2 preset)")
    p.add_argument("--starts", choices=cfglib.STARTS, default=None,
                   help="shared: every model on the evaluation seeds 1..runs; fresh: each model "
                        "on its own starts (default: the preset's; fresh in the v2 preset)")
    p.add_argument("--deterministic", action="store_true",
                   help="ask XLA for deterministic GPU kernels and highest matmul precision "
                        "(set before JAX starts; recorded in the results)")
    p.add_argument("--force", action="store_true",
                   help="recompute rows already complete under --out (default: reuse them)")
    p.add_argument("--max-models", type=int, default=None, metavar="N",
                   help="decisive preset: at most N models per arm (the budget cap; default 256)")
    p.add_argument("--pilot-models", type=int, default=None, metavar="N",
                   help=f"decisive preset: models per arm of the pilot "
                        f"(default {cfglib.DECISIVE_PILOT})")
    p.add_argument("--optimizers", nargs="+", default=None, metavar="NAME",
                   help="extra rows after the experiment's own: a key of "
                        "experiments.rows.EXTRA_ROWS (e.g. adaterm) or any optimizer registry "
                        "name (its defaults); no claim refers to them")
    p.add_argument("--methods", nargs="+", default=None, choices=cfglib.METHODS,
                   help="bc (the optimizers' rows; always needed) and bcnd (a further row per "
                        f"mix: BCND reweighting with plain Adam, labelled {rowtable.BCND.label!r})")
    p.add_argument("--bcnd-rounds", type=int, default=None, metavar="R",
                   help="BCND's rounds (default 3; round 0 is plain BC)")
    p.add_argument("--skills", type=float, nargs="+", default=None, metavar="S",
                   help="dose-response experiments only: the amateur skill levels (severities in "
                        "(0, 1]) whose shares run, beside the expert-only mix (default 0.25 0.5 1)")
    p.add_argument("--devices", type=int, default=None, metavar="N",
                   help="split training seeds and evaluated models over the first N JAX devices "
                        "(default 1: everything on the default device)")
    if study:
        p.add_argument("--only", nargs="+", default=None, metavar="NAME", help="run only these")
        p.add_argument("--summary-only", action="store_true", help="only rebuild summary.md")
        p.add_argument("--dry-run", action="store_true",
                       help="print the compiled programs, model-steps and env-steps the run "
                            "would take, and run nothing")
    else:
        p.add_argument("--video", type=int, default=None, metavar="MODEL_INDEX",
                       help="render this model's first evaluation run of every condition")
    p.add_argument("--quiet", action="store_true", help="no progress lines or bars (warnings only)")
    return p


def make_deterministic() -> None:
    """Ask XLA for deterministic GPU kernels and JAX for highest-precision matmuls.

    ``XLA_FLAGS`` is read when the backend starts, so this must run before JAX's first
    computation; the command lines call it right after parsing."""
    flag = "--xla_gpu_deterministic_ops=true"
    flags = os.environ.get("XLA_FLAGS", "")
    if flag not in flags.split():
        os.environ["XLA_FLAGS"] = f"{flags} {flag}".strip()

    jax.config.update("jax_default_matmul_precision", "highest")


def check_flags(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Reject bad flag values with a one-line ``parser.error``."""
    if args.preset not in cfglib.PRESETS:
        parser.error(f"unknown preset {args.preset!r}; choose from {', '.join(cfglib.PRESETS)}")
    for flag in _POSITIVE:
        v = getattr(args, flag, None)
        if v is not None and v <= 0:
            parser.error(f"--{flag.replace('_', '-')} must be positive, got {v}")
    if args.learning_rate is not None and not 0 < args.learning_rate < float("inf"):
        parser.error(f"--learning-rate must be a positive finite number, got {args.learning_rate}")
    known = rowtable.row_names()
    for name in args.optimizers or ():
        if name not in known:
            parser.error(f"--optimizers: unknown optimizer {name!r}; known: {', '.join(known)}")
    if args.grad_kernel is not None:
        import atmom_cpu  # the opt-in plug-in (0.43 s beyond JAX on a 2-core CPU), only if asked

        reason = atmom_cpu.unavailable_reason()
        if reason:
            parser.error(f"--grad-kernel {args.grad_kernel}: {reason}")
        if args.devices is not None and args.devices > 1:
            parser.error(f"--grad-kernel {args.grad_kernel} trains on one device: "
                         "leave out --devices")
    if args.methods is not None and "bc" not in args.methods:
        parser.error("--methods must include bc (the optimizers' rows, which the claims compare)")
    for s in args.skills or ():
        if not 0 < s <= 1:
            parser.error(f"--skills: a skill must be in (0, 1], got {s:g}")
    if args.skills is not None and len(set(args.skills)) != len(args.skills):
        parser.error("--skills: a skill is listed twice")
    if args.preset != "decisive":
        for flag in ("max_models", "pilot_models"):
            if getattr(args, flag) is not None:
                parser.error(f"--{flag.replace('_', '-')} only applies to --preset decisive")
    elif args.dataset_seeds is not None or args.starts is not None:
        parser.error("--dataset-seeds and --starts do not apply to --preset decisive (its pilot "
                     "sizes each claim on one dataset with shared starts)")
    seeds = args.dataset_seeds or ()
    if any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        parser.error(f"--dataset-seeds must be distinct non-negative ints, got "
                     f"{' '.join(map(str, seeds))}")
    if args.devices is not None and args.devices > 1:
        if args.devices > jax.device_count():
            parser.error(f"--devices {args.devices}: JAX sees only {jax.device_count()} "
                         f"{jax.default_backend()} device(s)")


def overrides(args: argparse.Namespace, base: ExperimentConfig) -> dict:
    """The config fields the flags set on an experiment whose preset is ``base``: counts and
    training settings, extra rows it does not already train, methods, BCND rounds, devices."""
    out = {"out": args.out}
    for flag in _FIELD_FLAGS:
        if getattr(args, flag) is not None:
            out[flag] = getattr(args, flag)
    if args.deterministic:
        out["deterministic"] = True
    if getattr(args, "video", None) is not None:
        out["video"] = args.video
    if args.optimizers:
        own = set(base.optimizers)
        out["extra_optimizers"] = tuple(
            o for o in dict.fromkeys([*base.extra_optimizers, *args.optimizers]) if o not in own)
    if args.methods is not None:
        out["methods"] = tuple(dict.fromkeys(["bc", *args.methods]))
    for flag in ("bcnd_rounds", "devices"):
        if getattr(args, flag) is not None:
            out[flag] = getattr(args, flag)
    if getattr(args, "skills", None) is not None:
        if not dose.is_dose(base.mixes):
            raise ValueError("--skills only applies to the dose-response experiments "
                             "(qbchain_dose, dclaw_dose)")
        out["mixes"] = dose.mixes(base.task, skills=tuple(args.skills))
    return out


def unused_row_flags(args: argparse.Namespace, configs: Sequence[ExperimentConfig]) -> str | None:
    """Why a row flag would change none of ``configs`` (an ``--optimizers`` name that is each
    one's own row, ``--bcnd-rounds`` without a BCND row), or None: such a flag is an error, not a
    silent no-op."""
    for name in args.optimizers or ():
        if not any(name in c.extra_optimizers for c in configs):
            owners = ", ".join(c.name for c in configs)
            return (f"--optimizers {name}: already one of the own optimizers of {owners}; "
                    "it would add no row")
    if args.bcnd_rounds is not None and not any("bcnd" in c.methods for c in configs):
        return "--bcnd-rounds needs a BCND row: add --methods bc bcnd"
    return None


def parse_args(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    args = parser.parse_args(argv)
    if args.deterministic:
        make_deterministic()  # before check_flags can start JAX's backend (--devices)
    check_flags(parser, args)
    return args


def configs_from_args(parser: argparse.ArgumentParser, args: argparse.Namespace,
                      presets: Sequence[tuple[str, Callable[[str], ExperimentConfig]]], *,
                      check_out: bool = True) -> list[ExperimentConfig]:
    """Each ``(name, preset function)``'s config under the flags; errors name the experiment.
    ``check_out`` then creates ``--out`` (or says why it cannot)."""
    configs = []
    for name, preset_fn in presets:
        try:
            base = preset_fn(args.preset)
            configs.append(dataclasses.replace(base, **overrides(args, base)))
        except ValueError as err:
            parser.error(f"{name}: {err}" if len(presets) > 1 else str(err))
    problem = unused_row_flags(args, configs)
    if problem:
        parser.error(problem)
    # Last, so that a rejected command line creates no folder.
    try:
        if check_out:
            results.check_out_dir(args.out)
    except ValueError as err:
        parser.error(str(err))
    return configs


def parse_config(parser: argparse.ArgumentParser, argv: Sequence[str] | None,
                 presets: Callable[[str], ExperimentConfig]
                 ) -> tuple[ExperimentConfig, argparse.Namespace]:
    """Parse flags into one validated config (and the parsed flags)."""
    args = parse_args(parser, argv)
    return configs_from_args(parser, args, [("", presets)])[0], args


# envs.render's MP4 writer. The experiments' videos (--video) are GIFs, written with Pillow, so no
# experiment imports these: a machine without them (a GPU image, say) runs every experiment.
MP4_DISTRIBUTIONS = ("imageio", "imageio-ffmpeg")


def require_extra(parser: argparse.ArgumentParser, prog: str) -> None:
    try:  # before minutes of work, not after them
        require("experiments", prog, not_needed=MP4_DISTRIBUTIONS)
    except MissingExtraError as err:
        parser.error(str(err))


def enable_compilation_cache(folder: str) -> None:
    """Keep compiled XLA programs in ``folder`` (unless a cache is already configured), so repeated
    programs -- the same optimizer on another same-shaped mix, a re-run -- skip compilation."""
    if jax.config.jax_compilation_cache_dir:
        return
    os.makedirs(folder, exist_ok=True)
    # An entry that cannot be written (a full disk: the run then stops at its next row, in one
    # line) costs only a later compile, not two lines of warning per program.
    warnings.filterwarnings("ignore", message="Error writing persistent compilation cache entry")
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def experiment_main(spec, argv: Sequence[str] | None = None) -> int:
    """The CLI of one experiment (``python -m experiments.<name>``)."""
    prog = f"experiments.{spec.name}"
    parser = build_parser(f"python -m {prog}", spec.description)

    def go() -> int:
        args = parse_args(parser, argv)
        quiet(args.quiet)
        require_extra(parser, prog)  # before the output folder exists
        cfg = configs_from_args(parser, args, [("", spec.config)])[0]
        with lock_output(cfg.out):
            enable_compilation_cache(os.path.join(cfg.out, ".cache", "jax"))
            if cfg.preset == "decisive":
                study.run_study([(spec, cfg)], progress=not args.quiet, force=args.force,
                                max_models=args.max_models, pilot=args.pilot_models)
            else:
                spec.run(cfg, progress=not args.quiet, force=args.force)
        return 0

    return guarded(prog, go)


def tool_parser(prog: str, description: str, *, seeds: int, steps: int,
                out: str) -> argparse.ArgumentParser:
    """The flags shared by the study tools beside the experiments (``experiments.mechanism``,
    ``experiments.training_length``): the task (a registered short name, ``envs.tasks``),
    models, steps and learning rate, the result folder, the dataset cache and ``--quiet``."""
    # envs (MuJoCo, Brax): 5.3 s beyond JAX on a 2-core CPU, not at import
    from envs.tasks import ALIASES

    p = argparse.ArgumentParser(prog=f"python -m {prog}", description=description)
    p.add_argument("--task", choices=sorted(ALIASES), required=True)
    p.add_argument("--seeds", type=positive_int, default=seeds, help="models per row (seeds 1..N)")
    p.add_argument("--steps", type=positive_int, default=steps, help="training steps")
    p.add_argument("--learning-rate", type=float, default=1e-3, metavar="LR")
    p.add_argument("--out", default=out, help="result folder")
    p.add_argument("--data-dir", default=None,
                   help="where the demo dataset is cached (default: OUT/datasets)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def tool_main(prog: str, parser: argparse.ArgumentParser, args: argparse.Namespace,
              go: Callable[[], int]) -> int:
    """Run a study tool's ``go`` after the checks every tool shares (a positive finite learning
    rate, the result folder usable, the ``[experiments]`` extra installed), with the compilation
    cache under ``--out``, its lock (``atmom.cli.lock_output``) and ``atmom.cli.guarded``'s
    one-line errors; ``args.data_dir`` defaults to ``OUT/datasets``."""
    def run() -> int:
        quiet(args.quiet)
        if not 0 < args.learning_rate < float("inf"):
            parser.error(f"--learning-rate must be a positive finite number, got "
                         f"{args.learning_rate}")
        require_extra(parser, prog)  # before the output folder exists
        try:
            results.check_out_dir(args.out)
        except ValueError as err:
            parser.error(str(err))
        if args.data_dir is None:
            args.data_dir = os.path.join(args.out, "datasets")
        with lock_output(args.out):
            enable_compilation_cache(os.path.join(args.out, ".cache", "jax"))
            return go()

    return guarded(prog, run)
