"""The dataset format: round trip, byte determinism, validation errors, atomic writes, the mix."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import h5py
import numpy as np
import pytest

from atmom.bc import data


def _episodes(seed: int, n_expert: int = 5, n_amateur: int = 3, ds: int = 4, da: int = 2):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_expert + n_amateur):
        t = int(rng.integers(3, 9))
        amateur = i >= n_expert
        out.append(
            data.Episode(
                obs=rng.normal(size=(t, ds)),
                actions=rng.normal(size=(t, da)),
                deviation=(rng.random(t) < 0.4) if amateur else np.zeros(t, bool),
                success=True,
                operator="amateur" if amateur else "expert",
                states=rng.normal(size=(t, 3)) if i % 2 == 0 else None,
            )
        )
    return out


META = {"task": "toy_task", "seed": 3, "generator": {"skill": 0.5}}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "toy.hdf5"
    episodes = _episodes(0)
    data.write(path, episodes, META, n_valid_expert=2)
    return path, episodes


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_round_trip(written):
    path, episodes = written
    ds = data.read(path, task="toy_task")
    assert ds.task == "toy_task"
    assert ds.metadata == META
    assert len(ds.episodes) == len(episodes)
    for a, b in zip(ds.episodes, episodes, strict=True):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.deviation, b.deviation)
        assert a.operator == b.operator and a.success == b.success
        if b.states is None:
            assert a.states is None
        else:
            np.testing.assert_array_equal(a.states, b.states)
    assert ds.masks["train_expert"] == (0, 1, 2)
    assert ds.masks["valid_expert"] == (3, 4)
    assert ds.masks["amateur"] == (5, 6, 7)


def test_readable_with_plain_h5py(written):
    path, episodes = written
    with h5py.File(path, "r") as f:
        assert int(f.attrs["schema_version"]) == data.SCHEMA_VERSION
        assert json.loads(f.attrs["metadata"])["seed"] == 3
        demo = f["data/demo_6"]
        assert demo["obs"].dtype == np.float32 and demo["deviation"].dtype == bool
        assert demo.attrs["operator"] == "amateur"
        assert int(demo.attrs["num_samples"]) == episodes[6].num_samples
        assert list(f["mask/valid_expert"][()]) == [b"demo_3", b"demo_4"]
        assert int(f["data"].attrs["total"]) == sum(e.num_samples for e in episodes)


def test_same_input_same_bytes(tmp_path, written):
    path, _ = written
    again = tmp_path / "again.hdf5"
    data.write(again, _episodes(0), META, n_valid_expert=2)
    assert _sha(again) == _sha(path)
    other = tmp_path / "other.hdf5"
    data.write(other, _episodes(1), META, n_valid_expert=2)
    assert _sha(other) != _sha(path)


def test_truncated_and_corrupt_files(tmp_path, written):
    path, _ = written
    raw = path.read_bytes()
    truncated = tmp_path / "truncated.hdf5"
    truncated.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(data.DatasetError, match="truncated|corrupt"):
        data.read(truncated)
    garbage = tmp_path / "garbage.hdf5"
    garbage.write_bytes(b"not an hdf5 file at all" * 10)
    with pytest.raises(data.DatasetError, match="not a readable HDF5"):
        data.read(garbage)
    with pytest.raises(data.DatasetError, match="no such dataset file"):
        data.read(tmp_path / "missing.hdf5")


def test_any_flipped_byte_is_detected_or_harmless(tmp_path, written):
    path, _ = written
    raw = path.read_bytes()
    ref = data.read(path)
    target = tmp_path / "flipped.hdf5"
    detected = 0
    for offset in range(0, len(raw), max(1, len(raw) // 150)):
        damaged = bytearray(raw)
        damaged[offset] ^= 0xFF
        target.write_bytes(bytes(damaged))
        try:
            ds = data.read(target)
        except data.DatasetError:
            detected += 1
            continue
        # Undetected flips must be in bytes the reader does not use (free space, padding).
        assert ds.task == ref.task and ds.metadata == ref.metadata and ds.masks == ref.masks
        for a, b in zip(ds.episodes, ref.episodes, strict=True):
            for field in ("obs", "actions", "deviation"):
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
            assert (a.success, a.operator) == (b.success, b.operator)
    assert detected > 100


def _copy(tmp_path, path, name):
    target = tmp_path / name
    target.write_bytes(path.read_bytes())
    return target


def test_wrong_schema_version(tmp_path, written):
    bad = _copy(tmp_path, written[0], "v99.hdf5")
    with h5py.File(bad, "a") as f:
        f.attrs["schema_version"] = 99
    with pytest.raises(data.DatasetError, match="schema version 99"):
        data.read(bad)


def test_missing_keys(tmp_path, written):
    bad = _copy(tmp_path, written[0], "nokey.hdf5")
    with h5py.File(bad, "a") as f:
        del f["data/demo_2/actions"]
    with pytest.raises(data.DatasetError, match="missing /data/demo_2/actions"):
        data.read(bad)
    bad2 = _copy(tmp_path, written[0], "nomask.hdf5")
    with h5py.File(bad2, "a") as f:
        del f["mask/amateur"]
    with pytest.raises(data.DatasetError, match="missing /mask/amateur"):
        data.read(bad2)


def test_task_mismatch(written):
    with pytest.raises(data.DatasetError, match="for task 'toy_task', expected 'dclaw_turn'"):
        data.read(written[0], task="dclaw_turn")


def test_bad_episodes_rejected():
    with pytest.raises(data.DatasetError, match="disagree on length"):
        data.Episode(np.zeros((3, 2)), np.zeros((4, 1)), np.zeros(3, bool), True, "expert")
    with pytest.raises(data.DatasetError, match="operator must be one of"):
        data.Episode(np.zeros((3, 2)), np.zeros((3, 1)), np.zeros(3, bool), True, "novice")
    with pytest.raises(data.DatasetError, match="non-finite"):
        data.Episode(np.full((3, 2), np.nan), np.zeros((3, 1)), np.zeros(3, bool), True, "expert")


def test_atomic_write_failure_leaves_old_file(tmp_path, written, monkeypatch):
    path = _copy(tmp_path, written[0], "keep.hdf5")
    before = _sha(path)

    def boom(*args, **kwargs):
        raise RuntimeError("interrupted mid-write")

    # Fail once the temporary file is open and partly written.
    monkeypatch.setattr(h5py.Group, "create_group", boom)
    with pytest.raises(RuntimeError, match="interrupted"):
        data.write(path, _episodes(2), META)
    with pytest.raises(RuntimeError, match="interrupted"):
        data.write(tmp_path / "fresh.hdf5", _episodes(2), META)
    monkeypatch.undo()
    assert _sha(path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.hdf5"]


def test_write_rejects_bad_input(tmp_path):
    with pytest.raises(data.DatasetError, match="metadata must contain 'task'"):
        data.write(tmp_path / "x.hdf5", _episodes(0), {"seed": 1})
    with pytest.raises(data.DatasetError, match="n_valid_expert=9"):
        data.write(tmp_path / "x.hdf5", _episodes(0), META, n_valid_expert=9)
    with pytest.raises(data.DatasetError, match="JSON"):
        data.write(tmp_path / "x.hdf5", _episodes(0), {"task": "t", "bad": object()})
    mixed = _episodes(0)[:2] + _episodes(0, ds=5)[:1]
    with pytest.raises(data.DatasetError, match="dims"):
        data.write(tmp_path / "x.hdf5", mixed, META)
    assert list(tmp_path.iterdir()) == []


def test_mix_sizes_alpha_and_flags(written):
    path, episodes = written
    ds = data.read(path)
    m = data.mix(ds, n_expert=2, n_amateur=3)
    n_exp = sum(episodes[i].num_samples for i in (0, 1))
    n_am = sum(episodes[i].num_samples for i in (5, 6, 7))
    assert m.obs.shape == (n_exp + n_am, 4) and m.actions.shape == (n_exp + n_am, 2)
    assert m.obs.dtype == np.float32 and m.actions.dtype == np.float32
    assert m.alpha == pytest.approx(n_am / (n_exp + n_am))
    assert int(m.is_amateur.sum()) == n_am
    assert int(m.deviation.sum()) == sum(int(episodes[i].deviation.sum()) for i in (5, 6, 7))
    assert not m.deviation[~m.is_amateur].any()
    n_val = sum(episodes[i].num_samples for i in (3, 4))
    assert m.val_obs.shape == (n_val, 4) and m.val_actions.shape == (n_val, 2)
    # Pairs are permuted, but the multiset of pairs is exactly the chosen episodes'.
    want = np.concatenate([episodes[i].obs for i in (0, 1, 5, 6, 7)])
    np.testing.assert_array_equal(np.sort(m.obs, axis=0), np.sort(want, axis=0))
    np.testing.assert_allclose(m.obs_mean, want.mean(0), rtol=1e-5)
    assert (m.n_expert, m.n_amateur, m.n_valid) == (2, 3, 2)


def test_mix_deterministic_and_seed_only_permutes(written):
    ds = data.read(written[0])
    a, b = data.mix(ds, 3, 2, seed=4), data.mix(ds, 3, 2, seed=4)
    np.testing.assert_array_equal(a.obs, b.obs)
    c = data.mix(ds, 3, 2, seed=5)
    assert not np.array_equal(a.obs, c.obs)
    np.testing.assert_array_equal(np.sort(a.obs, axis=0), np.sort(c.obs, axis=0))
    assert data.mix(ds, 0, 3).alpha == 1.0 and data.mix(ds, 3, 0).alpha == 0.0


def test_mix_errors(written):
    ds = data.read(written[0])
    with pytest.raises(ValueError, match=r"n_expert=4 must be an integer in \[0, 3\]"):
        data.mix(ds, 4, 0)
    with pytest.raises(ValueError, match=r"n_amateur=9"):
        data.mix(ds, 1, 9)
    with pytest.raises(ValueError, match=r"n_valid=3"):
        data.mix(ds, 1, 1, n_valid=3)
    with pytest.raises(ValueError, match="at least one episode"):
        data.mix(ds, 0, 0)


def test_training_mix_checks_its_arrays(written):
    m = data.mix(data.read(written[0]), 2, 1)
    with pytest.raises(ValueError, match="disagree with obs"):
        dataclasses.replace(m, actions=m.actions[:-1])
    with pytest.raises(ValueError, match="val_obs has"):
        dataclasses.replace(m, val_actions=m.val_actions[:-1])
