"""The task registry: one :class:`TaskSpec` per robot task, the only table of task facts.

Everything that differs between the tasks -- env class and config, the observation's named slices,
the action and observation bounds, the task variant the experiments run, the paper's dataset sizes,
the scripted expert, the state-noise augmentation, the episode budget, how a run is judged and how
a demonstration is recorded -- lives in its entry, so ``envs.make``, the Brax registration, the
demo generator, the dataset checks (``atmom.bc.data.TASK_FACTS``) and the experiments read one
source. A new task is one :func:`register` call with its spec (and its env and expert classes).

``get(name)`` accepts the full name (``"dclaw_turn"``) or the short one (``"dclaw"``). Importing
this module registers the project's tasks; their env modules are imported to read their bounds.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import types
from collections.abc import Mapping
from typing import Any

import numpy as np
from brax import envs as brax_envs

from atmom.bc import data as atdata

# How a run of the task is scored (``atmom.bc.evaluate.SUCCESS_RULES`` implements them):
#   "ever": success held at some step within the budget;
#   "last_step": success holds after the budget's last step.
SUCCESS_RULES = ("ever", "last_step")


def _load(path: str):
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Everything the project knows about one task.

    Attributes:
      name: registered name (``envs.make``, Brax's registry, dataset files).
      short_name: the CLIs' name (``--task dclaw``).
      env_path: ``"module:Class"`` of the Brax env (:attr:`env_class`); its classmethod
        ``bounds()`` gives the ``(action, observation)`` bounds, (n, 2) arrays (inf: unbounded).
      config_path: ``"module:Class"`` of its frozen config (:attr:`config_class`).
      expert_path: ``"module:Class"`` of the scripted expert operator (:attr:`expert_class`).
      obs_keys: the named ``(key, width)`` slices of the observation, in order (the env's
        ``_obs``): a dataset file stores each as ``obs/<key>``.
      calibrated_env_config: the env keywords of the task variant the experiments run (qbchain:
        the cube at its nominal pose, fixed by a calibration pilot with plain Adam, see
        docs/results/calibration_pilot/; D'Claw: none, the defaults).
      n_train_expert, n_valid_expert, n_amateur: the paper's dataset sizes.
      obs_noise: eta, the Gaussian state noise of training (the paper: qbchain 0.03, D'Claw 0).
      episode_budget: control steps per episode and per evaluation run (qbchain 40, D'Claw 200),
        the env config's default ``episode_length``.
      success_rule: how a run is scored, one of :data:`SUCCESS_RULES` (see docs/envs.md).
      demo_hold_steps: steps a demonstration is still recorded after the first success (within
        the budget): the operator keeps the task solved while recording, so that the states
        after success, which the policy meets at evaluation, are in the data (docs/demos.md).
    """

    name: str
    short_name: str
    env_path: str
    config_path: str
    expert_path: str
    obs_keys: tuple[tuple[str, int], ...]
    calibrated_env_config: Mapping[str, Any]
    n_train_expert: int
    n_valid_expert: int
    n_amateur: int
    obs_noise: float
    episode_budget: int
    success_rule: str
    demo_hold_steps: int

    def __post_init__(self):
        if self.success_rule not in SUCCESS_RULES:
            raise ValueError(f"success_rule must be one of {SUCCESS_RULES}, got "
                             f"{self.success_rule!r}")
        for f in ("n_train_expert", "n_valid_expert", "n_amateur", "episode_budget",
                  "demo_hold_steps"):
            v = getattr(self, f)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"{f} must be a non-negative int, got {v!r}")
        object.__setattr__(self, "obs_keys", tuple((str(k), int(w)) for k, w in self.obs_keys))
        # Read-only, so that a spec's mapping cannot be changed behind the registry's back.
        object.__setattr__(self, "calibrated_env_config",
                           types.MappingProxyType(dict(self.calibrated_env_config)))

    @property
    def n_expert(self) -> int:
        """Expert episodes in total (train + validation)."""
        return self.n_train_expert + self.n_valid_expert

    @property
    def env_class(self) -> type:
        return _load(self.env_path)

    @property
    def config_class(self) -> type:
        return _load(self.config_path)

    @property
    def expert_class(self) -> type:
        return _load(self.expert_path)

    def make_config(self, **overrides):
        """The env config: the defaults with ``overrides`` (one-line error for unknown keys)."""
        module = self.config_path.partition(":")[0]
        return _load(f"{module}:make_config")(**overrides)

    def default_env_config(self):
        """The env config class's defaults (the env ``envs.make(name)`` builds)."""
        return self.config_class()

    def calibrated_config(self):
        """The env config of the task variant the experiments run."""
        return self.make_config(**self.calibrated_env_config)

    def make_env(self, **config):
        """The env with ``config`` keywords."""
        return self.env_class(**config)

    def make_expert(self, env):
        """The scripted expert operating ``env``."""
        return self.expert_class(env)

    def facts(self) -> dict[str, Any]:
        """The task facts every dataset file of the task carries (``atmom.bc.data.FACT_KEYS``):
        dims, obs keys, and the env class's bounds (``None``: an unbounded component)."""
        action, obs = (np.asarray(b, float) for b in self.env_class.bounds())
        width = sum(w for _, w in self.obs_keys)
        if action.ndim != 2 or action.shape[1:] != (2,) or obs.shape != (width, 2):
            raise ValueError(f"{self.name}: bounds() gives {action.shape} action and {obs.shape} "
                             f"observation bounds; obs_keys make {width} components")
        known = [[None if np.isinf(v) else float(v) for v in col] for col in obs.T]
        return {"obs_dim": width, "action_dim": len(action),
                "obs_keys": [list(k) for k in self.obs_keys],
                "action_low": action[:, 0].tolist(), "action_high": action[:, 1].tolist(),
                "obs_low": known[0], "obs_high": known[1]}


