"""The opt-in C++ step (atmom_cpu): its loss and gradients are jax.value_and_grad's to float32
rounding, its update call the optax update of Adam, t-Adam and At-Adam; make_step checks itself
against the given policy and optimizer and refuses another network (ReLU -> GELU) or another
optimizer in one line; training through the trainer's plug-in point equals the built-in step.

Skipped where g++ or an x86-64 CPU with AVX2 and FMA is missing, unless ATMOM_REQUIRE_CPU_KERNEL
is set (as CI sets it): then they fail."""

import os
import tomllib
import types
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from setuptools import find_packages as setuptools_find
from synthetic import synthetic_bc  # tests/synthetic.py, a helper beside the tests

import atmom_cpu
from atmom.bc import policy as policylib
from atmom.bc.fit import fit
from atmom.bc.policy import Policy
from atmom.bc.step import Batch
from atmom.bc.train import TrainConfig, make_train, make_train_many, seed_keys
from atmom.optim.optimizers import optimizer_by_name
from atmom_cpu import _build
from experiments.rows import PAPER_ROWS, train_config

REASON = atmom_cpu.unavailable_reason()
needs_kernel = pytest.mark.skipif(REASON is not None
                                  and not os.environ.get("ATMOM_REQUIRE_CPU_KERNEL"),
                                  reason=str(REASON))


def synthetic(n_train=400, n_val=100):
    """test_train's synthetic data: states far from zero mean and unit std."""
    return synthetic_bc(n_train, n_val, seed=0, loc=5.0, scale=3.0)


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
    pytest.param((100,) * 5, 32, False, marks=pytest.mark.slow),  # the paper's network and batch
    ((16, 24, 9), 12, True),  # widths off the vector lanes, a padded batch, sample weights
])
def test_loss_and_gradients_equal_autodiff(hidden, batch, weighted):
    _build.check_usable()
    policy = Policy(12, 4, hidden)
    n = 6
    nets = jax.vmap(policy.init_net)(jax.random.split(jax.random.PRNGKey(3), n))
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.normal(size=(n, batch, 12)), jnp.float32)
    actions = jnp.asarray(rng.normal(size=(n, batch, 4)) * 0.5, jnp.float32)
    weights = jnp.asarray(rng.uniform(0.2, 2.0, size=(n, batch)), jnp.float32) if weighted else None
    vg = atmom_cpu._value_and_grad(policy)
    loss, grads = jax.jit(jax.vmap(vg))(nets, obs, actions, weights)
    want_loss, want = jax.jit(jax.vmap(_autodiff(policy)))(nets, obs, actions, weights)
    np.testing.assert_allclose(loss, want_loss, rtol=1e-5)
    _assert_close(grads, want, rtol=2e-5)
    # Without vmap the call sees no model axis; the same numbers.
    one = jax.tree.map(lambda x: x[0], nets)
    w0 = None if weights is None else weights[0]
    loss0, grads0 = jax.jit(vg)(one, obs[0], actions[0], w0)
    np.testing.assert_allclose(loss0, loss[0], rtol=1e-6)
    _assert_close(jax.tree.map(lambda x: x[None], grads0), jax.tree.map(lambda x: x[:1], grads),
                  rtol=1e-6)


_STEP_CASES = [
    ("adam", {}),
    pytest.param("t_adam", {"k_dof": 1.0}, marks=pytest.mark.slow),
    pytest.param("at_adam", {"dof_decay": 0.9}, marks=pytest.mark.slow),
    ("at_adam", {"dof_decay": 0.999, "weight_rule": "tnnls2020", "b1": 0.8, "eps": 1e-6}),
]


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
@needs_kernel
@pytest.mark.parametrize("optimizer,kwargs", _STEP_CASES)
def test_update_call_equals_the_optax_update(optimizer, kwargs):
    # Widths off the vector lanes, a padded batch and sample weights; three steps of 4 vmapped
    # models from a state that optax has already moved, so that m, v, W and the z statistics are
    # not at their initial values. make_step's own check (one model, looser) passes first.
    policy = Policy(12, 4, (16, 24, 9))
    tx = optimizer_by_name(optimizer)(learning_rate=3e-3, **kwargs)
    step = atmom_cpu.make_step(policy, tx, update=(optimizer, kwargs, 3e-3))
    ref = _optax_step(policy, tx)
    n, batch = 4, 12
    rng = np.random.default_rng(1)
    batches = Batch(
        jnp.asarray(rng.normal(size=(3, n, batch, 12)), jnp.float32),
        jnp.asarray(rng.normal(size=(3, n, batch, 4)) * 0.5, jnp.float32),
        jnp.asarray(rng.uniform(0.2, 2.0, size=(3, n, batch)), jnp.float32))

    def run(one_step):
        def body(carry, b):
            net, state, loss = jax.vmap(one_step)(*carry, b)
            return (net, state), loss
        nets = jax.vmap(policy.init_net)(jax.random.split(jax.random.PRNGKey(5), n))
        carry = (nets, jax.vmap(tx.init)(nets))
        carry, _ = jax.lax.scan(body, carry, jax.tree.map(lambda x: x[:1], batches))
        return jax.lax.scan(body, carry, jax.tree.map(lambda x: x[1:], batches))

    (want_net, want_state), want_loss = jax.jit(lambda: run(ref))()

    def mixed(net, state, b):  # the first step by optax, then the kernel
        return jax.lax.cond(state[0].count == 0, ref, step, net, state, b)

    (got_net, got_state), got_loss = jax.jit(lambda: run(mixed))()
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


