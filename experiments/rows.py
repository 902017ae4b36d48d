"""The rows an experiment trains: one table, the only place a row's optimizer, kwargs and label are.

A row is a key (how configs, files and claims name it), the optimizer of
``atmom.optim.optimizers.OPTIMIZER_REGISTRY`` with its keyword arguments, and the label figures
and tables show. :data:`PAPER_ROWS` are the paper's four (Section IV); :data:`EXTRA_ROWS` are
further rows for comparison, no claim refers to them (among them :data:`ORACLE`, plain Adam on the
training pairs without the deviation-flagged ones); :data:`BCND` is BCND's reweighting trained
with plain Adam. Any bare registry name is a row too (its factory's defaults, its own label).

Every row of an experiment gets the same learning rate and training settings
(:func:`train_config`): nothing is tuned per optimizer. Importing this module does not import JAX.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from types import MappingProxyType

# How a row is trained: "bc" is plain BC with the row's optimizer (the paper's method); "bcnd" is
# BCND's likelihood reweighting (atmom.bc.bcnd) with the row's optimizer.
METHODS = ("bc", "bcnd")
# Which training pairs a row sees: "all" of the mix, or "unflagged": the mix without the pairs
# whose recorded ``deviation`` flag is set (the oracle: it knows which steps deviated, which no
# optimizer does).
DATA = ("all", "unflagged")


@dataclasses.dataclass(frozen=True)
class Row:
    """One trained row: ``key``, ``optimizer`` (a registry name) with ``kwargs``, ``label``."""

    key: str
    optimizer: str
    kwargs: Mapping[str, float]
    label: str
    method: str = "bc"
    # Only for a learning-rate sweep (key ``<row>@lr<rate>``, see :func:`get`): this row's rate
    # instead of the experiment's. None: the experiment's, the same for every row.
    learning_rate: float | None = None
    # The training pairs it sees, one of DATA.
    data: str = "all"

    def __post_init__(self):
        object.__setattr__(self, "kwargs", MappingProxyType(dict(sorted(self.kwargs.items()))))
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; known: {', '.join(METHODS)}")
        if self.data not in DATA:
            raise ValueError(f"unknown row data {self.data!r}; known: {', '.join(DATA)}")

    @property
    def base(self) -> str:
        """The row's key without a learning-rate suffix."""
        return self.key.split(LR_SEP)[0]


def _rows(*rows: Row) -> Mapping[str, Row]:
    return MappingProxyType({r.key: r for r in rows})


# The paper's four optimizers (Section IV-A): Adam, t-Adam with k = 1 and At-Adam with
# lambda = 0.9 and 0.999 (k_init = 1, the defaults of atmom.optim.optimizers.at_adam).
PAPER_ROWS = _rows(
    Row("adam", "adam", {}, "Adam"),
    Row("t_adam", "t_adam", {"k_dof": 1.0}, "t-Adam (k=1)"),
    Row("at_adam_0.9", "at_adam", {"dof_decay": 0.9}, "At-Adam λ=0.9"),
    Row("at_adam_0.999", "at_adam", {"dof_decay": 0.999}, "At-Adam λ=0.999"),
)
# An upper reference, not a method: plain Adam on the mix with every deviation-flagged pair
# removed (data filtering; the flags are the demo generator's ground truth).
ORACLE = Row("oracle", "adam", {}, "Oracle (Adam, flagged pairs dropped)", data="unflagged")
# Rows beyond the paper's: AdaTerm with its authors' defaults (atmom.optim.adaterm); the oracle;
# the per-example transforms (atmom.optim.per_example: a Student-t weight per example of the
# batch, trained with per-example gradients) at the settings of t-Adam (k = 1) and At-Adam
# lambda = 0.999; the t-momentum family's At- variants with the paper's At-Adam setting
# lambda = 0.999, each beside the plain optax optimizer it robustifies.
EXTRA_ROWS = _rows(
    Row("adaterm", "adaterm", {}, "AdaTerm"),
    ORACLE,
    Row("pe_t_adam", "per_example_t_adam", {"k_dof": 1.0}, "per-example t-Adam (k=1)"),
    Row("pe_at_adam_0.999", "per_example_at_adam", {"dof_decay": 0.999},
        "per-example At-Adam λ=0.999"),
    Row("radam", "radam", {}, "RAdam"),
    Row("at_radam_0.999", "at_radam", {"dof_decay": 0.999}, "At-RAdam λ=0.999"),
    Row("adabelief", "adabelief", {}, "AdaBelief"),
    Row("at_adabelief_0.999", "at_adabelief", {"dof_decay": 0.999}, "At-AdaBelief λ=0.999"),
    Row("yogi", "yogi", {}, "Yogi"),
    Row("at_yogi_0.999", "at_yogi", {"dof_decay": 0.999}, "At-Yogi λ=0.999"),
)
BCND = Row("bcnd", "adam", {}, "BCND (Adam)", method="bcnd")
# A row key ``<paper row>@lr<rate>`` (e.g. ``adam@lr0.0003``) is that row at its own learning rate,
# for the learning-rate sensitivity experiment.
LR_SEP = "@lr"
# Learning rate of every row (Kingma & Ba's Adam default, atmom.bc.train.TrainConfig's default).
DEFAULT_LEARNING_RATE = 1e-3


