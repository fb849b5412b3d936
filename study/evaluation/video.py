"""A policy rollout rendered beside its reference clip (offscreen MuJoCo), written as GIF or MP4."""

from __future__ import annotations

import copy
import os
from pathlib import Path
import shutil
import subprocess

import mujoco
import numpy as np

from study.evaluation.evaluate import Evaluator, policy_robot
from study.motions import corpus, motion as motion_mod, preview
from study.robots import model as robots_mod
from study.robots.config import DT_CONTROL


def _renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    gl = os.environ.get("MUJOCO_GL", "")
    if gl == "egl":
        os.environ.setdefault("EGL_PLATFORM", "surfaceless")
    try:
        return mujoco.Renderer(model, height, width)
    except Exception as e:  # the GL backend is chosen when mujoco is imported
        raise preview.RenderError(
            f"could not create an offscreen OpenGL context (MUJOCO_GL={gl or 'unset'}): {type(e).__name__}: {e}. "
            "Set MUJOCO_GL=egl (GPU or Mesa EGL) or MUJOCO_GL=osmesa (libosmesa6) before starting") from None


def find_clip(robot, clip: str, motions_dir=None, splits=("static", "lafan", "train")) -> motion_mod.Motion:
    """A motion file, or a clip of the robot's corpus by name (held-out sets first)."""
    p = Path(clip)
    if p.is_file():
        return motion_mod.load(p, robot)
    seen = []
    for s in splits:
        for m in corpus.load(robot, split=s, motions_dir=motions_dir):
            if m.name == clip:
                return m
            seen.append(f"{s}:{m.name}")
    raise ValueError(f"no clip {clip!r} for {robot.name} (not a file, not in its corpus); clips: "
                     + ", ".join(seen[:30]) + (" ..." if len(seen) > 30 else ""))


def _label(img: np.ndarray, lines) -> np.ndarray:
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    for i, (text, color) in enumerate(lines):
        draw.text((6, 4 + 12 * i), text, fill=color)
    return np.asarray(im)


def write_frames(frames: list[np.ndarray], out, fps: float) -> Path:
    """GIF (Pillow) or MP4 (imageio, else an ffmpeg binary)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ext = out.suffix.lower()
    if ext == ".gif":
        from PIL import Image

        ims = [Image.fromarray(f) for f in frames]
        ims[0].save(out, save_all=True, append_images=ims[1:], duration=int(round(1000.0 / fps)), loop=0)
        return out
    if ext != ".mp4":
        raise ValueError(f"video: {out}: write .gif or .mp4")
    try:
        import imageio.v2 as imageio  # type: ignore

        imageio.mimwrite(out, frames, fps=fps)
        return out
    except ImportError:
        pass
    ff = shutil.which("ffmpeg")
    if ff is None:
        raise RuntimeError(f"video: {out}: MP4 needs imageio[ffmpeg] or an ffmpeg binary; neither is installed "
                           "(write a .gif instead)")
    h, w, _ = frames[0].shape
    cmd = [ff, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", f"{fps:g}",
           "-i", "-", "-pix_fmt", "yuv420p", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", str(out)]
    subprocess.run(cmd, input=b"".join(np.ascontiguousarray(f).tobytes() for f in frames), check=True)
    return out


def video_rollout(policy_path, m: motion_mod.Motion, robot: str, backend: str = "mujoco"):
    """(Evaluator, trajectory, metrics) of the rollout ``render_video`` shows: clip ``m`` from its first
    frame to its end, past a failure, and its metrics cut at the first failure, as ``study eval`` records
    them (the evaluation's rollouts do not depend on their batch: ``evaluate._rowwise``)."""
    ev = Evaluator(policy_path, [m], robot=robot)
    tr = ev.rollout([0], backend=backend, num_envs=1, stop_on_failure=False)[0]
    return ev, tr, ev.window_metrics(_until_failure(tr))


def render_video(policy_path, clip: str, out, robot: str | None = None, seconds: float | None = None,
                 backend: str = "mujoco", width: int = 320, height: int = 400, fps: float = 25.0,
                 motions_dir=None, motion: motion_mod.Motion | None = None) -> dict:
    """Render the policy's rollout (right) beside its reference (left) to a GIF or MP4.

    The rollout starts at the clip's first frame and runs to its end (``seconds`` cuts it),
    past a failure, which the label marks. Returns {"out", "frames", "failure_frame",
    "failure_reason", "clip"}. Raises preview.RenderError when no GL context can be made.
    """
    name = robot or policy_robot(policy_path)
    r = robots_mod.load(name)
    model = copy.copy(r.mj_model)
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
    renderer = _renderer(model, width, height)  # fail before the rollout when there is no GL
    try:
        m = motion if motion is not None else find_clip(r, clip, motions_dir)
        if seconds is not None:
            m = m.frames(0, max(2, min(m.num_frames, int(round(seconds / DT_CONTROL)) + 1)))
        if m.num_frames < 2:
            raise ValueError(f"clip {m.name!r} has {m.num_frames} frame(s); a rollout needs 2")
        ev, tr, met = video_rollout(policy_path, m, name, backend)
        ref_q = ev.bank_np.qpos[ev.bank_np.clip_rows(0)][:tr["steps"] + 1]
        sim_q = np.concatenate([tr["qpos0"][None], tr["qpos"]], 0)
        every = max(1, int(round(1.0 / (fps * DT_CONTROL))))
        d = mujoco.MjData(model)
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.distance = 1.6 * r.height + 0.5
        cam.azimuth, cam.elevation = 135.0, -12.0
        frames = []
        for f in range(0, sim_q.shape[0], every):
            cam.lookat[:] = [ref_q[f, 0], ref_q[f, 1], 0.55 * r.height]
            tiles = []
            for q, title in ((ref_q[f], "reference"), (sim_q[f], f"policy ({backend})")):
                d.qpos[:] = np.nan_to_num(q)
                mujoco.mj_forward(model, d)
                renderer.update_scene(d, cam)
                lines = [(title, (255, 255, 255)), (f"t = {f * DT_CONTROL:.2f} s", (255, 255, 255))]
                if title != "reference" and met["failure_frame"] >= 0 and f >= met["failure_frame"] + 1:
                    lines.append((f"failed at {(met['failure_frame'] + 1) * DT_CONTROL:.2f} s "
                                  f"({met['failure_reason']})", (255, 80, 80)))
                tiles.append(_label(renderer.render().copy(), lines))
            frames.append(np.concatenate([tiles[0], np.full((height, 4, 3), 255, np.uint8), tiles[1]], 1))
    finally:
        renderer.close()
    path = write_frames(frames, out, 1.0 / (every * DT_CONTROL))
    return {"out": str(path), "frames": len(frames), "failure_frame": met["failure_frame"],
            "failure_reason": met["failure_reason"], "clip": m.name, "mpjpe_mm": met["mpjpe_mm"]}


def _until_failure(tr: dict) -> dict:
    """The trajectory cut at its first failing step (what an evaluation would have recorded)."""
    f = np.flatnonzero(tr["failed"] | tr["nonfinite"])
    if not f.size:
        return tr
    k = int(f[0]) + 1
    out = dict(tr, steps=k)
    for key in ("root_pos", "root_quat", "body_pos", "target", "qpos", "failed", "nonfinite", "ref_body_pos",
                "ref_root_pos", "ref_root_quat"):
        out[key] = tr[key][:k]
    return out
