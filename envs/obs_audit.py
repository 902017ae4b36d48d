"""Observation audit: is any feature constant in the training pairs but moving at evaluation?

A feature that never varies in the demonstrations gets no gradient through the policy's first
layer, so whatever it does at test time reaches the action through untrained weights. D'Claw's
success flag was such a feature while its demos were cut at the first success.

For each observation dimension this compares its spread over the training pairs (the training
experts and the amateurs of a generated dataset, before any noise augmentation) with its spread
over closed-loop rollouts of the expert from the evaluation starts (``atmom.bc.evaluate``'s reset
keys) for the whole budget, as a policy is evaluated::

    python -m envs.obs_audit --task dclaw                  # the task's default hold
    python -m envs.obs_audit --task dclaw --hold-steps 0   # demos cut at the first success
    python -m envs.obs_audit --task dclaw --hold-report    # do the operators hold the valve?

``verdict``: ``TRAP`` when the training spread is nil (std below ``1e-6``) and the evaluation one is
not; ``shift`` when more than 5 % of the evaluation values fall outside the training range; else
``ok``.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from atmom.bc.evaluate import eval_keys
from atmom.cli import report_main

from . import demos, tasks

# Feature names, in observation order (see envs/qbchain.py, envs/dclaw.py).
FEATURES = {
    "qbchain_pick_drop": [f"{k}{i}" for k in ("q", "dq", "tau") for i in range(4)],
    "dclaw_turn": [f"q{i}" for i in range(9)] + [f"dq{i}" for i in range(9)] + [
        "target", "cos_target", "sin_target", "theta", "cos_theta", "sin_theta", "dtheta",
        "success", "angle_error"],
}
NIL_STD = 1e-6
SHIFT_SHARE = 0.05


@dataclasses.dataclass(frozen=True)
class Row:
    """One observation dimension's spread in training and at evaluation."""

    index: int
    name: str
    train_min: float
    train_max: float
    train_std: float
    eval_min: float
    eval_max: float
    eval_std: float
    outside: float  # share of evaluation values outside [train_min, train_max]

    @property
    def verdict(self) -> str:
        if self.train_std < NIL_STD and self.eval_std >= NIL_STD:
            return "TRAP"
        return "shift" if self.outside > SHIFT_SHARE else "ok"


def compare(train: np.ndarray, evaluation: np.ndarray, names: Sequence[str]) -> list[Row]:
    """Rows of the audit for training observations ``[N, d]`` and evaluation ones ``[K, d]``."""
    train, evaluation = np.asarray(train, np.float64), np.asarray(evaluation, np.float64)
    if train.ndim != 2 or evaluation.ndim != 2 or train.shape[1] != evaluation.shape[1]:
        raise ValueError(f"need [N, d] and [K, d] observations, got {train.shape} and "
                         f"{evaluation.shape}")
    if len(names) != train.shape[1]:
        raise ValueError(f"{len(names)} names for {train.shape[1]} observation dimensions")
    lo, hi = train.min(0), train.max(0)
    # Round-off of a constant feature is no spread: compare at float32 resolution.
    tol = 1e-6 * np.maximum(1.0, np.abs(np.concatenate([lo[None], hi[None]])).max(0))
    outside = ((evaluation < lo - tol) | (evaluation > hi + tol)).mean(0)
    return [Row(i, names[i], lo[i], hi[i], train.std(0)[i], evaluation.min(0)[i],
                evaluation.max(0)[i], evaluation.std(0)[i], outside[i])
            for i in range(train.shape[1])]


def table(rows: Sequence[Row]) -> str:
    """The audit as a Markdown table."""
    out = ["| # | feature | train min | train max | train std | eval min | eval max | eval std "
           "| eval outside train range | verdict |",
           "|---:|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        out.append(f"| {r.index} | {r.name} | {r.train_min:.3g} | {r.train_max:.3g} | "
                   f"{r.train_std:.3g} | {r.eval_min:.3g} | {r.eval_max:.3g} | {r.eval_std:.3g} "
                   f"| {100 * r.outside:.1f}% | {r.verdict} |")
    return "\n".join(out)


def audit(task: str, *, n_expert: int | None = None, n_amateur: int | None = None,
          hold_steps: int | None = None, eval_runs: int = 32, seed: int = 0,
          env_config: dict | None = None, generator: demos.Generator | None = None):
    """``(rows, info)``: the audit of ``task``'s dataset (its default sizes, hold and the
    experiments' calibrated env config unless given) against ``eval_runs`` expert rollouts."""
    spec = tasks.get(task)
    env_config = dict(spec.calibrated_env_config if env_config is None else env_config)
    # One batch shape for generation and evaluation rollouts: one compilation.
    gen = demos.Generator(spec.name, env_config) if generator is None else generator
    config = demos.GeneratorConfig(spec.name, n_expert=n_expert, n_amateur=n_amateur,
                                   hold_steps=hold_steps, seed=seed, batch_size=eval_runs,
                                   env_config=env_config)
    episodes, summary = gen.generate(config)
    n_train = config.n_expert - config.n_valid
    expert = [e for e in episodes if e.operator == "expert"][:n_train]
    amateur = [e for e in episodes if e.operator == "amateur"]
    train = np.concatenate([e.obs for e in expert + amateur])
    records = gen.rollout(eval_keys(range(1, eval_runs + 1)), jnp.zeros(eval_runs))
    obs, success = np.asarray(records[0]), np.asarray(records[3])
    rows = compare(train, obs.reshape(-1, obs.shape[-1]), FEATURES[spec.name])
    info = {"task": spec.name, "hold_steps": config.hold_steps, "train_pairs": int(len(train)),
            "train_episodes": f"{len(expert)} expert + {len(amateur)} amateur",
            "alpha": round(summary.alpha, 3),
            "eval_steps": int(obs.shape[0] * obs.shape[1]),
            "eval_ever_success": float(success.any(1).mean()), "env_config": env_config}
    return rows, info


