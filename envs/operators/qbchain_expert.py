"""Scripted expert for qbchain pick-and-drop: reach, descend, close, lift, carry, open.

A closed-loop state machine: every step it re-reads the cube and the point between the fingers
from ``env_state.info`` and re-plans, so perturbed actions (the amateur wrapper) only delay it.
Positions become joint targets by an analytic inverse kinematics -- yaw ``atan2(y, x)``, then a
planar two-link solve for the two pitch joints -- whose link lengths are read from MuJoCo's own
forward kinematics of the model at the zero pose (tests check it against ``mjx.kinematics``).

Position actuators sag under gravity (stiffness ``kp``), so the arm targets carry a feed-forward
offset ``qfrc_bias / kp``, the torque the actuator must add to hold the pose:

    ctrl = q_ik + b(q, dq) / kp,

where ``b`` is MuJoCo's bias force (gravity and Coriolis) at the current state.

Phases and their exits (one transition per step, the action comes from the new phase):

    REACH    above the cube, open          -> DESCEND  when within 1.2 cm horizontally
    DESCEND  down to the cube, open        -> CLOSE    when within 8 mm (or after 4 steps)
    CLOSE    hold, close the finger        -> LIFT     after 2 steps
    LIFT     straight up, closed           -> CARRY    when up and the cube came along,
                                           -> REACH    when up without it (re-grasp)
    CARRY    cube above the box, closed    -> RELEASE  when over the box and slow; REACH if dropped
    RELEASE  open                          -> DONE     after 2 steps
    DONE     stay open above the box       -> REACH    if the cube is not in the box after all

``miss_grasp`` makes the first descent land 5 cm beside the cube (tangentially), so the close
grips air; the failed lift is detected like any other miss and clears the flag. Those steps are
flagged ``deviation=True``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.operators.report import expert_cli

REACH, DESCEND, CLOSE, LIFT, CARRY, RELEASE, DONE = range(7)
PHASE_NAMES = ("reach", "descend", "close", "lift", "carry", "release", "done")

FINGER_OPEN = -0.45
FINGER_CLOSED = 0.6
APPROACH_HEIGHT = 0.06  # above the cube centre, m
CARRY_HEIGHT = 0.13  # grasp point height while carrying, clears the 5 cm rim with the cube below
GRASP_DEPTH = 0.002  # grasp point this far above the cube centre
MISS_OFFSET = 0.05  # tangential offset of a botched grasp, m
HELD_DIST = 0.03  # cube centre within this of the grasp point = held


class QbChainExpertState(NamedTuple):
    phase: jax.Array  # int32
    miss_grasp: jax.Array  # bool: the next grasp is botched on purpose
    timer: jax.Array  # int32 steps spent in the current phase


class ArmGeometry(NamedTuple):
    """Planar chain read off the model: shoulder (r, z), upper-arm length, effective forearm."""

    shoulder_r: float
    shoulder_z: float
    upper: float
    fore: float
    fore_angle: float  # downward angle of elbow -> grasp point at q3 = 0, rad


def arm_geometry(mj_model: mujoco.MjModel) -> ArmGeometry:
    """Link lengths from MuJoCo's kinematics at the zero pose (all pitch frames aligned)."""
    data = mujoco.MjData(mj_model)
    data.qpos[:] = mj_model.qpos0
    data.qpos[:4] = 0.0
    mujoco.mj_kinematics(mj_model, data)
    s = data.xpos[mj_model.body("upper").id]
    e = data.xpos[mj_model.body("fore").id]
    g = data.site_xpos[mj_model.site("grasp").id]
    if abs(s[1]) > 1e-9 or abs(e[1]) > 1e-9 or abs(g[1]) > 1e-9:
        raise ValueError("arm_geometry assumes the arm lies in the x-z plane at the zero pose")
    v = g - e
    return ArmGeometry(
        shoulder_r=float(s[0]), shoulder_z=float(s[2]), upper=float(np.hypot(*(e - s)[[0, 2]])),
        fore=float(np.hypot(v[0], v[2])), fore_angle=float(np.arctan2(-v[2], v[0])))


