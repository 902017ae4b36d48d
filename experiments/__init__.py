"""The paper's experiments, one module per figure, and ``experiments.reproduce`` for all of them.

Each experiment is data, an :class:`experiments.specs.ExperimentSpec` (task, mixes, rows, the
paper's counts, claims), and a CLI (``python -m experiments.<name> --preset quick|paper|decisive``)
that generates or reuses the demo datasets, trains every row on every mix (all seeds of a row in
one ``jit(vmap)``), evaluates all models x runs in one batched rollout, stores each row as it is
done (a rerun resumes), and writes ``<out>/<name>.json`` and ``<out>/figures/<name>.png``.
Modules: ``rows`` (the row table), ``config``, ``specs``, ``claims``, ``training``, ``runner``,
``results``, ``figures``, ``cli``, ``study`` (the decisive preset), ``reproduce``, ``plotting``,
``dose`` (the dose-response experiments' mixes and data cuts).
"""

import sys

if sys.argv[:1] == ["-m"]:  # python -m experiments.<name>: see atmom._startup
    import atmom._startup  # noqa: F401

# The paper's six figures, in the order reproduce runs them.
NAMES = (
    "qbchain_mix",
    "qbchain_amateur_advantage",
    "qbchain_clean",
    "qbchain_dof",
    "dclaw_mix",
    "dclaw_amateur_only",
)
# Beyond the paper's figures: the learning-rate sensitivity experiments (part of the decisive
# preset's study; run them in the other presets with --only).
EXTRA_NAMES = ("qbchain_lr", "dclaw_lr")
# Exploratory, no claims: the dose-response experiments (experiments.dose), run only with --only
# in every preset (their size is many times a figure's).
DOSE_NAMES = ("qbchain_dose", "dclaw_dose")
ALL_NAMES = NAMES + EXTRA_NAMES + DOSE_NAMES
# The v2 study's experiments (experiments.specs.V2_SPECS): run by reproduce --preset v2.
V2_NAMES = ("v2_qbchain", "v2_qbchain_clean", "v2_dclaw")

__all__ = ["ALL_NAMES", "DOSE_NAMES", "EXTRA_NAMES", "NAMES", "V2_NAMES"]