def _optax_step(policy, tx):
    vg = _autodiff(policy)

    def step(net, state, b):
        loss, grads = vg(net, *b)
        updates, state = tx.update(grads, state, net)
        return optax.apply_updates(net, updates), state, loss

    return step


class _GeluMLP(policylib.GaussianMLP):
    """The policy's network with GELU where it has ReLU: same leaves, another function."""

    @nn.compact
    def __call__(self, x):
        for width in self.hidden_sizes:
            x = nn.gelu(nn.LayerNorm()(nn.Dense(width)(x)))
        mean, raw = jnp.split(nn.Dense(2 * self.action_dim)(x), 2, axis=-1)
        span = self.log_std_max - self.log_std_min
        return mean, self.log_std_min + 0.5 * span * (jnp.tanh(raw) + 1.0)


class _GeluPolicy(Policy):
    @property
    def module(self):
        return _GeluMLP(self.hidden_sizes, self.action_dim, self.log_std_min, self.log_std_max)


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
@needs_kernel
def test_make_step_refuses_another_network_or_optimizer():
    relu, gelu = Policy(6, 2, (16, 16)), _GeluPolicy(6, 2, (16, 16))
    tx = optax.adam(1e-3)
    atmom_cpu.make_step(relu, tx)  # the policy the kernel computes passes
    for update in (None, ("adam", {}, 1e-3)):
        with pytest.raises(ValueError, match=r"^atmom_cpu's step differs .* the loss is") as err:
            atmom_cpu.make_step(gelu, tx, update=update)
        assert "\n" not in str(err.value) and "ReLU" in str(err.value)
    # The update call for another optimizer than the given one: its moments differ.
    with pytest.raises(ValueError, match=r"opt_state\[0\]\.mu.* differs \(step 1\)"):
        atmom_cpu.make_step(relu, tx, update=("adam", {"b1": 0.8}, 1e-3))
    with pytest.raises(ValueError, match="the given optimizer's state is another"):
        atmom_cpu.make_step(relu, tx, update=("t_adam", {}, 1e-3))
    with pytest.raises(ValueError, match=r"supports the optimizers .* not 'radam'"):
        atmom_cpu.make_step(relu, tx, update=("radam", {}, 1e-3))
    with pytest.raises(ValueError, match=r"not \['mu_dtype'\]"):
        atmom_cpu.make_step(relu, tx, update=("t_adam", {"mu_dtype": "bfloat16"}, 1e-3))


@pytest.mark.slow
@needs_kernel
def test_training_through_the_plug_in_point_equals_the_built_in_step():
    data = synthetic()
    configs = [train_config(row, num_steps=20, eval_every=10, log_dof_every=5, chunk_size=20,
                            obs_noise=0.03) for row in PAPER_ROWS.values()]
    keys = seed_keys([1, 2])
    xla = jax.jit(jax.vmap(make_train_many(configs, data)))(keys)
    policy = configs[0].policy(12, 4)
    for fused in (False, True):
        steps = [atmom_cpu.make_step(policy, c.make_optimizer(), update=(
            c.optimizer, c.optimizer_kwargs, c.learning_rate) if fused else None) for c in configs]
        kernel = jax.jit(jax.vmap(make_train_many(configs, data, steps=steps)))(keys)
        for name, a, b in zip(PAPER_ROWS, xla, kernel, strict=True):
            np.testing.assert_allclose(b.metrics.train_loss, a.metrics.train_loss, rtol=1e-5,
                                       err_msg=name)
            np.testing.assert_allclose(b.metrics.val_nll, a.metrics.val_nll, rtol=1e-5,
                                       err_msg=name)
            # 20 Adam-type steps of lr 1e-3: the weights agree far below one step's size.
            for x, y in zip(jax.tree.leaves(a.params["net"]), jax.tree.leaves(b.params["net"]),
                            strict=True):
                np.testing.assert_allclose(y, x, rtol=0, atol=2e-5, err_msg=name)
            if a.dof is not None:
                for x, y in zip(jax.tree.leaves(a.dof), jax.tree.leaves(b.dof), strict=True):
                    np.testing.assert_allclose(y, x, rtol=1e-4, err_msg=name)


