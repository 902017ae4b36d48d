"""make_train: learning, vmap over seeds, reproducibility, best-model selection, dof traces,
normalisation kept out of the optimizer, config/data validation; the data as arguments (one
compile for every dataset of a shape), the plug-in step and per-example gradients."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from synthetic import TINY_TRAIN, synthetic_bc  # tests/synthetic.py, a helper beside the tests

from atmom.bc.arrays import check_data, train_arrays
from atmom.bc.policy import Policy, normalization_stats
from atmom.bc.step import Batch, batch_nll, make_step
from atmom.bc.train import (
    OPTIMIZER_NAMES,
    TrainConfig,
    make_train,
    make_train_fn,
    make_train_many,
    seed_keys,
)
from atmom.optim.optimizers import OPTIMIZER_REGISTRY, PER_EXAMPLE

SEEDS = (1, 2, 3)
TINY = TINY_TRAIN


def synthetic(n_train=400, n_val=100, seed=0):
    """12-d states far from zero mean/unit std (so normalisation matters) to 4-d actions."""
    return synthetic_bc(n_train, n_val, seed=seed, loc=5.0, scale=3.0)


@pytest.fixture(scope="module")
def data():
    return synthetic()


@pytest.fixture(scope="module")
def adam_run(data):
    cfg = TrainConfig(**TINY)
    train = make_train(cfg, data)
    vtrain = jax.jit(jax.vmap(train))
    return cfg, (train, vtrain), vtrain(seed_keys(SEEDS))


@pytest.mark.slow
def test_loss_decreases(adam_run):
    _, _, res = adam_run
    loss, val = np.asarray(res.metrics.train_loss), np.asarray(res.metrics.val_nll)
    assert loss.shape == val.shape == (len(SEEDS), 6)
    assert np.all(np.isfinite(loss)) and np.all(np.isfinite(val))
    assert np.all(loss[:, -1] < loss[:, 0] - 1.0)
    assert np.all(val[:, -1] < val[:, 0] - 1.0)
    np.testing.assert_array_equal(res.metrics.step[0], [50, 100, 150, 200, 250, 300])


@pytest.mark.slow
def test_vmap_over_seeds_equals_a_loop_and_seeds_are_reproducible(adam_run):
    _, (train, vtrain), res = adam_run
    single = jax.jit(train)
    for i, seed in enumerate(SEEDS):
        # The key of a seed does not depend on which other seeds are in the batch.
        key = seed_keys([seed])[0]
        np.testing.assert_array_equal(key, seed_keys(SEEDS)[i])
        alone = single(key)
        for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(res), strict=True):
            np.testing.assert_allclose(a, b[i], rtol=1e-5, atol=1e-6)
    again = vtrain(seed_keys(SEEDS))
    for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(res), strict=True):
        np.testing.assert_array_equal(a, b)
    # Different seeds give different models.
    assert not np.allclose(res.metrics.val_nll[0], res.metrics.val_nll[1])


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_best_params_are_those_of_the_lowest_validation_nll(adam_run, data):
    cfg, _, res = adam_run
    policy = cfg.policy(12, 4)
    val = np.asarray(res.metrics.val_nll)
    best = np.argmin(val, axis=1)
    np.testing.assert_array_equal(res.best_step, np.asarray(res.metrics.step)[0, best])
    np.testing.assert_allclose(res.best_val_nll, val.min(axis=1), rtol=1e-6)
    for i in range(len(SEEDS)):
        params = jax.tree.map(lambda x, i=i: x[i], res.best_params)
        direct = policy.nll(params, data.val_obs, data.val_actions)
        np.testing.assert_allclose(direct, val[i, best[i]], rtol=1e-4)


def _ascend_after(step, lr, expect_keys):
    """Adam that descends for ``step`` steps and then ascends the loss: the best validation NLL is
    then at ``step``. It also fails loudly if it is ever handed more than the network."""
    sched = lambda count: jnp.where(count < step, lr, -lr)
    inner = optax.adam(sched)

    def check(params):
        if set(params) != expect_keys:
            raise AssertionError(f"optimizer was handed {sorted(params)}")

    def init(params):
        check(params)
        return inner.init(params)

    def update(updates, state, params=None):
        check(updates)
        check(params)
        return inner.update(updates, state, params)

    return optax.GradientTransformation(init, update)


@pytest.mark.slow
def test_known_best_step_and_statistics_never_reach_the_optimizer(data):
    probe = TrainConfig(**TINY).policy(12, 4).init_net(jax.random.PRNGKey(0))
    tx = _ascend_after(150, 3e-3, set(probe))
    cfg = TrainConfig(**{**TINY, "optimizer": tx, "learning_rate": 1.0})
    res = jax.jit(jax.vmap(make_train(cfg, data)))(seed_keys([4, 5]))
    val = np.asarray(res.metrics.val_nll)
    # Descends until step 150, ascends after.
    assert np.all(np.diff(val[:, :3], axis=1) < 0) and np.all(np.diff(val[:, 2:], axis=1) > 0)
    np.testing.assert_array_equal(res.best_step, [150, 150])
    assert np.all(res.metrics.val_nll[:, -1] > res.best_val_nll)
    mean, std = normalization_stats(data.obs)
    for p in (res.params, res.best_params):
        np.testing.assert_array_equal(p["obs_mean"], np.broadcast_to(mean, (2, 12)))
        np.testing.assert_array_equal(p["obs_std"], np.broadcast_to(std, (2, 12)))
    assert res.dof is None and res.dof_step is None


@pytest.mark.slow
def test_make_train_many_equals_separate_runs(adam_run, data):
    """Configs trained in one scan (each its own optimizer, batch, noise and network) give the
    results of their own runs, on the same seeds."""
    adam_cfg, _, adam_res = adam_run
    other = TrainConfig(optimizer="at_adam", optimizer_kwargs={"dof_decay": 0.9},
                        **{**TINY, "batch_size": 16, "obs_noise": 0.0, "hidden_sizes": (8,)})
    many = jax.jit(jax.vmap(make_train_many([adam_cfg, other], data)))(seed_keys(SEEDS))
    alone = jax.jit(jax.vmap(make_train(other, data)))(seed_keys(SEEDS))
    assert len(many) == 2
    for got, want in ((many[0], adam_res), (many[1], alone)):
        assert jax.tree.structure(got) == jax.tree.structure(want)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert many[0].dof is None and many[1].dof is not None
    assert not np.allclose(many[0].metrics.val_nll, many[1].metrics.val_nll)


def _reference_steps(cfg, data, key, n_steps):
    """The training recipe of the module docstring written out plainly, one model and one step
    at a time: what the scan's shared batches and loop structure must reproduce."""
    policy = cfg.policy(12, 4)
    tx = cfg.make_optimizer()
    mean, std = normalization_stats(data.obs)
    obs_all, act_all = jnp.asarray(data.obs), jnp.asarray(data.actions)
    net = policy.init_net(jax.random.fold_in(key, 0))
    opt_state = tx.init(net)
    data_key = jax.random.fold_in(key, 1)

    def loss_fn(net, obs, actions):
        return policy.nll({"net": net, "obs_mean": mean, "obs_std": std}, obs, actions)

    @jax.jit
    def step(net, opt_state, t):
        idx_key, noise_key = jax.random.split(jax.random.fold_in(data_key, t))
        idx = jax.random.randint(idx_key, (cfg.batch_size,), 0, obs_all.shape[0])
        obs = obs_all[idx] + cfg.obs_noise * jax.random.normal(noise_key, (cfg.batch_size, 12))
        loss, grads = jax.value_and_grad(loss_fn)(net, obs, act_all[idx])
        updates, opt_state = tx.update(grads, opt_state, net)
        return optax.apply_updates(net, updates), opt_state, loss

    losses = []
    for t in range(n_steps):
        net, opt_state, loss = step(net, opt_state, t)
        losses.append(loss)
    return net, np.asarray(losses)


