"""Skip, or in CI fail, a test that needs an offscreen OpenGL context this machine cannot make.

A newcomer's machine without ``libosmesa6`` skips the rendering tests with one line saying what to
install. ``.ci/run`` sets ``ATMOM_REQUIRE_GL=1`` (and checks for libOSMesa itself), which turns the
skip into a failure, so CI never passes by skipping them.
"""

from __future__ import annotations

import os

import pytest

REQUIRE_ENV = "ATMOM_REQUIRE_GL"


def gl_required() -> bool:
    return os.environ.get(REQUIRE_ENV, "") == "1"


def need_offscreen_gl(what: str = "this test") -> None:
    """Return if frames can be drawn; else skip (fail under ``ATMOM_REQUIRE_GL=1``) with why."""
    from envs.render import gl_unavailable

    reason = gl_unavailable()
    if reason is None:
        return
    if gl_required():
        pytest.fail(f"{what} needs offscreen OpenGL ({REQUIRE_ENV}=1): {reason}", pytrace=False)
    pytest.skip(f"{what}: {reason}")
