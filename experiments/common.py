"""The shared experiment runner: config, datasets, train x evaluate, claims, JSON and figures.

A figure of the paper is ``(dataset mixes x optimizers x seeds) -> train -> evaluate``. Each
experiment module only states its :class:`ExperimentConfig` presets and its claims; this module does
the rest:

1. the demo dataset of the task is generated once per ``(task, seed, generator config)`` and cached
   under ``<out>/datasets/`` (atomically; every experiment of a run reuses it);
2. for every mix, :func:`atmom.bc.data.mix` builds the flat (s, a) pairs, and for every row (the
   experiment's optimizers, then any extra optimizers, then BCND if asked for) all seeds ``1..N``
   train in one ``jit(vmap)`` (:func:`atmom.bc.fit.fit`, :func:`atmom.bc.bcnd.fit_bcnd`), the
   seeds
   split over ``devices`` devices when more than one;
3. all ``N`` models x ``R`` runs are rolled out in one batched jit (:mod:`atmom.bc.evaluate`) with
   the
   evaluation seeds ``1..R``, the same for every optimizer and mix;
4. success rates get a pooled Wilson interval and a BCa bootstrap-over-models interval (the figures
   show the bootstrap one), each claim is checked with a BCa bootstrap interval of the rate
   difference, paired over training seeds (every condition trains seeds ``1..N``), and
   ``<out>/<name>.json`` plus ``<out>/figures/<name>.png`` are written, both only once complete.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.metadata
import io
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from experiments import rows as _rows

PRESETS = ("quick", "paper")
SCHEMA_VERSION = 1
# The intervals a result file's figure and claims use, recorded in its "evaluation" section
# (docs/results_schema.md).
CI_IN_FIGURE = "BCa bootstrap over models (95 %)"
CI_CLAIMS = "BCa bootstrap of the difference, paired over training seeds (95 %)"

# The paper's rows and how figures and tables call them (experiments.rows, the one table).
OPTIMIZER_LABELS = {k: r.label for k, r in _rows.PAPER_ROWS.items()}
TASKS = ("qbchain", "dclaw")
# How a row is trained: "bc" is plain BC with the row's optimizer (the paper's method); "bcnd" is
# BCND's likelihood reweighting (atmom.bc.bcnd) trained with plain Adam, one extra row per mix.
METHODS = ("bc", "bcnd")
BCND_ROW = "bcnd"
BCND_LABEL = "BCND (Adam)"


class Scale(NamedTuple):
    """Models per condition, evaluation runs per model, training steps."""

    seeds: int
    runs: int
    steps: int


# The quick preset: the same structure with fewer models, runs and steps, so that all six
# experiments finish within minutes on a 2-core CPU (see docs/experiments.md for the timing).
QUICK = {"qbchain": Scale(3, 5, 4000), "dclaw": Scale(3, 5, 4000)}
# The paper preset's training length: the paper trains a fixed number of epochs; we train a fixed
# number of minibatch steps, long enough that every optimizer passes its best validation NLL (the
# t-momentum ones get there about 2x later than Adam), and evaluate the best parameters.
PAPER_STEPS = {"qbchain": 20_000, "dclaw": 20_000}
# Task variants fixed by the calibration pilot with plain Adam only (docs/experiments.md):
# qbchain's observation (joint angles, velocities, efforts) does not show the cube, so a cube placed
# at random is invisible to the policy and BC failed every run; the cube is put at its nominal pose
# (the arm's start stays randomized). D'Claw keeps its default randomization.
CALIBRATED_ENV = {
    "qbchain": {"cube_radius_range": (0.215, 0.215), "cube_angle_range": (0.0, 0.0),
                "cube_yaw_range": 0.0},
    "dclaw": {},
}

# Most envs per vmapped evaluation step on a CPU backend (atmom.bc.evaluate.make_evaluate).
CPU_MAX_ENVS = 512

# Where a claim is judged: "reproduced" when the 95 % interval of the rate difference is above 0,
# "contradicted" when below, otherwise "inconclusive".
VERDICTS = ("reproduced", "inconclusive", "contradicted")


# ---------------------------------------------------------------------------------------------
# Configuration


@dataclasses.dataclass(frozen=True)
class Mix:
    """A training set: the first ``n_expert`` training-expert and ``n_amateur`` amateur episodes."""

    n_expert: int
    n_amateur: int

    def __post_init__(self):
        for name in ("n_expert", "n_amateur"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"Mix.{name} must be a non-negative int, got {v!r}")
        if self.n_expert + self.n_amateur == 0:
            raise ValueError("a Mix needs at least one episode")

    @property
    def label(self) -> str:
        return f"{self.n_expert}E+{self.n_amateur}A"


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """One experiment: which mixes, which optimizers, how many models and runs, how long to train.

    Attributes:
      name: the experiment (module) name; the result files are ``<out>/<name>.json`` and
        ``<out>/figures/<name>.png``.
      task: ``qbchain`` or ``dclaw``.
      preset: ``quick`` or ``paper`` (recorded; the numbers below are what counts).
      mixes: dataset mixes to train on.
      optimizers: keys of :data:`OPTIMIZER_LABELS` (= ``atmom.bc.train.PAPER_OPTIMIZERS``), the
        experiment's own rows, which its claims compare.
      extra_optimizers: further rows trained with plain BC after the experiment's own: keys of
        ``atmom.bc.train.EXTRA_OPTIMIZERS`` (e.g. ``"adaterm"``) or any name of the optimizer
        registry (its defaults). No claim refers to them.
      methods: ``("bc",)``, or ``("bc", "bcnd")`` for a further row per mix trained with BCND
        (``atmom.bc.bcnd``, plain Adam, ``bcnd_rounds`` rounds), keyed ``"bcnd"``.
      bcnd_rounds: BCND's rounds (round 0 is plain BC).
      devices: split the seeds of training and the models of evaluation over the first ``devices``
        JAX devices (``atmom.bc.sharding.seed_mesh``); 1 runs everything on the default device.
      seeds: models per (mix, optimizer); training seeds are ``1..seeds``.
      runs: evaluation runs per model; evaluation seeds are ``1..runs``.
      steps: training steps (minibatch updates).
      batch_size: minibatch size (the paper: 32).
      obs_noise: eta, the state-noise augmentation of training (qbchain 0.03, D'Claw 0).
      dataset: how the demo dataset is generated (``envs.demos.GeneratorConfig``).
      budget: evaluation steps per run; ``None`` takes the env's episode length.
      params: evaluate the ``"best"`` parameters by expert validation NLL (the default: the same
        model-selection rule for every optimizer, so that no optimizer is judged at a training
        length that suits another) or the ``"final"`` ones.
      fixed_pairs: tile every mix's training pairs to this many rows (see :func:`tile_pairs`) so
        all mixes of a task share one compiled training program; ``None`` trains on the exact mix.
      record_dof: keep At-Adam's per-leaf dof traces (the dof figure).
      dof_records: how many dof records over training (with ``record_dof``).
      out: result folder.
      video: render this model index's first evaluation run of every condition (``None``: none).
    """

    name: str
    task: str
    preset: str
    mixes: tuple[Mix, ...]
    optimizers: tuple[str, ...]
    seeds: int
    runs: int
    steps: int
    batch_size: int
    obs_noise: float
    dataset: Any
    budget: int | None = None
    params: str = "best"
    fixed_pairs: int | None = 2**17
    record_dof: bool = False
    dof_records: int = 50
    out: str = "results"
    video: int | None = None
    extra_optimizers: tuple[str, ...] = ()
    methods: tuple[str, ...] = ("bc",)
    bcnd_rounds: int = 3
    devices: int = 1

    def __post_init__(self):
        from envs.demos import GeneratorConfig, task_name

        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; known: {', '.join(PRESETS)}")
        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; known: {', '.join(TASKS)}")
        if not isinstance(self.dataset, GeneratorConfig):
            raise ValueError("dataset must be an envs.demos.GeneratorConfig")
        if task_name(self.task) != self.dataset.task:
            raise ValueError(f"task {self.task!r} but dataset is for {self.dataset.task!r}")
        object.__setattr__(self, "mixes", tuple(self.mixes))
        object.__setattr__(self, "optimizers", tuple(self.optimizers))
        if not self.mixes or not self.optimizers:
            raise ValueError("an experiment needs at least one mix and one optimizer")
        for o in self.optimizers:
            if o not in OPTIMIZER_LABELS:
                raise ValueError(f"unknown optimizer {o!r}; known: {', '.join(OPTIMIZER_LABELS)}")
        object.__setattr__(self, "extra_optimizers", tuple(self.extra_optimizers))
        object.__setattr__(self, "methods", tuple(self.methods))
        for o in self.extra_optimizers:
            if o not in _rows.row_names():
                raise ValueError(f"unknown extra optimizer {o!r}; known: "
                                 f"{', '.join(_rows.row_names())}")
        rows = [*self.optimizers, *self.extra_optimizers]
        if len(set(rows)) != len(rows):
            raise ValueError(f"an optimizer is listed twice in optimizers + extra_optimizers: "
                             f"{', '.join(rows)}")
        for m in self.methods:
            if m not in METHODS:
                raise ValueError(f"unknown method {m!r}; known: {', '.join(METHODS)}")
        if "bc" not in self.methods or len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods must hold 'bc' (the optimizers' rows, which the claims "
                             f"compare) and no repeats, got {', '.join(self.methods)}")
        n_train = self.dataset.n_expert - self.dataset.n_valid
        if self.dataset.n_valid == 0:
            raise ValueError("the dataset needs validation expert episodes (n_valid > 0)")
        for m in self.mixes:
            if m.n_expert > n_train or m.n_amateur > self.dataset.n_amateur:
                raise ValueError(
                    f"mix {m.label} needs more episodes than the dataset has "
                    f"({n_train} training expert, {self.dataset.n_amateur} amateur)"
                )
        for name in ("seeds", "runs", "steps", "batch_size", "dof_records", "bcnd_rounds",
                     "devices"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if not (isinstance(self.obs_noise, int | float) and 0 <= self.obs_noise < math.inf):
            raise ValueError(f"obs_noise must be a finite number >= 0, got {self.obs_noise!r}")
        if self.budget is not None and (not isinstance(self.budget, int) or self.budget <= 0):
            raise ValueError(f"budget must be a positive int or None, got {self.budget!r}")
        if self.fixed_pairs is not None and (
            not isinstance(self.fixed_pairs, int) or self.fixed_pairs <= 0
        ):
            raise ValueError(f"fixed_pairs must be a positive int or None, got {self.fixed_pairs}")
        if self.params not in ("final", "best"):
            raise ValueError(f"params must be 'final' or 'best', got {self.params!r}")
        if self.video is not None and not 0 <= self.video < self.seeds:
            raise ValueError(f"--video model index {self.video} not in [0, {self.seeds})")
        if self.devices > 1:
            import jax

            if self.devices > jax.device_count():
                raise ValueError(f"devices={self.devices} but JAX sees {jax.device_count()} "
                                 f"({jax.default_backend()})")

    @property
    def rows(self) -> list[tuple[str, str]]:
        """``(row key, method)`` of every trained row per mix, in figure and table order."""
        rows = [(o, "bc") for o in (*self.optimizers, *self.extra_optimizers)]
        if "bcnd" in self.methods:
            rows.append((BCND_ROW, "bcnd"))
        return rows

    @property
    def training_seeds(self) -> list[int]:
        return list(range(1, self.seeds + 1))

    @property
    def eval_seeds(self) -> list[int]:
        return list(range(1, self.runs + 1))

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["mixes"] = [{"n_expert": m.n_expert, "n_amateur": m.n_amateur, "label": m.label}
                      for m in self.mixes]
        d["optimizers"] = list(self.optimizers)
        d["extra_optimizers"] = list(self.extra_optimizers)
        d["methods"] = list(self.methods)
        d["dataset"] = self.dataset.to_dict()
        return d


@dataclasses.dataclass(frozen=True)
class Claim:
    """A checkable reading of the paper: ``rate(better) > rate(worse)``.

    ``better`` and ``worse`` are ``(mix index, optimizer)`` pairs into the experiment's config, so a
    claim survives overriding the mix sizes.
    """

    text: str
    better: tuple[int, str]
    worse: tuple[int, str]


def preset_config(name: str, task: str, preset: str, overrides: dict, *, mixes: Sequence[Mix],
                  optimizers: Sequence[str], paper_seeds: int, paper_runs: int,
                  obs_noise: float, **fields) -> ExperimentConfig:
    """An experiment's config under ``preset`` (the paper's counts, or :data:`QUICK`'s), with
    further ``fields`` and then the caller's ``overrides`` (any field) applied."""
    from envs.demos import GeneratorConfig

    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    quick = QUICK[task]
    cfg = ExperimentConfig(
        name=name,
        task=task,
        preset=preset,
        mixes=tuple(mixes),
        optimizers=tuple(optimizers),
        seeds=quick.seeds if preset == "quick" else paper_seeds,
        runs=quick.runs if preset == "quick" else paper_runs,
        steps=quick.steps if preset == "quick" else PAPER_STEPS[task],
        batch_size=32,
        obs_noise=obs_noise,
        # The paper's dataset sizes in both presets: one file per task serves all experiments.
        dataset=GeneratorConfig(task, seed=0, env_config=CALIBRATED_ENV[task]),
        **fields,
    )
    return dataclasses.replace(cfg, **overrides)


def condition_key(mix_label: str, optimizer: str) -> str:
    return f"{mix_label}/{optimizer}"


def row_label(row: str) -> str:
    """How figures and tables call a row: the paper's optimizers in this module's wording, the
    BCND row, else ``atmom.bc.train.optimizer_label``."""
    return _rows.label(row)


# ---------------------------------------------------------------------------------------------
# Files


def atomic_write_bytes(path: str, data: bytes) -> None:
    """Write ``data`` to a temporary file beside ``path``, then rename it into place."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON-serialisable: {type(x).__name__}")


def to_json(payload: dict) -> bytes:
    return json.dumps(payload, indent=1, default=_json_default, allow_nan=False).encode()


def write_result(out: str, name: str, payload: dict, figure_png: bytes) -> tuple[str, str]:
    """Write ``<out>/figures/<name>.png`` and ``<out>/<name>.json``.

    Both are rendered in memory before anything touches the disk and each lands by a rename, so an
    interruption leaves the previous result (or none), never a partial file.
    """
    data = to_json(payload)
    png_path = os.path.join(out, "figures", f"{name}.png")
    json_path = os.path.join(out, f"{name}.json")
    atomic_write_bytes(png_path, figure_png)
    atomic_write_bytes(json_path, data)
    return json_path, png_path


@functools.cache
def code_revision() -> dict:
    """The git commit of the code that runs, and whether its tracked files differ from it.

    From ``git`` where the package sits in a checkout; else from ``ATMOM_GIT_COMMIT`` (a copy of
    the tree without its ``.git``, e.g. on a remote machine); else ``None``s. Read once per
    process (:func:`run` asks at its start): the checkout may move on while a long run goes on,
    but the code in memory does not.
    """
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        commit = subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True,
                                text=True, check=True, timeout=10).stdout.strip()
        status = subprocess.run(["git", "-C", root, "status", "--porcelain",
                                 "--untracked-files=no"], capture_output=True, text=True,
                                check=True, timeout=10).stdout
        return {"commit": commit, "dirty": bool(status.strip())}
    except (OSError, subprocess.SubprocessError):
        commit = os.environ.get("ATMOM_GIT_COMMIT") or None
        return {"commit": commit, "dirty": None}


def environment_info() -> dict:
    """Package versions, the code's git revision, Python, platform and JAX device of this run."""
    import jax

    import atmom

    versions = {}
    for pkg in ("jax", "jaxlib", "optax", "flax", "mujoco", "mujoco-mjx", "brax",
                "numpy", "h5py", "matplotlib"):
        try:
            versions[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            versions[pkg] = None
    # The module's own version: the package need not be installed to run (PYTHONPATH).
    versions = {"atmom": atmom.__version__, **versions}
    devices = jax.devices()
    return {
        "versions": versions,
        "code": code_revision(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "jax_backend": jax.default_backend(),
        "devices": [f"{d.platform}:{getattr(d, 'device_kind', '?')}" for d in devices],
        "cpu_count": os.cpu_count(),
    }


def check_out_dir(out: str) -> None:
    """Create ``out`` if needed; raise ``ValueError`` when it cannot be written."""
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as err:
        raise ValueError(f"cannot create output folder {out!r}: {err.strerror}") from None
    from atmom.cli import check_writable_folder

    check_writable_folder(out, "output folder")


# ---------------------------------------------------------------------------------------------
# Claims


def check_claim(claim: Claim, mixes: Sequence[Mix], per_model: dict[str, Sequence[float]], *,
                seed: int = 0) -> dict:
    """Judge ``claim`` on per-model success rates keyed by :func:`condition_key`.

    ``per_model[key][i]`` is the model of training seed ``i + 1`` in every condition (each trains
    seeds ``1..N`` from the same initialisations and is evaluated from the same starts), so the
    interval of the difference resamples seeds, each with its pair (``paired=True``)."""
    from atmom.bc.evaluate import bootstrap_difference

    keys = []
    for i, opt in (claim.better, claim.worse):
        if not 0 <= i < len(mixes):
            raise ValueError(f"claim {claim.text!r} refers to mix {i}; this run has {len(mixes)}")
        keys.append(condition_key(mixes[i].label, opt))
    a, b = keys
    for k in (a, b):
        if k not in per_model:
            raise ValueError(f"claim {claim.text!r} refers to {k!r}, not a condition of this run")
    diff, lo, hi = bootstrap_difference(per_model[a], per_model[b], seed=seed, paired=True)
    verdict = "reproduced" if lo > 0 else ("contradicted" if hi < 0 else "inconclusive")
    return {
        "text": claim.text,
        "better": a,
        "worse": b,
        "rate_better": float(np.mean(per_model[a])),
        "rate_worse": float(np.mean(per_model[b])),
        "difference": diff,
        "difference_bootstrap_95": [lo, hi],
        "verdict": verdict,
    }


# ---------------------------------------------------------------------------------------------
# Figures


def _new_figure(figsize: tuple[float, float]):
    """A figure drawn without pyplot, so that an experiment never switches the backend of the
    process it runs in (a notebook keeps showing its own figures)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.add_subplot()


def _figure_bytes(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    return buf.getvalue()


def bar_figure(title: str, mixes: Sequence[str], optimizers: Sequence[str],
               rates: dict[str, dict]) -> bytes:
    """Grouped bars (mix groups x row bars) of success rate with bootstrap 95 % CI bars.

    ``optimizers`` are row keys (see :func:`row_label`); ``rates[condition_key(mix, opt)]`` is a
    :meth:`SuccessSummary.to_dict`. Drawn by :func:`experiments.plotting.draw_success_bars`, which
    also plots a results file (:func:`experiments.plotting.plot_results`).
    """
    from experiments.plotting import draw_success_bars, figure_size

    fig, ax = _new_figure(figure_size(len(mixes), len(optimizers)))
    draw_success_bars(ax, mixes, optimizers, rates, {o: row_label(o) for o in optimizers}, title)
    return _figure_bytes(fig)


def line_figure(title: str, steps: Sequence[float], series: dict[str, Sequence[float]],
                ylabel: str, logy: bool = False) -> bytes:
    """One line per named series over training steps."""
    fig, ax = _new_figure((6.4, 3.8))
    for name, ys in series.items():
        ax.plot(steps, ys, label=name, lw=1.2)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel("training step")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.grid(alpha=0.3)
    return _figure_bytes(fig)


# ---------------------------------------------------------------------------------------------
# CLI


def positive_int(text: str) -> int:
    """argparse ``type=`` for a positive integer, with a one-line error naming the bad value."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def build_parser(name: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m experiments.{name}", description=description)
    p.add_argument("--preset", default="quick", help="quick (minutes on a CPU) or paper")
    p.add_argument("--seeds", type=int, default=None, help="models per condition (seeds 1..N)")
    p.add_argument("--runs", type=int, default=None, help="evaluation runs per model (1..R)")
    p.add_argument("--steps", type=int, default=None, help="training steps")
    p.add_argument("--batch-size", type=int, default=None, help="minibatch size")
    p.add_argument("--params", choices=("best", "final"), default=None,
                   help="evaluate the best-validation-NLL parameters (default) or the final ones")
    p.add_argument("--out", default="results", help="result folder (default: results/)")
    p.add_argument("--video", type=int, default=None, metavar="MODEL_INDEX",
                   help="render this model's first evaluation run of every condition")
    add_row_flags(p)
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def add_row_flags(p: argparse.ArgumentParser) -> None:
    """The flags that add rows or devices; shared by every experiment CLI and ``reproduce``."""
    p.add_argument("--optimizers", nargs="+", default=None, metavar="NAME",
                   help="extra rows after the experiment's own optimizers: a key of "
                        "atmom.bc.train.EXTRA_OPTIMIZERS (e.g. adaterm) or any optimizer registry "
                        "name (its defaults); no claim refers to them")
    p.add_argument("--methods", nargs="+", default=None, choices=METHODS,
                   help="bc (the optimizers' rows; always needed) and bcnd (a further row per "
                        f"mix: BCND reweighting with plain Adam, labelled {BCND_LABEL!r})")
    p.add_argument("--bcnd-rounds", type=int, default=None, metavar="R",
                   help="BCND's rounds (default 3; round 0 is plain BC)")
    p.add_argument("--devices", type=int, default=None, metavar="N",
                   help="split training seeds and evaluated models over the first N JAX devices "
                        "(default 1: everything on the default device)")


def check_row_flags(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Reject bad values of :func:`add_row_flags`' flags with a one-line ``parser.error``."""
    known = _rows.row_names()
    for name in args.optimizers or ():
        if name not in known:
            parser.error(f"--optimizers: unknown optimizer {name!r}; known: {', '.join(known)}")
    if args.methods is not None and "bc" not in args.methods:
        parser.error("--methods must include bc (the optimizers' rows, which the claims compare)")
    for flag in ("bcnd_rounds", "devices"):
        v = getattr(args, flag)
        if v is not None and v <= 0:
            parser.error(f"--{flag.replace('_', '-')} must be positive, got {v}")
    if args.devices is not None and args.devices > 1:
        import jax

        if args.devices > jax.device_count():
            parser.error(f"--devices {args.devices}: JAX sees only {jax.device_count()} "
                         f"{jax.default_backend()} device(s)")


def row_overrides(args: argparse.Namespace, base: ExperimentConfig) -> dict:
    """The config fields :func:`add_row_flags`' flags set on an experiment whose preset is
    ``base``: extra optimizers it does not already train, methods, BCND rounds, devices."""
    out = {}
    if args.optimizers:
        own = set(base.optimizers)
        out["extra_optimizers"] = tuple(
            o for o in dict.fromkeys([*base.extra_optimizers, *args.optimizers]) if o not in own)
    if args.methods is not None:
        out["methods"] = tuple(dict.fromkeys(["bc", *args.methods]))
    for flag in ("bcnd_rounds", "devices"):
        if getattr(args, flag) is not None:
            out[flag] = getattr(args, flag)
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


def parse_config(parser: argparse.ArgumentParser, argv: Sequence[str] | None,
                 presets: Callable[[str], ExperimentConfig]) -> tuple[ExperimentConfig, bool]:
    """Parse flags into a validated config; bad flags end in ``parser.error`` (one line, exit 2)."""
    args = parser.parse_args(argv)
    if args.preset not in PRESETS:
        parser.error(f"unknown preset {args.preset!r}; choose from {', '.join(PRESETS)}")
    for flag in ("seeds", "runs", "steps", "batch_size"):
        v = getattr(args, flag)
        if v is not None and v <= 0:
            parser.error(f"--{flag.replace('_', '-')} must be positive, got {v}")
    check_row_flags(parser, args)
    overrides = {"out": args.out, "video": args.video}
    for flag in ("seeds", "runs", "steps", "batch_size", "params"):
        if getattr(args, flag) is not None:
            overrides[flag] = getattr(args, flag)
    try:
        base = presets(args.preset)
        cfg = dataclasses.replace(base, **overrides, **row_overrides(args, base))
    except ValueError as err:
        parser.error(str(err))
    problem = unused_row_flags(args, [cfg])
    if problem:
        parser.error(problem)
    # Last, so that a rejected command line creates no folder.
    try:
        check_out_dir(args.out)
    except ValueError as err:
        parser.error(str(err))
    return cfg, not args.quiet


def log(enabled: bool, msg: str) -> None:
    if enabled:
        print(msg, file=sys.stderr, flush=True)


def fmt_rate(s: dict) -> str:
    lo, hi = s["bootstrap_95"]
    wl, wh = s["wilson_95"]
    return (f"{100 * s['rate']:5.1f}% [boot {100 * lo:.0f}-{100 * hi:.0f}, "
            f"Wilson {100 * wl:.0f}-{100 * wh:.0f}]")


def finite_or_none(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def timer() -> Callable[[], float]:
    t0 = time.perf_counter()
    return lambda: time.perf_counter() - t0


# ---------------------------------------------------------------------------------------------
# Running


class Cache:
    """What one process reuses across experiments: environments, datasets, compiled evaluators."""

    def __init__(self):
        self.envs: dict[str, Any] = {}
        self.datasets: dict[tuple[str, str], Any] = {}
        self.evaluators: dict[tuple, Callable] = {}

    def env(self, task: str, env_config: dict | None = None):
        """The task's env, built with the demo generator's ``env_config`` (same task variant)."""
        env_config = dict(env_config or {})
        key = json.dumps([task, env_config], sort_keys=True, default=str)
        if key not in self.envs:
            import envs

            self.envs[key] = envs.make(task, **env_config)
        return self.envs[key]

    def dataset(self, out: str, generator, progress: bool):
        """The dataset of ``generator``: from ``<out>/datasets/``, or generated there atomically."""
        from envs import demos

        path = os.path.join(out, "datasets", dataset_filename(generator))
        key = (os.path.abspath(path), json.dumps(generator.to_dict(), sort_keys=True))
        if key not in self.datasets:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            self.datasets[key] = (demos.load_or_generate(path, generator, progress=progress), path)
        return self.datasets[key]

    def evaluator(self, env, policy, budget: int, record_qpos: bool = False, mesh=None):
        """The compiled evaluator; with ``mesh``, its model axis split over the mesh's devices
        (``atmom.bc.sharding.shard_evaluate``), one per mesh."""
        from atmom.bc.evaluate import make_evaluate

        key = (id(env), policy, budget, record_qpos, mesh)
        if key not in self.evaluators:
            import jax

            # A multi-core CPU can stall on a vmapped MJX step of >= 1024 qbchain envs (XLA's
            # CPU runtime; docs/benchmarks.md): step at most 512 there. GPUs take them all.
            max_envs = CPU_MAX_ENVS if jax.default_backend() == "cpu" else None
            fn = make_evaluate(env, policy.act, budget=budget, record_qpos=record_qpos,
                               max_envs=max_envs)
            if mesh is not None:
                from atmom.bc.sharding import shard_evaluate

                fn = shard_evaluate(fn, mesh)
            self.evaluators[key] = fn
        return self.evaluators[key]


def dataset_filename(generator) -> str:
    """``<task>_seed<N>.hdf5`` for the task's paper sizes and defaults, else with a config hash."""
    import hashlib

    from envs.demos import GeneratorConfig

    short = generator.task.split("_")[0]
    default = GeneratorConfig(generator.task, seed=generator.seed)
    if generator == default:
        return f"{short}_seed{generator.seed}.hdf5"
    digest = hashlib.sha256(
        json.dumps(generator.to_dict(), sort_keys=True).encode()).hexdigest()[:10]
    return f"{short}_seed{generator.seed}_{digest}.hdf5"


def tile_pairs(data, n_rows: int, seed: int):
    """The mix with its training pairs repeated to exactly ``n_rows`` rows.

    Each of the ``n`` pairs appears ``q = n_rows // n`` times, and ``n_rows - q n`` of them, drawn
    without replacement by ``seed``, once more; the rows are then shuffled. Uniform minibatch
    sampling from the tiled array thus weights a pair by ``q/n_rows`` or ``(q+1)/n_rows``, at most
    ``1/q`` off uniform (q >= 27 for the paper's largest mixes at 2**17 rows), the same for every
    optimizer. What it buys: all mixes of a task have the same array shapes, so training compiles
    once per optimizer and the compilation cache serves every later mix.
    """
    n = data.num_pairs
    if n_rows < n:
        raise ValueError(f"fixed_pairs={n_rows} is below the mix's {n} training pairs")
    rng = np.random.default_rng(seed)
    q, r = divmod(n_rows, n)
    idx = np.concatenate([np.tile(np.arange(n), q), rng.choice(n, r, replace=False)])
    idx = idx[rng.permutation(n_rows)]
    return dataclasses.replace(
        data,
        obs=data.obs[idx],
        actions=data.actions[idx],
        is_amateur=data.is_amateur[idx],
        deviation=data.deviation[idx],
        episode_index=data.episode_index[idx],
    )


def enable_compilation_cache(folder: str) -> None:
    """Keep compiled XLA programs in ``folder`` (unless a cache is already configured), so repeated
    programs -- the same optimizer on another same-shaped mix, a re-run -- skip compilation."""
    import jax

    if jax.config.jax_compilation_cache_dir:
        return
    os.makedirs(folder, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def env_budget(env) -> int:
    cfg = getattr(env, "config", None)
    n = getattr(cfg, "episode_length", None)
    if not isinstance(n, int):
        raise ValueError(f"{type(env).__name__} has no config.episode_length; set budget")
    return n


def train_config(cfg: ExperimentConfig, optimizer: str):
    """The ``atmom.bc.train.TrainConfig`` of one optimizer under this experiment."""
    # Ten validation points over training; the dof is recorded dof_records times.
    eval_every = cfg.steps // 10 if cfg.steps % 10 == 0 else cfg.steps
    log_every = eval_every
    if cfg.record_dof:
        per_block = max(1, cfg.dof_records // (cfg.steps // eval_every))
        while eval_every % per_block:
            per_block -= 1
        log_every = eval_every // per_block
    return _rows.train_config(
        _rows.get(optimizer),
        num_steps=cfg.steps,
        batch_size=cfg.batch_size,
        obs_noise=float(cfg.obs_noise),
        eval_every=eval_every,
        log_dof_every=log_every,
        chunk_size=cfg.steps,
    )


class RowResult(NamedTuple):
    """One trained row of one mix, whatever the method: what ``run`` evaluates and records."""

    params: Any  # stacked over seeds, the evaluator's layout
    best_params: Any
    val_nll: dict  # the JSON "val_nll" section
    train_config: dict
    dof: Any  # (dof_step, dof pytree) or None
    extra: dict  # method-specific JSON fields


def seed_mesh(cfg: ExperimentConfig):
    """The mesh over the first ``cfg.devices`` devices, or None for one device."""
    if cfg.devices == 1:
        return None
    import jax

    from atmom.bc import sharding

    return sharding.seed_mesh(jax.devices()[: cfg.devices])


def _val_section(steps, per_seed, best, best_step) -> dict:
    return {
        "step": np.asarray(steps).tolist(),
        "per_seed": [[finite_or_none(v) for v in row] for row in np.asarray(per_seed)],
        "best": [finite_or_none(v) for v in np.asarray(best)],
        "best_step": np.asarray(best_step).tolist(),
    }


def train_bc(cfg: ExperimentConfig, optimizer: str, data, mesh) -> RowResult:
    """All seeds of one optimizer, plain BC (``atmom.bc.fit.fit``, seeds split over ``mesh``)."""
    from atmom.bc import fit as atfit

    tc = train_config(cfg, optimizer)
    result = atfit.fit(tc, data, cfg.training_seeds, progress=False, mesh=mesh)
    val = _val_section(result.metrics.step[0], result.metrics.val_nll, result.best_val_nll,
                       result.best_step)
    dof = None if result.dof is None else (result.dof_step[0], result.dof)
    return RowResult(result.params, result.best_params, val, tc.to_dict(), dof, {})


def train_bcnd(cfg: ExperimentConfig, data, mesh) -> RowResult:
    """All seeds of BCND with plain Adam and this experiment's BC settings (``atmom.bc.bcnd``)."""
    import jax

    from atmom.bc import bcnd
    from atmom.bc import train as attrain

    tc = train_config(cfg, "adam")
    bc = bcnd.BCNDConfig(rounds=cfg.bcnd_rounds, train=tc)
    if mesh is None:
        res = bcnd.fit_bcnd(bc, data, cfg.training_seeds)
    else:
        from atmom.bc import sharding

        res = sharding.sharded_vmap(bcnd.make_train(bc, data), mesh)(
            attrain.seed_keys(cfg.training_seeds))
    res = jax.device_get(res)
    curve = np.asarray(res.val_nll)[:, -1]  # the last round's curve: its policy is evaluated
    steps = np.arange(1, curve.shape[1] + 1) * tc.eval_every
    # BCND keeps the first strictly lowest finite NLL (a NaN never wins), as atmom.bc.train does;
    # with none finite the initial parameters stay, reported as step 0 like atmom.bc.train.
    finite = np.where(np.isfinite(curve), curve, np.inf)
    best_step = np.where(np.isfinite(finite).any(axis=1), steps[np.argmin(finite, axis=1)], 0)
    val = _val_section(steps, curve, np.asarray(res.best_val_nll)[:, -1], best_step)
    amateur = np.asarray(data.is_amateur, bool)
    weights = np.concatenate([np.asarray(res.weights), np.asarray(res.next_weights)[:, None]],
                             axis=1)  # (seeds, rounds + 1, N): what each round saw, then next

    def mean_weight(mask):
        return weights[..., mask].mean(axis=-1).tolist() if mask.any() else None

    extra = {"bcnd": {
        "rounds": cfg.bcnd_rounds,
        "best_val_nll_per_round": np.asarray(res.best_val_nll).tolist(),
        "ess_per_round": np.asarray(res.ess).tolist(),
        "mean_weight_amateur": mean_weight(amateur),
        "mean_weight_expert": mean_weight(~amateur),
        "weights_note": "per seed, the weights of rounds 0..R-1 and then those a further round "
                        "would use; pairs weighted by the tiled rows",
    }}
    return RowResult(res.params, res.best_params, val, {"method": "bcnd", **bc.to_dict()}, None,
                     extra)


def leaf_names(tree) -> list[str]:
    import jax

    paths, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [jax.tree_util.keystr(p) for p, _ in paths]


def run(cfg: ExperimentConfig, claims: Sequence[Claim] = (), *, title: str = "",
        progress: bool = True, cache: Cache | None = None) -> dict:
    """Train every optimizer on every mix, evaluate, judge the claims, write JSON and figure.

    Returns the payload written to ``<out>/<name>.json``.
    """
    import jax

    from atmom.bc import data as atdata
    from atmom.bc import evaluate as ev

    code_revision()  # now, before the checkout can move on (cached for the payload)
    cache = Cache() if cache is None else cache
    total = timer()
    check_out_dir(cfg.out)

    t = timer()
    dataset, dataset_path = cache.dataset(cfg.out, cfg.dataset, progress)
    dataset_s = t()
    log(progress, f"[{cfg.name}] dataset {dataset_path} ({len(dataset.episodes)} episodes, "
                  f"{dataset_s:.1f}s)")
    env = cache.env(cfg.task, cfg.dataset.env_config)
    budget = cfg.budget if cfg.budget is not None else env_budget(env)
    eval_keys = ev.eval_keys(cfg.eval_seeds)
    mesh = seed_mesh(cfg)
    # Every row trains the same network (only optimizers and methods differ), so one policy and
    # one compiled evaluator serve all of them.
    policy = train_config(cfg, "adam").policy(env.observation_size, env.action_size)

    conditions, per_model, rates = [], {}, {}
    dof = None
    for mix in cfg.mixes:
        data = atdata.mix(dataset, mix.n_expert, mix.n_amateur, seed=cfg.dataset.seed)
        n_pairs, alpha = data.num_pairs, data.alpha
        if cfg.fixed_pairs is not None:
            data = tile_pairs(data, cfg.fixed_pairs, cfg.dataset.seed)
        for opt, method in cfg.rows:
            t = timer()
            if method == "bcnd":
                result = train_bcnd(cfg, data, mesh)
            else:
                result = train_bc(cfg, opt, data, mesh)
            jax.block_until_ready(result.params)
            train_s = t()
            params = result.params if cfg.params == "final" else result.best_params
            evaluate_fn = cache.evaluator(env, policy, budget, mesh=mesh)
            t = timer()
            rollouts = jax.device_get(evaluate_fn(params, eval_keys))
            eval_s = t()
            summary = ev.summarize(rollouts.success).to_dict()
            key = condition_key(mix.label, opt)
            per_model[key] = summary["per_model"]
            rates[key] = summary
            entry = {
                "key": key,
                "mix": mix.label,
                "n_expert": mix.n_expert,
                "n_amateur": mix.n_amateur,
                "alpha": alpha,
                "n_pairs": n_pairs,
                "optimizer": opt,
                "optimizer_label": row_label(opt),
                "method": method,
                "extra_row": opt not in cfg.optimizers,
                "train_config": result.train_config,
                "success": summary,
                "success_per_run": np.asarray(rollouts.success, int).tolist(),
                "ever_success_rate": float(np.mean(rollouts.ever_success)),
                # Runs whose physics went NaN/inf: counted as failures in "success".
                "nonfinite_runs": int(np.sum(rollouts.nonfinite)),
                "val_nll": result.val_nll,
                "timings": {"train_s": train_s, "eval_s": eval_s},
                **result.extra,
            }
            if cfg.record_dof and result.dof is not None:
                dof_step, dof_tree = result.dof
                names = leaf_names(dof_tree)
                leaves = jax.tree.leaves(dof_tree)
                entry["dof"] = {
                    "step": np.asarray(dof_step).tolist(),
                    "leaves": {
                        n: {
                            "median_over_seeds": np.median(np.asarray(x), axis=0).tolist(),
                            "per_seed": np.asarray(x).tolist(),
                        }
                        for n, x in zip(names, leaves, strict=True)
                    },
                }
                dof = dof or (key, entry["dof"])
            conditions.append(entry)
            bad = entry["nonfinite_runs"]
            log(progress, f"[{cfg.name}] {key:28s} {fmt_rate(summary)}  "
                          f"train {train_s:.1f}s eval {eval_s:.1f}s"
                          + (f"  ({bad} runs with non-finite physics, counted as failures)"
                             if bad else ""))
            if cfg.video is not None:
                entry["video"] = render_video(cfg, cache, env, policy, params, budget, key)

    judged = [check_claim(c, cfg.mixes, per_model) for c in claims]
    for j in judged:
        log(progress, f"[{cfg.name}] claim: {j['text']} -> {j['verdict']} "
                      f"(diff {100 * j['difference']:+.0f} pts, 95% CI "
                      f"{100 * j['difference_bootstrap_95'][0]:+.0f}..."
                      f"{100 * j['difference_bootstrap_95'][1]:+.0f})")
    title = title or cfg.name
    caption = (f"{title}\n{cfg.seeds} models x {cfg.runs} runs, {cfg.steps} steps; "
               "bars: 95% BCa bootstrap CI over models")
    if cfg.record_dof:
        if dof is None:
            raise ValueError(f"{cfg.name}: record_dof but no optimizer of this run has a dof")
        series = {n: v["median_over_seeds"] for n, v in dof[1]["leaves"].items()}
        png = line_figure(f"{title}\nmedian over {cfg.seeds} seeds of each leaf's k ({dof[0]})",
                          dof[1]["step"], series, "dof factor k", logy=True)
    else:
        png = bar_figure(caption, [m.label for m in cfg.mixes], [r for r, _ in cfg.rows],
                         rates)
    payload = {
        "schema_version": SCHEMA_VERSION,
        "name": cfg.name,
        "title": title,
        "config": cfg.to_dict(),
        "environment": environment_info(),
        "dataset": {
            "path": os.path.relpath(dataset_path, cfg.out),
            "episodes": len(dataset.episodes),
            "generator": cfg.dataset.to_dict(),
        },
        "evaluation": {
            "budget": budget,
            "eval_seeds": cfg.eval_seeds,
            "training_seeds": cfg.training_seeds,
            "success": "metrics['success'] at the end of the budget",
            "policy": "deterministic (mean action)",
            "params": cfg.params,
            "ci_in_figure": CI_IN_FIGURE,
            "ci_claims": CI_CLAIMS,
        },
        "conditions": conditions,
        "claims": judged,
        "figure": os.path.join("figures", f"{cfg.name}.png"),
        "timings": {"dataset_s": dataset_s, "total_s": total()},
    }
    write_result(cfg.out, cfg.name, payload, png)
    log(progress, f"[{cfg.name}] wrote {os.path.join(cfg.out, cfg.name + '.json')} "
                  f"({payload['timings']['total_s']:.0f}s)")
    return payload


def render_video(cfg: ExperimentConfig, cache: Cache, env, policy, params, budget: int,
                 key: str) -> str:
    """Roll out model ``cfg.video`` in evaluation run 1 with joint positions kept, and render it."""
    import jax

    from atmom.bc import evaluate as ev
    from envs import render

    one = jax.tree.map(lambda x: x[cfg.video: cfg.video + 1], params)
    fn = cache.evaluator(env, policy, budget, record_qpos=True)
    rollouts = jax.device_get(fn(one, ev.eval_keys(cfg.eval_seeds[:1])))
    traj = np.asarray(rollouts.qpos[0, 0])
    name = f"{cfg.name}_{key.replace('/', '_')}_model{cfg.video}.gif"
    path = os.path.join(cfg.out, "videos", name)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    render.write_video(render.render(env, traj), path, fps=1.0 / float(env.dt))
    return os.path.relpath(path, cfg.out)


def main(name: str, description: str, config_fn: Callable[..., ExperimentConfig],
         claims_fn: Callable[[ExperimentConfig], Sequence[Claim]], title: str,
         argv: Sequence[str] | None = None) -> int:
    """The CLI of one experiment module."""
    from atmom.cli import guarded

    parser = build_parser(name, description)

    def go() -> int:
        cfg, progress = parse_config(parser, argv, config_fn)
        from atmom._extras import MissingExtraError, require

        try:  # before minutes of work, not after them
            require("experiments", f"experiments.{name}")
        except MissingExtraError as err:
            parser.error(str(err))
        enable_compilation_cache(os.path.join(cfg.out, ".cache", "jax"))
        run(cfg, claims_fn(cfg), title=title, progress=progress)
        return 0

    return guarded(f"experiments.{name}", go)
