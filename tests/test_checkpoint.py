"""Checkpoints: round trips, clear errors for missing/corrupt/mismatched ones, and fit's resume
being bit-identical to an uninterrupted run."""

import json
import os
import shutil
import types
from typing import NamedTuple

import jax
import numpy as np
import pytest
from synthetic import TINY_TRAIN, synthetic_bc  # tests/synthetic.py, a helper beside the tests

from atmom.bc import checkpoint as ckpt
from atmom.bc import fit as atfit
from atmom.bc.fit import clear_program_cache, fit
from atmom.bc.train import TrainConfig, make_train, seed_keys

SEEDS = [1, 2]
TINY = TINY_TRAIN


def synthetic(n_train=300, n_val=60, seed=1):
    """12-d states to 4-d actions."""
    return synthetic_bc(n_train, n_val, seed=seed, scale=2.0)


class Pair(NamedTuple):
    a: np.ndarray
    b: dict


def _tree():
    return Pair(np.arange(6, dtype=np.float32).reshape(2, 3), {"k": np.uint32([7, 8]), "n": None})


def _assert_trees_equal(x, y):
    assert jax.tree.structure(x) == jax.tree.structure(y)
    for a, b in zip(jax.tree.leaves(x), jax.tree.leaves(y), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert np.asarray(a).dtype == np.asarray(b).dtype


def test_round_trip_keeps_structure_values_and_meta(tmp_path):
    ckpt.save(tmp_path / "c", 10, _tree(), {"fingerprint": "abc", "seeds": [1, 2]})
    ckpt.save(tmp_path / "c", 20, _tree()._replace(a=np.ones((2, 3), np.float32)), {"x": 1})
    assert ckpt.latest_step(tmp_path / "c") == 20
    tree, meta = ckpt.restore(tmp_path / "c", _tree(), step=10, expect={"seeds": [1, 2]})
    _assert_trees_equal(tree, _tree())
    assert meta["fingerprint"] == "abc" and meta["step"] == 10
    latest, _ = ckpt.restore(tmp_path / "c", _tree())
    np.testing.assert_array_equal(latest.a, 1.0)
    # Nothing but finished step directories is left behind.
    assert sorted(os.listdir(tmp_path / "c")) == ["10", "20"]


def test_missing_checkpoints_give_clear_errors(tmp_path):
    assert ckpt.latest_step(tmp_path / "nothing") is None
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint directory"):
        ckpt.restore(tmp_path / "nothing", _tree())
    (tmp_path / "empty").mkdir()
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint step"):
        ckpt.restore(tmp_path / "empty", _tree())
    ckpt.save(tmp_path / "c", 10, _tree(), {})
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint step 5"):
        ckpt.restore(tmp_path / "c", _tree(), step=5)


def test_mismatched_checkpoints_give_clear_errors(tmp_path):
    ckpt.save(tmp_path, 10, _tree(), {"fingerprint": "abc"})
    with pytest.raises(ckpt.CheckpointError, match="its fingerprint is 'abc'"):
        ckpt.restore(tmp_path, _tree(), expect={"fingerprint": "xyz"})
    wrong_shape = _tree()._replace(a=np.zeros((3, 2), np.float32))
    with pytest.raises(ckpt.CheckpointError, match=r"array 0 is float32\[2, 3\]"):
        ckpt.restore(tmp_path, wrong_shape)
    wrong_dtype = _tree()._replace(a=np.zeros((2, 3), np.float64))
    with pytest.raises(ckpt.CheckpointError, match="expects float64"):
        ckpt.restore(tmp_path, wrong_dtype)
    with pytest.raises(ckpt.CheckpointError, match="has 2 arrays, this run has 3"):
        ckpt.restore(tmp_path, _tree()._replace(b={"k": 1, "n": 2}))


def _overwrite_files(root, data=b"\x00garbage\xff" * 8):
    n = 0
    for dirpath, _, files in os.walk(root):
        for f in files:
            with open(os.path.join(dirpath, f), "wb") as fh:
                fh.write(data)
            n += 1
    assert n > 0


@pytest.mark.parametrize(
    "part, match", [("arrays", "is damaged: file arrays"), ("meta", "is damaged: file meta")]
)
def test_corrupt_checkpoints_give_clear_errors(tmp_path, part, match):
    ckpt.save(tmp_path, 10, _tree(), {"fingerprint": "abc"})
    _overwrite_files(tmp_path / "10" / part)
    with pytest.raises(ckpt.CheckpointError, match=match):
        ckpt.restore(tmp_path, _tree())


def test_bad_step_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="step must be a non-negative int"):
        ckpt.save(tmp_path, -1, _tree(), {})


