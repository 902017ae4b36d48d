"""Scripted expert for D'Claw valve turning: a closed-loop push-retreat-approach finger gait.

The three fingers and the three prongs share the same 120-degree symmetry, so every finger sees the
same prong configuration and all fingers run the same script with the same joint targets. The
gait works in the prongs' plane, seen from above in a frame rotated so that finger 0's base lies on
the +x axis. For turning direction ``s`` (+1: valve angle increasing), one *stroke* is:

1. ``APPROACH`` -- outside the prongs' reach, move round to a point behind the active prong
   (``along_outer`` out along it, ``lateral_pre`` behind it);
2. ``ENGAGE`` -- slide in parallel to the prong to ``along_push``;
3. ``PUSH`` -- command the fingertip to a point ``lead`` radians ahead of the prong and slightly
   inside it, so the position servos press on it, with a P-law ``lead = min(lead_max, k * rest)``
   on the remaining angle that slows the valve near the target;
4. ``RETREAT`` -- back away from the prong (``retreat_back``) and out beyond the prongs' ends.

A push stroke ends when the prong leaves the finger's window ``[window_start, window_start + 2 pi /
3 + window_overlap]`` (the window must exceed the prongs' 120-degree spacing so that the next
prong is inside it) or when the valve is within ``stop_tol`` of the target; then the expert
retreats and either starts the next stroke or, in ``DONE``, holds the fingers outside the prongs'
reach, splayed out beyond the reset pose (restarting if the valve is pushed more than ``redo_tol``
away). Every decision reads the real state (valve angle, fingertip positions), so the expert
recovers from an amateur wrapper's pauses, overshoots and noise; a fingertip found on the wrong
side of its prong, the valve turning the wrong way (``wrong_way_vel``) or a phase's timeout sends
it back to ``RETREAT``.

``miss_grasp``: the first stroke engages beyond the prong's end and sweeps past it without moving
the valve; the expert notices that its fingertip has crossed the prong's line (so it cannot be
pushing it), retreats and retries with a normal stroke. The botched stroke's engage and push steps
report ``deviation=True``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.dclaw import N_FINGERS, wrap_angle
from envs.operators.report import expert_cli

APPROACH, ENGAGE, PUSH, RETREAT, DONE = range(5)
# Turning past the target by less than this still counts as overshoot, not as a long way to go.
_OVERSHOOT = 0.5
PHASES = ("approach", "engage", "push", "retreat", "done")


class DClawExpertState(NamedTuple):
    """Operator state (see ``envs.operators``).

    Attributes:
      phase: int32, one of ``APPROACH, ENGAGE, PUSH, RETREAT, DONE``.
      miss_grasp: bool, the next stroke is botched (then cleared).
      direction: float32, +1 or -1, the turning direction of the current stroke.
      prong: int32, index of the prong the current stroke works on (as seen by finger 0).
      count: int32, control steps spent in the current phase (timeouts).
    """

    phase: jax.Array
    miss_grasp: jax.Array
    direction: jax.Array
    prong: jax.Array
    count: jax.Array


class ClawGeometry(NamedTuple):
    """Dimensions the gait needs, read from the compiled model (m, rad)."""

    finger_azimuth: np.ndarray  # (3,) azimuth of each finger base about the valve axis
    finger_radius: float  # distance of the finger bases from the valve axis
    j0_height: float  # height of J0 above the prongs' axis plane
    l0: float  # J0 -> J1
    l1: float  # J1 -> J2
    l2: float  # J2 -> fingertip cap centre
    prong_angle: np.ndarray  # (3,) prong directions in the valve frame
    prong_outer: float  # distance of a prong's outer cap centre from the axis
    contact_dist: float  # prong radius + fingertip radius
    joint_lo: np.ndarray  # (3,) joint ranges of one finger
    joint_hi: np.ndarray


def claw_geometry(m: mujoco.MjModel) -> ClawGeometry:
    """Extract :class:`ClawGeometry` from the D'Claw model (``envs/dclaw.xml``)."""
    base = np.stack([m.body(f"f{i}_base").pos for i in range(N_FINGERS)])
    prongs = [m.geom(f"prong{k}") for k in range(3)]
    prong_pos = np.stack([g.pos for g in prongs])
    # A fromto capsule's centre is the segment midpoint and size[1] its half-length.
    mid = np.hypot(prong_pos[:, 0], prong_pos[:, 1])
    tip_geom = m.geom("f0_tip")
    jnt = [m.joint(f"f0_j{j}").id for j in range(3)]
    return ClawGeometry(
        finger_azimuth=np.arctan2(base[:, 1], base[:, 0]),
        finger_radius=float(np.hypot(base[0, 0], base[0, 1])),
        j0_height=float(base[0, 2] + m.body("f0_l0").pos[2] - m.body("valve").pos[2]),
        l0=float(-m.body("f0_l1").pos[2]),
        l1=float(-m.body("f0_l2").pos[2]),
        l2=float(-m.site("f0_tip").pos[2]),
        prong_angle=np.arctan2(prong_pos[:, 1], prong_pos[:, 0]),
        prong_outer=float(mid[0] + prongs[0].size[1]),
        contact_dist=float(prongs[0].size[0] + tip_geom.size[0]),
        joint_lo=np.asarray(m.jnt_range[jnt, 0]),
        joint_hi=np.asarray(m.jnt_range[jnt, 1]),
    )


