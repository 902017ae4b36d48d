"""make_train: learning, vmap over seeds, reproducibility, best-model selection, dof traces,
normalisation kept out of the optimizer, and config/data validation."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from synthetic import TINY_TRAIN, synthetic_bc  # tests/synthetic.py, a helper beside the tests

from atmom.bc.policy import normalization_stats
from atmom.bc.train import (
    OPTIMIZER_NAMES,
    TrainConfig,
    check_data,
    make_train,
    make_train_many,
    seed_keys,
)
from atmom.optim.optimizers import OPTIMIZER_REGISTRY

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
        (dict(eval_every=100, log_dof_every=30), "must divide eval_every"),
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
        assert TrainConfig(optimizer=name).optimizer == name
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
