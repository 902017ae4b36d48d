"""The hand-fused CPU gradient kernel (atmom.bc.cpu_grad, TrainConfig(grad_kernel="cpu")): the loss
and gradients of jax.value_and_grad to float32 rounding; its step call (grad_kernel="cpu_step")
the optax update of Adam, t-Adam and At-Adam; the XLA path's training run for each of the
paper's optimizers, and one-line errors where it cannot run. Skipped where g++ or an x86-64
CPU with AVX2 and FMA is missing: the kernel is built from C++ on first use."""

import dataclasses
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from synthetic import synthetic_bc  # tests/synthetic.py, a helper beside the tests

from atmom.bc import cpu_grad
from atmom.bc.policy import Policy
from atmom.bc.train import TrainConfig, make_train, make_train_many, seed_keys
from atmom.optim.optimizers import optimizer_by_name
from experiments.rows import PAPER_ROWS, train_config


def synthetic(n_train=400, n_val=100):
    """test_train's synthetic data: states far from zero mean and unit std."""
    return synthetic_bc(n_train, n_val, seed=0, loc=5.0, scale=3.0)


needs_kernel = pytest.mark.skipif(cpu_grad.unavailable_reason() is not None,
                                  reason=str(cpu_grad.unavailable_reason()))


def _autodiff(policy):
    zeros, ones = jnp.zeros(policy.obs_dim), jnp.ones(policy.obs_dim)

    def vg(net, obs, actions, weights=None):
        params = lambda n: {"net": n, "obs_mean": zeros, "obs_std": ones}
        return jax.value_and_grad(lambda n: policy.nll(params(n), obs, actions, weights))(net)

    return vg


def _assert_close(got, want, rtol):
    for path, w in jax.tree_util.tree_leaves_with_path(want):
        g = got
        for key in path:
            g = g[key.key]
        # Per model, relative to the leaf's largest gradient.
        w, g = np.asarray(w).reshape(len(w), -1), np.asarray(g).reshape(len(w), -1)
        rel = np.max(np.abs(g - w), axis=1) / (np.max(np.abs(w), axis=1) + 1e-30)
        assert np.all(rel < rtol), (jax.tree_util.keystr(path), rel)


@needs_kernel
@pytest.mark.parametrize("hidden,batch,weighted", [
    ((100,) * 5, 32, False),  # the paper's network and batch
    ((16, 24, 9), 12, True),  # widths off the vector lanes, a padded batch, sample weights
])
def test_loss_and_gradients_equal_autodiff(hidden, batch, weighted):
    policy = Policy(12, 4, hidden)
    n = 6
    nets = jax.vmap(policy.init_net)(jax.random.split(jax.random.PRNGKey(3), n))
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.normal(size=(n, batch, 12)), jnp.float32)
    actions = jnp.asarray(rng.normal(size=(n, batch, 4)) * 0.5, jnp.float32)
    weights = jnp.asarray(rng.uniform(0.2, 2.0, size=(n, batch)), jnp.float32) if weighted else None
    loss, grads = jax.jit(jax.vmap(cpu_grad.value_and_grad(policy)))(nets, obs, actions, weights)
    want_loss, want = jax.jit(jax.vmap(_autodiff(policy)))(nets, obs, actions, weights)
    np.testing.assert_allclose(loss, want_loss, rtol=1e-5)
    _assert_close(grads, want, rtol=2e-5)
    # Without vmap the call sees no model axis; the same numbers.
    one = jax.tree.map(lambda x: x[0], nets)
    w0 = None if weights is None else weights[0]
    loss0, grads0 = jax.jit(cpu_grad.value_and_grad(policy))(one, obs[0], actions[0], w0)
    np.testing.assert_allclose(loss0, loss[0], rtol=1e-6)
    _assert_close(jax.tree.map(lambda x: x[None], grads0), jax.tree.map(lambda x: x[:1], grads),
                  rtol=1e-6)


_STEP_CASES = [
    ("adam", {}),
    ("t_adam", {"k_dof": 1.0}),
    ("at_adam", {"dof_decay": 0.9}),
    ("at_adam", {"dof_decay": 0.999, "weight_rule": "tnnls2020", "b1": 0.8, "eps": 1e-6}),
]


