"""Every row chunk records where it was computed, outside its identity."""

import platform

import pytest

from experiments import results, runner


def _chunk(seeds, environment=None):
    n = len(seeds)
    c = {"key": "2E+0A/adam", "seeds": list(seeds),
         "success_per_run": [[1, 0]] * n, "success_last_step_per_run": [[1, 0]] * n,
         "ever_success_per_run": [[1, 1]] * n, "nonfinite_per_run": [[0, 0]] * n,
         "val_nll": {"step": [10], "per_seed": [[1.0]] * n, "best": [1.0] * n,
                     "best_step": [10] * n},
         "action_mse": {"per_seed": [0.5] * n},
         "timings": {"train_s": 1.0, "eval_s": 2.0}}
    if environment is not None:
        c["environment"] = environment
    return c


def test_cpu_info_names_the_processor():
    info = results.cpu_info()
    assert set(info) == {"model", "vector_isa"}
    if platform.system() == "Linux":
        assert info["model"] and info["model"] != platform.machine()
        assert isinstance(info["vector_isa"], list)
        assert set(info["vector_isa"]) <= set(results._VECTOR_ISA)


def test_environment_info_carries_the_cpu():
    env = results.environment_info()
    assert env["cpu"] == results.cpu_info() and env["versions"]["jax"]


def test_merge_keeps_each_chunks_environment():
    a, b = {"devices": ["cpu:cpu"], "n": 1}, {"devices": ["gpu:H100"], "n": 2}
    out = runner.merge_chunks([_chunk([1, 2], a), _chunk([3], b)])
    assert out["environments"] == [a, b] and "environment" not in out
    assert out["seeds"] == [1, 2, 3] and out["timings"] == {"train_s": 2.0, "eval_s": 4.0}
    # A row stored before environments were recorded, resumed by a newer run: None for it.
    assert runner.merge_chunks([_chunk([1]), _chunk([2], b)])["environments"] == [None, b]


def test_rows_without_environment_merge_as_before():
    out = runner.merge_chunks([_chunk([1, 2]), _chunk([3])])
    assert "environments" not in out and "environment" not in out
    assert out["success"]["rate"] == pytest.approx(0.5)
