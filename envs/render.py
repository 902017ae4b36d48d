"""Offscreen frames of a rollout and GIF/MP4 files, for any task exposing ``env.mj_model``.

MuJoCo picks its OpenGL backend when ``mujoco`` is first imported, from ``MUJOCO_GL``. Without a
display, use ``MUJOCO_GL=osmesa`` (software rendering; needs the system library ``libosmesa6``) or
``MUJOCO_GL=egl`` (GPU). If this module is imported before anything imports ``mujoco`` and no
display is set, it defaults ``MUJOCO_GL`` to ``osmesa`` itself.

    frames = render(env, states.pipeline_state, camera="front")   # (T, H, W, 3) uint8
    write_video(frames, "rollout.gif", fps=1 / env.dt)
"""

from __future__ import annotations

import os
import sys

if "mujoco" not in sys.modules and not os.environ.get("DISPLAY"):
    # Only effective before mujoco's import chooses a GL backend.
    os.environ.setdefault("MUJOCO_GL", "osmesa")

from pathlib import Path  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from atmom._extras import needs_extra  # noqa: E402
from atmom._io import atomic_path  # noqa: E402

VIDEO_SUFFIXES = (".gif", ".mp4")
# What a machine without an offscreen GL library lacks, in the words a reader can act on.
NO_GL = "no offscreen OpenGL (apt-get install libosmesa6, or MUJOCO_GL=egl with a GPU)"

_gl_checked: list[str | None] = []  # the one answer of gl_unavailable, once asked


def gl_unavailable() -> str | None:
    """Why this process cannot render offscreen, in one line, or ``None`` when it can.

    Tries an 8x8 context of an empty model once (the answer is kept: the GL backend is fixed at
    mujoco's import). Tests and notebook cells that draw frames ask it first, so that a machine
    without ``libosmesa6`` skips them with this reason rather than a long GL traceback.
    """
    if not _gl_checked:
        try:
            mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), height=8, width=8).close()
            _gl_checked.append(None)
        except Exception as err:  # the GL backends raise assorted types
            first = (str(err).strip().splitlines() or [type(err).__name__])[0]
            _gl_checked.append(f"{NO_GL}: MUJOCO_GL={os.environ.get('MUJOCO_GL')}: {first}")
    return _gl_checked[0]


def _qpos_frames(trajectory, nq: int) -> np.ndarray:
    """(T, nq) float64 from stacked mjx.Data / Brax State / qpos arrays, or a sequence of them."""
    def qpos_of(x):
        if hasattr(x, "pipeline_state"):  # a Brax State
            x = x.pipeline_state
        if hasattr(x, "qpos"):  # mjx.Data or mujoco.MjData
            x = x.qpos
        return np.asarray(x, dtype=np.float64)

    if isinstance(trajectory, list | tuple):
        if not trajectory:
            raise ValueError("render: empty trajectory")
        qpos = np.stack([qpos_of(x) for x in trajectory])
    else:
        qpos = qpos_of(trajectory)
    if qpos.ndim == 1:
        qpos = qpos[None]
    if qpos.ndim != 2 or qpos.shape[1] != nq:
        raise ValueError(f"render: expected qpos of shape (T, {nq}), got {qpos.shape}")
    if qpos.shape[0] == 0:
        raise ValueError("render: empty trajectory")
    if not np.all(np.isfinite(qpos)):
        raise ValueError("render: trajectory contains non-finite qpos")
    return qpos


def _camera_id(model: mujoco.MjModel, camera) -> int:
    if camera is None:
        return 0 if model.ncam else -1  # the model's first camera, else the free camera
    if isinstance(camera, str):
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cid < 0:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"render: unknown camera {camera!r}; the model has {names}")
        return cid
    cid = int(camera)
    if not -1 <= cid < model.ncam:
        raise ValueError(f"render: camera index {cid} out of range [-1, {model.ncam})")
    return cid


def render(env, trajectory, height: int = 240, width: int = 320, camera=None) -> np.ndarray:
    """Frames of ``trajectory`` in ``env.mj_model``: a (T, height, width, 3) uint8 array.

    Args:
      env: any object with an ``mj_model`` property (the tasks in ``envs``).
      trajectory: states of a rollout -- a stacked pytree (leading time axis) or a sequence of
        ``mjx.Data``, Brax ``State``, or qpos arrays; a single state gives one frame.
      height, width: image size; at most the model's offscreen buffer (``<visual><global>``).
      camera: camera name or index; None is the model's first camera (-1: the free camera).
    """
    model = env.mj_model
    if height <= 0 or width <= 0:
        raise ValueError(f"render: height and width must be positive, got {height}x{width}")
    if height > model.vis.global_.offheight or width > model.vis.global_.offwidth:
        raise ValueError(
            f"render: {height}x{width} exceeds the model's offscreen buffer "
            f"{model.vis.global_.offheight}x{model.vis.global_.offwidth}")
    qpos = _qpos_frames(trajectory, model.nq)
    cam = _camera_id(model, camera)
    data = mujoco.MjData(model)
    frames = np.empty((qpos.shape[0], height, width, 3), np.uint8)
    try:
        renderer = mujoco.Renderer(model, height=height, width=width)
    except Exception as err:  # the GL backend's errors have no common type
        raise RuntimeError(
            f"render: no OpenGL context ({err}); without a display set MUJOCO_GL=osmesa (and "
            "install libosmesa6) or MUJOCO_GL=egl before importing mujoco") from err
    with renderer:
        for t, q in enumerate(qpos):
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=cam)
            frames[t] = renderer.render()
    return frames


def write_video(frames, path, fps: float = 10.0) -> Path:
    """Write (T, H, W, 3) uint8 ``frames`` to ``path`` (.gif via Pillow, .mp4 via imageio-ffmpeg).

    The file is written under a temporary name in the same folder and renamed when complete.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"write_video: unsupported suffix {path.suffix!r}; use one of "
                         f"{VIDEO_SUFFIXES}")
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] == 0:
        raise ValueError(f"write_video: frames must have shape (T, H, W, 3), got {frames.shape}")
    if frames.dtype != np.uint8:
        raise ValueError(f"write_video: frames must be uint8, got {frames.dtype}")
    if not (fps > 0 and np.isfinite(fps)):
        raise ValueError(f"write_video: fps must be positive, got {fps}")
    if not path.parent.is_dir():
        raise ValueError(f"write_video: folder {str(path.parent)!r} does not exist")
    # Written under a temporary name beside it and renamed when complete (atmom._io).
    with atomic_path(path, suffix=suffix) as tmp:
        if suffix == ".gif":
            with needs_extra("experiments", "write_video's GIF"):
                from PIL import Image

            images = [Image.fromarray(f) for f in frames]
            images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                           duration=max(int(round(1000 / fps)), 10), loop=0)
        else:
            try:  # the [experiments] extra
                import imageio.v2 as imageio
                import imageio_ffmpeg  # noqa: F401  (imageio's MP4 backend)
            except ImportError as err:
                raise RuntimeError("write_video: MP4 needs imageio and imageio-ffmpeg "
                                   '(pip install "atmom[experiments]"); GIF works without them'
                                   ) from err
            imageio.mimwrite(tmp, list(frames), fps=fps, format="FFMPEG", codec="libx264",
                             macro_block_size=1)
    return path


__all__ = ["NO_GL", "gl_unavailable", "render", "write_video"]
