"""A generic optax battery for any t-momentum-style optimizer, shared by several test modules.

A test module describes its optimizers as :class:`Case` objects and calls
``globals().update(battery_tests(cases))``: that defines the battery's test functions in the
module, each parametrized over the cases. The checks are the ones t-Adam / At-Adam pass in
``test_optimizers.py`` (jit stability, dtypes, ``lax.cond``, extra args, ``inject_hyperparams``,
``MultiSteps``, ``map_params``, abstract init, vmap over seeds, convergence on optax's test
problems, finite state under any finite gradient magnitude, ``apply_if_finite``, NaN propagation,
int and empty leaves passed through),
written once here so that every optimizer is held to the same standard.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import atmom


class Case(NamedTuple):
    """One optimizer under test.

    factory: the alias, called as ``factory(learning_rate=..., **hparams)``.
    hparams: keyword arguments (besides the learning rate) as ``(name, value)`` pairs, numbers
        only, so ``optax.inject_hyperparams(factory)`` can inject all of them (pairs, not a dict,
        so that a case is hashable and its compiled functions can be cached).
    converge_lr: peak learning rate for the convergence problems, cosine-decayed to 0 over
        their steps: at a constant rate Adam-type methods only hover near the optimum, and a
        late spike (a step whose v has decayed under tiny gradients) can throw them far out of
        it, as seen for At-Adam (Algorithm 1, lambda = 0.99) on Rosenbrock at step ~9 000 of
        10 000 after it had been within 1e-2 of the optimum from step 349.
    converge_steps: steps allowed for them.
    converge_hparams: hyperparameters for them instead of ``hparams`` (e.g. no weight decay,
        which moves the optimum), or ``None`` for ``hparams``.
    """

    factory: Callable[..., optax.GradientTransformation]
    hparams: tuple[tuple[str, float], ...] = ()
    converge_lr: float = 1e-2
    converge_steps: int = 10_000
    converge_hparams: tuple[tuple[str, float], ...] | None = None

    def make(self, learning_rate: float = 1e-2) -> optax.GradientTransformation:
        return self.factory(learning_rate=learning_rate, **dict(self.hparams))

    def make_for_convergence(self) -> optax.GradientTransformation:
        hparams = self.hparams if self.converge_hparams is None else self.converge_hparams
        schedule = optax.cosine_decay_schedule(self.converge_lr, self.converge_steps)
        return self.factory(learning_rate=schedule, **dict(hparams))


def params(dtype=jnp.float32) -> dict:
    return {
        "w": jnp.arange(15.0, dtype=dtype).reshape(5, 3) / 10,
        "b": jnp.ones((7,), dtype),
        "s": jnp.asarray([0.5], dtype),
    }


def grads(key, like) -> Any:
    """Heavy-tailed gradients (a Gaussian scale mixture) shaped like ``like``."""
    leaves, treedef = jax.tree.flatten(like)
    out = []
    for i, x in enumerate(leaves):
        kn, ks = jax.random.split(jax.random.fold_in(key, i))
        g = jax.random.normal(kn, x.shape) * jnp.exp(jax.random.normal(ks, x.shape))
        out.append(g.astype(x.dtype))
    return jax.tree.unflatten(treedef, out)


def grad_stream(like, n_steps, seed=0) -> Any:
    """``n_steps`` of heavy-tailed gradients made in NumPy (keeps the jitted scans small)."""
    rng = np.random.default_rng(seed)

    def leaf(x):
        shape = (n_steps, *x.shape)
        g = rng.standard_normal(shape) * np.exp(rng.standard_normal(shape))
        return jnp.asarray(g, x.dtype)

    return jax.tree.map(leaf, like)


def run(tx, p, n_steps, seed=0):
    """Final params and state after ``n_steps`` of a fixed gradient stream."""

    def step(carry, g):
        q, s = carry
        u, s = tx.update(g, s, q)
        return (optax.apply_updates(q, u), s), None

    stream = grad_stream(p, n_steps, seed)
    (q, s), _ = jax.jit(lambda q, gs: jax.lax.scan(step, (q, tx.init(q)), gs))(p, stream)
    return q, s


def finite_tree(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree)
               if jnp.issubdtype(x.dtype, jnp.floating))


# --------------------------------------------------------------------------------- the checks


def check_jit_stable(tx) -> None:
    p = params()
    traces = []

    def update(g, s, q):
        traces.append(1)
        return tx.update(g, s, q)

    f = jax.jit(update)
    s0 = tx.init(p)
    s = s0
    for i in range(3):
        _, s = f(grads(jax.random.PRNGKey(i), p), s, p)
    assert len(traces) == 1
    assert jax.tree.structure(s) == jax.tree.structure(s0)
    for a, b in zip(jax.tree.leaves(s), jax.tree.leaves(s0), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype


def check_lax_cond(tx) -> None:
    p = params()
    s = tx.init(p)
    g = grads(jax.random.PRNGKey(0), p)

    @jax.jit
    def maybe(pred, s):
        return jax.lax.cond(pred, lambda s: tx.update(g, s, p)[1], lambda s: s, s)

    jax.tree.map(np.testing.assert_array_equal, maybe(False, s), s)
    changed = maybe(True, s)
    pairs = zip(jax.tree.leaves(changed), jax.tree.leaves(s), strict=True)
    assert not all(bool(jnp.all(a == b)) for a, b in pairs)


def check_dtypes(tx, dtype) -> None:
    p = params(dtype)
    s0 = tx.init(p)
    u, s = jax.jit(tx.update)(grads(jax.random.PRNGKey(1), p), s0, p)
    assert all(x.dtype == dtype for x in jax.tree.leaves(u))
    # Params-shaped moments keep the params' dtype; the per-leaf statistics stay float32.
    for a, b in zip(jax.tree.leaves(s), jax.tree.leaves(s0), strict=True):
        assert a.dtype == b.dtype
    k = atmom.dof_factors(s)
    assert k is not None and k.dtype == jnp.float32 and k.shape == (3,)
    assert finite_tree(u)


def check_extra_args(tx) -> None:
    p = params()
    assert isinstance(tx, optax.GradientTransformationExtraArgs)
    u, _ = tx.update(grads(jax.random.PRNGKey(3), p), tx.init(p), p, value=jnp.asarray(1.0),
                     unused=3)
    assert jax.tree.structure(u) == jax.tree.structure(p)


def check_inject_hyperparams(case: Case) -> None:
    p = params()
    hp = dict(case.hparams, learning_rate=1e-2)
    plain, _ = run(case.factory(**hp), p, 25)
    injected, state = run(optax.inject_hyperparams(case.factory)(**hp), p, 25)
    # Injected hyperparameters are float32 arrays (1 - b1 rounds once in float32, not float64).
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6), injected,
                 plain)
    assert atmom.dof_factors(state) is not None


def check_multisteps(tx) -> None:
    ms = optax.MultiSteps(tx, every_k_schedule=3)
    p = params()
    s = ms.init(p)
    g = grads(jax.random.PRNGKey(4), p)
    f = jax.jit(ms.update)
    u, s = f(g, s, p)
    assert all(bool(jnp.all(x == 0)) for x in jax.tree.leaves(u))
    for _ in range(2):
        u, s = f(g, s, p)
    assert any(bool(jnp.any(x != 0)) for x in jax.tree.leaves(u))
    k = atmom.dof_factors(s)
    assert k.shape == (3,) and bool(jnp.all(k > 0))
    tree = atmom.dof_factors(s, like=p)
    assert jax.tree.structure(tree) == jax.tree.structure(p)


def check_map_params(tx) -> None:
    p = params()
    s = tx.init(p)
    mapped = optax.tree.map_params(tx, lambda x: x + 1.0, s)
    inner, ref = mapped[0], s[0]
    jax.tree.map(lambda a: np.testing.assert_array_equal(a, 1.0), inner.mu)
    np.testing.assert_array_equal(inner.k, ref.k)


def check_abstract_init(tx) -> None:
    p = params()
    abstract = jax.eval_shape(tx.init, jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape,
                                                                                   x.dtype), p))
    ref = tx.init(p)
    assert jax.tree.structure(abstract) == jax.tree.structure(ref)
    for a, b in zip(jax.tree.leaves(abstract), jax.tree.leaves(ref), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype


def check_vmap_equals_loop(tx) -> None:
    p = params()
    streams = [grad_stream(p, 20, seed=i) for i in range(3)]

    def final(stream):
        def step(carry, g):
            q, s = carry
            u, s = tx.update(g, s, q)
            return (optax.apply_updates(q, u), s), None

        (q, s), _ = jax.lax.scan(step, (p, tx.init(p)), stream)
        return q, atmom.dof_factors(s)

    batched = jax.jit(jax.vmap(final))(jax.tree.map(lambda *x: jnp.stack(x), *streams))
    f = jax.jit(final)
    for i in range(3):
        row = jax.tree.map(lambda a, i=i: a[i], batched)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6), row,
                     f(streams[i]))


def _parabola():
    target = jnp.asarray([1.0, -1.0, 1.0])
    return jnp.asarray([-1.0, 10.0, 1.0]), lambda p: jnp.sum((p - target) ** 2), target


def _rosenbrock():
    loss = lambda p: (1.0 - p[0]) ** 2 + 100.0 * (p[1] - p[0] ** 2) ** 2
    return jnp.zeros(2), loss, jnp.ones(2)


def _matrix_parabola():
    a = jnp.asarray([[2.0, 0.5], [0.5, 1.0]])
    target = jnp.asarray([[1.0, -2.0, 0.5], [0.0, 3.0, -1.0]])
    return jnp.zeros((2, 3)), lambda x: jnp.sum((a @ x - a @ target) ** 2), target


PROBLEMS = {"parabola": _parabola, "rosenbrock": _rosenbrock, "matrix": _matrix_parabola}


def check_converges(tx, problem: str, steps: int = 10_000) -> None:
    x0, loss, target = PROBLEMS[problem]()

    def step(carry, _):
        x, s = carry
        u, s = tx.update(jax.grad(loss)(x), s, x)
        return (optax.apply_updates(x, u), s), None

    (x, _), _ = jax.jit(lambda x: jax.lax.scan(step, (x, tx.init(x)), None, length=steps))(x0)
    np.testing.assert_allclose(x, target, atol=1e-2)


SAFETY_PARAMS = {"m": jnp.zeros((4, 3)), "v": jnp.zeros((5,)), "s": jnp.zeros(())}
MAGNITUDES = st.sampled_from([0.0, 1e-30, 1e-8, 1.0, 1e4, 1e15, 1e20, 1e30])


@functools.cache
def _safety_run(case: Case):
    tx = case.make(1e-3)

    @jax.jit
    def go(seq):
        def step(s, g):
            _, s = tx.update(g, s, SAFETY_PARAMS)
            return s, None

        return jax.lax.scan(step, tx.init(SAFETY_PARAMS), seq)[0]

    return go


def check_finite_state(case: Case, magnitudes, seed) -> None:
    rng = np.random.default_rng(seed)
    seq = {k: np.stack([m * rng.standard_normal(np.shape(v)) for m in magnitudes]).astype(
        np.float32) for k, v in SAFETY_PARAMS.items()}
    s = _safety_run(case)(seq)
    assert finite_tree(s)
    k = atmom.dof_factors(s)
    assert bool(jnp.all(k > 0)) and bool(jnp.all(jnp.isfinite(k)) or jnp.all(jnp.isinf(k)))
    # The weight sum is floored above 0, so W / (W + w) stays defined after extreme outliers.
    for t_state in atmom.t_momentum_states(s):
        weight_sum = getattr(t_state, "weight_sum", None)
        assert weight_sum is None or bool(jnp.all(weight_sum > 0))


def check_apply_if_finite(tx) -> None:
    guarded = optax.apply_if_finite(tx, max_consecutive_errors=100)
    p = SAFETY_PARAMS
    update = jax.jit(guarded.update)
    g = jax.tree.map(jnp.ones_like, p)
    _, s = update(g, guarded.init(p), p)
    for bad in (jnp.nan, jnp.inf):
        u, after = update({**g, "v": g["v"].at[2].set(bad)}, s, p)
        jax.tree.map(np.testing.assert_array_equal, after.inner_state, s.inner_state)
        assert all(bool(jnp.all(x == 0)) for x in jax.tree.leaves(u))


def check_nan_propagates(tx) -> None:
    p = SAFETY_PARAMS
    g = {**jax.tree.map(jnp.ones_like, p), "s": jnp.asarray(jnp.nan)}
    u, _ = jax.jit(tx.update)(g, tx.init(p), p)
    assert bool(jnp.isnan(u["s"]))


# Float leaves, an int leaf (a counter kept among the params) and an empty leaf.
MIXED_PARAMS = {"w": jnp.arange(6.0).reshape(2, 3) / 10, "count": jnp.zeros((4,), jnp.int32),
                "empty": jnp.zeros((0, 3)), "b": jnp.ones((5,))}
_PASS_THROUGH = ("count", "empty")


def check_int_and_empty_leaves(tx) -> None:
    """An int leaf and an empty leaf pass through: a zero update, the float leaves' steps as
    without them, a finite state of stable dtypes under ``lax.scan``, and the per-leaf statistics
    of the two leaves (dof_factors included) as at init.

    ``optax.adam`` on such a tree updates the int leaf as if it were float, and its state changes
    dtype (int32 -> float32), so a ``lax.scan`` over its steps fails; the zero update is ours
    (atmom.optim._common._live_leaves). The int params are 0 so that the AdamW variants' decay,
    optax's own, adds nothing either."""
    p = MIXED_PARAMS
    floats = {k: v for k, v in p.items() if k not in _PASS_THROUGH}
    stream = grad_stream(floats, 4, seed=7)
    mixed = {**stream, "count": jnp.tile(jnp.asarray([1, -2, 3, 40], jnp.int32), (4, 1)),
             "empty": jnp.zeros((4, 0, 3))}

    def steps(q, gs):
        def step(carry, g):
            q, s = carry
            u, s = tx.update(g, s, q)
            return (optax.apply_updates(q, u), s), u

        return jax.lax.scan(step, (q, tx.init(q)), gs)

    (q, s), u = jax.jit(steps)(p, mixed)
    (q_ref, s_ref), u_ref = jax.jit(steps)(floats, stream)
    assert bool(jnp.all(u["count"] == 0)) and u["empty"].shape == (4, 0, 3)
    assert q["count"].dtype == jnp.int32 and bool(jnp.all(q["count"] == 0))
    for key in floats:
        # Other programs, so XLA may round differently: equal to float32 rounding, not bitwise.
        np.testing.assert_allclose(u[key], u_ref[key], rtol=1e-5, atol=1e-8)
    s0 = tx.init(p)
    for a, b in zip(jax.tree.leaves(s), jax.tree.leaves(s0), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
    assert finite_tree(s)
    k, k0, k_ref = (atmom.dof_factors(x, like=t) for x, t in ((s, p), (s0, p), (s_ref, floats)))
    for key in _PASS_THROUGH:
        np.testing.assert_array_equal(k[key], k0[key])
    for key in floats:
        np.testing.assert_allclose(k[key], k_ref[key], rtol=1e-5)
    for t_state, t_ref in zip(atmom.t_momentum_states(s), atmom.t_momentum_states(s0),
                              strict=True):
        for field in ("weight_sum", "z_mean", "z_var", "bias1", "bias2"):
            if hasattr(t_state, field):
                vec = getattr(t_state, field)
                assert bool(jnp.all(jnp.isfinite(vec))), field
                # Leaves 0 ("b") and 3 ("w") are float; 1 ("count") and 2 ("empty") pass through.
                np.testing.assert_array_equal(vec[1:3], getattr(t_ref, field)[1:3])


# -------------------------------------------------------------------------- robust regression


DIM = 10


def regression_error(tx, key, steps, outlier_frac, outlier_size):
    """||theta - theta*|| after single-sample steps on y = x.w + b + 0.1 noise, where a fraction
    of the targets is shifted by +outlier_size (one-sided gross outliers)."""
    kw, kx, kn, ko = jax.random.split(key, 4)
    w_true = jax.random.normal(kw, (DIM,))
    b_true = jnp.asarray(1.0)
    x = jax.random.normal(kx, (steps, DIM))
    y = x @ w_true + b_true + 0.1 * jax.random.normal(kn, (steps,))
    y = jnp.where(jax.random.uniform(ko, (steps,)) < outlier_frac, y + outlier_size, y)
    loss = lambda p, xi, yi: (xi @ p["w"] + p["b"] - yi) ** 2

    def step(carry, xy):
        p, s = carry
        u, s = tx.update(jax.grad(loss)(p, *xy), s, p)
        return (optax.apply_updates(p, u), s), None

    p0 = {"w": jnp.zeros(DIM), "b": jnp.zeros(())}
    (p, _), _ = jax.lax.scan(step, (p0, tx.init(p0)), (x, y))
    return jnp.sqrt(jnp.sum((p["w"] - w_true) ** 2) + (p["b"] - b_true) ** 2)


def regression_errors(tx, n_seeds=6, steps=2000) -> dict[str, np.ndarray]:
    """Per-seed errors with 10 % of +20 outliers and on clean data (one jit)."""
    keys = jax.random.split(jax.random.PRNGKey(2024), n_seeds)

    @jax.jit
    def both(keys):
        dirty = jax.vmap(lambda k: regression_error(tx, k, steps, 0.1, 20.0))(keys)
        clean = jax.vmap(lambda k: regression_error(tx, k, steps, 0.0, 0.0))(keys)
        return dirty, clean

    dirty, clean = both(keys)
    return {"outliers": np.asarray(dirty), "clean": np.asarray(clean)}


# -------------------------------------------------------------------------- the test functions


def battery_tests(cases: Mapping[str, Case], fast: tuple[str, ...] | None = None,
                  ) -> dict[str, Callable]:
    """Test functions of the battery, each parametrized over ``cases`` (name -> Case).

    ``fast`` names the cases that run in the fast tier (``-m "not slow"``); the others are marked
    ``slow`` and run in the full suite. Choose at least one case per code path of the module
    under test, so that the fast tier still covers it; ``None`` puts every case in the fast tier.
    """
    unknown = sorted(set(fast or ()) - set(cases))
    if unknown:
        raise ValueError(f"fast names cases that do not exist: {unknown}")
    names = [n if fast is None or n in fast else pytest.param(n, marks=pytest.mark.slow)
             for n in sorted(cases)]
    over = pytest.mark.parametrize("name", names)

    @over
    def test_battery_jit_stable(name):
        check_jit_stable(cases[name].make())

    @over
    def test_battery_lax_cond(name):
        check_lax_cond(cases[name].make())

    @over
    @pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
    def test_battery_dtypes(name, dtype):
        check_dtypes(cases[name].make(), dtype)

    @over
    def test_battery_extra_args(name):
        check_extra_args(cases[name].make())

    @over
    def test_battery_inject_hyperparams(name):
        check_inject_hyperparams(cases[name])

    @over
    def test_battery_multisteps_and_dof_factors(name):
        check_multisteps(cases[name].make())

    @over
    def test_battery_map_params(name):
        check_map_params(cases[name].make())

    @over
    def test_battery_abstract_init(name):
        check_abstract_init(cases[name].make())

    @over
    def test_battery_vmap_equals_loop(name):
        check_vmap_equals_loop(cases[name].make())

    @over
    @pytest.mark.parametrize("problem", sorted(PROBLEMS))
    def test_battery_converges(name, problem):
        case = cases[name]
        check_converges(case.make_for_convergence(), problem, case.converge_steps)

    @over
    @settings(max_examples=15, deadline=None)
    @given(magnitudes=st.lists(MAGNITUDES, min_size=6, max_size=6),
           seed=st.integers(0, 2**31 - 1))
    def test_battery_finite_state(name, magnitudes, seed):
        check_finite_state(cases[name], magnitudes, seed)

    @over
    def test_battery_apply_if_finite(name):
        check_apply_if_finite(cases[name].make())

    @over
    def test_battery_nan_propagates(name):
        check_nan_propagates(cases[name].make())

    @over
    def test_battery_int_and_empty_leaves(name):
        check_int_and_empty_leaves(cases[name].make())

    tests = [v for k, v in locals().items() if k.startswith("test_")]
    return {f.__name__: f for f in tests}
