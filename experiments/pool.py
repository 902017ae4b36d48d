"""A replicated experiment's missing rows in a few compiled programs, each row stored when done.

With dataset replicates or fresh starts (``ExperimentConfig.hierarchical``: plain BC, the
built-in step, one device) :func:`compute` takes every missing (arm, replicate) job of an
:func:`experiments.runner.run_units` call at once:

1. **Layout** (:func:`layout`): the models of each job are cut into blocks of ``S`` seeds, ``S``
   the gcd of its row config's model counts, and every config's blocks are dealt out to ``n``
   training calls of one shape (``n`` from :data:`CALL_MODEL_STEPS`); a config's blocks short
   of a full call are padded with copies of its last one, whose models are dropped.
2. **Training**: one program (:func:`experiments.training.pool_program`) trains the blocks of
   every row config of a call side by side, each block on its own dataset of the stacked ones
   (the tiled pairs, the validation pairs padded to one count with zero weights), with the
   keys of ``experiments.training.replicate_keys``; every call runs the same program.
3. **Evaluation**: the trained models queue up and are rolled out :func:`chunk_size` at a time,
   each with its own fresh starts (``atmom.bc.evaluate.fresh_key_rows``, computed inside) or
   the shared ones, together with its action MSE on its dataset's held-out pairs. One program
   per env, budget, runs, chunk and validation size serves every experiment of the task; it
   compiles on a background thread while the first call trains. The last chunk is padded.
4. **Rows**: an arm whose models are all evaluated on every replicate is handed back at once,
   so the runner writes its row files before the next call: a machine taken back mid-run loses
   only the arms in flight.

A row's numbers are those of :func:`experiments.runner.compute_rows` on the same arm to float
rounding, and its identity, file name and fingerprint are unchanged (tests/test_v2_study.py).
"""

from __future__ import annotations

import collections
import math
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from atmom.bc import evaluate as ev
from atmom.bc.arrays import dims_of, train_arrays
from experiments import results, runner, training

# Most model-steps in one training call. A call runs one loop per row config, and a loop of more
# models runs faster (one H100: 0.25 x 10^6 model-steps/s at 64 models, 0.72 x 10^6 at 1 024;
# docs/scaling.md), so calls are few; 2^27 takes 3-4.5 min on one H100 (the v2 preset's loops,
# 0.5-0.7 x 10^6 model-steps/s), so that one taken back with its machine loses little. On a
# CPU (750-3 350 model-steps/s, docs/benchmarks.md) 2^20 takes 5-25 min.
CALL_MODEL_STEPS = {"gpu": 2**27, "cpu": 2**20}
# Envs of one evaluation chunk: on a GPU the qbchain env step's rate levels off by 16 384 envs
# (docs/benchmarks.md, "Env step"); on a CPU one vmapped group (runner.CPU_MAX_ENVS).
EVAL_ENVS = {"gpu": 16_384, "cpu": runner.CPU_MAX_ENVS}

_compiler = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pool-compile")


def backend() -> str:
    """``"cpu"`` or ``"gpu"``: the key of :data:`CALL_MODEL_STEPS` and :data:`EVAL_ENVS`."""
    return "cpu" if jax.default_backend() == "cpu" else "gpu"


class Layout(NamedTuple):
    """How jobs train in calls of one shape (:func:`layout`)."""

    block: tuple[int, ...]  # per config: seeds per block
    blocks: tuple[tuple[tuple[int, int], ...], ...]  # per config: (job, first seed's offset)
    calls: int
    per_call: tuple[int, ...]  # per config: blocks in one call

    def models(self) -> int:
        """Models trained, padding included."""
        return self.calls * sum(u * s for u, s in zip(self.per_call, self.block, strict=True))


