"""Minari export: a file's episodes read back with minari.load_dataset, fallbacks, the CLI."""

from __future__ import annotations

import dataclasses
import os
import warnings

import numpy as np
import pytest

from atmom.bc import data

minari = pytest.importorskip(
    "minari", reason="minari is not installed (pip install 'atmom[minari]')")
from atmom.bc import export  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")
META = {"task": "toy_task", "seed": 1}


def _episodes(seed: int = 0, transitions: bool = True):
    rng = np.random.default_rng(seed)
    out = []
    kinds = [(4, "expert", True), (3, "expert", True), (5, "amateur", False), (1, "amateur", True)]
    for t, op, ok in kinds:
        obs = rng.normal(size=(t + 1, 3))
        out.append(data.Episode(
            obs=obs[:-1], actions=rng.normal(size=(t, 2)), deviation=rng.random(t) < 0.5,
            success=ok, operator=op, rewards=rng.random(t) if transitions else None,
            next_obs=obs[1:] if transitions else None))
    return out


@pytest.fixture
def root(tmp_path, monkeypatch):
    folder = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(folder))
    return folder


def test_export_reads_back_with_minari(tmp_path, root):
    path = tmp_path / "toy.hdf5"
    episodes = _episodes()
    data.write(path, episodes, META, n_valid_expert=1)
    out = export.to_minari(path, "atmom/toy_task/demos-v0")
    assert out.total_episodes == 4
    loaded = minari.load_dataset("atmom/toy_task/demos-v0")
    assert loaded.total_episodes == 4 and loaded.total_steps == sum(e.num_samples for e in episodes)
    assert loaded.observation_space.shape == (3,) and loaded.action_space.shape == (2,)
    for ep, e in zip(loaded.iterate_episodes(), episodes, strict=True):
        np.testing.assert_array_equal(ep.observations, np.concatenate([e.obs, e.next_obs[-1:]]))
        np.testing.assert_array_equal(ep.actions, e.actions)
        np.testing.assert_allclose(ep.rewards, e.rewards)
        assert ep.terminations.tolist() == [False] * (e.num_samples - 1) + [e.success]
        assert ep.truncations.tolist() == [False] * (e.num_samples - 1) + [not e.success]
        assert ep.infos["deviation"].tolist() == [False, *e.deviation.tolist()]
        assert ep.infos["amateur"].tolist() == [e.operator == "amateur"] * (e.num_samples + 1)
    assert "toy_task" in loaded.storage.metadata["description"]


def test_spaces_have_the_files_bounds_and_minari_stays_quiet(tmp_path, root):
    path = tmp_path / "bounded.hdf5"
    episodes = [dataclasses.replace(e, actions=np.clip(e.actions, -2.5, 2.5))
                for e in _episodes()]
    facts = {"action_low": [-2.5, -3.0], "action_high": [2.5, 3.0], "obs_low": [None, -9, None],
             "obs_high": [None, 9, None], "obs_keys": [["a", 1], ["b", 2]]}
    data.write(path, episodes, {**META, **facts})
    with warnings.catch_warnings():
        # Every warning Minari would give with the author's fields given is handled.
        warnings.simplefilter("error")
        out = export.to_minari(path, "toy/bounded-v0", author="me", author_email="me@x",
                               code_permalink="https://example.org/code")
    np.testing.assert_array_equal(out.action_space.low, np.float32([-2.5, -3.0]))
    np.testing.assert_array_equal(out.action_space.high, np.float32([2.5, 3.0]))
    np.testing.assert_array_equal(out.observation_space.low, np.float32([-np.inf, -9, -np.inf]))
    text = out.storage.metadata["description"]
    assert "Action bounds: the task's." in text and "a (1), b (2)" in text
    assert "the task's for 1 of 3 components" in text
    # A file that declares no bounds: finite action bounds all the same, the recorded range.
    data.write(tmp_path / "plain.hdf5", episodes, META)
    out = export.to_minari(tmp_path / "plain.hdf5", "toy/plain-bounds-v0")
    actions = np.concatenate([e.actions for e in episodes])
    np.testing.assert_array_equal(out.action_space.low, actions.min(0))
    np.testing.assert_array_equal(out.action_space.high, actions.max(0))
    assert np.isinf(out.observation_space.high).all()
    assert "the recorded actions' range" in out.storage.metadata["description"]


