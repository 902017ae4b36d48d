"""experiments.length_effect: one experiment's rows at two training lengths, compared by seed."""

import json
import os
import shutil

import numpy as np
import pytest

from experiments import length_effect as le
from experiments import results

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROWS = os.path.join(ROOT, "docs", "results", "decisive", "qbchain_mix", "rows")
FILES = ("36E+34A__adam__seeds1-32.json", "36E+34A__at_adam_0.999__seeds1-32.json")


def _copy(folder, steps=None, flip=None):
    """The committed 20 000-step rows of Adam and At-Adam λ=0.999 (seeds 1-32) under ``folder``;
    ``steps`` rewrites their training length, ``flip`` (row key -> seeds) turns every run of
    those models into a success."""
    rows = os.path.join(folder, "qbchain_mix", "rows")
    os.makedirs(rows)
    for name in FILES:
        with open(os.path.join(ROWS, name)) as f:
            stored = json.load(f)
        e = stored["entry"]
        if steps is not None:
            e["train_config"]["num_steps"] = steps
        for seed in (flip or {}).get(e["optimizer"], ()):
            i = e["seeds"].index(seed)
            e["success_per_run"][i] = [True] * len(e["success_per_run"][i])
        stored["sha256"] = results.checksum(stored)  # sealed again: a row as a run writes it
        with open(os.path.join(rows, name), "w") as f:
            json.dump(stored, f)
    return str(folder)


def test_changes_are_paired_by_seed(tmp_path):
    short = le.load_arms(_copy(tmp_path / "short"), "qbchain_mix")
    flip = {"at_adam_0.999": range(1, 9)}
    long = le.load_arms(_copy(tmp_path / "long", steps=60_000, flip=flip), "qbchain_mix")
    out = le.length_effect("qbchain_mix", short, long)
    assert out["steps"] == [20_000, 60_000]
    arms = {a["row"]: a for a in out["arms"]}
    assert arms["adam"]["success"]["change"]["point"] == 0.0  # the same rows
    assert arms["adam"]["val_nll"]["change"]["point"] == 0.0
    before = le.per_seed(short[("36E+34A", "at_adam_0.999")], "success")
    expected = np.mean([1.0 - before[s] for s in range(1, 9)]) * 8 / 32
    got = arms["at_adam_0.999"]["success"]["change"]
    assert got["n"] == 32 and got["point"] == pytest.approx(expected)
    central = [c for c in out["claims"] if c["text"] == "36E+34A: At-Adam λ=0.999 > Adam"]
    assert len(central) == 1
    c = central[0]
    assert c["n"] == 32 and c["change"]["point"] == pytest.approx(expected)
    assert c["long"]["point"] - c["short"]["point"] == pytest.approx(expected)
    text = le.format_markdown(out)
    assert "60000 against 20000" in text and "At-Adam λ=0.999 > Adam" in text


def test_bad_folders_are_one_line_errors(tmp_path, capsys):
    short = _copy(tmp_path / "short")
    with pytest.raises(SystemExit):
        le.main(["--experiment", "qbchain_mix", short, short])
    assert "must be the shorter run" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        le.main(["--experiment", "qbchain_mix", short, str(tmp_path / "none")])
    assert "no row files of qbchain_mix" in capsys.readouterr().err
    bad = tmp_path / "bad"
    shutil.copytree(short, bad)
    (bad / "qbchain_mix" / "rows" / FILES[0]).write_text("{")
    with pytest.raises(SystemExit):
        le.main(["--experiment", "qbchain_mix", str(bad), short])
    assert "not a row file" in capsys.readouterr().err


def test_cli_writes_json_and_prints_the_table(tmp_path, capsys):
    short = _copy(tmp_path / "short")
    long = _copy(tmp_path / "long", steps=60_000)
    out = tmp_path / "effect.json"
    assert le.main(["--experiment", "qbchain_mix", short, long, "--out", str(out)]) == 0
    assert json.loads(out.read_text())["steps"] == [20_000, 60_000]
    assert "| 36E+34A | Adam | 32 |" in capsys.readouterr().out
