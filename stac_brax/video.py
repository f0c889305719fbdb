"""Episode video: physics states replayed in the env's MuJoCo C model and rendered offscreen,
written as MP4 or GIF (``python -m stac_brax.evaluate RUN_DIR --video out.mp4``)."""

from __future__ import annotations

import math
import os
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Optional

import numpy as np

from stac_brax.cli import one_line

VIDEO_SUFFIXES = (".mp4", ".gif")
# GIF stores frame durations in 1/100 s and most viewers stretch anything
# under 20 ms to 100 ms, so a GIF keeps every k-th frame with k * dt >= 20 ms.
GIF_MIN_FRAME_SECONDS = 0.02


class VideoError(ValueError):
    """A bad video setting (camera, size, file name); its message is one line."""


class RenderUnavailable(RuntimeError):
    """No OpenGL backend for MuJoCo's offscreen renderer works here (exit code 3)."""


def default_camera(mj_model) -> str | int:
    """Brax's locomotion models carry a body-tracking camera named "track";
    others get MuJoCo's free camera (-1), which frames the whole model."""
    import mujoco

    return "track" if mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, "track") >= 0 else -1


def resolve_camera(mj_model, camera: Optional[str]) -> str | int:
    """``camera``: a camera name, an index, or None for :func:`default_camera`."""
    import mujoco

    if camera is None:
        return default_camera(mj_model)
    if camera.lstrip("-").isdigit():
        index = int(camera)
        if not -1 <= index < mj_model.ncam:
            raise VideoError(f"--camera {index}: the model has {mj_model.ncam} cameras (-1 is the free camera)")
        return index
    if mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
        names = [mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(mj_model.ncam)]
        raise VideoError(f"--camera '{camera}' is not in the model; cameras: {names or 'none'} (or -1)")
    return camera


def open_renderer(mj_model, width: int, height: int):
    """A ``mujoco.Renderer``; RenderUnavailable (one line) where no OpenGL backend works."""
    buffer = (mj_model.vis.global_.offwidth, mj_model.vis.global_.offheight)
    if width > buffer[0] or height > buffer[1]:
        raise VideoError(f"--width/--height {width}x{height} exceed the model's offscreen buffer "
                            f"{buffer[0]}x{buffer[1]}")
    import mujoco

    try:
        return mujoco.Renderer(mj_model, height=height, width=width)
    except Exception as err:  # FatalError, ImportError, AttributeError, by backend
        raise RenderUnavailable(no_backend_message(err)) from None


def no_backend_message(err: BaseException) -> str:
    backend = os.environ.get("MUJOCO_GL", "<unset>")
    return (f"cannot render: no working OpenGL backend for MuJoCo (MUJOCO_GL={backend}: {one_line(err)}); "
            "without a display install Debian's libegl1 libegl-mesa0 libgl1-mesa-dri and use MUJOCO_GL=egl, "
            "or libosmesa6 and MUJOCO_GL=osmesa")


def render_frames(renderer, mj_model, qpos: np.ndarray, qvel: np.ndarray, camera: str | int = -1) -> np.ndarray:
    """Replays physics states in the MuJoCo C model: (L, nq), (L, nv) -> (L, H, W, 3) uint8."""
    import mujoco

    data = mujoco.MjData(mj_model)
    frames = np.empty((len(qpos), renderer.height, renderer.width, 3), np.uint8)
    for i, (q, v) in enumerate(zip(qpos, qvel)):
        data.qpos[:], data.qvel[:] = q, v
        mujoco.mj_forward(mj_model, data)  # positions of bodies, sites and the tracking camera
        renderer.update_scene(data, camera=camera)
        renderer.render(out=frames[i])
    return frames


def gif_stride(dt: float) -> int:
    return max(1, math.ceil(GIF_MIN_FRAME_SECONDS / dt - 1e-9))


def write_video(path: Path, frames: np.ndarray, dt: float) -> None:
    """(L, H, W, 3) uint8 frames, one per env step of ``dt`` seconds, to .mp4 or .gif.

    MP4: H.264 at 1/dt fps (H and W must be even). GIF: every k-th frame
    (:func:`gif_stride`), each shown k * dt. Written to a temporary name and
    renamed, like every file of a run.
    """
    import imageio.v3 as iio

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise VideoError(f"--video must end in {' or '.join(VIDEO_SUFFIXES)}, got '{path.name}'")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        with warnings.catch_warnings():
            # imageio starts ffmpeg by fork+exec; JAX warns about any fork, but
            # the child runs no JAX code: it becomes ffmpeg at once.
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
            if suffix == ".mp4":
                # macro_block_size=2 keeps the exact size (imageio's default of 16 would resize).
                iio.imwrite(tmp, frames, plugin="FFMPEG", fps=1.0 / dt, codec="libx264", macro_block_size=2)
            else:
                stride = gif_stride(dt)
                # GIF durations are whole 1/100 s; Pillow truncates, so round here (0.04 s is 39.99... as float32).
                duration_ms = 10 * max(1, round(100 * dt * stride))
                iio.imwrite(tmp, frames[::stride], extension=".gif", duration=duration_ms, loop=0)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def default_gl_backend() -> None:
    """MuJoCo picks its OpenGL backend once, at import, from MUJOCO_GL; its own
    default (GLFW) needs a display. EGL (Mesa's llvmpipe where there is no GPU)
    renders without one, so it is the default here unless the user chose."""
    if sys.platform.startswith("linux") and "mujoco" not in sys.modules:
        os.environ.setdefault("MUJOCO_GL", "egl")
