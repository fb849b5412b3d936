"""Deployment metrics of the paper (Sec. 4.1.3) for one rollout against its reference.

Arrays run over frames (axis 0). Quaternions are ``wxyz``. Positions are in metres,
actions in radians (joint-position targets), frames at the control rate.

Failure criteria (the training termination rules, applied per frame, strict ``>``):

- root height error ``|z_root - z_root_ref| > 0.25`` m;
- root orientation error ``> 0.8``, where the error is the rotation angle in radians of
  the quaternion error ``q_err = conj(q_ref) * q``:
  ``angle = 2 * atan2(||vec(q_err)||, |w(q_err)|)``. The tracking reward uses this angle
  squared (``exp(-angle^2 / sigma^2)``, hence "squared quaternion error"); the threshold
  is on the angle itself: 0.8 rad = 45.8 deg, the paper's "about 46 deg tilt" (for a pure
  tilt the angle is the tilt). Other readings do not match 46 deg: ``1 - <q_ref, q>^2 =
  0.8`` is 127 deg, a squared angle of 0.8 is 51 deg, ``||g_ref - g|| = 0.8`` (projected
  gravity) is 47.2 deg, ``|g_ref,z - g_z| = 0.8`` is 78 deg;
- any tracked body height error ``|z_b - z_b_ref| > 0.3`` m.

Per-clip metrics are averaged over frames ``0..f`` where ``f`` is the first failing
frame (inclusive), or over the whole clip when it never fails:

- ``mpjpe_mm``: mean over frames of the mean over tracked bodies of
  ``||(p_b - p_anchor) - (p_b_ref - p_anchor_ref)||``, in mm. Bodies are taken relative
  to the root (or an anchor body) by translation only, the usual root-relative MPJPE, so
  global drift is left to the base errors;
- ``base_pos_err_cm``: world-frame ``||p_root - p_root_ref||`` in cm;
- ``base_ori_err_deg``: world-frame geodesic angle between root quaternions, in degrees;
- ``smoothness_mm_per_frame``: ``1000 * mean_t ||a_t - a_{t-1}||_2`` over the action
  vector (rad), i.e. milli-radians per frame, the paper's "mm/frame" of policy output.

``failure`` and the quaternion helpers accept numpy or jax arrays (they use the
namespace of their inputs, so they also work under ``jax.jit``); ``rollout_metrics`` and
``aggregate`` work on host numpy arrays (jax arrays are converted).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable, Mapping

import numpy as np

ROOT_HEIGHT_THRESHOLD = 0.25  # m
ROOT_ORI_THRESHOLD = 0.8  # rad (45.8 deg)
BODY_HEIGHT_THRESHOLD = 0.3  # m

METRIC_KEYS = (
    "success_rate",
    "mpjpe_mm",
    "base_pos_err_cm",
    "base_ori_err_deg",
    "smoothness_mm_per_frame",
)


def _xp(*arrays):
    """jax.numpy when any input is a jax array, else numpy."""
    if "jax" in sys.modules:
        for a in arrays:
            if type(a).__module__.startswith("jax"):
                import jax.numpy as jnp

                return jnp
    return np


def quat_conj(q):
    """Conjugate of ``wxyz`` quaternions."""
    xp = _xp(q)
    q = xp.asarray(q)
    return q * xp.asarray([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_mul(a, b):
    """Hamilton product of ``wxyz`` quaternions (broadcasting)."""
    xp = _xp(a, b)
    a, b = xp.asarray(a), xp.asarray(b)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return xp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_angle(q_ref, q):
    """Rotation angle (rad, in [0, pi]) of ``conj(q_ref) * q``; sign- and norm-invariant."""
    xp = _xp(q_ref, q)
    q_ref, q = xp.asarray(q_ref), xp.asarray(q)
    e = quat_mul(quat_conj(q_ref), q)
    vec = xp.sqrt(xp.sum(e[..., 1:] ** 2, axis=-1))
    return 2.0 * xp.arctan2(vec, xp.abs(e[..., 0]))


def failure_terms(ref_root_pos, root_pos, ref_root_quat, root_quat, ref_body_z, body_z):
    """The three failure criteria per frame, as a dict of boolean arrays."""
    xp = _xp(ref_root_pos, root_pos, ref_root_quat, root_quat, ref_body_z, body_z)
    ref_root_pos, root_pos = xp.asarray(ref_root_pos), xp.asarray(root_pos)
    ref_body_z, body_z = xp.asarray(ref_body_z), xp.asarray(body_z)
    return {
        "root_height": xp.abs(root_pos[..., 2] - ref_root_pos[..., 2]) > ROOT_HEIGHT_THRESHOLD,
        "root_ori": quat_angle(ref_root_quat, root_quat) > ROOT_ORI_THRESHOLD,
        "body_height": xp.any(xp.abs(body_z - ref_body_z) > BODY_HEIGHT_THRESHOLD, axis=-1),
    }


def failure(ref_root_pos, root_pos, ref_root_quat, root_quat, ref_body_z, body_z):
    """Boolean per frame: True where any of the paper's failure criteria holds.

    Shapes: root positions ``(T, 3)``, root quaternions ``(T, 4)`` wxyz, body heights
    ``(T, B)``.
    """
    t = failure_terms(ref_root_pos, root_pos, ref_root_quat, root_quat, ref_body_z, body_z)
    return t["root_height"] | t["root_ori"] | t["body_height"]


def rollout_metrics(
    ref_root_pos,
    root_pos,
    ref_root_quat,
    root_quat,
    ref_body_pos,
    body_pos,
    actions,
    anchor: int | None = None,
) -> dict:
    """Metrics of one clip (see the module docstring for definitions).

    ``ref_body_pos``/``body_pos``: ``(T, B, 3)`` world positions of the tracked bodies;
    ``actions``: ``(T, N)`` policy outputs in rad; ``anchor``: index of the body that
    bodies are taken relative to for MPJPE (default: the root position).
    Returns success, failure_frame (-1 if none), failure_reason, n_frames,
    n_eval_frames and the four error metrics.
    """
    ref_root_pos = np.asarray(ref_root_pos, dtype=np.float64)
    root_pos = np.asarray(root_pos, dtype=np.float64)
    ref_root_quat = np.asarray(ref_root_quat, dtype=np.float64)
    root_quat = np.asarray(root_quat, dtype=np.float64)
    ref_body_pos = np.asarray(ref_body_pos, dtype=np.float64)
    body_pos = np.asarray(body_pos, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    n = root_pos.shape[0] if root_pos.ndim else 0
    if n == 0:
        raise ValueError("empty rollout")
    for name, arr, want in (
        ("ref_root_pos", ref_root_pos, (n, 3)),
        ("root_pos", root_pos, (n, 3)),
        ("ref_root_quat", ref_root_quat, (n, 4)),
        ("root_quat", root_quat, (n, 4)),
        ("body_pos", body_pos, (n, None, 3)),
        ("ref_body_pos", ref_body_pos, body_pos.shape),
        ("actions", actions, (n, None)),
    ):
        if arr.ndim != len(want) or any(w is not None and g != w for g, w in zip(arr.shape, want)):
            raise ValueError(f"{name}: shape {arr.shape}, expected {want} (None: any)")

    terms = failure_terms(
        ref_root_pos, root_pos, ref_root_quat, root_quat, ref_body_pos[..., 2], body_pos[..., 2]
    )
    failed = terms["root_height"] | terms["root_ori"] | terms["body_height"]
    if failed.any():
        f = int(np.argmax(failed))
        end = f + 1
        reason = "+".join(k for k, v in terms.items() if v[f])
    else:
        f, end, reason = -1, n, ""

    if anchor is None:
        a_ref, a = ref_root_pos[:end, None], root_pos[:end, None]
    else:
        a_ref, a = ref_body_pos[:end, anchor : anchor + 1], body_pos[:end, anchor : anchor + 1]
    rel_err = (body_pos[:end] - a) - (ref_body_pos[:end] - a_ref)
    mpjpe = float(np.linalg.norm(rel_err, axis=-1).mean()) * 1000.0
    pos = float(np.linalg.norm(root_pos[:end] - ref_root_pos[:end], axis=-1).mean()) * 100.0
    ori = float(np.degrees(quat_angle(ref_root_quat[:end], root_quat[:end])).mean())
    if end >= 2:
        smooth = float(np.linalg.norm(np.diff(actions[:end], axis=0), axis=-1).mean()) * 1000.0
    else:
        smooth = math.nan
    return {
        "success": f < 0,
        "failure_frame": f,
        "failure_reason": reason,
        "n_frames": n,
        "n_eval_frames": end,
        "mpjpe_mm": mpjpe,
        "base_pos_err_cm": pos,
        "base_ori_err_deg": ori,
        "smoothness_mm_per_frame": smooth,
    }


def aggregate(clips: Iterable[Mapping]) -> dict:
    """Per-set summary of per-clip dicts: n_clips, success_rate (0..1), tracked_frac (0..1: mean
    n_eval_frames / n_frames) and clip means.

    Error means run over all clips (each measured up to its failure frame); NaN entries
    (a one-frame clip has no smoothness) are left out of their mean.
    """
    clips = list(clips)
    if not clips:
        raise ValueError("aggregate: no clips")
    out = {
        "n_clips": len(clips),
        "success_rate": float(np.mean([bool(c["success"]) for c in clips])),
        # share of each window tracked before its failure (1 for a success): what separates
        # policies that all fail, where the error means cover different spans
        "tracked_frac": float(np.mean([c["n_eval_frames"] / max(c["n_frames"], 1) for c in clips])),
    }
    for k in METRIC_KEYS[1:]:
        v = np.asarray([c[k] for c in clips], dtype=np.float64)
        out[k] = float(np.mean(v[~np.isnan(v)])) if (~np.isnan(v)).any() else math.nan
    return out
