"""Robot-to-robot motion retargeting: scaled keypoints, differential IK (mink), grounded feet.

``retarget(motion, target)`` turns a Motion of one robot into a Motion of another and returns
it with a ``Report`` of its quality. Four steps:

1. **Keypoints, scaled** (``scaled_keypoints``). The canonical tracked bodies
   (``robot_config.BODY_KEYS``: pelvis, hips, knees, feet, torso, shoulders, elbows, hands) of the
   source clip become targets for the target robot. Heights are first taken from the clip's
   own floor (``stance``: sources ground their clips differently, by up to a few cm).
   ``s`` = target leg length / source leg length, where leg length is the height of the hip
   keypoints above the soles with every leg joint at zero (straight legs).

   - Root path: the hip centre scales by ``s`` about the first frame's ground point, in x, y
     and z (the same hip height as a fraction of the leg, so the same knee bend).
   - Orientations: each target body turns from its standing orientation by the world
     rotation the source body made from its own, ``q_t = q_s * conj(q_s0) * q_t0``; the
     MJCFs' body-frame conventions cancel.
   - Rigid links (pelvis from the hip centre; hips and torso from the pelvis; shoulders from
     the torso), per axis of the parent's frame: the target's standing offset plus ``s``
     times the source's deviation from its standing offset. Widths are the target's.
   - Arms: the source segment's direction with the target's segment length.
   - Feet: horizontally a rigid link of the pelvis in its heading (yaw) frame (the target's
     stance width plus scaled steps); vertically the target's ankle height plus ``s`` times
     the source foot's lift.
   - Stance lock, where the source foot is in stance (sole within ``stance_height`` of the
     floor, slower than ``stance_speed``): horizontally the target foot moves by ``s`` times
     the source foot's displacement since the stance began ("follow": a planted source foot
     gives a planted target foot, whatever the pelvis does; "fixed": not at all), vertically
     it sits so that its lowest sole point is on the floor at its target orientation. The
     corrections are interpolated through the swings.
   - Reach: where a foot target lies beyond the straight leg, everything but the feet comes
     down by the deficit (smoothed), so the IK need not trade feet against the pelvis.
   - Knees: the triangle of the target's thigh and shank between its hip and foot targets,
     bent the way the source's knee is (plus the target's constant lateral knee offset: H1).

2. **IK per frame** (``solve_ik``) with mink: a ``FrameTask`` per keypoint (position cost by
   body group, orientation cost for pelvis, torso and feet), ``RelativeFrameTask``s for the
   wrist (hand in elbow) and upper-arm twist (elbow in torso) that positions leave free, a
   ``PostureTask`` toward the standing pose and one toward the previous frame's solution
   (keeps the arm branch continuous through straight-elbow singularities),
   ``ConfigurationLimit`` for every joint range of the MJCF; the QP is solved by daqp,
   warm-started from the previous frame, ``iterations`` per frame (``first_iterations`` on the
   first, from the standing pose), stopping early when the step falls below ``step_tol``. A
   frame whose worst keypoint still misses by more than ``restart_error`` (an arm that went
   through a straight elbow onto the wrong side of a joint limit) is solved again from the
   standing joints, and that solution kept if it at least halves the weighted keypoint cost
   (``Report.ik_restarts``; at most one try per ``RESTART_WAIT`` frames).

3. **Closed chains** (Luna's ankles and waist). The IK runs on the full model with the loop
   closures (connect equalities) as *hard* equality constraints of the QP
   (``mink.EqualityConstraintTask`` passed as a constraint). The keypoint and posture tasks
   act on the serial joints (ankle pitch/roll, waist roll/pitch) and the rest of the tree;
   the motors and the rods' ball joints have no cost of their own and move only as the
   linearized loop closure makes them. So the motor angles, which ``ConfigurationLimit``
   bounds too, stay inside their ranges, which a serial-only solve followed by a loop closure
   cannot promise (Luna's motor ranges are the ankle-pitch range, so pitch plus roll at the
   edge would leave them). ``motion.from_qpos`` then runs ``solve_closed_chains``, which only
   removes the residual left by the linearization; the report gives the final residual.

4. **Grounding**: per frame the root moves vertically so that the lowest sole point of the
   feet in stance (per the source) touches z = 0; through flight phases the shift is
   interpolated, and no sole goes below the floor.

The Motion is ``motion.from_qpos(target, qpos, 50, name, source=f"retarget:{source}:{clip}")``
where ``clip`` is the source clip's own ``source`` (its file path), so ``motion.corpus``'s
held-out leak check still sees where a clip came from.

Cache (``retarget_corpus``, ``study motions retarget``): ``corpus.cache_dir(target, split)``,
i.e. ``results/cache/retarget/<target>/*.npz`` for ``train`` and
``results/cache/retarget/<target>/heldout/<static|lafan>/*.npz`` for the held-out sets, the
layout ``motion.corpus`` reads. Files are ``<clip>__<source robot>.npz``; ``quality.csv`` and
``quality.json`` beside them hold one row per clip. A clip from a held-out source is refused
for the train cache.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import re
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import mink
import mujoco
import numpy as np
import qpsolvers

from study import quat
from study.motions import corpus, motion as motion_mod
from study.robots import model as robots_mod
from study.robots import config as robot_config
from study.motions.motion import FPS, Motion

# Position and orientation cost of each keypoint group (the key's last word: "left_foot" -> foot).
DEFAULT_COSTS = (
    ("pelvis", 10.0, 2.0),
    ("torso", 2.0, 2.0),
    ("hip", 2.0, 0.0),
    ("knee", 2.0, 0.0),
    ("foot", 40.0, 1.0),
    ("shoulder", 2.0, 0.0),
    ("elbow", 3.0, 0.0),
    ("hand", 6.0, 0.0),
)
# Orientation of a body relative to another (mink RelativeFrameTask): the wrist and the upper-arm
# twist, which the keypoint positions leave free. The target is the relative rotation implied by
# the world-delta orientation rule applied to both bodies.
RELATIVE_COSTS = (("hand", "elbow", 0.3), ("elbow", "torso", 0.1))
STANCE_LOCKS = ("follow", "fixed", "off")
REACH_MARGIN = 1.0  # of the straight-leg hip-to-foot distance
RESTART_WAIT = 10  # frames between two IK restarts
POOR_ERROR_M = 0.25  # a frame whose worst keypoint misses by more than this is a poor frame
RANGE_TOL = 0.01  # rad (or m): a joint this close to an end of its range is at its limit
QUALITY_FIELDS = ("file", "clip", "source_robot", "target_robot", "source", "frames", "seconds", "scale",
                  "kp_err_mean_m", "kp_err_max_m", "foot_slide_cm_s", "source_foot_slide_cm_s", "stance_height_cm",
                  "penetration_cm", "stance_fraction", "ground_shift_cm", "limit_violations", "chain_residual_m",
                  "ik_restarts", "ik_seconds", "ik_fps", "poor_frames", "range_bound")


# ----------------------------------------------------------------------------- settings, report


@dataclass(frozen=True)
class Settings:
    """Retargeting settings; the defaults are the harness's."""

    iterations: int = 6  # IK iterations per frame (warm-started from the previous frame)
    first_iterations: int = 60  # on the first frame, from the standing pose
    step_tol: float = 1e-4  # stop a frame's iterations when max |dq| is below this (rad, m)
    solver: str = "daqp"
    damping: float = 1e-6  # Levenberg-Marquardt damping of the QP
    limit_gain: float = 0.95  # mink ConfigurationLimit gain
    posture_cost: float = 0.05  # toward the standing pose, per joint
    smooth_cost: float = 0.3  # toward the previous frame's solution, per joint (picks the branch at singularities)
    restart_error: float = 0.08  # m: a frame whose worst keypoint misses by more is also solved from standing
    costs: tuple = DEFAULT_COSTS  # (group, position cost, orientation cost)
    relative_costs: tuple = RELATIVE_COSTS  # (child group, parent group, orientation cost)
    stance_height: float = 0.03  # m above the clip's floor (source units)
    stance_speed: float = 0.3  # m/s, foot speed (source units)
    stance_min_frames: int = 3  # shorter stance runs (and shorter gaps) are removed
    stance_lock: str = "follow"  # follow | fixed | off (see scaled_keypoints)
    ground: bool = True  # heights from the clip's floor, no sole below it, root shift to the floor

    def __post_init__(self):
        if self.solver not in qpsolvers.available_solvers:
            raise ValueError(f"retarget: QP solver {self.solver!r} is not installed; valid: "
                             f"{', '.join(qpsolvers.available_solvers)}")
        groups = {k.split("_")[-1] for k in robot_config.BODY_KEYS}
        named = {c[0] for c in self.costs}
        if named != groups:
            raise ValueError(f"retarget: costs name groups {sorted(named)}; valid (all needed): {sorted(groups)}")
        for c in self.relative_costs:
            if len(c) != 3 or c[0] not in groups or c[1] not in groups or c[0] == c[1]:
                raise ValueError(f"retarget: relative_costs entry {c!r} must be (child, parent, cost) with two "
                                 f"different groups of {sorted(groups)}")
        if self.stance_lock not in STANCE_LOCKS:
            raise ValueError(f"retarget: stance_lock {self.stance_lock!r}; valid: {', '.join(STANCE_LOCKS)}")
        if self.iterations < 1 or self.first_iterations < 1:
            raise ValueError("retarget: iterations and first_iterations must be >= 1")


