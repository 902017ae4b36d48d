"""qbchain pick-and-drop: a 4-DoF chain of qbmove cubes picks a soft cube and drops it in a box.

The arm is a Yaw-Pitch-Pitch chain ending in a fourth cube whose shaft swings one finger against a
fixed one (``qbchain.xml``). Each control step holds the action, four absolute joint-angle targets
for the position actuators, for ``n_substeps`` physics steps of ``mjx.step``.

Observation (12, float32): joint angles ``q`` (4), joint velocities ``dq`` (4), actuator efforts
``tau`` (4, MuJoCo's ``actuator_force``) -- what the qbmove's encoders and current sensors give.
Action (4): desired joint angles, clipped to the actuators' ``ctrlrange``.

Success: the cube's centre lies within the box's inner footprint, below its rim, and the cube moves
slower than ``success_max_speed``. ``done`` becomes 1 once ``episode_length`` control steps have run
(and stays 1; the physics keeps stepping if asked to), so ``EpisodeWrapper`` with the same length
agrees with it.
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

XML_PATH = Path(__file__).with_name("qbchain.xml")

# Arm pose at reset: fingers open, hand above the table away from the cube region.
HOME_QPOS = (0.0, -1.7, 1.75, -0.45)
# Reset noise is a perturbation of the home pose; larger angles start the arm in the table.
MAX_JOINT_NOISE = 0.5
# The box is static in the XML; these mirror its geometry (inner half-width, rim height).
BOX_INNER_HALF = 0.05
BOX_RIM = 0.05
CUBE_HALF = 0.0175


@dataclasses.dataclass(frozen=True)
class QbChainConfig:
    """Task configuration; every field is a keyword of ``QbChainPickDrop``.

    Attributes:
      episode_length: control steps per episode (the operators' budget).
      n_substeps: physics steps (of the XML's 5 ms timestep) per control step.
      randomize: False puts the cube at ``nominal_cube_xy`` and the arm exactly at home.
      cube_radius_range: (min, max) distance of the cube from the arm's yaw axis, m.
      cube_angle_range: (min, max) azimuth of the cube about the yaw axis, rad (0 = +x).
      cube_yaw_range: the cube's own rotation about z is uniform in +-this, rad.
      joint_noise: uniform noise on the arm's home angles at reset, rad.
      nominal_cube_xy: cube position without randomization, m.
      success_max_speed: the cube counts as resting below this speed, m/s.
      impl: MJX implementation, "jax" (any backend) or "warp" (MuJoCo Warp; see ``envs.mjx_env``).
      naconmax: with "warp", contacts for the whole vmapped batch (about 16 per env suffice).
      njmax: with "warp", constraint rows per env (None: as many as the JAX physics allocates).
    """

    episode_length: int = 40
    n_substeps: int = 20
    randomize: bool = True
    cube_radius_range: tuple[float, float] = (0.18, 0.25)
    cube_angle_range: tuple[float, float] = (-0.6, 0.6)
    cube_yaw_range: float = 0.3
    joint_noise: float = 0.05
    nominal_cube_xy: tuple[float, float] = (0.215, 0.0)
    success_max_speed: float = 0.05
    impl: str = "jax"
    naconmax: int | None = None
    njmax: int | None = None

    def __post_init__(self):
        # bool is an int to Python: True steps would pass for 1.
        check_positive_int("episode_length", self.episode_length)
        check_positive_int("n_substeps", self.n_substeps)
        if not isinstance(self.randomize, bool):
            raise ValueError(f"randomize must be a bool, got {self.randomize!r}")
        for name in ("cube_radius_range", "cube_angle_range"):
            lo, hi = _pair(name, getattr(self, name))
            object.__setattr__(self, name, (lo, hi))
        lo, hi = self.cube_radius_range
        # Outside this band the analytic workspace of the arm (and the table edge) is left.
        if not 0.12 <= lo <= hi <= 0.28:
            raise ValueError(f"cube_radius_range must lie within [0.12, 0.28] m, got {(lo, hi)}")
        lo, hi = self.cube_angle_range
        if not -1.0 <= lo <= hi <= 1.0:
            raise ValueError(f"cube_angle_range must lie within [-1, 1] rad, got {(lo, hi)}")
        check_number("cube_yaw_range", self.cube_yaw_range, 0.0, math.pi)
        check_number("joint_noise", self.joint_noise, 0.0, MAX_JOINT_NOISE)
        check_number("success_max_speed", self.success_max_speed, 0.0, 10.0)
        if self.success_max_speed == 0:
            raise ValueError("success_max_speed must be > 0")
        x, y = _pair("nominal_cube_xy", self.nominal_cube_xy, ordered=False)
        # The same band as the randomized placement: elsewhere the cube is off the table or out
        # of the arm's reach.
        radius, angle = math.hypot(x, y), math.atan2(y, x)
        if not (0.12 <= radius <= 0.28 and -1.0 <= angle <= 1.0):
            raise ValueError(
                f"nominal_cube_xy must lie 0.12-0.28 m from the yaw axis within +-1 rad of +x, "
                f"got {(x, y)}"
            )
        object.__setattr__(self, "nominal_cube_xy", (x, y))
        check_impl(self.impl, self.naconmax, self.njmax)


def _pair(name, value, ordered=True) -> tuple[float, float]:
    if isinstance(value, str | bytes) or any(isinstance(v, bool) for v in _iter_or_empty(value)):
        raise ValueError(f"{name} must be a pair of numbers, got {value!r}")
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair of numbers, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or (ordered and lo > hi):
        raise ValueError(f"{name} must be a finite (low, high) pair, got {value!r}")
    return lo, hi


def _iter_or_empty(value):
    try:
        return list(value)
    except TypeError:
        return []


def make_config(**kwargs) -> QbChainConfig:
    """``QbChainConfig(**kwargs)`` with a one-line error naming unknown keywords."""
    known = {f.name for f in dataclasses.fields(QbChainConfig)}
    unknown = sorted(set(kwargs) - known)
    if unknown:
        raise ValueError(f"unknown qbchain config keys {unknown}; known: {sorted(known)}")
    return QbChainConfig(**kwargs)


def success_from_data(data: mjx.Data, obj_body: int, box_pos: jax.Array, max_speed) -> jax.Array:
    """1.0 where the cube rests inside the box (centre in footprint, below rim, slow), else 0.0."""
    pos = data.xpos[obj_body]
    # The free joint's qvel starts with the linear velocity of the body's origin in world axes.
    speed = jnp.linalg.norm(data.qvel[4:7])
    inside = jnp.all(jnp.abs(pos[:2] - box_pos[:2]) < BOX_INNER_HALF)
    low = pos[2] < box_pos[2] + BOX_RIM
    return (inside & low & (speed < max_speed)).astype(jnp.float32)


class QbChainPickDrop(MjxTaskEnv):
    """Brax environment of the qbchain pick-and-drop task on ``mjx.Model``/``mjx.Data``.

    ``state.info``: ``cube_pos`` (3), ``cube_vel`` (3, linear), ``box_pos`` (3), ``grasp_pos``
    (3, the point between the fingers), ``step`` (int32 control steps taken) and ``rng``.
    ``state.metrics``: ``success``, ``cube_height``, ``cube_box_dist`` (horizontal),
    ``cube_grasp_dist``, ``gripper_opening`` (finger angle; larger = more closed), ``nonfinite``
    (1.0 once the physics holds a NaN or infinity, e.g. after a NaN action).
    """

    task_name = "qbchain_pick_drop"

    def __init__(self, **config):
        super().__init__(make_config(**config), mujoco.MjModel.from_xml_path(str(XML_PATH)))
        m = self._mj_model
        self._obj_body = m.body("object").id
        self._grasp_site = m.site("grasp").id
        self._obj_qpos = int(m.jnt_qposadr[m.joint("object").id])
        self._box_pos = jnp.asarray(m.body("box").pos, jnp.float32)

    @classmethod
    def bounds(cls) -> tuple[np.ndarray, np.ndarray]:
        """``(action, observation)`` bounds, (n, 2) each (the registry's task facts): the
        actuators' ``ctrlrange``; efforts within their ``forcerange`` (MuJoCo clamps them to
        it), angles and velocities unbounded (MuJoCo's joint limits are soft: a state can pass
        them by a little)."""
        m = mujoco.MjModel.from_xml_path(str(XML_PATH))
        free = np.tile([-np.inf, np.inf], (8, 1))
        effort = np.where(m.actuator_forcelimited[:, None], m.actuator_forcerange, free[:4])
        return m.actuator_ctrlrange.copy(), np.concatenate([free, effort])

    # --- properties -----------------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return 12

    @property
    def action_size(self) -> int:
        return 4

    @property
    def grasp_site(self) -> int:
        return self._grasp_site

    # --- API ------------------------------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        cfg = self._config
        rng, k_q, k_r, k_a, k_yaw = jax.random.split(rng, 5)
        home = jnp.asarray(HOME_QPOS, jnp.float32)
        if cfg.randomize:
            noise = jax.random.uniform(k_q, (4,), minval=-1.0, maxval=1.0) * cfg.joint_noise
            arm = home + noise.at[3].set(0.0)
            radius = jax.random.uniform(k_r, (), minval=cfg.cube_radius_range[0],
                                        maxval=cfg.cube_radius_range[1])
            angle = jax.random.uniform(k_a, (), minval=cfg.cube_angle_range[0],
                                       maxval=cfg.cube_angle_range[1])
            xy = radius * jnp.array([jnp.cos(angle), jnp.sin(angle)])
            yaw = jax.random.uniform(k_yaw, (), minval=-1.0, maxval=1.0) * cfg.cube_yaw_range
        else:
            arm, xy, yaw = home, jnp.asarray(cfg.nominal_cube_xy, jnp.float32), jnp.float32(0.0)
        quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        # Start a hair above the table so the first contact is a gentle settle, not a penetration.
        cube = jnp.concatenate([xy, jnp.array([CUBE_HALF + 0.0005]), quat])
        qpos = jnp.concatenate([arm, cube])
        data = self._make_data()
        data = data.replace(qpos=qpos, ctrl=arm)
        data = mjx.forward(self._mjx_model, data)
        info = {
            "cube_pos": data.xpos[self._obj_body],
            "cube_vel": data.qvel[4:7],
            "box_pos": self._box_pos,
            "grasp_pos": data.site_xpos[self._grasp_site],
            "step": jnp.zeros((), jnp.int32),
            "rng": rng,
        }
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=data, obs=self._obs(data), reward=zero, done=zero,
                     metrics=self._metrics(data), info=info)

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.asarray(action)
        if action.shape != (4,):
            raise ValueError(f"qbchain action must have shape (4,), got {action.shape} "
                             "(vmap the env for batches)")
        ctrl = jnp.clip(action.astype(jnp.float32), self._ctrl_lo, self._ctrl_hi)
        data = state.pipeline_state.replace(ctrl=ctrl)
        data = jax.lax.fori_loop(
            0, self._config.n_substeps, lambda _, d: mjx.step(self._mjx_model, d), data)
        step = state.info["step"] + 1
        metrics = self._metrics(data)
        info = dict(state.info, cube_pos=data.xpos[self._obj_body], cube_vel=data.qvel[4:7],
                    grasp_pos=data.site_xpos[self._grasp_site], step=step)
        done = (step >= self._config.episode_length).astype(jnp.float32)
        return state.replace(pipeline_state=data, obs=self._obs(data), reward=metrics["success"],
                             done=jnp.maximum(done, state.done), metrics=metrics, info=info)

    # --- helpers --------------------------------------------------------------------------------
    def _obs(self, data: mjx.Data) -> jax.Array:
        return jnp.concatenate(
            [data.qpos[:4], data.qvel[:4], data.actuator_force[:4]]).astype(jnp.float32)

    def _metrics(self, data: mjx.Data) -> dict[str, jax.Array]:
        cube = data.xpos[self._obj_body]
        grasp = data.site_xpos[self._grasp_site]
        return {
            "success": success_from_data(data, self._obj_body, self._box_pos,
                                         self._config.success_max_speed),
            "cube_height": cube[2],
            "cube_box_dist": jnp.linalg.norm(cube[:2] - self._box_pos[:2]),
            "cube_grasp_dist": jnp.linalg.norm(cube - grasp),
            "gripper_opening": data.qpos[3],
            "nonfinite": nonfinite(data),
        }
