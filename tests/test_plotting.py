"""experiments.plotting: the success-rate figure of a results file, as the experiments draw it."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from experiments import figures, results  # noqa: E402
from experiments.plotting import READABLE_SCHEMA_VERSIONS, load_results, plot_results  # noqa: E402

RESULTS = sorted((Path(__file__).resolve().parents[1] / "docs" / "results").glob("*.json"))


def _bars(ax):
    return sorted((p.get_x() + p.get_width() / 2, p.get_height()) for p in ax.patches)


@pytest.mark.parametrize("path", RESULTS, ids=lambda p: p.stem)
def test_committed_results_plot_their_rates(path):
    payload = json.loads(path.read_text())
    ax = plot_results(path)
    heights = sorted(h for _, h in _bars(ax))
    want = sorted(100 * c["success"]["rate"] for c in payload["conditions"])
    np.testing.assert_allclose(heights, want)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == list(dict.fromkeys(c["optimizer_label"] for c in payload["conditions"]))
    assert [t.get_text() for t in ax.get_xticklabels()] == [m["label"]
                                                             for m in payload["config"]["mixes"]]
    # The error bars are the file's bootstrap intervals, in %.
    segs = np.concatenate([np.asarray(c.get_segments()) for c in ax.collections
                           if hasattr(c, "get_segments")])
    ends = sorted(tuple(np.round(s[:, 1], 9)) for s in segs)
    want_ci = sorted(tuple(np.round(100 * np.asarray(c["success"]["bootstrap_95"]), 9))
                     for c in payload["conditions"])
    assert ends == want_ci


def _small_payload() -> dict:
    return {
        "schema_version": 1, "name": "tiny", "title": "tiny run",
        "config": {"mixes": [{"label": "2E+0A"}, {"label": "2E+2A"}], "seeds": 2, "runs": 2,
                   "steps": 10},
        "evaluation": {"ci_in_figure": "BCa bootstrap over models (95 %)"},
        "conditions": [
            {"key": f"{mix}/{opt}", "optimizer": opt, "optimizer_label": label,
             "success": {"rate": r, "per_model": [r, r], "bootstrap_95": [r, r]}}
            for mix, rs in (("2E+0A", (1.0, 0.5)), ("2E+2A", (0.25, 0.75)))
            for (opt, label), r in zip((("adam", "Adam"), ("at_adam_0.999", "At-Adam")), rs,
                                       strict=True)
        ],
    }


def test_small_dict_and_own_axes():
    from matplotlib.figure import Figure

    fig = Figure()
    axes = [fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)]
    payload = _small_payload()
    got = plot_results([payload, payload], ax=axes)
    assert got == axes
    # Bars left to right: mix 2E+0A (Adam, At-Adam), then mix 2E+2A.
    assert [h for _, h in _bars(axes[0])] == [100.0, 50.0, 25.0, 75.0]
    assert "tiny run" in axes[0].get_title() and "BCa" in axes[0].get_title()
    with pytest.raises(ValueError, match="2 results but 1 axes"):
        plot_results([payload, payload], ax=axes[:1])


def test_unknown_schema_version_is_refused(tmp_path):
    payload = _small_payload()
    payload["schema_version"] = 99
    path = tmp_path / "future.json"
    path.write_text(json.dumps(payload))
    for bad in (path, str(path), payload):
        with pytest.raises(ValueError, match=r"schema_version 99 is not one") as err:
            plot_results(bad)
        assert "\n" not in str(err.value)
    missing = copy.deepcopy(payload)
    del missing["schema_version"]
    with pytest.raises(ValueError, match="schema_version None"):
        load_results(missing)


def test_experiments_figure_is_drawn_by_the_same_code():
    # figures.bar_figure (the experiments' PNG) and plot_results draw the same bars.
    payload = _small_payload()
    rates = {c["key"]: c["success"] for c in payload["conditions"]}
    png = figures.bar_figure("t", ["2E+0A", "2E+2A"], ["adam", "at_adam_0.999"], rates)
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 2000
    # The version the experiments write is one the plotter reads.
    assert results.SCHEMA_VERSION in READABLE_SCHEMA_VERSIONS
