"""The paper's experiments as data: one :class:`ExperimentSpec` per figure, with its claims.

A spec names the task, the training mixes, the experiment's own rows, the paper's model and run
counts, eta and the claims the figure supports, each quoted with its line numbers in the paper's
source (at_momentum_iros2021.tex, Section IV). ``spec.config(preset)`` is its
:class:`~experiments.config.ExperimentConfig`; ``python -m experiments.<name>`` runs it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from experiments import config as cfglib
from experiments import dose
from experiments import rows as rowtable
from experiments.claims import Claim
from experiments.config import ExperimentConfig, Mix

PAPER_FOUR = ("adam", "t_adam", "at_adam_0.9", "at_adam_0.999")
THREE = ("adam", "t_adam", "at_adam_0.999")


@dataclasses.dataclass(frozen=True)
class ExperimentSpec:
    """One experiment: what it trains under the paper's preset, and what it claims.

    ``mixes`` are the paper's; ``quick_mixes`` (if given) replace them in the quick preset.
    ``obs_noise`` is eta; ``None`` takes the task's (``envs.tasks``: the paper's).
    ``fields`` are further :class:`ExperimentConfig` fields (e.g. ``record_dof``);
    ``dataset_fields`` further :class:`envs.demos.GeneratorConfig` fields of its dataset (e.g. a
    larger amateur pool).
    """

    name: str
    title: str
    description: str
    task: str
    mixes: tuple[Mix, ...]
    rows: tuple[str, ...]
    paper_seeds: int
    paper_runs: int
    obs_noise: float | None
    claims: tuple[Claim, ...] = ()
    quick_mixes: tuple[Mix, ...] | None = None
    fields: tuple[tuple[str, object], ...] = ()
    dataset_fields: tuple[tuple[str, object], ...] = ()
    # The v2 preset's exploratory arms, trained with fewer models: row keys, or
    # "<mix label>/<row key>" for one arm (experiments.config.ExperimentConfig.row_seeds).
    exploratory: tuple[str, ...] = ()

    def config(self, preset: str = "quick", **overrides) -> ExperimentConfig:
        """The experiment's config under ``preset``, then the caller's ``overrides`` (any field).

        ``quick``: :data:`experiments.config.QUICK`'s counts; ``paper``: the paper's models and
        runs; ``decisive``: a pilot of ``DECISIVE_PILOT`` models with at least
        ``DECISIVE_MIN_RUNS`` runs each (``experiments.study`` sizes the rest); ``v2``:
        :data:`experiments.config.V2`'s replicates, fresh starts and models, the training steps
        and env config of the v2 calibration file (:func:`experiments.config.v2_calibration`).
        """
        # envs (MuJoCo, Brax) with JAX: 7.9 s on a 2-core CPU; this module imports without it
        from envs.demos import GeneratorConfig
        from envs.tasks import get as get_task

        if preset not in cfglib.PRESETS:
            raise ValueError(f"unknown preset {preset!r}; known: {', '.join(cfglib.PRESETS)}")
        quick, v2, v2_steps = cfglib.QUICK, {}, None
        env_config = cfglib.calibrated_env(self.task)
        if preset == "v2":
            v2_steps, env_config = cfglib.v2_calibration(self.task)
            sizes = cfglib.V2
            # Every row config trains one model count (its primary or exploratory size), so
            # padding would add no program but cost a third more models: off.
            v2 = {"dataset_seeds": sizes.dataset_seeds, "starts": "fresh",
                  "compact_datasets": True, "pad_models": "off",
                  "row_seeds": tuple((k, sizes.exploratory_models) for k in self.exploratory)}
        seeds, runs, steps = {
            "quick": (quick.seeds, quick.runs, quick.steps),
            "paper": (self.paper_seeds, self.paper_runs, cfglib.PAPER_STEPS),
            "decisive": (cfglib.DECISIVE_PILOT, max(self.paper_runs, cfglib.DECISIVE_MIN_RUNS),
                         cfglib.DECISIVE_STEPS.get(self.task, cfglib.PAPER_STEPS)),
            "v2": (cfglib.V2.models, cfglib.V2.runs, v2_steps),
        }[preset]
        eta = get_task(self.task).obs_noise if self.obs_noise is None else self.obs_noise
        mixes = self.quick_mixes if preset == "quick" and self.quick_mixes else self.mixes
        cfg = ExperimentConfig(
            name=self.name, task=self.task, preset=preset, mixes=mixes, optimizers=self.rows,
            seeds=seeds, runs=runs, steps=steps, batch_size=32, obs_noise=eta,
            # The paper's dataset sizes in every preset: one file per task serves all experiments.
            dataset=GeneratorConfig(self.task, seed=0, env_config=env_config,
                                    **dict(self.dataset_fields)),
            **dict(self.fields), **v2,
        )
        return dataclasses.replace(cfg, **overrides)

    def claims_for(self, cfg: ExperimentConfig) -> list[Claim]:
        """The claims that apply to ``cfg``: those whose rows it trains and whose mixes it has
        (a negative mix index counts from its last mix), with the rows' labels (``{a}``,
        ``{b}``, from :mod:`experiments.rows`) and mix labels (``{mix_a}``, ``{mix_b}``) filled
        into the text."""
        out = []
        n = len(cfg.mixes)
        for c in self.claims:
            arms = c.arms()
            if any(row not in cfg.optimizers for _, row in arms):
                continue
            if any(not -n <= i < n for i, _ in arms):
                continue
            labels = {}
            for k, (i, row) in zip("ab", arms, strict=False):
                labels[k], labels[f"mix_{k}"] = rowtable.label(row), cfg.mixes[i].label
            out.append(dataclasses.replace(c.resolved(n), text=c.text.format(**labels)))
        return out

    def run(self, cfg: ExperimentConfig, *, title: str | None = None, progress: bool = True,
            cache=None, force: bool = False) -> dict:
        """Train, evaluate and judge ``cfg`` with this experiment's claims (those that apply to
        it) under its title (or ``title``): :func:`experiments.runner.run`, resumable per row.
        Returns the payload written to ``<out>/<name>.json``."""
        from experiments import runner  # JAX: 2.6 s on a 2-core CPU; this module imports without it

        return runner.run(cfg, self.claims_for(cfg), title=self.title if title is None else title,
                          progress=progress, cache=cache, force=force)

    def main(self, argv: Sequence[str] | None = None) -> int:
        from experiments import cli  # JAX: 2.6 s on a 2-core CPU; this module imports without it

        return cli.experiment_main(self, argv)

    def module_api(self) -> tuple:
        """``(NAME, TITLE, config, claims, main)``: what each ``experiments.<name>`` module
        exposes, so that a module is its docstring and one line."""
        return self.name, self.title, self.config, self.claims_for, self.main


def _secondary(claim: Claim) -> list[Claim]:
    """The same comparison on the secondary metrics: the success flag at the last step, and
    offline, validation NLL and mean-action MSE on the held-out expert pairs."""
    return [dataclasses.replace(claim, text=f"{claim.text} [{metric}]", metric=metric,
                                family="secondary", central=False)
            for metric in ("success_last_step", "val_nll", "action_mse")]


def _mixed_claims() -> tuple[Claim, ...]:
    central = Claim("{mix_a}: {a} > {b}", (0, "at_adam_0.999"), (0, "adam"),
                    paper_lines="309", central=True)
    return (central,
            Claim("{mix_a}: {a} > {b}", (0, "t_adam"), (0, "adam"), paper_lines="309"),
            Claim("{mix_a}: {a} > {b}", (0, "at_adam_0.9"), (0, "adam"),
                  paper_lines="309"),
            *_secondary(central))


def _advantage_claims() -> tuple[Claim, ...]:
    return (
        Claim("{a} gains from amateur data: {mix_a} > {mix_b}",
              (-1, "at_adam_0.999"), (0, "at_adam_0.999"), paper_lines="311", central=True),
        Claim("{a} gains from amateur data: {mix_a} > {mix_b}", (-1, "t_adam"), (0, "t_adam"),
              paper_lines="311"),
    )


def _clean_claims() -> tuple[Claim, ...]:
    central = Claim("clean data, η=0: {a} > {b}", (0, "at_adam_0.999"), (0, "adam"),
                    paper_lines="322", central=True)
    return (
        Claim("clean data, η=0: {a} > {b}", (0, "adam"), (0, "t_adam"), paper_lines="320"),
        central,
        Claim("clean data, η=0: {a} > {b}", (0, "at_adam_0.999"), (0, "t_adam"),
              paper_lines="322"),
        *_secondary(central),
    )


def _dof_claims() -> tuple[Claim, ...]:
    return (
        Claim("{mix_a}: {a}'s median k > 1", (0, "at_adam_0.999"), None,
              metric="median_k", reference=1.0, paper_lines="322", central=True),
        Claim("control, clean data {mix_a}: {a}'s median k > 1",
              (1, "at_adam_0.999"), None, metric="median_k", reference=1.0, paper_lines="322",
              family="secondary"),
    )


def _dclaw_mix_claims() -> tuple[Claim, ...]:
    return (
        Claim("{a} holds with half the amateur data: {mix_a} ≈ {mix_b}",
              (1, "at_adam_0.999"), (0, "at_adam_0.999"), kind="equivalent", paper_lines="353",
              central=True),
        Claim("{a} deteriorates with all amateur data: {mix_a} > {mix_b}",
              (0, "at_adam_0.999"), (2, "at_adam_0.999"), paper_lines="353", central=True),
        Claim("{a} falls with amateur data: {mix_a} > {mix_b}", (0, "adam"), (2, "adam"),
              paper_lines="352"),
        Claim("{a} falls with amateur data: {mix_a} > {mix_b}", (0, "at_adam_0.9"),
              (2, "at_adam_0.9"), paper_lines="352"),
        Claim("{a} rises with amateur data: {mix_a} > {mix_b}", (2, "t_adam"), (0, "t_adam"),
              paper_lines="354"),
    )


def _dclaw_amateur_claims() -> tuple[Claim, ...]:
    central = Claim("amateur data only, {mix_a}: {a} > {b}", (1, "at_adam_0.999"),
                    (1, "adam"), paper_lines="364", central=True)
    return (
        central,
        Claim("amateur data only, {mix_a}: {a} > {b}", (1, "at_adam_0.999"),
              (1, "t_adam"), paper_lines="364"),
        Claim("{a} on amateur data only does better: {mix_a} > {mix_b}",
              (1, "at_adam_0.999"), (2, "at_adam_0.999"), paper_lines="365", central=True),
        *_secondary(central),
    )


# The learning-rate sensitivity experiments: the paper's four rows at three rates, one mix per task.
LEARNING_RATES = (3e-4, 1e-3, 3e-3)


def _lr_rows() -> tuple[str, ...]:
    return tuple(rowtable.with_learning_rate(r, lr) for lr in LEARNING_RATES for r in PAPER_FOUR)


def _lr_claims() -> tuple[Claim, ...]:
    # Not the paper's: whether its central comparison on mixed data depends on the one learning
    # rate (1e-3) every row trains with elsewhere.
    return tuple(
        Claim("{mix_a}: {a} > {b}",
              (0, rowtable.with_learning_rate("at_adam_0.999", lr)),
              (0, rowtable.with_learning_rate("adam", lr)),
              family="secondary")
        for lr in LEARNING_RATES)


def _dose_spec(task: str, name: str, paper_seeds: int, paper_runs: int) -> ExperimentSpec:
    # Exploratory (no claims): the paper states nothing testable about a share of amateur pairs at
    # a controlled skill (docs/experiments.md, "Dose-response"). The paper's four rows, then
    # AdaTerm, the oracle and BCND on the same data, seeds and evaluation.
    n, pool = dose.N_EXPERT[task], dose.N_AMATEUR_POOL[task]
    shares = "/".join(f"{100 * p:g}" for p in (0.0, *dose.SHARES))
    skills = "/".join(f"{k:g}" for k in dose.SKILLS)
    return ExperimentSpec(
        f"{task}_dose", f"{name}, dose-response: {n} expert demos + amateur pairs at "
        f"{shares} % x skill {skills}",
        f"{task}, dose-response (exploratory): {n} expert episodes, amateur pairs making up "
        f"{shares} % of the training pairs at amateur skill (severity) {skills}.",
        task, dose.mixes(task), PAPER_FOUR, paper_seeds, paper_runs,
        None,  # the task's eta, the paper's in its figures
        fields=(("extra_optimizers", ("adaterm", rowtable.ORACLE.key)),
                ("methods", ("bc", "bcnd"))),
        dataset_fields=(("n_amateur", pool),))


SPECS: dict[str, ExperimentSpec] = {s.name: s for s in (
    ExperimentSpec(
        "qbchain_mix", "qbchain pick-and-drop, 36 expert + 34 amateur demos (eta = 0.03)",
        "qbchain, mixed dataset: 36 expert + 34 amateur episodes, eta = 0.03 (Fig. sr1).",
        "qbchain", (Mix(36, 34),), PAPER_FOUR, 10, 10, 0.03, _mixed_claims()),
    ExperimentSpec(
        "qbchain_amateur_advantage",
        "qbchain pick-and-drop, 15 expert + n amateur demos (eta = 0.03)",
        "qbchain, amateur advantage: 15 expert episodes plus 0..34 amateur ones (Fig. sr2).",
        "qbchain", tuple(Mix(15, n) for n in (0, 8, 17, 25, 34)), THREE, 5, 5, 0.03,
        _advantage_claims(), quick_mixes=tuple(Mix(15, n) for n in (0, 17, 34))),
    ExperimentSpec(
        "qbchain_clean", "qbchain pick-and-drop, 36 expert demos only (eta = 0)",
        "qbchain, clean data: 36 expert episodes only, eta = 0 (Fig. sr3).",
        "qbchain", (Mix(36, 0),), THREE, 5, 5, 0.0, _clean_claims()),
    ExperimentSpec(
        "qbchain_dof", "qbchain, At-Adam λ=0.999's dof factor k (eta = 0.03)",
        "qbchain, At-Adam's degrees of freedom: the median over seeds of every leaf's k "
        "(Fig. kdofs), on the mixed and, as a control, the clean expert set.",
        "qbchain", (Mix(36, 34), Mix(36, 0)), ("at_adam_0.999",), 5, 5, 0.03, _dof_claims(),
        fields=(("record_dof", True),)),
    ExperimentSpec(
        "dclaw_mix", "D'Claw turn, 10 expert + n amateur demos",
        "D'Claw valve turning: 10 expert episodes plus 0, 7 or 14 amateur ones (Fig. dclaw_sr1).",
        "dclaw", (Mix(10, 0), Mix(10, 7), Mix(10, 14)), PAPER_FOUR, 5, 10, 0.0,
        _dclaw_mix_claims()),
    ExperimentSpec(
        "dclaw_amateur_only", "D'Claw turn, amateur demos only (and 10E+14A for comparison)",
        "D'Claw valve turning from amateur data only: 7 or 14 amateur episodes (Fig. dclaw_sr2), "
        "beside 10 expert + 14 amateur.",
        "dclaw", (Mix(0, 7), Mix(0, 14), Mix(10, 14)), THREE, 5, 10, 0.0,
        _dclaw_amateur_claims()),
    ExperimentSpec(
        "qbchain_lr", "qbchain, 36 expert + 34 amateur demos, learning rates 3e-4, 1e-3, 3e-3",
        "qbchain, learning-rate sensitivity: the paper's four rows at 3e-4, 1e-3 and 3e-3 on "
        "36 expert + 34 amateur episodes, eta = 0.03.",
        "qbchain", (Mix(36, 34),), _lr_rows(), 5, 5, 0.03, _lr_claims()),
    ExperimentSpec(
        "dclaw_lr", "D'Claw turn, 10 expert + 14 amateur demos, learning rates 3e-4, 1e-3, 3e-3",
        "D'Claw, learning-rate sensitivity: the paper's four rows at 3e-4, 1e-3 and 3e-3 on "
        "10 expert + 14 amateur episodes.",
        "dclaw", (Mix(10, 14),), _lr_rows(), 5, 10, 0.0, _lr_claims()),
    # The paper preset's counts are those of the paper's figures with the same expert sets
    # (qbchain Fig. sr2: 5 models x 5 runs; D'Claw Fig. dclaw_sr1: 5 x 10).
    _dose_spec("qbchain", "qbchain pick-and-drop", 5, 5),
    _dose_spec("dclaw", "D'Claw turn", 5, 10),
)}


# ------------------------------------------------------------------------------ the v2 study
# docs/results/v2/PLAN.md: the primary family P1-P8 (Holm over the 8 together, across the three
# experiments: experiments.config.V2_PRIMARY_FAMILY), the rest exploratory (unadjusted, no
# verdict). The paper's unqualified "At-Adam" is both of its versions (lines 219-222). Mix
# indices are into each experiment's own mixes. Run by ``--preset v2`` only.


def _v2_offline(*claims: Claim) -> list[Claim]:
    """The claims' comparisons on the offline metrics, exploratory."""
    return [dataclasses.replace(c, text=f"{c.text} [{m}]", metric=m, family="exploratory",
                                central=False) for c in claims for m in ("val_nll", "action_mse")]