def test_checkpointer_keeps_one_manager_for_saves_and_restores(tmp_path, monkeypatch):
    made = []
    real = ckpt._manager
    monkeypatch.setattr(ckpt, "_manager", lambda *a, **k: made.append(1) or real(*a, **k))
    with ckpt.Checkpointer(tmp_path / "c") as c:
        for step in (10, 20, 30):
            c.save(step, _tree()._replace(a=np.full((2, 3), step, np.float32)), {"x": step})
        assert c.all_steps() == [20, 30] and c.latest_step() == 30  # the latest two are kept
        tree, meta = c.restore(_tree(), step=20)
        np.testing.assert_array_equal(tree.a, 20.0)
        assert tree.b["n"] is None and meta["x"] == 20
        moved = c.quarantine(30)
        assert c.latest_step() == 20 and os.path.isdir(moved)
    assert len(made) == 1
    with pytest.raises(ckpt.CheckpointError, match="is closed"):
        c.save(40, _tree(), {})
    c.close()  # closing twice is harmless
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint directory"):
        ckpt.Checkpointer(tmp_path / "missing", create=False)


def test_tree_is_stored_by_path_and_checked_before_reading(tmp_path):
    tree = {"a": np.ones(3, np.float32), "b": np.zeros(2, np.int32)}
    ckpt.save(tmp_path, 1, tree, {})
    # Orbax's own metadata names the arrays by their place in the tree.
    stored = json.loads((tmp_path / "1" / "arrays" / "_METADATA").read_text())["tree_metadata"]
    assert set(stored) == {"('a',)", "('b',)"}
    meta = json.loads((tmp_path / "1" / "meta" / "metadata").read_text())
    assert meta["array_paths"] == ["['a']", "['b']"]
    assert meta["array_specs"] == [["float32", [3]], ["int32", [2]]]
    renamed = {"a": tree["a"], "c": tree["b"]}
    with pytest.raises(ckpt.CheckpointError, match=r"array 1 is \"\['b'\]\" there"):
        ckpt.restore(tmp_path, renamed)


def test_format_2_flat_steps_are_still_read(tmp_path):
    """Steps written before the tree was stored as it is (flat ``leaf_00000`` ... dicts)."""
    import orbax.checkpoint as ocp

    leaves = jax.tree.leaves(_tree())
    flat = {f"leaf_{i:05d}": x for i, x in enumerate(leaves)}
    meta = {"format_version": 2, "step": 5, "fingerprint": "old",
            "array_sha256": [ckpt.array_digest(x) for x in leaves]}
    with ckpt._manager(tmp_path, create=True) as mngr:
        mngr.save(5, args=ocp.args.Composite(arrays=ocp.args.StandardSave(flat),
                                             meta=ocp.args.JsonSave(meta)))
    tree, back = ckpt.restore(tmp_path, _tree(), expect={"fingerprint": "old"})
    _assert_trees_equal(tree, _tree())
    assert back["format_version"] == 2


# ------------------------------------------------------------------------------ fit and resume


@pytest.fixture(scope="module")
def data():
    return synthetic()


@pytest.fixture(scope="module")
def config():
    return TrainConfig(optimizer="at_adam", optimizer_kwargs={"dof_decay": 0.9}, **TINY)


@pytest.fixture(scope="module")
def uninterrupted(config, data):
    return fit(config, data, SEEDS, progress=False)


@pytest.fixture(scope="module")
def interrupted_dir(config, data, tmp_path_factory):
    """A run stopped after its first chunk (of three), as a killed job leaves it."""
    d = tmp_path_factory.mktemp("interrupted") / "run"
    assert fit(config, data, SEEDS, progress=False, checkpoint_dir=str(d), max_chunks=1) is None
    return d


@pytest.mark.slow
def test_fit_matches_vmapped_train(config, data, uninterrupted):
    ref = jax.jit(jax.vmap(make_train(config, data)))(seed_keys(SEEDS))
    assert jax.tree.structure(ref) == jax.tree.structure(uninterrupted)
    # Chunked and whole-run programs compile differently: equal up to float32 rounding.
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(uninterrupted), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    assert uninterrupted.dof is not None


@pytest.mark.slow
def test_resume_after_interruption_is_bit_identical(
    config, data, uninterrupted, interrupted_dir, tmp_path
):
    # A fresh fit call (new programs, as in a new process; state only from disk) continues the
    # stopped run.
    d = str(tmp_path / "run")
    shutil.copytree(interrupted_dir, d)
    assert ckpt.latest_step(d) == 100
    clear_program_cache()
    resumed = fit(config, data, SEEDS, progress=True, checkpoint_dir=d, resume=True)
    assert ckpt.latest_step(d) == 300
    _assert_trees_equal(resumed, uninterrupted)
    # A finished run resumes to the same result without training further.
    _assert_trees_equal(fit(config, data, SEEDS, progress=False, checkpoint_dir=d, resume=True),
                        uninterrupted)


