"""Demonstration generator: scripted experts and amateurs → episodes → a dataset file.

``python -m envs.demos --task qbchain --out demos/qbchain.hdf5`` runs the task's expert and an
:class:`~envs.operators.amateur.Amateur` around it in the MJX env, batched (``jit(vmap)`` over
episodes, ``lax.scan`` over the step budget), and writes the episodes with
:func:`atmom.bc.data.write`. Episode ``i`` of a kind is rolled out from
``fold_in(fold_in(key(seed), kind), i)`` and episodes are examined in index order, so the same
seed and batch size give the same file bytes (on one backend). The batch size is part of that
identity: XLA compiles each batch shape to slightly different float arithmetic, and contact-rich
physics amplifies the last-bit differences, so another ``--batch-size`` gives other (statistically
alike) episodes from the same keys; it is recorded in the file's metadata.

An episode is recorded up to and including the first step after which the task's
``metrics["success"]`` holds plus the task's ``demo_hold_steps`` (``envs.tasks``; D'Claw 20: the
operator keeps the valve at the target while the recording goes on, so that the observation's
success flag is set in training pairs too), else for the full budget. By default only successful
episodes are kept (the paper: "all demonstrations were successful"); failed ones are discarded and
more are rolled out, up to a cap. The defaults are the paper's dataset sizes.

Files carry ``metadata["demo_version"]`` (:data:`DEMO_VERSION`); :func:`check_current` refuses a
file of an older generator (version 1 cut D'Claw demos at the first success) and
:func:`load_or_generate` regenerates it, saying so in one line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import time
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import atmom
from atmom._extras import needs_extra
from atmom.bc import data as atdata
from atmom.cli import check_seed, check_terminated, check_writable_folder, guarded, lock_output
from atmom.cli import quiet as quiet_logs

from . import make
from .operators.amateur import Amateur, AmateurConfig
from .tasks import ALIASES, REGISTRY, task_name

with needs_extra("bc", __name__):
    from tqdm import tqdm

KINDS = ("expert", "amateur")
# What the generator records. 1: demos cut at the first success (files without the key);
# 2: each task's demo_hold_steps recorded after it (D'Claw 20).
DEMO_VERSION = 2
logger = logging.getLogger("envs")


# robomimic's ``env_args["type"]`` of the files: MJX/Brax envs, none of robomimic's own env types,
# so robomimic trains on a file with rollouts off; ``envs.make(env_name, **env_kwargs)`` (or Brax's
# ``get_environment``) builds the env.
ENV_TYPE = "brax"


@dataclasses.dataclass(frozen=True)
class GeneratorConfig:
    """What to generate. ``None`` sizes take the paper's defaults for the task.

    Attributes:
      task: ``qbchain``/``qbchain_pick_drop`` or ``dclaw``/``dclaw_turn``.
      n_expert: expert episodes in total (train + validation).
      n_amateur: amateur episodes.
      n_valid: how many of the expert episodes (the last ones) form the validation split.
      seed: root seed of everything random (env resets, operators).
      skill: the amateur's severity, :attr:`AmateurConfig.skill`.
      keep_failed: keep unsuccessful episodes instead of discarding and replacing them.
      hold_steps: steps still recorded after the first success (within the budget); ``None``
        takes the task's ``demo_hold_steps`` (qbchain 0: a demo ends when the cube rests in the
        box; D'Claw 20: the operator holds the valve at the target while recording goes on).
      batch_size: episodes rolled out per compiled call (memory vs. progress granularity).
      max_attempts_factor: give up after ``factor · n + batch_size`` attempts for one kind.
      env_config: keyword arguments of the task's env.
    """

    task: str
    n_expert: int | None = None
    n_amateur: int | None = None
    n_valid: int | None = None
    seed: int = 0
    skill: float = 0.5
    keep_failed: bool = False
    hold_steps: int | None = None
    batch_size: int = 32
    max_attempts_factor: int = 4
    env_config: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        full = task_name(self.task)
        d = REGISTRY[full]
        object.__setattr__(self, "task", full)
        n_expert = d.n_train_expert + d.n_valid_expert if self.n_expert is None else self.n_expert
        n_amateur = d.n_amateur if self.n_amateur is None else self.n_amateur
        object.__setattr__(self, "n_expert", n_expert)
        object.__setattr__(self, "n_amateur", n_amateur)
        if self.hold_steps is None:
            object.__setattr__(self, "hold_steps", d.demo_hold_steps)
        ints = ("n_expert", "n_amateur", "seed", "hold_steps", "batch_size", "max_attempts_factor")
        for name in ints:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
        # PRNG keys hold 32 bits: a larger seed would silently alias a smaller one's episodes.
        check_seed(self.seed)
        if self.n_expert + self.n_amateur == 0:
            raise ValueError("nothing to generate: n_expert + n_amateur is 0")
        if self.batch_size == 0 or self.max_attempts_factor == 0:
            raise ValueError("batch_size and max_attempts_factor must be >= 1")
        if self.n_valid is None:
            # The paper's validation share, scaled to the requested number of expert episodes.
            share = d.n_valid_expert / (d.n_train_expert + d.n_valid_expert)
            object.__setattr__(self, "n_valid", int(round(share * self.n_expert)))
        if not isinstance(self.n_valid, int) or not 0 <= self.n_valid <= self.n_expert:
            raise ValueError(f"n_valid must be an integer in [0, n_expert={self.n_expert}]")
        if not 0.0 <= self.skill <= 1.0:
            raise ValueError(f"skill must be in [0, 1], got {self.skill}")
        object.__setattr__(self, "env_config", dict(self.env_config))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class Summary:
    """What a generation produced (the CLI prints :meth:`line`)."""

    task: str
    n_expert: int
    n_valid: int
    n_amateur: int
    steps_expert: int
    steps_amateur: int
    attempts: Mapping[str, int]
    discarded: Mapping[str, int]
    success_rate: Mapping[str, float]  # over all attempts, per kind
    alpha: float  # amateur share of the (s, a) pairs of the default training mix
    deviation_rate: float  # share of amateur steps flagged as deviations
    seconds: float

    def line(self) -> str:
        rate = ", ".join(f"{k} {100 * v:.1f}%" for k, v in self.success_rate.items())
        disc = ", ".join(f"{k} {v}" for k, v in self.discarded.items())
        return (
            f"{self.task}: {self.n_expert} expert ({self.n_expert - self.n_valid} train, "
            f"{self.n_valid} valid) + {self.n_amateur} amateur episodes, "
            f"{self.steps_expert + self.steps_amateur} steps; success {rate}; "
            f"discarded {sum(self.discarded.values())} ({disc}); alpha={self.alpha:.3f}; "
            f"amateur deviation rate {100 * self.deviation_rate:.1f}%; {self.seconds:.1f} s"
        )


class GenerationError(RuntimeError):
    """Not enough successful episodes within the attempt cap."""


def episode_budget(env) -> int:
    """The env's control-step budget per episode."""
    config = getattr(env, "config", None)
    budget = getattr(config, "episode_length", None) or getattr(env, "episode_length", None)
    if not isinstance(budget, int) or budget <= 0:
        raise ValueError(f"{type(env).__name__} exposes no positive config.episode_length")
    return budget