def finger_ik(geom: ClawGeometry, p: jax.Array) -> jax.Array:
    """Joint angles (J0, J1, J2) putting the fingertip cap centre at ``p``, clipped to range.

    ``p`` is in the finger's frame, relative to J0 (x radially outward, y tangential, z up).
    J0 turns the finger's plane about x: ``q0 = atan2(y, -z)``; in that plane the J1-J2 chain is
    a two-link arm reaching ``(w, v)`` = (inward, downward) offsets from J1, solved with the
    knuckle pointing outward (``q2 >= 0``), the branch of ROBEL's reset pose (0, -pi/3, pi/3).
    """
    x, y, z = p[0], p[1], p[2]
    q0 = jnp.arctan2(y, -z)
    w = -x
    v = jnp.sqrt(y * y + z * z) - geom.l0
    a, b = geom.l1, geom.l2
    c2 = (w * w + v * v - a * a - b * b) / (2 * a * b)
    q2 = jnp.arccos(jnp.clip(c2, -1.0, 1.0))
    q1 = jnp.arctan2(w, v) - jnp.arctan2(b * jnp.sin(q2), a + b * jnp.cos(q2))
    return jnp.clip(jnp.stack([q0, q1, q2]), geom.joint_lo, geom.joint_hi)


def _unit(angle):
    return jnp.stack([jnp.cos(angle), jnp.sin(angle)])


def _perp(angle):
    return jnp.stack([-jnp.sin(angle), jnp.cos(angle)])


def behind_prong(psi, along, lateral, s):
    """The point ``along`` out the prong at angle ``psi`` and ``lateral`` behind it (for ``s``)."""
    return along * _unit(psi) - s * lateral * _perp(psi)


