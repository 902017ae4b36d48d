"""The mechanism: do the robust optimizers' Student-t weights fall when a batch holds more
amateur deviations?

The paper's argument (Section III) is that t-momentum weights each gradient by
``w = (nu + d)/(nu + D)`` and so "automatically" discounts the aberrant ones that amateur data
bring. Here the robust rows (t-Adam, At-Adam lambda = 0.9 and 0.999) train on the task's main
amateur mix with ``make_train_many(..., trace_steps=True)``, which records at every step each
leaf's ``w`` and the number of the batch's pairs that the demo generator flagged as an amateur's
deviation. The analysis asks whether ``w`` (the median over the network's leaves) goes down as
that number goes up::

    python -m experiments.mechanism --task qbchain --seeds 4 --steps 20000 --out DIR

Every row sees the same mini-batches (same seeds, shared sampling), so the flagged counts are the
same for all of them. Steps before ``--burn-in`` are left out of the statistics: there Adam's
``v`` is still near 0, ``D`` is huge and ``w`` climbs from ~0 whatever the batch, and At-Adam's
``k`` is in its start-up transient. Because ``w`` also drifts slowly as training proceeds, each
statistic is given for the raw median ``w`` and for its ratio to a running median over
``WINDOW`` steps (a detrended ``w``), which isolates the step-to-step reaction to the batch.

Writes ``DIR/mechanism_<task>.json`` and ``DIR/figures/mechanism_<task>.png`` (atomically) and
the raw traces ``DIR/mechanism_<task>_traces.npz``; ``--reanalyse`` redoes the statistics and the
figure from those traces without training.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import time

import numpy as np

from experiments import rows as rowtable
from experiments.training import leaf_names, main_mix

# The robust rows of experiments.rows.PAPER_ROWS (Adam has no Student-t weight).
ROWS = ("t_adam", "at_adam_0.9", "at_adam_0.999")
WINDOW = 501  # steps of the running median that detrends w (odd: centred)
BOOTSTRAP = 1000  # resamples of every confidence interval
BLOCK = 100  # steps per bootstrap block: w is autocorrelated from step to step through m and v
CI_LEVEL = 0.95
MAX_COUNT_BIN = 12  # flagged counts above this share one bin in the per-count summary


# ----------------------------------------------------------------------------- the statistics


def count_distribution(counts: np.ndarray, batch_size: int) -> dict:
    """How many flagged pairs the batches held: the histogram and the shares with >= 1, >= 3."""
    counts = np.asarray(counts).reshape(-1)
    hist = np.bincount(counts, minlength=batch_size + 1)
    return {
        "batches": int(counts.size),
        "mean": float(counts.mean()),
        "share_ge1": float(np.mean(counts >= 1)),
        "share_ge3": float(np.mean(counts >= 3)),
        "share_zero": float(np.mean(counts == 0)),
        "histogram": hist.tolist(),
    }


def running_median_ratio(w: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """``w`` divided by its centred running median over ``window`` steps (per row of ``w``):
    1 where the step's w is typical of its stretch of training, < 1 where it is down-weighted."""
    logw = np.log(np.maximum(np.asarray(w, np.float64), np.finfo(np.float64).tiny))
    return np.exp(running_median_residual(logw, window))