def _v2_qbchain_claims() -> tuple[Claim, ...]:
    # Mixes: 0 = 36E+34A, 1 = 15E+0A, 2 = 15E+34A.
    better, gains = "{mix_a}: {a} > {b}", "{a} gains from amateur data: {mix_a} > {mix_b}"
    p1 = Claim(better, (0, "at_adam_0.999"), (0, "adam"), paper_lines="309", central=True)
    p2 = Claim(better, (0, "at_adam_0.9"), (0, "adam"), paper_lines="309")
    return (p1, p2,
            Claim(gains, (2, "at_adam_0.999"), (1, "at_adam_0.999"), paper_lines="311",
                  central=True),
            Claim(gains, (2, "at_adam_0.9"), (1, "at_adam_0.9"), paper_lines="311"),
            Claim(better, (0, "t_adam"), (0, "adam"), paper_lines="309", family="exploratory"),
            Claim(gains, (2, "t_adam"), (1, "t_adam"), paper_lines="311", family="exploratory"),
            *_v2_offline(p1, p2))


def _v2_clean_claims() -> tuple[Claim, ...]:
    text = "clean data, η=0: {a} > {b}"
    p5 = Claim(text, (0, "at_adam_0.999"), (0, "adam"), paper_lines="322", central=True)
    p6 = Claim(text, (0, "at_adam_0.9"), (0, "adam"), paper_lines="322")
    return (p5, p6,
            Claim(text, (0, "adam"), (0, "t_adam"), paper_lines="320", family="exploratory"),
            Claim(text, (0, "at_adam_0.999"), (0, "t_adam"), paper_lines="322",
                  family="exploratory"),
            Claim(text, (0, "at_adam_0.9"), (0, "t_adam"), paper_lines="322",
                  family="exploratory"),
            *_v2_offline(p5, p6))


