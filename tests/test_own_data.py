"""docs/training.md "Your own data": its code blocks run as written (data blocks in the fast tier,
the training block with them in the slow one)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "training.md"


def _blocks() -> list[str]:
    text = DOC.read_text()
    section = text.split("\n## Your own data\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, flags=re.S)


def _run(blocks, tmp_path, monkeypatch) -> dict:
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    for code in blocks:
        exec(compile(code, str(DOC), "exec"), ns)  # the documented code itself
    return ns


def test_section_has_the_three_blocks():
    blocks = _blocks()
    assert len(blocks) == 3
    assert "from_arrays" in blocks[0] and "make_train" in blocks[1]
    assert "read_robomimic" in blocks[2]


def test_data_blocks_run_as_documented(tmp_path, monkeypatch, capsys):
    blocks = _blocks()
    ns = _run([blocks[0], blocks[2]], tmp_path, monkeypatch)
    out = capsys.readouterr().out.splitlines()
    # The printed values are the ones the comments in the doc claim.
    assert out == ["(1040, 6) (160, 6) alpha=0.23", "Lift (240, 13) (60, 13)"]
    from atmom.bc import data

    back = data.read(tmp_path / "my_demos.hdf5")
    assert back.masks == ns["ds"].masks and back.task == "my_task"
    np.testing.assert_array_equal(data.mix(back, 20, 6).obs, ns["mix"].obs)
    assert ns["ext"].metadata["obs_keys"] == [["object", 10], ["robot0_eef_pos", 3]]


@pytest.mark.slow
def test_all_blocks_run_as_documented(tmp_path, monkeypatch):
    ns = _run(_blocks(), tmp_path, monkeypatch)
    nll = np.asarray(ns["result"].best_val_nll)
    assert nll.shape == (3,) and np.all(np.isfinite(nll))
    # The short run learns the expert mapping: its actions are closer than predicting the mean.
    err = np.asarray(ns["policy"].act(ns["best"], ns["mix"].val_obs)) - ns["mix"].val_actions
    base = ns["mix"].val_actions - ns["mix"].val_actions.mean(0)
    assert np.mean(err**2) < 0.5 * np.mean(base**2)
