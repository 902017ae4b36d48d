"""The committed decisive study is what its preset computes: every row file under
``docs/results/decisive/<experiment>/rows/`` carries the identity that
``python -m experiments.reproduce --preset decisive`` gives that row today, so a rerun on those
files reloads them instead of training (and a change of the preset, e.g. its training length,
shows here as rows it would recompute)."""

import os
import shutil

import pytest

from experiments import EXTRA_NAMES, NAMES, results, runner
from experiments.specs import SPECS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DECISIVE = os.path.join(ROOT, "docs", "results", "decisive")


@pytest.fixture(scope="module")
def study_copy(tmp_path_factory):
    """The committed study's datasets and rows in a scratch folder: loading a dataset that is
    missing would generate it into the folder, which must not be the repository."""
    out = tmp_path_factory.mktemp("decisive")
    shutil.copytree(os.path.join(DECISIVE, "datasets"), out / "datasets")
    for name in NAMES + EXTRA_NAMES:
        shutil.copytree(os.path.join(DECISIVE, name, "rows"), out / name / "rows")
    return str(out)


@pytest.fixture(scope="module")
def cache():
    return runner.Cache()


@pytest.mark.parametrize("name", NAMES + EXTRA_NAMES)
def test_committed_decisive_rows_match_the_preset(name, study_copy, cache):
    cfg = SPECS[name].config("decisive", out=study_copy)
    ctx = runner.Context(cfg, cache, progress=False, force=False)
    files = set(os.listdir(os.path.join(study_copy, name, "rows")))
    matched, stale = set(), []
    for i, mix in enumerate(cfg.mixes):
        for row in cfg.rows:
            for seeds in results.stored_seed_ranges(study_copy, name, mix.label, row.key):
                path = ctx.row_file(i, row, seeds)
                matched.add(os.path.basename(path))
                if not ctx.load_stored(i, row, seeds):
                    stale.append(os.path.basename(path))
    assert not stale, f"{name}: rows the decisive preset would compute again: {stale}"
    assert files == matched, f"{name}: row files no row of the preset names: {files - matched}"
    # The preset's pilot is stored for every row the study trains.
    for i, mix in enumerate(cfg.mixes):
        for row in cfg.rows:
            assert (i, row.key) in ctx.done, f"{name}: no stored rows for {mix.label}/{row.key}"


@pytest.mark.slow
def test_digest_check_finds_the_rows_trained_on_other_data():
    # The committed study predates digests: its rows are checked by their pair counts against
    # the committed dataset files (experiments.digests), which differ for 13 qbchain rows.
    from experiments import digests

    problems, verdict = digests.check_folder(DECISIVE)
    assert verdict.endswith("13 of 83 row files differ from the data in "
                            f"{os.path.join(DECISIVE, 'datasets')} today; 2 of 33 claims compare "
                            "arms trained on different data, 6 more compare arms that agree with "
                            "each other but not with the datasets today")
    assert ("qbchain_amateur_advantage/rows/15E+34A__at_adam_0.999__seeds1-32.json: trained on "
            "1112 pairs (no digest recorded); datasets/qbchain_seed0_92f2d11788.hdf5 gives "
            "15E+34A 1134 pairs") in "\n".join(problems)
    assert not os.path.exists(os.path.join(DECISIVE, "datasets", digests.MANIFEST))