@pytest.mark.slow
def test_grid_matches_the_plain_recipe_for_every_paper_optimizer(data):
    """The paper's four optimizers in one scan (shared mini-batches) give, seed by seed, the
    parameters and losses of the recipe run one model at a time."""
    small = {**TINY, "num_steps": 20, "eval_every": 10, "log_dof_every": 5}
    paper = [("adam", {}), ("t_adam", {"k_dof": 1.0}), ("at_adam", {"dof_decay": 0.9}),
             ("at_adam", {"dof_decay": 0.999})]  # the paper's four rows
    configs = [TrainConfig(optimizer=o, optimizer_kwargs=kw, **small) for o, kw in paper]
    seeds = (3, 7)
    results = jax.jit(jax.vmap(make_train_many(configs, data)))(seed_keys(seeds))
    for cfg, res in zip(configs, results, strict=True):
        for i, key in enumerate(seed_keys(seeds)):
            net, losses = _reference_steps(cfg, data, key, small["num_steps"])
            for a, b in zip(jax.tree.leaves(res.params["net"]), jax.tree.leaves(net),
                            strict=True):
                np.testing.assert_allclose(a[i], b, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(res.metrics.train_loss[i],
                                       losses.reshape(2, 10).mean(axis=1), rtol=1e-5)


@pytest.mark.parametrize(
    "configs, match",
    [
        ([], "non-empty sequence"),
        (TrainConfig(**TINY), "non-empty sequence"),
        ([TrainConfig(**TINY), "adam"], r"configs\[1\] must be a TrainConfig"),
        ([TrainConfig(**TINY), TrainConfig(**{**TINY, "num_steps": 600})], "share num_steps"),
        ([TrainConfig(**TINY), TrainConfig(**{**TINY, "eval_every": 100})], "share eval_every"),
        ([TrainConfig(**TINY), TrainConfig(**{**TINY, "log_dof_every": 50})],
         "share log_dof_every"),
    ],
)
def test_make_train_many_rejects_bad_configs(data, configs, match):
    with pytest.raises(ValueError, match=match):
        make_train_many(configs, data)


def test_dof_is_absent_for_adam(adam_run):
    _, _, res = adam_run
    assert res.dof is None and res.dof_step is None


@pytest.mark.slow
@pytest.mark.parametrize("name, kwargs", [("t_adam", {"k_dof": 1.0}),
                                          ("at_adam", {"dof_decay": 0.9})])
def test_dof_is_recorded_for_t_momentum(data, name, kwargs):
    cfg = TrainConfig(optimizer=name, optimizer_kwargs=kwargs, **TINY)
    res = jax.jit(jax.vmap(make_train(cfg, data)))(seed_keys([1, 2]))
    net = cfg.policy(12, 4).init_net(jax.random.PRNGKey(0))
    # One trace per network leaf; nothing for the normalisation statistics.
    assert jax.tree.structure(res.dof) == jax.tree.structure(net)
    np.testing.assert_array_equal(res.dof_step[0], np.arange(25, 301, 25))
    k = np.stack(jax.tree.leaves(res.dof))
    assert k.shape == (len(jax.tree.leaves(net)), 2, 12)
    assert np.all(np.isfinite(k)) and np.all(k > 0)
    if name == "t_adam":
        np.testing.assert_array_equal(k, 1.0)  # t-Adam's dof factor is fixed at k_dof
    else:
        assert np.ptp(k, axis=-1).max() > 1e-3  # At-Adam estimates it online
    assert np.all(np.asarray(res.metrics.val_nll)[:, -1] < np.asarray(res.metrics.val_nll)[:, 0])


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(batch_size=0), "batch_size must be a positive int"),
        (dict(num_steps=-100), "num_steps must be a positive int"),
        (dict(num_steps=0), "num_steps must be a positive int"),
        (dict(optimizer="lion"), "unknown optimizer 'lion'"),
        (dict(optimizer=3), "optimizer must be a name or an optax"),
        (dict(optimizer="at_adam", optimizer_kwargs={"lambda": 0.9}), r"\['lambda'\] are not"),
        (dict(optimizer=optax.sgd(1e-3), optimizer_kwargs={"b1": 0.9}), "only apply to a named"),
        (dict(optimizer="at_adam", optimizer_kwargs={"dof_decay": 1.5}), "bad optimizer_kwargs"),
        (dict(learning_rate=0.0), "learning_rate must be a positive"),
        (dict(learning_rate=float("nan")), "learning_rate"),
        (dict(obs_noise=-0.1), "obs_noise"),
        (dict(num_steps=1050, eval_every=100), "multiple of eval_every"),
        (dict(eval_every=100, log_dof_every=30), r"eval_every \(100\) must be a multiple of log"),
        (dict(chunk_size=150, eval_every=100), "chunk_size"),
        (dict(batch_size=32.0), "batch_size must be a positive int"),
        (dict(hidden_sizes=()), "hidden_sizes"),
        (dict(log_std_min=2.0, log_std_max=-2.0), "log_std_min"),
    ],
)
def test_bad_configs_are_rejected(overrides, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**overrides)


