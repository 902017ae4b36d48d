"""experiments.training_length: the horizon table on hand-made validation curves."""

import numpy as np
import pytest

from experiments import training_length as tl


def test_horizons():
    assert tl.horizons(60_000, 1_000) == [5_000, 10_000, 20_000, 40_000, 60_000]
    assert tl.horizons(4_000, 500) == [4_000]


def test_horizon_table_by_hand():
    steps = np.arange(1, 9) * 1000  # records at 1k .. 8k
    falling = np.linspace(0.0, -7.0, 8)  # best at the last record, whatever the horizon
    dipping = np.array([0.0, -3.0, -2.0, -1.0, -1.0, -1.0, -1.0, -1.0])  # best at 2k
    table = tl.horizon_table(steps, np.stack([falling, dipping]), [4_000, 8_000])
    four, eight = table
    # At 4k: the falling curve peaks at 4k (not before 3k), the dipping one at 2k (before).
    assert four["share_peak_before_last_quarter"] == 0.5
    assert four["median_best_step"] == 3_000
    # At 8k the same; the falling curve still gains 4 nats from 4k to 8k, the dipping one none.
    assert eight["share_peak_before_last_quarter"] == 0.5
    assert four["median_gain_to_longest"] == 2.0 and eight["median_gain_to_longest"] == 0.0
    assert tl.choose_length(table) is None
    assert tl.choose_length(table, share=0.5) == 4_000


def test_nan_records_never_win():
    steps = np.array([1000, 2000, 3000, 4000])
    curve = np.array([[np.nan, -1.0, np.nan, -0.5]])
    (row,) = tl.horizon_table(steps, curve, [4_000])
    assert row["median_best_step"] == 2_000 and row["share_peak_before_last_quarter"] == 1.0


@pytest.mark.parametrize("argv, message", [
    (["--task", "qbchain", "--steps", "1000", "--eval-every", "300"], "multiple of --eval-every"),
    (["--task", "qbchain", "--learning-rate", "-1"], "--learning-rate must be"),
    (["--task", "nope"], "--task"),
    (["--task", "qbchain", "--seeds", "0"], "--seeds"),
])
def test_cli_bad_input_is_one_error_line(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as err:
        tl.main([*argv, "--out", str(tmp_path / "out")])
    assert err.value.code == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]
    assert len(lines) == 1 and message in lines[0]
    assert not (tmp_path / "out").exists()


def test_cli_out_folder_that_cannot_be_made(capsys, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(SystemExit) as err:
        tl.main(["--task", "qbchain", "--out", str(blocker / "out")])
    assert err.value.code == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]
    assert len(lines) == 1 and "output folder" in lines[0]
