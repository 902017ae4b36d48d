"""Fault injection: damaged checkpoints, unwritable and existing outputs, out-of-range seeds, bad
dataset content, bad env configs, signals on the CLIs. Each fault must end in one clear line (or a
failure the caller can see), with nothing lost: earlier files intact, no temporary file left.
docs/reliability.md lists these faults with what the project does about each."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from synthetic import TINY_TRAIN  # tests/synthetic.py, a helper beside the tests

from atmom.bc import checkpoint as ckpt
from atmom.bc import data as atdata
from atmom.bc.fit import fit
from atmom.bc.train import TrainConfig

ROOT = Path(__file__).resolve().parents[1]
# Writable by nobody, root included (a probe file gets EACCES there on Linux).
UNWRITABLE = Path("/sys")
needs_unwritable = pytest.mark.skipif(not UNWRITABLE.is_dir(), reason="needs Linux /sys")


def _one_line(text: str) -> str:
    lines = [ln for ln in str(text).strip().splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert len(lines[0]) < 400, lines[0]
    return lines[0]


def _xor_largest(step_dir: Path, n: int = 64) -> Path:
    files = [p for p in step_dir.rglob("*") if p.is_file() and p.name != ckpt.MANIFEST]
    big = max(files, key=lambda p: p.stat().st_size)
    b = bytearray(big.read_bytes())
    mid = len(b) // 2
    for i in range(n):
        b[mid + i] ^= 0xFF
    big.write_bytes(bytes(b))
    return big


# ---------------------------------------------------------------------------------- checkpoints


def _tree(scale=1.0):
    return {"w": scale * np.arange(20000, dtype=np.float32), "b": np.ones(3, np.float32)}


@pytest.mark.parametrize("damage", ["xor", "xor_no_manifest", "truncate", "remove"])
def test_damaged_checkpoint_is_refused_naming_the_intact_step(tmp_path, capfd, damage):
    ckpt.save(tmp_path, 10, _tree(1.0), {})
    ckpt.save(tmp_path, 20, _tree(2.0), {})
    step = tmp_path / "20"
    if damage == "xor_no_manifest":
        # A step finished by orbax but killed before its manifest: the array digests still hold.
        (step / ckpt.MANIFEST).unlink()
    if damage.startswith("xor"):
        _xor_largest(step)
    else:
        files = [p for p in step.rglob("*") if p.is_file() and p.name != ckpt.MANIFEST]
        big = max(files, key=lambda p: p.stat().st_size)
        if damage == "truncate":
            os.truncate(big, big.stat().st_size // 2)
        else:
            big.unlink()
    with pytest.raises(ckpt.DamagedCheckpointError) as exc:
        ckpt.restore(tmp_path, _tree())
    line = _one_line(exc.value)
    assert "step 20 is damaged" in line and "newest intact step: 10" in line
    assert exc.value.intact_step == 10
    assert "Event loop" not in capfd.readouterr().err
    # Only when asked: the intact step, exactly as written.
    tree, meta = ckpt.restore(tmp_path, _tree(), fallback=True)
    assert meta["step"] == 10
    np.testing.assert_array_equal(tree["w"], _tree(1.0)["w"])


def test_damaged_only_step_has_no_fallback(tmp_path):
    ckpt.save(tmp_path, 10, _tree(), {})
    _xor_largest(tmp_path / "10")
    with pytest.raises(ckpt.DamagedCheckpointError, match="no older step is intact"):
        ckpt.restore(tmp_path, _tree(), fallback=True)


TINY = TINY_TRAIN


@pytest.fixture(scope="module")
def tiny_run():
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(200, 12)).astype(np.float32)
    actions = np.tanh(obs[:, :4]).astype(np.float32)
    data = types.SimpleNamespace(obs=obs, actions=actions, val_obs=obs[:40],
                                 val_actions=actions[:40])
    config = TrainConfig(**TINY)
    return config, data, fit(config, data, [1, 2], progress=False)


def _equal_trees(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.slow
def test_fit_refuses_a_damaged_checkpoint_and_falls_back_when_asked(tiny_run, tmp_path, capfd):
    config, data, reference = tiny_run
    d = tmp_path / "run"
    assert fit(config, data, [1, 2], progress=False, checkpoint_dir=str(d), max_chunks=2) is None
    _xor_largest(d / "200")
    with pytest.raises(ckpt.CheckpointError) as exc:
        fit(config, data, [1, 2], progress=False, checkpoint_dir=str(d), resume=True)
    assert "newest intact step: 100" in _one_line(exc.value)
    assert "Event loop" not in capfd.readouterr().err
    resumed = fit(config, data, [1, 2], progress=False, checkpoint_dir=str(d), resume=True,
                  fallback=True)
    _equal_trees(resumed, reference)
    # The damaged step was moved aside, not deleted.
    assert (d / "damaged-200").is_dir() and ckpt.latest_step(d) == 300


@pytest.mark.slow
def test_resume_with_another_chunk_size_is_bit_identical(tiny_run, tmp_path):
    config, data, reference = tiny_run
    d = str(tmp_path / "run")
    fit(config, data, [1, 2], progress=False, checkpoint_dir=d, max_chunks=1)
    other = TrainConfig(**{**TINY, "chunk_size": 50})
    _equal_trees(fit(other, data, [1, 2], progress=False, checkpoint_dir=d, resume=True),
                 reference)


@pytest.mark.slow
def test_checkpoint_of_other_optimizer_maths_is_refused(tiny_run, tmp_path, monkeypatch):
    # atmom 0.2.0 changed the t-momentum equations: a run checkpointed under other maths must not
    # resume under these (a run would switch algorithms half way).
    from atmom.optim import tmomentum

    config, data, _ = tiny_run
    d = str(tmp_path / "run")
    with monkeypatch.context() as m:
        m.setattr(tmomentum, "MATHS", "other-maths")
        fit(config, data, [1, 2], progress=False, checkpoint_dir=d, max_chunks=1)
    with pytest.raises(ckpt.CheckpointError) as exc:
        fit(config, data, [1, 2], progress=False, checkpoint_dir=d, resume=True)
    assert f"other optimizer maths (other-maths, not {tmomentum.MATHS})" in _one_line(exc.value)


def test_fit_checks_checkpoint_dir_before_any_compute(tiny_run, tmp_path):
    config, data, _ = tiny_run
    blocker = tmp_path / "file"
    blocker.write_text("keep me")
    with pytest.raises(ValueError) as exc:
        fit(config, data, [1], progress=False, checkpoint_dir=str(blocker))
    assert "exists and is not a directory" in _one_line(exc.value)
    assert blocker.read_text() == "keep me"
    if UNWRITABLE.is_dir():
        with pytest.raises(ValueError, match="cannot create checkpoint_dir"):
            fit(config, data, [1], progress=False, checkpoint_dir=str(UNWRITABLE / "ckpt"))


# --------------------------------------------------------------------------- demos CLI: --out


def _demos_error(argv, capsys) -> str:
    from envs import demos

    with pytest.raises(SystemExit) as exc:
        demos.main(argv)
    assert exc.value.code == 2
    return _one_line(capsys.readouterr().err.strip().splitlines()[-1])


def test_demos_refuses_an_existing_out_without_force(tmp_path, capsys):
    out = tmp_path / "precious.hdf5"
    out.write_bytes(b"not ours")
    line = _demos_error(["--task", "qbchain", "--out", str(out)], capsys)
    assert "exists; pass --force" in line
    assert out.read_bytes() == b"not ours"


@needs_unwritable
def test_demos_checks_an_unwritable_out_before_generating(capsys):
    line = _demos_error(["--task", "qbchain", "--out", str(UNWRITABLE / "x.hdf5")], capsys)
    assert "is not writable" in line


@pytest.mark.parametrize("seed, message", [
    (2**32, "seed must be an integer in [0, 2**32)"),
    (2**64, "seed must be an integer in [0, 2**32)"),
    (-1, "seed must be a non-negative integer"),
])
def test_demos_rejects_seeds_outside_32_bits(tmp_path, capsys, seed, message):
    line = _demos_error(["--task", "dclaw", "--out", str(tmp_path / "x.hdf5"), "--seed",
                         str(seed)], capsys)
    assert message in line
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- dataset content


def _dataset(path, n=3, dims=(12, 4)):
    import envs  # noqa: F401  (registers qbchain's facts, which atmom.bc.data checks files against)

    rng = np.random.default_rng(0)
    # Within qbchain's action and observation bounds (its actuators' ranges).
    eps = [atdata.Episode(obs=rng.uniform(-0.4, 0.4, (5, dims[0])),
                          actions=rng.uniform(-0.4, 0.4, (5, dims[1])),
                          deviation=np.zeros(5, bool), success=True,
                          operator="expert" if i < n - 1 else "amateur") for i in range(n)]
    atdata.write(path, eps, {"task": "qbchain_pick_drop"}, n_valid_expert=1)
    return path


def _replace(path, key, make):
    with h5py.File(path, "r+") as f:
        for name in f["data"]:
            g = f["data"][name]
            new = make(g[key][()])
            del g[key]
            g.create_dataset(key, data=new)


@pytest.mark.parametrize(
    "key, make, message",
    [
        ("obs/actuator_force", lambda x: x[:, :3],
         "obs/action dims 11/4, task qbchain_pick_drop has 12/4"),
        ("obs/joint_pos", lambda x: np.char.mod(b"%.3f", x), "obs must be floating point"),
        ("obs/joint_vel", lambda x: x.astype(np.complex64) * 1j, "obs must be floating point"),
        ("deviation", lambda x: np.full(x.shape, 0.3), "deviation must be booleans"),
        ("actions", lambda x: np.where(np.arange(len(x))[:, None] == 2, 3e38, x),
         "actions reach magnitude 3e+38"),
    ],
)
def test_bad_dataset_content_is_one_line(tmp_path, key, make, message):
    path = _dataset(tmp_path / "d.hdf5")
    _replace(path, key, make)
    with pytest.raises(atdata.DatasetError) as exc:
        atdata.read(path, task="qbchain")
    line = _one_line(exc.value)
    assert message in line and str(path) in line and line.count(str(path)) == 1


def test_dataset_flags_and_missing_arrays(tmp_path):
    path = _dataset(tmp_path / "d.hdf5")
    assert atdata.read(path, task="qbchain").task == "qbchain_pick_drop"
    with h5py.File(path, "r+") as f:
        f["data/demo_0"].attrs["success"] = 0.3
    with pytest.raises(atdata.DatasetError, match="attribute success must be a boolean"):
        atdata.read(path)
    path = _dataset(tmp_path / "e.hdf5")
    with h5py.File(path, "r+") as f:
        del f["data/demo_1/actions"]
    with pytest.raises(atdata.DatasetError) as exc:
        atdata.read(path)
    assert _one_line(exc.value).count(str(path)) == 1 and "missing /data/demo_1/actions" in str(
        exc.value)


def test_writer_refuses_dims_of_another_task(tmp_path):
    with pytest.raises(atdata.DatasetError, match="task qbchain_pick_drop has 12/4"):
        _dataset(tmp_path / "d.hdf5", dims=(11, 4))
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------------- env config


@pytest.mark.parametrize(
    "task, kwargs, message",
    [
        ("qbchain", {"episode_length": True}, "episode_length must be a positive int"),
        ("qbchain", {"n_substeps": True}, "n_substeps must be a positive int"),
        ("qbchain", {"joint_noise": 1e6}, "joint_noise must be in [0, 0.5]"),
        ("qbchain", {"nominal_cube_xy": (50, -50)}, "nominal_cube_xy must lie"),
        ("qbchain", {"cube_yaw_range": True}, "cube_yaw_range must be a finite number"),
        ("dclaw", {"finger_noise": 1e6}, "finger_noise must be in [0, 0.5]"),
        ("dclaw", {"target": 1e3}, "target must be in"),
        ("dclaw", {"episode_length": True}, "episode_length must be a positive int"),
    ],
)
def test_bad_env_config_is_one_line(task, kwargs, message):
    from envs import dclaw, qbchain

    module = qbchain if task == "qbchain" else dclaw
    with pytest.raises(ValueError) as exc:
        module.make_config(**kwargs)
    assert message in _one_line(exc.value)


@pytest.mark.slow
def test_nan_action_is_flagged_and_counted_as_failure():
    import jax.numpy as jnp

    import envs
    from atmom.bc import evaluate as ev

    # One compiled program (the evaluator; an eager MJX reset or step costs more than compiling
    # it): a budget of one step, so the NaN action must flag its run at that very step. The
    # finite reset and step states of the default D'Claw are checked in tests/test_dclaw.py.
    env = envs.make("dclaw", episode_length=3, n_substeps=2)
    assert "nonfinite" in jax.eval_shape(env.reset, jax.random.key(0)).metrics

    def act(p, obs):  # model 0 acts NaN, model 1 holds zeros
        return jnp.where(p["nan"] > 0, jnp.nan, 0.0) * jnp.ones(9)

    stacked = {"nan": jnp.array([1.0, 0.0])}
    out = ev.evaluate(env, stacked, act, [1, 2], budget=1)
    np.testing.assert_array_equal(np.asarray(out.nonfinite), [[True, True], [False, False]])
    assert not np.asarray(out.success)[0].any()


# ------------------------------------------------------------------------- experiment CLI flags


def test_unused_optimizer_flag_is_an_error(tmp_path, capsys):
    from experiments import qbchain_mix

    with pytest.raises(SystemExit) as exc:
        qbchain_mix.main(["--optimizers", "adam", "--out", str(tmp_path / "r")])
    assert exc.value.code == 2
    # argparse prints its usage, then the error on one line.
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--optimizers adam: already one of" in _one_line(err)
    assert not (tmp_path / "r").exists()


def test_summary_only_does_not_create_out(tmp_path, capsys):
    from experiments import reproduce

    out = tmp_path / "nothing_here"
    with pytest.raises(SystemExit):
        reproduce.main(["--summary-only", "--out", str(out)])
    assert "does not exist" in _one_line(capsys.readouterr().err.strip().splitlines()[-1])
    assert not out.exists()


# ----------------------------------------------------------------------------------- signals

SIGTERM_WRITER = """
import sys, numpy as np
from atmom.bc import data as atdata
from atmom.cli import guarded
rng = np.random.default_rng(0)
eps = [atdata.Episode(obs=rng.normal(size=(20000, 12)), actions=rng.normal(size=(20000, 4)),
                      deviation=np.zeros(20000, bool), success=True, operator="expert")
       for _ in range(60)]