def _with(data, **changes):
    return types.SimpleNamespace(**{**vars(data), **changes})


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda d: _with(d, obs=d.obs[:, :5]), "differ in dimension"),
        (lambda d: _with(d, val_actions=d.val_actions[:, :3]), "differ in dimension"),
        (lambda d: _with(d, actions=d.actions[:10]), "differ in length"),
        (lambda d: _with(d, obs=d.obs[:0], actions=d.actions[:0]), "data.obs is empty"),
        (lambda d: _with(d, val_obs=d.val_obs[:0], val_actions=d.val_actions[:0]), "empty"),
        (lambda d: _with(d, obs=np.where(np.eye(400, 12, dtype=bool), np.nan, d.obs)), "NaN"),
        (lambda d: _with(d, actions=d.actions[:, 0]), "must be 2-D"),
        (lambda d: types.SimpleNamespace(obs=d.obs, actions=d.actions), "no attribute 'val_obs'"),
    ],
)
def test_bad_data_is_rejected(data, change, match):
    bad = change(data)
    with pytest.raises(ValueError, match=match):
        check_data(bad)
    with pytest.raises(ValueError, match=match):
        make_train(TrainConfig(**TINY), bad)


def test_config_is_frozen_and_serialisable():
    cfg = TrainConfig(optimizer="at_adam", optimizer_kwargs={"dof_decay": 0.9})
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.batch_size = 64
    d = cfg.to_dict()
    assert d["optimizer"] == "at_adam" and d["optimizer_kwargs"] == {"dof_decay": 0.9}
    assert TrainConfig(optimizer=optax.sgd(0.1)).to_dict()["optimizer"].startswith("custom:")