@dataclass(frozen=True)
class Report:
    """Quality of one retargeted clip."""

    clip: str
    source_robot: str
    target_robot: str
    source: str
    frames: int
    seconds: float
    scale: float  # leg-length ratio s
    kp_err_mean_m: float  # mean keypoint distance to the scaled targets (all bodies, all frames)
    kp_err_max_m: float
    kp_err_by_body_m: dict  # canonical key -> mean error
    foot_slide_cm_s: float  # mean horizontal speed of the feet while in stance (per the source)
    source_foot_slide_cm_s: float  # the same measure on the source clip
    stance_height_cm: float  # highest lowest-sole point of a stance foot
    penetration_cm: float  # deepest sole point below the floor (0 when none)
    stance_fraction: float  # fraction of (frame, foot) pairs in stance
    ground_shift_cm: float  # mean |vertical root shift| applied by grounding
    limit_violations: int  # (frame, joint) pairs outside the joint ranges (clipped by from_qpos)
    chain_residual_m: float  # max loop-closure residual (0 for serial robots)
    ik_restarts: int  # frames whose solution came from a restart at the standing joints
    ik_seconds: float
    ik_fps: float  # frames per second of the IK
    poor_frames: int = 0  # frames whose worst keypoint misses its target by more than POOR_ERROR_M
    range_bound: str = ""  # joints at an end of their range in most poor frames ("a,b"): the likely cause

    @property
    def poor(self) -> bool:
        """The target cannot follow the clip somewhere (e.g. a pose beyond its joint ranges)."""
        return self.poor_frames > 0

    def row(self, file: str = "") -> dict:
        """The flat fields (QUALITY_FIELDS order) for quality.csv, floats to 6 significant digits."""
        d = asdict(self)
        d["file"] = file
        return {k: float(f"{d[k]:.6g}") if isinstance(d[k], float) else d[k] for k in QUALITY_FIELDS}

    def line(self) -> str:
        poor = ""
        if self.poor:
            poor = f"  POOR: {self.poor_frames} frame(s) miss by > {100 * POOR_ERROR_M:.0f} cm"
            if self.range_bound:
                poor += f", at the range limit of {self.range_bound}"
        return (f"{self.frames:5d} fr  kp err {100 * self.kp_err_mean_m:5.2f}/{100 * self.kp_err_max_m:5.2f} cm  "
                f"slide {self.foot_slide_cm_s:5.2f} cm/s (src {self.source_foot_slide_cm_s:5.2f})  "
                f"stance h {self.stance_height_cm:4.2f} cm  limits {self.limit_violations}  "
                f"chain {self.chain_residual_m:.1e} m  IK {self.ik_fps:5.1f} fr/s{poor}")


@dataclass(frozen=True, eq=False)
class _Body:
    """A robot's standing geometry in canonical keys."""

    pos: dict  # key -> (3,) world position at the standing pose
    quat: dict  # key -> (4,)
    leg: float  # hip height above the soles with straight legs
    thigh: float
    shank: float
    upper_arm: float
    forearm: float
    sole_geoms: tuple  # (left ids, right ids) of the sole contact spheres
    sole_local: tuple  # (left (n, 3), right (n, 3)) their centres in the foot body frame
    sole_radius: float
    knee_lateral: tuple  # (left, right) knee offset off the hip-foot line, normal to the bend (H1: 5.7 cm)
    reach: float  # hip-to-foot keypoint distance with straight legs


_BODY_CACHE: dict = {}