def _v2_dclaw_claims() -> tuple[Claim, ...]:
    # Mixes: 0 = 10E+0A, 1 = 10E+7A, 2 = 10E+14A, 3 = 0E+7A, 4 = 0E+14A.
    falls = "{a} falls with amateur data: {mix_a} > {mix_b}"
    only = "amateur data only, {mix_a}: {a} > {b}"
    above = "{a} on amateur data only does better: {mix_a} > {mix_b}"
    return (
        Claim("{a} holds with half the amateur data: {mix_a} ≈ {mix_b}",
              (1, "at_adam_0.999"), (0, "at_adam_0.999"), kind="equivalent", paper_lines="353",
              central=True),
        Claim("{a} deteriorates with all amateur data: {mix_a} > {mix_b}",
              (0, "at_adam_0.999"), (2, "at_adam_0.999"), paper_lines="353", central=True),
        Claim(falls, (0, "adam"), (2, "adam"), paper_lines="352", family="exploratory"),
        Claim(falls, (0, "at_adam_0.9"), (2, "at_adam_0.9"), paper_lines="352",
              family="exploratory"),
        Claim("{a} rises with amateur data: {mix_a} > {mix_b}", (2, "t_adam"), (0, "t_adam"),
              paper_lines="354", family="exploratory"),
        *(Claim(only, (m, row), (m, "t_adam"), paper_lines="364", family="exploratory")
          for m in (3, 4) for row in ("at_adam_0.999", "at_adam_0.9")),
        *(Claim(above, (4, row), (2, row), paper_lines="365", family="exploratory")
          for row in ("at_adam_0.999", "at_adam_0.9")),
    )