@dataclasses.dataclass(frozen=True)
class DClawExpertConfig:
    """Gait parameters (m, rad; see the module docstring)."""

    window_start: float = -0.35
    max_reverse: float = 2.5
    window_overlap: float = 0.05
    along_outer: float = 0.104
    along_push: float = 0.045
    along_miss: float = 0.108
    lateral_pre: float = 0.04
    squeeze: float = 0.006
    squeeze_fade: float = 0.3
    clear_radius: float = 0.106
    retreat_radius: float = 0.11
    retreat_back: float = 1.2
    outer_azimuth: float = 0.8
    park_pose: tuple[float, float, float] = (0.0, -1.0, 0.5)
    lead_max: float = 0.35
    lead_gain: float = 1.0
    stop_tol: float = 0.03
    wrong_way_vel: float = 0.3
    done_tol: float = 0.06
    redo_tol: float = 0.08
    max_dr: float = 0.025
    max_dalpha: float = 0.35
    timeout: int = 25

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if f.name == "park_pose":
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"{f.name} must be a finite number, got {v!r}")
            if f.name != "window_start" and v <= 0:
                raise ValueError(f"{f.name} must be > 0, got {v!r}")
        try:
            pose = tuple(float(v) for v in self.park_pose)
        except (TypeError, ValueError):
            raise ValueError(f"park_pose must be 3 joint angles, got {self.park_pose!r}") from None
        if len(pose) != 3 or not all(math.isfinite(v) for v in pose):
            raise ValueError(f"park_pose must be 3 finite joint angles, got {self.park_pose!r}")
        object.__setattr__(self, "park_pose", pose)
        if not isinstance(self.timeout, int):
            raise ValueError(f"timeout must be an int, got {self.timeout!r}")
        if not self.stop_tol < self.done_tol < self.redo_tol:
            raise ValueError("need stop_tol < done_tol < redo_tol, got "
                             f"{self.stop_tol}, {self.done_tol}, {self.redo_tol}")
        if self.along_push >= self.along_outer or self.along_outer >= self.along_miss + 0.01:
            raise ValueError("need along_push < along_outer <= about along_miss")


