"""How long to train: where each model's best validation NLL falls as the run gets longer.

The experiments evaluate each model's parameters at its best expert-validation NLL. If most models
find that best near the end of the run, "best" is in effect "last" and the run is too short to
select anything. This check trains the paper's four optimizers on one mix per task for a long run
at a constant learning rate (so the first ``T`` steps of it *are* a run of ``T`` steps) and, for
each horizon ``T``, reports the share of models whose best step lies before ``0.75 T`` and how much
the best NLL still improves from ``T`` to the longest run::

    python -m experiments.training_length --task qbchain --seeds 16 --steps 80000 --out DIR

The training length of the decisive preset is the shortest horizon at which >= 80 % of models
peak before the last quarter (``choose_length``), written with the table to ``DIR``.
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from experiments import rows
from experiments.training import main_mix

ROWS = ("adam", "t_adam", "at_adam_0.9", "at_adam_0.999")
PEAK_SHARE = 0.8  # share of models that must peak before the last quarter of the run


def horizons(steps: int, eval_every: int) -> list[int]:
    """Horizons checked: 5 k, 10 k, 20 k, ... doubling up to ``steps`` (multiples of eval_every)."""
    out, h = [], 5_000
    while h < steps:
        out.append(h - h % eval_every)
        h *= 2
    return [*out, steps]


def horizon_table(val_steps: np.ndarray, val_nll: np.ndarray, hs: list[int]) -> list[dict]:
    """For each horizon ``T``: share of models whose best validation NLL within the first ``T``
    steps lies before ``0.75 T``, the median best step, and the median best NLL, from the curves
    ``val_nll [models, records]`` recorded at ``val_steps``."""
    rows = []
    final_best = np.nanmin(val_nll, axis=1)
    for h in hs:
        keep = val_steps <= h
        curve = np.where(np.isfinite(val_nll[:, keep]), val_nll[:, keep], np.inf)
        best_i = np.argmin(curve, axis=1)
        best_step = val_steps[keep][best_i]
        best = curve[np.arange(curve.shape[0]), best_i]
        rows.append({
            "horizon": int(h),
            "share_peak_before_last_quarter": float(np.mean(best_step < 0.75 * h)),
            "median_best_step": float(np.median(best_step)),
            "median_best_val_nll": float(np.median(best)),
            "median_gain_to_longest": float(np.median(best - final_best)),
        })
    return rows


def choose_length(table: list[dict], share: float = PEAK_SHARE) -> int | None:
    """The shortest horizon at which at least ``share`` of the models peak before its last
    quarter, or None if none does."""
    for row in table:
        if row["share_peak_before_last_quarter"] >= share:
            return row["horizon"]
    return None


def run(task: str, seeds: int, steps: int, eval_every: int, out: str, data_dir: str,
        learning_rate: float = 1e-3, progress: bool = True) -> dict:
    import jax  # JAX: 2.6 s on a 2-core CPU; this module imports without it

    from atmom._io import atomic_write_bytes
    from atmom.bc.train import make_train_many, seed_keys

    _, mix, data, eta = main_mix(task, data_dir, progress)
    configs = [rows.train_config(rows.get(r), learning_rate=learning_rate, num_steps=steps,
                                 eval_every=eval_every,
                                 log_dof_every=eval_every, chunk_size=steps, obs_noise=eta)
               for r in ROWS]
    t0 = time.perf_counter()
    train = jax.jit(jax.vmap(make_train_many(configs, data)))
    results = jax.block_until_ready(train(seed_keys(range(1, seeds + 1))))
    seconds = time.perf_counter() - t0
    hs = horizons(steps, eval_every)
    per_row, pooled = {}, []
    for row, res in zip(ROWS, results, strict=True):
        val_steps = np.asarray(res.metrics.step[0])
        val_nll = np.asarray(res.metrics.val_nll, dtype=np.float64)
        pooled.append(val_nll)
        per_row[row] = {"table": horizon_table(val_steps, val_nll, hs),
                        "val_nll_per_seed": val_nll.tolist()}
    table = horizon_table(val_steps, np.concatenate(pooled), hs)
    payload = {
        "task": task, "mix": f"{mix.n_expert}E+{mix.n_amateur}A", "obs_noise": eta, "seeds": seeds,
        "steps": steps, "eval_every": eval_every, "val_steps": val_steps.tolist(),
        "horizons": table, "rows": per_row, "chosen_length": choose_length(table),
        "peak_share": PEAK_SHARE, "train_s": seconds, "device": str(jax.devices()[0]),
    }
    atomic_write_bytes(os.path.join(out, f"training_length_{task}.json"),
                       json.dumps(payload, indent=1).encode())
    return payload


def format_table(payload: dict) -> str:
    lines = [f"{payload['task']} {payload['mix']}, {payload['seeds']} seeds x {len(ROWS)} "
             f"optimizers, {payload['steps']} steps ({payload['train_s']:.0f} s)",
             "| horizon | peak before last quarter | median best step | median best NLL | "
             "gain to longest |", "|---|---|---|---|---|"]
    for r in payload["horizons"]:
        lines.append(f"| {r['horizon']} | {r['share_peak_before_last_quarter']:.0%} | "
                     f"{r['median_best_step']:.0f} | {r['median_best_val_nll']:.3f} | "
                     f"{r['median_gain_to_longest']:.3f} |")
    lines.append(f"chosen length (>= {payload['peak_share']:.0%} peak before the last quarter): "
                 f"{payload['chosen_length']}")
    return "\n".join(lines)


def main(argv=None) -> int:
    from atmom.cli import positive_int  # JAX: 2.6 s on a 2-core CPU; this module imports without it
    from experiments import cli

    p = cli.tool_parser("experiments.training_length", __doc__.splitlines()[0], seeds=16,
                        steps=80_000, out="results/training_length")
    p.add_argument("--eval-every", type=positive_int, default=1_000,
                   help="steps between validations (the horizons' resolution)")
    args = p.parse_args(argv)
    if args.steps % args.eval_every:
        p.error(f"--steps {args.steps} must be a multiple of --eval-every {args.eval_every}")

    def go() -> int:
        print(format_table(run(args.task, args.seeds, args.steps, args.eval_every, args.out,
                               args.data_dir, args.learning_rate, progress=not args.quiet)))
        return 0

    return cli.tool_main("experiments.training_length", p, args, go)


if __name__ == "__main__":
    sys.exit(main())
