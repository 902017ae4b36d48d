"""The dataset format: round trip, byte determinism, validation errors, atomic writes, the mix."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import h5py
import numpy as np
import pytest

from atmom.bc import data


def _episodes(seed: int, n_expert: int = 5, n_amateur: int = 3, ds: int = 4, da: int = 2,
              transitions: bool = True):
    """Tiny random episodes; ``transitions``: with rewards and next_obs (what a rollout gives)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_expert + n_amateur):
        t = int(rng.integers(3, 9))
        amateur = i >= n_expert
        obs = rng.normal(size=(t + 1, ds))
        out.append(
            data.Episode(
                obs=obs[:-1],
                actions=rng.normal(size=(t, da)),
                deviation=(rng.random(t) < 0.4) if amateur else np.zeros(t, bool),
                success=True,
                operator="amateur" if amateur else "expert",
                states=rng.normal(size=(t, 3)) if i % 2 == 0 else None,
                rewards=rng.random(t) if transitions else None,
                next_obs=obs[1:] if transitions else None,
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
        for field in ("states", "rewards", "next_obs"):
            if getattr(b, field) is None:
                assert getattr(a, field) is None
            else:
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert ds.masks["train_expert"] == (0, 1, 2)
    assert ds.masks["valid_expert"] == (3, 4)
    assert ds.masks["amateur"] == (5, 6, 7)


def test_readable_with_plain_h5py(written):
    path, episodes = written
    with h5py.File(path, "r") as f:
        assert int(f.attrs["schema_version"]) == data.SCHEMA_VERSION
        assert json.loads(f.attrs["metadata"])["seed"] == 3
        demo = f["data/demo_6"]
        assert demo["obs/obs"].dtype == np.float32 and demo["deviation"].dtype == bool
        np.testing.assert_array_equal(demo["obs/obs"][()], episodes[6].obs)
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


def test_compressed_file_reads_the_same_and_is_reproducible(tmp_path, written):
    # write(compress=True): gzip under the same layout, plain h5py and read() see the same arrays,
    # the same input gives the same bytes.
    path, episodes = written
    first, again = tmp_path / "a.hdf5", tmp_path / "b.hdf5"
    for p in (first, again):
        data.write(p, episodes, META, n_valid_expert=2, compress=True)
    assert _sha(first) == _sha(again) != _sha(path)
    with h5py.File(first, "r") as f:
        assert f["data/demo_0/actions"].compression == "gzip"
    plain, packed = data.read(path), data.read(first)
    for a, b in zip(plain.episodes, packed.episodes, strict=True):
        for field in ("obs", "actions", "deviation", "states", "rewards", "next_obs"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert data.mix(plain, 3, 3, seed=1).digest == data.mix(packed, 3, 3, seed=1).digest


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


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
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
            for field in ("obs", "actions", "deviation", "rewards", "next_obs"):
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


def test_digest_pins_exactly_the_pairs_trained_on(written):
    ds = data.read(written[0])
    a, b = data.mix(ds, 3, 2, seed=4), data.mix(ds, 3, 2, seed=4)
    assert a.digest == b.digest and len(a.digest) == 16
    # Another order, one changed value, another validation set or dtype: another digest.
    assert data.mix(ds, 3, 2, seed=5).digest != a.digest
    bumped = a.actions.copy()
    bumped[0, 0] = np.nextafter(bumped[0, 0], np.float32(np.inf))
    assert dataclasses.replace(a, actions=bumped).digest != a.digest
    assert data.mix(ds, 3, 2, seed=4, n_valid=1).digest != a.digest
    assert dataclasses.replace(a, obs=a.obs.astype(np.float64)).digest != a.digest


def test_glitch_replaces_an_exact_share_within_bounds_and_flags_it(written):
    m = data.mix(data.read(written[0]), 3, 0)
    low, high = np.array([-1.0, 5.0]), np.array([1.0, 6.0])
    g = data.glitch(m, 0.25, low, high, seed=3)
    changed = np.any(g.actions != m.actions, axis=1)
    k = int(round(0.25 * m.num_pairs))
    assert int(g.deviation.sum()) == k and not m.deviation.any()
    np.testing.assert_array_equal(changed, g.deviation)
    assert np.all((g.actions[changed] >= low) & (g.actions[changed] <= high))
    np.testing.assert_array_equal(g.obs, m.obs)
    np.testing.assert_array_equal(g.val_actions, m.val_actions)
    assert g.digest != m.digest
    # Reproducible, nested across rates for one seed, another seed another draw; rate 0 no-op.
    np.testing.assert_array_equal(data.glitch(m, 0.25, low, high, seed=3).actions, g.actions)
    small = data.glitch(m, 0.1, low, high, seed=3)
    assert np.all(g.deviation[small.deviation])
    np.testing.assert_array_equal(small.actions[small.deviation], g.actions[small.deviation])
    assert not np.array_equal(data.glitch(m, 0.25, low, high, seed=4).deviation, g.deviation)
    assert data.glitch(m, 0.0, low, high).digest == m.digest


def test_glitch_errors(written):
    m = data.mix(data.read(written[0]), 3, 0)
    with pytest.raises(ValueError, match=r"rate must be a number in \[0, 1\)"):
        data.glitch(m, 1.0, [-1, -1], [1, 1])
    with pytest.raises(ValueError, match="low < high, 2 each"):
        data.glitch(m, 0.1, [-1, 1], [1, 1])
    with pytest.raises(ValueError, match="low < high, 2 each"):
        data.glitch(m, 0.1, [-1], [1])
    with pytest.raises(ValueError, match="low < high"):
        data.glitch(m, 0.1, [-np.inf, -1], [1, 1])


def test_training_mix_checks_its_arrays(written):
    m = data.mix(data.read(written[0]), 2, 1)
    with pytest.raises(ValueError, match="disagree with obs"):
        dataclasses.replace(m, actions=m.actions[:-1])
    with pytest.raises(ValueError, match="val_obs has"):
        dataclasses.replace(m, val_actions=m.val_actions[:-1])


# --------------------------------------------------------------------------- robomimic's layout


def _robomimic_view(path):
    """The file as robomimic's loaders see it (robomimic.utils.dataset.SequenceDataset and
    robomimic.utils.file_utils, v0.3): demos listed from /data and sorted by the number after
    ``demo_``, ``num_samples`` per demo, ``obs/<key>`` and ``next_obs/<key>`` per obs key,
    ``actions``/``rewards``/``dones`` cast to float32, ``env_args`` a JSON dict, masks decoded."""
    with h5py.File(path, "r") as f:
        demos = list(f["data"].keys())
        demos = [demos[i] for i in np.argsort([int(d[5:]) for d in demos])]
        env_meta = json.loads(f["data"].attrs["env_args"])
        first = f[f"data/{list(f['data'].keys())[0]}"]
        shapes = {k: first[f"obs/{k}"].shape[1:] for k in sorted(first["obs"])}
        ac_dim = first["actions"].shape[1]
        episodes = {}
        for ep in demos:
            g = f[f"data/{ep}"]
            episodes[ep] = {
                "num_samples": g.attrs["num_samples"],
                "obs": {k: g[f"obs/{k}"][()] for k in shapes},
                "next_obs": {k: g[f"next_obs/{k}"][()] for k in shapes},
                **{k: g[k][()].astype("float32") for k in ("actions", "rewards", "dones")},
            }
        masks = {k: [e.decode("utf-8") for e in np.array(f[f"mask/{k}"][:])] for k in f["mask"]}
    return demos, env_meta, shapes, ac_dim, episodes, masks


def test_robomimic_loaders_view(written):
    path, episodes = written
    demos, env_meta, shapes, ac_dim, eps, masks = _robomimic_view(path)
    assert demos == [f"demo_{i}" for i in range(len(episodes))]
    assert set(env_meta) == {"env_name", "type", "env_kwargs"}
    assert env_meta["env_name"] == "toy_task"
    assert shapes == {"obs": (4,)} and ac_dim == 2
    for i, e in enumerate(episodes):
        got = eps[f"demo_{i}"]
        assert got["num_samples"] == e.num_samples == got["actions"].shape[0]
        np.testing.assert_array_equal(got["obs"]["obs"], e.obs)
        np.testing.assert_array_equal(got["next_obs"]["obs"], e.next_obs)
        np.testing.assert_array_equal(got["actions"], e.actions)
        np.testing.assert_array_equal(got["rewards"], e.rewards)
        assert got["dones"].tolist() == [0.0] * (e.num_samples - 1) + [1.0]
    assert masks["train"] == ["demo_0", "demo_1", "demo_2", "demo_5", "demo_6", "demo_7"]
    assert masks["valid"] == masks["valid_expert"] == ["demo_3", "demo_4"]
    with h5py.File(path, "r") as f:
        assert int(f["data"].attrs["total"]) == sum(e.num_samples for e in episodes)
        assert json.loads(f["data"].attrs["obs_keys"]) == ["obs"]


# A task as an application registers it (envs does so for its robots): 4 observation components
# in two named slices, the second bounded, and 2 bounded actions.
TOY_FACTS = {"task": "toy_task", "obs_dim": 4, "action_dim": 2,
             "obs_keys": [["pos", 1], ["vel", 3]], "action_low": [-3.0, -3.0],
             "action_high": [3.0, 3.0], "obs_low": [None, -9.0, -9.0, -9.0],
             "obs_high": [None, 9.0, 9.0, 9.0]}


@pytest.fixture
def registered(monkeypatch):
    monkeypatch.setitem(data.TASK_FACTS, "toy_task", TOY_FACTS)
    monkeypatch.setitem(data.TASK_FACTS, "toy", TOY_FACTS)


def test_a_registered_task_names_obs_keys_and_is_checked(tmp_path, registered):
    eps = _episodes(1, n_expert=2, n_amateur=1)
    path = tmp_path / "t.hdf5"
    data.write(path, eps, {"task": "toy_task"}, n_valid_expert=1)
    _, env_meta, shapes, _, got, _ = _robomimic_view(path)
    assert env_meta == {"env_name": "toy_task", "type": None, "env_kwargs": {}}
    assert shapes == {"pos": (1,), "vel": (3,)}
    np.testing.assert_array_equal(
        np.concatenate([got["demo_2"]["obs"][k] for k in ("pos", "vel")], axis=1), eps[2].obs)
    back = data.read(path, task="toy")
    np.testing.assert_array_equal(back.episodes[2].next_obs, eps[2].next_obs)
    # The task's facts hold for arrays and files alike; a file's own facts must agree with them.
    big = [dataclasses.replace(e, actions=e.actions * 0 + 4.0) for e in eps]
    with pytest.raises(data.DatasetError, match=r"action component 0 = 4 at step 0, outside its "
                       r"bounds \[-3, 3\]"):
        data.write(tmp_path / "x.hdf5", big, {"task": "toy_task"})
    with pytest.raises(data.DatasetError, match="metadata action_high .* disagrees with task "
                       "toy_task's"):
        data.write(tmp_path / "x.hdf5", eps, {"task": "toy_task", "action_high": [5.0, 5.0]})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.hdf5"]
    # A file of the task written before its facts were registered is checked on reading.
    del data.TASK_FACTS["toy_task"], data.TASK_FACTS["toy"]
    data.write(tmp_path / "old.hdf5", big, {"task": "toy_task", "obs_keys": [["pos", 1],
                                                                          ["vel", 3]]})
    data.TASK_FACTS["toy_task"] = TOY_FACTS
    with pytest.raises(data.DatasetError, match="old.hdf5: episode 0 has action component 0"):
        data.read(tmp_path / "old.hdf5")


def test_from_arrays_and_write_agree_on_a_task(tmp_path, registered):
    rng = np.random.default_rng(0)
    obs, actions = rng.normal(size=(6, 3)), rng.normal(size=(6, 2))
    for make in (lambda: data.from_arrays(obs, actions, [3, 3], task="toy"),
                 lambda: data.write(tmp_path / "x.hdf5", data.from_arrays(
                     obs, actions, [3, 3]).episodes, {"task": "toy_task"})):
        with pytest.raises(data.DatasetError, match="^episodes have obs/action dims 3/2, task "
                           "toy_task has 4/2$"):
            make()
    ds = data.from_arrays(rng.uniform(-1, 1, (6, 4)), rng.uniform(-1, 1, (6, 2)), [3, 3],
                          task="toy")
    assert ds.task == "toy_task" and ds.metadata == TOY_FACTS
    data.write(tmp_path / "mine.hdf5", ds.episodes, ds.metadata)
    assert data.read(tmp_path / "mine.hdf5").metadata == TOY_FACTS


def test_task_facts_of_the_metadata(tmp_path):
    """Facts a file declares (no task registered) hold for its episodes; a file keeps its obs
    layout."""
    path = tmp_path / "k.hdf5"
    meta = {**META, "obs_keys": [["pos", 1], ["vel", 3]], "obs_low": [None, -9, -9, -9],
            "obs_high": [None, 9, 9, 9]}
    env_args = {"env_name": "toy_task", "type": 2, "env_kwargs": {"a": 1}}
    data.write(path, _episodes(0), meta, env_args=env_args)
    with h5py.File(path, "r") as f:
        assert f["data/demo_0/obs/pos"].shape[1] == 1 and f["data/demo_0/obs/vel"].shape[1] == 3
        assert json.loads(f["data"].attrs["env_args"]) == env_args
    back = data.read(path)
    np.testing.assert_array_equal(back.episodes[0].obs, _episodes(0)[0].obs)
    assert data.task_facts(back.episodes, back.task, back.metadata) == {
        "obs_dim": 4, "action_dim": 2, **{k: meta[k] for k in ("obs_keys", "obs_low",
                                                                "obs_high")}}
    for bad, match in (([("pos", 1), ("vel", 2)], "add up to the observation dim 4"),
                       ([("pos", 2), ("pos", 2)], "distinct"), ([("a/b", 4)], "without '/'")):
        with pytest.raises(data.DatasetError, match=match):
            data.write(tmp_path / "x.hdf5", _episodes(0), {**META, "obs_keys": bad})
    for bad, match in (({"obs_dim": 5}, "^episodes have obs/action dims 4/2, task toy_task "
                                        "has 5/2$"),
                       ({"obs_low": [-0.1] * 4, "obs_high": [0.1] * 4}, "has obs component"),
                       ({"action_low": [-9, -9], "action_high": [9, None]}, "2 bounds with low "
                                                                            "<= high, finite"),
                       ({"obs_low": [0.0], "obs_high": [1.0]}, "must be 4 bounds")):
        with pytest.raises(data.DatasetError, match=match):
            data.write(tmp_path / "x.hdf5", _episodes(0), {**META, **bad})
    with pytest.raises(data.DatasetError, match="env_kwargs"):
        data.write(tmp_path / "x.hdf5", _episodes(0), META, env_args={"env_name": "toy_task"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k.hdf5"]
    # A file whose metadata says another layout than its obs groups is refused.
    bad = _copy(tmp_path, path, "layout.hdf5")
    with h5py.File(bad, "a") as f:
        f["data"].attrs["obs_keys"] = json.dumps(["vel", "pos"])
    with pytest.raises(data.DatasetError, match="obs keys .* differ from the task facts'"):
        data.read(bad)


def test_transitions_all_or_none(tmp_path):
    eps = _episodes(0)
    eps[3] = dataclasses.replace(eps[3], rewards=None)
    with pytest.raises(data.DatasetError, match="episode 3 lacks rewards"):
        data.write(tmp_path / "x.hdf5", eps, META)
    plain = _episodes(0, transitions=False)
    data.write(tmp_path / "p.hdf5", plain, META)
    ds = data.read(tmp_path / "p.hdf5")
    assert all(e.rewards is None and e.next_obs is None for e in ds.episodes)
    with h5py.File(tmp_path / "p.hdf5", "r") as f:
        assert "next_obs" not in f["data/demo_0"] and "rewards" not in f["data/demo_0"]
        assert f["data/demo_0/dones"][-1] == 1
    with pytest.raises(data.DatasetError, match="next_obs must have shape"):
        dataclasses.replace(plain[0], next_obs=plain[0].obs[:-1])


def test_inconsistent_robomimic_fields_are_caught(tmp_path, written):
    bad = _copy(tmp_path, written[0], "dones.hdf5")
    with h5py.File(bad, "a") as f:
        f["data/demo_1/dones"][0] = 1
    with pytest.raises(data.DatasetError, match="dones must be 0 except 1 at the last step"):
        data.read(bad)
    bad = _copy(tmp_path, written[0], "train.hdf5")
    with h5py.File(bad, "a") as f:
        del f["mask/train"]
        f["mask/train"] = np.array([b"demo_0"], dtype="S16")
    with pytest.raises(data.DatasetError, match="mask/train disagrees"):
        data.read(bad)
    bad = _copy(tmp_path, written[0], "key.hdf5")
    with h5py.File(bad, "a") as f:
        f["data"].attrs["obs_keys"] = json.dumps(["velocity"])
    with pytest.raises(data.DatasetError, match="missing /data/demo_0/obs/velocity"):
        data.read(bad)


# --------------------------------------------------------------------------- older files


def _write_v1(path, episodes, meta, n_valid_expert):
    """A file of schema version 1 (flat obs array, no env_args, dones or robomimic masks), as the
    first format wrote it."""
    meta_json = json.dumps(meta, sort_keys=True)
    masks = data.make_masks(episodes, n_valid_expert)
    with h5py.File(path, "w", libver=("v110", "v110")) as f:
        f.attrs["schema_version"] = 1
        f.attrs["task"] = meta["task"]
        f.attrs["metadata"] = meta_json
        f.attrs["metadata_sha256"] = hashlib.sha256(meta_json.encode()).hexdigest()
        g = f.create_group("data")
        g.attrs["total"] = sum(e.num_samples for e in episodes)
        g.attrs["num_episodes"] = len(episodes)
        for i, e in enumerate(episodes):
            d = g.create_group(f"demo_{i}")
            d["obs"], d["actions"], d["deviation"] = e.obs, e.actions, e.deviation
            if e.states is not None:
                d["states"] = e.states
            d.attrs.update(num_samples=e.num_samples, success=e.success, operator=e.operator)
        for key, idx in masks.items():
            f[f"mask/{key}"] = np.array([f"demo_{i}".encode() for i in idx], dtype="S16")


def test_schema_version_1_still_reads(tmp_path):
    episodes = _episodes(0, transitions=False)
    path = tmp_path / "v1.hdf5"
    _write_v1(path, episodes, META, 2)
    ds = data.read(path, task="toy_task")
    assert ds.masks == data.make_masks(episodes, 2)
    for a, b in zip(ds.episodes, episodes, strict=True):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.actions, b.actions)
        assert a.rewards is None and a.next_obs is None
    # The same episodes written today read back the same.
    data.write(tmp_path / "v2.hdf5", episodes, META, n_valid_expert=2)
    now = data.read(tmp_path / "v2.hdf5")
    assert now.masks == ds.masks and all(
        np.array_equal(a.obs, b.obs) for a, b in zip(now.episodes, ds.episodes, strict=True))


def test_unknown_version_says_how_to_regenerate(tmp_path, written):
    bad = _copy(tmp_path, written[0], "v0.hdf5")
    with h5py.File(bad, "a") as f:
        f.attrs["schema_version"] = 0
    with pytest.raises(data.DatasetError, match=r"schema version 0 .*python -m envs.demos"):
        data.read(bad)


# --------------------------------------------------------------------------- other files


def _external_file(path):
    """A robomimic-style file as another tool writes it: demos from demo_1 with a gap, obs keys
    of several widths and an image key, rewards (T,), dones, train/valid masks, no atmom attrs."""
    rng = np.random.default_rng(7)
    lengths = {"demo_1": 5, "demo_2": 4, "demo_10": 6, "demo_3": 3}
    with h5py.File(path, "w") as f:
        data_group = f.create_group("data")
        data_group.attrs["env_args"] = json.dumps(
            {"env_name": "Lift", "type": 1, "env_kwargs": {}})
        data_group.attrs["total"] = sum(lengths.values())
        for name, t in lengths.items():
            g = data_group.create_group(name)
            g["obs/robot0_eef_pos"] = rng.normal(size=(t, 3))
            g["obs/object"] = rng.normal(size=(t, 10)).astype(np.float32)
            g["obs/agentview_image"] = rng.integers(0, 255, (t, 8, 8, 3), dtype=np.uint8)
            g["actions"] = rng.uniform(-1, 1, (t, 7))
            g["rewards"] = np.zeros(t)
            g["dones"] = np.eye(t, dtype=np.int64)[-1]
            g.attrs["num_samples"] = t
        f["mask/train"] = np.array([b"demo_1", b"demo_2", b"demo_10"])
        f["mask/valid"] = np.array([b"demo_3"])
        f["mask/worse"] = np.array([b"demo_10"])
    return lengths


def test_read_robomimic_external_file(tmp_path):
    path = tmp_path / "lift.hdf5"
    lengths = _external_file(path)
    with pytest.raises(data.DatasetError, match=r"agentview_image has shape \(5, 8, 8, 3\)"):
        data.read_robomimic(path)
    ds = data.read_robomimic(path, obs_keys=["object", "robot0_eef_pos"], amateur_mask="worse")
    assert ds.task == "Lift" and ds.metadata["obs_keys"] == [["object", 10], ["robot0_eef_pos", 3]]
    # robomimic's order: by demo number.
    assert [e.num_samples for e in ds.episodes] == [lengths[f"demo_{i}"] for i in (1, 2, 3, 10)]
    assert ds.masks == {"expert": (0, 1, 2), "amateur": (3,), "train_expert": (0, 1),
                        "valid_expert": (2,)}
    with h5py.File(path, "r") as f:
        want = np.concatenate([f["data/demo_2/obs/object"][()],
                               f["data/demo_2/obs/robot0_eef_pos"][()]], axis=1)
    np.testing.assert_allclose(ds.episodes[1].obs, want)
    m = data.mix(ds, n_expert=2, n_amateur=1)
    assert m.obs.shape == (5 + 4 + 6, 13) and m.val_obs.shape == (3, 13) and m.actions.shape[1] == 7
    with pytest.raises(data.DatasetError, match="missing /mask/test"):
        data.read_robomimic(path, obs_keys=["object"], valid_mask="test")
    # Written as atmom's file, it keeps its obs layout.
    data.write(tmp_path / "ours.hdf5", ds.episodes, ds.metadata)
    with h5py.File(tmp_path / "ours.hdf5", "r") as f:
        assert f["data/demo_1/obs/object"].shape == (4, 10)
    np.testing.assert_array_equal(data.read(tmp_path / "ours.hdf5").episodes[1].obs,
                                  ds.episodes[1].obs)


def test_read_robomimic_of_our_file_matches_read(written):
    path, _ = written
    ours = data.read(path)
    theirs = data.read_robomimic(path, valid_mask="valid_expert", amateur_mask="amateur")
    assert theirs.masks == ours.masks and theirs.task == ours.task
    for a, b in zip(theirs.episodes, ours.episodes, strict=True):
        assert a.operator == b.operator
        for field in ("obs", "actions", "deviation", "rewards", "next_obs"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))


def test_from_arrays(tmp_path):
    rng = np.random.default_rng(0)
    obs, actions = rng.normal(size=(20, 3)), rng.normal(size=(20, 2))
    ds = data.from_arrays(obs, actions, [5, 5, 4, 6], n_valid_expert=1,
                          amateur=[False, True, False, False])
    assert ds.masks == {"expert": (0, 2, 3), "amateur": (1,), "train_expert": (0, 2),
                        "valid_expert": (3,)}
    np.testing.assert_array_equal(ds.episodes[3].obs, obs[14:].astype(np.float32))
    m = data.mix(ds, n_expert=2, n_amateur=1)
    assert m.num_pairs == 14 and m.val_obs.shape == (6, 3)
    data.write(tmp_path / "mine.hdf5", ds.episodes, ds.metadata, n_valid_expert=1)
    assert data.read(tmp_path / "mine.hdf5").masks == ds.masks
    with pytest.raises(data.DatasetError, match="add up to 20"):
        data.from_arrays(obs, actions, [5, 5])
    with pytest.raises(data.DatasetError, match="same N"):
        data.from_arrays(obs, actions[:-1], [20])
    with pytest.raises(data.DatasetError, match="2 flags for 1 episodes"):
        data.from_arrays(obs, actions, [20], amateur=[True, False])


@pytest.mark.slow
@pytest.mark.parametrize("task", ["qbchain_pick_drop", "dclaw_turn"])
def test_obs_keys_name_the_envs_observation(task):
    """The names of the registry's obs keys say what the envs' observation holds in each slice:
    the env's observation function on a simulator state of random positions, velocities and
    forces. The registered facts are the env's dims and action bounds."""
    jnp = pytest.importorskip("jax.numpy")
    envs = pytest.importorskip("envs")
    env = envs.make(task)
    facts = data.TASK_FACTS[task]
    assert (env.observation_size, env.action_size) == (facts["obs_dim"], facts["action_dim"])
    np.testing.assert_array_equal(np.asarray(env.ctrl_range),
                                  np.float32([facts["action_low"], facts["action_high"]]))
    obs_keys = envs.get_task(task).obs_keys
    rng = np.random.default_rng(0)
    d = env._make_data()
    d = d.replace(**{k: jnp.asarray(rng.uniform(-1, 1, getattr(d, k).shape), jnp.float32)
                     for k in ("qpos", "qvel", "actuator_force")})
    # D'Claw's target is drawn per episode (its target_range): pass one off the nominal target.
    target = None if task == "qbchain_pick_drop" else jnp.float32(env.config.target + 0.3)
    obs = np.asarray(env._obs(d) if target is None else env._obs(d, target))
    bounds = np.cumsum([0] + [w for _, w in obs_keys])
    part = {k: obs[bounds[j]:bounds[j + 1]] for j, (k, _) in enumerate(obs_keys)}
    n = env.action_size
    np.testing.assert_array_equal(part["joint_pos"], np.asarray(d.qpos[:n]))
    np.testing.assert_array_equal(part["joint_vel"], np.asarray(d.qvel[:n]))
    if task == "qbchain_pick_drop":
        np.testing.assert_array_equal(part["actuator_force"], np.asarray(d.actuator_force[:4]))
        return
    metrics = env._metrics(d, target)
    theta, target = float(metrics["valve_angle"]), float(target)
    np.testing.assert_allclose(part["valve_target"], [target, np.cos(target), np.sin(target)],
                               rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(part["valve_angle"], [theta, np.cos(theta), np.sin(theta)],
                               rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(part["valve_vel"], [float(metrics["valve_vel"])], rtol=1e-6)
    assert part["valve_success"][0] == float(metrics["success"])
    np.testing.assert_allclose(part["angle_error"], [float(metrics["angle_error"])], rtol=1e-6)