class DClawExpert:
    """The scripted D'Claw operator for ``env`` (a ``DClawTurn``; see the module docstring)."""

    def __init__(self, env, config: DClawExpertConfig | None = None):
        self.env = env
        self.config = DClawExpertConfig() if config is None else config
        if not isinstance(self.config, DClawExpertConfig):
            raise TypeError(f"config must be a DClawExpertConfig, got {type(self.config).__name__}")
        self.geometry = claw_geometry(env.mj_model)
        g = self.geometry
        # The botched stroke must pass beyond the prongs' end caps, or it would push after all.
        if self.config.along_miss <= g.prong_outer + g.contact_dist:
            raise ValueError(f"along_miss must exceed {g.prong_outer + g.contact_dist:.3f} m "
                             "(prong end + contact distance)")

    @property
    def action_size(self) -> int:
        return 3 * N_FINGERS

    # --- protocol -------------------------------------------------------------------------------
    def init(self, rng: jax.Array, env_state) -> DClawExpertState:
        del rng  # the expert is deterministic
        theta = env_state.info["valve_angle"]
        s, prong = self._choose_stroke(theta, env_state.info["target"])
        return DClawExpertState(
            phase=jnp.int32(APPROACH), miss_grasp=jnp.asarray(False), direction=s,
            prong=prong, count=jnp.int32(0))

    def act(self, op_state: DClawExpertState, env_state, rng: jax.Array):
        """One step of the scripted controller. One function of ~100 lines: it is traced, every
        phase's command below is computed from the same fingertip geometry and jnp.select picks
        the current phase's, so splitting it would pass that geometry between the pieces."""
        del rng
        cfg, g = self.config, self.geometry
        info = env_state.info
        theta, target = info["valve_angle"], info["target"]
        err = wrap_angle(theta - target)
        s = op_state.direction
        # What is left to turn in this stroke's direction; a small overshoot reads as negative.
        rest = jnp.mod(s * (target - theta) + _OVERSHOOT, 2 * math.pi) - _OVERSHOOT
        phase, count = op_state.phase, op_state.count

        # Fingertips in each finger's rotated valve frame, averaged over the (symmetric) fingers.
        tips = info["tip_pos"]
        azim = jnp.asarray(g.finger_azimuth, jnp.float32)
        alpha_i = wrap_angle(jnp.arctan2(tips[:, 1], tips[:, 0]) - azim)
        alpha = jnp.mean(alpha_i)
        r_i = jnp.hypot(tips[:, 0], tips[:, 1])
        r = jnp.mean(r_i)
        tip = r * _unit(alpha)
        psi = self._prong_angles(theta)[op_state.prong]
        along_tip = tip @ _unit(psi)
        # Each finger's own side of its prong (> 0: behind it). A finger that an operator's jolt
        # has put on the far side of a prong, within its reach, would drag it the wrong way.
        tip_i = r_i[:, None] * jnp.stack([jnp.cos(alpha_i), jnp.sin(alpha_i)], axis=1)
        lateral_i = -s * (tip_i @ _perp(psi))
        crossed = jnp.any((lateral_i < 0.0) & (r_i < cfg.clear_radius))
        wrong_way = s * info["valve_vel"] < -cfg.wrong_way_vel
        passed = -s * (tip @ _perp(psi)) < 0.0  # the fingertips swept past the prong's line

        along_c = jnp.where(op_state.miss_grasp, cfg.along_miss, cfg.along_push)
        window_end = cfg.window_start + 2 * math.pi / 3 + cfg.window_overlap

        def polar_move(r_goal, a_goal):
            r_cmd = r + jnp.clip(r_goal - r, -cfg.max_dr, cfg.max_dr)
            a_cmd = alpha + jnp.clip(wrap_angle(a_goal - alpha), -cfg.max_dalpha, cfg.max_dalpha)
            return r_cmd * _unit(a_cmd)

        # APPROACH: get clear of the prongs first, then round to behind the active prong.
        pre = behind_prong(psi, cfg.along_outer, cfg.lateral_pre, s)
        r_pre, a_pre = jnp.linalg.norm(pre), jnp.arctan2(pre[1], pre[0])
        cmd_approach = jnp.where(r < cfg.clear_radius - 0.004,
                                 polar_move(cfg.retreat_radius, alpha), polar_move(r_pre, a_pre))
        at_pre = (jnp.abs(wrap_angle(alpha - a_pre)) < 0.1) & (jnp.abs(r - r_pre) < 0.012)

        # ENGAGE: slide in parallel to the prong.
        along_cmd = jnp.maximum(along_tip - cfg.max_dr, along_c)
        cmd_engage = behind_prong(psi, along_cmd, cfg.lateral_pre, s)
        engaged = along_tip < along_c + 0.008

        # PUSH: aim ahead of the prong and a little inside it; the servo error is the push force.
        # The squeeze is a lead too (~squeeze / along_push rad); fading it out near the target
        # lets the valve come to rest on it instead of being shoved past.
        lead = jnp.clip(cfg.lead_gain * rest, 0.0, cfg.lead_max)
        squeeze = cfg.squeeze * jnp.clip(rest / cfg.squeeze_fade, 0.0, 1.0)
        cmd_push = behind_prong(psi + s * lead, along_c, g.contact_dist - squeeze, s)
        # A tip past the prong line cannot be pushing it: a miss (or a jolt); start over.
        push_over = (s * psi >= window_end) | (rest < cfg.stop_tol) | passed | crossed | wrong_way

        # RETREAT: back off towards the next prong (well short of it) and out past the prongs' ends.
        # The outer circle is only reachable over a band of azimuths about the finger.
        a_back = jnp.clip(psi - s * cfg.retreat_back, -cfg.outer_azimuth, cfg.outer_azimuth)
        cmd_retreat = polar_move(cfg.retreat_radius, a_back)
        retreated = r > cfg.clear_radius

        cmd = jnp.select(
            [phase == APPROACH, phase == ENGAGE, phase == PUSH],
            [cmd_approach, cmd_engage, cmd_push], cmd_retreat)

        timed_out = count >= cfg.timeout
        new_s, new_prong = self._choose_stroke(theta, target)
        finished = jnp.abs(err) < cfg.done_tol
        next_phase = jnp.select(
            [
                phase == APPROACH,
                phase == ENGAGE,
                phase == PUSH,
                phase == RETREAT,
            ],
            [
                jnp.where(timed_out | wrong_way, RETREAT, jnp.where(at_pre, ENGAGE, APPROACH)),
                jnp.where(timed_out | crossed | wrong_way, RETREAT,
                          jnp.where(engaged, PUSH, ENGAGE)),
                jnp.where(timed_out | push_over, RETREAT, PUSH),
                jnp.where(retreated | timed_out, jnp.where(finished, DONE, APPROACH), RETREAT),
            ],
            jnp.where(jnp.abs(err) > cfg.redo_tol, APPROACH, DONE),
        ).astype(jnp.int32)
        # A new stroke (entering APPROACH) picks its direction and prong afresh.
        restart = (next_phase == APPROACH) & (phase != APPROACH)
        direction = jnp.where(restart, new_s, s)
        prong = jnp.where(restart, new_prong, op_state.prong)
        # The botched stroke ends when its engage or push gives up; the retry is a normal one.
        botched = (phase == ENGAGE) | (phase == PUSH)
        miss = op_state.miss_grasp & ~(botched & (next_phase == RETREAT))
        deviation = op_state.miss_grasp & botched
        count = jnp.where(next_phase == phase, count + 1, 0).astype(jnp.int32)

        # DONE parks the fingers splayed out and up, further from the prongs than the reset pose,
        # so that an operator's jitter while waiting does not knock the valve.
        park = jnp.tile(jnp.asarray(cfg.park_pose, jnp.float32), N_FINGERS)
        action = jnp.where(phase == DONE, park, self._joint_targets(cmd))
        new_state = DClawExpertState(
            phase=next_phase, miss_grasp=miss, direction=direction.astype(jnp.float32),
            prong=prong.astype(jnp.int32), count=count)
        return action, new_state, deviation

    # --- helpers --------------------------------------------------------------------------------
    def _prong_angles(self, theta):
        """Prong directions relative to finger 0's base azimuth (rad, wrapped)."""
        g = self.geometry
        return wrap_angle(theta + jnp.asarray(g.prong_angle, jnp.float32) - g.finger_azimuth[0])

    def _choose_stroke(self, theta, target):
        """Turning direction and the first prong at or after the window's start.

        The expert turns forward (+1) unless the valve is past the target by less than
        ``max_reverse``: from near 0 it always turns the same way, so demonstrations of the pi
        turn do not split between two mirror-image gaits.
        """
        err = wrap_angle(theta - target)
        s = jnp.where((err > 0) & (err < self.config.max_reverse), -1.0, 1.0).astype(jnp.float32)
        offset = jnp.mod(s * self._prong_angles(theta) - self.config.window_start, 2 * math.pi)
        return s, jnp.argmin(offset).astype(jnp.int32)

    def _joint_targets(self, cmd):
        """Tile one finger's IK solution for the planar point ``cmd`` (finger-0 frame) to all."""
        g = self.geometry
        p = jnp.stack([cmd[0] - g.finger_radius, cmd[1], -g.j0_height])
        q = finger_ik(g, p)
        return jnp.tile(q, N_FINGERS).astype(jnp.float32)


