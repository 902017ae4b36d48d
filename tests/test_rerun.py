"""experiments.rerun: two runs of the same rows, compared by seed."""

import json
import os

import numpy as np
import pytest
from test_length_effect import _copy  # the committed rows, copied and edited

from experiments import rerun
from experiments.length_effect import per_seed


def test_rerun_pairs_by_seed_and_measures_agreement(tmp_path):
    first = rerun.load_arms(_copy(tmp_path / "a"), "qbchain_mix")
    flip = {"adam": range(1, 17)}
    second = rerun.load_arms(_copy(tmp_path / "b", flip=flip), "qbchain_mix")
    out = rerun.compare_runs("qbchain_mix", first, second)
    arms = {a["row"]: a for a in out["arms"]}
    same = arms["at_adam_0.999"]["success"]
    assert same["change"]["point"] == 0.0 and same["same"] == 1.0
    assert same["r"] == pytest.approx(1.0)
    before = per_seed(first[("36E+34A", "adam")], "success")
    gained = [1.0 - before[s] for s in range(1, 17)]
    adam = arms["adam"]["success"]
    assert adam["n"] == 32 and adam["change"]["point"] == pytest.approx(np.mean(gained) / 2)
    # Seeds already at 100 % stay equal when flipped; the others change.
    assert adam["same"] == pytest.approx(1 - np.count_nonzero(gained) / 32)
    assert arms["adam"]["val_nll"]["change"]["point"] == 0.0
    central = [c for c in out["claims"] if c["text"] == "36E+34A: At-Adam λ=0.999 > Adam"][0]
    assert central["second"]["point"] - central["first"]["point"] == pytest.approx(
        -np.mean(gained) / 2)
    assert central["change"]["point"] == pytest.approx(-np.mean(gained) / 2)
    text = rerun.format_markdown([out])
    assert "| qbchain_mix | 36E+34A | Adam | 32 |" in text and "difference, first run" in text


def test_correlation_needs_variation():
    assert rerun._correlation([1.0, 1.0, 1.0], [0.5, 0.2, 0.1]) is None
    assert rerun._correlation([0.1, 0.2], [0.1, 0.2]) is None
    assert rerun._correlation([0.1, 0.2, 0.4], [0.4, 0.2, 0.1]) == pytest.approx(-13 / 14)


def test_cli_finds_shared_experiments_and_writes_json(tmp_path, capsys):
    a, b = _copy(tmp_path / "a"), _copy(tmp_path / "b")
    out = tmp_path / "rerun.json"
    assert rerun.main([a, b, "--out", str(out)]) == 0
    payload = json.loads(out.read_text())
    assert [p["experiment"] for p in payload] == ["qbchain_mix"]
    assert "Two runs of the same rows" in capsys.readouterr().out


def test_bad_input_is_one_line_errors(tmp_path, capsys):
    a = _copy(tmp_path / "a")
    longer = _copy(tmp_path / "longer", steps=60_000)
    with pytest.raises(SystemExit):
        rerun.main([a, longer])
    assert "training settings differ" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        rerun.main([a, str(tmp_path / "none")])
    assert "is not a folder" in capsys.readouterr().err
    os.makedirs(tmp_path / "empty")
    with pytest.raises(SystemExit):
        rerun.main([a, str(tmp_path / "empty")])
    assert "no experiment has rows in both" in capsys.readouterr().err