def _body(robot) -> _Body:
    key = id(robot.mj_model)
    if key in _BODY_CACHE and _BODY_CACHE[key][0] is robot.mj_model:
        return _BODY_CACHE[key][1]
    model = robot.mj_model
    d = mujoco.MjData(model)
    d.qpos[:] = robot.default_qpos
    mujoco.mj_kinematics(model, d)
    P = {k: d.xpos[i].copy() for k, i in zip(robot.body_keys, robot.tracked_body_ids)}
    Q = {k: d.xquat[i].copy() for k, i in zip(robot.body_keys, robot.tracked_body_ids)}

    def seg(a, b):
        return 0.5 * sum(float(np.linalg.norm(P[f"{s}_{b}"] - P[f"{s}_{a}"])) for s in ("left", "right"))

    thigh, shank = seg("hip", "knee"), seg("knee", "foot")
    soles = tuple(tuple(g for g in range(model.ngeom) if model.geom(g).name.startswith(f"{side}_foot_contact"))
                  for side in ("left", "right"))
    if not all(soles):
        raise ValueError(f"robot {robot.name}: the built model has no sole contact geoms '<side>_foot_contact*'")
    # Leg length: the height of the hip keypoints above the soles with every leg joint (and the
    # serial joints of closed chains) at zero, i.e. straight legs: the highest the hips can go.
    q = np.array(robot.default_qpos, np.float64)
    legs = [a for a, g in zip(robot.qpos_adr, robot.groups) if g == "leg"]
    legs += [model.jnt_qposadr[model.joint(j).id] for ch in robot.closed_chains for j in ch.serial_mjcf
             if "ankle" in j or "knee" in j or "hip" in j]
    q[legs] = 0.0
    d.qpos[:] = q
    mujoco.mj_kinematics(model, d)
    sole = min(float(d.geom_xpos[list(g), 2].min()) for g in soles) - float(robot.physics.sphere_radius)
    ih = [robot.body_keys.index("left_hip"), robot.body_keys.index("right_hip")]
    leg = float(d.xpos[robot.tracked_body_ids[ih], 2].mean()) - sole
    i_f = [robot.body_keys.index("left_foot"), robot.body_keys.index("right_foot")]
    reach = float(np.linalg.norm(d.xpos[robot.tracked_body_ids[i_f]] - d.xpos[robot.tracked_body_ids[ih]], axis=-1).min())
    for side, ids in zip(("left", "right"), soles):
        if any(int(model.geom_bodyid[g]) != model.body(robot.feet[0 if side == "left" else 1]).id for g in ids):
            raise ValueError(f"robot {robot.name}: the {side} sole contact geoms are not on the foot body")
    local = tuple(np.array([model.geom_pos[g] for g in ids]) for ids in soles)
    lateral = []
    for side in ("left", "right"):
        u, _ = _unit(P[f"{side}_foot"] - P[f"{side}_hip"])
        k = P[f"{side}_knee"] - P[f"{side}_hip"]
        fwd = np.array([1.0, 0.0, 0.0]) - u[0] * u
        lateral.append(float((k - (k @ u) * u) @ np.cross(u, _unit(fwd)[0])))
    out = _Body(P, Q, leg, thigh, shank, seg("shoulder", "elbow"), seg("elbow", "hand"),
                soles, local, float(robot.physics.sphere_radius), tuple(lateral), reach)
    _BODY_CACHE[key] = (robot.mj_model, out)  # the model is held, so its id is not reused
    return out


def leg_scale(source, target) -> float:
    """s: target leg length over source leg length (hip height above the soles with straight legs)."""
    return _body(_robot(target)).leg / _body(_robot(source)).leg


def _robot(r):
    return robots_mod.load(r) if isinstance(r, str) else r


def _source_qpos(source, m: Motion) -> np.ndarray | None:
    if m.qpos is not None and m.qpos.shape[1] == source.mj_model.nq:
        return np.asarray(m.qpos, np.float64)
    if source.closed_chains:
        return None  # motor coordinates only: the serial joints are unknown
    q = np.tile(source.default_qpos, (m.num_frames, 1))
    q[:, :3], q[:, 3:7], q[:, source.qpos_adr] = m.root_pos, m.root_quat, m.joint_pos
    return q


def sole_heights(robot, qpos: np.ndarray) -> np.ndarray:
    """(F, 2) lowest sole point (contact sphere bottom) of the left and right foot per frame."""
    robot = _robot(robot)
    b = _body(robot)
    model = robot.mj_model
    d = mujoco.MjData(model)
    out = np.empty((qpos.shape[0], 2))
    for f in range(qpos.shape[0]):
        d.qpos[:] = qpos[f]
        mujoco.mj_kinematics(model, d)
        for k in (0, 1):
            out[f, k] = d.geom_xpos[list(b.sole_geoms[k]), 2].min() - b.sole_radius
    return out


def _clean_runs(mask: np.ndarray, min_len: int) -> np.ndarray:
    """Fill gaps shorter than min_len inside stance, then drop stance runs shorter than min_len."""
    mask = mask.copy()
    for value in (False, True):
        F = mask.size
        i = 0
        while i < F:
            j = i
            while j < F and mask[j] == mask[i]:
                j += 1
            if mask[i] == value and j - i < min_len and (value is True or (i > 0 and j < F)):
                mask[i:j] = not value
            i = j
    return mask


