"""An experiment's figure as PNG bytes, drawn without pyplot (the process's backend stays)."""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np

from experiments import rows as rowtable
from experiments.plotting import draw_success_bars, figure_size


def _figure(figsize: tuple[float, float]):
    """A figure drawn without pyplot, so that an experiment never switches the backend of the
    process it runs in (a notebook keeps showing its own figures)."""
    from matplotlib.figure import Figure  # matplotlib: the [experiments] extra

    return Figure(figsize=figsize)


def _new_figure(figsize: tuple[float, float]):
    """:func:`_figure` with one subplot."""
    fig = _figure(figsize)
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


def _robust_limits(values: Sequence[float]) -> tuple[float, float] | None:
    """Axis limits that show the bulk of ``values`` (median ± 6 IQR, padded), so that one row far
    off (e.g. a diverged NLL) does not flatten all the others; None if nothing is far off."""
    x = np.asarray(values, float)
    x = x[np.isfinite(x)]
    if x.size < 4:
        return None
    q1, med, q3 = np.percentile(x, [25, 50, 75])
    spread = max(q3 - q1, 1e-9)
    lo, hi = max(x.min(), med - 6 * spread), min(x.max(), med + 6 * spread)
    if lo == x.min() and hi == x.max():
        return None
    pad = 0.1 * (hi - lo)
    return float(lo - pad), float(hi + pad)


def dose_figure(title: str, panels: dict, labels: dict[str, str]) -> bytes:
    """The dose-response figure: one column per amateur skill level, success (top) and best
    validation NLL (bottom) against the amateur share of the training pairs, one line per row.

    ``panels`` is :func:`experiments.dose.panels`'s: ``{skill: {row: {"success": [(share, mean,
    lo, hi), ...], "val_nll": [...]}}}``; ``labels`` names the rows.
    """
    skills = list(panels)
    n = max(1, len(skills))
    nll_lim = _robust_limits([p[1] for sk in panels.values() for r in sk.values()
                              for p in r.get("val_nll", [])])
    fig = _figure((3.6 * n + 2.2, 6.4))
    axes = fig.subplots(2, n, squeeze=False, sharex=True)
    rows = list(labels)
    colors = {r: f"C{k % 10}" for k, r in enumerate(rows)}
    for col, skill in enumerate(skills):
        for k, row in enumerate(rows):
            series = panels[skill].get(row, {})
            for ax, metric, scale in ((axes[0, col], "success", 100.0),
                                      (axes[1, col], "val_nll", 1.0)):
                pts = sorted(series.get(metric, []))
                if not pts:
                    continue
                # A small horizontal offset per row keeps overlapping intervals apart.
                x = [100 * p[0] + (k - (len(rows) - 1) / 2) * 0.8 for p in pts]
                y = [scale * p[1] for p in pts]
                err = [[scale * (p[1] - p[2]) for p in pts], [scale * (p[3] - p[1]) for p in pts]]
                ax.errorbar(x, y, yerr=err, color=colors[row], lw=1.2, ms=3, marker="o",
                            capsize=2, label=labels[row] if col == 0 and metric == "success"
                            else None)
        axes[0, col].set_title(f"amateur skill {skill:g}", fontsize=9)
        axes[0, col].set_ylim(-3, 103)
        if nll_lim is not None:
            axes[1, col].set_ylim(*nll_lim)
            off = [labels[r] for r in rows
                   if any(not nll_lim[0] <= p[1] <= nll_lim[1]
                          for p in panels[skill].get(r, {}).get("val_nll", []))]
            if off:
                axes[1, col].text(0.02, 0.97, "off scale: " + ", ".join(off), fontsize=6,
                                  va="top", transform=axes[1, col].transAxes)
        axes[1, col].set_xlabel("amateur share of training pairs (%)")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
            ax.set_xticks([0, 25, 50, 75])
    axes[0, 0].set_ylabel("success (%)")
    axes[1, 0].set_ylabel("best validation NLL")
    fig.suptitle(title, fontsize=9)
    fig.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.99, 0.9))
    return _figure_bytes(fig)


# The regime map's colour scale: a share of the oracle gap clipped to [-1, 1] (0 = Adam, 1 = the
# oracle; below 0 the row is worse than Adam), the printed numbers unclipped.
REGIME_SHARE_RANGE = (-1.0, 1.0)