def hold_report(task: str, *, episodes: int = 16, seed: int = 0, skill: float = 0.5,
                generator: demos.Generator | None = None) -> dict[str, dict[str, float]]:
    """How well the scripted operators keep ``task`` solved after its first success.

    ``episodes`` expert and as many amateur (``skill``) episodes, rolled out for the whole budget
    from the generator's own keys (one batch of ``2 * episodes``). Per kind: episodes solved,
    steps to the first success (median, max), the share of the steps after it that are still in
    tolerance (pooled, and within the first 10/20/40 of them), the share of episodes held to the
    end, the steps until the operator's action stops changing (median, max: the expert retreats
    and parks), and the share of all steps that come after the first success.
    """
    spec = tasks.get(task)
    gen = demos.Generator(spec.name) if generator is None else generator
    keys = jnp.concatenate([demos.episode_keys(seed, k, 0, episodes) for k in demos.KINDS])
    skills = jnp.concatenate([jnp.zeros(episodes), jnp.full(episodes, skill)])
    records = gen.rollout(keys, skills)
    actions, success = np.asarray(records[1]), np.asarray(records[3])
    out = {}
    for j, kind in enumerate(demos.KINDS):
        s, a = success[j * episodes:(j + 1) * episodes], actions[j * episodes:(j + 1) * episodes]
        solved = np.flatnonzero(s.any(1))
        first = s.argmax(1)
        after = [s[i, first[i]:] for i in solved]
        settle = []
        for i in solved:
            moving = np.flatnonzero(np.abs(np.diff(a[i, first[i]:], axis=0)).max(1) > 1e-6)
            settle.append(moving.max() + 1 if moving.size else 0)
        row = {"solved": len(solved) / episodes}
        if len(solved):
            row.update({
                "first_median": float(np.median(first[solved] + 1)),
                "first_max": int((first[solved] + 1).max()),
                "held": float(np.concatenate(after).mean()),
                **{f"held_{h}": float(np.concatenate([x[:h + 1] for x in after]).mean())
                   for h in (10, 20, 40)},
                "held_to_end": float(np.mean([x.all() for x in after])),
                "settle_median": float(np.median(settle)), "settle_max": int(max(settle)),
                "share_after": float(sum(len(x) for x in after) / s.size),
            })
        out[kind] = row
    return out


def main(argv=None) -> int:
    """``python -m envs.obs_audit``: print the audit table of one task."""
    p = argparse.ArgumentParser(prog="python -m envs.obs_audit", description=__doc__.split("\n")[0])
    p.add_argument("--task", required=True, choices=sorted(tasks.ALIASES))
    p.add_argument("--expert", type=int, default=None, help="expert episodes (paper default)")
    p.add_argument("--amateur", type=int, default=None, help="amateur episodes (paper default)")
    p.add_argument("--hold-steps", type=int, default=None, help="default: the task's")
    p.add_argument("--runs", type=int, default=32, help="expert rollouts from evaluation starts")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--default-env", action="store_true",
                   help="the env's default config instead of the experiments' calibrated one")
    p.add_argument("--hold-report", action="store_true",
                   help="instead: how the operators hold the solved state (--runs/2 each)")
    return report_main(p, argv, lambda args: _main(p, args))


def _main(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if args.runs <= 1:
        p.error(f"--runs must be at least 2, got {args.runs}")
    spec = tasks.get(args.task)
    if args.hold_report:
        for kind, row in hold_report(spec.name, episodes=args.runs // 2, seed=args.seed).items():
            print(kind, " ".join(f"{k}={v:.3g}" for k, v in row.items()))
        return 0
    try:
        rows, info = audit(spec.name, n_expert=args.expert, n_amateur=args.amateur,
                           hold_steps=args.hold_steps, eval_runs=args.runs, seed=args.seed,
                           env_config={} if args.default_env else None)
    except ValueError as err:
        p.error(str(err))
    print(" ".join(f"{k}={v}" for k, v in info.items()))
    print(table(rows))
    traps = [r.name for r in rows if r.verdict == "TRAP"]
    print(f"traps: {', '.join(traps) if traps else 'none'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
