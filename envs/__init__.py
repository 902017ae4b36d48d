"""MJX robots of the At-momentum BC paper as Brax environments.

``envs.make(name, **config)`` builds a task by its registered name; the same names are registered in
Brax's registry, so ``brax.envs.get_environment(name, **config)`` and Brax's wrappers work too.
"""

from __future__ import annotations

import importlib
import os

# MuJoCo picks its OpenGL backend when it is first imported (brax imports it below): without a
# display, default to offscreen OSMesa so that envs.render works on a headless machine.
if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from atmom._extras import needs_extra

with needs_extra("envs", "envs (the MJX environments)"):
    from brax import envs as _brax_envs

# name -> (module, class); modules are imported on first use so that `import envs` stays cheap.
_TASKS = {
    "qbchain_pick_drop": ("envs.qbchain", "QbChainPickDrop"),
    "dclaw_turn": ("envs.dclaw", "DClawTurn"),
}
# Short names used by the CLIs (`--task qbchain`).
ALIASES = {"qbchain": "qbchain_pick_drop", "dclaw": "dclaw_turn"}


def task_class(name: str):
    """The environment class registered under ``name`` (or its short alias)."""
    full = ALIASES.get(name, name)
    if full not in _TASKS:
        known = ", ".join(sorted([*_TASKS, *ALIASES]))
        raise ValueError(f"unknown task {name!r}; known tasks: {known}")
    module, cls = _TASKS[full]
    return getattr(importlib.import_module(module), cls)


def make(name: str, **config):
    """Build the task ``name`` (``qbchain_pick_drop``/``qbchain`` or ``dclaw_turn``/``dclaw``)."""
    return task_class(name)(**config)


def _register() -> None:
    for full in _TASKS:
        # Brax calls the factory with the user's kwargs; import lazily through task_class.
        _brax_envs.register_environment(full, lambda _n=full, **kw: make(_n, **kw))


_register()

__all__ = ["ALIASES", "make", "task_class"]
