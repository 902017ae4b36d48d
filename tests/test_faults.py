"""Fault injection: damaged checkpoints, unwritable, existing and shared outputs, out-of-range
seeds, bad dataset content and arrays, bad env configs, signals on the CLIs (imports and compiled
calls included), a full disk, damaged stored rows and results. Each fault must end in one clear
line (or a failure the caller can see), with nothing lost: earlier files intact, no temporary file
left.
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


def _episodes(n=3, dims=(12, 4), steps=5):
    rng = np.random.default_rng(0)
    # Within qbchain's action and observation bounds (its actuators' ranges).
    return [atdata.Episode(obs=rng.uniform(-0.4, 0.4, (steps, dims[0])),
                           actions=rng.uniform(-0.4, 0.4, (steps, dims[1])),
                           deviation=np.zeros(steps, bool), success=True,
                           operator="expert" if i < n - 1 else "amateur") for i in range(n)]


def _dataset(path, n=3, dims=(12, 4)):
    import envs  # noqa: F401  (registers qbchain's facts, which atmom.bc.data checks files against)

    atdata.write(path, _episodes(n, dims), {"task": "qbchain_pick_drop"}, n_valid_expert=1)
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


def _arrays(**changes):
    rng = np.random.default_rng(0)
    obs, actions = rng.normal(size=(20, 12)).astype(np.float32), rng.normal(size=(20, 4))
    d = dict(obs=obs, actions=actions.astype(np.float32), val_obs=obs[:5],
             val_actions=actions[:5].astype(np.float32))
    return types.SimpleNamespace(**{**d, **changes})


@pytest.mark.parametrize("change, message", [
    # float32 1e20 is finite, its square is not: training gave NaN parameters, best_val_nll=inf.
    ({"actions": np.full((20, 4), 1e20, np.float32)}, "data.actions reach magnitude 1e+20"),
    # float64 1e39 is inf in float32.
    ({"obs": np.full((20, 12), 1e39)}, "data.obs reach magnitude 1e+39"),
    ({"obs": np.ones((20, 12), np.complex64)}, "data.obs must be real numbers, got complex64"),
    ({"obs": np.ones((20, 0)), "val_obs": np.ones((5, 0))}, "data.obs is empty (shape (20, 0))"),
])
def test_check_data_refuses_what_float32_training_cannot_hold(change, message):
    from atmom.bc.arrays import check_data

    with pytest.raises(ValueError) as exc:
        check_data(_arrays(**change))
    assert message in _one_line(exc.value)


@pytest.mark.parametrize("obs, message", [
    (np.ones((6, 12), np.complex128) * 1j, "episode obs must be real numbers, got complex128"),
    (np.ones((6, 0)), "episode obs is empty (shape (3, 0))"),  # the first episode's
    (np.full((6, 12), 1e39), "episode obs reach magnitude 1e+39"),
])
def test_from_arrays_refuses_complex_zero_width_and_huge_obs(obs, message):
    # Complex observations lost their imaginary part silently; zero-width ones ended in numpy's
    # "zero-size array to reduction".
    with pytest.raises(atdata.DatasetError) as exc:
        atdata.from_arrays(obs, np.zeros((6, 4)), [3, 3])
    assert message in _one_line(exc.value)


def test_training_refuses_actions_whose_squares_overflow(tiny_run):
    # Before: NaN parameters and best_val_nll=inf, no error.
    config, data, _ = tiny_run
    huge = types.SimpleNamespace(**{**vars(data), "actions": data.actions * np.float32(1e20)})
    with pytest.raises(ValueError, match="data.actions reach magnitude"):
        fit(config, huge, [1], progress=False)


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
        # int32 on the device: 2**31 overflowed in env.step, naming no field.
        ("qbchain", {"episode_length": 2**31}, "episode_length must be a positive int <= 2**31"),
        ("qbchain", {"n_substeps": 2**31}, "n_substeps must be a positive int <= 2**31 - 1"),
        ("dclaw", {"episode_length": 2**31}, "episode_length must be a positive int <= 2**31"),
        ("dclaw", {"n_substeps": 2**40}, "n_substeps must be a positive int <= 2**31 - 1"),
        ("dclaw", {"impl": "warp", "naconmax": 2**31}, "naconmax must be a positive int <= 2**31"),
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

@pytest.mark.parametrize("sig, code, word", [(signal.SIGINT, 130, "interrupted (Ctrl-C)"),
                                             (signal.SIGTERM, 143, "terminated (SIGTERM)")])
def test_a_signal_dropped_inside_a_gc_callback_still_stops_the_run(capsys, sig, code, word):
    # Python drops an exception raised while it runs a weakref or GC callback ("Exception
    # ignored in ..."): a Ctrl-C that landed there (seen in CI, inside JAX's GC callback) let
    # envs.demos finish and write its file. The signal stays pending, and the next safe point
    # acts on it. Here the signal's exception is raised inside a weakref finalizer, as when Python
    # delivers it there.
    import weakref

    from atmom.cli import _raise_for_signal, check_terminated, guarded

    class Owner:
        pass

    steps = []

    def work():
        owner = Owner()
        weakref.finalize(owner, _raise_for_signal, sig, None)
        del owner  # the exception is raised inside the finalizer, and dropped
        steps.append("after the drop")
        check_terminated()
        steps.append("past the safe point")
        return 0

    assert guarded("prog", work) == code
    assert steps == ["after the drop"]
    assert word in _one_line(capsys.readouterr().err)


BUSY_WRITER = """
import sys, time
from atmom._io import atomic_path
from atmom.cli import guarded, lock_output

