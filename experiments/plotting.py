"""Plot results files (``<out>/<name>.json``, ``docs/results_schema.md``) as the experiments do.

    from experiments.plotting import plot_results
    ax = plot_results("results/qbchain_mix.json")          # a new figure (no pyplot)
    plot_results(["a.json", "b.json"])                     # one figure per file
    plot_results(payload_dict, ax=my_axes)                 # into axes of your own

The success-rate figure is grouped bars (training mix x row) of the mean per-model success rate
with the file's bootstrap 95 % interval, and each model's own rate as a dot. The experiments draw
their figures with :func:`draw_success_bars` too, so a user's plot is the experiments' plot.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

# The results schema versions this module reads (docs/results_schema.md).
READABLE_SCHEMA_VERSIONS = (1, 2)


def load_results(path_or_dict: str | os.PathLike | dict) -> dict:
    """A results payload from a file path or an already loaded dict, its schema version checked."""
    if isinstance(path_or_dict, dict):
        payload, where = path_or_dict, "results dict"
    else:
        where = os.fspath(path_or_dict)
        with open(where) as f:
            payload = json.load(f)
    version = payload.get("schema_version") if isinstance(payload, dict) else None
    if version not in READABLE_SCHEMA_VERSIONS:
        raise ValueError(f"{where}: results schema_version {version!r} is not one this version "
                         f"of experiments.plotting reads {READABLE_SCHEMA_VERSIONS}")
    return payload


def row_label(payload: dict, row: str) -> str:
    """A row's legend label: the file's own ``optimizer_label`` of that row."""
    for c in payload["conditions"]:
        if c["optimizer"] == row:
            return c["optimizer_label"]
    return row


def draw_success_bars(ax, mixes: Sequence[str], rows: Sequence[str], rates: dict[str, dict],
                      labels: dict[str, str], title: str = "") -> None:
    """Grouped bars (mix groups x row bars) of success rate in % with bootstrap 95 % CI bars.

    ``rates[f"{mix}/{row}"]`` is a condition's ``success`` section (``rate``, ``per_model``,
    ``bootstrap_95``); ``labels[row]`` the legend text. The per-model rates are drawn as dots over
    each bar, so the spread behind the interval is visible.
    """
    import matplotlib  # the [experiments] extra

    width = 0.8 / len(rows)
    x = np.arange(len(mixes))
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, row in enumerate(rows):
        xs = x - 0.4 + width * (j + 0.5)
        r = [rates[f"{m}/{row}"] for m in mixes]
        mean = np.array([100 * s["rate"] for s in r])
        lo = np.array([100 * s["bootstrap_95"][0] for s in r])
        hi = np.array([100 * s["bootstrap_95"][1] for s in r])
        ax.bar(xs, mean, width, color=colors[j % len(colors)], label=labels[row],
               yerr=np.stack([mean - lo, hi - mean]), capsize=3, error_kw={"lw": 1})
        for xi, s in zip(xs, r, strict=True):
            pm = 100 * np.asarray(s["per_model"])
            ax.scatter(np.full(pm.shape, xi), pm, s=6, color="k", alpha=0.5, zorder=3)
    ax.set_xticks(x, list(mixes))
    ax.set_xlabel("training set (E: expert episodes, A: amateur episodes)")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.grid(axis="y", alpha=0.3)


def figure_size(n_mixes: int, n_rows: int) -> tuple[float, float]:
    """The experiments' figure size for ``n_mixes`` groups of ``n_rows`` bars."""
    return max(4.0, 1.3 * n_mixes * max(n_rows, 2) * 0.6), 3.6


def _plot_one(payload: dict, ax) -> Any:
    cfg = payload["config"]
    mixes = [m["label"] for m in cfg["mixes"]]
    rows = list(dict.fromkeys(c["optimizer"] for c in payload["conditions"]))
    rates = {c["key"]: c["success"] for c in payload["conditions"]}
    if ax is None:
        # The [experiments] extra; not pyplot: the caller's backend stays as it is.
        from matplotlib.figure import Figure

        fig = Figure(figsize=figure_size(len(mixes), len(rows)))
        ax = fig.add_subplot()
    caption = (f"{payload.get('title') or payload['name']}\n{cfg['seeds']} models x "
               f"{cfg['runs']} runs, {cfg['steps']} steps; bars: "
               f"{payload['evaluation'].get('ci_in_figure', 'bootstrap over models (95 %)')}")
    draw_success_bars(ax, mixes, rows, rates, {r: row_label(payload, r) for r in rows}, caption)
    return ax


def plot_results(results, ax=None):
    """Draw the success-rate figure of one results file, or of each of several.

    Args:
      results: a path to ``<name>.json``, a payload dict, or a sequence of them.
      ax: matplotlib axes to draw into (one result), a sequence of axes (one per result), or
        ``None`` for a new figure per result (``matplotlib.figure.Figure``, not pyplot).

    Returns:
      The axes drawn into: one for one result, a list for a sequence.

    Raises:
      ValueError: a file of a schema_version this module does not read, or axes that do not
        match the results in number.
    """
    if isinstance(results, str | os.PathLike | dict):
        return _plot_one(load_results(results), ax)
    payloads = [load_results(r) for r in results]
    axes = [None] * len(payloads) if ax is None else list(ax)
    if len(axes) != len(payloads):
        raise ValueError(f"plot_results: {len(payloads)} results but {len(axes)} axes")
    return [_plot_one(p, a) for p, a in zip(payloads, axes, strict=True)]


__all__ = ["READABLE_SCHEMA_VERSIONS", "draw_success_bars", "load_results", "plot_results"]