def layout(jobs: Sequence[tuple[int, int]], steps: int, cap: int) -> Layout:
    """The layout of ``jobs`` (``(config index, models)`` each, configs numbered from 0) trained
    ``steps`` steps in calls of at most about ``cap`` model-steps."""
    block, blocks = [], []
    for c in range(1 + max(c for c, _ in jobs)):
        mine = [j for j, (cj, _) in enumerate(jobs) if cj == c]
        s = math.gcd(*(jobs[j][1] for j in mine))
        block.append(s)
        blocks.append(tuple((j, o) for j in mine for o in range(0, jobs[j][1], s)))
    models = sum(n for _, n in jobs)
    calls = max(1, min(-(-models * steps // cap), max(len(b) for b in blocks)))
    return Layout(tuple(block), tuple(blocks), calls, tuple(-(-len(b) // calls) for b in blocks))


def chunk_size(models: int, runs: int, envs: int) -> int:
    """Models per evaluation chunk: ``envs`` envs' worth of ``runs`` each, at most ``models``."""
    return max(1, min(models, envs // runs))


class Job(NamedTuple):
    """One (arm, replicate) to compute."""

    unit: int  # its (mix, row, seeds) unit's index in the runner's list
    ctx: Any  # its replicate's runner.Context
    mix: int
    row: Any  # experiments.rows.Row
    seeds: tuple[int, ...]
    config: int  # its row config's index in its group's
    data: int  # its dataset's index in its group's stack


def compute(ctx, todo: Sequence[tuple]) -> Iterator[tuple[int, list[dict]]]:
    """``(index into todo, entries)`` for each ``(mix index, row, seeds, missing replicates)``
    unit of ``todo`` as soon as it is complete, its entries in ``missing``'s order."""
    groups: dict[int, list] = collections.defaultdict(list)  # jobs of one training-pair count
    for u, (i, row, seeds, missing) in enumerate(todo):
        for r in missing:
            groups[r.mix(i, row.data)[0].num_pairs].append(
                (u, r, i, row, tuple(range(seeds[0], seeds[1] + 1))))
    entries: dict[int, dict[int, dict]] = collections.defaultdict(dict)
    for group in groups.values():
        for job, entry in _Group(ctx, group).run():
            missing = todo[job.unit][3]
            entries[job.unit][job.ctx.replicate] = entry
            if len(entries[job.unit]) == len(missing):
                mine = entries.pop(job.unit)
                if len(missing) > 1:  # as compute_rows records it
                    for e in mine.values():
                        e["replicates_together"] = len(missing)
                yield job.unit, [mine[r.replicate] for r in missing]


class _Group:
    """The jobs of one training-pair count: their stacked datasets, layout, queue and results."""

    def __init__(self, ctx, group: list):
        self.ctx, self.cfg = ctx, ctx.cfg
        configs, data_keys, datas, self.jobs = [], {}, [], []
        for u, r, i, row, seeds in group:
            tc = r.train_configs[row.key]
            if tc not in configs:
                configs.append(tc)
            key = (r.replicate, i, row.data)
            if key not in data_keys:
                data_keys[key] = len(datas)
                datas.append(train_arrays(r.mix(i, row.data)[0]))
            self.jobs.append(Job(u, r, i, row, seeds, configs.index(tc), data_keys[key]))
        self.configs = tuple(configs)
        host = training.stack_datasets(datas, ctx.val_pairs)
        self.val = (host.val_obs, host.val_actions, host.val_weights)  # indexed per chunk
        self.stacked = jax.tree.map(jnp.asarray, host)
        self.layout = layout([(j.config, len(j.seeds)) for j in self.jobs], self.cfg.steps,
                             CALL_MODEL_STEPS[backend()])
        self.program = training.pool_program(self.configs, dims_of(host), self.cfg.params)
        self.chunk = chunk_size(sum(len(j.seeds) for j in self.jobs), self.cfg.runs,
                                EVAL_ENVS[backend()])
        self.env = ctx.env(self.chunk)
        self.policy = ctx.policy(self.env)
        self.environment = results.environment_info()
        self.parts: dict[int, dict[int, Any]] = collections.defaultdict(dict)  # job: offset: part
        self.trained: dict[int, Any] = {}  # job: its TrainResult, models on the leading axis
        self.queue: collections.deque = collections.deque()  # (job, model) to evaluate
        self.outcome: dict[int, dict[int, list]] = collections.defaultdict(dict)
        self.seconds = {"train_s": collections.Counter(), "eval_s": collections.Counter()}
        self.chunks, self.wait_s, self.eval_total = 0, 0.0, 0.0

    def run(self) -> Iterator[tuple[Job, dict]]:
        lay = self.layout
        for k in range(lay.calls):
            blocks, real = self._call(k)
            if k == 0:  # its shapes known now: compile while the first call trains
                evaluator = self._evaluator(blocks)
            t = runner.timer()
            out = jax.device_get(self.program(self.stacked, blocks))
            seconds = t()
            trained = [(j, lay.block[c]) for c, mine in enumerate(real) for j, _ in mine]
            self._share("train_s", seconds, trained)
            n = sum(m for _, m in trained)
            self._log(f"training call {k + 1}/{lay.calls}: {n} models (and "
                      f"{lay.models() // lay.calls - n} padding) x {self.cfg.steps} steps in "
                      f"{seconds:.1f} s")
            for c, mine in enumerate(real):
                for b, (j, o) in enumerate(mine):
                    self._arrive(j, o, jax.tree.map(lambda x, b=b: x[b], out[c]))
            yield from self._evaluate(evaluator, final=k == lay.calls - 1)
        self._log(f"evaluation: {self.chunks} chunks of {self.chunk} models x {self.cfg.runs} "
                  f"runs in {self.eval_total:.1f} s, {self.wait_s:.1f} s of it waiting for its "
                  "compilation")

    def _log(self, msg: str) -> None:
        runner.log(self.ctx.progress, f"[{self.cfg.name}] {msg}")

    def _call(self, k: int):
        """Call ``k``'s inputs per config (seeds, dataset seeds, dataset index) and its real
        blocks."""
        lay, blocks, real = self.layout, [], []
        for c, own in enumerate(lay.blocks):
            u, s = lay.per_call[c], lay.block[c]
            mine = own[k * u: (k + 1) * u]
            chosen = [*mine, *[mine[-1] if mine else own[-1]] * (u - len(mine))]
            jobs = [self.jobs[j] for j, _ in chosen]
            blocks.append((np.array([job.seeds[o: o + s] for job, (_, o) in zip(
                              jobs, chosen, strict=True)], np.uint32),
                           np.array([job.ctx.dataset_seed for job in jobs], np.uint32),
                           np.array([job.data for job in jobs], np.int32)))
            real.append(mine)
        return tuple(blocks), real

    def _share(self, what: str, seconds: float, models: list[tuple[int, int]]) -> None:
        """``seconds`` shared out over jobs by their counts in ``models`` (job, count) pairs."""
        total = sum(n for _, n in models)
        for j, n in models:
            self.seconds[what][j] += seconds * n / total

    def _arrive(self, j: int, offset: int, part) -> None:
        """A block of job ``j`` trained; the job joins the queue once all its blocks have."""
        job = self.jobs[j]
        self.parts[j][offset] = part
        if len(self.parts[j]) * self.layout.block[job.config] < len(job.seeds):
            return
        parts = self.parts.pop(j)
        self.trained[j] = jax.tree.map(lambda *x: np.concatenate(x),
                                       *(parts[o] for o in sorted(parts)))
        self.queue.extend((j, m) for m in range(len(job.seeds)))

    def _evaluator(self, blocks) -> Future:
        """The compiled chunk program (a future), from the cache or compiling now."""
        cfg, e = self.cfg, self.chunk
        params = jax.eval_shape(self.program, self.stacked, blocks)[0].params
        params = jax.tree.map(lambda x: jax.ShapeDtypeStruct((e, *x.shape[2:]), x.dtype), params)
        key = ("pool", id(self.env), self.policy, self.ctx.budget, cfg.runs, cfg.starts, e,
               self.val[0].shape[1:], self.val[1].shape[1:], str(jax.tree.structure(params)))
        cache = self.ctx.cache.evaluators
        if key not in cache:
            fn = chunk_program(self.ctx.cache.evaluator(self.env, self.policy, self.ctx.budget),
                               self.policy, cfg.runs,
                               None if cfg.starts == "fresh" else cfg.eval_seeds)
            u32 = jax.ShapeDtypeStruct((e,), np.uint32)
            args = (params, u32, u32, *(jax.ShapeDtypeStruct((e, *x.shape[1:]), x.dtype)
                                        for x in self.val))
            # XLA compiles without Python's lock, so this overlaps the training on the device.
            cache[key] = _compiler.submit(lambda: fn.lower(*args).compile())
        return cache[key]

    def _evaluate(self, evaluator: Future, final: bool) -> Iterator[tuple[Job, dict]]:
        """Every full chunk of the queue (with ``final`` the rest too, padded) rolled out;
        the jobs whose models are all evaluated, with their entries."""
        while len(self.queue) >= self.chunk or (final and self.queue):
            take = [self.queue.popleft() for _ in range(min(self.chunk, len(self.queue)))]
            rows = take + [take[-1]] * (self.chunk - len(take))
            jobs = [self.jobs[j] for j, _ in rows]
            params = jax.tree.map(lambda *x: np.stack(x), *(
                jax.tree.map(lambda x, m=m: x[m], self.trained[j].params) for j, m in rows))
            index = np.array([job.data for job in jobs])
            t = runner.timer()
            program = evaluator.result()
            self.wait_s += t()
            out = jax.device_get(program(
                params, np.array([job.ctx.dataset_seed for job in jobs], np.uint32),
                np.array([job.seeds[m] for job, (_, m) in zip(jobs, rows, strict=True)],
                         np.uint32), *(x[index] for x in self.val)))
            seconds = t()
            self.chunks += 1
            self.eval_total += seconds
            self._share("eval_s", seconds, [(j, 1) for j, _ in take])
            for n, (j, m) in enumerate(take):
                self.outcome[j][m] = [x[n] for x in out]
                if len(self.outcome[j]) == len(self.jobs[j].seeds):
                    yield self.jobs[j], self._entry(j)

    def _entry(self, j: int) -> dict:
        job, cfg = self.jobs[j], self.cfg
        trained, got = self.trained.pop(j), self.outcome.pop(j)
        success, ever, last, bad, mse = (np.stack(x) for x in zip(
            *(got[m] for m in range(len(job.seeds))), strict=True))
        rollouts = ev.Rollouts(success=success, ever_success=ever, success_steps=None,
                               qpos=None, nonfinite=bad, success_last_step=last)
        result = training.bc_row(trained, self.configs[job.config].to_dict())
        seeds = list(job.seeds)
        entry = runner.row_entry(job.ctx, job.mix, job.row, seeds, result, rollouts,
                                 mse=[training.finite_or_none(x) for x in mse],
                                 environment=self.environment)
        entry["timings"] = {k: c.pop(j) for k, c in self.seconds.items()}
        if cfg.video is not None and seeds[0] <= cfg.video + 1 <= seeds[-1]:
            entry["video"] = runner.render_video(job.ctx, self.env, self.policy, trained.params,
                                                 cfg.video + 1 - seeds[0], entry["key"])
        return entry


def chunk_program(evaluate, policy, runs: int, shared_seeds: Sequence[int] | None):
    """``run(params [E], dataset seeds [E], seeds [E], val_obs [E, V, ds], val_actions,
    val_weights) -> (success, ever_success, success_last_step, nonfinite, action MSE)``, jitted:
    ``evaluate`` (``atmom.bc.evaluate.make_evaluate``'s) of each model from its fresh starts
    (``fresh_key_rows``), or from those of ``shared_seeds``; the MSE of the mean action on the
    model's validation pairs, weighted as ``val_weights``
    (``experiments.training.mean_action_error``)."""
    shared = None if shared_seeds is None else ev.eval_keys(shared_seeds)
    mse = jax.vmap(lambda p, obs, actions, weights: training.mean_action_error(
        policy, p, obs, actions, weights))

    def run(params, dataset_seeds, seeds, val_obs, val_actions, val_weights):
        r = evaluate(params, ev.fresh_key_rows(dataset_seeds, seeds, runs) if shared is None
                     else shared)
        return (r.success, r.ever_success, r.success_last_step, r.nonfinite,
                mse(params, val_obs, val_actions, val_weights))

    return jax.jit(run)
