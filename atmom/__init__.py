"""atmom: robust behavioral cloning with the At-momentum optimizer."""

from atmom import _startup  # noqa: F401  (first: Ctrl-C while a command line starts)
from atmom.optim.adaterm import ScaleByAdaTermState, adaterm, adaterm_state, scale_by_adaterm
from atmom.optim.family import (
    AtMomentumState,
    TMomentumState,
    at_adabelief,
    at_radam,
    at_sgd,
    at_yogi,
    scale_by_at_adabelief,
    scale_by_at_radam,
    scale_by_at_sgd,
    scale_by_at_yogi,
    scale_by_t_adabelief,
    scale_by_t_radam,
    scale_by_t_sgd,
    scale_by_t_yogi,
    t_adabelief,
    t_radam,
    t_sgd,
    t_yogi,
)
from atmom.optim.optimizers import (
    OPTIMIZER_REGISTRY,
    ScaleByAtAdamState,
    ScaleByTAdamState,
    at_adam,
    at_adamw,
    dof_factors,
    optimizer_by_name,
    scale_by_at_adam,
    scale_by_t_adam,
    student_t_weights,
    t_adam,
    t_adamw,
    t_momentum_states,
)
from atmom.optim.per_example import (
    ScaleByPerExampleTAdamState,
    per_example_at_adam,
    per_example_t_adam,
    per_example_weights,
    scale_by_per_example_at_adam,
    scale_by_per_example_t_adam,
)
from atmom.optim.tmomentum import TMomentumStats, t_momentum

__version__ = "0.2.0"

__all__ = ["OPTIMIZER_REGISTRY", "AtMomentumState", "ScaleByAdaTermState",
           "ScaleByAtAdamState", "ScaleByPerExampleTAdamState", "ScaleByTAdamState",
           "TMomentumState", "TMomentumStats", "adaterm", "adaterm_state", "at_adabelief",
           "at_adam", "at_adamw", "at_radam", "at_sgd", "at_yogi", "dof_factors",
           "optimizer_by_name", "per_example_at_adam", "per_example_t_adam",
           "per_example_weights", "scale_by_adaterm", "scale_by_at_adabelief",
           "scale_by_at_adam", "scale_by_at_radam", "scale_by_per_example_at_adam",
           "scale_by_per_example_t_adam", "scale_by_at_sgd", "scale_by_at_yogi",
           "scale_by_t_adabelief", "scale_by_t_adam", "scale_by_t_radam", "scale_by_t_sgd",
           "scale_by_t_yogi", "student_t_weights", "t_adabelief", "t_adam", "t_adamw",
           "t_momentum", "t_momentum_states", "t_radam", "t_sgd", "t_yogi"]
