"""Draw docs/figures/k_transient.png: At-Adam's dof factor k over the first steps of BC training.

Algorithm 1 of the paper leaves the initial statistics of z = log D open; ``atmom`` (as the
authors' code) starts from z_mean = 0 and the z_var that makes the first estimate k_init. Since z
of a BC gradient is far from 0, (z - z_mean)^2 is large until z_mean has caught up, so k starts
low; this figure shows how long that lasts at lambda = 0.9 and 0.999, on the paper's 5x100
policy trained on a synthetic BC problem with and without 20 % gross amateur actions.

    python docs/make_k_transient_figure.py [--steps 20000] [--out docs/figures/k_transient.png]

Deterministic (seeded); about a minute on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
from types import SimpleNamespace

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from atmom._io import atomic_write_bytes  # noqa: E402
from atmom.bc import train  # noqa: E402


def synthetic_bc(seed: int, amateur: float, n: int = 20_000, obs_dim: int = 12,
                 action_dim: int = 4) -> SimpleNamespace:
    """An expert a = tanh(W s) + small noise; a share ``amateur`` of pairs get random actions."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(obs_dim, action_dim)) / np.sqrt(obs_dim)

    def pairs(m, share):
        s = rng.normal(size=(m, obs_dim)).astype(np.float32)
        a = np.tanh(s @ w) + 0.05 * rng.normal(size=(m, action_dim))
        bad = rng.random(m) < share
        a[bad] = rng.uniform(-3.0, 3.0, size=(int(bad.sum()), action_dim))
        return s, a.astype(np.float32)

    obs, actions = pairs(n, amateur)
    val_obs, val_actions = pairs(2_000, 0.0)
    return SimpleNamespace(obs=obs, actions=actions, val_obs=val_obs, val_actions=val_actions)


def k_curves(steps: int, lam: float, amateur: float, seeds: int = 4):
    """Median over leaves of k, per record step, for ``seeds`` models (rows)."""
    config = train.TrainConfig(optimizer="at_adam", optimizer_kwargs={"dof_decay": lam},
                               num_steps=steps, eval_every=500, log_dof_every=100,
                               chunk_size=steps)
    data = synthetic_bc(0, amateur)
    run = jax.jit(jax.vmap(train.make_train(config, data)))
    result = run(train.seed_keys(list(range(1, seeds + 1))))
    k = np.stack([np.asarray(x) for x in jax.tree.leaves(result.dof)], axis=-1)
    return np.asarray(result.dof_step[0]), np.median(k, axis=-1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "figures",
                                                  "k_transient.png"))
    args = p.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.4), dpi=110)
    colors = {0.9: "tab:orange", 0.999: "tab:blue"}
    for lam in (0.9, 0.999):
        for amateur, style in ((0.0, "-"), (0.2, "--")):
            step, k = k_curves(args.steps, lam, amateur)
            label = f"λ = {lam}, {int(amateur * 100)} % amateur pairs"
            ax.plot(step, k.mean(axis=0), style, color=colors[lam], label=label)
            print(f"lam={lam} amateur={amateur}: median k at steps "
                  + ", ".join(f"{s}: {v:.2f}" for s, v in zip(step[[0, 9, 29, 49, -1]],
                                                           k.mean(axis=0)[[0, 9, 29, 49, -1]],
                                                           strict=True)))
    ax.set_xlabel("training step")
    ax.set_ylabel("median k over the 22 leaves")
    ax.set_yscale("log")
    ax.set_title("At-Adam's dof factor k from z_mean = 0 (mean of 4 seeds)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(args.out, buf.getvalue())
    print("wrote", args.out)


if __name__ == "__main__":
    main()