def make_expert(task: str, env):
    """The task's scripted expert operator."""
    return REGISTRY[task_name(task)].make_expert(env)


def make_rollout(env, operator, budget: int):
    """``jit(vmap)`` rollout ``(keys (B,), skills (B,))`` → per-step records of each episode.

    ``operator`` is an :class:`Amateur`; ``skill=0`` episodes are exactly its expert's, so one
    compiled function rolls out both kinds. Each record at step ``t`` holds the observation
    *before* the action, the action, its deviation flag, whether the task is solved *after* it,
    the simulator's ``qpos`` before it, and the observation and reward *after* it (robomimic's
    ``next_obs`` and ``rewards``).
    """

    def rollout(key, skill):
        k_reset, k_op, k_run = jax.random.split(key, 3)
        state = env.reset(k_reset)
        op_state = operator.init(k_op, state, skill=skill)

        def step(carry, k):
            state, op_state = carry
            action, op_state, deviation = operator.act(op_state, state, k)
            nxt = env.step(state, action)
            record = (
                state.obs,
                jnp.asarray(action, jnp.float32),
                jnp.asarray(deviation, bool),
                nxt.metrics["success"] > 0.5,
                state.pipeline_state.qpos,
                nxt.obs,
                jnp.asarray(nxt.reward, jnp.float32),
            )
            return (nxt, op_state), record

        _, records = jax.lax.scan(step, (state, op_state), jax.random.split(k_run, budget))
        return records

    return jax.jit(jax.vmap(rollout))


def episode_keys(seed: int, kind: str, start: int, count: int) -> jax.Array:
    """Keys of episodes ``start .. start+count-1`` of ``kind`` (the same whatever the batching)."""
    kind_key = jax.random.fold_in(jax.random.key(seed), KINDS.index(kind))
    idx = jnp.arange(start, start + count, dtype=jnp.uint32)
    return jax.vmap(lambda i: jax.random.fold_in(kind_key, i))(idx)