def test_a_missing_compiler_is_one_line(monkeypatch):
    monkeypatch.setattr(_build.shutil, "which", lambda name: None)
    monkeypatch.setattr(_build, "_cpu_flags", lambda: "flags : avx2 fma")
    monkeypatch.setattr(_build.platform, "machine", lambda: "x86_64")
    with pytest.raises(ValueError, match=r"^atmom_cpu needs g\+\+ on PATH") as err:
        atmom_cpu.make_step(Policy(6, 2, (8,)), optax.adam(1e-3))
    assert "\n" not in str(err.value)
    monkeypatch.setattr(_build.platform, "machine", lambda: "aarch64")
    assert atmom_cpu.unavailable_reason() == "atmom_cpu needs an x86-64 CPU, not aarch64"


@pytest.mark.slow
@needs_kernel
def test_the_build_is_cached_and_atomic(tmp_path, monkeypatch):
    monkeypatch.setenv("ATMOM_CACHE_DIR", str(tmp_path))
    path = _build.library()
    assert path.parent == tmp_path / "cpu_grad" and path.suffix == ".so"
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left
    mtime = path.stat().st_mtime_ns
    assert _build.library() == path and path.stat().st_mtime_ns == mtime  # not rebuilt


def test_the_source_ships_with_the_package():
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    setuptools = pyproject["tool"]["setuptools"]
    assert "kernel.cc" in setuptools["package-data"]["atmom_cpu"]
    found = setuptools_find(str(Path(__file__).parents[1]),
                            include=setuptools["packages"]["find"]["include"])
    assert "atmom_cpu" in found
    assert _build.SOURCE.is_file()


def test_fit_keeps_a_plug_in_step_on_one_device():
    two = types.SimpleNamespace(devices=np.empty(2, object))  # a mesh's devices, as fit reads them
    with pytest.raises(ValueError, match="^a plug-in step runs on one device"):
        fit(TrainConfig(), synthetic(40, 10), [1], step=lambda *a: a, mesh=two)


@pytest.mark.slow
@needs_kernel
def test_fit_with_the_update_call_resumes_as_it_runs(tmp_path):
    # fit's chunks donate the training state between calls while the update call writes it in
    # place: the chunked run equals the whole-run program, and a run stopped after its first
    # chunk resumes from the checkpoint to the same parameters bit for bit.
    data = synthetic()
    cfg = TrainConfig(optimizer="at_adam", optimizer_kwargs={"dof_decay": 0.9}, num_steps=40,
                      eval_every=20, log_dof_every=10, chunk_size=20, hidden_sizes=(16, 16),
                      obs_noise=0.03)
    step = atmom_cpu.make_step(cfg.policy(12, 4), cfg.make_optimizer(),
                               update=("at_adam", cfg.optimizer_kwargs, cfg.learning_rate))
    seeds = [1, 2]
    whole = jax.jit(jax.vmap(make_train(cfg, data, step=step)))(seed_keys(seeds))
    chunked = fit(cfg, data, seeds, progress=False, checkpoint_dir=str(tmp_path / "a"), step=step)
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(chunked), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    assert fit(cfg, data, seeds, progress=False, checkpoint_dir=str(tmp_path / "b"),
               max_chunks=1, step=step) is None
    resumed = fit(cfg, data, seeds, progress=False, checkpoint_dir=str(tmp_path / "b"),
                  resume=True, step=step)
    for a, b in zip(jax.tree.leaves(chunked), jax.tree.leaves(resumed), strict=True):
        np.testing.assert_array_equal(b, a)
    # Without the step, the checkpoint is another run's.
    with pytest.raises(Exception, match=r"step atmom_cpu\..*update_kernel_step -> None"):
        fit(cfg, data, seeds, progress=False, checkpoint_dir=str(tmp_path / "b"), resume=True)
