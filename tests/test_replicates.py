"""benchmarks/replicates.sh: its flag errors, and a series whose runs are complete (the committed
qbchain_clean rows as two runs) going straight to the comparison."""

import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "benchmarks", "replicates.sh")
ROWS = os.path.join(ROOT, "docs", "results", "decisive", "qbchain_clean")

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def _run(args, out, n="2"):
    # python3 on PATH is this interpreter, as in an activated venv.
    bindir = os.path.dirname(sys.executable)
    if not os.path.exists(os.path.join(bindir, "python3")):
        pytest.skip("no python3 beside this interpreter")
    env = dict(os.environ, OUT=str(out), N=n, PATH=bindir + os.pathsep + os.environ["PATH"])
    return subprocess.run(["bash", SCRIPT, *args], env=env, capture_output=True, text=True,
                          timeout=300)


@pytest.mark.parametrize("args, n, message", [
    ([], "2", "usage: OUT=dir N=3 bash benchmarks/replicates.sh EXPERIMENT"),
    (["no_such_experiment"], "2", "unknown experiment 'no_such_experiment'"),
    (["qbchain_clean"], "1", "N must be an integer of at least 2, got '1'"),
    (["qbchain_clean"], "two", "N must be an integer of at least 2, got 'two'"),
    (["qbchain_clean", "--out", "x"], "2", "--out is set by the script"),
])
def test_replicates_flag_errors(tmp_path, args, n, message):
    out = tmp_path / "series"
    r = _run(args, out, n)
    assert r.returncode == 2 and message in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()  # nothing made before the error


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_replicates_skips_complete_runs_and_compares(tmp_path):
    out = tmp_path / "series"
    for run in ("run1", "run2"):
        shutil.copytree(os.path.join(ROWS, "rows"), out / run / "qbchain_clean" / "rows")
        shutil.copy(ROWS + ".json", out / run / "qbchain_clean.json")
    r = _run(["qbchain_clean", "--preset", "decisive"], out)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("complete, skipped") == 2
    text = (out / "run1_vs_run2.md").read_text()
    # The same rows twice: every arm's change is 0 and every seed has equal success.
    assert "| qbchain_clean | 36E+0A | Adam | 92 |" in text
    assert text.count("+0.0 [+0.0, +0.0] | 1.00 | 1.00 |") == 3
    assert (out / "run1_vs_run2.json").is_file()
