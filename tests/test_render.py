"""Offscreen rendering of rollouts and video files (needs an OpenGL backend, e.g. OSMesa)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from offscreen_gl import REQUIRE_ENV, need_offscreen_gl
from PIL import Image

import envs
from envs import render as render_module
from envs.render import render, write_video


@pytest.fixture(scope="module")
def env():
    need_offscreen_gl("rendering")
    return envs.make("qbchain_pick_drop")


@pytest.fixture(scope="module")
def trajectory(env):
    """Three mjx.Data of a short MuJoCo-C rollout, stacked along time (as lax.scan returns them).

    MuJoCo C steps the physics so this file needs no MJX compile; render only reads qpos.
    """
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:4] = (0.0, -1.7, 1.75, -0.45)
    d.qpos[4:7] = (0.2, 0.0, 0.0175)
    datas = []
    for ctrl in ([0.0, -1.0, 1.5, -0.4], [0.5, -0.8, 1.2, 0.0], [1.0, -0.6, 1.0, 0.6]):
        d.ctrl[:] = ctrl
        mujoco.mj_step(m, d, nstep=20)
        datas.append(mjx.put_data(m, d))
    return jax.tree.map(lambda *xs: jnp.stack(xs), *datas)


def test_render_stacked_data_gives_non_blank_frames(env, trajectory):
    frames = render(env, trajectory, height=120, width=160, camera="front")
    assert frames.shape == (3, 120, 160, 3) and frames.dtype == np.uint8
    for f in frames:
        assert f.std() > 10, "blank frame"
    # The arm moves between the frames, so the images differ.
    assert np.abs(frames[0].astype(int) - frames[2].astype(int)).mean() > 0.5


@pytest.mark.slow
def test_render_accepts_qpos_and_sequences(env, trajectory):
    qpos = np.asarray(trajectory.qpos)
    from_qpos = render(env, qpos, height=60, width=80)
    seq = [jax.tree.map(lambda x, i=i: x[i], trajectory) for i in range(3)]
    from_seq = render(env, seq, height=60, width=80)
    np.testing.assert_array_equal(from_qpos, from_seq)
    assert render(env, qpos[0], height=60, width=80, camera="top").shape == (1, 60, 80, 3)


def test_render_bad_input(env):
    with pytest.raises(ValueError, match="qpos of shape"):
        render(env, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="unknown camera"):
        render(env, env.mj_model.qpos0, camera="nope")
    with pytest.raises(ValueError, match="offscreen buffer"):
        render(env, env.mj_model.qpos0, height=4000, width=4000)


def test_write_gif_atomically(env, trajectory, tmp_path):
    frames = render(env, trajectory, height=60, width=80)
    path = write_video(frames, tmp_path / "clip.gif", fps=10)
    assert path.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["clip.gif"]
    with Image.open(path) as im:
        assert im.n_frames == 3 and im.size == (80, 60)
    with pytest.raises(ValueError, match="suffix"):
        write_video(frames, tmp_path / "clip.avi")
    with pytest.raises(ValueError, match="uint8"):
        write_video(frames.astype(np.float32), tmp_path / "clip.gif")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.gif"]


def test_no_gl_skips_with_one_reason_or_fails_when_required(monkeypatch):
    # Without a GL context: a skip whose reason says what to install; with ATMOM_REQUIRE_GL=1 (CI)
    # a failure instead. With one, need_offscreen_gl lets the test run.
    monkeypatch.setattr(render_module, "_gl_checked", ["no offscreen OpenGL (x): y"])
    monkeypatch.delenv(REQUIRE_ENV, raising=False)
    with pytest.raises(pytest.skip.Exception, match=r"^rendering: no offscreen OpenGL \(x\): y$"):
        need_offscreen_gl("rendering")
    monkeypatch.setenv(REQUIRE_ENV, "1")
    with pytest.raises(pytest.fail.Exception, match="needs offscreen OpenGL"):
        need_offscreen_gl("rendering")
    monkeypatch.setattr(render_module, "_gl_checked", [None])
    assert need_offscreen_gl("rendering") is None


def test_gl_unavailable_names_the_package_or_renders():
    reason = render_module.gl_unavailable()
    if reason is None:
        model = mujoco.MjModel.from_xml_string("<mujoco/>")
        with mujoco.Renderer(model, height=8, width=8) as r:
            assert r.render().shape == (8, 8, 3)
    else:
        assert reason.startswith(render_module.NO_GL) and "\n" not in reason
        with pytest.raises(Exception):  # noqa: B017 - the GL backends raise assorted types
            mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), height=8, width=8)