def stance(source, m: Motion, settings: Settings | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Stance mask (F, 2) of the source clip's feet, their sole heights above its floor (F, 2), the floor (m).

    Sources ground their clips differently (a few cm either way), so the floor is estimated:
    first the 2nd percentile of the lower sole per frame, then twice the median sole height
    over the stance frames. A foot is in stance within ``stance_height`` of the floor while its
    speed is below ``stance_speed``; runs and gaps shorter than ``stance_min_frames`` go.
    Closed-chain sources without a full qpos use the foot body heights instead of the soles.
    """
    settings = settings or Settings()
    source = _robot(source)
    q = _source_qpos(source, m)
    feet = [source.body_keys.index("left_foot"), source.body_keys.index("right_foot")]
    if q is not None:
        h = sole_heights(source, q)
    else:
        b = _body(source)
        h = m.body_pos[:, feet, 2] - np.array([b.pos["left_foot"][2], b.pos["right_foot"][2]])
    p = m.body_pos[:, feet]
    speed = np.linalg.norm(np.gradient(p, 1.0 / m.fps, axis=0), axis=-1) if m.num_frames > 1 else np.zeros((1, 2))
    # Two passes: a first floor from the lowest soles, then the median sole height in stance.
    floor = float(np.percentile(h.min(1), 2))
    for _ in range(2):
        mask = ((h - floor) < settings.stance_height) & (speed < settings.stance_speed)
        mask = np.stack([_clean_runs(mask[:, k], settings.stance_min_frames) for k in (0, 1)], 1)
        if mask.any():
            floor = float(np.median(h[mask]))
    mask = ((h - floor) < settings.stance_height) & (speed < settings.stance_speed)
    mask = np.stack([_clean_runs(mask[:, k], settings.stance_min_frames) for k in (0, 1)], 1)
    return mask, h - floor, floor


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    out, F, i = [], mask.size, 0
    while i < F:
        if mask[i]:
            j = i
            while j < F and mask[j]:
                j += 1
            out.append((i, j))
            i = j
        else:
            i += 1
    return out


def foot_slide(pos_xy: np.ndarray, mask: np.ndarray, fps: float = FPS) -> float:
    """Mean horizontal speed (cm/s) of the feet (F, 2, 2) between consecutive frames both in stance (F, 2)."""
    both = mask[1:] & mask[:-1]
    if not both.any():
        return 0.0
    v = np.linalg.norm(np.diff(pos_xy, axis=0), axis=-1) * fps
    return float(100.0 * v[both].mean())


# ----------------------------------------------------------------------------- keypoints


def scaled_keypoints(m: Motion, source, target, settings: Settings | None = None,
                     stance_mask: np.ndarray | None = None, floor: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Keypoint targets for ``target``: positions (F, B, 3) and orientations (F, B, 4), BODY_KEYS order.

    See the module docstring for the rule. ``stance_mask`` (F, 2) enables the stance lock;
    ``floor`` is the height of the source clip's floor (heights are taken from it).
    """
    settings = settings or Settings()
    source, target = _robot(source), _robot(target)
    bs, bt = _body(source), _body(target)
    s = bt.leg / bs.leg
    keys = robot_config.BODY_KEYS
    ix = {k: source.body_keys.index(k) for k in keys}
    P = {k: np.asarray(m.body_pos[:, ix[k]], np.float64) - [0.0, 0.0, floor] for k in keys}
    Q = {k: quat.continuous(np.asarray(m.body_quat[:, ix[k]], np.float64)) for k in keys}
    F = m.num_frames
    out_p = {}
    out_q = {}
    for k in keys:  # orientations: the source's rotation from standing, applied to the target's standing
        off = quat.mul(quat.conj(bs.quat[k]), bt.quat[k])
        out_q[k] = quat.mul(Q[k], np.broadcast_to(off, (F, 4)))

    def rigid(child, parent_pos_s, parent_quat_s, parent_pos0_s, parent_quat0_s, parent_pos_t, parent_quat_t,
              parent_pos0_t, parent_quat0_t):
        d_s = quat.rotate_inv(parent_quat_s, P[child] - parent_pos_s)
        d0_s = quat.rotate_inv(parent_quat0_s, bs.pos[child] - parent_pos0_s)
        d0_t = quat.rotate_inv(parent_quat0_t, bt.pos[child] - parent_pos0_t)
        return parent_pos_t + quat.rotate(parent_quat_t, d0_t + s * (d_s - d0_s))

    # Root path: the hip centre, scaled about the first frame's ground point.
    c_s = 0.5 * (P["left_hip"] + P["right_hip"])
    c0_s = 0.5 * (bs.pos["left_hip"] + bs.pos["right_hip"])
    c0_t = 0.5 * (bt.pos["left_hip"] + bt.pos["right_hip"])
    o = np.array([c_s[0, 0], c_s[0, 1], 0.0])
    c_t = o + s * (c_s - o)
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    out_p["pelvis"] = rigid("pelvis", c_s, Q["pelvis"], c0_s, bs.quat["pelvis"], c_t, out_q["pelvis"], c0_t,
                            bt.quat["pelvis"])
    for k in ("left_hip", "right_hip", "torso"):
        out_p[k] = rigid(k, P["pelvis"], Q["pelvis"], bs.pos["pelvis"], bs.quat["pelvis"], out_p["pelvis"],
                         out_q["pelvis"], bt.pos["pelvis"], bt.quat["pelvis"])
    for k in ("left_shoulder", "right_shoulder"):
        out_p[k] = rigid(k, P["torso"], Q["torso"], bs.pos["torso"], bs.quat["torso"], out_p["torso"],
                         out_q["torso"], bt.pos["torso"], bt.quat["torso"])
    h_s, h_t = quat.heading(Q["pelvis"]), quat.heading(out_q["pelvis"])
    for side in ("left", "right"):
        # Arms: the source segment's direction with the target's segment length.
        for a, b_, ratio in (("shoulder", "elbow", bt.upper_arm / bs.upper_arm),
                             ("elbow", "hand", bt.forearm / bs.forearm)):
            out_p[f"{side}_{b_}"] = out_p[f"{side}_{a}"] + ratio * (P[f"{side}_{b_}"] - P[f"{side}_{a}"])
    # Feet: rigid links of the pelvis in its heading frame horizontally, scaled lift vertically.
    for k in ("left_foot", "right_foot"):
        xy = rigid(k, P["pelvis"], h_s, bs.pos["pelvis"], ident, out_p["pelvis"], h_t, bt.pos["pelvis"], ident)
        z = bt.pos[k][2] + s * (P[k][:, 2] - bs.pos[k][2])
        out_p[k] = np.concatenate([xy[:, :2], z[:, None]], 1)
    # Stance lock, per stance run of the source: horizontally the target foot moves by s times the
    # source foot's displacement since the run began ("follow": a planted source foot gives a
    # planted target foot, whatever the pelvis does) or not at all ("fixed"), from the anchor
    # closest to the scaled positions; vertically it sits at the height that puts its lowest sole
    # point on the floor at its target orientation. The corrections are interpolated through the
    # swings between runs. In every frame no sole point goes below the floor (some sources push a
    # landing foot into it).
    gain = 1.0 if settings.stance_lock == "follow" else 0.0
    allf = np.arange(F)
    for side_i, k in enumerate(("left_foot", "right_foot")):
        local = bt.sole_local[side_i]
        rot = quat.rotate(out_q[k][:, None, :], np.broadcast_to(local, (F,) + local.shape))
        z_floor = bt.sole_radius - rot[..., 2].min(1)
        runs = _runs(stance_mask[:, side_i]) if stance_mask is not None and settings.stance_lock != "off" else []
        if runs:
            frames, deltas = [], []
            for a, b_ in runs:
                disp = gain * s * (P[k][a:b_, :2] - P[k][a, :2])
                anchor = (out_p[k][a:b_, :2] - disp).mean(0)
                lock = np.concatenate([anchor + disp, z_floor[a:b_, None]], 1)
                frames.append(np.arange(a, b_))
                deltas.append(lock - out_p[k][a:b_])
            fr = np.concatenate(frames)
            dl = np.concatenate(deltas)
            out_p[k] = out_p[k] + np.stack([np.interp(allf, fr, dl[:, i]) for i in range(3)], 1)
        if settings.ground:
            out_p[k][:, 2] = np.maximum(out_p[k][:, 2], z_floor)
    # Reach: where a foot target is farther from its hip than the straight leg reaches (a
    # straight-legged source whose foot was lowered onto the floor, or a target with relatively
    # shorter legs), everything but the feet comes down by the deficit (max over a few frames,
    # smoothed), so the IK need not trade the feet against the pelvis.
    drop = np.zeros(F)
    reach = REACH_MARGIN * bt.reach
    for side in ("left", "right"):
        d = out_p[f"{side}_foot"] - out_p[f"{side}_hip"]
        dxy = np.minimum(np.linalg.norm(d[:, :2], axis=-1), reach)
        drop = np.maximum(drop, -np.sqrt(reach ** 2 - dxy ** 2) - d[:, 2])
    if (drop > 0).any():
        drop = _smooth_max(np.clip(drop, 0.0, 0.3 * bt.leg), 3)
        for k in keys:
            if k in out_p and not k.endswith("_foot"):
                out_p[k] = out_p[k] - drop[:, None] * [0.0, 0.0, 1.0]
    # Knees: the triangle of the target's thigh and shank between its hip and foot targets,
    # bent the way the source's knee is (off the source's hip-foot line).
    fwd = quat.rotate(h_s, np.broadcast_to([1.0, 0.0, 0.0], (F, 3)))
    for side in ("left", "right"):
        hip, knee, foot = (f"{side}_{x}" for x in ("hip", "knee", "foot"))
        i = 0 if side == "left" else 1
        out_p[knee] = _knee(out_p[hip], out_p[foot], P[hip], P[knee], P[foot], bt.thigh, bt.shank, fwd,
                            bs.knee_lateral[i], bt.knee_lateral[i])
    pos = np.stack([out_p[k] for k in keys], 1)
    rot = np.stack([out_q[k] for k in keys], 1)
    return pos, rot


def _smooth_max(x: np.ndarray, w: int) -> np.ndarray:
    """A running max over +-w frames, then a running mean over +-w frames (>= x where x is flat)."""
    F = x.size
    pad = np.concatenate([np.full(w, x[0]), x, np.full(w, x[-1])])
    mx = np.max(np.stack([pad[i:i + F] for i in range(2 * w + 1)]), 0)
    pad = np.concatenate([np.full(w, mx[0]), mx, np.full(w, mx[-1])])
    return np.convolve(pad, np.ones(2 * w + 1) / (2 * w + 1), mode="valid")


def _unit(v, eps=1e-9):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, eps), n[..., 0]


