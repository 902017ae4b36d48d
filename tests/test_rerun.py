"""experiments.rerun: two runs of the same rows, compared by seed."""

import json
import os
import shutil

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


DATASET = os.path.join(os.path.dirname(os.path.dirname(__file__)), "docs", "results",
                       "decisive", "datasets", "qbchain_seed0_92f2d11788.hdf5")


def test_verdicts_judge_each_run_on_its_own_models(tmp_path, capsys):
    a = _copy(tmp_path / "a")
    b = _copy(tmp_path / "b", flip={"adam": range(1, 33)})  # Adam succeeds everywhere
    for folder in (a, b):  # the committed demos: judging needs them, and collecting is slow
        os.makedirs(os.path.join(folder, "datasets"))
        shutil.copy(DATASET, os.path.join(folder, "datasets"))
    out = tmp_path / "rerun.json"
    assert rerun.main([a, b, "--verdicts", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    (payload,) = json.loads(out.read_text())
    by_text = {v["text"]: v for v in payload["verdicts"]}
    central = by_text["36E+34A: At-Adam λ=0.999 > Adam"]
    arms = [rerun.load_arms(f, "qbchain_mix") for f in (a, b)]
    for side, run in zip(("first", "second"), arms, strict=True):
        at = per_seed(run[("36E+34A", "at_adam_0.999")], "success")
        adam = per_seed(run[("36E+34A", "adam")], "success")
        diff = np.mean([at[s] - adam[s] for s in range(1, 33)])
        assert central[side]["difference"] == pytest.approx(diff)
        assert central[side]["n_models"] == 32
    # Adam at 100 % against At-Adam's committed seeds: far below, the claim contradicted.
    assert central["second"]["verdict"] == "contradicted"
    assert central["first"]["verdict"] != "contradicted" and not central["same"]
    # The rows of t-Adam and At-Adam λ=0.9 are not in either copy.
    t_adam = by_text["36E+34A: t-Adam (k=1) > Adam"]
    assert t_adam["first"] == t_adam["second"] == {"verdict": "not run"}
    assert not t_adam["same"]
    assert "Each run's own verdicts" in text and "**contradicted** | no |" in text
    # The val_nll claim is untouched by the flip: the same verdict in both.
    assert by_text["36E+34A: At-Adam λ=0.999 > Adam [val_nll]"]["same"]


def test_a_run_kept_as_results_json_only_gives_the_same_arms(tmp_path, capsys):
    committed = os.path.join(os.path.dirname(DATASET), os.pardir)
    only_json = tmp_path / "json"
    os.makedirs(only_json)
    shutil.copy(os.path.join(committed, "qbchain_clean.json"), only_json)
    from_rows = rerun.load_arms(committed, "qbchain_clean")
    from_json = rerun.load_arms(str(only_json), "qbchain_clean")
    assert sorted(from_json) == sorted(from_rows) and len(from_rows) == 3
    for key, entry in from_rows.items():
        for metric in ("success", "val_nll"):
            assert per_seed(from_json[key], metric) == per_seed(entry, metric)
        assert from_json[key]["train_config"] == entry["train_config"]
    assert rerun._experiments_in(str(only_json)) == {"qbchain_clean"}
    # The comparison of the committed rows with themselves, read the two ways: no change.
    out = rerun.compare_runs("qbchain_clean", from_rows, from_json)
    assert all(a["success"]["same"] == 1.0 for a in out["arms"])
    (only_json / "qbchain_clean.json").write_text('{"conditions": [{"mix": "36E+0A"}]}')
    with pytest.raises(SystemExit):
        rerun.main([committed, str(only_json)])
    assert "not qbchain_clean's results with per-seed conditions" in capsys.readouterr().err