_REGISTRY: dict[str, TaskSpec] = {}
_ALIASES: dict[str, str] = {}
# Read-only views that follow register() and unregister().
REGISTRY: Mapping[str, TaskSpec] = types.MappingProxyType(_REGISTRY)
ALIASES: Mapping[str, str] = types.MappingProxyType(_ALIASES)


def _make(name: str, **config):
    return get(name).make_env(**config)


def register(spec: TaskSpec) -> None:
    """Add ``spec``: ``get``, ``envs.make``, Brax's ``get_environment`` and the dataset checks
    (``atmom.bc.data.TASK_FACTS``) know the task from then on."""
    taken = {*_REGISTRY, *_ALIASES}
    if {spec.name, spec.short_name} & taken:
        raise ValueError(f"task {spec.name!r} ({spec.short_name!r}) clashes with a registered "
                         f"name: {', '.join(sorted(taken))}")
    facts = {"task": spec.name, **spec.facts()}
    _REGISTRY[spec.name] = spec
    _ALIASES[spec.short_name] = spec.name
    atdata.TASK_FACTS[spec.name] = atdata.TASK_FACTS[spec.short_name] = facts
    # Brax calls the factory with the user's kwargs.
    brax_envs.register_environment(spec.name, functools.partial(_make, spec.name))


def unregister(name: str) -> None:
    """Remove task ``name`` (full or short); Brax's registry keeps an entry that now fails."""
    spec = get(name)
    del _REGISTRY[spec.name], _ALIASES[spec.short_name]
    for key in (spec.name, spec.short_name):
        atdata.TASK_FACTS.pop(key, None)


# The project's robots, registered when this module is imported (at the end).
_PROJECT_TASKS = (
    TaskSpec(
        name="qbchain_pick_drop",
        short_name="qbchain",
        env_path="envs.qbchain:QbChainPickDrop",
        config_path="envs.qbchain:QbChainConfig",
        expert_path="envs.operators.qbchain_expert:QbChainExpert",
        obs_keys=(("joint_pos", 4), ("joint_vel", 4), ("actuator_force", 4)),
        # The policy does not see the cube (joint angles, velocities, efforts only): a cube
        # placed at random is invisible to it, and BC failed every run of the pilot.
        calibrated_env_config={"cube_radius_range": (0.215, 0.215),
                               "cube_angle_range": (0.0, 0.0), "cube_yaw_range": 0.0},
        n_train_expert=36, n_valid_expert=20, n_amateur=34,
        obs_noise=0.03,
        episode_budget=40,
        # "a model is said to have failed if it is not able to complete the task within
        # this number of steps" (the paper, Sec. IV-C).
        success_rule="ever",
        # Recorded until the cube rests in the box: no feature of the observation is held
        # constant by the cut (docs/envs.md, "Observation audit").
        demo_hold_steps=0,
    ),
    TaskSpec(
        name="dclaw_turn",
        short_name="dclaw",
        env_path="envs.dclaw:DClawTurn",
        config_path="envs.dclaw:DClawConfig",
        expert_path="envs.operators.dclaw_expert:DClawExpert",
        # The 9 finger angles and velocities; target, cos, sin; valve angle, cos, sin; valve
        # velocity; the success flag; the signed angle error (envs.dclaw).
        obs_keys=(("joint_pos", 9), ("joint_vel", 9), ("valve_target", 3), ("valve_angle", 3),
                  ("valve_vel", 1), ("valve_success", 1), ("angle_error", 1)),
        calibrated_env_config={},
        n_train_expert=10, n_valid_expert=10, n_amateur=14,
        obs_noise=0.0,
        episode_budget=200,
        # "the success is achieved if the imitator is capable of bringing the object's
        # position within the range of the target position" within 200 steps (Sec. IV-D).
        success_rule="ever",
        # The observation holds a success flag: cut at the first success, no training pair
        # would have it set. 20 steps cover the expert's retreat and park (at most 9 steps)
        # with settled steps to spare (docs/demos.md, "Holding the solved state").
        demo_hold_steps=20,
    ),
)


def task_name(name: str) -> str:
    """The full registered name of ``name`` (full or short), else a one-line ``ValueError``."""
    full = ALIASES.get(name, name)
    if full not in REGISTRY:
        known = ", ".join(sorted([*REGISTRY, *ALIASES]))
        raise ValueError(f"unknown task {name!r}; known tasks: {known}")
    return full


def get(name: str) -> TaskSpec:
    """The :class:`TaskSpec` of ``name`` (full or short)."""
    return REGISTRY[task_name(name)]


def names() -> tuple[str, ...]:
    """The registered (full) task names."""
    return tuple(REGISTRY)


for _spec in _PROJECT_TASKS:
    register(_spec)

__all__ = ["ALIASES", "REGISTRY", "SUCCESS_RULES", "TaskSpec", "get", "names", "register",
           "task_name", "unregister"]