def rollout(env, operator, key: jax.Array, miss_grasp=False, length: int | None = None):
    """One episode of ``operator`` in ``env`` from ``key``.

    Returns per-step arrays (success, abs angle error, deviation). ``length`` defaults to the env's
    ``episode_length``; ``miss_grasp`` is OR-ed into the operator's initial flag (it may be a
    traced bool, so one compiled function serves both).
    """
    k_env, k_op, k_act = jax.random.split(key, 3)
    state = env.reset(k_env)
    op_state = operator.init(k_op, state)
    op_state = op_state._replace(miss_grasp=op_state.miss_grasp | jnp.asarray(miss_grasp))

    def body(carry, k):
        s, o = carry
        a, o, dev = operator.act(o, s, k)
        s = env.step(s, a)
        return (s, o), (s.metrics["success"], s.metrics["abs_angle_error"], dev)

    n = env.config.episode_length if length is None else length
    _, out = jax.lax.scan(body, (state, op_state), jax.random.split(k_act, n))
    return out


def main(argv=None) -> int:
    """``python -m envs.operators.dclaw_expert``: success rate and steps over random starts."""
    def final_error(err):
        last = err[:, -1]
        return f"final |angle error|: median {np.median(last):.3f}  max {last.max():.3f} rad"

    return expert_cli(argv, prog="envs.operators.dclaw_expert", description=main.__doc__,
                      task="dclaw_turn", make_expert=DClawExpert, rollout=rollout,
                      miss_help="botch the first stroke", extra_line=final_error)


if __name__ == "__main__":
    raise SystemExit(main())