@pytest.mark.slow
def test_fit_reuses_its_programs_and_gives_what_fresh_ones_give(config, data, monkeypatch):
    """A later fit of the same config on other arrays of the same dimensions builds no new
    program, and its result is a fresh program's bit for bit; another config builds its own.
    Each fit reads its data through ``check_data`` once, whether it builds a program or not."""
    from atmom.bc import arrays as atarrays

    built, checked = [], []
    real = atfit._program
    monkeypatch.setattr(atfit, "_program", lambda *a, **k: built.append(a[0]) or real(*a, **k))
    real_check = atarrays.check_data
    for module in (atfit, atarrays):
        monkeypatch.setattr(module, "check_data", lambda d: checked.append(id(d)) or real_check(d))
    other = synthetic(n_train=240, n_val=40, seed=5)  # other values and lengths, same dims
    clear_program_cache()
    fit(config, data, SEEDS, progress=False)
    assert built == [config] and checked == [id(data)]  # a program built: still one check
    reused = fit(config, other, [3], progress=False)
    assert built == [config] and checked == [id(data), id(other)]
    clear_program_cache()
    fresh = fit(config, other, [3], progress=False)
    assert built == [config, config]
    _assert_trees_equal(reused, fresh)
    faster = TrainConfig(**{**TINY, "optimizer": "at_adam", "learning_rate": 1e-2})
    other_run = fit(faster, other, [3], progress=False)
    assert built == [config, config, faster]
    assert not np.array_equal(other_run.best_val_nll, fresh.best_val_nll)


def test_resume_refuses_checkpoints_of_other_runs(config, data, interrupted_dir):
    d = str(interrupted_dir)
    with pytest.raises(ValueError, match="already holds checkpoints"):
        fit(config, data, SEEDS, progress=False, checkpoint_dir=d)
    other = TrainConfig(**{**TINY, "optimizer": "at_adam", "learning_rate": 1e-3})
    with pytest.raises(ckpt.CheckpointError, match="config.learning_rate 0.003 -> 0.001"):
        fit(other, data, SEEDS, progress=False, checkpoint_dir=d, resume=True)
    with pytest.raises(ckpt.CheckpointError, match=r"its seeds is \[1, 2\]"):
        fit(config, data, [1, 3], progress=False, checkpoint_dir=d, resume=True)
    changed = types.SimpleNamespace(**{**vars(data), "actions": data.actions + 1.0})
    with pytest.raises(ckpt.CheckpointError, match="its fingerprint differs: the data arrays"):
        fit(config, changed, SEEDS, progress=False, checkpoint_dir=d, resume=True)
    meta_file = interrupted_dir / "100" / "meta" / "metadata"
    meta = json.loads(meta_file.read_text())
    assert len(meta["fingerprint"]) == 64 and meta["seeds"] == SEEDS


def test_fit_argument_errors(config, data, tmp_path):
    with pytest.raises(FileNotFoundError, match="holds no checkpoint"):
        fit(config, data, SEEDS, progress=False, checkpoint_dir=str(tmp_path / "x"), resume=True)
    with pytest.raises(ValueError, match="needs a checkpoint_dir"):
        fit(config, data, SEEDS, resume=True)
    with pytest.raises(ValueError, match="duplicates"):
        fit(config, data, [1, 1])
    with pytest.raises(ValueError, match="seeds is empty"):
        fit(config, data, [])
    with pytest.raises(ValueError, match="max_chunks"):
        fit(config, data, SEEDS, max_chunks=0)


@pytest.mark.slow
def test_fit_keeps_one_manager_and_closes_it_however_it_ends(config, data, tmp_path, monkeypatch):
    opened, closed = [], []

    class Counting(ckpt.Checkpointer):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            opened.append(self)

        def close(self):
            closed.append(self)
            super().close()

    monkeypatch.setattr(ckpt, "Checkpointer", Counting)
    d = tmp_path / "run"
    assert fit(config, data, SEEDS, progress=False, checkpoint_dir=str(d), max_chunks=2) is None
    assert len(opened) == 1 and closed == opened  # two saves, one manager, closed at the end

    def interrupted(self, step, tree, meta):
        raise KeyboardInterrupt  # Ctrl-C while the resumed run saves its next chunk

    monkeypatch.setattr(Counting, "save", interrupted)
    with pytest.raises(KeyboardInterrupt):
        fit(config, data, SEEDS, progress=False, checkpoint_dir=str(d), resume=True)
    assert len(opened) == 2 and closed == opened
    monkeypatch.undo()
    assert ckpt.all_steps(d) == [100, 200]


def test_documented_checkpointer_example_runs(tmp_path, monkeypatch, capsys):
    import re
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "training.md").read_text()
    (code,) = [b for b in re.findall(r"```python\n(.*?)```", doc, flags=re.S)
               if "Checkpointer(" in b]
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "docs/training.md", "exec"), {})  # the documented code itself
    assert capsys.readouterr().out.split() == ["500", "mine", "5.0"]
    assert ckpt.all_steps(tmp_path / "ckpt") == [400, 500]
