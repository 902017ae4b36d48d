"""What an experiment is: dataset mixes, rows, model and run counts, training settings.

:class:`ExperimentConfig` is a frozen, validated description of one experiment run; the presets
(``quick``, ``paper``, ``decisive``) below fill it in from an experiment's spec
(:mod:`experiments.specs`) and the task's ``envs.tasks`` entry. Importing this module does not
import JAX.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any, NamedTuple

from experiments import rows as rowtable

PRESETS = ("quick", "paper", "decisive", "v2")
METHODS = rowtable.METHODS
# The training steps of atmom_cpu a study can take (experiments.training.row_kernel): its gradient
# kernel, or with the Adam/t-Adam/At-Adam update inside; None: the built-in XLA step.
GRAD_KERNELS = (None, "cpu", "cpu_step")
IMPLS = ("jax", "warp")  # envs.mjx_env.IMPLS, spelled out to stay free of JAX at import
# How a chunk's model count is padded for compilation (experiments.training.padded_models).
PAD_MODELS = ("auto", "pow2", "off")
# Where each model's evaluation starts come from (atmom.bc.evaluate): "shared" by every model (the
# seeds 1..runs), or "fresh" per model (fresh_keys: per dataset replicate and training seed).
STARTS = ("shared", "fresh")


class Scale(NamedTuple):
    """Models per condition, evaluation runs per model, training steps."""

    seeds: int
    runs: int
    steps: int


# The quick preset: the same structure with fewer models, runs and steps, so that all six
# experiments finish within minutes on a 2-core CPU (its last timing: CHANGELOG.md).
QUICK = Scale(3, 5, 4000)
# The paper preset's training length: the paper states none; we train a fixed number of
# minibatch steps, long enough that every optimizer passes its best validation NLL (the
# t-momentum ones get there about 2x later than Adam), and evaluate the best parameters.
PAPER_STEPS = 20_000
# The decisive preset's training length per task (short names; others: PAPER_STEPS), from the
# convergence check (docs/experiments.md, "Training length"): on qbchain 60 000 steps change no
# difference significantly, so it keeps 20 000; on D'Claw the amateur mixes are still fitting at
# 20 000 steps and the verdicts on falling with amateur data change by 60 000 (every arm then
# 97-100 %), so D'Claw trains 60 000. The same length for every optimizer of a task.
DECISIVE_STEPS = {"dclaw": 60_000}
# The decisive preset (experiments.study): a pilot of this many models per arm sizes the rest;
# at least this many evaluation runs per model.
DECISIVE_PILOT = 32
DECISIVE_MIN_RUNS = 10


class V2Sizes(NamedTuple):
    """The v2 preset's sizes (docs/results/v2/PLAN.md fixes them; no pilot sizes anything)."""

    dataset_seeds: tuple[int, ...]  # the replicates' generator seeds (0: the earlier studies')
    runs: int  # fresh evaluation starts per model
    models: int  # per replicate, of the primary arms
    exploratory_models: int  # per replicate, of the exploratory arms (each spec names them)


# docs/results/v2/PLAN.md: 16 replicates (seeds 900+ are the calibration's), 50 fresh starts per
# model, 24 models per primary arm and replicate, 8 per exploratory arm; a primary family of 8
# claims under Holm.
V2 = V2Sizes(tuple(range(1, 17)), 50, 24, 8)
V2_PRIMARY_FAMILY = 8
# Each task's training steps and env config for the v2 preset, written by the calibration:
# {"<task>": {"steps": int, "env_config": {...}}, ...}.
V2_CALIBRATION = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                              "docs", "results", "v2", "calibration.json")


