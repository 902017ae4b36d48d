"""Step traces (make_train(..., trace_steps=True)) and student_t_weights: the recorded Student-t
weight is Algorithm 1's, the flag counts are the batches' own, default training is unchanged, and
experiments.mechanism's statistics and command line behave."""

import math
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special
from synthetic import synthetic_bc  # tests/synthetic.py, a helper beside the tests

from atmom.bc import train as trainlib
from atmom.bc.arrays import train_arrays
from atmom.bc.step import batch_nll
from atmom.bc.train import StepTrace, TrainConfig, make_train, make_train_many, seed_keys
from atmom.optim.optimizers import at_adam, student_t_weights, t_adam

EPS = 1e-8
B1, B2 = 0.9, 0.999


def alg1_weights(grads, k0, lam=None):
    """The weights w_t of every step, in float64, written from the paper's text (Ilboudo et al.,
    IROS 2021, Algorithm 1 and Eqs. (tadam_m)-(tadam_modW)), one leaf at a time.

    ``lam=None`` is t-Adam (k fixed at ``k0``); a value is At-Adam's Aeschliman estimate with
    decay lambda. As atmom documents the open points: z = log(D + eps), z_mean_0 = 0,
    z_var_0 = 2 (k0 + 2) / k0^2 + trigamma(d / 2), W_0 = b1 / (1 - b1); sigma^2_{t-1} of line 2
    is Adam's previous v, not bias-corrected."""
    out = []
    for g_all in grads:
        shape = g_all.shape[1:]
        d = float(np.prod(shape))  # line 1
        psi = float(scipy.special.polygamma(1, d / 2))
        m, v = np.zeros(shape), np.zeros(shape)
        big_w, z_mean, z_var = B1 / (1 - B1), 0.0, 2 * (k0 + 2) / k0**2 + psi
        ws = []
        for g in g_all.astype(np.float64):
            dist = float(np.sum((g - m) ** 2 / (v + EPS)))  # line 2
            if lam is None:
                k = k0
            else:
                z = math.log(dist + EPS)  # line 3
                z_var = lam * z_var + lam * (1 - lam) * (z - z_mean) ** 2  # line 4
                z_mean = lam * z_mean + (1 - lam) * z  # line 5
                b = max(EPS, z_var - psi)  # line 6
                k = (1 + math.sqrt(1 + 4 * b)) / b  # line 7 with nu = k d
            nu = k * d
            w = (nu + d) / (nu + dist)  # line 8
            beta_w = big_w / (big_w + w)  # line 9
            m = beta_w * m + (1 - beta_w) * g  # line 10
            big_w = B1 * (big_w + w)  # line 11
            v = B2 * v + (1 - B2) * g * g  # Adam's second moment
            ws.append(w)
        out.append(np.asarray(ws))
    return np.stack(out, axis=-1)  # (steps, leaves)


def _stream(seed, shapes, steps):
    """Gaussian gradients around an offset with a few gross spikes (so w visibly moves)."""
    rng = np.random.default_rng(seed)
    out = []
    for s in shapes:
        g = rng.normal(size=s) + rng.normal(size=(steps, *s))
        g[rng.random(steps) < 0.2] *= 30.0
        out.append(g.astype(np.float32))
    return out


@pytest.mark.parametrize("name", ["t_adam", "at_adam_0.9"])
def test_weights_are_algorithm_1(name):
    tx = t_adam(1e-2, k_dof=1.0) if name == "t_adam" else at_adam(1e-2, dof_decay=0.9)
    shapes = [(3,), (2, 4), (1,)]
    seeds = (0, 1)
    streams = [_stream(s, shapes, 12) for s in seeds]

    def run(gs):
        def step(carry, g):
            params, state = carry
            updates, new_state = tx.update(g, state, params)
            w = student_t_weights(g, state, new_state)
            return (jax.tree.map(jnp.add, params, updates), new_state), w

        p0 = [jnp.zeros(s, jnp.float32) for s in shapes]
        return jax.lax.scan(step, (p0, tx.init(p0)), gs)[1]

    # Inside lax.scan and under vmap over two streams, as training uses it.
    batched = [jnp.stack([jnp.asarray(st[i]) for st in streams]) for i in range(len(shapes))]
    got = np.asarray(jax.jit(jax.vmap(run))(batched))
    for j, st in enumerate(streams):
        ref = alg1_weights(st, 1.0, None if name == "t_adam" else 0.9)
        assert ref.min() < 0.05 and ref.max() > 0.5  # the stream has outliers and inliers
        np.testing.assert_allclose(got[j], ref, rtol=2e-5)


def test_weights_need_a_t_adam_state():
    import optax

    p = {"a": jnp.ones(3)}
    with pytest.raises(ValueError, match="one t-Adam or At-Adam state"):
        student_t_weights(p, optax.adam(1e-3).init(p), optax.adam(1e-3).init(p))


# ------------------------------------------------------------------------------ in training


