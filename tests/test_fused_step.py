"""The fused Pallas BC step (atmom.bc.fused_step): same state and numbers as the XLA step, through
make_train too, and clear errors for what it does not implement. On CPU the kernel runs in
Pallas' interpreter, which executes the same kernel code as the GPU's Triton lowering."""

import dataclasses
import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from synthetic import synthetic_bc  # tests/synthetic.py, a helper beside the tests

from atmom.bc.fused_step import make_fused_step, unsupported_reason
from atmom.bc.policy import Policy
from atmom.bc.train import TrainConfig, make_train, seed_keys


def _xla_step(policy, tx):
    zeros, ones = jnp.zeros(policy.obs_dim), jnp.ones(policy.obs_dim)

    def step(net, opt_state, obs, actions):
        def loss_fn(n):
            return policy.nll({"net": n, "obs_mean": zeros, "obs_std": ones}, obs, actions)

        loss, grads = jax.value_and_grad(loss_fn)(net)
        updates, opt_state = tx.update(grads, opt_state, net)
        return optax.apply_updates(net, updates), opt_state, loss

    return jax.jit(step)


def _rel_err(a, b):
    """Largest difference per leaf, relative to the leaf's largest entry (in NumPy, so float64
    leaves keep their precision outside ``jax.enable_x64``)."""
    errs = []
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype
        if x.dtype.kind == "f":
            errs.append(float(np.max(np.abs(x - y)) / (np.max(np.abs(x)) + 1e-30)))
        else:
            np.testing.assert_array_equal(x, y)
    return max(errs)


CASES = [
    # (optimizer, kwargs, obs_dim, action_dim, hidden, batch)
    ("adam", {}, 12, 4, (100, 100), 32),
    ("t_adam", {"k_dof": 1.0}, 12, 4, (100, 100), 32),
    ("at_adam", {"dof_decay": 0.9}, 12, 4, (100, 100), 32),
    # Nothing a power of two: D'Claw's dimensions, odd widths, a batch that needs row masking,
    # the TNNLS 2020 W recursion.
    ("at_adam", {"dof_decay": 0.999, "b1": 0.8, "weight_rule": "tnnls2020"}, 27, 9, (24, 40), 20),
]


def _to64(tree):
    # NumPy, so the cast also holds outside jax.enable_x64.
    return jax.tree.map(lambda a: np.asarray(a, np.float64) if a.dtype.kind == "f" else a, tree)


@pytest.mark.slow
@pytest.mark.parametrize("name,kwargs,obs_dim,action_dim,hidden,batch", CASES)
def test_fused_step_is_the_xla_step(name, kwargs, obs_dim, action_dim, hidden, batch):
    # Both steps are float32 and differ in the order of their sums. An early t-momentum step
    # amplifies rounding (the Mahalanobis D divides by v + eps with v still tiny: the float32
    # XLA step is 1.4e-3 off a float64 run at step 1 of the t_adam case), so the fused step is
    # held to the XLA step's own float32 accuracy against a float64 run, within a factor 4 or
    # 1e-4 of each leaf's scale; a wrong gradient or update is off by far more.
    policy = Policy(obs_dim, action_dim, hidden)
    cfg = TrainConfig(optimizer=name, optimizer_kwargs=kwargs, learning_rate=3e-3)
    tx = cfg.make_optimizer()
    net = policy.init_net(jax.random.PRNGKey(1))
    ref_state = fused_state = (net, tx.init(net))
    ref = _xla_step(policy, tx)
    fused = jax.jit(make_fused_step(policy, name, kwargs, cfg.learning_rate, batch))
    with jax.enable_x64(True):
        exact_state = _to64(ref_state)
    for t in range(6):
        key = jax.random.PRNGKey(100 + t)
        obs = jax.random.normal(key, (batch, obs_dim))
        actions = jnp.tanh(jax.random.normal(jax.random.fold_in(key, 1), (batch, action_dim)))
        if t == 3:
            actions = 30.0 * actions  # an outlier batch: t-momentum must down-weight it
        with jax.enable_x64(True):
            *exact_state, _ = ref(*exact_state, *_to64((obs, actions)))
        *ref_state, ref_loss = ref(*ref_state, obs, actions)
        *fused_state, fused_loss = fused(*fused_state, obs, actions)
        np.testing.assert_allclose(fused_loss, ref_loss, rtol=1e-5)
        xla_err = _rel_err(exact_state, _to64(ref_state))
        fused_err = _rel_err(exact_state, _to64(fused_state))
        assert fused_err <= max(4.0 * xla_err, 1e-4), (t, fused_err, xla_err)
    # Same tree, shapes and dtypes as the XLA step's state.
    assert jax.eval_shape(lambda s: s, fused_state) == jax.eval_shape(lambda s: s, ref_state)


@pytest.mark.slow
def test_fused_step_vmaps_over_models():
    policy = Policy(12, 4, (16, 16))
    tx = TrainConfig(optimizer="at_adam").make_optimizer()
    nets = jax.vmap(policy.init_net)(jax.random.split(jax.random.PRNGKey(0), 3))
    states = jax.vmap(tx.init)(nets)
    obs = jax.random.normal(jax.random.PRNGKey(1), (3, 32, 12))
    actions = jax.random.normal(jax.random.PRNGKey(2), (3, 32, 4))
    step = make_fused_step(policy, "at_adam", {}, 1e-3, 32)
    batched = jax.jit(jax.vmap(step))(nets, states, obs, actions)
    for i in range(3):
        one = jax.tree.map(lambda x, i=i: x[i], (nets, states, obs, actions))
        looped = jax.jit(step)(*one)
        # On a GPU every program runs the same code; the interpreter's XLA may order a sum
        # differently inside the grid loop that vmap adds, hence float32 rounding, not 0.
        assert _rel_err(looped, jax.tree.map(lambda x, i=i: x[i], batched)) < 1e-6


