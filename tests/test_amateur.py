"""The amateur wrapper's statistics, on a toy point-reaching task and operator defined here.

The toy is a test fixture only: a point at ``pos`` is sent an absolute target (the action) each
step and a scripted reacher moves it toward ``goal`` in steps of at most ``_STEP``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.operators.amateur import Amateur, AmateurConfig

_LO, _HI = -1.0, 1.0
_STEP = 0.08
_BUDGET = 80
_N = 96


class ToyState(NamedTuple):
    pos: jax.Array
    goal: jax.Array


class ToyOpState(NamedTuple):
    phase: jax.Array
    miss_grasp: jax.Array


class ToyReacher:
    """Fixture operator: heads for the goal; with ``miss_grasp`` it first goes to a wrong spot."""

    def init(self, rng, env_state):
        del rng, env_state
        return ToyOpState(phase=jnp.int32(0), miss_grasp=jnp.bool_(False))

    def act(self, op_state, env_state, rng):
        del rng
        decoy = env_state.goal * jnp.array([1.0, -1.0])
        target = jnp.where(op_state.miss_grasp, decoy, env_state.goal)
        delta = target - env_state.pos
        action = env_state.pos + jnp.clip(delta, -_STEP, _STEP)
        arrived = jnp.linalg.norm(delta) < 1e-3
        miss = op_state.miss_grasp & ~arrived
        phase = jnp.where(jnp.linalg.norm(env_state.goal - env_state.pos) < 0.05, 1, 0)
        return action, ToyOpState(phase.astype(jnp.int32), miss), op_state.miss_grasp


def _toy_reset(key):
    goal = jax.random.uniform(key, (2,), minval=0.4, maxval=0.9)
    return ToyState(pos=jnp.zeros(2), goal=goal)


def _success(s: ToyState):
    return jnp.linalg.norm(s.goal - s.pos) < 0.05


def _rollout_fn(op, per_episode_skill: bool = False):
    def rollout(key, *skill):
        k_reset, k_init, k_run = jax.random.split(key, 3)
        s0 = _toy_reset(k_reset)
        op0 = op.init(k_init, s0, skill=skill[0]) if per_episode_skill else op.init(k_init, s0)

        def step(carry, k):
            s, o = carry
            a, o, dev = op.act(o, s, k)
            s = ToyState(pos=a, goal=s.goal)
            return (s, o), (a, dev, _success(s), o.mode if hasattr(o, "mode") else 0)

        (_, o_end), out = jax.lax.scan(step, (s0, op0), jax.random.split(k_run, _BUDGET))
        return out, op0.miss_grasp

    return jax.jit(jax.vmap(rollout))


CTRL = np.array([[_LO, _HI], [_LO, _HI]], np.float32)
SKILLS = (0.0, 0.3, 1.0)


@pytest.fixture(scope="module")
def runs():
    keys = jax.random.split(jax.random.key(0), _N)
    expert = jax.tree.map(np.asarray, _rollout_fn(ToyReacher())(keys))
    # One compiled rollout for all skills (skill is a per-episode input; the config's is unused).
    op = Amateur(ToyReacher(), AmateurConfig(), ctrl_range=CTRL)
    skills = jnp.repeat(jnp.asarray(SKILLS, jnp.float32), _N)
    out = _rollout_fn(op, per_episode_skill=True)(jnp.tile(keys, len(SKILLS)), skills)
    out = jax.tree.map(np.asarray, out)
    amateur = {
        s: jax.tree.map(lambda x, i=i: x[i * _N : (i + 1) * _N], out) for i, s in enumerate(SKILLS)
    }
    return expert, amateur


def _run_lengths(flags: np.ndarray) -> list[int]:
    lengths = []
    for row in flags:
        n = 0
        for f in row:
            if f:
                n += 1
            elif n:
                lengths.append(n)
                n = 0
        if n:
            lengths.append(n)
    return lengths


@pytest.mark.slow
def test_skill_zero_is_the_expert(runs):
    (exp_out, _), amateur = runs
    (am_out, miss) = amateur[0.0]
    np.testing.assert_allclose(am_out[0], exp_out[0], atol=1e-6)
    assert not am_out[1].any() and not miss.any()


def test_deviation_rate_grows_with_skill(runs):
    _, amateur = runs
    rates = [amateur[s][0][1].mean() for s in SKILLS]
    assert rates[0] == 0.0
    assert rates[0] < rates[1] < rates[2]
    # Partially optimal: even the worst amateur acts like the expert most of the time.
    assert 0.05 < rates[1] and rates[2] < 0.75


def test_actions_stay_in_range(runs):
    _, amateur = runs
    for s in SKILLS:
        actions = amateur[s][0][0]
        assert np.isfinite(actions).all()
        assert actions.min() >= _LO and actions.max() <= _HI


def test_deviations_come_in_bursts(runs):
    _, amateur = runs
    (_, _, _, mode), _ = amateur[0.3]
    # Own deviations (mode != 0) come in runs of burst_min..burst_max steps, not single steps.
    lengths = _run_lengths(mode != 0)
    cfg = AmateurConfig()
    assert len(lengths) > 50
    assert np.mean(lengths) >= cfg.burst_min
    assert max(lengths) >= cfg.burst_max
    # Each behaviour appears.
    assert set(np.unique(mode)) == {0, 1, 2, 3, 4, 5}


def test_episodes_vary(runs):
    _, amateur = runs
    per_episode = amateur[1.0][0][1].mean(axis=1)
    assert per_episode.std() > 0.05


def test_miss_grasp_rate(runs):
    _, amateur = runs
    cfg = AmateurConfig()
    for s in (0.3, 1.0):
        rate = amateur[s][1].mean()
        want = s * cfg.miss_grasp_prob
        assert abs(rate - want) < 4 * np.sqrt(want * (1 - want) / _N) + 1e-9


def test_amateur_still_mostly_succeeds_but_slower(runs):
    (exp_out, _), amateur = runs
    exp_success = exp_out[2]
    am_success = amateur[1.0][0][2]
    assert exp_success.any(axis=1).all()
    assert am_success.any(axis=1).mean() > 0.8
    first = lambda s: np.where(s.any(axis=1), s.argmax(axis=1), _BUDGET)
    assert first(am_success).mean() > first(exp_success).mean() + 2


@pytest.mark.slow
def test_deterministic_by_key():
    op = Amateur(ToyReacher(), AmateurConfig(skill=0.5), ctrl_range=CTRL)
    fn = _rollout_fn(op)
    keys = jax.random.split(jax.random.key(7), 4)
    a, b = fn(keys), fn(keys)
    np.testing.assert_array_equal(np.asarray(a[0][0]), np.asarray(b[0][0]))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"skill": 1.5}, "skill must be in"),
        ({"noise_rate": -0.1}, "noise_rate must be in"),
        ({"burst_min": 5, "burst_max": 3}, "burst_min <= burst_max"),
        ({"noise_dof": 0.0}, "noise_dof must be > 0"),
        ({"miss_grasp_prob": 2.0}, "miss_grasp_prob"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AmateurConfig(**kwargs)


def test_bad_ctrl_range_and_missing_env():
    with pytest.raises(ValueError, match="low < high"):
        Amateur(ToyReacher(), ctrl_range=[[1.0, -1.0]])
    with pytest.raises(ValueError, match="cannot find the action range"):
        Amateur(ToyReacher())


@pytest.mark.slow
def test_traced_skill_zero_is_the_expert():
    """Per-episode skill passed at init (traced): skill 0 rows match the bare expert exactly."""
    op = Amateur(ToyReacher(), AmateurConfig(skill=1.0), ctrl_range=CTRL)
    reacher = ToyReacher()

    def rollout(key, skill):
        s = _toy_reset(key)
        o = op.init(key, s, skill=skill)
        e = reacher.init(key, s)

        def step(carry, k):
            s, o, e = carry
            a, o, dev = op.act(o, s, k)
            a_exp, e, _ = reacher.act(e, s, k)
            return (ToyState(pos=a, goal=s.goal), o, e), (a, a_exp, dev)

        return jax.lax.scan(step, (s, o, e), jax.random.split(key, 30))[1]

    keys = jax.random.split(jax.random.key(3), 8)
    skills = jnp.array([0.0, 1.0] * 4)
    a, a_exp, dev = jax.jit(jax.vmap(rollout))(keys, skills)
    np.testing.assert_allclose(a[0::2], a_exp[0::2], atol=1e-6)
    assert not dev[0::2].any() and dev[1::2].any()
