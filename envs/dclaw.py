"""D'Claw valve turning: three 3-DoF fingers turn a three-prong valve from 0 to pi.

ROBEL's DClawTurnFixed task (Ahn et al., "ROBEL: Robotics Benchmarks for Learning with Low-Cost
Robots", CoRL 2019) on ``mjx.Model``/``mjx.Data`` (``dclaw.xml``, which names the source of each
dimension). Each control step holds the action, nine absolute joint-angle targets for the fingers'
position servos, for ``n_substeps`` physics steps of ``mjx.step`` (10 Hz control, as ROBEL).

Observation (27, float32)::

    q (9)  dq (9)  target, cos target, sin target  theta, cos theta, sin theta  dtheta
    success  angle_error

where ``theta`` is the valve angle (unwrapped, rad), ``angle_error = wrap(theta - target)`` in
``[-pi, pi)`` and ``success = |angle_error| < success_tol``. Action (9): finger joint targets
(finger-major: f0 J0 J1 J2, f1 ..., f2 ...), clipped to the actuators' ``ctrlrange``.

``done`` becomes 1 once ``episode_length`` control steps have run (and stays 1), so
``EpisodeWrapper`` with the same length agrees with it. Reaching the target does not end the
episode; a run succeeds if the valve came within tolerance at some step of the budget (the task's
``success_rule``, ``"ever"``: the paper's "capable of bringing the object's position within the
range"), and ``success`` at the last step tells whether it stayed there.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State
from mujoco import mjx

from envs.mjx_env import MjxTaskEnv, check_impl, check_number, check_positive_int, nonfinite

XML_PATH = Path(__file__).with_name("dclaw.xml")

# ROBEL DClawTurnFixed reset pose, per finger (J0, J1, J2): fingers splayed outward, clear of the
# valve's prongs.
RESET_POSE = (0.0, -math.pi / 3, math.pi / 3)
N_FINGERS = 3
N_JOINTS = 9
OBS_SIZE = 27


@dataclasses.dataclass(frozen=True)
class DClawConfig:
    """Task configuration; every field is a keyword of ``DClawTurn``.

    Attributes:
      episode_length: control steps per episode (the operators' budget).
      n_substeps: physics steps (of the XML's 10 ms timestep) per control step.
      target: valve angle to reach, rad (ROBEL DClawTurnFixed: pi).
      target_range: each episode's target is ``target + U(-target_range, target_range)`` (0:
        the fixed target; ROBEL's DClawTurnRandom draws it too), rad in [0, pi].
      success_tol: success when ``|wrap(theta - target)| < success_tol``, rad.
      randomize: False starts every episode exactly at the reset pose, valve at 0, nominal
        damping; True applies the three perturbations below.
      finger_noise: uniform noise on each finger joint's reset angle, +- rad.
      valve_noise: uniform noise on the valve's initial angle, +- rad.
      damping_noise: the valve's damping is scaled by U(1 - x, 1 + x), x < 1.
      impl: MJX implementation, "jax" (any backend) or "warp" (MuJoCo Warp; see ``envs.mjx_env``).
      naconmax: with "warp", contacts for the whole vmapped batch.
      njmax: with "warp", constraint rows per env (None: as many as the JAX physics allocates).
    """

    episode_length: int = 200
    n_substeps: int = 10
    target: float = math.pi
    target_range: float = 0.0
    success_tol: float = 0.1
    randomize: bool = True
    finger_noise: float = 0.05
    valve_noise: float = 0.15
    damping_noise: float = 0.2
    impl: str = "jax"
    naconmax: int | None = None
    njmax: int | None = None

    def __post_init__(self):
        for name in ("episode_length", "n_substeps"):
            check_positive_int(name, getattr(self, name))
        if not isinstance(self.randomize, bool):
            raise ValueError(f"randomize must be a bool, got {self.randomize!r}")
        for name in ("target", "target_range", "success_tol", "finger_noise", "valve_noise",
                     "damping_noise"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
        # One turn either way is every distinct target; reset noise beyond these bounds is no
        # perturbation of the reset pose any more (fingers into the valve, the valve half a turn).
        check_number("target", self.target, -2 * math.pi, 2 * math.pi)
        check_number("target_range", self.target_range, 0.0, math.pi)
        check_number("finger_noise", self.finger_noise, 0.0, 0.5)
        check_number("valve_noise", self.valve_noise, 0.0, math.pi)
        if not 0 < self.success_tol < math.pi:
            raise ValueError(f"success_tol must be in (0, pi), got {self.success_tol!r}")
        for name in ("finger_noise", "valve_noise"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 <= self.damping_noise < 1:
            raise ValueError(f"damping_noise must be in [0, 1), got {self.damping_noise!r}")
        check_impl(self.impl, self.naconmax, self.njmax)


def make_config(**kwargs) -> DClawConfig:
    """``DClawConfig(**kwargs)`` with a one-line error naming unknown keywords."""
    known = {f.name for f in dataclasses.fields(DClawConfig)}
    unknown = sorted(set(kwargs) - known)
    if unknown:
        raise ValueError(f"unknown dclaw config keys {unknown}; known: {sorted(known)}")
    return DClawConfig(**kwargs)


def wrap_angle(x: jax.Array) -> jax.Array:
    """``x`` wrapped to ``[-pi, pi)``."""
    return jnp.mod(x + jnp.pi, 2 * jnp.pi) - jnp.pi


def angle_error(theta: jax.Array, target) -> jax.Array:
    """Signed shortest angle from ``target`` to ``theta``, in ``[-pi, pi)``."""
    return wrap_angle(theta - target)


def is_success(theta: jax.Array, target, tol) -> jax.Array:
    """1.0 where the valve is within ``tol`` of ``target`` (modulo 2 pi), else 0.0."""
    return (jnp.abs(angle_error(theta, target)) < tol).astype(jnp.float32)


class DClawTurn(MjxTaskEnv):
    """Brax environment of D'Claw valve turning on ``mjx.Model``/``mjx.Data``.

    ``state.info``: ``valve_angle``, ``valve_vel``, ``target`` (rad), ``tip_pos`` (3, 3: the
    fingertips' cap centres, world frame), ``valve_damping`` (this episode's), ``step`` (int32
    control steps taken) and ``rng``. ``state.metrics``: ``success``, ``valve_angle``,
    ``angle_error`` (signed), ``abs_angle_error``, ``valve_vel``, ``nonfinite`` (1.0 once the
    physics holds a NaN or infinity, e.g. after a NaN action).
    """

    task_name = "dclaw_turn"

    def __init__(self, **config):
        super().__init__(make_config(**config), mujoco.MjModel.from_xml_path(str(XML_PATH)))
        m = self._mj_model
        if m.nu != N_JOINTS or m.nq != N_JOINTS + 1:
            raise ValueError(f"{XML_PATH.name} must have 9 finger actuators and a valve joint")
        self._valve_qpos = int(m.jnt_qposadr[m.joint("valve").id])
        self._valve_dof = int(m.jnt_dofadr[m.joint("valve").id])
        self._tip_sites = jnp.asarray([m.site(f"f{i}_tip").id for i in range(N_FINGERS)])
        self._valve_damping = float(m.dof_damping[self._valve_dof])

    @classmethod
    def bounds(cls) -> tuple[np.ndarray, np.ndarray]:
        """``(action, observation)`` bounds, (n, 2) each (the registry's task facts): the
        actuators' ``ctrlrange``; cosines and sines in [-1, 1], the success flag in [0, 1], the
        angle error in [-pi, pi]; angles, the target and velocities unbounded (MuJoCo's joint
        limits are soft: a finger can pass them by a little)."""
        free, unit = (-np.inf, np.inf), (-1.0, 1.0)
        valve = [free, unit, unit, free, unit, unit, free, (0.0, 1.0), (-math.pi, math.pi)]
        ctrl = mujoco.MjModel.from_xml_path(str(XML_PATH)).actuator_ctrlrange.copy()
        return ctrl, np.array([free] * 2 * N_JOINTS + valve)

    # --- properties -----------------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return OBS_SIZE

    @property
    def action_size(self) -> int:
        return N_JOINTS

    # --- API ------------------------------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        cfg = self._config
        rng, k_q, k_v, k_d = jax.random.split(rng, 4)
        fingers = jnp.tile(jnp.asarray(RESET_POSE, jnp.float32), N_FINGERS)
        valve = jnp.float32(0.0)
        damping = jnp.float32(self._valve_damping)
        if cfg.randomize:
            fingers = fingers + cfg.finger_noise * jax.random.uniform(
                k_q, (N_JOINTS,), minval=-1.0, maxval=1.0)
            fingers = jnp.clip(fingers, self._ctrl_lo, self._ctrl_hi)
            valve = cfg.valve_noise * jax.random.uniform(k_v, (), minval=-1.0, maxval=1.0)
            damping = damping * (1.0 + cfg.damping_noise * jax.random.uniform(
                k_d, (), minval=-1.0, maxval=1.0))
        target = jnp.float32(cfg.target)
        if cfg.target_range > 0:  # a key of its own: the fixed-target resets stay as they were
            target = target + cfg.target_range * jax.random.uniform(
                jax.random.fold_in(k_d, 1), (), minval=-1.0, maxval=1.0)
        qpos = jnp.zeros(N_JOINTS + 1, jnp.float32).at[:N_JOINTS].set(fingers)
        qpos = qpos.at[self._valve_qpos].set(valve)
        data = self._make_data()
        data = data.replace(qpos=qpos, ctrl=fingers)
        data = mjx.forward(self._mjx_model, data)
        info = {
            "valve_angle": data.qpos[self._valve_qpos],
            "valve_vel": data.qvel[self._valve_dof],
            "target": target,
            "tip_pos": data.site_xpos[self._tip_sites],
            "valve_damping": damping,
            "step": jnp.zeros((), jnp.int32),
            "rng": rng,
        }
        metrics = self._metrics(data, target)
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=data, obs=self._obs(data, target),
                     reward=self._reward(metrics),
                     done=zero, metrics=metrics, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.asarray(action)
        if action.shape != (N_JOINTS,):
            raise ValueError(f"dclaw action must have shape (9,), got {action.shape} "
                             "(vmap the env for batches)")
        ctrl = jnp.clip(action.astype(jnp.float32), self._ctrl_lo, self._ctrl_hi)
        # The episode's valve damping lives in info, so one compiled step serves every episode.
        model = self._mjx_model.replace(
            dof_damping=self._mjx_model.dof_damping.at[self._valve_dof].set(
                state.info["valve_damping"]))
        data = state.pipeline_state.replace(ctrl=ctrl)
        data = jax.lax.fori_loop(0, self._config.n_substeps, lambda _, d: mjx.step(model, d), data)
        step = state.info["step"] + 1
        metrics = self._metrics(data, state.info["target"])
        info = dict(state.info, valve_angle=data.qpos[self._valve_qpos],
                    valve_vel=data.qvel[self._valve_dof],
                    tip_pos=data.site_xpos[self._tip_sites], step=step)
        done = (step >= self._config.episode_length).astype(jnp.float32)
        return state.replace(pipeline_state=data, obs=self._obs(data, state.info["target"]),
                             reward=self._reward(metrics), done=jnp.maximum(done, state.done),
                             metrics=metrics, info=info)

    # --- helpers --------------------------------------------------------------------------------
    def _obs(self, data: mjx.Data, target: jax.Array) -> jax.Array:
        cfg = self._config
        theta = data.qpos[self._valve_qpos]
        err = angle_error(theta, target)
        return jnp.concatenate([
            data.qpos[:N_JOINTS], data.qvel[:N_JOINTS],
            jnp.stack([target, jnp.cos(target), jnp.sin(target),
                       theta, jnp.cos(theta), jnp.sin(theta), data.qvel[self._valve_dof],
                       is_success(theta, target, cfg.success_tol), err]),
        ]).astype(jnp.float32)

    def _metrics(self, data: mjx.Data, target: jax.Array) -> dict[str, jax.Array]:
        theta = data.qpos[self._valve_qpos]
        err = angle_error(theta, target)
        return {
            "success": is_success(theta, target, self._config.success_tol),
            "valve_angle": theta,
            "angle_error": err,
            "abs_angle_error": jnp.abs(err),
            "valve_vel": data.qvel[self._valve_dof],
            "nonfinite": nonfinite(data),
        }

    def _reward(self, metrics: dict[str, jax.Array]) -> jax.Array:
        # Dense progress term plus the success indicator (ROBEL's turn reward has the same shape).
        return (metrics["success"] - metrics["abs_angle_error"] / jnp.pi).astype(jnp.float32)