def _trim(records, i: int, kind: str, hold_steps: int = 0) -> atdata.Episode:
    obs, actions, deviation, success, qpos, next_obs, rewards = (r[i] for r in records)
    solved = bool(success.any())
    budget = success.shape[0]
    length = min(int(success.argmax()) + 1 + hold_steps, budget) if solved else budget
    return atdata.Episode(
        obs=obs[:length],
        actions=actions[:length],
        deviation=deviation[:length],
        success=solved,
        operator=kind,
        states=qpos[:length],
        rewards=rewards[:length],
        next_obs=next_obs[:length],
    )


def _plan(need: Mapping[str, int], batch: int) -> dict[str, int]:
    """How many episodes of each kind the next batch rolls out: what is still needed first, then
    spare slots shared among the kinds still short (spares replace failures, if any)."""
    plan = {k: 0 for k in KINDS}
    slots = batch
    for k in KINDS:
        plan[k] = min(need[k], slots)
        slots -= plan[k]
    short = [k for k in KINDS if need[k] > 0]
    for i in range(slots):
        plan[short[i % len(short)]] += 1
    return plan


def _collect(rollout, config: GeneratorConfig, progress) -> tuple[dict, dict]:
    """Roll out batches until every kind has its episodes; episodes of a kind are examined in
    index order (the first ``n`` successes are kept), whatever the batch composition."""
    wanted = {"expert": config.n_expert, "amateur": config.n_amateur}
    skill = {"expert": 0.0, "amateur": config.skill}
    kept: dict[str, list[atdata.Episode]] = {k: [] for k in KINDS}
    attempts = {k: 0 for k in KINDS}
    next_index = {k: 0 for k in KINDS}
    while True:
        check_terminated()  # a SIGTERM Python dropped mid-batch (see atmom.cli)
        need = {k: wanted[k] - len(kept[k]) for k in KINDS}
        if not any(need.values()):
            return kept, attempts
        for k in KINDS:
            cap = config.max_attempts_factor * wanted[k] + config.batch_size
            if need[k] and next_index[k] >= cap:
                raise GenerationError(
                    f"only {len(kept[k])} of {wanted[k]} {k} episodes of {config.task} "
                    f"succeeded in {next_index[k]} attempts (cap); lower --skill, or pass "
                    "--keep-failed"
                )
        plan = _plan(need, config.batch_size)
        keys = jnp.concatenate(
            [episode_keys(config.seed, k, next_index[k], plan[k]) for k in KINDS if plan[k]]
        )
        skills = jnp.concatenate([jnp.full(plan[k], skill[k]) for k in KINDS if plan[k]])
        records = jax.tree.map(np.asarray, rollout(keys, skills))
        row = 0
        for k in KINDS:
            for _ in range(plan[k]):
                if len(kept[k]) < wanted[k]:
                    attempts[k] += 1
                    episode = _trim(records, row, k, config.hold_steps)
                    if episode.success or config.keep_failed:
                        kept[k].append(episode)
                        if progress is not None:
                            progress.update(1)
                row += 1
            next_index[k] += plan[k]


def generate(
    task: str,
    n_expert: int | None = None,
    n_amateur: int | None = None,
    seed: int = 0,
    *,
    progress: bool | None = False,
    **kwargs,
) -> tuple[list[atdata.Episode], Summary]:
    """Generate expert then amateur episodes; see :class:`GeneratorConfig` for ``kwargs``.

    Returns the episodes (experts first, the last ``n_valid`` of them for validation) and a
    :class:`Summary`.
    """
    config = GeneratorConfig(task, n_expert=n_expert, n_amateur=n_amateur, seed=seed, **kwargs)
    return generate_from_config(config, progress=progress)


class Generator:
    """A task's env, operators and compiled rollout, reusable across generations.

    The compiled rollout depends only on the task, its env config and the batch size (skill is a
    traced input), so experiments and tests that make several datasets compile it once.
    """

    def __init__(self, task: str, env_config: Mapping[str, Any] | None = None):
        self.task = task_name(task)
        self.env_config = dict(env_config or {})
        self.env = make(self.task, **self.env_config)
        self.budget = episode_budget(self.env)
        self.expert = make_expert(self.task, self.env)
        # Skill comes per episode at init; the config's own skill is never used here.
        self.amateur = Amateur(
            self.expert, AmateurConfig(), ctrl_range=self.env.mj_model.actuator_ctrlrange
        )
        self.rollout = make_rollout(self.env, self.amateur, self.budget)

    def generate(
        self, config: GeneratorConfig, *, progress: bool | None = False
    ) -> tuple[list[atdata.Episode], Summary]:
        """Episodes per ``config`` (whose task and env config must be this generator's), with a
        progress bar if ``progress`` (``None``: on a terminal only)."""
        if config.task != self.task or dict(config.env_config) != self.env_config:
            raise ValueError(
                f"config is for {config.task} {config.env_config}, this generator for "
                f"{self.task} {self.env_config}"
            )
        t0 = time.perf_counter()
        logger.info(f"{config.task}: generating {config.n_expert} expert and {config.n_amateur} "
                    f"amateur episodes (seed {config.seed})")
        bar = None
        if progress is not False:
            total = config.n_expert + config.n_amateur
            bar = tqdm(total=total, desc=config.task, unit="ep", file=sys.stderr,
                       disable=None if progress is None else False)
        try:
            episodes, attempts = _collect(self.rollout, config, bar)
        finally:
            if bar is not None:
                bar.close()
        return episodes["expert"] + episodes["amateur"], _summarize(
            config, episodes, attempts, time.perf_counter() - t0
        )


