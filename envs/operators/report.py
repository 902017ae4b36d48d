"""The command line that measures a scripted expert: success rate and steps over random starts.

Each expert module supplies its own rollout (``rollout(env, expert, key, miss_grasp)`` returning
per-step ``(success, extra, deviation)`` arrays); this module runs it batched and prints the
numbers, so both experts report alike.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence

import jax
import numpy as np

import envs
from atmom.cli import report_main


def expert_cli(
    argv: Sequence[str] | None,
    *,
    prog: str,
    description: str,
    task: str,
    make_expert: Callable,
    rollout: Callable,
    miss_help: str,
    extra_line: Callable[[np.ndarray], str] | None = None,
) -> int:
    """Parse ``--episodes/--seed/--miss-grasp``, roll the expert out and print its statistics.

    ``extra_line`` turns the rollout's second output (episodes x steps) into one more line.
    """
    parser = argparse.ArgumentParser(prog=f"python -m {prog}", description=description)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--miss-grasp", action="store_true", help=miss_help)
    return report_main(parser, argv, lambda args: _report(parser, args, task, make_expert, rollout,
                                                    extra_line))


def _report(parser, args, task, make_expert, rollout, extra_line) -> int:

    if args.episodes <= 0:
        parser.error(f"--episodes must be positive, got {args.episodes}")
    env = envs.make(task)
    expert = make_expert(env)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.episodes)
    fn = jax.jit(jax.vmap(lambda k: rollout(env, expert, k, args.miss_grasp)))
    success, extra, dev = (np.asarray(x) for x in fn(keys))
    final = success[:, -1] > 0.5
    first = np.where(success.any(1), success.argmax(1) + 1, -1)
    steps = first[first > 0]
    print(f"episodes {args.episodes}  miss_grasp {args.miss_grasp}  "
          f"final success {final.mean():.3f}  ever success {success.any(1).mean():.3f}")
    if steps.size:
        print(f"steps to success: median {np.median(steps):.0f}  min {steps.min()}  "
              f"max {steps.max()}  p90 {np.percentile(steps, 90):.0f}")
    if extra_line is not None:
        print(extra_line(extra))
    print(f"deviation steps per episode: {dev.sum(1).mean():.1f}")
    return 0