@needs_kernel
@pytest.mark.parametrize("optimizer,kwargs", _STEP_CASES)
def test_step_call_equals_the_optax_update(optimizer, kwargs):
    # Widths off the vector lanes, a padded batch and sample weights; three steps from a state
    # that optax has already moved, so that m, v, W and the z statistics are not at their
    # initial values.
    policy = Policy(12, 4, (16, 24, 9))
    tx = optimizer_by_name(optimizer)(learning_rate=3e-3, **kwargs)
    step = cpu_grad.make_step(policy, optimizer, kwargs, 3e-3)
    vg = _autodiff(policy)
    n, batch = 4, 12
    rng = np.random.default_rng(1)
    obs = jnp.asarray(rng.normal(size=(3, n, batch, 12)), jnp.float32)
    actions = jnp.asarray(rng.normal(size=(3, n, batch, 4)) * 0.5, jnp.float32)
    weights = jnp.asarray(rng.uniform(0.2, 2.0, size=(3, n, batch)), jnp.float32)

    def optax_step(net, state, o, a, w):
        loss, grads = vg(net, o, a, w)
        updates, state = tx.update(grads, state, net)
        return optax.apply_updates(net, updates), state, loss

    def run(one_step):
        def body(carry, batch_):
            net, state, loss = jax.vmap(one_step)(*carry, *batch_)
            return (net, state), loss
        nets = jax.vmap(policy.init_net)(jax.random.split(jax.random.PRNGKey(5), n))
        carry = (nets, jax.vmap(tx.init)(nets))
        carry, _ = jax.lax.scan(lambda c, b: body(c, b), carry, (obs[:1], actions[:1],
                                                                  weights[:1]))
        return jax.lax.scan(body, carry, (obs[1:], actions[1:], weights[1:]))

    (want_net, want_state), want_loss = jax.jit(lambda: run(optax_step))()

    def mixed(net, state, o, a, w):  # the first step by optax, then the kernel
        return jax.lax.cond(state[0].count == 0, optax_step, step, net, state, o, a, w)

    (got_net, got_state), got_loss = jax.jit(lambda: run(mixed))()
    assert got_state[0].count.dtype == want_state[0].count.dtype
    assert jax.tree.structure(got_state) == jax.tree.structure(want_state)
    np.testing.assert_allclose(got_loss, want_loss, rtol=1e-5)
    got = jax.tree.leaves((got_net, got_state))
    for (path, w), g in zip(jax.tree_util.tree_leaves_with_path((want_net, want_state)), got,
                            strict=True):
        where = jax.tree_util.keystr(path)
        assert g.dtype == w.dtype, where
        # Float32 rounding of a few Adam-type steps: far below one step's size of 3e-3.
        scale = np.max(np.abs(w)) + 1e-30
        assert np.max(np.abs(np.asarray(g) - np.asarray(w))) <= 2e-5 * scale + 1e-7, where


@pytest.mark.slow
@needs_kernel
def test_training_equals_the_xla_path_for_the_paper_optimizers():
    data = synthetic()
    configs = [train_config(row, num_steps=20, eval_every=10, log_dof_every=5, chunk_size=20,
                            obs_noise=0.03) for row in PAPER_ROWS.values()]
    keys = seed_keys([1, 2])
    xla = jax.jit(jax.vmap(make_train_many(configs, data)))(keys)
    for kernel_name in ("cpu", "cpu_step"):
        kernel_configs = [dataclasses.replace(c, grad_kernel=kernel_name) for c in configs]
        kernel = jax.jit(jax.vmap(make_train_many(kernel_configs, data)))(keys)
        _assert_same_training(xla, kernel)


def _assert_same_training(xla, kernel):
    for name, a, b in zip(PAPER_ROWS, xla, kernel, strict=True):
        np.testing.assert_allclose(b.metrics.train_loss, a.metrics.train_loss, rtol=1e-5,
                                   err_msg=name)
        np.testing.assert_allclose(b.metrics.val_nll, a.metrics.val_nll, rtol=1e-5, err_msg=name)
        # 20 Adam-type steps of lr 1e-3: the weights agree far below one step's size.
        for x, y in zip(jax.tree.leaves(a.params["net"]), jax.tree.leaves(b.params["net"]),
                        strict=True):
            np.testing.assert_allclose(y, x, rtol=0, atol=2e-5, err_msg=name)
        if a.dof is not None:
            for x, y in zip(jax.tree.leaves(a.dof), jax.tree.leaves(b.dof), strict=True):
                np.testing.assert_allclose(y, x, rtol=1e-4, err_msg=name)