def test_every_registry_name_builds():
    assert OPTIMIZER_NAMES == tuple(OPTIMIZER_REGISTRY)
    for name in OPTIMIZER_NAMES:
        per_example = name in PER_EXAMPLE
        assert TrainConfig(optimizer=name, per_example_grads=per_example).optimizer == name
    with pytest.raises(ValueError, match=r"\['k_dof'\] are not arguments of radam"):
        TrainConfig(optimizer="radam", optimizer_kwargs={"k_dof": 1.0})


@pytest.mark.slow
def test_adaterm_by_name_trains_and_records_its_dof(data):
    cfg = TrainConfig(optimizer="adaterm", **TINY)
    res = jax.jit(jax.vmap(make_train(cfg, data)))(seed_keys([1, 2]))
    val = np.asarray(res.metrics.val_nll)
    assert np.all(np.isfinite(val)) and np.all(val[:, -1] < val[:, 0] - 1.0)
    net = cfg.policy(12, 4).init_net(jax.random.PRNGKey(0))
    assert jax.tree.structure(res.dof) == jax.tree.structure(net)
    assert np.all(np.isfinite(np.stack(jax.tree.leaves(res.dof))))


@pytest.mark.slow
def test_val_nll_in_batches_equals_one_pass(data):
    # Validation in batches of 7 of the 100 samples (ragged: lax.map's remainder batch) gives the
    # NLL of one pass over all of them, and so does a batch larger than the set.
    from atmom.bc.policy import gaussian_nll

    short = dict(TINY, num_steps=100, chunk_size=100)
    key = seed_keys([2])[0]
    res = {vb: jax.jit(make_train(TrainConfig(**short, val_batch_size=vb), data))(key)
           for vb in (7, 4096)}
    policy = TrainConfig(**short).policy(12, 4)
    for vb, r in res.items():
        mean, log_std = policy.distribution(r.params, jnp.asarray(data.val_obs))
        direct = float(jnp.mean(gaussian_nll(mean, log_std, jnp.asarray(data.val_actions))))
        np.testing.assert_allclose(float(r.metrics.val_nll[-1]), direct, rtol=1e-5, err_msg=vb)
    np.testing.assert_allclose(res[7].metrics.val_nll, res[4096].metrics.val_nll, rtol=1e-5)


SHORT = dict(TINY, num_steps=100, chunk_size=100)


def _assert_same(got, want, exact=True):
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        if exact:
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def two_datasets(data):
    """Two datasets of the same shapes trained by one compiled program, and that program."""
    cfg = TrainConfig(**SHORT)
    other = synthetic(seed=7)  # same shapes, other values
    keys = seed_keys([1, 2])
    train = jax.jit(jax.vmap(make_train_fn(cfg, (12, 4)), in_axes=(0, None)))
    first, second = train(keys, train_arrays(data)), train(keys, train_arrays(other))
    return cfg, other, keys, train, first, second


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_data_as_arguments_compile_once_for_every_dataset_of_a_shape(data, two_datasets):
    cfg, other, keys, train, first, second = two_datasets
    assert train._cache_size() == 1
    assert not np.allclose(first.best_val_nll, second.best_val_nll)
    with pytest.raises(ValueError, match=r"the arrays have dims \(12, 4\); this program is for"):
        make_train_fn(cfg, (11, 4))(keys[0], train_arrays(data))
    with pytest.raises(ValueError, match="dims must be"):
        make_train_fn(cfg, (12,))