def registry_names() -> tuple[str, ...]:
    # JAX: 2.6 s on a 2-core CPU; this module imports without it
    from atmom.optim.optimizers import OPTIMIZER_REGISTRY

    return tuple(OPTIMIZER_REGISTRY)


def row_names() -> tuple[str, ...]:
    """Every key :func:`get` takes except BCND's: paper rows, extra rows, registry names."""
    return tuple(dict.fromkeys([*PAPER_ROWS, *EXTRA_ROWS, *registry_names()]))


def with_learning_rate(key: str, learning_rate: float) -> str:
    """The key of paper row ``key`` at its own ``learning_rate``."""
    return f"{key}{LR_SEP}{learning_rate:g}"


def get(key: str) -> Row:
    """The row ``key``: a paper or extra row, ``"bcnd"``, a bare registry name, or a paper row at
    its own learning rate (``<key>@lr<rate>``)."""
    if LR_SEP in key:
        base, _, rate = key.partition(LR_SEP)
        try:
            lr = float(rate)
        except ValueError:
            lr = 0.0
        if base not in PAPER_ROWS or not 0 < lr < float("inf"):
            raise ValueError(f"row {key!r}: {LR_SEP}<rate> needs a paper row ("
                             f"{', '.join(PAPER_ROWS)}) and a positive rate")
        row = PAPER_ROWS[base]
        return dataclasses.replace(row, key=key, label=f"{row.label}, lr {lr:g}",
                                   learning_rate=lr)
    if key in PAPER_ROWS:
        return PAPER_ROWS[key]
    if key in EXTRA_ROWS:
        return EXTRA_ROWS[key]
    if key == BCND.key:
        return BCND
    if key in registry_names():
        return Row(key, key, {}, key)
    raise ValueError(f"unknown row {key!r}; known: {', '.join(row_names())}, {BCND.key}")


def label(key: str) -> str:
    """How figures and tables call the row ``key``."""
    return get(key).label


def train_config(row: Row, *, learning_rate: float = DEFAULT_LEARNING_RATE, **fields):
    """The ``atmom.bc.train.TrainConfig`` of ``row`` with the given shared training ``fields``
    (and ``learning_rate``, unless the row is one of a learning-rate sweep); a row whose
    optimizer takes per-example gradients (``atmom.optim.optimizers.PER_EXAMPLE``) gets them."""
    # JAX: 2.6 s on a 2-core CPU; this module imports without it
    from atmom.bc.train import TrainConfig
    from atmom.optim.optimizers import PER_EXAMPLE

    if row.learning_rate is not None:
        learning_rate = row.learning_rate
    return TrainConfig(optimizer=row.optimizer, optimizer_kwargs=dict(row.kwargs),
                       learning_rate=learning_rate,
                       per_example_grads=row.optimizer in PER_EXAMPLE, **fields)