@pytest.mark.slow
def test_fused_step_lowers_for_cuda_as_one_triton_kernel_per_layer():
    # The interpreter runs the kernel's jaxpr, not Pallas' Triton lowering rules: lowering for
    # CUDA (no GPU needed) catches an op the Triton backend cannot lower.
    policy = Policy(12, 4, (100, 100))
    tx = TrainConfig(optimizer="at_adam").make_optimizer()
    nets = jax.vmap(policy.init_net)(jax.random.split(jax.random.PRNGKey(0), 2))
    states = jax.vmap(tx.init)(nets)
    obs, actions = jnp.zeros((2, 32, 12)), jnp.zeros((2, 32, 4))
    step = make_fused_step(policy, "at_adam", {}, 1e-3, 32, interpret=False)
    lowered = jax.jit(jax.vmap(step)).trace(nets, states, obs, actions).lower(
        lowering_platforms=("cuda",))
    text = lowered.as_text()
    # The forward pass with the head, then one backward kernel per hidden layer.
    assert text.count("__gpu$xla.gpu.triton") + text.count("triton_kernel_call") == 1 + 2


@pytest.mark.slow
def test_registers_benchmark_reads_every_kernel():
    # benchmarks/fused_step_registers.py takes the Triton IR from a private Pallas hook: a JAX
    # upgrade that moves it should fail here rather than on the next GPU machine.
    path = pathlib.Path(__file__).parents[1] / "benchmarks" / "fused_step_registers.py"
    spec = importlib.util.spec_from_file_location("fused_step_registers", path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    irs = tool.kernel_irs("at_adam_0.999", 12, 4)
    assert [name for name, _ in irs] == ["bc_step_forward",
                                         *(f"bc_step_layer{i}" for i in reversed(range(5)))]
    assert all("tt.dot" in ir for _, ir in irs)


@pytest.mark.slow
def test_make_train_fused_matches_xla(data):
    cfg = TrainConfig(optimizer="at_adam", optimizer_kwargs={"dof_decay": 0.9}, num_steps=100,
                      eval_every=50, log_dof_every=25, chunk_size=100, hidden_sizes=(16, 16),
                      obs_noise=0.03)
    keys = seed_keys([1, 2])
    xla = jax.jit(jax.vmap(make_train(cfg, data)))(keys)
    fused = jax.jit(jax.vmap(make_train(dataclasses.replace(cfg, fused_step=True), data)))(keys)
    np.testing.assert_allclose(fused.metrics.val_nll, xla.metrics.val_nll, rtol=1e-4)
    np.testing.assert_allclose(fused.metrics.train_loss, xla.metrics.train_loss, rtol=1e-4)
    np.testing.assert_array_equal(fused.best_step, xla.best_step)
    # The dof trace comes out of the fused step's optimizer state as it does out of optax's.
    for a, b in zip(jax.tree.leaves(xla.dof), jax.tree.leaves(fused.dof), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-3)


@pytest.fixture(scope="module")
def data():
    # test_train's synthetic data: states far from zero mean and unit std.
    return synthetic_bc(400, 100, seed=0, loc=5.0, scale=3.0)


@pytest.mark.parametrize("optimizer,kwargs,match", [
    ("sgd", {}, "supports the optimizers"),
    ("at_adam", {"mu_dtype": "bfloat16"}, "not \\['mu_dtype'\\]"),
    ("adam", {"k_dof": 1.0}, "not arguments of adam|not \\['k_dof'\\]"),
])
def test_fused_step_rejects_what_it_does_not_implement(optimizer, kwargs, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(optimizer=optimizer, optimizer_kwargs=kwargs, fused_step=True)


def test_fused_step_config_checks():
    with pytest.raises(ValueError, match="fused_step must be a bool"):
        TrainConfig(fused_step=1)
    with pytest.raises(ValueError, match="supports the optimizers"):
        TrainConfig(optimizer=optax.adam(1e-3), fused_step=True)
    assert unsupported_reason("at_adam", {"dof_decay": 0.9}) is None
    with pytest.raises(ValueError, match="supports the optimizers"):
        make_fused_step(Policy(12, 4), "radam", {}, 1e-3, 32)


def test_fit_refuses_to_split_the_fused_step_over_gpus():
    from atmom.bc.fit import _fused_mesh_problem

    fused = TrainConfig(fused_step=True)
    assert "several GPUs" in _fused_mesh_problem(fused, ["gpu", "gpu"])
    assert _fused_mesh_problem(fused, ["gpu"]) is None  # one device: nothing to split
    assert _fused_mesh_problem(fused, ["cpu"] * 4) is None  # the interpreter partitions like XLA
    assert _fused_mesh_problem(TrainConfig(), ["gpu", "gpu"]) is None


def test_a_fused_run_has_its_own_fingerprint(data):
    from atmom.bc.fit import fingerprint

    cfg = TrainConfig(optimizer="at_adam", optimizer_kwargs={"dof_decay": 0.9},
                      hidden_sizes=(16, 16))
    assert fingerprint(cfg, data) != fingerprint(dataclasses.replace(cfg, fused_step=True), data)
