"""Offscreen previews of a motion: a filmstrip of evenly spaced frames, written as PNG."""

from __future__ import annotations

import copy
import os
import struct
import zlib
from pathlib import Path

import mujoco
import numpy as np

from study.motions.motion import Motion, as_robot


def write_png(path: Path, img: np.ndarray) -> None:
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


class RenderError(RuntimeError):
    """No offscreen OpenGL context could be created."""


def filmstrip(robot, motion: Motion, frames: int = 6, width: int = 320, height: int = 400) -> np.ndarray:
    """Render ``frames`` evenly spaced frames side by side (H, frames * W, 3) uint8, offscreen."""
    robot = as_robot(robot)
    if frames < 1 or width < 16 or height < 16:
        raise ValueError(f"filmstrip: frames {frames} must be >= 1 and width/height >= 16 px")
    model = copy.copy(robot.mj_model)  # own copy: the offscreen buffer size is set on it
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
    gl = os.environ.get("MUJOCO_GL", "")
    if gl == "egl":
        os.environ.setdefault("EGL_PLATFORM", "surfaceless")
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as e:  # the GL backend is fixed when mujoco is imported
        raise RenderError(f"could not create an offscreen OpenGL context (MUJOCO_GL={gl or 'unset'}): "
                          f"{type(e).__name__}: {e}. Set MUJOCO_GL=egl (GPU or Mesa EGL) or MUJOCO_GL=osmesa "
                          "before starting") from None
    try:
        d = mujoco.MjData(model)
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.distance = 1.6 * robot.height + 0.5
        cam.azimuth, cam.elevation = 135.0, -12.0
        idx = np.unique(np.linspace(0, motion.num_frames - 1, frames).round().astype(int))
        tiles = []
        for f in idx:
            if motion.qpos is not None:
                d.qpos[:] = motion.qpos[f]
            else:
                d.qpos[:] = robot.default_qpos
                d.qpos[:3], d.qpos[3:7], d.qpos[robot.qpos_adr] = motion.root_pos[f], motion.root_quat[f], \
                    motion.joint_pos[f]
            mujoco.mj_forward(model, d)
            cam.lookat[:] = [motion.root_pos[f, 0], motion.root_pos[f, 1], 0.55 * robot.height]
            renderer.update_scene(d, cam)
            tiles.append(renderer.render().copy())
            tiles.append(np.full((height, 3, 3), 255, np.uint8))
        return np.concatenate(tiles[:-1], 1)
    finally:
        renderer.close()
