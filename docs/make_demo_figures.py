"""Figures and numbers of docs/demos.md: expert vs amateur demonstrations of both tasks.

    python docs/make_demo_figures.py [--qbchain PATH] [--dclaw PATH] [--out docs/figures]

Reads each dataset (default: the experiments' cached paper-size datasets, seed 0; generated there
with the paper's defaults if missing),
prints a markdown table of per-kind statistics, and writes ``demos_qbchain.png`` (joint angles
over time, and the fingertip path from MuJoCo forward kinematics of the recorded ``states``) and
``demos_dclaw.png`` (finger-0 joint angles and the valve angle over time).
"""

from __future__ import annotations

import argparse
import os
import sys

import matplotlib

# envs/ is not installed: it runs from this checkout.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from atmom._io import atomic_path  # noqa: E402
from atmom.bc import data as atdata  # noqa: E402
from envs import demos, make  # noqa: E402

COLORS = {"expert": "tab:blue", "amateur": "tab:red"}
# D'Claw observation index of the valve angle theta (envs/dclaw.py: q 9, dq 9, target 3, theta).
DCLAW_THETA = 21


def episode_stats(episodes, da: int, hold: int = 0) -> dict[str, float]:
    """Mean time to success, joint-space path length, mean |jerk| (3rd difference of actions)
    and deviation share; the observation starts with the ``da`` actuated joint angles. A
    successful episode was recorded for ``hold`` steps after its first success (the generator's
    ``hold_steps``), which the path and jerk include and the time to success does not."""
    t = [e.num_samples - (hold if e.success else 0) for e in episodes]
    path = [np.abs(np.diff(e.obs[:, :da], axis=0)).sum() for e in episodes]
    jerk = [np.abs(np.diff(e.actions, n=3, axis=0)).mean() for e in episodes if e.num_samples > 3]
    dev = [e.deviation.mean() for e in episodes]
    return {
        "episodes": len(episodes),
        "steps": float(np.mean(t)),
        "path": float(np.mean(path)),
        "jerk": float(np.mean(jerk)),
        "deviation": float(np.mean(dev)),
    }


def table(ds: atdata.Dataset, da: int) -> str:
    meta = ds.metadata
    mix = atdata.mix(ds, len(ds.split("train_expert")), len(ds.split("amateur")))
    rows = [
        f"**{ds.task}** (seed {meta['seed']}, budget {meta['budget']} steps, "
        f"hold {meta['generator']['hold_steps']} steps, alpha = {mix.alpha:.3f})",
        "",
        "| kind | episodes | kept / attempts | steps to success | joint path (rad) | "
        "action jerk (rad) | deviation steps |",
        "|---|---|---|---|---|---|---|",
    ]
    for kind in demos.KINDS:
        s = episode_stats(ds.split(kind), da, meta["generator"]["hold_steps"])
        kept = s["episodes"]
        rows.append(
            f"| {kind} | {kept} | {kept} / {meta['attempts'][kind]} | {s['steps']:.1f} | "
            f"{s['path']:.2f} | {s['jerk']:.4f} | {100 * s['deviation']:.1f}% |"
        )
    return "\n".join(rows)


def _save(fig, path: str) -> None:
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)


def fingertip_path(env, states: np.ndarray) -> np.ndarray:
    """World position of the grasp site for each recorded qpos, by MuJoCo forward kinematics."""
    model = env.mj_model
    d = mujoco.MjData(model)
    out = np.zeros((states.shape[0], 3))
    for t, q in enumerate(states):
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        out[t] = d.site_xpos[env.grasp_site]
    return out


def _joint_panel(ax, ds, joints, names, ylabel):
    for kind in demos.KINDS:
        for k, e in enumerate(ds.split(kind)[:1]):
            for j, name in zip(joints, names, strict=True):
                style = ("-", "--", ":", "-.")[joints.index(j) % 4]
                label = f"{kind} {name}" if k == 0 else None
                ax.plot(
                    e.obs[:, j], style, color=COLORS[kind], alpha=0.8 - 0.2 * k, lw=1.2, label=label
                )
    ax.set_xlabel("control step")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=6, ncol=2)


def qbchain_figure(ds: atdata.Dataset, path: str) -> None:
    env = make(ds.task, **ds.metadata.get("env_config", {}))
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(9, 3.4), layout="constrained")
    _joint_panel(a0, ds, [0, 1, 2, 3], ["yaw", "pitch1", "pitch2", "finger"], "joint angle (rad)")
    a0.set_title("joint angles, first episode of each kind", fontsize=9)
    for kind in demos.KINDS:
        for k, e in enumerate(ds.split(kind)[:3]):
            p = fingertip_path(env, e.states)
            a1.plot(
                p[:, 0],
                p[:, 2],
                color=COLORS[kind],
                alpha=0.8 - 0.2 * k,
                lw=1.2,
                label=kind if k == 0 else None,
            )
            a1.plot(p[-1, 0], p[-1, 2], "o", color=COLORS[kind], ms=3)
    a1.set_xlabel("x (m)")
    a1.set_ylabel("z (m)")
    a1.set_title("fingertip path (side view), dot = success", fontsize=9)
    a1.legend(fontsize=7)
    _save(fig, path)


def dclaw_figure(ds: atdata.Dataset, path: str) -> None:
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(9, 3.4), layout="constrained")
    _joint_panel(a0, ds, [0, 1, 2], ["J0", "J1", "J2"], "finger 0 joint angle (rad)")
    a0.set_title("finger 0 joints, first episode of each kind", fontsize=9)
    for kind in demos.KINDS:
        for k, e in enumerate(ds.split(kind)[:3]):
            a1.plot(
                e.obs[:, DCLAW_THETA],
                color=COLORS[kind],
                alpha=0.8 - 0.2 * k,
                lw=1.2,
                label=kind if k == 0 else None,
            )
    a1.axhline(np.pi, color="k", lw=0.8, ls=":")
    a1.set_xlabel("control step")
    a1.set_ylabel("valve angle (rad)")
    a1.set_title("valve angle (target pi)", fontsize=9)
    a1.legend(fontsize=7)
    _save(fig, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--qbchain", default="results/datasets/qbchain_seed0.hdf5", help="qbchain dataset file"
    )
    p.add_argument(
        "--dclaw", default="results/datasets/dclaw_seed0.hdf5", help="D'Claw dataset file"
    )
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "figures"))
    args = p.parse_args(argv)
    if not os.path.isdir(args.out):
        p.error(f"--out folder {args.out} does not exist")
    for task, path, da, draw in (
        ("qbchain", args.qbchain, 4, qbchain_figure),
        ("dclaw", args.dclaw, 9, dclaw_figure),
    ):
        folder = os.path.dirname(os.path.abspath(path))
        os.makedirs(folder, exist_ok=True)
        if not os.path.exists(path):
            print(f"generating {path}", file=sys.stderr)
        # An older generator's file (or another config's) is regenerated, with a note.
        ds = demos.load_or_generate(path, demos.GeneratorConfig(task), progress=True)
        print(table(ds, da), end="\n\n")
        draw(ds, os.path.join(args.out, f"demos_{task}.png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