def _perp(v, u):
    """The part of v normal to the unit vectors u."""
    return v - np.sum(v * u, -1, keepdims=True) * u


def _knee(hip_t, foot_t, hip_s, knee_s, foot_s, thigh, shank, fwd, lateral_s, lateral_t):
    """Knee positions (F, 3) with |knee - hip| = thigh and |foot - knee| = shank (where reachable).

    The knee sits off the hip-foot line u by ``r`` along the bend direction n (the source's,
    forward for a straight leg) and by the target's constant ``lateral_t`` along u x n.
    """
    u_t, c = _unit(foot_t - hip_t)
    u_s, _ = _unit(foot_s - hip_s)
    n = _perp(knee_s - hip_s, u_s)  # the source's bend off its hip-foot line, less its lateral offset
    n = n - lateral_s * _unit(np.cross(u_s, _unit(_perp(fwd, u_s))[0]))[0]
    n = np.where(np.linalg.norm(n, axis=-1, keepdims=True) > 1e-3, n, fwd)  # straight leg: forward
    n, _ = _unit(_perp(n, u_t))
    m, _ = _unit(np.cross(u_t, n))
    reach = math.sqrt(max(thigh ** 2 - lateral_t ** 2, 0.0)) + math.sqrt(max(shank ** 2 - lateral_t ** 2, 0.0))
    c = np.clip(c, abs(thigh - shank) + 1e-6, reach)
    x = (thigh ** 2 - shank ** 2 + c ** 2) / (2 * c)
    r = np.sqrt(np.maximum(thigh ** 2 - lateral_t ** 2 - x ** 2, 0.0))
    return hip_t + x[:, None] * u_t + r[:, None] * n + lateral_t * m


# ----------------------------------------------------------------------------- IK


def _chain_joints(robot) -> set[int]:
    """Joints of the closed-chain linkages that are not serial: motors and passive rod joints."""
    model = robot.mj_model
    actuated = set(robot.mjcf_joint_names)
    motors = {m for ch in robot.closed_chains for m in ch.motor_mjcf}
    serial = {s for ch in robot.closed_chains for s in ch.serial_mjcf}
    out = set()
    for j in range(model.njnt):
        name = model.joint(j).name
        if int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE):
            continue
        if name in motors or (name not in actuated and name not in serial):
            out.add(j)
    return out


def _ndof(model, j) -> int:
    return {int(mujoco.mjtJoint.mjJNT_FREE): 6, int(mujoco.mjtJoint.mjJNT_BALL): 3}.get(int(model.jnt_type[j]), 1)


def solve_ik(target, pos: np.ndarray, quat: np.ndarray, settings: Settings | None = None) -> np.ndarray:
    """qpos (F, nq) of ``target`` tracking keypoint targets (F, B, 3) / (F, B, 4) in BODY_KEYS order."""
    return _solve_ik(target, pos, quat, settings)[0]