@pytest.mark.slow
def test_zero_weighted_validation_pairs_change_nothing(data, two_datasets):
    # The validation split padded with copies of its pairs weighted 0 (TrainArrays.val_weights:
    # how replicates whose splits differ in length stack) gives the unpadded run's NLL curve and
    # selects its model.
    _, _, keys, train, first, _ = two_datasets
    arr = train_arrays(data)
    idx = np.arange(160) % 100
    padded = arr._replace(val_obs=arr.val_obs[idx], val_actions=arr.val_actions[idx],
                          val_weights=jnp.asarray(np.arange(160) < 100, jnp.float32))
    got = train(keys, padded)
    np.testing.assert_allclose(got.metrics.val_nll, first.metrics.val_nll, rtol=1e-6)
    np.testing.assert_array_equal(got.best_step, first.best_step)
    _assert_same(got.best_params, first.best_params)
    # Unweighted, the copies count: another NLL.
    plain = train(keys, padded._replace(val_weights=None))
    assert not np.allclose(plain.metrics.val_nll, first.metrics.val_nll, rtol=1e-6)


@pytest.mark.slow
def test_data_as_arguments_give_make_trains_numbers_and_stack(data, two_datasets):
    cfg, other, keys, _, first, second = two_datasets
    # What make_train, which holds the data as constants, gives.
    _assert_same(second, jax.jit(jax.vmap(make_train(cfg, other)))(keys))
    # Stacked datasets of equal shapes, one per model, in one program.
    both = jax.tree.map(lambda x, y: jnp.stack([x, y]), train_arrays(data), train_arrays(other))
    stacked = jax.jit(jax.vmap(make_train_fn(cfg, (12, 4))))(jnp.stack([keys[0]] * 2), both)
    for i, want in enumerate((first, second)):
        _assert_same(jax.tree.map(lambda x, i=i: x[i], stacked),
                     jax.tree.map(lambda x: x[0], want), exact=False)


def test_a_plug_in_step_is_the_step_that_runs(data):
    # Plain SGD written out as a plug-in step trains as the registry's "sgd" through the built-in
    # step; every step of the run goes through it.
    cfg = TrainConfig(**{**SHORT, "optimizer": "sgd", "learning_rate": 1e-2})
    policy, calls = cfg.policy(12, 4), []

    def sgd_step(net, opt_state, batch):
        calls.append(batch)  # at trace time: the Batch the loop hands over
        loss, grads = jax.value_and_grad(lambda n: batch_nll(policy, n, batch))(net)
        return jax.tree.map(lambda p, g: p - 1e-2 * g, net, grads), opt_state, loss

    key = seed_keys([3])[0]
    got = jax.jit(make_train(cfg, data, step=sgd_step))(key)
    _assert_same(got, jax.jit(make_train(cfg, data))(key), exact=False)
    assert isinstance(calls[0], Batch) and calls[0].obs.shape == (cfg.batch_size, 12)
    with pytest.raises(ValueError, match="step must be a function"):
        make_train(cfg, data, step="cpu")
    with pytest.raises(ValueError, match="^per_example_grads needs the built-in step"):
        make_train(TrainConfig(**SHORT, optimizer="per_example_t_adam", per_example_grads=True),
                   data, step=sgd_step)
    with pytest.raises(ValueError, match="steps has 1 entries for 2 configs"):
        make_train_many([cfg, cfg], data, steps=[sgd_step])