V2_SPECS: dict[str, ExperimentSpec] = {s.name: s for s in (
    ExperimentSpec(
        "v2_qbchain", "v2: qbchain pick-and-drop, 36E+34A, 15E+0A and 15E+34A (eta = 0.03)",
        "qbchain, v2 study: the mixed set (Fig. sr1) and the amateur advantage's ends (Fig. sr2) "
        "across dataset replicates, fresh starts per model.",
        "qbchain", (Mix(36, 34), Mix(15, 0), Mix(15, 34)), PAPER_FOUR, 10, 10, 0.03,
        _v2_qbchain_claims(), exploratory=("t_adam", "15E+0A/adam", "15E+34A/adam")),
    ExperimentSpec(
        "v2_qbchain_clean", "v2: qbchain pick-and-drop, 36 expert demos only (eta = 0)",
        "qbchain, v2 study: clean data, eta = 0 (Fig. sr3), across dataset replicates.",
        "qbchain", (Mix(36, 0),), PAPER_FOUR, 5, 5, 0.0, _v2_clean_claims(),
        exploratory=("t_adam",)),
    ExperimentSpec(
        "v2_dclaw", "v2: D'Claw turn, 10E+0A, 10E+7A, 10E+14A, 0E+7A and 0E+14A",
        "D'Claw valve turning, v2 study: the amateur mixes (Fig. dclaw_sr1) and amateur data only "
        "(Fig. dclaw_sr2) across dataset replicates, fresh starts per model.",
        "dclaw", (Mix(10, 0), Mix(10, 7), Mix(10, 14), Mix(0, 7), Mix(0, 14)), PAPER_FOUR, 5, 10,
        0.0, _v2_dclaw_claims(),
        exploratory=("adam", "at_adam_0.9", "t_adam", "0E+7A/at_adam_0.999",
                     "0E+14A/at_adam_0.999")),
)}
SPECS.update(V2_SPECS)
