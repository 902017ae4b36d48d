"""What every task of this package shares as a Brax ``Env`` on ``mjx.Model``/``mjx.Data``.

The contract of a task class (:class:`MjxTaskEnv`): it names its registry entry in the class
attribute ``task_name`` (``envs.tasks``), and its constructor calls
``super().__init__(config, mj_model)`` with its frozen config (``impl``, ``naconmax``, ``njmax``
checked by ``check_impl``, ``n_substeps`` physics steps per control step, ``episode_length``) and
its compiled ``mujoco.MjModel``; the base class puts the model on the device and derives the
action bounds from the actuators' ``ctrlrange``. It implements ``reset``, ``step``,
``observation_size`` and ``action_size`` (Brax's abstract ``Env``). The properties below expose
all of it alike for rendering, benchmarks, operators and the evaluator.

Two MJX implementations can step a task. ``"jax"`` (default) is MJX's own JAX physics: it runs on
any backend and evaluates every contact pair at its worst case each step. ``"warp"`` hands the
physics to MuJoCo Warp (``warp-lang`` must be installed): CUDA GPUs or, slowly, the CPU, with
contacts allocated from one pool shared by all envs of a vmapped batch, ``naconmax`` of them, and
``njmax`` constraint rows per env (default: the JAX physics' worst case, qbchain 180, D'Claw 45).
Under ``"warp"`` the contact fields of ``mjx.Data`` are not batched, so merge states with
``mjx.Data.where`` rather than a ``jax.tree.map`` of ``jnp.where``.
"""

from __future__ import annotations

import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env
from mujoco import mjx
from mujoco.mjx.warp import mjwp_types  # the MuJoCo Warp that MJX itself runs

IMPLS = ("jax", "warp")


def check_impl(impl, naconmax, njmax) -> None:
    """One-line ``ValueError`` for a bad ``impl``/``naconmax``/``njmax`` combination."""
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
    for name, v in (("naconmax", naconmax), ("njmax", njmax)):
        if v is not None:
            check_positive_int(name, v)
    if impl == "jax" and (naconmax is not None or njmax is not None):
        raise ValueError("naconmax and njmax size MuJoCo Warp's buffers; they need impl='warp'")
    if impl == "warp" and naconmax is None:
        # Warp drops contacts beyond the pool (with a printed warning), so a guessed size could
        # change the physics of large batches.
        raise ValueError("impl='warp' needs naconmax, the contact capacity of the whole vmapped "
                         "batch (e.g. 16 * number of envs)")


def _iteration_caps() -> int:
    """Warp's overflow bits for reaching the solver's iteration caps, which the XMLs set on purpose
    (speed): not an overflow of any buffer."""
    return int(mjwp_types.OverflowType.ITERATIONS | mjwp_types.OverflowType.LS_ITERATIONS)


def _warp_impl(data: mjx.Data, fn: str):
    """``data``'s Warp fields, or a one-line error for data of MJX's JAX physics."""
    impl = getattr(data, "_impl", None)
    if not hasattr(impl, "nacon"):
        raise ValueError(f"{fn} needs the mjx.Data of an impl='warp' env, got "
                         f"{type(impl).__name__}")
    return impl


def warp_overflows(data: mjx.Data) -> str:
    """Names of the buffer overflows (contacts or constraint rows dropped) that any env of a Warp
    ``data`` flagged, joined by ``|``; ``""`` when the buffers held."""
    overflow = _warp_impl(data, "warp_overflows").overflow
    bits = int(np.bitwise_or.reduce(np.asarray(overflow).ravel())) & ~_iteration_caps()
    return "|".join(f.name for f in mjwp_types.OverflowType
                    if f.value and f.value & bits and f.name != "ALL")


def warp_usage(data: mjx.Data) -> dict[str, jax.Array]:
    """How full a vmapped batch's Warp buffers are: a jittable dict of int32 scalars.

    ``data`` is the batched ``mjx.Data`` of ``jax.vmap(env.step)``, taken outside the vmap.
    ``contacts``: contacts asked of the shared pool (compare with ``naconmax``; above it, the pool
    overflowed and kept only ``naconmax``);
    ``contacts_max_env``: the most contacts of any one env; ``rows_max_env``: the most constraint
    rows of any one env (compare with ``njmax``). Record it along an episode to size the buffers.
    """
    d = _warp_impl(data, "warp_usage")
    n_envs = d.nefc.shape[0]
    nacon = d.nacon.reshape(-1)[0]
    # Pool slots past nacon hold stale contacts: count them in an overflow bin that is dropped.
    world = jnp.where(jnp.arange(d.contact__worldid.shape[0]) < nacon, d.contact__worldid, n_envs)
    per_env = jnp.zeros(n_envs + 1, jnp.int32).at[world].add(1)[:n_envs]
    return {"contacts": nacon.astype(jnp.int32), "contacts_max_env": per_env.max(),
            "rows_max_env": d.nefc.max().astype(jnp.int32)}