def v2_calibration(task: str, path: str | None = None) -> tuple[int, dict]:
    """``(steps, env_config)`` of ``task`` from the v2 calibration file (:data:`V2_CALIBRATION`);
    a missing file or entry is a one-line ``ValueError``."""
    path = V2_CALIBRATION if path is None else path
    if not os.path.exists(path):
        raise ValueError(f"the v2 preset takes each task's training steps and env config from "
                         f"{path}, which does not exist: run the calibration first")
    try:
        with open(path) as f:
            entry = json.load(f)[task]
        steps, env_config = entry["steps"], entry["env_config"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: no steps and env_config for {task!r} ({type(err).__name__}: "
                         f"{err})") from None
    if not _positive_int(steps) or not isinstance(env_config, dict):
        raise ValueError(f"{path}: {task!r} needs a positive int steps and an env_config object, "
                         f"got {steps!r}, {env_config!r}")
    # JSON has no tuples: ranges come back as the tuples the env configs (and the registry) use.
    return steps, {k: tuple(v) if isinstance(v, list) else v for k, v in env_config.items()}


def calibrated_env(task: str) -> dict:
    """The env config the task's experiments use: its ``envs.tasks`` entry's
    ``calibrated_env_config``, fixed by the calibration pilot with plain Adam only
    (docs/results/calibration_pilot/; qbchain's cube at its nominal pose, D'Claw's default
    randomization).
    Read lazily: importing this module stays free of JAX and MuJoCo."""
    # envs (MuJoCo, Brax) with JAX: 7.9 s on a 2-core CPU; this module imports without it
    from envs.tasks import get

    return dict(get(task).calibrated_env_config)


@dataclasses.dataclass(frozen=True)
class Mix:
    """A training set: the first ``n_expert`` training-expert and ``n_amateur`` amateur episodes.

    Two optional fields make a dose-response mix (``experiments.dose``), a third sparse glitches
    (``experiments.regime``):

    * ``amateur_share``: the amateur share of the training pairs, in (0, 1). ``n_amateur`` is then
      the pool the amateur pairs come from: whole amateur episodes in index order, the last one
      cut to the exact pair count (:func:`experiments.dose.meet_share`).
    * ``skill``: the amateur severity of this mix's dataset (``envs.demos.GeneratorConfig.skill``,
      0 = the expert, 1 = very poor); ``None`` takes the experiment's dataset as it is.
    * ``glitch``: the share ``f`` of the training pairs, in (0, 1), whose action is replaced by a
      draw uniform over the dataset's action box (``atmom.bc.data.glitch``, flagged in
      ``deviation``), after the amateur share's cut; ``None``: no glitches.
    """

    n_expert: int
    n_amateur: int
    amateur_share: float | None = None
    skill: float | None = None
    glitch: float | None = None

    def __post_init__(self):
        for name in ("n_expert", "n_amateur"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"Mix.{name} must be a non-negative int, got {v!r}")
        if self.n_expert + self.n_amateur == 0:
            raise ValueError("a Mix needs at least one episode")
        share = self.amateur_share
        if share is not None:
            if isinstance(share, bool) or not isinstance(share, int | float) or not 0 < share < 1:
                raise ValueError(f"Mix.amateur_share must be a number in (0, 1), got {share!r}")
            if self.n_expert == 0 or self.n_amateur == 0:
                raise ValueError("a Mix with amateur_share needs expert episodes and an amateur "
                                 f"pool, got {self.n_expert} expert, {self.n_amateur} amateur")
        skill = self.skill
        if skill is not None and (isinstance(skill, bool) or not isinstance(skill, int | float)
                                  or not 0 <= skill <= 1):
            raise ValueError(f"Mix.skill must be a number in [0, 1], got {skill!r}")
        glitch = self.glitch
        if glitch is not None and (isinstance(glitch, bool) or not isinstance(glitch, int | float)
                                   or not 0 < glitch < 1):
            raise ValueError(f"Mix.glitch must be a number in (0, 1) (None: no glitches), "
                             f"got {glitch!r}")

    @property
    def label(self) -> str:
        """``15E+34A``; a dose mix ``15E+25%A``, with its own skill ``15E+25%A@skill0.5``; with
        glitches ``15E+0A+2%G``."""
        amateur = (f"{self.n_amateur}A" if self.amateur_share is None
                   else f"{100 * self.amateur_share:g}%A")
        skill = "" if self.skill is None else f"@skill{self.skill:g}"
        glitch = "" if self.glitch is None else f"+{100 * self.glitch:g}%G"
        return f"{self.n_expert}E+{amateur}{skill}{glitch}"


def _positive_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v > 0


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """One experiment: which mixes, which rows, how many models and runs, how to train.

    Attributes:
      name: the experiment name; results go to ``<out>/<name>.json``, ``<out>/figures/<name>.png``
        and, row by row, ``<out>/<name>/rows/``.
      task: a registered task's short name (``envs.tasks``: ``qbchain``, ``dclaw``).
      preset: ``quick``, ``paper`` or ``decisive`` (recorded; the numbers below are what counts).
      mixes: dataset mixes to train on.
      optimizers: the experiment's own rows (keys of ``experiments.rows.PAPER_ROWS``), which its
        claims compare.
      extra_optimizers: further plain-BC rows after the own ones: keys of
        ``experiments.rows.EXTRA_ROWS`` or any optimizer registry name. No claim refers to them.
      methods: ``("bc",)``, or ``("bc", "bcnd")`` for a further row per mix trained with BCND
        (``atmom.bc.bcnd``, plain Adam, ``bcnd_rounds`` rounds), keyed ``"bcnd"``.
      bcnd_rounds: BCND's rounds (round 0 is plain BC).
      devices: split the seeds of training and the models of evaluation over the first ``devices``
        JAX devices (``atmom.bc.sharding.seed_mesh``); 1 runs everything on the default device.
      seeds: models per (mix, row); training seeds are ``1..seeds``.
      runs: evaluation runs per model; evaluation seeds are ``1..runs``.
      steps: training steps (minibatch updates).
      batch_size: minibatch size (the paper: 32).
      learning_rate: of every row alike (nothing is tuned per optimizer).
      obs_noise: eta, the state-noise augmentation of training (the task's ``obs_noise`` in the
        paper's figures).
      dataset: how the demo dataset is generated (``envs.demos.GeneratorConfig``).
      budget: evaluation steps per run; ``None`` takes the env's episode length.
      params: evaluate the ``"best"`` parameters by expert validation NLL (the default: the same
        model-selection rule for every optimizer) or the ``"final"`` ones.
      fixed_pairs: tile every mix's training pairs to this many rows (``experiments.training.
        tile_pairs``) so all mixes of a task share one compiled training program; ``None`` trains
        on the exact mix.
      record_dof: keep the t-momentum rows' per-leaf dof traces (the dof figure and its claims).
      dof_records: how many dof records over training (with ``record_dof``).
      impl: MJX implementation of the evaluation envs, ``"jax"`` or ``"warp"`` (MuJoCo Warp).
      deterministic: XLA was asked for deterministic GPU kernels and highest matmul precision
        (``experiments.cli.make_deterministic``); recorded, and part of every row's fingerprint.
      grad_kernel: ``"cpu"`` trains every row through the trainer's plug-in step with
        ``atmom_cpu.make_step`` (the hand-fused C++ loss-and-gradient kernel, optax's update: for
        a study on a CPU); ``"cpu_step"`` the rows of Adam, t-Adam and At-Adam with the kernel
        that also applies their update (faster still) and the other rows with ``"cpu"``;
        ``None`` (the default) with XLA's autodiff. The kernels' numbers equal XLA's to float32
        rounding, not bit for bit, so a row's kernel is part of its fingerprint when set.
      pad_models: ``"pow2"`` trains and evaluates a chunk of ``n`` models as the next power of two
        (at least 32) with further seeds whose models are then dropped, so chunks of other sizes
        reuse one compiled training loop and rollout (on a GPU each new size costs seconds to a
        minute of compilation and the padded models little); ``"auto"`` (the default) pads on
        a GPU or TPU and not on a CPU, where every padded model costs its full training time;
        ``"off"`` never. Like ``devices`` not part of a row's fingerprint: the kept models are
        the same seeds' models, equal to an unpadded run's up to float rounding.
      out: result folder.
      video: render this model index's first evaluation run of every condition (``None``: none).
      dataset_seeds: the generator seeds of the dataset replicates (``None``: ``dataset.seed``
        alone); every (mix, row) trains its models on each, the same seeds ``1..M`` on every
        one, and ``dataset`` is then replicate 0's generator (its seed the first of these).
      starts: ``"shared"`` evaluates every model on the runs' seeds ``1..runs``; ``"fresh"`` each
        model of replicate ``d`` and seed ``i`` on its own starts
        (``atmom.bc.evaluate.fresh_keys(..., dataset=dataset_seeds[d])``).
      row_seeds: ``((row key, models), ...)``: rows that train fewer (or more) models than
        ``seeds`` (e.g. exploratory arms); a key ``"<mix label>/<row key>"`` sets one arm's
        count, which wins over its row's.
      compact_datasets: datasets this run generates leave out the pairs' simulator states, next
        observations and rewards, and are gzip-compressed (``envs.demos.write_dataset``); the
        training pairs are the same. Not part of a row's fingerprint.

    With several replicates or fresh starts (:attr:`hierarchical`) a claim's interval is
    estimated over datasets, paired models and starts (``atmom.bc.stats.hierarchical_comparison``);
    every missing arm and replicate trains in a few calls of one program and evaluates in chunks
    (``experiments.pool``), which supports the built-in step on one device and plain BC only.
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
    learning_rate: float = rowtable.DEFAULT_LEARNING_RATE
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
    impl: str = "jax"
    deterministic: bool = False
    grad_kernel: str | None = None
    pad_models: str = "auto"
    dataset_seeds: tuple[int, ...] | None = None
    starts: str = "shared"
    row_seeds: tuple[tuple[str, int], ...] = ()
    compact_datasets: bool = False

    def __post_init__(self):
        # envs (MuJoCo, Brax) with JAX: 7.9 s on a 2-core CPU; this module imports without it
        from envs.demos import GeneratorConfig, task_name
        from envs.tasks import ALIASES

        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; known: {', '.join(PRESETS)}")
        if self.task not in ALIASES:
            raise ValueError(f"unknown task {self.task!r}; known: {', '.join(ALIASES)}")
        if not isinstance(self.dataset, GeneratorConfig):
            raise ValueError("dataset must be an envs.demos.GeneratorConfig")
        if task_name(self.task) != self.dataset.task:
            raise ValueError(f"task {self.task!r} but dataset is for {self.dataset.task!r}")
        for name in ("mixes", "optimizers", "extra_optimizers", "methods"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if not self.mixes or not self.optimizers:
            raise ValueError("an experiment needs at least one mix and one optimizer")
        labels = [m.label for m in self.mixes]
        if len(set(labels)) != len(labels):
            raise ValueError(f"a mix is listed twice: {', '.join(labels)}")
        for o in self.optimizers:
            if o.split(rowtable.LR_SEP)[0] not in rowtable.PAPER_ROWS:
                raise ValueError(f"unknown optimizer {o!r}; known: "
                                 f"{', '.join(rowtable.PAPER_ROWS)} (or <row>@lr<rate>)")
            rowtable.get(o)
        for o in self.extra_optimizers:
            if o not in rowtable.row_names():
                raise ValueError(f"unknown extra optimizer {o!r}; known: "
                                 f"{', '.join(rowtable.row_names())}")
        keys = [*self.optimizers, *self.extra_optimizers]
        if len(set(keys)) != len(keys):
            raise ValueError(f"an optimizer is listed twice in optimizers + extra_optimizers: "
                             f"{', '.join(keys)}")
        for m in self.methods:
            if m not in METHODS:
                raise ValueError(f"unknown method {m!r}; known: {', '.join(METHODS)}")
        if "bc" not in self.methods or len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods must hold 'bc' (the optimizers' rows, which the claims "
                             f"compare) and no repeats, got {', '.join(self.methods)}")
        self._check_dataset()
        self._check_replicates()
        for name in ("seeds", "runs", "steps", "batch_size", "dof_records", "bcnd_rounds",
                     "devices"):
            v = getattr(self, name)
            if not _positive_int(v):
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        for name, v in (("obs_noise", self.obs_noise), ("learning_rate", self.learning_rate)):
            if isinstance(v, bool) or not (isinstance(v, int | float) and 0 <= v < math.inf):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.learning_rate <= 0:
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate!r}")
        if self.budget is not None and not _positive_int(self.budget):
            raise ValueError(f"budget must be a positive int or None, got {self.budget!r}")
        if self.fixed_pairs is not None and not _positive_int(self.fixed_pairs):
            raise ValueError(f"fixed_pairs must be a positive int or None, got {self.fixed_pairs}")
        if self.params not in ("final", "best"):
            raise ValueError(f"params must be 'final' or 'best', got {self.params!r}")
        if self.impl not in IMPLS:
            raise ValueError(f"impl must be one of {', '.join(IMPLS)}, got {self.impl!r}")
        if not isinstance(self.deterministic, bool):
            raise ValueError(f"deterministic must be a bool, got {self.deterministic!r}")
        if self.pad_models not in PAD_MODELS:
            raise ValueError(f"pad_models must be one of {', '.join(PAD_MODELS)}, "
                             f"got {self.pad_models!r}")
        if self.grad_kernel not in GRAD_KERNELS:
            raise ValueError(f"grad_kernel must be one of {GRAD_KERNELS}, got {self.grad_kernel!r}")
        if self.grad_kernel is not None and self.devices > 1:
            raise ValueError(f"grad_kernel={self.grad_kernel!r} trains on one device: leave "
                             "devices at 1")
        if self.video is not None and not 0 <= self.video < self.seeds:
            raise ValueError(f"--video model index {self.video} not in [0, {self.seeds})")
        if self.devices > 1:
            import jax  # JAX: 2.6 s on a 2-core CPU; this module imports without it

            if self.devices > jax.device_count():
                raise ValueError(f"devices={self.devices} but JAX sees {jax.device_count()} "
                                 f"({jax.default_backend()})")

    def _check_dataset(self) -> None:
        n_train = self.dataset.n_expert - self.dataset.n_valid
        if self.dataset.n_valid == 0:
            raise ValueError("the dataset needs validation expert episodes (n_valid > 0)")
        for m in self.mixes:
            if m.n_expert > n_train or m.n_amateur > self.dataset.n_amateur:
                raise ValueError(
                    f"mix {m.label} needs more episodes than the dataset has "
                    f"({n_train} training expert, {self.dataset.n_amateur} amateur)"
                )

    def _check_replicates(self) -> None:
        seeds = self.dataset_seeds
        if seeds is None:
            object.__setattr__(self, "dataset_seeds", (self.dataset.seed,))
        else:
            seeds = tuple(seeds)
            if not seeds or len(set(seeds)) != len(seeds) or not all(
                    isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds):
                raise ValueError(f"dataset_seeds must be distinct non-negative ints, got {seeds!r}")
            object.__setattr__(self, "dataset_seeds", seeds)
            if self.dataset.seed != seeds[0]:
                object.__setattr__(self, "dataset", dataclasses.replace(self.dataset,
                                                                        seed=seeds[0]))
        if self.starts not in STARTS:
            raise ValueError(f"starts must be one of {', '.join(STARTS)}, got {self.starts!r}")
        pairs = tuple(tuple(p) for p in self.row_seeds)
        object.__setattr__(self, "row_seeds", pairs)
        keys = [k for k, _ in pairs]
        if len(set(keys)) != len(keys) or not all(_positive_int(n) for _, n in pairs):
            raise ValueError(f"row_seeds must give each row once a positive model count, "
                             f"got {pairs!r}")
        labels = {m.label for m in self.mixes}
        unknown = {k for k in keys if k.rpartition("/")[2] not in
                   {*self.optimizers, *self.extra_optimizers} or
                   ("/" in k and k.rpartition("/")[0] not in labels)}
        if unknown:
            raise ValueError(f"row_seeds names arms this experiment does not train: "
                             f"{', '.join(sorted(unknown))}")
        if self.hierarchical:
            why = ("devices > 1" if self.devices > 1 else
                   f"grad_kernel={self.grad_kernel!r}" if self.grad_kernel is not None else
                   "a BCND row" if "bcnd" in self.methods else None)
            if why:
                raise ValueError(f"dataset replicates and fresh starts train plain BC with the "
                                 f"built-in step on one device: not with {why}")

    @property
    def hierarchical(self) -> bool:
        """Several dataset replicates or fresh starts: claims over datasets, models, starts."""
        return len(self.dataset_seeds) > 1 or self.starts == "fresh"

    def models(self, row_key: str, mix: int | None = None) -> int:
        """Models per replicate of row ``row_key`` (on mix index ``mix``): ``row_seeds``' count
        of the arm, else of the row, else ``seeds``."""
        counts = dict(self.row_seeds)
        arm = None if mix is None else counts.get(f"{self.mixes[mix].label}/{row_key}")
        return arm if arm is not None else counts.get(row_key, self.seeds)

    def replicate_dataset(self, replicate: int = 0):
        """The generator of dataset replicate ``replicate``: ``dataset`` with its seed."""
        if not replicate:
            return self.dataset
        return dataclasses.replace(self.dataset, seed=self.dataset_seeds[replicate])

    def mix_dataset(self, i: int, replicate: int = 0):
        """The dataset mix ``i`` is drawn from on replicate ``replicate``: that replicate's
        (:meth:`replicate_dataset`), at the mix's own skill if set."""
        base = self.replicate_dataset(replicate)
        skill = self.mixes[i].skill
        if skill is None or skill == base.skill:
            return base
        return dataclasses.replace(base, skill=float(skill))

    @property
    def rows(self) -> tuple[rowtable.Row, ...]:
        """Every trained row per mix, in figure and table order: own, extra, then BCND."""
        out = [rowtable.get(k) for k in (*self.optimizers, *self.extra_optimizers)]
        if "bcnd" in self.methods:
            out.append(rowtable.BCND)
        return tuple(out)

    @property
    def training_seeds(self) -> list[int]:
        return list(range(1, self.seeds + 1))

    @property
    def eval_seeds(self) -> list[int]:
        return list(range(1, self.runs + 1))

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["mixes"] = [{"n_expert": m.n_expert, "n_amateur": m.n_amateur, "label": m.label,
                       **({} if m.amateur_share is None else {"amateur_share": m.amateur_share}),
                       **({} if m.skill is None else {"skill": m.skill}),
                       **({} if m.glitch is None else {"glitch": m.glitch})}
                      for m in self.mixes]
        for name in ("optimizers", "extra_optimizers", "methods"):
            d[name] = list(d[name])
        d["dataset"] = self.dataset.to_dict()
        d["dataset_seeds"] = list(self.dataset_seeds)
        d["row_seeds"] = dict(self.row_seeds)
        return d


def condition_key(mix_label: str, row: str) -> str:
    return f"{mix_label}/{row}"