def _flagged_data(n=240, seed=0):
    """Synthetic pairs whose first observation is the pair's index (so a batch names its pairs),
    with random deviation and amateur flags."""
    data = synthetic_bc(n, 40, seed=seed, obs_dim=3, act_dim=2)
    rng = np.random.default_rng(seed + 1)
    data.obs[:, 0] = np.arange(n, dtype=np.float32)
    deviation = rng.random(n) < 0.2
    return types.SimpleNamespace(obs=data.obs, actions=data.actions, val_obs=data.val_obs,
                                 val_actions=data.val_actions, deviation=deviation,
                                 is_amateur=deviation | (rng.random(n) < 0.3))


SMALL = dict(num_steps=8, eval_every=4, log_dof_every=2, hidden_sizes=(8,), batch_size=16)


@pytest.mark.slow
def test_trace_counts_and_weights_match_a_replay():
    data = _flagged_data()
    cfg = TrainConfig(optimizer="at_adam", optimizer_kwargs={"dof_decay": 0.9}, **SMALL)
    key = seed_keys([3])[0]
    trace = jax.jit(make_train(cfg, data, trace_steps=True))(key).trace
    assert trace.n_deviation.shape == (8,) and trace.weight.shape[0] == 8

    # Replay: the same batches, counted from the pairs' own index, and the gradients fed to the
    # float64 Algorithm 1.
    arr = train_arrays(data)
    prog = trainlib._program(cfg, (3, 2))
    state, policy = prog.init(key), prog.policy

    # Jitted, as training runs them: eager, each of their many small ops would compile alone.
    sample, step = jax.jit(prog.sample), jax.jit(prog.step)
    grad = jax.jit(jax.grad(lambda net, b: batch_nll(policy, net, b)))
    grads_seen, n_dev, n_am = [], [], []
    for _ in range(cfg.num_steps):
        batch = sample(arr, state)
        raw = np.asarray(batch.obs[:, 0] * arr.obs_std[0] + arr.obs_mean[0])
        idx = raw.round().astype(int)
        n_dev.append(int(data.deviation[idx].sum()))
        n_am.append(int(data.is_amateur[idx].sum()))
        grads_seen.append([np.asarray(g) for g in jax.tree.leaves(grad(state.net, batch))])
        state, _ = step(arr, state)
    np.testing.assert_array_equal(trace.n_deviation, n_dev)
    np.testing.assert_array_equal(trace.n_amateur, n_am)
    assert 0 < sum(n_dev) < sum(n_am)
    stream = [np.stack([g[i] for g in grads_seen]) for i in range(len(grads_seen[0]))]
    assert trace.weight.shape[1] == len(stream)
    ref = alg1_weights(stream, 1.0, 0.9)
    np.testing.assert_allclose(trace.weight, ref, rtol=1e-4)
    np.testing.assert_allclose(trace.weight_median, np.median(ref, axis=1), rtol=1e-4)
    assert np.all(trace.k > 0)


@pytest.mark.slow
def test_default_training_unchanged_by_tracing():
    data = _flagged_data()
    cfgs = [TrainConfig(optimizer=o, optimizer_kwargs=kw, obs_noise=0.03, **SMALL)
            for o, kw in (("adam", {}), ("t_adam", {"k_dof": 1.0}),
                          ("at_adam", {"dof_decay": 0.999}))]
    keys = seed_keys([1, 2])
    plain = jax.jit(jax.vmap(make_train_many(cfgs, data)))(keys)
    traced = jax.jit(jax.vmap(make_train_many(cfgs, data, trace_steps=True)))(keys)
    for p, t in zip(plain, traced, strict=True):
        assert p.trace is None and isinstance(t.trace, StepTrace)
        assert t.trace.loss.shape == (2, SMALL["num_steps"])
        for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(t._replace(trace=None)),
                        strict=True):
            np.testing.assert_array_equal(a, b)
        # The per-step losses average to the recorded interval losses.
        np.testing.assert_allclose(t.trace.loss.reshape(2, 2, 4).mean(-1),
                                   p.metrics.train_loss, rtol=1e-5)
        # Shared batches: the same counts for every config.
        np.testing.assert_array_equal(t.trace.n_deviation, traced[0].trace.n_deviation)
    assert traced[0].trace.weight is None  # Adam has no Student-t weight
    assert traced[1].trace.weight.shape == traced[1].trace.k.shape


def test_trace_refusals():
    data = _flagged_data()
    plain = types.SimpleNamespace(obs=data.obs, actions=data.actions, val_obs=data.val_obs,
                                  val_actions=data.val_actions)
    cfg = TrainConfig(optimizer="t_adam", **SMALL)
    with pytest.raises(ValueError, match="needs data.deviation"):
        make_train(cfg, plain, trace_steps=True)
    with pytest.raises(ValueError, match="Student-t weight of"):
        make_train(TrainConfig(optimizer="at_sgd", **SMALL), data, trace_steps=True)
    # The trace recomputes the built-in step's gradient: a plug-in step is refused.
    step = trainlib.make_step(cfg.policy(3, 2), cfg.make_optimizer())
    with pytest.raises(ValueError, match=r"^trace_steps needs the built-in step's gradients"):
        make_train(cfg, data, step=step, trace_steps=True)
    no_flags = trainlib.train_arrays(data)  # arrays without the flags the counts need
    with pytest.raises(ValueError, match=r"pair flags: atmom.bc.arrays.train_arrays\(data, trace"):
        trainlib.make_train_fn(cfg, (3, 2), trace_steps=True)(seed_keys([1])[0], no_flags)
    with pytest.raises(ValueError, match="trace_steps must be a bool"):
        make_train(cfg, data, trace_steps="yes")


