"""An experiment's figure as PNG bytes, drawn without pyplot (the process's backend stays)."""

from __future__ import annotations

import io
from collections.abc import Sequence


def _new_figure(figsize: tuple[float, float]):
    """A figure drawn without pyplot, so that an experiment never switches the backend of the
    process it runs in (a notebook keeps showing its own figures)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.add_subplot()


def _figure_bytes(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    return buf.getvalue()


def bar_figure(title: str, mixes: Sequence[str], rows: Sequence[str],
               rates: dict[str, dict]) -> bytes:
    """Grouped bars (mix groups x row bars) of success rate with bootstrap 95 % CI bars.

    ``rows`` are row keys (``experiments.rows``); ``rates[condition_key(mix, row)]`` is a
    :meth:`SuccessSummary.to_dict`. Drawn by :func:`experiments.plotting.draw_success_bars`, which
    also plots a results file (:func:`experiments.plotting.plot_results`).
    """
    from experiments import rows as rowtable
    from experiments.plotting import draw_success_bars, figure_size

    fig, ax = _new_figure(figure_size(len(mixes), len(rows)))
    draw_success_bars(ax, mixes, rows, rates, {r: rowtable.label(r) for r in rows}, title)
    return _figure_bytes(fig)


def line_figure(title: str, steps: Sequence[float], series: dict[str, Sequence[float]],
                ylabel: str, logy: bool = False) -> bytes:
    """One line per named series over training steps."""
    fig, ax = _new_figure((6.4, 3.8))
    for name, ys in series.items():
        ax.plot(steps, ys, label=name, lw=1.2)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel("training step")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.grid(alpha=0.3)
    return _figure_bytes(fig)