def work():
    with lock_output(sys.argv[1]), atomic_path(sys.argv[1] + "/out.bin") as tmp:
        open(tmp, "wb").write(b"partial")
        print("writing", flush=True)
        time.sleep(600)  # a call Python cannot interrupt, as an XLA compile or a training chunk
    return 0

sys.exit(guarded("prog", work))
"""


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_ctrl_c_during_a_long_compiled_call_exits_within_a_second_or_two(tmp_path):
    # A Ctrl-C used to wait for the compiled call that was running (a training chunk of minutes).
    # The command runs in a worker thread: the main thread acts on the signal at once, and after
    # atmom.cli.GRACE_S exits, with the files being written (and the lock) removed.
    from atmom.cli import GRACE_S

    proc = subprocess.Popen([sys.executable, "-c", BUSY_WRITER, str(tmp_path)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "writing"
    assert sorted(p.name for p in tmp_path.iterdir())[0] == ".lock"
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and time.monotonic() - t0 < GRACE_S + 1.5
    assert "interrupted (Ctrl-C); no partial file was left" in _one_line(err)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("moment", ["building", "writing"])
def test_sigterm_during_a_dataset_write_leaves_no_temp_file(tmp_path, monkeypatch, capsys, moment):
    # The file is built in memory, then written atomically: a SIGTERM while HDF5 builds it, or
    # while its bytes go to the temporary file (right after that file's fsync), stops with exit
    # 143 and one line; the older file is intact and no temporary file is left.
    from atmom.cli import guarded

    out = tmp_path / "d.hdf5"
    out.write_bytes(b"previous dataset")
    eps = _episodes(4)
    calls = []

    def kill_at(n, real):
        def wrapper(*args, **kwargs):
            calls.append(1)
            if len(calls) == n:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.5)  # the signal lands here, within atmom.cli.GRACE_S
            return real(*args, **kwargs)
        return wrapper

    if moment == "building":
        monkeypatch.setattr(h5py.Group, "create_dataset", kill_at(10, h5py.Group.create_dataset))
    else:
        monkeypatch.setattr(os, "fsync", kill_at(1, os.fsync))
    assert guarded("writer", lambda: atdata.write(out, eps, {"task": "x"}) or 0) == 143
    assert calls and "terminated (SIGTERM)" in _one_line(capsys.readouterr().err)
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


# --------------------------------------------------------------------------- output and logging


def _command_modules() -> list[str]:
    """Every ``python -m`` command of atmom, envs and experiments (a module with a main block)."""
    found = []
    for package in ("atmom", "envs", "experiments"):
        for path in sorted(Path(ROOT, package).rglob("*.py")):
            if 'if __name__ == "__main__":' in path.read_text():
                found.append(".".join(path.relative_to(ROOT).with_suffix("").parts))
    return found


@pytest.mark.parametrize("module", _command_modules())
def test_every_command_has_quiet(module, capsys):
    # The report commands (across_runs, rerun, dose, digests, the expert and audit reports ...)
    # had no --quiet, no output lock and no signal handling.
    import importlib

    with pytest.raises(SystemExit) as info:
        importlib.import_module(module).main(["--help"])
    assert info.value.code == 0
    assert "--quiet" in capsys.readouterr().out, module


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_a_report_command_refuses_an_output_in_use(tmp_path, capsys):
    from experiments import across_runs

    out = tmp_path / "cmp.json"
    proc = subprocess.Popen([sys.executable, "-c", LOCK_HOLDER, str(out)], cwd=ROOT,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        code = across_runs.main([str(tmp_path), str(tmp_path), "--experiment", "qbchain_clean",
                                 "--out", str(out)])
    finally:
        proc.kill()
        proc.wait(timeout=60)
        proc.stdout.close()
    assert code != 0
    assert f"in use by another process (pid {proc.pid}" in _one_line(capsys.readouterr().err)
    assert not out.exists()


def test_cli_output_goes_through_logging_and_quiet_keeps_warnings(capsys):
    # The packages log (one logger each); a command line shows info and up on stderr, one line a
    # record, --quiet only warnings; outside a command line nothing is added to the loggers.
    import logging

    from atmom.cli import LOGGERS, guarded, quiet

    def run(be_quiet):
        def go():
            quiet(be_quiet)
            logging.getLogger("experiments").info("[x] a progress line")
            logging.getLogger("envs").warning("envs.demos: a warning")
            return 0
        return guarded("prog", go)

    assert run(False) == 0
    assert capsys.readouterr().err.splitlines() == ["[x] a progress line",
                                                    "envs.demos: a warning"]
    assert run(True) == 0
    assert capsys.readouterr().err.splitlines() == ["envs.demos: a warning"]
    assert all(not logging.getLogger(n).handlers for n in LOGGERS)


def test_fit_shows_no_bar_off_a_terminal_by_default(tiny_run, capfd):
    config, data, _ = tiny_run
    fit(config, data, [1, 2])  # progress=None: a bar on a terminal only; pytest's stderr is not
    assert capfd.readouterr().err == ""


def test_atomic_writes_flush_the_file_then_the_folder(tmp_path, monkeypatch):
    # Temp file + rename survives a crash, not a power loss, unless the file is on the disk before
    # the rename (fsync of the file) and the rename is (fsync of the folder).
    from atmom import _io

    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", os.fspath(src), os.fspath(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    target = tmp_path / "sub" / "f.json"
    _io.atomic_write_bytes(target, b"{}")
    assert target.read_bytes() == b"{}"
    (_, tmp), (_, src, dst), last = events
    assert tmp == src and os.path.dirname(src) == str(target.parent) and dst == str(target)
    assert last == ("fsync", str(target.parent))
    # The dataset writer and the checkpoint manifest go through it too.
    events.clear()
    atdata.write(tmp_path / "d.hdf5", _episodes(), {"task": "x"}, n_valid_expert=1)
    assert [e[0] for e in events] == ["fsync", "replace", "fsync"]
    events.clear()
    ckpt.save(tmp_path / "ck", 10, _tree(), {})
    manifest = [e for e in events if e[0] == "replace" and e[2].endswith(ckpt.MANIFEST)]
    assert manifest and events[events.index(manifest[0]) + 1] == ("fsync", str(tmp_path / "ck/10"))


# --------------------------------------------------------------------------------- output locks


def test_a_second_writer_of_one_output_is_refused_naming_the_holder(tmp_path, capsys,
                                                                     monkeypatch):
    # Two processes on one --out both exited 0 and mixed their rows. Each CLI takes --out's lock
    # (atmom.cli.lock_output) before writing; a second one ends in one line naming the holder.
    from atmom.cli import OutputLocked, lock_output
    from envs import demos
    from experiments import qbchain_clean, reproduce

    out = tmp_path / "r"
    out.mkdir()
    with lock_output(str(out)):
        holder = (out / ".lock").read_text()
        assert f'"pid": {os.getpid()}' in holder
        with pytest.raises(OutputLocked) as exc, lock_output(str(out)):
            pass
        line = _one_line(exc.value)
        assert f"pid {os.getpid()}" in line and "since" in line and str(out) in line
        for main, argv in ((qbchain_clean.main, ["--steps", "20"]),
                           (reproduce.main, ["--only", "qbchain_clean", "--steps", "30"])):
            assert main([*argv, "--out", str(out)]) == 1
            assert f"in use by another process (pid {os.getpid()}" in _one_line(
                capsys.readouterr().err)
        dataset = tmp_path / "d.hdf5"
        monkeypatch.setattr(demos, "write_dataset", lambda *a, **k: pytest.fail("generated"))
        with lock_output(str(dataset)):
            assert demos.main(["--task", "qbchain", "--out", str(dataset)]) == 1
            assert "in use by another process" in _one_line(capsys.readouterr().err)
    # Released, and the lock files removed.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"] and not list(out.iterdir())


LOCK_HOLDER = """
import sys, time
from atmom.cli import lock_output
with lock_output(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(600)
"""


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_a_lock_left_by_a_killed_process_is_stale(tmp_path, caplog):
    # flock's lock ends with its holder, however it ends: a file left by a SIGKILL-ed holder is
    # taken over, with a line naming the holder that left it.
    from atmom.cli import lock_output

    proc = subprocess.Popen([sys.executable, "-c", LOCK_HOLDER, str(tmp_path)], cwd=ROOT,
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    proc.kill()
    proc.wait(timeout=60)
    proc.stdout.close()
    assert (tmp_path / ".lock").exists()
    with caplog.at_level("INFO", logger="atmom"), lock_output(str(tmp_path)):
        pass
    assert f"left by pid {proc.pid}" in caplog.text and "no longer running" in caplog.text
    assert not (tmp_path / ".lock").exists()


# -------------------------------------------------------------------- signals: start-up and rows


@pytest.mark.parametrize("cmd", [
    ["envs.demos", "--task", "qbchain", "--out", "{out}/d.hdf5"],
    ["experiments.qbchain_clean", "--out", "{out}/r"],
])
def test_ctrl_c_while_a_cli_imports_is_one_line(tmp_path, cmd):
    # Before atmom.cli.guarded runs (jax, brax and mujoco are imported first): a 36-line traceback,
    # or a KeyboardInterrupt dropped in XLA's GC callback, after which the command went on.
    cmd = [sys.executable, "-m", *(c.format(out=tmp_path) for c in cmd)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted (Ctrl-C)" in _one_line(err)
    assert list(tmp_path.iterdir()) == []
    # Importing atmom elsewhere (here: under pytest) left Python's own handler alone.
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_ctrl_c_while_a_console_script_imports_is_one_line(tmp_path):
    # A console script's wrapper imports atmom before guarded runs: a traceback before.
    script = tmp_path / "bin" / "atmom-export"
    script.parent.mkdir()
    script.write_text("import sys\nfrom atmom._extras import export_command\n"
                      "sys.exit(export_command())\n")
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.Popen([sys.executable, str(script), str(out / "d.hdf5"), "--minari",
                             "atmom/x-v0"], cwd=out, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "atmom.bc.export: interrupted (Ctrl-C)" in _one_line(err)
    assert list(out.iterdir()) == []


@pytest.fixture
def fake_study(monkeypatch):
    """Experiment rows "computed" by a stand-in (its calls recorded, each entry padded with
    ``fake_study.pad`` numbers), no dataset or env to load: what runs around compute_row."""
    from experiments import results, runner

    calls = []
    monkeypatch.setattr(runner.Cache, "dataset", lambda self, out, gen, progress, compact=False: (
        types.SimpleNamespace(episodes=[]), os.path.join(out, "datasets", "d.hdf5")))
    monkeypatch.setattr(runner.Context, "digest", lambda self, i, data="all": "0" * 16)
    monkeypatch.setattr(runner.Context, "budget", 40)
    monkeypatch.setattr(runner.Context, "success_rule", "ever")

    def compute(ctx, i, row, seeds):
        calls.append(row.key)
        if calls == fake_study.interrupt_at:
            # A Ctrl-C whose KeyboardInterrupt Python dropped (inside XLA's GC callback).
            from atmom import cli
            cli._pending.append(signal.SIGINT)
        return {"key": row.key, "numbers": list(range(fake_study.pad))}

    monkeypatch.setattr(runner, "compute_row", compute)
    monkeypatch.setattr(runner, "assemble", lambda ctx, *a, **k: results.write_result(
        ctx.cfg.out, ctx.cfg.name, {"rows": len(ctx.done)}, b"") and {})
    fake_study.calls, fake_study.pad, fake_study.interrupt_at = calls, 10, None
    return fake_study


EXPERIMENT = ["--seeds", "2", "--runs", "1", "--steps", "10", "--quiet"]


def test_no_row_trains_after_a_dropped_ctrl_c(tmp_path, fake_study, capsys):
    # Two more rows trained and the result was written after such a Ctrl-C: now the row it came
    # in is kept and the run stops there.
    from experiments import qbchain_clean

    out = tmp_path / "r"
    fake_study.interrupt_at = ["adam"]
    assert qbchain_clean.main([*EXPERIMENT, "--out", str(out)]) == 130
    assert "interrupted (Ctrl-C)" in capsys.readouterr().err.splitlines()[-1]
    assert fake_study.calls == ["adam"]
    assert [p.name for p in (out / "qbchain_clean" / "rows").iterdir()] == [
        "36E+0A__adam__seeds1-2.json"]
    assert not list(out.glob("*.json")) and not list(out.rglob(".tmp-*"))


# ------------------------------------------------------------------------------------ full disk


class SmallDisk(type(Path())):
    """A mounted tmpfs folder; :meth:`fill` leaves ``leave`` bytes free (a ballast file)."""

    def fill(self, leave: int) -> None:
        import shutil

        ballast = self / "ballast"
        ballast.unlink(missing_ok=True)
        with open(ballast, "wb") as f:
            f.write(b"\0" * max(shutil.disk_usage(self).free - leave, 0))


@pytest.fixture
def small_disk(tmp_path):
    """A 4 MiB tmpfs (mounting needs root; CI runs as root and sets ATMOM_REQUIRE_TMPFS=1, so
    that these tests fail there instead of skipping)."""
    disk = SmallDisk(tmp_path / "disk")
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(disk)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        reason = f"cannot mount a tmpfs here ({mounted.stderr.strip() or 'not root'})"
        if os.environ.get("ATMOM_REQUIRE_TMPFS"):
            pytest.fail(reason)
        pytest.skip(reason)
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def test_disk_full_during_a_dataset_write(small_disk, capfd, monkeypatch):
    # HDF5 writing to a full disk left its temporary file and crashed (segfault) or ended in
    # h5py's error text; the file is built in memory and written atomically instead.
    from envs import demos

    out = small_disk / "d.hdf5"
    atdata.write(out, _episodes(), {"task": "x"}, n_valid_expert=1)
    before = out.read_bytes()
    small_disk.fill(leave=64 * 1024)
    with pytest.raises(OSError) as exc:
        atdata.write(out, _episodes(steps=4000), {"task": "x"}, n_valid_expert=1)
    assert str(out) in _one_line(exc.value) and "No space left" in str(exc.value)
    # The command line: one line naming the path.
    monkeypatch.setattr(demos, "write_dataset", lambda path, *a, **k: atdata.write(
        path, _episodes(steps=4000), {"task": "x"}, n_valid_expert=1))
    capfd.readouterr()
    assert demos.main(["--task", "qbchain", "--out", str(out), "--force"]) == 1
    line = _one_line(capfd.readouterr().err)
    assert f"no space left on the device of {out}" in line and "earlier files are intact" in line
    assert out.read_bytes() == before
    assert sorted(p.name for p in small_disk.iterdir()) == ["ballast", "d.hdf5"]


def test_disk_full_in_an_experiment_keeps_the_rows_written(small_disk, fake_study, capfd):
    from experiments import qbchain_clean

    out = small_disk / "r"
    out.mkdir()
    fake_study.pad = 30_000  # about 200 kB a row file
    small_disk.fill(leave=300_000)
    assert qbchain_clean.main([*EXPERIMENT, "--out", str(out)]) == 1
    line = _one_line(capfd.readouterr().err)
    rows = out / "qbchain_clean" / "rows"
    assert f"no space left on the device of {rows / '36E+0A__t_adam__seeds1-2.json'}" in line
    assert fake_study.calls == ["adam", "t_adam"]
    assert [p.name for p in rows.iterdir()] == ["36E+0A__adam__seeds1-2.json"]
    assert not list(out.rglob(".tmp-*")) and not list(out.glob("*.json"))
    # The row written before is intact, and a rerun with space reuses it.
    small_disk.fill(leave=3_000_000)
    assert qbchain_clean.main([*EXPERIMENT, "--out", str(out)]) == 0
    assert fake_study.calls[2:] == ["t_adam", "at_adam_0.999"]


def test_disk_full_while_fit_checkpoints(tiny_run, small_disk, capfd, monkeypatch):
    # orbax on a full disk: a 35-44-line traceback from its threads ("Event loop is closed"), and
    # its *.orbax-checkpoint-tmp folder left behind.
    config, data, _ = tiny_run
    d = small_disk / "run"
    assert fit(config, data, [1, 2], progress=False, checkpoint_dir=str(d), max_chunks=1) is None
    small_disk.fill(leave=64 * 1024)
    with pytest.raises(OSError) as exc:
        fit(config, data, [1, 2], progress=False, checkpoint_dir=str(d), resume=True)
    assert str(d) in _one_line(exc.value) and "No space left" in str(exc.value)
    err = capfd.readouterr().err
    assert "Traceback" not in err and "Event loop" not in err
    assert sorted(os.listdir(d)) == ["100"]
    # The step written before is intact: with space again, the run resumes from it.
    small_disk.fill(leave=3_000_000)
    _equal_trees(fit(config, data, [1, 2], progress=False, checkpoint_dir=str(d), resume=True),
                 tiny_run[2])
    small_disk.fill(leave=64 * 1024)
    steps = sorted(os.listdir(d))
    # Past the space check (another writer filled the disk meanwhile): orbax fails, its folder
    # is removed, one error.
    import shutil

    monkeypatch.setattr(shutil, "disk_usage", lambda p: types.SimpleNamespace(free=1 << 40))
    with pytest.raises(OSError, match="No space left on device"):
        ckpt.save(d, 400, _tree(), {})
    assert sorted(os.listdir(d)) == steps
    assert "Traceback" not in capfd.readouterr().err


# ---------------------------------------------------------------------- stored rows and results


def _row_file(tmp_path, fake_study):
    from experiments import qbchain_clean

    out = tmp_path / "r"
    assert qbchain_clean.main([*EXPERIMENT, "--out", str(out)]) == 0
    return out, out / "qbchain_clean" / "rows" / "36E+0A__adam__seeds1-2.json"


@pytest.mark.parametrize("damage, message", [
    (lambda d: {**d, "entry": {**d["entry"], "numbers": [999, *d["entry"]["numbers"][1:]]}},
     "does not match its sha256 (damaged or edited)"),
    (lambda d: [d], "holds a JSON list, not an object"),
    (lambda d: {k: v for k, v in d.items() if k != "entry"}, "'entry' is missing"),
    (lambda d: {**d, "row_schema_version": 1}, "row_schema_version 1, this code reads 2"),
    (lambda d: {k: v for k, v in d.items() if k != "sha256"}, "no sha256"),
    (None, "unreadable (JSONDecodeError"),
])
def test_a_damaged_row_is_refused_in_one_line_and_computed_again(tmp_path, fake_study, capsys,
                                                                 damage, message):
    # An edited row's numbers were used as they were (the fingerprint covers the row's identity,
    # not its numbers); a JSON list or a row without entry ended in a traceback.
    import json

    from experiments import qbchain_clean

    out, path = _row_file(tmp_path, fake_study)
    assert fake_study.calls == ["adam", "t_adam", "at_adam_0.999"]
    if damage is None:
        path.write_text(path.read_text()[:100])
    else:
        path.write_text(json.dumps(damage(json.loads(path.read_text()))))
    capsys.readouterr()
    assert qbchain_clean.main([*EXPERIMENT, "--out", str(out)]) == 0
    line = _one_line(capsys.readouterr().err)  # a warning: shown under --quiet too
    assert message in line and str(path) in line and "computing the row again" in line
    assert fake_study.calls[3:] == ["adam"]  # only the damaged row, and it is intact again
    assert json.loads(path.read_text())["entry"]["numbers"][0] == 0


@pytest.mark.parametrize("damage, message", [
    (lambda d: {**d, "schema_version": 99}, "schema_version 99, this code reads 1, 2"),
    (lambda d: {**d, "conditions": {}}, "'conditions' is missing or not a JSON list"),
    (lambda d: {**d, "timings": {**d["timings"], "total_s": 1.0}}, "does not match its sha256"),
    (lambda d: {k: v for k, v in d.items() if k != "sha256"}, "no sha256"),
    (None, "unreadable (JSONDecodeError"),
])
def test_summary_only_refuses_a_damaged_result_in_one_line(tmp_path, capsys, damage, message):
    # A results file of schema_version 99 was summarised; a truncated one ended in a 33-line
    # traceback.
    import json
    import shutil

    from experiments import reproduce

    path = tmp_path / "qbchain_clean.json"
    shutil.copy(ROOT / "docs/results/decisive/qbchain_clean.json", path)
    argv = ["--summary-only", "--only", "qbchain_clean", "--out", str(tmp_path)]
    assert reproduce.main(argv) == 0
    summary = (tmp_path / "summary.md").read_bytes()
    if damage is None:
        path.write_text(path.read_text()[:1000])
    else:
        path.write_text(json.dumps(damage(json.loads(path.read_text()))))
    capsys.readouterr()
    assert reproduce.main(argv) == 1
    line = _one_line(capsys.readouterr().err)
    assert message in line and str(path) in line
    assert (tmp_path / "summary.md").read_bytes() == summary


def test_the_row_migration_gives_the_committed_files(tmp_path):
    # docs/results/migrate_rows.py turned the committed rows of row schema 1 (with the retired
    # "fused_step": false in their identity) into these, numbers untouched: undo it for one row
    # and migrate it again.
    import importlib.util
    import json

    from experiments import results

    spec = importlib.util.spec_from_file_location("migrate_rows",
                                                  ROOT / "docs/results/migrate_rows.py")
    migrate = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(migrate)
    committed = ROOT / "docs/results/decisive/qbchain_clean/rows"
    new = next(iter(sorted(committed.iterdir()))).read_bytes()
    old = json.loads(new)
    del old["sha256"]
    old["identity"]["train"]["fused_step"] = False
    old.update(row_schema_version=1, fingerprint=results.fingerprint(old["identity"]))
    path = tmp_path / "row.json"
    path.write_bytes(results.to_json(old) + (b"\n" if new.endswith(b"\n") else b""))
    assert migrate.migrate_file(str(path)) is not None
    assert path.read_bytes() == new
    assert migrate.migrate_file(str(path)) is None  # current: left alone