def test_export_a_split_and_a_root_folder(tmp_path, root):
    ds = data.Dataset("toy_task", META, tuple(_episodes()),
                      data.make_masks(_episodes(), n_valid_expert=0))
    other = tmp_path / "elsewhere"
    export.to_minari(ds, "toy/amateur-v0", root=other, split="amateur")
    assert os.environ["MINARI_DATASETS_PATH"] == str(root)  # restored
    assert not root.exists() or not (root / "toy").exists()
    with pytest.MonkeyPatch.context() as m:
        m.setenv("MINARI_DATASETS_PATH", str(other))
        loaded = minari.load_dataset("toy/amateur-v0")
    assert loaded.total_episodes == 2 and loaded.total_steps == 6


def test_files_without_transitions_need_a_fallback(tmp_path, root):
    path = tmp_path / "plain.hdf5"
    episodes = _episodes(transitions=False)
    data.write(path, episodes, META)
    with pytest.raises(data.DatasetError, match="no next_obs.*drop_last_step"):
        export.to_minari(path, "toy/plain-v0")
    with pytest.raises(data.DatasetError, match="no rewards.*fill_rewards"):
        export.to_minari(path, "toy/plain-v0", drop_last_step=True)
    assert not (root / "toy" / "plain-v0").exists()
    export.to_minari(path, "toy/plain-v0", drop_last_step=True, fill_rewards=0.0)
    loaded = minari.load_dataset("toy/plain-v0")
    # The one-step episode has nothing left; the others lost their last step.
    assert loaded.total_episodes == 3
    for ep, e in zip(loaded.iterate_episodes(), episodes[:3], strict=True):
        np.testing.assert_array_equal(ep.observations, e.obs)
        np.testing.assert_array_equal(ep.actions, e.actions[:-1])
        assert not ep.terminations.any() and ep.truncations[-1] and not ep.rewards.any()
    text = loaded.storage.metadata["description"]
    assert "last step of each episode was dropped" in text and "every reward is 0.0" in text


def test_failed_export_leaves_no_dataset(tmp_path, root, monkeypatch):
    path = tmp_path / "toy.hdf5"
    data.write(path, _episodes(), META)
    from minari.dataset._storages.hdf5_storage import HDF5Storage

    def boom(self, episodes):
        raise RuntimeError("disk full")

    monkeypatch.setattr(HDF5Storage, "update_episodes", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        export.to_minari(path, "toy/broken-v0")
    assert not (root / "toy" / "broken-v0").exists()
    monkeypatch.undo()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    export.to_minari(path, "toy/broken-v0")
    # An existing dataset is never replaced or removed.
    with pytest.raises(ValueError, match="already exists"):
        export.to_minari(path, "toy/broken-v0")
    assert minari.load_dataset("toy/broken-v0").total_episodes == 4


def test_cli(tmp_path, root, capsys):
    path = tmp_path / "toy.hdf5"
    data.write(path, _episodes(), META)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert export.main([str(path), "--minari", "toy/cli-v0", "--split", "expert"]) == 0
    assert capsys.readouterr().out.strip() == "toy/cli-v0: 2 episodes, 7 steps"
    assert export.main([str(path), "--minari", "toy/cli-v0"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "already exists" in err and "\n" not in err
    assert export.main([str(tmp_path / "missing.hdf5"), "--minari", "toy/x-v0"]) == 1
    assert "no such dataset file" in capsys.readouterr().err


def test_bad_split(tmp_path, root):
    ds = data.Dataset("toy_task", META, tuple(_episodes()), data.make_masks(_episodes(), 0))
    with pytest.raises(data.DatasetError, match="unknown split 'train'"):
        export.to_minari(ds, "toy/x-v0", split="train")
    empty = dataclasses.replace(ds, masks={**ds.masks, "valid_expert": ()})
    with pytest.raises(data.DatasetError, match="has no episodes"):
        export.to_minari(empty, "toy/x-v0", split="valid_expert")