def _summarize(config: GeneratorConfig, episodes, attempts, seconds: float) -> Summary:
    n_train = config.n_expert - config.n_valid
    train_steps = sum(e.num_samples for e in episodes["expert"][:n_train])
    amateur_steps = sum(e.num_samples for e in episodes["amateur"])
    amateur_dev = sum(int(e.deviation.sum()) for e in episodes["amateur"])
    kept_success = {k: sum(e.success for e in episodes[k]) for k in KINDS}
    return Summary(
        task=config.task,
        n_expert=config.n_expert,
        n_valid=config.n_valid,
        n_amateur=config.n_amateur,
        steps_expert=sum(e.num_samples for e in episodes["expert"]),
        steps_amateur=amateur_steps,
        attempts=attempts,
        discarded={k: attempts[k] - len(episodes[k]) for k in KINDS},
        success_rate={k: kept_success[k] / attempts[k] if attempts[k] else 0.0 for k in KINDS},
        alpha=amateur_steps / max(train_steps + amateur_steps, 1),
        deviation_rate=amateur_dev / max(amateur_steps, 1),
        seconds=seconds,
    )


def generate_from_config(
    config: GeneratorConfig, *, progress: bool | None = False
) -> tuple[list[atdata.Episode], Summary]:
    """Episodes per ``config`` with a fresh :class:`Generator` (compiles the rollout)."""
    t0 = time.perf_counter()
    episodes, summary = Generator(config.task, config.env_config).generate(
        config, progress=progress
    )
    return episodes, dataclasses.replace(summary, seconds=time.perf_counter() - t0)


def metadata(config: GeneratorConfig, summary: Summary, env=None) -> dict[str, Any]:
    """The file's metadata: only deterministic facts (no timings), so bytes depend on the seed;
    with the task's facts (``TaskSpec.facts``: dims, obs keys, bounds), which the file's readers
    check it against."""
    env = make(config.task, **config.env_config) if env is None else env
    env_cfg = getattr(env, "config", None)
    env_dict = dataclasses.asdict(env_cfg) if dataclasses.is_dataclass(env_cfg) else {}
    return {
        "task": config.task,
        "demo_version": DEMO_VERSION,
        "env_config": json.loads(json.dumps(env_dict, default=list)),
        "generator": config.to_dict(),
        "seed": config.seed,
        "budget": episode_budget(env),
        "attempts": dict(summary.attempts),
        "discarded": dict(summary.discarded),
        "versions": {
            "atmom": atmom.__version__,
            "jax": jax.__version__,
            "mujoco": mujoco.__version__,
        },
        **REGISTRY[config.task].facts(),
    }


def write_dataset(
    path, config: GeneratorConfig, *, progress: bool | None = False,
    generator: Generator | None = None, compact: bool = False,
) -> Summary:
    """Generate per ``config`` (with ``generator``, if given) and write ``path`` atomically.

    ``compact`` leaves out what training never reads (the simulator states, next observations
    and rewards) and gzips the arrays: the same pairs in a file of 0.26-0.41 the size (D'Claw
    and qbchain, paper sizes), for a study that commits its datasets (rendering a demo needs its
    states: write it in full)."""
    t0 = time.perf_counter()
    generator = Generator(config.task, config.env_config) if generator is None else generator
    episodes, summary = generator.generate(config, progress=progress)
    summary = dataclasses.replace(summary, seconds=time.perf_counter() - t0)
    meta = metadata(config, summary, generator.env)
    env_args = {"env_name": config.task, "type": ENV_TYPE, "env_kwargs": dict(config.env_config)}
    if compact:
        episodes = [dataclasses.replace(e, states=None, next_obs=None, rewards=None)
                    for e in episodes]
    atdata.write(path, episodes, meta, n_valid_expert=config.n_valid, env_args=env_args,
                 compress=compact)
    return summary


