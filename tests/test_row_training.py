"""experiments.training's row training: the rows of one config on datasets of one shape reuse one
compiled program (plain BC through atmom.bc.fit, BCND through atmom.bc.bcnd), and a study's
kernel field reaches the trainer's plug-in step."""

import dataclasses
import types

import jax
import numpy as np
import pytest
from synthetic import synthetic_bc  # tests/synthetic.py, a helper beside the tests
from test_atmom_cpu import needs_kernel

from experiments import rows, training
from experiments.specs import SPECS


def _mix(seed):
    """A training mix's arrays as train_row reads them: pairs, validation, amateur flags."""
    d = synthetic_bc(200, 40, seed=seed)
    return types.SimpleNamespace(**vars(d), is_amateur=np.arange(200) % 3 == 0)


# JAX's events of lowering a traced program to XLA and of compiling it (an abstract trace, as
# jax.eval_shape does for a run's description, compiles nothing).
_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "/jax/core/compile/backend_compile_duration")


class _Compiles:
    """Counts JAX's lowerings and compilations while active."""

    def __enter__(self):
        self.events = []
        self._listen = lambda name, *a, **k: name in _COMPILE_EVENTS and self.events.append(name)
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self._listen)


@pytest.mark.slow
@pytest.mark.parametrize("row", ["at_adam_0.999", "bcnd"])
def test_a_second_dataset_of_the_same_shape_compiles_nothing(row):
    cfg = dataclasses.replace(SPECS["qbchain_mix"].config("quick"), steps=20, bcnd_rounds=2)
    row = rows.get(row)
    first = training.train_row(cfg, row, _mix(0), [1, 2], None)
    with _Compiles() as compiles:
        second = training.train_row(cfg, row, _mix(1), [1, 2], None)
    assert compiles.events == []
    assert first.val_nll["best"] != second.val_nll["best"]  # another dataset's numbers


@pytest.mark.slow
@needs_kernel
def test_a_kernel_row_trains_through_the_plug_in_step():
    cfg = dataclasses.replace(SPECS["qbchain_mix"].config("quick"), steps=20)
    row = rows.get("t_adam")
    plain = training.train_row(cfg, row, _mix(0), [1, 2], None)
    kernel = training.train_row(dataclasses.replace(cfg, grad_kernel="cpu_step"), row, _mix(0),
                                [1, 2], None)
    assert kernel.train_config == {**plain.train_config, "grad_kernel": "cpu_step"}
    np.testing.assert_allclose(kernel.val_nll["best"], plain.val_nll["best"], rtol=1e-5)
    assert kernel.val_nll["best"] != plain.val_nll["best"]  # float rounding: not bit for bit