# --------------------------------------------------------------------- experiments.mechanism


@pytest.mark.slow
def test_count_distribution_and_weight_statistics():
    from experiments import mechanism

    counts = np.array([[0, 1, 3, 5], [2, 0, 4, 1]])
    d = mechanism.count_distribution(counts, 32)
    assert d["share_ge1"] == 0.75 and d["share_ge3"] == 0.375 and d["histogram"][0] == 2
    rng = np.random.default_rng(0)
    c = rng.binomial(32, 0.15, size=(2, 2000))
    planted = np.exp(-0.05 * c + 0.1 * rng.normal(size=c.shape))
    s = mechanism.weight_statistics(planted, c, n_boot=50)
    assert s["spearman_rho"] < -0.5 and s["spearman_rho_ci"][1] < 0
    assert s["log_w_slope_ci"][0] < -0.05 < s["log_w_slope_ci"][1]
    null = mechanism.weight_statistics(np.exp(0.1 * rng.normal(size=c.shape)), c, n_boot=50)
    assert abs(null["spearman_rho"]) < 0.05  # ~3 standard errors at 4000 batches
    ratio = mechanism.running_median_ratio(np.linspace(1, 2, 2000)[None] * planted[:1, :2000])
    assert abs(np.median(np.log(ratio))) < 0.02  # the slow trend is gone


@pytest.mark.parametrize("argv, message", [
    (["--task", "cartpole"], "invalid choice: 'cartpole'"),
    (["--task", "qbchain", "--steps", "0"], "--steps"),
    (["--task", "qbchain", "--steps", "100", "--burn-in", "100"], "--burn-in must be in"),
    (["--task", "qbchain", "--learning-rate", "-1"], "--learning-rate must be"),
])
def test_cli_bad_input_is_one_error_line(argv, message, capsys, tmp_path):
    from experiments import mechanism

    with pytest.raises(SystemExit) as err:
        mechanism.main([*argv, "--out", str(tmp_path / "out")])
    assert err.value.code == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]
    assert len(lines) == 1 and message in lines[0]
    assert not (tmp_path / "out").exists()


def test_reanalyse_without_a_run_is_one_error_line(capsys, tmp_path):
    from experiments import mechanism

    with pytest.raises(SystemExit) as err:
        mechanism.main(["--task", "qbchain", "--reanalyse", "--out", str(tmp_path)])
    assert err.value.code == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]
    assert len(lines) == 1 and "--reanalyse: no readable run of qbchain" in lines[0]


@pytest.mark.slow
def test_finish_writes_json_and_figure_and_reanalyse_repeats_it(tmp_path):
    import json

    from experiments import mechanism

    rng = np.random.default_rng(0)
    counts = rng.binomial(32, 0.15, size=(2, 600)).astype(np.int32)
    amateur = np.maximum(counts, rng.binomial(32, 0.5, size=counts.shape)).astype(np.int32)
    traces = {}
    for i, row in enumerate(mechanism.ROWS):
        weight = np.exp(-0.02 * (i + 1) * counts[..., None] + 0.1 * rng.normal(size=(2, 600, 3)))
        traces[row] = {"weight_median": np.median(weight, -1), "weight": weight,
                       "k": np.ones_like(weight), "loss": rng.normal(size=(2, 600)),
                       "n_deviation": counts, "n_amateur": amateur,
                       "best_val_nll": np.zeros(2)}
    payload = {"name": "mechanism_qbchain", "task": "qbchain", "seeds": 2, "steps": 600,
               "batch_size": 32, "burn_in": 100, "leaves": ["a", "b", "c"],
               "mix": {"label": "36E+34A"}}
    from atmom._io import atomic_path

    with atomic_path(mechanism.traces_path(str(tmp_path), "qbchain"), suffix=".npz") as tmp:
        np.savez(tmp, **{f"{r}/{k}": v for r in traces for k, v in traces[r].items()})
    first = mechanism.finish(str(tmp_path), payload, traces)
    assert (tmp_path / "figures" / "mechanism_qbchain.png").stat().st_size > 10_000
    saved = json.loads((tmp_path / "mechanism_qbchain.json").read_text())
    rows = saved["analysis"]["rows"]
    assert rows["at_adam_0.999"]["raw"]["log_w_slope_ci"][1] < 0  # the planted fall is found
    assert saved["analysis"]["flagged_per_batch"]["batches"] == 2 * 500
    again = mechanism.reanalyse(str(tmp_path), "qbchain")
    assert again["analysis"] == first["analysis"]