def test_config_checks():
    with pytest.raises(ValueError, match="grad_kernel must be one of"):
        TrainConfig(grad_kernel="gpu")
    with pytest.raises(ValueError, match="pick one"):
        TrainConfig(grad_kernel="cpu", fused_step=True)
    # Left out of the description at its default: older runs keep their fingerprints.
    assert "grad_kernel" not in TrainConfig().to_dict()
    assert TrainConfig(grad_kernel="cpu").to_dict()["grad_kernel"] == "cpu"
    # The step call implements three optimizers; the gradient kernel takes any.
    TrainConfig(optimizer="sgd", grad_kernel="cpu")
    with pytest.raises(ValueError, match=r"^grad_kernel='cpu_step' supports the optimizers .*"
                                         r"not 'sgd' \(grad_kernel='cpu' runs any optimizer\)$"):
        TrainConfig(optimizer="sgd", grad_kernel="cpu_step")
    with pytest.raises(ValueError, match=r"not \['mu_dtype'\]"):
        TrainConfig(optimizer="t_adam", optimizer_kwargs={"mu_dtype": "bfloat16"},
                    grad_kernel="cpu_step")
    with pytest.raises(ValueError, match="supports the optimizers"):
        cpu_grad.make_step(Policy(12, 4), "radam", {}, 1e-3)


@needs_kernel
def test_step_traces_need_the_gradient_kernel():
    cfg = TrainConfig(grad_kernel="cpu_step", num_steps=10, eval_every=10, log_dof_every=5,
                      chunk_size=10)
    with pytest.raises(ValueError, match="use grad_kernel='cpu'"):
        make_train(cfg, synthetic(40, 10), trace_steps=True)


def test_a_missing_compiler_is_one_line(monkeypatch):
    monkeypatch.setattr(cpu_grad.shutil, "which", lambda name: None)
    monkeypatch.setattr(cpu_grad, "_cpu_flags", lambda: "flags : avx2 fma")
    monkeypatch.setattr(cpu_grad.platform, "machine", lambda: "x86_64")
    cpu_grad.value_and_grad.cache_clear()
    with pytest.raises(ValueError, match=r"^grad_kernel='cpu' needs g\+\+ on PATH") as err:
        make_train(TrainConfig(grad_kernel="cpu", num_steps=10, eval_every=10, log_dof_every=5,
                               chunk_size=10), synthetic(40, 10))
    assert "\n" not in str(err.value)
    monkeypatch.setattr(cpu_grad.platform, "machine", lambda: "aarch64")
    assert cpu_grad.unavailable_reason() == "grad_kernel='cpu' needs an x86-64 CPU, not aarch64"


@pytest.mark.slow
@needs_kernel
def test_the_build_is_cached_and_atomic(tmp_path, monkeypatch):
    monkeypatch.setenv("ATMOM_CACHE_DIR", str(tmp_path))
    path = cpu_grad.library()
    assert path.parent == tmp_path / "cpu_grad" and path.suffix == ".so"
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left
    mtime = path.stat().st_mtime_ns
    assert cpu_grad.library() == path and path.stat().st_mtime_ns == mtime  # not rebuilt


def test_the_source_ships_with_the_package():
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert "bc/cpu_grad.cc" in pyproject["tool"]["setuptools"]["package-data"]["atmom"]
    assert cpu_grad.SOURCE.is_file()


def test_fit_refuses_to_split_the_kernel_over_devices():
    from atmom.bc.fit import _fused_mesh_problem

    assert "several devices" in _fused_mesh_problem(TrainConfig(grad_kernel="cpu"), ["cpu"] * 2)
    assert _fused_mesh_problem(TrainConfig(grad_kernel="cpu"), ["cpu"]) is None


@pytest.mark.slow
@needs_kernel
def test_fit_with_the_step_kernel_resumes_as_it_runs(tmp_path):
    # fit's chunks donate the training state between calls while the step call updates it in
    # place: the chunked run equals the whole-run program, and a run stopped after its first
    # chunk resumes from the checkpoint to the same parameters bit for bit.
    from atmom.bc.fit import fit

    data = synthetic()
    cfg = TrainConfig(optimizer="at_adam", optimizer_kwargs={"dof_decay": 0.9}, num_steps=40,
                      eval_every=20, log_dof_every=10, chunk_size=20, hidden_sizes=(16, 16),
                      obs_noise=0.03, grad_kernel="cpu_step")
    seeds = [1, 2]
    whole = jax.jit(jax.vmap(make_train(cfg, data)))(seed_keys(seeds))
    chunked = fit(cfg, data, seeds, progress=False, checkpoint_dir=str(tmp_path / "a"))
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(chunked), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    assert fit(cfg, data, seeds, progress=False, checkpoint_dir=str(tmp_path / "b"),
               max_chunks=1) is None
    resumed = fit(cfg, data, seeds, progress=False, checkpoint_dir=str(tmp_path / "b"),
                  resume=True)
    for a, b in zip(jax.tree.leaves(chunked), jax.tree.leaves(resumed), strict=True):
        np.testing.assert_array_equal(b, a)
