"""MJX robots of the At-momentum BC paper as Brax environments.

``envs.make(name, **config)`` builds a task by its registered name; the same names are registered in
Brax's registry, so ``brax.envs.get_environment(name, **config)`` and Brax's wrappers work too.
Every task's facts (env class, configs, obs keys, bounds, dataset sizes, expert, budget, success
rule) are in its ``envs.tasks`` entry: ``envs.get_task(name)`` returns it, and
``envs.tasks.register(spec)`` adds a task.
"""

from __future__ import annotations

import os

# MuJoCo picks its OpenGL backend when it is first imported (brax imports it below): without a
# display, default to offscreen OSMesa so that envs.render works on a headless machine.
if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from atmom._extras import needs_extra

with needs_extra("envs", "envs (the MJX environments)"):
    import brax.envs  # noqa: F401  (envs.tasks registers the tasks in Brax's registry)

from .tasks import ALIASES, REGISTRY, SUCCESS_RULES, TaskSpec, task_name
from .tasks import get as get_task


def task_class(name: str):
    """The environment class registered under ``name`` (or its short alias)."""
    return get_task(name).env_class


def make(name: str, **config):
    """Build the task ``name`` (``qbchain_pick_drop``/``qbchain`` or ``dclaw_turn``/``dclaw``)."""
    return get_task(name).make_env(**config)


__all__ = ["ALIASES", "REGISTRY", "SUCCESS_RULES", "TaskSpec", "get_task", "make", "task_class",
           "task_name"]
