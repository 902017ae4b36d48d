"""The paper's experiments shrunk to pipeline checks that run in minutes on a CPU.

``config(experiment, out)`` is the experiment's quick config on a tiny dataset (:data:`DATASETS`:
3 expert episodes, one of them held out for validation, and 2 amateur ones, rolled out 8 at a
time), with as many mixes as the experiment has, scaled to that dataset (so its claims still
apply), 2 models x 2 evaluation runs of 20 training steps, and fewer rows where the experiment
compares many (each row costs a compilation). Its numbers say nothing about the optimizers; it
shows that demos, training, evaluation, claims, result files and figures work end to end.

The tests' end-to-end experiments run these, and so does notebook 03 when it finds no results:
with the same configs, a folder of stored rows from one serves the other (a rerun loads rows).
"""

from __future__ import annotations

import dataclasses

from envs.demos import GeneratorConfig
from experiments import NAMES
from experiments.config import ExperimentConfig, Mix
from experiments.specs import SPECS

# Each experiment's mixes on the tiny dataset (2 training experts, up to 2 amateurs): the same
# number of mixes in the same order as the experiment's own, so its claims (mix indices) apply.
MIXES = {
    "qbchain_mix": (Mix(2, 2),),
    "qbchain_amateur_advantage": (Mix(2, 0), Mix(2, 1), Mix(2, 2)),
    "qbchain_clean": (Mix(2, 0),),
    "qbchain_dof": (Mix(2, 2), Mix(2, 0)),
    "dclaw_mix": (Mix(2, 0), Mix(2, 1), Mix(2, 2)),
    "dclaw_amateur_only": (Mix(0, 1), Mix(0, 2), Mix(2, 2)),
}
# One dataset per task of these experiments; 8 episodes per compiled rollout, as
# tests/test_demos.py and the notebooks roll them out, so one compiled rollout per task serves
# them all.
DATASETS = {
    task: GeneratorConfig(task, n_expert=3, n_valid=1, n_amateur=2, seed=0, batch_size=8,
                          keep_failed=True)
    for task in dict.fromkeys(SPECS[name].task for name in MIXES)
}
# Evaluation steps per run where the task's budget is long: D'Claw's 200-step episodes cut to 10
# (evaluating, not success, is what is checked); other tasks keep their budget.
BUDGETS = {"dclaw": 10}
# Fewer rows where the experiment compares many: Adam against the paper's central At-Adam.
ROWS = {
    "qbchain_mix": ("adam", "at_adam_0.999"),
    "qbchain_amateur_advantage": ("adam", "at_adam_0.999"),
    "dclaw_mix": ("adam", "at_adam_0.999"),
}


def config(experiment: str, out: str, /, **overrides) -> ExperimentConfig:
    """Experiment ``experiment``'s tiny config writing to ``out``, then ``overrides`` (any
    field, ``name`` included: another name keeps its rows and result apart)."""
    if experiment not in MIXES:
        raise ValueError(f"no tiny version of {experiment!r}; there is one of "
                         f"{', '.join(NAMES)}")
    base = SPECS[experiment].config("quick")
    fields = dict(
        mixes=MIXES[experiment], dataset=DATASETS[base.task], seeds=2, runs=2, steps=20,
        batch_size=8, fixed_pairs=1024, dof_records=10, out=out, budget=BUDGETS.get(base.task),
    )
    if experiment in ROWS:
        fields["optimizers"] = ROWS[experiment]
    return dataclasses.replace(base, **{**fields, **overrides})
