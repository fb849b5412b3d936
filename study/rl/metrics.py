"""Deployment metrics of the paper (Sec. 4.1.3) for one rollout against its reference.

Arrays run over frames (axis 0). Quaternions are ``wxyz``. Positions are in metres,
actions in radians (joint-position targets), frames at the control rate.

Failure criteria (the training termination rules, applied per frame, strict ``>``; the
thresholds and the tilt test are a ``Termination``, whose defaults are the paper's):

- root height error ``|z_root - z_root_ref| > 0.25`` m (z only);
- root orientation error ``> 0.8``: the paper's "the root orientation error exceeds 0.8
  (squared quaternion error, about 46 deg tilt)". Its two halves disagree; the default
  (``tilt="geodesic_sq"``) is the formula as the authors' released code computes it (its
  ``anchor_ori_full`` term): the squared geodesic angle of ``conj(q_ref) * q`` in rad^2, yaw
  included, so 0.8 fires past ``sqrt(0.8)`` rad = 51.2 deg (a 55 deg pitch or yaw fails, a
  50 deg pitch passes). Named options (``PRESETS``): ``release`` (the same error, threshold
  1.0: 57.3 deg), ``beyondmimic`` (``tilt="gravity_z"``: ``|g_ref,z - g_z|`` of unit gravity
  in the two root frames, yaw-free, 0.8 fires at 78.5 deg from upright), ``tilt_angle``
  (``tilt="angle"``: the angle between the two gravity directions, 0.8 rad = 45.8 deg,
  yaw-free) and ``tilt="geodesic"`` (the unsquared angle in rad);
- any tracked body height error ``|z_b - z_b_ref| > 0.3`` m (z only).

Per-clip metrics are averaged over frames ``0..f`` where ``f`` is the first failing
frame (inclusive), or over the whole clip when it never fails:

- ``mpjpe_mm``: mean over frames of the mean over the tracked bodies other than the
  root (or anchor) of ``||(p_b - p_anchor) - (p_b_ref - p_anchor_ref)||``, in mm. Bodies
  are taken relative to the root (or an anchor body) by translation only, the usual
  root-relative MPJPE, so global drift is left to the base errors; the root itself is
  left out of the mean (its relative error is zero by construction);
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
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, fields

import numpy as np

from study import quat, schema

TILTS = ("geodesic_sq", "gravity_z", "angle", "geodesic")


@dataclass(frozen=True)
class Termination:
    """The failure criterion (training termination and evaluation); defaults are the paper's."""

    root_height: float = 0.25  # m, |z_root - z_root_ref|
    root_tilt: float = 0.8  # rad^2 (geodesic_sq), |g_ref,z - g_z| (gravity_z) or rad (angle, geodesic)
    body_height: float = 0.3  # m, any tracked body's |z_b - z_b_ref|
    tilt: str = "geodesic_sq"  # geodesic_sq | gravity_z | angle | geodesic (module docstring)

    def __post_init__(self):
        for name in ("root_height", "root_tilt", "body_height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"env.termination.{name} must be a positive number, got {v!r}")
        if self.tilt not in TILTS:
            raise ValueError(f"env.termination.tilt {self.tilt!r}; valid: {', '.join(TILTS)}")

    @classmethod
    def from_dict(cls, d) -> "Termination":
        """From a table of fields, or a preset's name (``PRESETS``)."""
        if isinstance(d, str):
            if d not in PRESETS:
                raise ValueError(f"env.termination {d!r}; valid presets: {', '.join(PRESETS)}")
            return PRESETS[d]
        valid = {f.name for f in fields(cls)}
        unknown = set(d) - valid
        if unknown:
            raise ValueError(f"env.termination: unknown field(s) {sorted(unknown)}; valid: {sorted(valid)}")
        return cls(**d)


PAPER = Termination()
# The failure tests one can name (env.termination = "<name>"): the paper's formula as the release
# computes it (the default), the release's own threshold, BeyondMimic's test, the pure tilt angle.
PRESETS = {
    "paper": PAPER,
    "release": Termination(root_tilt=1.0, tilt="geodesic_sq"),
    "beyondmimic": Termination(root_tilt=0.8, tilt="gravity_z"),
    "tilt_angle": Termination(root_tilt=0.8, tilt="angle"),
}
RELEASE = PRESETS["release"]  # held-out success is also reported under it (eval.parquet *_release)

EVAL_COLUMNS = schema.EVAL_METRIC_COLUMNS  # what evaluation.evaluate writes per row (study.schema)

METRIC_KEYS = (
    "success_rate",
    "mpjpe_mm",
    "base_pos_err_cm",
    "base_ori_err_deg",
    "smoothness_mm_per_frame",
)


def tilt_error(ref_root_quat, root_quat, tilt: str = "geodesic_sq"):
    """The root orientation error the failure test compares with ``Termination.root_tilt``."""
    xp = quat.xp_of(ref_root_quat, root_quat)
    if tilt == "geodesic_sq":
        return quat.error_angle(ref_root_quat, root_quat) ** 2
    if tilt == "gravity_z":
        return xp.abs(quat.gravity_z(ref_root_quat) - quat.gravity_z(root_quat))
    if tilt == "angle":
        c = xp.sum(quat.gravity_in_frame(ref_root_quat) * quat.gravity_in_frame(root_quat), axis=-1)
        return xp.arccos(xp.clip(c, -1.0, 1.0))
    if tilt == "geodesic":
        return quat.error_angle(ref_root_quat, root_quat)
    raise ValueError(f"tilt {tilt!r}; valid: {', '.join(TILTS)}")


def failure_terms(ref_root_pos, root_pos, ref_root_quat, root_quat, ref_body_z, body_z, term: Termination = PAPER):
    """The three failure criteria per frame, as a dict of boolean arrays."""
    xp = quat.xp_of(ref_root_pos, root_pos, ref_root_quat, root_quat, ref_body_z, body_z)
    ref_root_pos, root_pos = xp.asarray(ref_root_pos), xp.asarray(root_pos)
    ref_body_z, body_z = xp.asarray(ref_body_z), xp.asarray(body_z)
    return {
        "root_height": xp.abs(root_pos[..., 2] - ref_root_pos[..., 2]) > term.root_height,
        "root_ori": tilt_error(ref_root_quat, root_quat, term.tilt) > term.root_tilt,
        "body_height": xp.any(xp.abs(body_z - ref_body_z) > term.body_height, axis=-1),
    }


def failure(ref_root_pos, root_pos, ref_root_quat, root_quat, ref_body_z, body_z, term: Termination = PAPER):
    """Boolean per frame: True where any of the failure criteria holds.

    Shapes: root positions ``(T, 3)``, root quaternions ``(T, 4)`` wxyz, body heights
    ``(T, B)``.
    """
    t = failure_terms(ref_root_pos, root_pos, ref_root_quat, root_quat, ref_body_z, body_z, term)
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
    term: Termination = PAPER,
) -> dict:
    """Metrics of one clip (see the module docstring for definitions).

    ``ref_body_pos``/``body_pos``: ``(T, B, 3)`` world positions of the tracked bodies;
    ``actions``: ``(T, N)`` policy outputs in rad; ``anchor``: index of the body that
    bodies are taken relative to for MPJPE (default: the root position, body 0, which is then
    left out of the mean like the anchor); ``term``: the failure criterion.
    Returns success, failure_frame (-1 if none), failure_reason (the tests that fired there, joined
    with '+'), failure_body (index into the tracked bodies of the one with the largest height error
    where the body-height test fired, else -1), n_frames, n_eval_frames and the four error metrics.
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
        ref_root_pos, root_pos, ref_root_quat, root_quat, ref_body_pos[..., 2], body_pos[..., 2], term
    )
    failed = terms["root_height"] | terms["root_ori"] | terms["body_height"]
    if failed.any():
        f = int(np.argmax(failed))
        end = f + 1
        reason = "+".join(k for k, v in terms.items() if v[f])
        # the tracked body furthest off in height where the body-height test fired (reporting only)
        body = int(np.argmax(np.abs(body_pos[f, :, 2] - ref_body_pos[f, :, 2]))) if terms["body_height"][f] else -1
    else:
        f, end, reason, body = -1, n, "", -1

    if anchor is None:
        a_ref, a = ref_root_pos[:end, None], root_pos[:end, None]
        skip = 0  # body 0 is the root
    else:
        a_ref, a = ref_body_pos[:end, anchor : anchor + 1], body_pos[:end, anchor : anchor + 1]
        skip = anchor
    rel_err = (body_pos[:end] - a) - (ref_body_pos[:end] - a_ref)
    keep = np.arange(body_pos.shape[1]) != skip
    if not keep.any():
        raise ValueError("MPJPE needs a tracked body besides the root")
    mpjpe = float(np.linalg.norm(rel_err[:, keep], axis=-1).mean()) * 1000.0
    pos = float(np.linalg.norm(root_pos[:end] - ref_root_pos[:end], axis=-1).mean()) * 100.0
    ori = float(np.degrees(quat.error_angle(ref_root_quat[:end], root_quat[:end])).mean())
    if end >= 2:
        smooth = float(np.linalg.norm(np.diff(actions[:end], axis=0), axis=-1).mean()) * 1000.0
    else:
        smooth = math.nan
    return {
        "success": f < 0,
        "failure_frame": f,
        "failure_reason": reason,
        "failure_body": body,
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
        # the same under the released code's failure test, where the clips carry it (evaluation)
        "success_rate_release": float(np.mean([bool(c["success_release"]) for c in clips]))
        if all("success_release" in c for c in clips) else math.nan,
        # share of each window tracked before its failure (1 for a success): what separates
        # policies that all fail, where the error means cover different spans
        "tracked_frac": float(np.mean([c["n_eval_frames"] / max(c["n_frames"], 1) for c in clips])),
    }
    for k in METRIC_KEYS[1:]:
        v = np.asarray([c[k] for c in clips], dtype=np.float64)
        out[k] = float(np.mean(v[~np.isnan(v)])) if (~np.isnan(v)).any() else math.nan
    return out


# Failure causes a held-out row counts (eval.parquet fail_* and window_fail_*): the test that fired at
# a failed rollout's first failing frame (failure_reason), or a diverged simulation.
CAUSES = dict(zip(("root_height", "root_ori", "body_height", "nonfinite"), schema.FAIL_CAUSES))  # reason -> cause
CAUSE_COLUMNS = schema.FAIL_COLUMNS


def failure_causes(clips: Iterable[Mapping], body_names: Sequence[str]) -> dict:
    """Counts of a set's failed rollouts by cause: ``fail_root_height``, ``fail_tilt``, ``fail_body_height``
    and ``fail_nonfinite`` (rollouts, int), and ``fail_top_body``: the tracked body (``body_names``, indexed
    by ``failure_body``) most often furthest off where the body-height test ended a rollout ("" if never;
    ties go to the first in body order).

    A rollout whose tests fired together counts under each of them; one stopped by the simulation's float32
    test at a frame whose float64 errors sit on a threshold (failure_reason "threshold") under none.
    """
    out = {f"fail_{c}": 0 for c in CAUSES.values()}
    bodies = np.zeros(len(body_names), np.int64)
    for c in clips:
        if c["success"]:
            continue
        reasons = str(c["failure_reason"]).split("+")
        for r in reasons:
            if r in CAUSES:
                out[f"fail_{CAUSES[r]}"] += 1
        b = int(c.get("failure_body", -1))
        if b >= 0 and "body_height" in reasons:
            if b >= len(body_names):
                raise ValueError(f"failure_body {b} of {c.get('name', 'a rollout')}: only {len(body_names)} tracked bodies")
            bodies[b] += 1
    out["fail_top_body"] = str(body_names[int(np.argmax(bodies))]) if bodies.any() else ""
    return out