def _stale(ds: atdata.Dataset) -> str | None:
    """Why ``ds`` is not what this generator version makes, or None."""
    version = ds.metadata.get("demo_version", 1)
    if version == DEMO_VERSION:
        return None
    why = " (D'Claw demos cut at the first success)" if version == 1 else ""
    return f"made by demo generator version {version}{why}, this is version {DEMO_VERSION}"


def check_current(ds: atdata.Dataset, path="dataset") -> atdata.Dataset:
    """``ds`` if a generator of this :data:`DEMO_VERSION` made it, else a one-line
    ``atdata.DatasetError`` saying how to regenerate it."""
    reason = _stale(ds)
    if reason is not None:
        short = REGISTRY[task_name(ds.task)].short_name
        raise atdata.DatasetError(f"{path}: {reason}; regenerate it: python -m envs.demos "
                                  f"--task {short} --out {path} --force")
    return ds


def load_or_generate(
    path, config: GeneratorConfig, *, progress: bool | None = False,
    generator: Generator | None = None, compact: bool = False,
) -> atdata.Dataset:
    """The dataset at ``path`` if this generator version made it from ``config``; else generate
    it there first (an old or unreadable file is replaced, with a one-line note on stderr).

    For experiments that build their data on the fly and cache it to a file; ``compact`` as in
    :func:`write_dataset`.
    """
    if os.path.exists(path):
        try:
            ds = atdata.read(path, task=config.task)
        except atdata.DatasetError as err:
            logger.warning(f"envs.demos: regenerating an unreadable file: {err}")
            ds = None
        if ds is not None and _stale(ds) is not None:
            logger.warning(f"envs.demos: regenerating {path}: {_stale(ds)}")
            ds = None
        if ds is not None and ds.metadata.get("generator") == json.loads(
            json.dumps(config.to_dict())
        ):
            return ds
    write_dataset(path, config, progress=progress, generator=generator, compact=compact)
    return atdata.read(path, task=config.task)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m envs.demos",
        description="Generate expert and amateur demonstrations of a task into an HDF5 dataset.",
    )
    p.add_argument("--task", required=True, choices=sorted(ALIASES), help="which robot task")
    p.add_argument("--out", required=True, help="dataset file to write (.hdf5)")
    p.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
    p.add_argument("--expert", type=int, default=None, help="expert episodes (paper default)")
    p.add_argument("--amateur", type=int, default=None, help="amateur episodes (paper default)")
    p.add_argument("--valid", type=int, default=None, help="expert episodes kept for validation")
    p.add_argument("--skill", type=float, default=0.5, help="amateur severity in [0, 1]")
    p.add_argument("--batch-size", type=int, default=32, help="episodes per compiled rollout")
    p.add_argument(
        "--hold-steps", type=int, default=None,
        help="steps recorded after the first success (default: the task's, "
        + ", ".join(f"{t.short_name} {t.demo_hold_steps}" for t in REGISTRY.values()) + ")",
    )
    p.add_argument(
        "--keep-failed", action="store_true", help="keep unsuccessful episodes too (default: drop)"
    )
    p.add_argument("--force", action="store_true", help="replace --out if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bar or info lines")
    return p


def main(argv=None) -> int:
    return guarded("envs.demos", lambda: _main(argv))


def _main(argv) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    out = os.path.abspath(args.out)
    # Everything about --out is checked before the generation, which takes minutes.
    if os.path.isdir(out):
        parser.error(f"--out {args.out} is a directory; give a file name")
    if not os.path.isdir(os.path.dirname(out)):
        parser.error(f"--out folder {os.path.dirname(args.out) or '.'} does not exist")
    if os.path.lexists(out) and not args.force:
        parser.error(f"--out {args.out} exists; pass --force to replace it")
    try:
        check_writable_folder(os.path.dirname(out), "--out folder")
    except ValueError as err:
        parser.error(str(err))
    try:
        config = GeneratorConfig(
            args.task,
            n_expert=args.expert,
            n_amateur=args.amateur,
            n_valid=args.valid,
            seed=args.seed,
            skill=args.skill,
            keep_failed=args.keep_failed,
            hold_steps=args.hold_steps,
            batch_size=args.batch_size,
        )
    except ValueError as err:
        parser.error(str(err))
    quiet_logs(args.quiet)
    try:
        with lock_output(out):  # a full disk ends in one line (guarded)
            summary = write_dataset(out, config, progress=False if args.quiet else None)
    except GenerationError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(summary.line())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