class MjxTaskEnv(Env):
    """A Brax environment stepped by MJX (see the module docstring for a subclass's contract).

    Args:
      config: the task's frozen config.
      mj_model: the task's compiled MuJoCo model.
    """

    #: The task's name in ``envs.tasks.REGISTRY``; every subclass sets it.
    task_name: ClassVar[str]

    def __init__(self, config, mj_model: mujoco.MjModel):
        if not isinstance(getattr(type(self), "task_name", None), str):
            raise TypeError(f"{type(self).__name__} must set the class attribute task_name")
        for field in ("impl", "naconmax", "njmax", "n_substeps", "episode_length"):
            if not hasattr(config, field):
                raise TypeError(f"{type(self).__name__}'s config lacks {field!r}")
        if not isinstance(mj_model, mujoco.MjModel):
            raise TypeError(f"mj_model must be a mujoco.MjModel, got {type(mj_model).__name__}")
        self._config = config
        self._mj_model = mj_model
        self._ctrl_lo = jnp.asarray(mj_model.actuator_ctrlrange[:, 0], jnp.float32)
        self._ctrl_hi = jnp.asarray(mj_model.actuator_ctrlrange[:, 1], jnp.float32)
        self._put_model()

    def _put_model(self) -> None:
        cfg = self._config
        self._mjx_model = mjx.put_model(self._mj_model, impl=cfg.impl)
        self._warp_data0 = self._njmax = None
        if cfg.impl == "warp":
            # Keep Warp's warnings for real overflows (contacts, constraint rows), not for
            # reaching the solver's iteration caps.
            quiet = self._mjx_model.opt._impl.warn_overflow & ~_iteration_caps()
            self._mjx_model = self._mjx_model.tree_replace({"opt._impl.warn_overflow": quiet})
            # Warp builds its Data from the MjModel on the host, once: reset starts from a copy.
            njmax = cfg.njmax
            if njmax is None:
                # As many rows as MJX's JAX physics carries for every pair at its worst case;
                # Warp's own default (64 here) is below what qbchain's grasps reach.
                njmax = int(mjx.make_data(self._mj_model, impl="jax")._impl.efc_J.shape[0])
            self._njmax = njmax
            self._warp_data0 = mjx.make_data(self._mj_model, impl="warp",
                                             naconmax=cfg.naconmax, njmax=njmax)

    def _make_data(self) -> mjx.Data:
        """A fresh ``mjx.Data`` at the model's defaults, for this env's implementation."""
        if self._warp_data0 is not None:
            return self._warp_data0
        return mjx.make_data(self._mjx_model)

    @property
    def impl(self) -> str:
        """The MJX implementation stepping this env, ``"jax"`` or ``"warp"``."""
        return self._config.impl

    @property
    def njmax(self) -> int | None:
        """Under Warp, the constraint rows per env (the config's, or the default); else None."""
        return self._njmax

    @property
    def config(self):
        return self._config

    @property
    def mj_model(self) -> mujoco.MjModel:
        """The compiled MuJoCo model (for rendering and MuJoCo-C comparisons)."""
        return self._mj_model

    @property
    def mjx_model(self) -> mjx.Model:
        return self._mjx_model

    @property
    def dt(self) -> float:
        """Control period, s."""
        return float(self._mj_model.opt.timestep) * self._config.n_substeps

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def ctrl_range(self) -> tuple[jax.Array, jax.Array]:
        return self._ctrl_lo, self._ctrl_hi

    @property
    def episode_length(self) -> int:
        """Control steps per episode (``done`` turns 1 after them)."""
        return self._config.episode_length

    @property
    def spec(self):
        """This task's ``envs.tasks.TaskSpec``."""
        # Not at the top: envs.tasks imports the env modules, and so this one (a circle).
        from envs import tasks

        return tasks.get(self.task_name)

    @property
    def success_rule(self) -> str:
        """How a run is scored (``envs.tasks.SUCCESS_RULES``); the evaluator reads it."""
        return self.spec.success_rule


def nonfinite(data: mjx.Data) -> jax.Array:
    """1.0 where the physics state holds a NaN or an infinity (e.g. after a NaN action), else 0.0.

    MJX does not stop on it and every later state stays non-finite, so tasks report it in
    ``state.metrics["nonfinite"]`` and the evaluator counts such runs as failures.
    """
    finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
    return (~finite).astype(jnp.float32)


def check_number(name: str, value, lo: float, hi: float) -> float:
    """``value`` as a float in ``[lo, hi]`` (bools refused), else a one-line ``ValueError``."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if not lo <= value <= hi:
        raise ValueError(f"{name} must be in [{lo:g}, {hi:g}], got {value!r}")
    return float(value)


# The largest count a config may hold: the step counter, the physics loop's bound and MuJoCo
# Warp's buffer sizes are int32 on the device.
MAX_COUNT = 2**31 - 1


def check_positive_int(name: str, value) -> int:
    """``value`` as an int in ``[1, MAX_COUNT]`` (bools refused), else a one-line ``ValueError``
    naming the field."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= MAX_COUNT:
        raise ValueError(f"{name} must be a positive int <= 2**31 - 1 (int32), got {value!r}")
    return value
