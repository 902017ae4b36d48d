"""atmom.bc.sharding and fit(mesh=...): seeds and models split over devices match one device.

The multi-device checks need several devices, which a CPU process only has if
``--xla_force_host_platform_device_count`` is set before jax starts; the pytest process keeps its
single device, so this file runs itself as a script in a subprocess with 8 CPU devices. That
script trains and evaluates with and without a mesh and writes every result array to an ``.npz``
plus a JSON of how the arrays were placed; the tests below compare them. A second mode runs two
such processes (2 devices each) joined by ``jax.distributed.initialize`` into one 4-device mesh,
as hosts of a cluster would be. Everything that works on one device (padding rules, validation)
is tested in-process.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State
from synthetic import synthetic_bc  # tests/synthetic.py, a helper beside the tests

from atmom.bc import sharding as shd
from atmom.bc.fit import fit
from atmom.bc.train import TrainConfig

N_DEVICES = 8
# Tiny: one hidden layer, two chunks of 50 steps; what matters is the placement, not learning.
TINY = dict(
    optimizer="at_adam",
    learning_rate=3e-3,
    num_steps=100,
    eval_every=50,
    log_dof_every=25,
    chunk_size=50,
    hidden_sizes=(8,),
    obs_noise=0.03,
)
# 8 seeds fill the 8 devices; 5 need padding to 8 (three copies of the last seed).
FULL, PADDED = tuple(range(1, 9)), tuple(range(1, 6))
EVAL_MODELS = (8, 5)
EVAL_RUNS, EVAL_BUDGET = 3, 4


def synthetic(n_train=120, n_val=30, seed=0):
    """6-d states to 2-d actions (also built in the subprocesses below)."""
    return synthetic_bc(n_train, n_val, seed=seed, obs_dim=6, act_dim=2, loc=2.0, weight_div=2.0)


class _Pipe(NamedTuple):
    qpos: jax.Array


class PointEnv(Env):
    """A 2-D point pushed by the action; success within 0.2 of the origin."""

    def reset(self, rng):
        return self._state(jax.random.uniform(rng, (2,), minval=-1.0, maxval=1.0))

    def step(self, state, action):
        return self._state(state.obs + jnp.clip(action, -0.5, 0.5))

    def _state(self, x):
        succ = (jnp.linalg.norm(x) < 0.2).astype(jnp.float32)
        return State(
            pipeline_state=_Pipe(qpos=x), obs=x, reward=succ, done=jnp.zeros(()),
            metrics={"success": succ}, info={},
        )

    @property
    def observation_size(self):
        return 2

    @property
    def action_size(self):
        return 2

    @property
    def backend(self):
        return "test"


def point_act(params, obs):
    """A linear deterministic policy."""
    return params["w"] @ obs + params["b"]


def _collectives(hlo: str) -> list[str]:
    names = ("all-gather", "all-reduce", "all-to-all", "collective-permute", "reduce-scatter")
    return sorted({n for n in names if n in hlo})


def _placement(tree) -> dict:
    """How a result tree sits on the devices: device counts and rows per shard of its leaves."""
    leaves = jax.tree.leaves(tree)
    return {
        "devices": sorted({len(x.sharding.device_set) for x in leaves}),
        "shard_rows": sorted({s.data.shape[0] for x in leaves for s in x.addressable_shards}),
        "rows": sorted({x.shape[0] for x in leaves}),
    }


def run_multi_device(out_dir: str) -> None:
    """The subprocess side: train, resume and evaluate with and without a mesh of 8 devices."""
    from atmom.bc import checkpoint as ckpt
    from atmom.bc.evaluate import eval_keys, fresh_keys, make_evaluate
    from atmom.bc.train import make_train, seed_keys

    if jax.device_count() != N_DEVICES:
        raise RuntimeError(f"expected {N_DEVICES} CPU devices, got {jax.device_count()}")
    mesh = shd.seed_mesh()
    config, data = TrainConfig(**TINY), synthetic()
    arrays, info = {}, {}

    def keep(name, tree):
        for i, x in enumerate(jax.tree.leaves(tree)):
            arrays[f"{name}/{i:03d}"] = np.asarray(x)

    for label, seeds in (("full", FULL), ("padded", PADDED)):
        keep(f"fit_{label}_one", fit(config, data, seeds, progress=False))
        sharded = fit(config, data, seeds, progress=False, mesh=mesh)
        keep(f"fit_{label}_mesh", sharded)
        info[f"fit_{label}_mesh"] = _placement(sharded)

    # Interrupted after one of two chunks under one placement, resumed under the other.
    for label, first, second in (("mesh_to_one", mesh, None), ("one_to_mesh", None, mesh)):
        d = os.path.join(out_dir, f"ckpt_{label}")
        assert fit(config, data, PADDED, progress=False, checkpoint_dir=d, max_chunks=1,
                   mesh=first) is None
        info[f"ckpt_{label}_step"] = ckpt.latest_step(d)
        keep(f"resume_{label}", fit(config, data, PADDED, progress=False, checkpoint_dir=d,
                                    resume=True, mesh=second))

    # Each device trains only its own seeds: the program has no cross-device traffic.
    rows = shd.row_sharding(mesh)
    keys, _ = shd.shard_rows(np.asarray(seed_keys(FULL)), mesh)
    program = jax.jit(jax.vmap(make_train(config, data)), in_shardings=rows, out_shardings=rows)
    info["train_collectives"] = _collectives(program.lower(keys).compile().as_text())

    env = PointEnv()
    evaluate_fn = make_evaluate(env, point_act, budget=EVAL_BUDGET, record_qpos=True)
    sharded_eval = shd.shard_evaluate(evaluate_fn, mesh)
    run_keys = eval_keys(range(1, EVAL_RUNS + 1))
    rng = np.random.default_rng(1)
    for m in EVAL_MODELS:
        params = {
            "w": (-np.eye(2) * rng.uniform(0.3, 1.0, size=(m, 1, 1))).astype(np.float32),
            "b": (0.05 * rng.normal(size=(m, 2))).astype(np.float32),
        }
        # Shared starts [R], and each model's own [M, R] (split over the devices with it).
        for kind, keys in (("", run_keys), ("_fresh", fresh_keys(range(1, m + 1), EVAL_RUNS))):
            keep(f"eval{kind}_{m}_one", evaluate_fn(params, keys))
            out = sharded_eval(params, keys)
            keep(f"eval{kind}_{m}_mesh", out)
            info[f"eval{kind}_{m}_mesh"] = _placement(out)

    tmp = os.path.join(out_dir, "results.npz.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, os.path.join(out_dir, "results.npz"))
    with open(os.path.join(out_dir, "info.json.tmp"), "w") as f:
        json.dump(info, f)
    os.replace(os.path.join(out_dir, "info.json.tmp"), os.path.join(out_dir, "info.json"))


def run_process(process_id: int, port: int, out_dir: str) -> None:
    """One of two processes (2 CPU devices each) sharing a 4-device mesh, as hosts of a cluster:
    a 5-seed run checkpointed after one chunk and resumed, gathered to the host."""
    jax.distributed.initialize(
        coordinator_address=f"127.0.0.1:{port}", num_processes=2, process_id=process_id
    )
    mesh = shd.seed_mesh()
    config, data = TrainConfig(**TINY), synthetic()
    d = os.path.join(out_dir, "ckpt")
    assert fit(config, data, PADDED, progress=False, checkpoint_dir=d, max_chunks=1,
               mesh=mesh) is None
    result = fit(config, data, PADDED, progress=False, checkpoint_dir=d, resume=True, mesh=mesh)
    host = shd.to_host(result)
    if process_id == 0:
        leaves = jax.tree.leaves(result)
        info = {
            "process_count": jax.process_count(),
            "devices": sorted({len(x.sharding.device_set) for x in leaves}),
            "fully_addressable": sorted({bool(x.is_fully_addressable) for x in leaves}),
        }
        arrays = {f"multi/{i:03d}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(host))}
        tmp = os.path.join(out_dir, "multi.npz.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, os.path.join(out_dir, "multi.npz"))
        with open(os.path.join(out_dir, "multi.json.tmp"), "w") as f:
            json.dump(info, f)
        os.replace(os.path.join(out_dir, "multi.json.tmp"), os.path.join(out_dir, "multi.json"))


# ------------------------------------------------------------------------- multi-device tests


def _cpu_env(n_devices: int) -> dict:
    return {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} "
        f"--xla_force_host_platform_device_count={n_devices}".strip(),
    }


_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def multi(tmp_path_factory):
    out = tmp_path_factory.mktemp("sharding")
    env = {
        **_cpu_env(N_DEVICES),
        # Later fit calls repeat earlier programs: a per-run compilation cache serves them.
        "JAX_COMPILATION_CACHE_DIR": str(out / "jax_cache"),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    }
    proc = subprocess.run(
        [sys.executable, os.path.abspath(__file__), "devices", str(out)],
        env=env, cwd=_ROOT, capture_output=True, text=True, timeout=900,
    )
    if proc.returncode != 0:
        pytest.fail(f"multi-device script failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    with np.load(out / "results.npz") as z:
        arrays = dict(z)
    return arrays, json.loads((out / "info.json").read_text())


def _group(arrays: dict, name: str) -> list[np.ndarray]:
    keys = sorted(k for k in arrays if k.split("/")[0] == name)
    assert keys, f"no arrays named {name}"
    return [arrays[k] for k in keys]


def _assert_close(arrays, a: str, b: str, rtol=1e-4, atol=1e-5):
    xs, ys = _group(arrays, a), _group(arrays, b)
    assert len(xs) == len(ys)
    for i, (x, y) in enumerate(zip(xs, ys, strict=True)):
        assert x.shape == y.shape and x.dtype == y.dtype, (i, x.shape, y.shape)
        np.testing.assert_allclose(x, y, rtol=rtol, atol=atol, err_msg=f"{a} vs {b}, leaf {i}")


@pytest.mark.slow
@pytest.mark.parametrize("label,seeds", [("full", FULL), ("padded", PADDED)])
def test_fit_on_a_mesh_matches_one_device(multi, label, seeds):
    arrays, info = multi
    _assert_close(arrays, f"fit_{label}_one", f"fit_{label}_mesh")
    placed = info[f"fit_{label}_mesh"]
    # The padding never reaches the caller.
    assert placed["rows"] == [len(seeds)]
    assert placed["devices"] == [N_DEVICES]


@pytest.mark.slow
def test_seeds_are_really_split_over_the_devices(multi):
    _, info = multi
    assert info["fit_full_mesh"]["shard_rows"] == [1]  # 8 seeds, 8 devices: one seed each
    assert info["train_collectives"] == []


@pytest.mark.slow
def test_padded_run_keeps_the_real_seeds(multi):
    arrays, _ = multi
    # Seeds 1..5 of the 8-seed run are the 5-seed run: padding copies never leak into real rows.
    for x, y in zip(_group(arrays, "fit_full_mesh"), _group(arrays, "fit_padded_mesh"),
                    strict=True):
        np.testing.assert_allclose(x[: len(PADDED)], y, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("label", ["mesh_to_one", "one_to_mesh"])
def test_checkpoints_move_between_meshes(multi, label):
    arrays, info = multi
    assert info[f"ckpt_{label}_step"] == 50
    _assert_close(arrays, "fit_padded_one", f"resume_{label}")


@pytest.mark.slow
@pytest.mark.parametrize("m", EVAL_MODELS)
@pytest.mark.parametrize("kind", ["", "_fresh"])
def test_sharded_evaluation_matches_one_device(multi, m, kind):
    arrays, info = multi
    one, mesh = _group(arrays, f"eval{kind}_{m}_one"), _group(arrays, f"eval{kind}_{m}_mesh")
    for x, y in zip(one, mesh, strict=True):
        if x.dtype == bool:
            np.testing.assert_array_equal(x, y)
        else:
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6)
    assert one[0].shape[0] == m
    placed = info[f"eval{kind}_{m}_mesh"]
    assert placed["rows"] == [m] and placed["devices"] == [N_DEVICES]
    if m == N_DEVICES:
        assert placed["shard_rows"] == [1]


@pytest.mark.slow
def test_two_processes_on_one_mesh_match_one_device(multi, tmp_path):
    arrays, _ = multi
    with socket.socket() as sock:  # a free port for the coordinator
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cmd = [sys.executable, os.path.abspath(__file__), "process"]
    procs = [
        subprocess.Popen([*cmd, str(i), str(port), str(tmp_path)], env=_cpu_env(2), cwd=_ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        for i in range(2)
    ]
    errors = []
    try:
        for p in procs:
            _, err = p.communicate(timeout=600)
            if p.returncode != 0:
                errors.append(err[-3000:])
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert not errors, "\n".join(errors)
    info = json.loads((tmp_path / "multi.json").read_text())
    assert info == {"process_count": 2, "devices": [4], "fully_addressable": [False]}
    with np.load(tmp_path / "multi.npz") as z:
        arrays = {**arrays, **dict(z)}
    _assert_close(arrays, "fit_padded_one", "multi")


# -------------------------------------------------------------------------- one-device tests


def test_padding_rule():
    mesh = shd.seed_mesh()
    d = len(jax.devices())
    assert shd.num_shards(mesh) == d
    assert [shd.padded_size(n, mesh) for n in (1, d, d + 1)] == [d, d, 2 * d]
    tree = {"a": np.arange(3.0), "b": {"c": np.arange(6).reshape(3, 2)}}
    padded = shd.pad_rows(tree, 5)
    np.testing.assert_array_equal(padded["a"], [0, 1, 2, 2, 2])
    np.testing.assert_array_equal(padded["b"]["c"][3:], [[4, 5], [4, 5]])
    on_device = shd.pad_rows(jax.tree.map(jnp.asarray, tree), 5)
    np.testing.assert_array_equal(on_device["a"], padded["a"])
    back = shd.unpad_rows(padded, 3)
    jax.tree.map(np.testing.assert_array_equal, back, tree)
    sharded, n = shd.shard_rows(tree, mesh)
    assert n == 3 and shd.leading_size(sharded) == shd.padded_size(3, mesh)
    assert all(x.sharding == shd.row_sharding(mesh) for x in jax.tree.leaves(sharded))
    jax.tree.map(np.testing.assert_array_equal, shd.to_host(shd.unpad_rows(sharded, n)), tree)


def test_sharded_vmap_on_one_device_is_vmap():
    mesh = shd.seed_mesh(jax.devices()[:1])
    xs = np.arange(12.0, dtype=np.float32).reshape(3, 4)
    out = shd.sharded_vmap(lambda x: {"s": jnp.sum(x ** 2), "x": x * 2}, mesh)(xs)
    np.testing.assert_allclose(out["s"], np.sum(xs ** 2, axis=1))
    np.testing.assert_allclose(out["x"], xs * 2)


def test_bad_inputs_are_rejected():
    mesh = shd.seed_mesh()
    with pytest.raises(ValueError, match="devices is empty"):
        shd.seed_mesh([])
    with pytest.raises(ValueError, match="duplicates"):
        shd.seed_mesh(jax.devices() * 2)
    with pytest.raises(ValueError, match="must be jax devices"):
        shd.seed_mesh(["cpu:0"])
    with pytest.raises(ValueError, match="axis must be"):
        shd.seed_mesh(axis="")
    with pytest.raises(ValueError, match="positive int"):
        shd.padded_size(0, mesh)
    with pytest.raises(ValueError, match="jax.sharding.Mesh"):
        shd.num_shards("8 devices")
    with pytest.raises(ValueError, match="stacked pytree"):
        shd.leading_size({"a": np.zeros(3), "b": np.zeros(4)})
    with pytest.raises(ValueError, match="scalar leaves"):
        shd.leading_size({"a": np.zeros(3), "b": np.float32(1)})
    with pytest.raises(ValueError, match="no array leaves"):
        shd.leading_size({})
    with pytest.raises(ValueError, match="fewer"):
        shd.pad_rows(np.zeros(3), 2)
    with pytest.raises(ValueError, match="cannot keep 4 of 3"):
        shd.unpad_rows(np.zeros(3), 4)
    with pytest.raises(ValueError, match="mesh must be a jax.sharding.Mesh or None"):
        fit(TrainConfig(**TINY), synthetic(), [1], progress=False, mesh="gpu")


if __name__ == "__main__":
    if sys.argv[1] == "devices":
        run_multi_device(sys.argv[2])
    elif sys.argv[1] == "process":
        run_process(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
    else:
        raise SystemExit(f"unknown mode {sys.argv[1]!r}; use 'devices' or 'process'")