def _solve_ik(target, pos, body_quat, settings=None) -> tuple[np.ndarray, int]:
    """``solve_ik`` and the number of frames taken from a restart."""
    settings = settings or Settings()
    target = _robot(target)
    model = target.mj_model
    costs = {g: (p, o) for g, p, o in settings.costs}
    tasks = []
    for k, body in zip(target.body_keys, target.tracked_bodies):
        pc, oc = costs[k.split("_")[-1]]
        tasks.append(mink.FrameTask(body, "body", position_cost=pc, orientation_cost=oc))
    own = np.ones(model.nv)  # dofs with a posture cost of their own: not the chain motors and rods
    constraints = None
    if model.neq:
        for j in _chain_joints(target):
            a = model.jnt_dofadr[j]
            own[a:a + _ndof(model, j)] = 0.0
        constraints = [mink.EqualityConstraintTask(model, cost=1.0)]
    relative = []  # (task, child index, parent index)
    keys = list(target.body_keys)
    for child, parent, cost in settings.relative_costs:
        if cost <= 0:
            continue
        for side in ("left_", "right_", ""):
            c, p = side + child, (side + parent if side + parent in keys else parent)
            if c in keys and p in keys:
                ci, pi = keys.index(c), keys.index(p)
                relative.append((mink.RelativeFrameTask(target.tracked_bodies[ci], "body", target.tracked_bodies[pi],
                                                        "body", position_cost=0.0, orientation_cost=cost), ci, pi))
    posture = mink.PostureTask(model, cost=settings.posture_cost * own)
    posture.set_target(target.default_qpos)
    # A second posture task, toward the previous frame: where the keypoints leave joints free
    # (upper-arm twist with a straight elbow) the solution follows continuously instead of
    # snapping to another branch.
    smooth = mink.PostureTask(model, cost=settings.smooth_cost * own)
    limits = [mink.ConfigurationLimit(model, gain=settings.limit_gain)]

    F = pos.shape[0]
    b = _body(target)
    q0 = np.array(target.default_qpos, np.float64)
    yaw0 = quat.heading(body_quat[0, target.body_keys.index("pelvis")])
    q0[3:7] = yaw0
    ip = target.body_keys.index("pelvis")
    q0[:3] = pos[0, ip] - quat.rotate(yaw0, b.pos["pelvis"] - target.default_qpos[:3])
    cfg = mink.Configuration(model, q0)
    ids = np.asarray(target.tracked_body_ids)
    wpos = np.array([costs[k.split("_")[-1]][0] for k in target.body_keys])

    def iterate(n, task_list):
        for _ in range(n):
            try:
                v = mink.solve_ik(cfg, task_list, 1.0, settings.solver, settings.damping, limits=limits,
                                  constraints=constraints)
            except mink.NoSolutionFound:
                if constraints is None:
                    raise
                # The linearized loop closure and the limits disagree (drift): re-close and go on.
                cfg.update(motion_mod.solve_closed_chains(target, cfg.q[None], target.name)[0])
                continue
            cfg.integrate_inplace(v, 1.0)
            if np.abs(v).max() < settings.step_tol:
                break
        e = np.linalg.norm(cfg.data.xpos[ids] - pos[f], axis=-1)
        return float(e.max()), float(np.sum((wpos * e) ** 2))

    out = np.empty((F, model.nq))
    restarts, next_try = 0, 1
    for f in range(F):
        for i, task in enumerate(tasks):
            task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3(body_quat[f, i]), pos[f, i]))
        for task, ci, pi in relative:
            task.set_target(mink.SE3.from_rotation(mink.SO3(quat.mul(quat.conj(body_quat[f, pi]), body_quat[f, ci]))))
        base = tasks + [task for task, _, _ in relative] + [posture]
        warm = base
        if f > 0 and settings.smooth_cost > 0:
            smooth.set_target(out[f - 1])
            warm = base + [smooth]
        worst, cost = iterate(settings.first_iterations if f == 0 else settings.iterations, warm)
        if f >= next_try and worst > settings.restart_error:
            # Stuck (an arm that went through a straight elbow onto the wrong side of a joint
            # limit, say): solve the frame again from the standing joints. The restart is kept
            # only if it at least halves the weighted keypoint cost, so frames the target simply
            # cannot reach do not flip between solutions; after a try, wait RESTART_WAIT frames.
            kept = cfg.q.copy()
            fresh = np.array(target.default_qpos, np.float64)
            fresh[:7] = kept[:7]
            cfg.update(fresh)
            _, cost2 = iterate(settings.first_iterations, base)
            if cost2 < 0.5 * cost:
                restarts += 1
            else:
                cfg.update(kept)
            next_try = f + RESTART_WAIT
        out[f] = cfg.q
    return out, restarts