def _share_cell(ax, x: int, y: int, share: dict | None, same_as: str | None) -> None:
    """One cell of a regime heat map: its printed share and interval, "no gap" hatched, or the
    row that a row not trained at this batch size equals."""
    from matplotlib.patches import Rectangle  # matplotlib: the [experiments] extra

    def num(v):
        return f"{v:.2f}" if abs(v) < 10 else f"{v:.0f}"

    if share is None or share.get("no_gap"):
        face, hatch = ("white", None) if share is None else ("0.85", "///")
        ax.add_patch(Rectangle((x - 0.5, y - 0.5), 1, 1, facecolor=face, hatch=hatch,
                               edgecolor="0.6", lw=0.0))
        text = (f"same as\n{same_as}" if same_as else "not run") if share is None else "no gap"
        ax.text(x, y, text, ha="center", va="center", fontsize=6, color="0.35")
        return
    ci = share.get("ci_95")
    ax.text(x, y, num(share["point"]) + ("" if ci is None else f"\n[{num(ci[0])}, {num(ci[1])}]"),
            ha="center", va="center", fontsize=6.5,
            color="white" if abs(np.clip(share["point"], *REGIME_SHARE_RANGE)) > 0.6 else "black")


def regime_figure(title: str, panels: Sequence[dict], labels: dict[str, str],
                  gap_unit: str = "points") -> bytes:
    """The regime map: one heat map per batch size (panels left to right), rows x training sets,
    coloured by the share of the oracle gap each row closes (:data:`REGIME_SHARE_RANGE`).

    ``panels`` are :func:`experiments.regime.figure_panels`'s (``batch_size``, ``steps``,
    ``mixes``, ``gap[mix] = (point, low, high) | None``, ``shares[row][mix]`` a share dict of
    ``experiments.regime.gap_share`` or None, ``same[row]``: the row key a row not trained in
    this panel equals there); ``labels`` name the rows (in order); ``gap_unit`` "points" shows
    the success gap in points under each training set.
    """
    rows = list(labels)
    n = max(1, len(panels))
    width = max(len(p["mixes"]) for p in panels) if panels else 1
    fig = _figure((1.0 * width * n + 3.0, 0.5 * len(rows) + 2.4))
    axes = fig.subplots(1, n, squeeze=False, sharey=True)[0]
    scale = 100.0 if gap_unit == "points" else 1.0
    image = None
    for ax, p in zip(axes, panels, strict=False):
        mixes = p["mixes"]
        grid = np.full((len(rows), len(mixes)), np.nan)
        for y, r in enumerate(rows):
            for x, m in enumerate(mixes):
                s = p["shares"].get(r, {}).get(m)
                if s is not None and not s.get("no_gap") and s.get("point") is not None:
                    grid[y, x] = np.clip(s["point"], *REGIME_SHARE_RANGE)
        image = ax.imshow(grid, cmap="RdBu", vmin=REGIME_SHARE_RANGE[0],
                          vmax=REGIME_SHARE_RANGE[1], aspect="auto")
        for y, r in enumerate(rows):
            for x, m in enumerate(mixes):
                same = p.get("same", {}).get(r)
                _share_cell(ax, x, y, p["shares"].get(r, {}).get(m),
                            None if same is None else labels.get(same, same))
        ticks = []
        for m in mixes:
            g = p["gap"].get(m)
            lo, pt, hi = (None, None, None) if g is None else (scale * g[1], scale * g[0],
                                                              scale * g[2])
            ticks.append(m if g is None else f"{m}\ngap {pt:+.3g}\n({lo:+.3g}, {hi:+.3g})")
        ax.set_xticks(range(len(mixes)), ticks, fontsize=6, rotation=0)
        ax.set_title(f"B = {p['batch_size']} ({p['steps']} steps)", fontsize=9)
        ax.set_xlim(-0.5, len(mixes) - 0.5)
        ax.set_ylim(len(rows) - 0.5, -0.5)
    axes[0].set_yticks(range(len(rows)), [labels[r] for r in rows], fontsize=7)
    if image is not None:
        bar = fig.colorbar(image, ax=list(axes), fraction=0.025, pad=0.01)
        bar.set_label("share of the oracle gap closed (colour clipped)", fontsize=7)
        bar.ax.tick_params(labelsize=6)
    fig.suptitle(title, fontsize=8)
    return _figure_bytes(fig)
