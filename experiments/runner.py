"""The experiment runner: rows trained and evaluated one at a time, stored, then assembled.

A figure of the paper is ``(dataset mixes x rows x seeds) -> train -> evaluate``:

1. the demo dataset of the task is generated once per ``(task, seed, generator config)`` and cached
   under ``<out>/datasets/`` (atomically; every experiment of a run reuses it);
2. for every mix, :func:`atmom.bc.data.mix` builds the flat (s, a) pairs (a dose mix from its own
   skill's dataset, cut to its amateur share; the oracle row's without the flagged pairs:
   :mod:`experiments.dose`); for every row all seeds
   of a chunk train in one ``jit(vmap)`` (:func:`experiments.training.train_row`), split over
   ``devices`` devices when more than one;
3. the chunk's models x ``R`` runs are rolled out in one batched jit (:mod:`atmom.bc.evaluate`)
   with the evaluation seeds ``1..R``, the same for every row and mix; the mean-action MSE on the
   held-out expert pairs is computed from the same parameters;
4. the row is written to ``<out>/<name>/rows/`` with the fingerprint of its settings; a rerun with
   the same ``--out`` loads a row whose fingerprint matches instead of computing it (``force``
   recomputes);
5. once every row is there, :func:`assemble` pools each condition's chunks, judges the claims
   (:mod:`experiments.claims`) and writes ``<out>/<name>.json`` and ``<out>/figures/<name>.png``.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from atmom.bc import evaluate as ev
from atmom.bc import sharding
from experiments import claims as claimlib
from experiments import digests, results, training
from experiments import rows as rowtable
from experiments.config import ExperimentConfig, condition_key

# Most envs per vmapped evaluation step on a CPU backend (atmom.bc.evaluate.make_evaluate).
CPU_MAX_ENVS = 512
# MuJoCo Warp's contact pool per env of a vmapped step (envs.mjx_env: about 16 suffice).
WARP_CONTACTS_PER_ENV = 16
# The intervals a result file's figure and claims use (docs/results_schema.md).
CI_IN_FIGURE = "BCa bootstrap over models (95 %)"
CI_CLAIMS = ("BCa bootstrap of the mean difference, paired over training seeds (95 %); "
             "two-sided paired test; Holm across the claims of each family")
CI_CLAIMS_HIERARCHICAL = (
    "t interval of the mean over dataset replicates of each one's mean difference, paired over "
    "training seeds, its variance s^2/D on D-1 df (one dataset: over its models, starts nested "
    "in pairs or crossed with models; atmom.bc.stats.hierarchical_comparison) (95 %); "
    "two-sided t test and TOST; Holm across the claims of each family; power at Holm's "
    "first-step level from the claim's own variance components")


def log(enabled: bool, msg: str) -> None:
    if enabled:
        logging.getLogger("experiments").info(msg)


def timer() -> Callable[[], float]:
    t0 = time.perf_counter()
    return lambda: time.perf_counter() - t0


def fmt_rate(s: dict) -> str:
    lo, hi = s["bootstrap_95"]
    wl, wh = s["wilson_95"]
    return (f"{100 * s['rate']:5.1f}% [boot {100 * lo:.0f}-{100 * hi:.0f}, "
            f"Wilson {100 * wl:.0f}-{100 * wh:.0f}]")


class Cache:
    """What one process reuses across experiments: environments, datasets, compiled evaluators."""

    def __init__(self):
        self.envs: dict[str, Any] = {}
        self.datasets: dict[tuple[str, str], Any] = {}
        self.evaluators: dict[tuple, Callable] = {}
        # Demo generators by task variant: a dose experiment makes one dataset per amateur skill,
        # and one generator's compiled rollout serves them all (skill is a traced input).
        self.generators: dict[str, Any] = {}

    def env(self, task: str, env_config: dict | None = None):
        """The task's env, built with ``env_config`` (the demo generator's, same task variant)."""
        env_config = dict(env_config or {})
        key = json.dumps([task, env_config], sort_keys=True, default=str)
        if key not in self.envs:
            import envs  # MuJoCo and the task models (about 5 s): only where an env is built

            self.envs[key] = envs.make(task, **env_config)
        return self.envs[key]

    def dataset(self, out: str, generator, progress: bool, *, compact: bool = False):
        """The dataset of ``generator``: from ``<out>/datasets/``, or generated there atomically
        (``compact``: without the pairs' states, next observations and rewards, gzipped), pinned
        by the folder's manifest (:func:`experiments.digests.load_dataset`)."""
        from envs import demos

        path = os.path.join(out, "datasets", training.dataset_filename(generator))
        key = (os.path.abspath(path), json.dumps(generator.to_dict(), sort_keys=True))
        if key not in self.datasets:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            gen = None
            if not os.path.exists(path):
                gkey = json.dumps([generator.task, dict(generator.env_config)], sort_keys=True,
                                  default=str)
                if gkey not in self.generators:
                    self.generators[gkey] = demos.Generator(generator.task, generator.env_config)
                gen = self.generators[gkey]
            # A bar only on a terminal (progress=None), as the rows' below.
            self.datasets[key] = (digests.load_dataset(path, generator, lambda: (
                demos.load_or_generate(path, generator, generator=gen,
                                       progress=None if progress else False,
                                       compact=compact))), path)
        return self.datasets[key]

    def evaluator(self, env, policy, budget: int, record_qpos: bool = False, mesh=None):
        """The compiled evaluator; with ``mesh``, its model axis split over the mesh's devices
        (``atmom.bc.sharding.shard_evaluate``), one per mesh."""
        key = (id(env), policy, budget, record_qpos, mesh)
        if key not in self.evaluators:
            fn = ev.make_evaluate(env, policy.act, budget=budget, record_qpos=record_qpos,
                               max_envs=max_envs())
            if mesh is not None:
                fn = sharding.shard_evaluate(fn, mesh)
            self.evaluators[key] = fn
        return self.evaluators[key]


def max_envs() -> int | None:
    """Envs per vmapped evaluation step: a multi-core CPU can stall on a vmapped MJX step of
    >= 1024 qbchain envs (XLA's CPU runtime; docs/benchmarks.md), so at most 512 there; a GPU
    takes them all."""
    return CPU_MAX_ENVS if jax.default_backend() == "cpu" else None


class Context:
    """One experiment's run on one dataset replicate (``cfg.dataset_seeds[replicate]``): its
    config and the dataset, env, policy and rows it has so far. ``replicas`` are the contexts of
    all the config's replicates, this one among them (:func:`prepare` makes them)."""

    def __init__(self, cfg: ExperimentConfig, cache: Cache, progress: bool, force: bool,
                 replicate: int = 0):
        self.cfg, self.cache, self.progress, self.force = cfg, cache, progress, force
        self.replicate, self.dataset_seed = replicate, cfg.dataset_seeds[replicate]
        t = timer()
        self.dataset, self.dataset_path = self._dataset(cfg.replicate_dataset(replicate))
        self.dataset_s = t()
        self.mesh = training.seed_mesh(cfg)
        self.train_configs = {r.key: training.train_config(cfg, r) for r in cfg.rows}
        self.done: dict[tuple[int, str], dict[tuple[int, int], dict]] = {}
        self._mixes: dict[tuple[int, str], tuple] = {}
        self._digests: dict[tuple[int, str], str] = {}
        self._policy = None
        self.replicas = [self]

    def _dataset(self, generator):
        return self.cache.dataset(self.cfg.out, generator, self.progress,
                                  compact=self.cfg.compact_datasets)

    def env(self, n_models: int | None = None):
        """The evaluation env: the dataset's task variant under ``cfg.impl``; with MuJoCo Warp,
        its contact pool sized for one vmapped step of ``n_models`` x runs envs."""
        env_config = dict(self.cfg.dataset.env_config)
        if self.cfg.impl == "warp":
            n = (n_models or 1) * self.cfg.runs
            cap = max_envs()
            if cap is not None:
                n = max(1, cap // self.cfg.runs) * self.cfg.runs if n > cap else n
            env_config.update(impl="warp", naconmax=WARP_CONTACTS_PER_ENV * n)
        return self.cache.env(self.cfg.task, env_config)

    @property
    def budget(self) -> int:
        if self.cfg.budget is not None:
            return self.cfg.budget
        from envs.demos import episode_budget

        return episode_budget(self.cache.env(self.cfg.task, self.cfg.dataset.env_config))

    @property
    def success_rule(self) -> str:
        return ev.success_rule_of(self.cache.env(self.cfg.task, self.cfg.dataset.env_config))

    def policy(self, env):
        if self._policy is None:
            tc = next(iter(self.train_configs.values()))  # every row trains the same network
            self._policy = tc.policy(env.observation_size, env.action_size)
        return self._policy

    def mix_source(self, i: int):
        """The dataset of mix ``i`` (``cfg.mix_dataset(i, replicate)``, cached like the main
        one)."""
        return self._mix_source(i)[0]

    def _mix_source(self, i: int):
        generator = self.cfg.mix_dataset(i, self.replicate)
        if generator == self.cfg.replicate_dataset(self.replicate):
            return self.dataset, self.dataset_path
        return self._dataset(generator)

    def mix(self, i: int, data_filter: str = "all"):
        """``(training pairs, untiled pair count, alpha)`` of mix ``i`` as a row of
        ``data_filter`` (``experiments.rows.DATA``) sees it (``experiments.training.row_mix``),
        tiled to ``fixed_pairs``; its digest (:meth:`digest`) is checked against the manifest."""
        if (i, data_filter) not in self._mixes:
            m = self.cfg.mixes[i]
            seed = self.dataset_seed
            source, path = self._mix_source(i)
            try:
                data = training.row_mix(source, m, seed, data_filter)
            except ValueError as err:
                raise ValueError(f"{self.cfg.name}, mix {m.label}: {err}") from None
            self._digests[(i, data_filter)] = data.digest
            digests.pin_mix(path, digests.mix_key(m.label, data_filter), data.digest)
            n_pairs, alpha = data.num_pairs, data.alpha
            if self.cfg.fixed_pairs is not None:
                data = training.tile_pairs(data, self.cfg.fixed_pairs, seed)
            self._mixes[(i, data_filter)] = (data, n_pairs, alpha)
        return self._mixes[(i, data_filter)]

    def digest(self, i: int, data_filter: str = "all") -> str:
        """The digest of exactly the pairs (untiled) and validation pairs mix ``i`` trains on as
        a row of ``data_filter`` sees it (``atmom.bc.data.TrainingMix.digest``)."""
        self.mix(i, data_filter)
        return self._digests[(i, data_filter)]

    @property
    def val_pairs(self) -> int:
        """The most validation pairs of any replicate: stacked replicates pad theirs to it."""
        return max(sum(e.num_samples for e in r.dataset.split("valid_expert"))
                   for r in self.replicas)

    def identity(self, i: int, row: rowtable.Row, seeds: tuple[int, int]) -> dict:
        """Everything that determines a row chunk's numbers (its fingerprint's input):
        :func:`row_identity` with the digest of the data it trains on."""
        return row_identity(self.cfg, i, row, seeds, self.replicate,
                            digest=self.digest(i, row.data), budget=self.budget,
                            success_rule=self.success_rule)

    def row_file(self, i: int, row: rowtable.Row, seeds: tuple[int, int]) -> str:
        return row_file(self.cfg, i, row, seeds, self.replicate)

    def load_stored(self, i: int, row: rowtable.Row, seeds: tuple[int, int]) -> bool:
        """Put the unit's stored entry into ``done`` if its file was computed under the unit's
        current identity; whether it was. A file of this identity but trained on other data (its
        digest differs from today's) is refused with a one-line ``ValueError``; a row stored
        before digests (none recorded) is taken by the rest of its identity."""
        path, identity = self.row_file(i, row, seeds), self.identity(i, row, seeds)
        entry = results.load_row(path, identity,
                                 {k: v for k, v in identity.items() if k != "digest"})
        if entry is None:
            _refuse_other_data(path, identity)
        if entry is not None:
            self.done.setdefault((i, row.key), {})[seeds] = entry
        return entry is not None


def row_identity(cfg: ExperimentConfig, i: int, row: rowtable.Row, seeds: tuple[int, int],
                 replicate: int, *, digest: str, budget: int, success_rule: str) -> dict:
    """The identity of the row chunk of mix ``i``, ``row`` and ``seeds`` on replicate
    ``replicate``: the config, the ``digest`` of the data it trains on (``Context.digest``), the
    evaluation ``budget`` and the task's ``success_rule``."""
    row_id = {"key": row.key, "optimizer": row.optimizer, "kwargs": dict(row.kwargs),
              "method": row.method}
    if row.data != "all":  # only then: the rows stored before the field keep their identity
        row_id["data"] = row.data
    # A row's plug-in step only when set: the rows stored before the field keep their identity.
    kernel = training.row_kernel(cfg, row)
    # Replicates or fresh starts: the starts and the training keys (experiments.training.
    # replicate_keys) differ from a single dataset's rows.
    design = {"starts": cfg.starts, "train_keys": "seed x dataset seed"} \
        if cfg.hierarchical else {}
    return {
        **({} if kernel is None else {"grad_kernel": kernel}),
        "task": cfg.task,
        "dataset": cfg.mix_dataset(i, replicate).to_dict(),
        "mix": cfg.mixes[i].label,
        "digest": digest,
        "fixed_pairs": cfg.fixed_pairs,
        "row": row_id,
        "train": training.train_config(cfg, row).to_dict(),
        "bcnd_rounds": cfg.bcnd_rounds if row.method == "bcnd" else None,
        "seeds": list(seeds),
        "runs": cfg.runs,
        **design,
        "budget": budget,
        # What "success" means (envs.tasks): rows judged under another rule are recomputed.
        "success_rule": success_rule,
        "params": cfg.params,
        "record_dof": cfg.record_dof,
        "impl": cfg.impl,
        "deterministic": cfg.deterministic,
    }


def row_file(cfg: ExperimentConfig, i: int, row: rowtable.Row, seeds: tuple[int, int],
             replicate: int) -> str:
    return results.row_path(cfg.out, cfg.name, cfg.mixes[i].label, row.key, *seeds,
                            dataset_seed=cfg.dataset_seeds[replicate])


def is_stored(cfg: ExperimentConfig, i: int, row: rowtable.Row, seeds: tuple[int, int],
              replicate: int, *, budget: int, success_rule: str) -> bool:
    """Whether the row file of this chunk holds a row of its identity, with whatever data digest
    it records (what a dry run can tell without the data; a run checks the digest too)."""
    path = row_file(cfg, i, row, seeds, replicate)
    try:
        with open(path) as f:
            digest = json.load(f)["identity"]["digest"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    return results.load_row(path, row_identity(cfg, i, row, seeds, replicate, digest=digest,
                                               budget=budget, success_rule=success_rule)) \
        is not None


def _refuse_other_data(path: str, identity: dict) -> None:
    """Raise if the row file at ``path`` has ``identity`` but for its data digest."""
    try:
        with open(path) as f:
            stored = json.load(f)["identity"]
    except (OSError, ValueError, KeyError, TypeError):
        return
    digest = stored.get("digest") if isinstance(stored, dict) else None
    if digest in (None, identity["digest"]):
        return
    if results.fingerprint({**stored, "digest": identity["digest"]}) == results.fingerprint(
            identity):
        raise ValueError(f"{path} was trained on data of digest {digest}, today's data give "
                         f"{identity['digest']}: refusing it (--force recomputes it)")


def compute_row(ctx: Context, i: int, row: rowtable.Row, seeds: tuple[int, int]) -> dict:
    """Train and evaluate one chunk of one row: its raw per-seed, per-run JSON entry."""
    return compute_rows([ctx], i, row, seeds)[0]


def _train(ctxs: Sequence[Context], i: int, row: rowtable.Row, seed_list: list[int],
           n_run: int) -> list:
    """Each replicate's :class:`experiments.training.RowResult`: one dataset as today
    (``train_row``), replicates in one program together (``train_replicates``)."""
    ctx = ctxs[0]
    tc = ctx.train_configs[row.key]
    datas = [c.mix(i, row.data)[0] for c in ctxs]
    if not ctx.cfg.hierarchical:
        return [training.train_row(ctx.cfg, row, datas[0], seed_list, ctx.mesh, tc,
                                   pad_to=n_run)]
    return training.train_replicates(ctx.cfg, row, datas, seed_list,
                                     [c.dataset_seed for c in ctxs], tc, pad_to=n_run,
                                     val_pairs=ctx.val_pairs)


def eval_keys(ctxs: Sequence[Context], seeds: list[int]):
    """The evaluation keys of ``seeds``' models on each of ``ctxs``' replicates: the shared
    ``[R]`` (seeds ``1..runs``), or with fresh starts ``[D x M, R]``
    (``atmom.bc.evaluate.fresh_keys`` of each replicate's dataset seed)."""
    cfg = ctxs[0].cfg
    if cfg.starts == "shared":
        return ev.eval_keys(cfg.eval_seeds)
    return jnp.concatenate([ev.fresh_keys(seeds, cfg.runs, dataset=c.dataset_seed)
                            for c in ctxs])


def compute_rows(ctxs: Sequence[Context], i: int, row: rowtable.Row,
                 seeds: tuple[int, int]) -> list[dict]:
    """Train and evaluate one chunk of one row on each replicate of ``ctxs`` (contexts of one
    config), all replicates in one training program and one rollout: their JSON entries."""
    ctx, cfg, k = ctxs[0], ctxs[0].cfg, len(ctxs)
    seed_list = list(range(seeds[0], seeds[1] + 1))
    n = len(seed_list)
    n_run = training.padded_models(n, cfg.pad_models)
    t = timer()
    trained = _train(ctxs, i, row, seed_list, n_run)
    jax.block_until_ready([r.params for r in trained])
    train_s = t()
    params = [r.params if cfg.params == "final" else r.best_params for r in trained]
    env = ctx.env(k * n_run)
    policy = ctx.policy(env)
    t = timer()
    # Rolled out at the padded count too (copies of the last model), so the compiled rollout of
    # that count serves every chunk padded to it; the replicates' models one after another.
    stacked = jax.tree.map(lambda *x: jnp.concatenate(x),
                           *(sharding.pad_rows(p, n_run) for p in params))
    rollouts = jax.device_get(ctx.cache.evaluator(env, policy, ctx.budget, mesh=ctx.mesh)(
        stacked, eval_keys(ctxs, training.padding_seeds(seed_list, n_run))))
    eval_s = t()
    entries, environment = [], results.environment_info()
    for d, (c, result) in enumerate(zip(ctxs, trained, strict=True)):
        mine = jax.tree.map(lambda x, d=d: x[d * n_run: d * n_run + n], rollouts)
        val = c.mix(i, row.data)[0]
        mse = training.action_mse(policy, params[d], val.val_obs, val.val_actions)
        entry = row_entry(c, i, row, seed_list, result, mine, mse=mse, environment=environment)
        # A program's time, shared out: the conditions' sums stay the study's.
        entry["timings"] = {"train_s": train_s / k, "eval_s": eval_s / k}
        if k > 1:
            entry["replicates_together"] = k
        if n_run > n:  # the timings include the padding models (training.padded_models)
            entry["padded_to"] = n_run
        if cfg.video is not None and seeds[0] <= cfg.video + 1 <= seeds[1]:
            entry["video"] = render_video(c, env, policy, params[d], cfg.video + 1 - seeds[0],
                                          entry["key"])
        entries.append(entry)
    return entries


def row_entry(ctx: Context, i: int, row: rowtable.Row, seed_list: list[int], result,
              rollouts, *, mse: list[float | None], environment: dict) -> dict:
    """The JSON entry of one replicate's chunk from its training result, rollouts, action MSE
    per model and ``environment`` (``results.environment_info``)."""
    cfg = ctx.cfg
    mix = cfg.mixes[i]
    _, n_pairs, alpha = ctx.mix(i, row.data)
    flags = success_flags(rollouts)
    entry = {
        "key": condition_key(mix.label, row.key),
        "mix": mix.label,
        "n_expert": mix.n_expert,
        "n_amateur": mix.n_amateur,
        "alpha": alpha,
        "n_pairs": n_pairs,
        "dataset_seed": ctx.dataset_seed,
        "digest": ctx.digest(i, row.data),
        "optimizer": row.key,
        "optimizer_label": row.label,
        "method": row.method,
        "extra_row": row.key not in cfg.optimizers,
        "train_config": result.train_config,
        "seeds": seed_list,
        "success_per_run": flags["success"].astype(int).tolist(),
        "success_last_step_per_run": flags["success_last_step"].astype(int).tolist(),
        "ever_success_per_run": np.asarray(rollouts.ever_success, int).tolist(),
        # Runs whose physics went NaN/inf: counted as failures in "success".
        "nonfinite_per_run": np.asarray(rollouts.nonfinite, int).tolist(),
        "val_nll": result.val_nll,
        "action_mse": {"per_seed": mse},
        # Where the chunk ran: not part of its identity (a rerun elsewhere reuses it), but two
        # runs of one identity differ in their numbers when this differs (docs/results/rerun/).
        "environment": environment,
        **result.extra,
    }
    if cfg.starts == "fresh":
        entry["starts"] = "fresh"
    if mix.amateur_share is not None:
        entry["amateur_share"] = mix.amateur_share
    if mix.skill is not None:
        entry["skill"] = mix.skill
    if mix.glitch is not None:
        entry["glitch"] = mix.glitch
    if row.data != "all":
        entry["data"] = row.data
        entry["n_pairs_dropped"] = ctx.mix(i)[1] - n_pairs
    if cfg.record_dof and result.dof is not None:
        entry["dof"] = training.dof_section(result.dof)
    return entry


def success_flags(rollouts) -> dict[str, np.ndarray]:
    """Per (model, run) flags of the two success metrics; a run with non-finite physics fails.

    ``success`` is the task's primary rule (``envs.tasks``: both tasks judge success as the paper
    does, reached at some step within the budget; :func:`atmom.bc.evaluate.score`);
    ``success_last_step`` is the success flag at the end of the budget, the secondary metric.
    """
    primary = np.asarray(rollouts.success, bool)
    if rollouts.success_last_step is None:  # an env without a rule: judged at the last step
        return {"success": primary, "success_last_step": primary}
    last = np.asarray(rollouts.success_last_step, bool)
    if rollouts.nonfinite is not None:
        last = last & ~np.asarray(rollouts.nonfinite, bool)
    return {"success": primary, "success_last_step": last}


def log_skipped(ctx: Context, name: str, skipped: int, total: int) -> None:
    """The one line telling how many of ``total`` rows were loaded from their stored files."""
    if skipped:
        log(ctx.progress, f"[{name}] {skipped} of {total} rows already complete under "
                          f"{os.path.join(ctx.cfg.out, ctx.cfg.name, 'rows')} with the same "
                          "config: skipped (--force recomputes them)")


def run_units(ctx: Context, units: Sequence[tuple[int, rowtable.Row, tuple[int, int]]],
              desc: str | None = None) -> None:
    """Load or compute each ``(mix index, row, (first seed, last seed))`` unit on every
    replicate (``ctx.replicas``) into its ``done``: a stored row with the same fingerprint is
    loaded (unless ``ctx.force``), the replicates of a unit missing theirs are computed together
    (:func:`compute_rows`) and each stored at once. One line tells how many were already
    complete; a tqdm bar with an ETA follows the rest."""
    todo = []
    for i, row, seeds in units:
        missing = [r for r in ctx.replicas if ctx.force or not r.load_stored(i, row, seeds)]
        if missing:
            todo.append((i, row, seeds, missing))
    name = desc or ctx.cfg.name
    total = len(units) * len(ctx.replicas)
    log_skipped(ctx, name, total - sum(len(t[3]) for t in todo), total)
    if not todo:
        return
    bar = tqdm(total=sum(len(t[3]) for t in todo), desc=name, unit="row",
               disable=None if ctx.progress else True, file=sys.stderr)
    try:
        for (i, row, seeds, missing), entries in _computed(ctx, todo, bar):
            key = condition_key(ctx.cfg.mixes[i].label, row.key)
            identities = [r.identity(i, row, seeds) for r in missing]
            for r, identity, entry in zip(missing, identities, entries, strict=True):
                results.write_row(r.row_file(i, row, seeds), identity, entry)
                r.done.setdefault((i, row.key), {})[seeds] = entry
            bar.update(len(missing))
            if ctx.progress:
                s = merge_chunks(entries)
                bad = s["nonfinite_runs"]
                where = "" if len(ctx.replicas) == 1 else f" x {len(missing)} datasets"
                log(True, f"[{name}] {key:28s} seeds {seeds[0]}-{seeds[1]}{where} "
                          f"{fmt_rate(s['success'])}  train {s['timings']['train_s']:.1f}s "
                          f"eval {s['timings']['eval_s']:.1f}s"
                          + (f"  ({bad} runs with non-finite physics, counted as failures)"
                             if bad else ""))
    finally:
        bar.close()


def _computed(ctx: Context, todo: list, bar) -> Iterator[tuple[tuple, list[dict]]]:
    """``(unit, entries)`` of each unit of ``todo`` as it is done: a replicated experiment's all
    together in a few compiled programs (:func:`experiments.pool.compute`), else one unit after
    another (:func:`compute_row`, :func:`compute_rows`)."""
    if ctx.cfg.hierarchical:
        from experiments import pool  # which builds on this module: imported here, not above

        bar.set_postfix_str(f"{len(todo)} arms pooled")
        for u, entries in pool.compute(ctx, todo):
            yield todo[u], entries
        return
    for unit in todo:
        i, row, seeds, missing = unit
        bar.set_postfix_str(f"{condition_key(ctx.cfg.mixes[i].label, row.key)} "
                            f"seeds {seeds[0]}-{seeds[1]}")
        yield unit, ([compute_row(missing[0], i, row, seeds)] if len(missing) == 1
                     else compute_rows(missing, i, row, seeds))


def _concat(chunks: list[dict], path: Sequence[str]) -> list:
    out = []
    for c in chunks:
        x = c
        for p in path:
            x = x[p]
        out.extend(x)
    return out


def merge_chunks(chunks: list[dict]) -> dict:
    """One condition's entry from its chunks (in seed order): per-run arrays concatenated over
    models, summaries (rates, both intervals) computed over all of them."""
    first = chunks[0]
    out = {k: v for k, v in first.items() if not k.endswith("_per_run") and k != "environment"}
    if any("environment" in c for c in chunks):  # rows written before it was recorded: none
        out["environments"] = [c.get("environment") for c in chunks]
    out["seeds"] = _concat(chunks, ["seeds"])
    for metric in ("success", "success_last_step"):
        runs = np.asarray(_concat(chunks, [f"{metric}_per_run"]), bool)
        out[metric] = ev.summarize(runs).to_dict()
    out["success_per_run"] = _concat(chunks, ["success_per_run"])
    out["ever_success_rate"] = float(np.mean(_concat(chunks, ["ever_success_per_run"])))
    out["nonfinite_runs"] = int(np.sum(_concat(chunks, ["nonfinite_per_run"])))
    out["val_nll"] = dict(first["val_nll"], **{k: _concat(chunks, ["val_nll", k])
                                              for k in ("per_seed", "best", "best_step")})
    mse = _concat(chunks, ["action_mse", "per_seed"])
    finite = [v for v in mse if v is not None]
    out["action_mse"] = {"per_seed": mse, "mean": float(np.mean(finite)) if finite else None}
    out["timings"] = {k: float(sum(c["timings"][k] for c in chunks)) for k in first["timings"]}
    out["chunks"] = [[c["seeds"][0], c["seeds"][-1]] for c in chunks]
    if "dof" in first:
        leaves = {n: np.asarray(_concat(chunks, ["dof", "leaves", n, "per_seed"]))
                  for n in first["dof"]["leaves"]}
        out["dof"] = {
            "step": first["dof"]["step"],
            "leaves": {n: {"median_over_seeds": np.median(x, axis=0).tolist(),
                           "per_seed": x.tolist()} for n, x in leaves.items()},
            "median_k_last_per_seed": _concat(chunks, ["dof", "median_k_last_per_seed"]),
        }
    if "bcnd" in first:
        out["bcnd"] = dict(first["bcnd"])
        for k, v in first["bcnd"].items():
            if isinstance(v, list):
                out["bcnd"][k] = _concat(chunks, ["bcnd", k])
    return out


def conditions(ctx: Context) -> dict[str, dict]:
    """Every condition of ``ctx.done`` pooled over its chunks (and with replicates or fresh
    starts over every replicate's, with a ``replicates`` section: ``_replicated``), in mix x row
    order."""
    out = {}
    for i, mix in enumerate(ctx.cfg.mixes):
        for row in ctx.cfg.rows:
            per = [(r, r.done.get((i, row.key))) for r in ctx.replicas]
            per = [(r, [c[s] for s in sorted(c)]) for r, c in per if c]
            if not per:
                continue
            entry = merge_chunks([c for _, chunks in per for c in chunks])
            if ctx.cfg.hierarchical:
                entry = _replicated(entry, per)
            out[condition_key(mix.label, row.key)] = entry
    return out


def _replicated(entry: dict, per: Sequence[tuple[Context, list[dict]]]) -> dict:
    """A condition pooled over replicates: per replicate its dataset seed, digest, pairs, alpha,
    models and success rate (models in that order in the per-model and per-run lists), the
    mean alpha, and the secondary metric's runs too (the claims' hierarchical comparisons)."""
    reps = []
    for r, chunks in per:
        runs = np.asarray(_concat(chunks, ["success_per_run"]), float)
        reps.append({"dataset_seed": r.dataset_seed, "digest": chunks[0].get("digest"),
                     "n_pairs": chunks[0]["n_pairs"], "alpha": chunks[0]["alpha"],
                     "models": len(runs), "success": float(runs.mean())})
    out = {k: v for k, v in entry.items() if k not in ("digest", "dataset_seed", "n_pairs")}
    out["alpha"] = float(np.mean([r["alpha"] for r in reps]))
    out["replicates"] = reps
    out["success_last_step_per_run"] = _concat([c for _, cs in per for c in cs],
                                               ["success_last_step_per_run"])
    return out


def check_claim_data(ctx: Context, claims: Sequence[claimlib.Claim]) -> None:
    """Refuse (one-line ``ValueError``) a claim whose arms were not trained on one dataset per
    replicate: every chunk of an arm on replicate ``d`` must carry the digest of its mix on
    ``d`` today (so arms of one mix share one, and arms of two mixes each have their mix's).
    Chunks stored before digests carry none and are not checked here
    (``python -m experiments.digests`` checks them by pair count)."""
    for claim in claims:
        claim = claim.resolved(len(ctx.cfg.mixes))
        for r in ctx.replicas:
            for i, key in claim.arms():
                row = rowtable.get(key)
                want = r.digest(i, row.data)
                for seeds, c in sorted(r.done.get((i, key), {}).items()):
                    have = c.get("digest")
                    if have is not None and have != want:
                        raise ValueError(
                            f"{ctx.cfg.name}: claim {claim.text!r}: arm "
                            f"{condition_key(ctx.cfg.mixes[i].label, key)} seeds "
                            f"{seeds[0]}-{seeds[1]} on dataset seed {r.dataset_seed} was trained "
                            f"on digest {have}, the mix's data today are {want}")


def judge(cfg: ExperimentConfig, claims: Sequence[claimlib.Claim],
          conds: dict[str, dict]) -> list[dict]:
    """The claims compared on ``conds``, with Holm within this experiment (a study's summary
    adjusts across all its experiments instead: ``experiments.claims.verdicts``)."""
    return claimlib.verdicts([claimlib.compare(c, cfg.mixes, conds) for c in claims],
                             scope=f"experiment {cfg.name}")


def figure(cfg: ExperimentConfig, title: str, conds: dict[str, dict]) -> bytes:
    from experiments import figures

    counts = sorted({len(c["seeds"]) for c in conds.values()})
    models = "/".join(str(n) for n in counts)
    if cfg.record_dof:
        dof = next(((k, c["dof"]) for k, c in conds.items() if "dof" in c), None)
        if dof is None:
            raise ValueError(f"{cfg.name}: record_dof but no row of this run has a dof")
        series = {f"{n} ({dof[0].split('/')[0]})": v["median_over_seeds"]
                  for n, v in dof[1]["leaves"].items()}
        return figures.line_figure(f"{title}\nmedian over {models} seeds of each leaf's k "
                                   f"({dof[0]})", dof[1]["step"], series, "dof factor k",
                                   logy=True)
    if any(m.amateur_share is not None and m.skill is not None for m in cfg.mixes):
        from experiments import dose

        skills = sorted({m.skill for m in cfg.mixes if m.skill is not None})
        caption = (f"{title}\nskill levels run: {', '.join(f'{k:g}' for k in skills)}; "
                   f"{models} models x {cfg.runs} runs, {cfg.steps} steps; success: 95% BCa "
                   "bootstrap CI over models; NLL: mean +- 1.96 SE over models")
        return figures.dose_figure(caption, dose.panels(cfg.mixes, [r.key for r in cfg.rows],
                                                        conds),
                                   {r.key: r.label for r in cfg.rows})
    caption = (f"{title}\n{models} models x {cfg.runs} runs, {cfg.steps} steps; "
               "bars: 95% BCa bootstrap CI over models")
    return figures.bar_figure(caption, [m.label for m in cfg.mixes], [r.key for r in cfg.rows],
                              {k: c["success"] for k, c in conds.items()})


def mix_datasets(cfg: ExperimentConfig) -> dict:
    """``{"mix_datasets": {mix label: file}}`` for the mixes drawn from another dataset than
    ``cfg.dataset`` (a dose mix's skill), else nothing."""
    files = {m.label: os.path.join("datasets", training.dataset_filename(cfg.mix_dataset(i)))
             for i, m in enumerate(cfg.mixes) if cfg.mix_dataset(i) != cfg.dataset}
    return {"mix_datasets": files} if files else {}


def assemble(ctx: Context, claims: Sequence[claimlib.Claim], title: str, total_s: float,
             extra: dict | None = None) -> dict:
    """The experiment's payload from its rows (and ``extra`` top-level sections); writes
    ``<out>/<name>.json`` and its figure."""
    cfg = ctx.cfg
    check_claim_data(ctx, claims)
    conds = conditions(ctx)
    judged = judge(cfg, claims, conds)
    for j in judged:
        lo, hi = j["ci_95"]
        log(ctx.progress, f"[{cfg.name}] claim: {j['text']} -> {j['verdict']} "
                          f"(diff {j['difference']:+.3g}, 95% CI {lo:+.3g}..{hi:+.3g}, "
                          f"n={j['n_models']})")
    title = title or cfg.name
    png = figure(cfg, title, conds)
    payload = {
        "schema_version": results.SCHEMA_VERSION,
        "name": cfg.name,
        "title": title,
        "config": cfg.to_dict(),
        "environment": results.environment_info(),
        "dataset": {
            "path": os.path.relpath(ctx.dataset_path, cfg.out),
            "episodes": len(ctx.dataset.episodes),
            "generator": cfg.dataset.to_dict(),
            **mix_datasets(cfg),
            **({"replicates": [{"dataset_seed": r.dataset_seed,
                                "path": os.path.relpath(r.dataset_path, cfg.out),
                                "episodes": len(r.dataset.episodes)} for r in ctx.replicas]}
               if cfg.hierarchical else {}),
        },
        "evaluation": {
            "budget": ctx.budget,
            "eval_seeds": cfg.eval_seeds,
            "training_seeds": sorted({s for c in conds.values() for s in c["seeds"]}),
            "success": "the primary success metric: metrics['success'] at the end of the budget "
                       "until the task defines its own (experiments.runner.success_flags)",
            "success_last_step": "metrics['success'] at the end of the budget",
            "policy": "deterministic (mean action)",
            "params": cfg.params,
            "impl": cfg.impl,
            "ci_in_figure": CI_IN_FIGURE,
            "ci_claims": CI_CLAIMS_HIERARCHICAL if cfg.hierarchical else CI_CLAIMS,
            **({"starts": "fresh per model (atmom.bc.evaluate.fresh_keys: dataset seed, "
                          "training seed, run)"} if cfg.starts == "fresh" else {}),
        },
        "conditions": list(conds.values()),
        "claims": judged,
        "figure": os.path.join("figures", f"{cfg.name}.png"),
        "rows": os.path.join(cfg.name, "rows"),
        "timings": {"dataset_s": sum(r.dataset_s for r in ctx.replicas), "total_s": total_s,
                    "rows_compute_s": float(sum(c["timings"]["train_s"] + c["timings"]["eval_s"]
                                                for c in conds.values()))},
        **(extra or {}),
    }
    results.write_result(cfg.out, cfg.name, payload, png)
    log(ctx.progress, f"[{cfg.name}] wrote {os.path.join(cfg.out, cfg.name + '.json')} "
                      f"({total_s:.0f}s)")
    return payload


def prepare(cfg: ExperimentConfig, cache: Cache | None = None, *, progress: bool = True,
            force: bool = False) -> Context:
    results.code_revision()  # now, before the checkout can move on (cached for the payload)
    results.check_out_dir(cfg.out)
    cache = Cache() if cache is None else cache
    replicas = [Context(cfg, cache, progress, force, d) for d in range(len(cfg.dataset_seeds))]
    for r in replicas:
        r.replicas = replicas
        log(progress, f"[{cfg.name}] dataset {r.dataset_path} ({len(r.dataset.episodes)} "
                      f"episodes, {r.dataset_s:.1f}s)")
    return replicas[0]


def run(cfg: ExperimentConfig, claims: Sequence[claimlib.Claim] = (), *, title: str = "",
        progress: bool = True, cache: Cache | None = None, force: bool = False) -> dict:
    """Train and evaluate every row on every mix (seeds ``1..cfg.models(row)``) on every
    dataset replicate, reusing rows already stored under ``cfg.out`` with the same settings,
    judge the claims, write JSON and figure.

    Returns the payload written to ``<out>/<name>.json``.
    """
    total = timer()
    ctx = prepare(cfg, cache, progress=progress, force=force)
    run_units(ctx, [(i, row, (1, cfg.models(row.key, i))) for i in range(len(cfg.mixes))
                    for row in cfg.rows])
    return assemble(ctx, claims, title, total())


def render_video(ctx: Context, env, policy, params, index: int, key: str) -> str:
    """Roll out the model at ``index`` of ``params`` in evaluation run 1 with joint positions
    kept, and render it."""
    from envs import render  # MuJoCo's renderer: only for a video

    cfg = ctx.cfg
    one = jax.tree.map(lambda x: x[index: index + 1], params)
    fn = ctx.cache.evaluator(env, policy, ctx.budget, record_qpos=True)
    rollouts = jax.device_get(fn(one, ev.eval_keys(cfg.eval_seeds[:1])))
    traj = np.asarray(rollouts.qpos[0, 0])
    name = f"{cfg.name}_{key.replace('/', '_')}_model{cfg.video}.gif"
    path = os.path.join(cfg.out, "videos", name)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    render.write_video(render.render(env, traj), path, fps=1.0 / float(env.dt))
    return os.path.relpath(path, cfg.out)