def ground(target, qpos: np.ndarray, stance_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shift the root vertically so the lowest sole of the stance feet touches z = 0.

    Frames without a stance foot take the shift interpolated from their neighbours; no sole
    goes below the floor. Returns (qpos, shift (F,), sole heights after the shift (F, 2)).
    """
    h = sole_heights(target, qpos)
    F = qpos.shape[0]
    any_st = stance_mask.any(1)
    low = np.where(stance_mask, h, np.inf).min(1)
    if any_st.any():
        shift = np.interp(np.arange(F), np.flatnonzero(any_st), -low[any_st])
    else:
        shift = -h.min(1)
    shift = np.maximum(shift, -h.min(1))  # no penetration
    q = qpos.copy()
    q[:, 2] += shift
    return q, shift, h + shift[:, None]


def _chain_residual(robot, qpos: np.ndarray) -> float:
    model = robot.mj_model
    if not model.neq:
        return 0.0
    d = mujoco.MjData(model)
    worst = 0.0
    for f in range(qpos.shape[0]):
        d.qpos[:] = qpos[f]
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        mujoco.mj_makeConstraint(model, d)
        rows = d.efc_type[:d.nefc] == int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)
        if rows.any():
            worst = max(worst, float(np.abs(d.efc_pos[:d.nefc][rows]).max()))
    return worst


# ----------------------------------------------------------------------------- public


def retarget(m: Motion, target, settings: Settings | None = None, source=None,
             name: str | None = None) -> tuple[Motion, Report]:
    """Retarget ``m`` (a Motion of its robot) to ``target``; returns the new Motion and its Report."""
    settings = settings or Settings()
    target = _robot(target)
    source = _robot(source if source is not None else m.robot)
    if source.name != m.robot:
        raise ValueError(f"retarget: motion {m.name!r} is for {m.robot!r}, not the given source {source.name!r}")
    if abs(m.fps - FPS) > 1e-9:
        raise ValueError(f"retarget: motion {m.name!r} is at {m.fps} fps; expected {FPS} (use motion.from_qpos)")
    mask, _, floor = stance(source, m, settings)
    pos, quat = scaled_keypoints(m, source, target, settings, mask, floor if settings.ground else 0.0)
    t0 = time.perf_counter()
    qpos, restarts = _solve_ik(target, pos, quat, settings)
    ik_s = time.perf_counter() - t0
    shift = np.zeros(m.num_frames)
    if settings.ground:
        qpos, shift, _ = ground(target, qpos, mask)
    clip_src = m.source or m.name
    out = motion_mod.from_qpos(target, qpos, FPS, name or m.name, f"retarget:{source.name}:{clip_src}")
    soles = sole_heights(target, out.qpos)
    err = np.linalg.norm(out.body_pos - pos, axis=-1)  # (F, B)
    feet_t = [target.body_keys.index("left_foot"), target.body_keys.index("right_foot")]
    feet_s = [source.body_keys.index("left_foot"), source.body_keys.index("right_foot")]
    poor = err.max(axis=1) > POOR_ERROR_M
    report = Report(
        clip=out.name, source_robot=source.name, target_robot=target.name, source=clip_src, frames=out.num_frames,
        seconds=float(out.duration), scale=float(_body(target).leg / _body(source).leg),
        kp_err_mean_m=float(err.mean()), kp_err_max_m=float(err.max()),
        kp_err_by_body_m={k: float(err[:, i].mean()) for i, k in enumerate(target.body_keys)},
        foot_slide_cm_s=foot_slide(out.body_pos[:, feet_t, :2], mask, FPS),
        source_foot_slide_cm_s=foot_slide(m.body_pos[:, feet_s, :2], mask, FPS),
        stance_height_cm=float(100 * soles[mask].max()) if mask.any() else 0.0,
        penetration_cm=float(100 * max(0.0, -soles.min())), stance_fraction=float(mask.mean()),
        ground_shift_cm=float(100 * np.abs(shift).mean()),
        limit_violations=int(sum(c.frames for c in out.clipped.joints)),
        chain_residual_m=_chain_residual(target, out.qpos), ik_restarts=restarts, ik_seconds=float(ik_s),
        ik_fps=float(m.num_frames / max(ik_s, 1e-9)), poor_frames=int(poor.sum()),
        range_bound=",".join(range_bound(target, out.qpos[poor])))
    return out, report


def range_bound(robot, qpos: np.ndarray) -> list[str]:
    """Hinge and slide joints within RANGE_TOL of an end of their range in more than half of the
    frames ``qpos`` (F, nq), most often first: where a retarget misses, the pose it could not reach."""
    mj = robot.mj_model
    if qpos.shape[0] == 0:
        return []
    counts = {}
    for j in motion_mod.scalar_joints(mj):
        if not mj.jnt_limited[j]:
            continue
        lo, hi = mj.jnt_range[j]
        q = qpos[:, mj.jnt_qposadr[j]]
        n = int(np.sum((q - lo < RANGE_TOL) | (hi - q < RANGE_TOL)))
        if 2 * n > qpos.shape[0]:
            counts[mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_JOINT, j)] = n
    return sorted(counts, key=lambda k: -counts[k])


_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def _cached_source(path: Path) -> str | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            return str(z["source"])
    except Exception:
        return None


def cache_file(out_dir: Path, m: Motion, source_robot: str, used: set) -> Path:
    """``<clip>__<source robot>.npz``, or ``<clip>_<hash of its source>__<source robot>.npz`` when
    another clip of that name came first in this run or already sits in the folder."""
    stem = _SAFE.sub("_", m.name).strip("_") or "clip"
    path = Path(out_dir) / f"{stem}__{source_robot}.npz"
    want = f"retarget:{source_robot}:{m.source or m.name}"
    if stem in used or (path.is_file() and _cached_source(path) != want):
        stem = f"{stem}_{hashlib.sha1((m.source or m.name).encode()).hexdigest()[:8]}"
        path = Path(out_dir) / f"{stem}__{source_robot}.npz"
    used.add(stem)
    return path


def _is_heldout(src: str) -> bool:
    return "/heldout/" in src.replace("\\", "/")


def _read_quality(out_dir: Path) -> dict:
    p = Path(out_dir) / "quality.json"
    if not p.is_file():
        return {}
    try:
        return {r["file"]: r for r in json.loads(p.read_text())}
    except (ValueError, KeyError, TypeError):
        return {}


def _write_quality(out_dir: Path, rows: dict) -> None:
    out_dir = Path(out_dir)
    ordered = [rows[k] for k in sorted(rows)]
    (out_dir / "quality.json").write_text(json.dumps(ordered, indent=1))
    with open(out_dir / "quality.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=QUALITY_FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows(ordered)


@dataclass(frozen=True)
class ClipResult:
    """What happened to one clip in a corpus run: status ``ok``, ``cached`` or ``failed``."""

    path: Path
    status: str
    report: Report | None = None
    error: str = ""


def retarget_motions(motions, source_robot, target_robot, out_dir, split: str = "train", force: bool = False,
                     settings: Settings | None = None, echo=None) -> list[ClipResult]:
    """Retarget clips into ``out_dir`` (one NPZ each; skipped when present unless ``force``).

    A clip whose source lies under ``heldout/`` is refused for the ``train`` split (nothing
    held out may enter a training corpus). A clip that fails is reported and the run goes on.
    ``quality.csv`` / ``quality.json`` in ``out_dir`` are updated after every clip.
    """
    if split not in corpus.SPLITS:
        raise ValueError(f"unknown split {split!r}; valid: {', '.join(corpus.SPLITS)}")
    source, target = _robot(source_robot), _robot(target_robot)
    motions = list(motions)
    out_dir = Path(out_dir)
    train_cache = corpus.cache_dir(target.name, "train").resolve()
    if split == "train" or out_dir.resolve() == train_cache:
        leaked = [m.source for m in motions if _is_heldout(m.source)]
        if leaked:
            raise ValueError(f"retarget: {len(leaked)} clip(s) come from held-out sources (e.g. {leaked[0]}); they "
                             f"cannot go into the training cache {out_dir}")
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = _read_quality(out_dir)
    used: set = set()
    results = []
    for m in motions:
        path = cache_file(out_dir, m, source.name, used)
        if path.is_file() and not force:
            results.append(ClipResult(path, "cached"))
            if echo:
                echo(f"cached  {path.name}")
            continue
        try:
            out, rep = retarget(m, target, settings, source)
        except (ValueError, RuntimeError, mink.MinkError) as e:
            results.append(ClipResult(path, "failed", error=f"{type(e).__name__}: {e}"))
            if echo:
                echo(f"FAILED  {path.name}: {type(e).__name__}: {e}")
            continue
        motion_mod.save(out, path, target, derived=False)  # qpos only: load_npz rebuilds the rest
        rows[path.name] = dict(rep.row(path.name), kp_err_by_body_m=rep.kp_err_by_body_m)
        _write_quality(out_dir, rows)
        results.append(ClipResult(path, "ok", rep))
        if echo:
            echo(f"{'poor' if rep.poor else 'ok':8s}{path.name}: {rep.line()}")
    return results


def retarget_corpus(source_robot, target_robot, split: str = "train", out_dir=None, force: bool = False,
                    settings: Settings | None = None, motions_dir=None, echo=None) -> list[ClipResult]:
    """Retarget every clip of ``corpus.load(source_robot, split)`` into the target's cache.

    ``out_dir`` defaults to ``corpus.cache_dir(target, split)``, the folder ``corpus.load``
    reads for the target robot.
    """
    if split not in corpus.SPLITS:
        raise ValueError(f"unknown split {split!r}; valid: {', '.join(corpus.SPLITS)}")
    target = _robot(target_robot)
    out_dir = Path(out_dir) if out_dir is not None else corpus.cache_dir(target.name, split)
    motions = corpus.load(source_robot, split, motions_dir)
    return retarget_motions(motions, source_robot, target, out_dir, split, force, settings, echo)


# ----------------------------------------------------------------------------- CLI


def _split_of(path: Path) -> str | None:
    parts = path.resolve().as_posix()
    for split, segs in corpus.SPLITS.items():
        if "/" + "/".join(segs) + "/" in parts + "/":
            return split
    return None


def _summary(results: list[ClipResult], t0: float) -> str:
    reps = [r.report for r in results if r.status == "ok"]
    cached = sum(r.status == "cached" for r in results)
    failed = sum(r.status == "failed" for r in results)
    head = f"{len(reps)} retargeted, {cached} cached, {failed} failed"
    poor = [r.clip for r in reps if r.poor]
    if poor:
        head += f" ({len(poor)} poor: {', '.join(poor)})"
    if not reps:
        return f"{head} ({time.perf_counter() - t0:.1f} s)"
    frames = sum(r.frames for r in reps)
    err = sum(r.kp_err_mean_m * r.frames for r in reps) / frames
    slide = sum(r.foot_slide_cm_s * r.frames for r in reps) / frames
    src_slide = sum(r.source_foot_slide_cm_s * r.frames for r in reps) / frames
    return (f"{head}; {frames} frames; kp err mean {100 * err:.2f} cm, max {100 * max(r.kp_err_max_m for r in reps):.2f}"
            f" cm; slide {slide:.2f} cm/s (source {src_slide:.2f}); stance h max "
            f"{max(r.stance_height_cm for r in reps):.2f} cm; limit violations {sum(r.limit_violations for r in reps)}; "
            f"chain residual max {max(r.chain_residual_m for r in reps):.1e} m; IK "
            f"{frames / max(sum(r.ik_seconds for r in reps), 1e-9):.1f} fr/s ({time.perf_counter() - t0:.1f} s)")


def _cli_retarget(args) -> int:
    t0 = time.perf_counter()
    try:
        source, target = robots_mod.load(args.source), robots_mod.load(args.target)
        settings = Settings(stance_lock=args.stance_lock)
        if not args.paths:
            split = args.split or "train"
            out = Path(args.out) if args.out else corpus.cache_dir(target.name, split)
            print(f"retarget {source.name} -> {target.name}, split {split}, into {out}")
            results = retarget_corpus(source, target, split, out, args.force, settings, args.motions, echo=print)
        else:
            groups: dict = {}
            for a in args.paths:
                p = Path(a)
                if not p.exists():
                    print(f"error: {p}: no such file or folder", file=sys.stderr)
                    return 1
                files = motion_mod.motion_files(p)[0] if p.is_dir() else [p]
                for fpath in files:
                    split = args.split or _split_of(fpath) or "train"
                    groups.setdefault(split, []).append(fpath)
            results = []
            for split, files in groups.items():
                out = Path(args.out) if args.out else corpus.cache_dir(target.name, split)
                print(f"retarget {source.name} -> {target.name}, split {split}, {len(files)} file(s) into {out}")
                motions = []
                for fpath in files:
                    try:
                        motions.extend(motion_mod.load_all(fpath, source))
                    except motion_mod.WrongRobotError as e:
                        print(f"skipped {fpath}: {e}")
                    except motion_mod.MotionFormatError as e:
                        print(f"FAILED  {fpath}: {e}")
                        results.append(ClipResult(fpath, "failed", error=str(e)))
                results += retarget_motions(motions, source, target, out, split, args.force, settings, echo=print)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(_summary(results, t0))
    return 1 if any(r.status == "failed" for r in results) else 0


def register_motions_cli(ms) -> None:
    """Add ``retarget`` to the ``study motions`` subcommands (called by motions.cli.register_cli)."""
    r = ms.add_parser("retarget", help="retarget clips to another robot (scaled keypoints + IK) into the cache",
                      description="Retarget clips of --source to --target: scaled keypoints, mink IK per frame, "
                                  "grounded feet. Without paths, the whole --split of the source's corpus. Output "
                                  "goes to the target's cache folder for the split (what corpus.load reads), "
                                  "or --out.")
    r.add_argument("paths", nargs="*", metavar="CLIP_OR_FOLDER", help="motion files or folders (default: the corpus)")
    r.add_argument("--source", required=True, help="robot the clips are for")
    r.add_argument("--target", required=True, help="robot to retarget to")
    r.add_argument("--split", choices=tuple(corpus.SPLITS), help="corpus split (default train; with paths: "
                   "from where they lie, heldout/static -> static, heldout/lafan -> lafan, else train)")
    r.add_argument("--out", help="output folder (default: results/cache/retarget/<target>[/heldout/<split>])")
    r.add_argument("--force", action="store_true", help="redo clips already in the cache")
    r.add_argument("--motions", help="motion corpus folder (default: ANY2ANY_MOTIONS, ../shared/motions)")
    r.add_argument("--stance-lock", choices=STANCE_LOCKS, default=Settings.stance_lock,
                   help="stance feet: follow the source's (scaled) displacement, stay fixed, or no lock")
    r.set_defaults(func=_cli_retarget)