def _mean_over_samples():
    """An optax transformation that averages per-example gradients over their batch axis, and
    records the shapes it was handed."""
    seen = []

    def update(grads, state, params=None):
        seen.append([g.shape for g in jax.tree.leaves(grads)])
        return jax.tree.map(lambda g: jnp.mean(g, axis=0), grads), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update), seen


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
@pytest.mark.parametrize("weighted", [False, True])
def test_per_example_gradients_reduced_by_the_optimizer_equal_the_batch_step(data, weighted):
    mean, seen = _mean_over_samples()
    per_example = TrainConfig(**SHORT, optimizer=optax.chain(mean, optax.adam(3e-3)),
                              per_example_grads=True)
    plain = TrainConfig(**SHORT, optimizer=optax.adam(3e-3))
    arrays = train_arrays(data)
    if weighted:  # per-sample weights (BCND's) scale each sample's NLL and gradient alike
        w = np.random.default_rng(0).uniform(0.2, 2.0, arrays.obs.shape[0]).astype(np.float32)
        arrays = arrays._replace(weights=jnp.asarray(w))
    key = seed_keys([4])[0]
    got = jax.jit(make_train_fn(per_example, (12, 4)))(key, arrays)
    want = jax.jit(make_train_fn(plain, (12, 4)))(key, arrays)
    _assert_same(got, want, exact=False)
    net = jax.tree.leaves(plain.policy(12, 4).init_net(jax.random.PRNGKey(0)))
    assert seen[0] == [(per_example.batch_size, *x.shape) for x in net]


@pytest.mark.slow
def test_per_example_at_adam_trains_and_at_batch_1_is_at_adam(data):
    # At B = 1 the per-example transform is Algorithm 1 on the one example's gradient.
    kw = {**SHORT, "batch_size": 1, "optimizer_kwargs": {"dof_decay": 0.999}}
    arrays, key = train_arrays(data), seed_keys([3])[0]
    got = jax.jit(make_train_fn(TrainConfig(**kw, optimizer="per_example_at_adam",
                                            per_example_grads=True), (12, 4)))(key, arrays)
    want = jax.jit(make_train_fn(TrainConfig(**kw, optimizer="at_adam"), (12, 4)))(key, arrays)
    for g, w in zip(jax.tree.leaves(got.params), jax.tree.leaves(want.params), strict=True):
        np.testing.assert_allclose(g, w, rtol=2e-3, atol=2e-5)
    assert np.isfinite(float(got.best_val_nll))


def test_per_example_optimizers_need_per_example_grads():
    with pytest.raises(ValueError, match="'per_example_at_adam' needs per_example_grads=True"):
        TrainConfig(optimizer="per_example_at_adam")
    # A batch optimizer would broadcast per-example gradients over the parameters silently.
    with pytest.raises(ValueError, match="'adam' needs per_example_grads=False"):
        TrainConfig(optimizer="adam", per_example_grads=True)


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_per_example_step_hands_each_samples_gradient():
    policy = Policy(3, 2, (8,))
    net = policy.init_net(jax.random.PRNGKey(0))
    rng = np.random.default_rng(1)
    batch = Batch(jnp.asarray(rng.normal(size=(5, 3)), jnp.float32),
                  jnp.asarray(rng.normal(size=(5, 2)), jnp.float32),
                  jnp.asarray(rng.uniform(0.5, 2.0, 5), jnp.float32))
    keep = optax.GradientTransformation(lambda p: optax.EmptyState(), lambda g, s, p=None: (g, s))
    new, _, loss = jax.jit(make_step(policy, keep, per_example=True))(net, None, batch)
    np.testing.assert_allclose(loss, jax.jit(batch_nll, static_argnums=0)(policy, net, batch),
                               rtol=1e-6)
    # The "update" the step applies is each sample's gradient itself, of its weighted NLL.
    one = jax.grad(lambda n, o, a, w: w * policy.nll({"net": n, "obs_mean": 0.0, "obs_std": 1.0},
                                                     o[None], a[None]))
    want = jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))(net, *batch)
    _assert_same(jax.tree.map(lambda x, p: x - p[None], new, net), want, exact=False)


def test_descriptions_keep_their_fields():
    # The fields of every stored description (the committed rows' identities, migrated by
    # docs/results/migrate_rows.py when fused_step went), and no more: their fingerprints match.
    assert sorted(TrainConfig().to_dict()) == [
        "batch_size", "chunk_size", "eval_every", "hidden_sizes", "learning_rate",
        "log_dof_every", "log_std_max", "log_std_min", "num_steps", "obs_noise", "optimizer",
        "optimizer_kwargs", "val_batch_size"]
    per_example = TrainConfig(optimizer="per_example_at_adam", per_example_grads=True)
    assert per_example.to_dict()["per_example_grads"] is True
    assert hash(TrainConfig(optimizer_kwargs={"b1": 0.8})) == hash(
        TrainConfig(optimizer_kwargs={"b1": 0.8}))
    with pytest.raises(ValueError, match="per_example_grads must be a bool"):
        TrainConfig(per_example_grads=1)