def _block_resample(n_steps: int, rng: np.random.Generator, block: int) -> np.ndarray:
    """Step indices of one moving-block bootstrap resample of a series of ``n_steps``."""
    n_blocks = -(-n_steps // block)
    starts = rng.integers(0, max(1, n_steps - block + 1), n_blocks)
    return (starts[:, None] + np.arange(block)[None, :]).reshape(-1)[:n_steps]


def _ci(samples: np.ndarray) -> list[float | None]:
    samples = samples[np.isfinite(samples)]
    if samples.size == 0:
        return [None, None]
    lo, hi = np.quantile(samples, [(1 - CI_LEVEL) / 2, (1 + CI_LEVEL) / 2])
    return [float(lo), float(hi)]


def _zero_vs_some(w: np.ndarray, counts: np.ndarray) -> tuple[float, float, float]:
    zero, some = w[counts == 0], w[counts >= 1]
    m0 = float(zero.mean()) if zero.size else float("nan")
    m1 = float(some.mean()) if some.size else float("nan")
    return m0, m1, m1 - m0


def _slope(y: np.ndarray, x: np.ndarray) -> float:
    """Least-squares slope of ``y`` on ``x``."""
    x = x.astype(np.float64)
    vx = np.var(x)
    return float(np.mean((x - x.mean()) * (y - y.mean())) / vx) if vx > 0 else float("nan")


def _spearmanr(a, b):
    """``scipy.stats.spearmanr(a, b)``; scipy.stats is imported here (0.9 s on a 2-core CPU),
    so that this module imports without it."""
    from scipy.stats import spearmanr

    return spearmanr(a, b)


def weight_statistics(w: np.ndarray, counts: np.ndarray, seed: int = 0,
                      n_boot: int = BOOTSTRAP, block: int = BLOCK) -> dict:
    """How ``w [seeds, steps]`` relates to the flagged ``counts [seeds, steps]``.

    Spearman's rho over all (seed, step) pairs; the mean ``w`` of batches with no flagged pair
    and with at least one, and their difference; the slope of ``log w`` per extra flagged pair.
    Intervals are moving-block bootstraps (blocks of ``block`` steps within each seed, the same
    resamples for every statistic), since consecutive weights are not independent.
    """
    w = np.asarray(w, np.float64)
    counts = np.asarray(counts)
    logw = np.log(np.maximum(w, np.finfo(np.float64).tiny))
    rho = float(_spearmanr(w.reshape(-1), counts.reshape(-1)).statistic)
    m0, m1, diff = _zero_vs_some(w.reshape(-1), counts.reshape(-1))
    slope = _slope(logw.reshape(-1), counts.reshape(-1))
    rng = np.random.default_rng(seed)
    boot = np.full((n_boot, 3), np.nan)
    n_seeds, n_steps = w.shape
    for b in range(n_boot):
        idx = np.stack([_block_resample(n_steps, rng, block) for _ in range(n_seeds)])
        rows = np.arange(n_seeds)[:, None]
        wb, cb, lb = w[rows, idx].reshape(-1), counts[rows, idx].reshape(-1), logw[rows, idx]
        boot[b] = (float(_spearmanr(wb, cb).statistic), _zero_vs_some(wb, cb)[2],
                   _slope(lb.reshape(-1), cb))
    return {
        "spearman_rho": rho, "spearman_rho_ci": _ci(boot[:, 0]),
        "mean_w_zero_flagged": m0, "mean_w_some_flagged": m1,
        "n_zero_flagged": int(np.sum(counts == 0)), "n_some_flagged": int(np.sum(counts >= 1)),
        "mean_w_difference": diff, "mean_w_difference_ci": _ci(boot[:, 1]),
        "log_w_slope_per_flagged_pair": slope, "log_w_slope_ci": _ci(boot[:, 2]),
    }


def per_count_summary(w: np.ndarray, counts: np.ndarray, cap: int = MAX_COUNT_BIN) -> list[dict]:
    """Per flagged count (those above ``cap`` pooled as ``cap``): batches, mean, median,
    quartiles of ``w``."""
    w, counts = np.asarray(w).reshape(-1), np.minimum(np.asarray(counts).reshape(-1), cap)
    out = []
    for c in range(cap + 1):
        x = w[counts == c]
        if x.size == 0:
            continue
        q25, q50, q75 = np.quantile(x, [0.25, 0.5, 0.75])
        out.append({"count": c, "pooled_above": c == cap, "batches": int(x.size),
                    "mean": float(x.mean()), "median": float(q50), "q25": float(q25),
                    "q75": float(q75)})
    return out


def per_leaf_spearman(weight: np.ndarray, counts: np.ndarray, burn_in: int) -> list[float]:
    """Spearman's rho of each leaf's detrended w (``weight [seeds, steps, leaves]``) with the
    flagged counts, over the steps after ``burn_in``."""
    c = counts[:, burn_in:].reshape(-1)
    return [float(_spearmanr(running_median_ratio(weight[..., i])[:, burn_in:].reshape(-1),
                             c).statistic) for i in range(weight.shape[-1])]


def analyse(traces: dict, counts: np.ndarray, amateur: np.ndarray, batch_size: int,
            burn_in: int, leaves: list[str] | None = None) -> dict:
    """The JSON ``analysis`` of the traces (``traces[row]`` holds ``weight_median``, ``loss``:
    ``[seeds, steps]``, and ``weight``: ``[seeds, steps, leaves]``), over the steps after
    ``burn_in``."""
    keep = slice(burn_in, None)
    c = counts[:, keep]
    out = {"flagged_per_batch": count_distribution(c, batch_size),
           "amateur_per_batch": count_distribution(amateur[:, keep], batch_size), "rows": {}}
    for row, tr in traces.items():
        w = tr["weight_median"]
        ratio = running_median_ratio(w)[:, keep]
        w = w[:, keep]
        out["rows"][row] = {
            "median_w": float(np.median(w)),
            # Consistency across models: each seed's own rho (detrended w vs flagged count).
            "per_seed_spearman_detrended": [float(_spearmanr(r, k).statistic)
                                            for r, k in zip(ratio, c, strict=True)],
            "raw": weight_statistics(w, c),
            "detrended": weight_statistics(ratio, c),
            "per_count_raw": per_count_summary(w, c),
            "per_count_detrended": per_count_summary(ratio, c),
            "per_leaf_spearman_detrended": dict(zip(
                leaves or [str(i) for i in range(tr["weight"].shape[-1])],
                per_leaf_spearman(tr["weight"], counts, burn_in), strict=True)),
            # For contrast: what w does follow. Spearman over all kept steps.
            "spearman_detrended_w_vs_amateur_pairs": float(
                _spearmanr(ratio.reshape(-1), amateur[:, keep].reshape(-1)).statistic),
            "spearman_detrended_w_vs_batch_loss": float(_spearmanr(
                ratio.reshape(-1), running_median_residual(tr["loss"])[:, keep].reshape(-1)
            ).statistic),
        }
    return out


def running_median_residual(x: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """``x`` minus its centred running median over ``window`` steps (per row): the batch NLL's
    step-to-step part, without its decline over training."""
    from scipy.ndimage import median_filter  # 0.3 s on a 2-core CPU, not at this import

    x = np.asarray(x, np.float64)
    return x - median_filter(x, size=(1, window), mode="nearest")


# ------------------------------------------------------------------------------------ the run


def train_traces(task: str, seeds: int, steps: int, data_dir: str, batch_size: int,
                 learning_rate: float, progress: bool) -> dict:
    """Train the robust rows on the task's mix with step traces; returns the numpy traces."""
    import jax  # JAX: 2.6 s on a 2-core CPU; this module imports without it

    from atmom.bc.train import make_train_many, seed_keys

    path, mix, data, eta = main_mix(task, data_dir, progress)
    eval_every = steps // 10 if steps % 10 == 0 else steps
    configs = [rowtable.train_config(rowtable.get(r), learning_rate=learning_rate,
                                     num_steps=steps, batch_size=batch_size, eval_every=eval_every,
                                     log_dof_every=eval_every, chunk_size=steps, obs_noise=eta)
               for r in ROWS]
    t0 = time.perf_counter()
    net = jax.eval_shape(configs[0].policy(data.obs.shape[1], data.actions.shape[1]).init_net,
                         jax.random.PRNGKey(0))
    leaves = [f"{n} (d={int(np.prod(x.shape))})"
              for n, x in zip(leaf_names(net), jax.tree.leaves(net), strict=True)]
    train = jax.jit(jax.vmap(make_train_many(configs, data, trace_steps=True)))
    results = jax.block_until_ready(train(seed_keys(range(1, seeds + 1))))
    seconds = time.perf_counter() - t0
    traces = {}
    for row, res in zip(ROWS, results, strict=True):
        t = res.trace
        traces[row] = {"weight_median": np.asarray(t.weight_median),
                       "weight": np.asarray(t.weight), "k": np.asarray(t.k),
                       "loss": np.asarray(t.loss),
                       "n_deviation": np.asarray(t.n_deviation),
                       "n_amateur": np.asarray(t.n_amateur),
                       "best_val_nll": np.asarray(res.best_val_nll)}
    return {
        "traces": traces, "train_s": seconds, "dataset": os.path.basename(path),
        "leaves": leaves,
        "mix": {"label": f"{mix.n_expert}E+{mix.n_amateur}A", "n_pairs": int(mix.num_pairs),
                "alpha": float(mix.alpha), "deviation_share": float(mix.deviation.mean()),
                "deviation_share_of_amateur": float(mix.deviation[mix.is_amateur].mean())},
        "obs_noise": eta, "configs": [c.to_dict() for c in configs],
    }


def figure_png(payload: dict, traces: dict, counts: np.ndarray, burn_in: int) -> bytes:
    """Median w against the batch's flagged pairs, per row (raw and detrended), beside the
    distribution of flagged pairs per batch."""
    import matplotlib  # the [experiments] extra

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cap = MAX_COUNT_BIN
    c = np.minimum(counts[:, burn_in:], cap).reshape(-1)
    present = [k for k in range(cap + 1) if np.any(c == k)]
    fig, axes = plt.subplots(2, len(ROWS) + 1, figsize=(4.2 * (len(ROWS) + 1), 7.2))
    for j, row in enumerate(ROWS):
        w = traces[row]["weight_median"]
        for i, (series, name) in enumerate(
                ((w[:, burn_in:], "median w over leaves"),
                 (running_median_ratio(w)[:, burn_in:], f"w / running median ({WINDOW} steps)"))):
            ax = axes[i, j]
            x = series.reshape(-1)
            groups = [x[c == k] for k in present]
            ax.boxplot(groups, positions=present, widths=0.6, showfliers=False)
            ax.plot(present, [g.mean() for g in groups], "o-", color="C3", ms=3, label="mean")
            stats = payload["analysis"]["rows"][row]["raw" if i == 0 else "detrended"]
            lo, hi = stats["spearman_rho_ci"]
            ax.set_title(f"{rowtable.label(row)}\nSpearman ρ = {stats['spearman_rho']:+.3f} "
                         f"({lo:+.3f}, {hi:+.3f})", fontsize=9)
            ax.set_xlabel(f"deviation-flagged pairs in the batch ({cap} = {cap}+)")
            ax.set_ylabel(name)
            ax.set_xticks(present)
            ax.tick_params(labelsize=7)
            if i == 0 and j == 0:
                ax.legend(fontsize=7)
    dist = payload["analysis"]["flagged_per_batch"]
    hist = np.asarray(dist["histogram"], np.float64)
    ax = axes[0, -1]
    ax.bar(np.arange(hist.size), hist / hist.sum(), color="C0")
    ax.set_xlim(-0.5, min(hist.size, 2 * cap) - 0.5)
    ax.set_title(f"flagged pairs per batch of {payload['batch_size']}\n"
                 f"≥1: {dist['share_ge1']:.1%}, ≥3: {dist['share_ge3']:.1%}", fontsize=9)
    ax.set_xlabel("deviation-flagged pairs")
    ax.set_ylabel("share of batches")
    ax = axes[1, -1]
    for row in ROWS:
        per = payload["analysis"]["rows"][row]["per_count_detrended"]
        ax.plot([p["count"] for p in per], [p["mean"] for p in per], "o-", ms=3,
                label=rowtable.label(row))
    ax.axhline(1.0, color="0.6", lw=0.8)
    ax.set_xlabel(f"deviation-flagged pairs in the batch ({cap} = {cap}+)")
    ax.set_ylabel("mean of w / running median")
    ax.legend(fontsize=7)
    fig.suptitle(f"{payload['task']} {payload['mix']['label']}: Student-t weight vs amateur "
                 f"deviations in the batch ({payload['seeds']} seeds, steps "
                 f"{burn_in + 1}-{payload['steps']})", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def run(task: str, seeds: int, steps: int, out: str, data_dir: str, burn_in: int,
        batch_size: int = 32, learning_rate: float = 1e-3, progress: bool = True) -> dict:
    """Train, analyse, and write the JSON, the figure and the traces under ``out``."""
    # JAX: 2.6 s on a 2-core CPU; this module imports without it
    from atmom._io import atomic_path
    from experiments import results

    results.code_revision()  # read once per process: the commit that trains, not a later one
    run_out = train_traces(task, seeds, steps, data_dir, batch_size, learning_rate, progress)
    traces = run_out.pop("traces")
    payload = {
        "name": f"mechanism_{task}", "task": task, "rows": list(ROWS), "seeds": seeds,
        "steps": steps, "batch_size": batch_size, "learning_rate": learning_rate,
        "burn_in": burn_in, **run_out,
        "best_val_nll": {r: traces[r]["best_val_nll"].tolist() for r in ROWS},
        "k_median_last": {r: float(np.median(traces[r]["k"][:, -1])) for r in ROWS},
        "environment": results.environment_info(),
    }
    # The traces first: an interrupted analysis can then be redone with --reanalyse.
    with atomic_path(traces_path(out, task), suffix=".npz") as tmp:
        np.savez_compressed(tmp, **{f"{r}/{k}": v for r in ROWS for k, v in traces[r].items()})
    return finish(out, payload, traces)


def traces_path(out: str, task: str) -> str:
    return os.path.join(out, f"mechanism_{task}_traces.npz")


def finish(out: str, payload: dict, traces: dict) -> dict:
    """Analyse ``traces`` and write the JSON and the figure (both rendered before either lands)."""
    from experiments import results  # JAX: 2.6 s on a 2-core CPU; this module imports without it

    counts = traces[ROWS[0]]["n_deviation"]
    amateur = traces[ROWS[0]]["n_amateur"]
    for row in ROWS[1:]:  # shared batches: every row must have seen the same flagged counts
        if not np.array_equal(traces[row]["n_deviation"], counts):
            raise RuntimeError(f"row {row} saw other batches than {ROWS[0]}")
    burn_in = payload["burn_in"]
    # The run's "environment" records the code that trained; this, the code that analysed.
    payload = {**payload, "analysis_code": results.code_revision(), "window": WINDOW,
               "bootstrap": {"resamples": BOOTSTRAP, "block_steps": BLOCK, "level": CI_LEVEL},
               "analysis": analyse(traces, counts, amateur, payload["batch_size"], burn_in,
                                   payload["leaves"])}
    png = figure_png(payload, traces, counts, burn_in)
    json_path, _ = results.write_result(out, payload["name"], payload, png)
    return {**payload, "json_path": json_path}


def reanalyse(out: str, task: str) -> dict:
    """Redo the statistics and the figure of an earlier run under ``out`` from its traces."""
    json_path = os.path.join(out, f"mechanism_{task}.json")
    try:
        with open(json_path) as f:
            payload = json.load(f)
        with np.load(traces_path(out, task)) as z:
            traces = {r: {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith(f"{r}/")}
                      for r in ROWS}
    except (OSError, ValueError, KeyError) as err:
        raise ValueError(f"--reanalyse: no readable run of {task} under {out}: {err}") from None
    payload.pop("analysis", None)
    return finish(out, payload, traces)


def format_summary(payload: dict) -> str:
    a = payload["analysis"]
    d = a["flagged_per_batch"]
    lines = [f"{payload['task']} {payload['mix']['label']}: {payload['seeds']} seeds x "
             f"{payload['steps']} steps x {len(ROWS)} rows, trained in {payload['train_s']:.0f} s",
             f"flagged pairs per batch of {payload['batch_size']} (steps > {payload['burn_in']}): "
             f"mean {d['mean']:.2f}, >=1 in {d['share_ge1']:.1%}, >=3 in {d['share_ge3']:.1%}",
             "| row | median w | rho raw | rho detrended | mean w 0 vs >=1 flagged | "
             "log-w slope per pair (detrended) |", "|---|---|---|---|---|---|"]
    for row in ROWS:
        r = a["rows"][row]
        raw, det = r["raw"], r["detrended"]
        lo, hi = det["log_w_slope_ci"]
        lines.append(
            f"| {row} | {r['median_w']:.3g} | {raw['spearman_rho']:+.3f} | "
            f"{det['spearman_rho']:+.3f} | {raw['mean_w_zero_flagged']:.3g} vs "
            f"{raw['mean_w_some_flagged']:.3g} (n0={raw['n_zero_flagged']}) | "
            f"{det['log_w_slope_per_flagged_pair']:+.4f} ({lo:+.4f}, {hi:+.4f}) |")
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    # JAX: 2.6 s on a 2-core CPU; this module imports without it
    from atmom.cli import positive_int
    from experiments import cli

    p = cli.tool_parser("experiments.mechanism", __doc__.splitlines()[0], seeds=4, steps=20_000,
                        out="results/mechanism")
    p.add_argument("--burn-in", type=int, default=None, metavar="STEPS",
                   help="steps left out of the statistics (default: a tenth of --steps)")
    p.add_argument("--batch-size", type=positive_int, default=32, help="minibatch size")
    p.add_argument("--reanalyse", action="store_true",
                   help="train nothing: redo the statistics and figure of the run under --out "
                        "from its saved traces")
    return p


def check_args(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Reject bad values with one ``parser.error`` line, before anything is created."""
    if args.steps < 10:
        p.error(f"--steps must be at least 10, got {args.steps}")
    if args.burn_in is None:
        args.burn_in = args.steps // 10
    if not 0 <= args.burn_in <= args.steps - 2:
        p.error(f"--burn-in must be in [0, {args.steps - 2}] (steps left to analyse), "
                f"got {args.burn_in}")


def main(argv=None) -> int:
    from experiments import cli  # JAX: 2.6 s on a 2-core CPU; this module imports without it

    p = parser()
    args = p.parse_args(argv)
    check_args(p, args)

    def go() -> int:
        if args.reanalyse:
            try:
                payload = reanalyse(args.out, args.task)
            except ValueError as err:
                p.error(str(err))
        else:
            payload = run(args.task, args.seeds, args.steps, args.out, args.data_dir,
                          args.burn_in, args.batch_size, args.learning_rate,
                          progress=not args.quiet)
        print(format_summary(payload))
        print(f"wrote {payload['json_path']}")
        return 0

    return cli.tool_main("experiments.mechanism", p, args, go)


if __name__ == "__main__":
    sys.exit(main())
