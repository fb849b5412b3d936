"""The retarget's settings and its keypoint targets: a source clip's canonical bodies, scaled to
the target robot (``scaled_keypoints``), with the stance detection (``stance``) and the standing
geometry of each robot (``body_geometry``) they rest on. ``study.motions.retarget`` solves the
IK that follows them; its docstring gives the rules step by step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
import qpsolvers

from study import quat
from study.motions.motion import FPS, Motion, as_robot
from study.robots import config as robot_config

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


@dataclass(frozen=True, eq=False)
class BodyGeometry:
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


def body_geometry(robot) -> BodyGeometry:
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
    out = BodyGeometry(P, Q, leg, thigh, shank, seg("shoulder", "elbow"), seg("elbow", "hand"),
                soles, local, float(robot.physics.sphere_radius), tuple(lateral), reach)
    _BODY_CACHE[key] = (robot.mj_model, out)  # the model is held, so its id is not reused
    return out


def leg_scale(source, target) -> float:
    """s: target leg length over source leg length (hip height above the soles with straight legs)."""
    return body_geometry(as_robot(target)).leg / body_geometry(as_robot(source)).leg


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
    robot = as_robot(robot)
    b = body_geometry(robot)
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
    source = as_robot(source)
    q = _source_qpos(source, m)
    feet = [source.body_keys.index("left_foot"), source.body_keys.index("right_foot")]
    if q is not None:
        h = sole_heights(source, q)
    else:
        b = body_geometry(source)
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


def scaled_keypoints(m: Motion, source, target, settings: Settings | None = None,
                     stance_mask: np.ndarray | None = None, floor: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Keypoint targets for ``target``: positions (F, B, 3) and orientations (F, B, 4), BODY_KEYS order.

    See the module docstring for the rule. ``stance_mask`` (F, 2) enables the stance lock;
    ``floor`` is the height of the source clip's floor (heights are taken from it).
    """
    settings = settings or Settings()
    source, target = as_robot(source), as_robot(target)
    bs, bt = body_geometry(source), body_geometry(target)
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