print("ready", flush=True)
sys.exit(guarded("writer", lambda: atdata.write(sys.argv[1], eps, {"task": "qbchain_pick_drop"})
                 or 0))
"""


@pytest.mark.parametrize("sig, code, word", [(signal.SIGINT, 130, "interrupted (Ctrl-C)"),
                                             (signal.SIGTERM, 143, "terminated (SIGTERM)")])
def test_a_signal_dropped_inside_a_gc_callback_still_stops_the_run(capsys, sig, code, word):
    # Python drops an exception raised while it runs a weakref or GC callback ("Exception
    # ignored in ..."): a Ctrl-C that lands there (seen in CI, inside JAX's GC callback) let
    # envs.demos finish and write its file. The signal stays pending, and the next safe point
    # acts on it.
    import weakref

    from atmom.cli import check_terminated, guarded

    class Owner:
        pass

    steps = []

    def work():
        owner = Owner()
        weakref.finalize(owner, os.kill, os.getpid(), sig)
        del owner  # the handler's exception is raised inside the finalizer, and dropped
        steps.append("after the drop")
        check_terminated()
        steps.append("past the safe point")
        return 0

    assert guarded("prog", work) == code
    assert steps == ["after the drop"]
    assert word in _one_line(capsys.readouterr().err)


def test_sigterm_during_a_dataset_write_leaves_no_temp_file(tmp_path):
    out = tmp_path / "d.hdf5"
    out.write_bytes(b"previous dataset")
    proc = subprocess.Popen([sys.executable, "-c", SIGTERM_WRITER, str(out)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".tmp-*")) and proc.poll() is None:
        assert time.monotonic() < deadline
        time.sleep(0.005)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "terminated (SIGTERM)" in _one_line(err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.hdf5"]
    assert out.read_bytes() == b"previous dataset"


def _interrupt(cmd, cwd, after_s: float, ready: str | None = None) -> subprocess.CompletedProcess:
    """Run ``cmd``, send SIGINT ``after_s`` seconds in (counted from when ``ready`` first shows
    on its stderr, if given: on a loaded machine the imports alone can take longer than any fixed
    delay, and a Ctrl-C during Python's imports is not the case under test), return it."""
    import threading

    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    err_parts: list[str] = []
    seen = threading.Event()

    def pump():
        for chunk in iter(lambda: proc.stderr.read(1), ""):
            err_parts.append(chunk)
            if ready is not None and not seen.is_set() and ready in "".join(err_parts[-400:]):
                seen.set()

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    if ready is not None:
        assert seen.wait(timeout=600), f"{ready!r} never appeared: {''.join(err_parts)[-500:]}"
    time.sleep(after_s)
    assert proc.poll() is None, "finished before the interrupt"
    proc.send_signal(signal.SIGINT)
    out = proc.stdout.read()
    proc.wait(timeout=300)
    reader.join(timeout=60)
    return subprocess.CompletedProcess(cmd, proc.returncode, out, "".join(err_parts))


@pytest.mark.slow
def test_ctrl_c_on_demos_is_one_line(tmp_path):
    out = tmp_path / "d.hdf5"
    cmd = [sys.executable, "-m", "envs.demos", "--task", "qbchain", "--out", str(out),
           "--expert", "4", "--amateur", "4", "--batch-size", "4"]
    # The progress bar shows once generation has started (under atmom.cli.guarded).
    res = _interrupt(cmd, ROOT, 2, ready="qbchain_pick_drop")
    assert res.returncode == 130, res.stderr[-2000:]
    last = res.stderr.strip().splitlines()[-1]
    assert "interrupted (Ctrl-C)" in last and "Traceback" not in res.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_ctrl_c_on_an_experiment_is_one_line(tmp_path):
    out = tmp_path / "r"
    cmd = [sys.executable, "-m", "experiments.qbchain_clean", "--out", str(out), "--seeds", "1",
           "--runs", "1", "--steps", "100"]
    # Once its dataset's progress bar shows: a fixed delay from the start lands, on a loaded
    # machine, in the imports or deep in an XLA compile (which a Ctrl-C waits out).
    res = _interrupt(cmd, ROOT, 1, ready="qbchain_pick_drop")
    assert res.returncode == 130, res.stderr[-2000:]
    assert "interrupted (Ctrl-C)" in res.stderr and "Traceback" not in res.stderr
    assert not list(out.rglob(".tmp-*")) and not list(out.glob("*.json"))


# ------------------------------------------------------------------ float16 / bfloat16 optimizers


def _family():
    import atmom

    names = ("t_adam", "at_adam", "t_adamw", "at_adamw", "adaterm", "t_sgd", "at_sgd",
             "t_adabelief", "at_adabelief", "t_yogi", "at_yogi", "t_radam", "at_radam")
    return {name: getattr(atmom, name) for name in names}


def _low_precision_params(dtype):
    return {"w": jnp.ones((3, 4), dtype), "b": jnp.zeros((4,), dtype)}


def _final_params(tx, params, scales, steps=20):
    """Params after ``steps`` updates with constant gradients ``scale * 1``, one run per scale."""
    import optax

    def run(scale):
        def step(carry, _):
            p, s = carry
            g = jax.tree.map(lambda x: jnp.full_like(x, scale), p)
            u, s = tx.update(g, s, p)
            return (optax.apply_updates(p, u), s), None

        return jax.lax.scan(step, (params, tx.init(params)), None, length=steps)[0][0]

    return jax.jit(jax.vmap(run))(jnp.asarray(scales, jnp.float32))


# One optimizer per module in the fast tier (optimizers, adaterm, family); all in the full one.
_LOW_PRECISION_FAST = ("at_adam", "adaterm", "at_radam")


@pytest.mark.parametrize("dtype", ["float16", "bfloat16"])
@pytest.mark.parametrize("name", [n if n in _LOW_PRECISION_FAST else
                                  pytest.param(n, marks=pytest.mark.slow) for n in _family()])
def test_low_precision_params_never_give_silent_nan(name, dtype):
    # A stabilising eps below the dtype's smallest normal number is flushed to zero, so a zero
    # gradient gave 0/0 = NaN params with no error (as optax.adam refuses it). Every optimizer of
    # the family either refuses its default eps for these params in one line, or stays finite on
    # zero, tiny and normal gradients; with an eps the dtype can hold it always stays finite.
    dtype = getattr(jnp, dtype)
    factory = _family()[name]
    params = _low_precision_params(dtype)
    scales = [0.0, 1e-4, 1.0, 6e4]
    try:
        out = _final_params(factory(1e-3), params, scales)
    except ValueError as err:
        assert "smallest normal" in _one_line(err) and dtype == jnp.float16
    else:
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(out)), name
    safe = {"eps": 1e-2} if name == "adaterm" else {"eps": 1e-3}
    if "adabelief" in name:
        safe["eps_root"] = 0.0  # its default 1e-16 is flushed too
    out = _final_params(factory(1e-3, **safe), params, scales)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(out)), name