def inverse_kinematics(geom: ArmGeometry, target: jax.Array) -> jax.Array:
    """Joint angles (yaw, pitch2, pitch3) putting the grasp point at ``target``, elbow up.

    Unreachable targets are projected onto the reachable annulus (the cosine is clipped).
    """
    yaw = jnp.arctan2(target[1], target[0])
    x = jnp.hypot(target[0], target[1]) - geom.shoulder_r
    y = geom.shoulder_z - target[2]  # downward
    l1, l2 = geom.upper, geom.fore
    c = (x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    t2 = jnp.arccos(jnp.clip(c, -1.0, 1.0))
    t1 = jnp.arctan2(y, x) - jnp.arctan2(l2 * jnp.sin(t2), l1 + l2 * jnp.cos(t2))
    return jnp.stack([yaw, t1, t2 - geom.fore_angle])


def forward_kinematics(geom: ArmGeometry, q: jax.Array) -> jax.Array:
    """Grasp point of the planar model for joint angles ``q[:3]`` (the inverse of the above)."""
    r = geom.shoulder_r + geom.upper * jnp.cos(q[1]) + geom.fore * jnp.cos(
        q[1] + q[2] + geom.fore_angle)
    z = geom.shoulder_z - geom.upper * jnp.sin(q[1]) - geom.fore * jnp.sin(
        q[1] + q[2] + geom.fore_angle)
    return jnp.stack([r * jnp.cos(q[0]), r * jnp.sin(q[0]), z])


class QbChainExpert:
    """Scripted closed-loop expert for ``QbChainPickDrop`` (the operator protocol)."""

    def __init__(self, env):
        self._env = env
        m = env.mj_model
        self._geom = arm_geometry(m)
        self._kp = jnp.asarray(m.actuator_gainprm[:3, 0], jnp.float32)
        self._lo, self._hi = env.ctrl_range

    @property
    def env(self):
        """The task this expert operates (the amateur wrapper reads its action range here)."""
        return self._env

    @property
    def geometry(self) -> ArmGeometry:
        return self._geom

    def init(self, rng: jax.Array, env_state) -> QbChainExpertState:
        del rng, env_state
        return QbChainExpertState(phase=jnp.int32(REACH), miss_grasp=jnp.bool_(False),
                                  timer=jnp.int32(0))

    def act(self, op_state: QbChainExpertState, env_state, rng: jax.Array):
        del rng  # deterministic
        info = env_state.info
        cube, grasp, box = info["cube_pos"], info["grasp_pos"], info["box_pos"]
        phase, miss, timer = op_state.phase, op_state.miss_grasp, op_state.timer

        held = (jnp.linalg.norm(cube - grasp) < HELD_DIST) & (cube[2] > 0.035)
        in_box = env_state.metrics["success"] > 0.5
        # Tangent to the circle about the yaw axis: a sideways miss cannot hit the cube.
        tangent = jnp.array([-cube[1], cube[0], 0.0]) / (jnp.hypot(cube[0], cube[1]) + 1e-6)
        grasp_xy = cube + jnp.where(miss, MISS_OFFSET, 0.0) * tangent
        above_cube = grasp_xy.at[2].set(cube[2] + APPROACH_HEIGHT)
        at_cube = grasp_xy.at[2].set(cube[2] + GRASP_DEPTH)
        # Aim the cube, not the grasp point, over the box: it may hang off-centre in the fingers.
        above_box = (box + jnp.where(held, 1.0, 0.0) * (grasp - cube)).at[2].set(CARRY_HEIGHT)
        cube_slow = jnp.linalg.norm(info["cube_vel"]) < 0.1
        horiz = lambda a, b: jnp.linalg.norm((a - b)[:2])

        # --- transitions ---
        lifted = grasp[2] > cube[2] + 0.04
        lift_check = lifted | (timer >= 4)
        nxt = jnp.select(
            [
                (phase != DONE) & in_box & ~held,
                (phase == REACH) & (horiz(grasp, above_cube) < 0.012)
                & (jnp.abs(grasp[2] - above_cube[2]) < 0.03),
                (phase == DESCEND) & ((jnp.linalg.norm(grasp - at_cube) < 0.008) | (timer >= 4)),
                (phase == CLOSE) & (timer >= 1),
                (phase == LIFT) & lift_check & held,
                (phase == LIFT) & lift_check & ~held,
                (phase == CARRY) & ~held,
                (phase == CARRY) & (horiz(cube, box) < 0.02) & cube_slow,
                (phase == RELEASE) & (timer >= 1),
                (phase == DONE) & ~in_box & (timer >= 4),
            ],
            [DONE, DESCEND, CLOSE, LIFT, CARRY, REACH, REACH, RELEASE, DONE, REACH],
            phase,
        ).astype(jnp.int32)
        # A failed lift ends the botched attempt; so does a successful one (it grabbed the cube).
        miss = miss & ~((phase == LIFT) & (nxt != LIFT))
        timer = jnp.where(nxt == phase, timer + 1, 0).astype(jnp.int32)

        # --- action of the new phase ---
        lift_target = grasp_xy.at[2].set(CARRY_HEIGHT)
        target = jnp.select(
            [nxt == REACH, nxt == DESCEND, nxt == CLOSE, nxt == LIFT],
            [above_cube, at_cube, at_cube, lift_target],
            above_box,
        )
        finger = jnp.where((nxt == CLOSE) | (nxt == LIFT) | (nxt == CARRY),
                           FINGER_CLOSED, FINGER_OPEN)
        q_arm = inverse_kinematics(self._geom, target)
        bias = env_state.pipeline_state.qfrc_bias[:3]
        action = jnp.concatenate([q_arm + bias / self._kp, jnp.array([finger])])
        action = jnp.clip(action, self._lo, self._hi).astype(jnp.float32)
        deviation = op_state.miss_grasp
        return action, QbChainExpertState(nxt, miss, timer), deviation


def rollout(env, expert: QbChainExpert, key: jax.Array, miss_grasp: bool = False):
    """One episode of ``expert`` in ``env``: per-step (success, phase, deviation) arrays."""
    key_reset, key_act = jax.random.split(key)
    state = env.reset(key_reset)
    op = expert.init(key_reset, state)._replace(miss_grasp=jnp.asarray(miss_grasp, jnp.bool_))

    def body(carry, k):
        state, op = carry
        action, op, dev = expert.act(op, state, k)
        state = env.step(state, action)
        return (state, op), (state.metrics["success"], op.phase, dev)

    keys = jax.random.split(key_act, env.config.episode_length)
    _, out = jax.lax.scan(body, (state, op), keys)
    return out


def main(argv=None) -> int:
    """``python -m envs.operators.qbchain_expert``: success rate and steps over random starts."""
    return expert_cli(argv, prog="envs.operators.qbchain_expert", description=main.__doc__,
                      task="qbchain_pick_drop", make_expert=QbChainExpert, rollout=rollout,
                      miss_help="botch the first grasp")


if __name__ == "__main__":
    raise SystemExit(main())
