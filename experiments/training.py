"""Training one row of an experiment: its TrainConfig, the tiled pairs, BC or BCND over seeds.

``train_row(cfg, row, data, seeds, mesh) -> RowResult`` is what the runner calls for one chunk of
seeds; the row's ``TrainConfig`` is built once (:func:`train_config`) and recorded as trained.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from typing import Any, NamedTuple

import numpy as np

from experiments import config as cfglib
from experiments import rows as rowtable
from experiments.config import ExperimentConfig

# JAX and atmom are imported where they are used: configs, plans and dry runs import this module
# without them (importing jax takes about 1.4 s on a 2-core CPU).


def train_config(cfg: ExperimentConfig, row: rowtable.Row):
    """The ``atmom.bc.train.TrainConfig`` of ``row`` under this experiment: its optimizer and
    kwargs, and the experiment's learning rate, steps, batch, noise and validation, the same for
    every row."""
    # Ten validation points over training; the dof is recorded dof_records times.
    eval_every = cfg.steps // 10 if cfg.steps % 10 == 0 else cfg.steps
    log_every = eval_every
    if cfg.record_dof:
        per_block = max(1, cfg.dof_records // (cfg.steps // eval_every))
        while eval_every % per_block:
            per_block -= 1
        log_every = eval_every // per_block
    return rowtable.train_config(
        row,
        learning_rate=float(cfg.learning_rate),
        num_steps=cfg.steps,
        batch_size=cfg.batch_size,
        obs_noise=float(cfg.obs_noise),
        eval_every=eval_every,
        log_dof_every=log_every,
        chunk_size=cfg.steps,
    )


def row_kernel(cfg: ExperimentConfig, row: rowtable.Row) -> str | None:
    """The ``atmom_cpu`` step the row trains with under ``cfg.grad_kernel``: ``"cpu_step"``
    for the optimizers whose update the kernel applies itself (Adam, t-Adam, At-Adam), else
    ``"cpu"`` (AdaTerm, the family's other members: the kernel's gradients, optax's update);
    None for the built-in step."""
    if cfg.grad_kernel == "cpu_step":
        import atmom_cpu  # the opt-in plug-in, imported only by the runs that ask for it

        if atmom_cpu.update_unsupported(row.optimizer, row.kwargs) is not None:
            return "cpu"
    return cfg.grad_kernel


_kernel_steps: dict = {}  # (mode, TrainConfig, dims) -> step: each checks itself once


def row_step(cfg: ExperimentConfig, row: rowtable.Row, tc, dims: tuple[int, int]):
    """The plug-in step of ``row`` (``atmom_cpu.make_step``, see :func:`row_kernel`) for its
    TrainConfig ``tc`` on data of ``dims``, or None for the built-in step."""
    mode = row_kernel(cfg, row)
    if mode is None:
        return None
    key = (mode, tc, dims)
    if key not in _kernel_steps:
        import atmom_cpu

        update = (tc.optimizer, tc.optimizer_kwargs, tc.learning_rate) \
            if mode == "cpu_step" else None
        _kernel_steps[key] = atmom_cpu.make_step(tc.policy(*dims), tc.make_optimizer(),
                                                 update=update)
    return _kernel_steps[key]


def row_mix(dataset, mix, seed: int, data_filter: str = "all"):
    """The training mix (``atmom.bc.data.TrainingMix``, untiled) of ``mix`` on ``dataset`` as a
    row of ``data_filter`` (``experiments.rows.DATA``) sees it, mixed with ``seed``: a dose mix
    cut to its amateur share first (``experiments.dose``), then a glitch mix's glitches drawn
    with ``seed`` in the dataset's action box (``atmom.bc.data.glitch``: a lower rate's pairs
    among a higher one's), the oracle's ``"unflagged"`` then without the deviation-flagged
    pairs."""
    from atmom.bc import data as atdata
    from experiments import dose

    data = atdata.mix(dataset, mix.n_expert, mix.n_amateur, seed=seed)
    if mix.amateur_share is not None:
        data = dose.meet_share(data, mix.amateur_share, seed)
    if mix.glitch is not None:
        meta = dataset.metadata
        if "action_low" not in meta or "action_high" not in meta:
            raise ValueError(f"mix {mix.label} needs the dataset's action bounds (metadata "
                             "action_low / action_high), which it does not carry")
        data = atdata.glitch(data, mix.glitch, meta["action_low"], meta["action_high"],
                             seed=seed)
    if data_filter == "unflagged":
        data = dose.drop_flagged(data)
    return data


def tile_pairs(data, n_rows: int, seed: int):
    """The mix with its training pairs repeated to exactly ``n_rows`` rows.

    Each of the ``n`` pairs appears ``q = n_rows // n`` times, and ``n_rows - q n`` of them, drawn
    without replacement by ``seed``, once more; the rows are then shuffled. Uniform minibatch
    sampling from the tiled array thus weights a pair by ``q/n_rows`` or ``(q+1)/n_rows``, at most
    ``1/q`` off uniform (q >= 27 for the paper's largest mixes at 2**17 rows), the same for every
    optimizer. What it buys: all mixes of a task have the same array shapes, so training compiles
    once per optimizer and the compilation cache serves every later mix.
    """
    n = data.num_pairs
    if n_rows < n:
        raise ValueError(f"fixed_pairs={n_rows} is below the mix's {n} training pairs")
    rng = np.random.default_rng(seed)
    q, r = divmod(n_rows, n)
    idx = np.concatenate([np.tile(np.arange(n), q), rng.choice(n, r, replace=False)])
    idx = idx[rng.permutation(n_rows)]
    return dataclasses.replace(
        data,
        obs=data.obs[idx],
        actions=data.actions[idx],
        is_amateur=data.is_amateur[idx],
        deviation=data.deviation[idx],
        episode_index=data.episode_index[idx],
    )


def dataset_filename(generator) -> str:
    """``<task>_seed<N>.hdf5`` for the task's paper sizes and defaults, else with a config hash."""
    from envs.demos import GeneratorConfig
    from envs.tasks import get as get_task

    short = get_task(generator.task).short_name
    default = GeneratorConfig(generator.task, seed=generator.seed)
    if generator == default:
        return f"{short}_seed{generator.seed}.hdf5"
    digest = hashlib.sha256(
        json.dumps(generator.to_dict(), sort_keys=True).encode()).hexdigest()[:10]
    return f"{short}_seed{generator.seed}_{digest}.hdf5"


class RowResult(NamedTuple):
    """One trained row (one chunk of seeds) of one mix, whatever the method."""

    params: Any  # stacked over seeds, the evaluator's layout
    best_params: Any
    val_nll: dict  # the JSON "val_nll" section
    train_config: dict
    dof: Any  # (dof_step, dof pytree) or None
    extra: dict  # method-specific JSON fields


# Training pairs after tiling, as the experiments train (experiments.config.ExperimentConfig).
MAIN_MIX_PAIRS = 2**17


def main_mix_sizes(task: str) -> tuple[int, int, float]:
    """``(n_expert, n_amateur, eta)`` of ``task``'s main mix, the one mix per task of the study
    tools beside the experiments (experiments.mechanism, experiments.training_length): the
    paper's main mixed-data condition, every training-expert and amateur episode of the task's
    paper sizes at its eta (``envs.tasks``; qbchain Fig. sr1, 36 + 34 at 0.03; D'Claw Fig.
    dclaw_sr1, 10 + 14 at 0)."""
    from envs.tasks import get as get_task

    spec = get_task(task)
    return spec.n_train_expert, spec.n_amateur, spec.obs_noise


def main_mix(task: str, data_dir: str, progress: bool):
    """``(dataset path, mix, tiled training data, eta)`` of ``task``'s :func:`main_mix_sizes`:
    the calibrated demo dataset (generated into ``data_dir`` once, then read), mixed with seed 0
    and tiled to :data:`MAIN_MIX_PAIRS` pairs."""
    from atmom.bc import data as atdata
    from envs import demos
    from experiments.config import calibrated_env

    n_expert, n_amateur, eta = main_mix_sizes(task)
    generator = demos.GeneratorConfig(task, seed=0, env_config=calibrated_env(task))
    path = os.path.join(data_dir, dataset_filename(generator))
    os.makedirs(data_dir, exist_ok=True)
    dataset = demos.load_or_generate(path, generator, progress=progress)
    mix = atdata.mix(dataset, n_expert, n_amateur, seed=0)
    return path, mix, tile_pairs(mix, MAIN_MIX_PAIRS, 0), eta


def seed_mesh(cfg: ExperimentConfig):
    """The mesh over the first ``cfg.devices`` devices, or None for one device."""
    if cfg.devices == 1:
        return None
    import jax

    from atmom.bc import sharding

    return sharding.seed_mesh(jax.devices()[: cfg.devices])


def finite_or_none(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


def _val_section(steps, per_seed, best, best_step) -> dict:
    return {
        "step": np.asarray(steps).tolist(),
        "per_seed": [[finite_or_none(v) for v in row] for row in np.asarray(per_seed)],
        "best": [finite_or_none(v) for v in np.asarray(best)],
        "best_step": np.asarray(best_step).tolist(),
    }


# The smallest padded chunk: the decisive preset's pilot size, so a pilot is never padded.
PAD_MIN_MODELS = 32


def padded_models(n: int, mode: str) -> int:
    """How many models a chunk of ``n`` trains and evaluates under ``pad_models`` mode ``mode``
    (``ExperimentConfig.pad_models``): ``n`` itself, or with ``"pow2"`` (``"auto"`` off a CPU)
    the next power of two of at least :data:`PAD_MIN_MODELS`.

    Every new model count traces and compiles the training loop and the rollout again (on one
    H100 about 15 s and 20-35 s a count); a decisive study's arms come in many sizes, and padding
    leaves at most four (32, 64, 128, 256 models) for its cap of 256."""
    if mode not in cfglib.PAD_MODELS:
        raise ValueError(f"pad_models must be one of {', '.join(cfglib.PAD_MODELS)}, "
                         f"got {mode!r}")
    if mode == "off" or n < 1:
        return n
    if mode == "auto":
        import jax

        if jax.default_backend() == "cpu":
            return n
    return max(PAD_MIN_MODELS, 1 << (n - 1).bit_length())


def padding_seeds(seeds: list[int], size: int) -> list[int]:
    """``seeds`` and, up to ``size`` seeds in all, the ones after its largest (fresh models whose
    results are dropped: training refuses repeated seeds)."""
    top = max(seeds)
    return [*seeds, *range(top + 1, top + 1 + size - len(seeds))]


def train_row(cfg: ExperimentConfig, row: rowtable.Row, data, seeds: list[int], mesh,
              tc=None, *, pad_to: int | None = None) -> RowResult:
    """All ``seeds`` of ``row``: plain BC (``atmom.bc.fit.fit``) or BCND (``atmom.bc.bcnd``),
    with the row's ``TrainConfig`` ``tc`` (built by :func:`train_config` when not given).

    ``pad_to`` (> ``len(seeds)``) trains that many models in the one vmap, with the seeds after
    the row's own (:func:`padding_seeds`), and drops the extra models from the result."""
    tc = train_config(cfg, row) if tc is None else tc
    n = len(seeds)
    run_seeds = seeds if pad_to is None or pad_to <= n else padding_seeds(seeds, pad_to)
    step = row_step(cfg, row, tc, (np.shape(data.obs)[1], np.shape(data.actions)[1]))
    if row.method == "bcnd":
        return _train_bcnd(cfg, tc, data, run_seeds, mesh, n, step)
    from atmom.bc import fit as atfit
    from atmom.bc import sharding

    # fit keeps its compiled programs, which take the data as arguments: the rows of one config
    # on other datasets of the same shapes run them again without compiling.
    result = sharding.unpad_rows(
        atfit.fit(tc, data, run_seeds, progress=False, mesh=mesh, step=step), n)
    kernel = {} if step is None else {"grad_kernel": row_kernel(cfg, row)}
    return bc_row(result, {**tc.to_dict(), **kernel})


def bc_row(result, train_config: dict) -> RowResult:
    """A plain-BC ``TrainResult`` (leading seed axis) as a :class:`RowResult`."""
    val = _val_section(result.metrics.step[0], result.metrics.val_nll, result.best_val_nll,
                       result.best_step)
    dof = None if result.dof is None else (result.dof_step[0], result.dof)
    return RowResult(result.params, result.best_params, val, train_config, dof, {})


def pad_validation(arrays, n: int):
    """``arrays`` (``atmom.bc.arrays.TrainArrays``) with ``n`` validation pairs: its own, then
    copies of them weighted 0 in the validation NLL (``val_weights``), so that datasets whose
    validation splits differ in length stack into one array of each shape."""
    v = arrays.val_obs.shape[0]
    if n < v:
        raise ValueError(f"cannot pad {v} validation pairs to {n}")
    idx = np.arange(n) % v  # real pairs, so every padded NLL term is finite
    # On the host: a device gather would compile once per validation count.
    return arrays._replace(val_obs=np.asarray(arrays.val_obs)[idx],
                           val_actions=np.asarray(arrays.val_actions)[idx],
                           val_weights=(np.arange(n) < v).astype(np.float32))


def stack_datasets(arrays: list, val_pairs: int = 0):
    """``TrainArrays`` of datasets of one shape stacked on a new leading axis, on the host, their
    validation pairs padded to one count of at least ``val_pairs`` (:func:`pad_validation`)."""
    import jax

    v = max(val_pairs, *(a.val_obs.shape[0] for a in arrays))
    return jax.tree.map(lambda *x: np.stack([np.asarray(y) for y in x]),
                        *(pad_validation(a, v) for a in arrays))


def replicate_keys(seeds: list[int], dataset_seeds: list[int]):
    """Training keys ``[D, M]``: seed ``i``'s key (``atmom.bc.train.seed_keys``) with dataset
    replicate ``d``'s generator seed folded in, so that one seed's models on two replicates
    start and draw their mini-batches apart, while the arms' models of one (replicate, seed)
    share them (a pair)."""
    import jax
    import jax.numpy as jnp

    from atmom.bc.train import seed_keys

    keys = seed_keys(seeds)
    fold = jax.vmap(lambda d: jax.vmap(lambda k: jax.random.fold_in(k, d))(keys))
    return fold(jnp.asarray(dataset_seeds, jnp.uint32))


_stacked_programs: dict = {}  # (TrainConfig, dims) -> jit(vmap over datasets of vmap over seeds)


def stacked_program(tc, dims: tuple[int, int]):
    """``train(keys [D, M], arrays stacked over D) -> TrainResult [D, M]``, jitted: one program
    per config and shape serves every replicate and every mix of that shape."""
    key = (tc, dims)
    if key not in _stacked_programs:
        import jax

        from atmom.bc.train import make_train_fn

        per_dataset = jax.vmap(make_train_fn(tc, dims), in_axes=(0, None))
        _stacked_programs[key] = jax.jit(jax.vmap(per_dataset, in_axes=(0, 0)))
    return _stacked_programs[key]


def train_replicates(cfg: ExperimentConfig, row: rowtable.Row, datas: list, seeds: list[int],
                     dataset_seeds: list[int], tc=None, *, pad_to: int | None = None,
                     val_pairs: int = 0) -> list[RowResult]:
    """``row``'s models of ``seeds`` on each dataset of ``datas`` (replicate ``d`` of generator
    seed ``dataset_seeds[d]``), all in one program (:func:`stacked_program`): the validation
    pairs padded to at least ``val_pairs`` (:func:`pad_validation`), keys by
    :func:`replicate_keys`, ``pad_to`` as in :func:`train_row`. One :class:`RowResult` per
    dataset, in order."""
    import jax
    import jax.numpy as jnp

    from atmom.bc.arrays import dims_of, train_arrays

    tc = train_config(cfg, row) if tc is None else tc
    n = len(seeds)
    run_seeds = seeds if pad_to is None or pad_to <= n else padding_seeds(seeds, pad_to)
    stacked = jax.tree.map(jnp.asarray, stack_datasets([train_arrays(d) for d in datas],
                                                       val_pairs))
    result = stacked_program(tc, dims_of(stacked))(replicate_keys(run_seeds, dataset_seeds),
                                                   stacked)
    jax.block_until_ready(result.params)
    return [bc_row(jax.tree.map(lambda x, d=d: x[d, :n], result), tc.to_dict())
            for d in range(len(datas))]


def block_keys(seeds, dataset_seeds):
    """Training keys ``[U, S]`` of blocks of models, block ``u`` the seeds ``seeds[u]`` on dataset
    seed ``dataset_seeds[u]`` (uint32 ``[U, S]`` and ``[U]``, traceable): each the key
    :func:`replicate_keys` gives that (seed, dataset seed)."""
    import jax

    from atmom.bc.train import TRAIN_ROOT

    root = jax.random.PRNGKey(TRAIN_ROOT)  # atmom.bc.train.seed_keys' root

    def one(s, d):
        return jax.random.fold_in(jax.random.fold_in(root, s), d)

    return jax.vmap(jax.vmap(one, in_axes=(0, None)))(seeds, dataset_seeds)


_pool_programs: dict = {}  # (TrainConfigs, dims, params) -> jitted run


def pool_program(configs: tuple, dims: tuple[int, int], params: str = "best"):
    """``run(stacked, blocks) -> (TrainResult, ...)``, jitted: the blocks of every row config
    ``configs[c]``, ``blocks[c] = (seeds [U, S], dataset seeds [U], dataset index [U])``, train
    side by side in one program, block ``u`` on dataset ``index[u]`` of ``stacked``
    (``TrainArrays`` stacked over datasets), with the keys of :func:`block_keys`. Each result
    keeps only the evaluated parameters (``params``: ``"final"`` or ``"best"``) as its
    ``params``. One program per configs, dims and shapes serves every call of them."""
    key = (configs, dims, params)
    if key not in _pool_programs:
        import jax

        from atmom.bc.train import make_train_fn

        trains = [jax.vmap(jax.vmap(make_train_fn(tc, dims), in_axes=(0, None)))
                  for tc in configs]

        def run(stacked, blocks):
            out = []
            for train, (seeds, dataset_seeds, index) in zip(trains, blocks, strict=True):
                arrays = jax.tree.map(lambda x, index=index: x[index], stacked)
                r = train(block_keys(seeds, dataset_seeds), arrays)
                kept = r.params if params == "final" else r.best_params
                out.append(r._replace(params=kept, best_params=None, trace=None))
            return tuple(out)

        _pool_programs[key] = jax.jit(run)
    return _pool_programs[key]


def _train_bcnd(cfg: ExperimentConfig, tc, data, seeds: list[int], mesh, keep: int, step
                ) -> RowResult:
    import jax

    from atmom.bc import bcnd, sharding
    from atmom.bc import train as attrain

    bc = bcnd.BCNDConfig(rounds=cfg.bcnd_rounds, train=tc)
    if mesh is None:
        res = bcnd.fit_bcnd(bc, data, seeds, step=step)  # one program per config and shape
    else:
        res = sharding.sharded_vmap(bcnd.make_train(bc, data), mesh)(attrain.seed_keys(seeds))
    res = sharding.unpad_rows(jax.device_get(res), keep)
    curve = np.asarray(res.val_nll)[:, -1]  # the last round's curve: its policy is evaluated
    steps = np.arange(1, curve.shape[1] + 1) * tc.eval_every
    # BCND keeps the first strictly lowest finite NLL (a NaN never wins), as atmom.bc.train does;
    # with none finite the initial parameters stay, reported as step 0 like atmom.bc.train.
    finite = np.where(np.isfinite(curve), curve, np.inf)
    best_step = np.where(np.isfinite(finite).any(axis=1), steps[np.argmin(finite, axis=1)], 0)
    val = _val_section(steps, curve, np.asarray(res.best_val_nll)[:, -1], best_step)
    amateur = np.asarray(data.is_amateur, bool)
    weights = np.concatenate([np.asarray(res.weights), np.asarray(res.next_weights)[:, None]],
                             axis=1)  # (seeds, rounds + 1, N): what each round saw, then next

    def mean_weight(mask):
        return weights[..., mask].mean(axis=-1).tolist() if mask.any() else None

    extra = {"bcnd": {
        "rounds": cfg.bcnd_rounds,
        "best_val_nll_per_round": np.asarray(res.best_val_nll).tolist(),
        "ess_per_round": np.asarray(res.ess).tolist(),
        "mean_weight_amateur": mean_weight(amateur),
        "mean_weight_expert": mean_weight(~amateur),
        "weights_note": "per seed, the weights of rounds 0..R-1 and then those a further round "
                        "would use; pairs weighted by the tiled rows",
    }}
    return RowResult(res.params, res.best_params, val, {"method": "bcnd", **bc.to_dict()}, None,
                     extra)


def mean_action_error(policy, params, obs, actions, weights=None):
    """One model's mean over held-out pairs (weighted by ``weights``, 0 for a padding pair, when
    given) and action dimensions of the squared error of the policy's mean action against the
    expert's action; traceable."""
    import jax.numpy as jnp

    squared = (policy.act(params, obs) - actions) ** 2
    if weights is None:
        return jnp.mean(squared)
    return jnp.sum(weights * jnp.mean(squared, axis=-1)) / jnp.sum(weights)


def action_mse(policy, params, obs, actions) -> list[float | None]:
    """:func:`mean_action_error` of each model (leading axis of ``params``)."""
    import jax
    import jax.numpy as jnp

    obs, actions = jnp.asarray(obs), jnp.asarray(actions)
    per_model = jax.jit(jax.vmap(lambda p: mean_action_error(policy, p, obs, actions)))
    return [finite_or_none(v) for v in np.asarray(per_model(params))]


def leaf_names(tree) -> list[str]:
    import jax

    paths, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [jax.tree_util.keystr(p) for p, _ in paths]


def dof_section(dof) -> dict:
    """The JSON ``dof`` section of a row: every leaf's k per seed and record, its median over
    seeds, and per seed the median over leaves of the last record (the dof claims' metric)."""
    import jax

    dof_step, dof_tree = dof
    names = leaf_names(dof_tree)
    leaves = [np.asarray(x) for x in jax.tree.leaves(dof_tree)]  # each (seeds, records)
    last = np.stack([x[:, -1] for x in leaves], axis=1)  # (seeds, leaves)
    return {
        "step": np.asarray(dof_step).tolist(),
        "leaves": {
            n: {"median_over_seeds": np.median(x, axis=0).tolist(), "per_seed": x.tolist()}
            for n, x in zip(names, leaves, strict=True)
        },
        "median_k_last_per_seed": np.median(last, axis=1).tolist(),
    }
