"""experiments.across_runs: several runs of one experiment, each claim per run and pooled."""

import json
import os

import numpy as np
import pytest
from test_length_effect import _copy  # the committed rows, copied and edited

from experiments import across_runs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RUNS = [os.path.join(ROOT, "docs", "results", *p) for p in
        (("decisive",), ("rerun", "cpu_qbchain_clean"), ("rerun", "gpu_qbchain_clean"))]


def test_each_run_is_judged_as_its_runner_judged_it(tmp_path, capsys):
    out = tmp_path / "across.json"
    assert across_runs.main([*RUNS, "--experiment", "qbchain_clean", "--out", str(out)]) == 0
    payload = json.loads(out.read_text())
    assert payload["runs"] == RUNS
    for run, folder in enumerate(RUNS):
        # The rows (or, for the GPU run, the results JSON) give back the claims the runner wrote.
        with open(os.path.join(folder, "qbchain_clean.json")) as f:
            written = {c["text"]: c for c in json.load(f)["claims"]}
        for c in payload["claims"]:
            mine = c["per_run"][run]
            assert mine["difference"] == pytest.approx(written[c["text"]]["difference"])
            assert mine["n_models"] == written[c["text"]]["n_models"]
            assert mine["ci_95"] == pytest.approx(written[c["text"]]["ci_95"])
            sd = written[c["text"]]["per_seed_difference_sd"]
            assert mine["se"] == pytest.approx(sd / np.sqrt(mine["n_models"]))
    central = next(c for c in payload["claims"]
                   if c["text"] == "clean data, η=0: At-Adam λ=0.999 > Adam")
    points = [r["difference"] for r in central["per_run"]]
    assert central["pool"]["runs"] == 3
    assert central["pool"]["mean"] == pytest.approx(np.mean(points))
    assert central["pool"]["sd"] == pytest.approx(np.std(points, ddof=1))
    text = capsys.readouterr().out
    assert "each run's estimate on its own models" in text and "DerSimonian-Laird" in text


def test_runs_missing_an_arm_skip_its_claims(tmp_path):
    # Two copies of qbchain_mix's Adam and At-Adam rows: only the claims on those two arms.
    a, b = _copy(tmp_path / "a"), _copy(tmp_path / "b", flip={"adam": range(1, 9)})
    runs = [(f, across_runs.run_claims(f, "qbchain_mix")) for f in (a, b)]
    payload = across_runs.across_runs("qbchain_mix", runs)
    texts = [c["text"] for c in payload["claims"]]
    assert "36E+34A: At-Adam λ=0.999 > Adam" in texts
    assert not any("t-Adam (k=1)" in t or "λ=0.9 >" in t for t in texts)
    central = payload["claims"][texts.index("36E+34A: At-Adam λ=0.999 > Adam")]
    first, second = (r["difference"] for r in central["per_run"])
    assert second < first  # Adam gained seeds 1-8 in the second copy


def test_bad_input_is_one_line_errors(tmp_path, capsys):
    a = _copy(tmp_path / "a")
    longer = _copy(tmp_path / "longer", steps=60_000)
    for argv, message in [([a, "--experiment", "qbchain_mix"], "at least 2 result folders"),
                          ([a, str(tmp_path / "none"), "--experiment", "qbchain_mix"],
                           "is not a folder"),
                          ([a, longer, "--experiment", "qbchain_mix"], "other settings"),
                          ([a, a, "--experiment", "qbchain_clean"], "no row files of")]:
        with pytest.raises(SystemExit):
            across_runs.main(argv)
        err = capsys.readouterr().err
        assert message in err.strip().splitlines()[-1]  # one line, after the usage
    with pytest.raises(ValueError, match="at least 2 runs"):
        across_runs.across_runs("qbchain_mix", [(a, across_runs.run_claims(a, "qbchain_mix"))])
