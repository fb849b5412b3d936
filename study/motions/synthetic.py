"""Synthetic reference motions for any robot: a small corpus with no files at all.

Kinds: ``stand`` (weight shifts), ``squat``, ``arm_swing``, ``torso_twist``,
``step_in_place`` and ``walk`` (forward). Each clip is planned in task space: a root
trajectory (position and roll/pitch/yaw), a world target for each foot, and
oscillations of the upper-body joints around the default pose. The legs are solved per
frame by a small numeric IK (``mj_jacBody``; the foot position first, its orientation in
the null space), warm-started from the previous frame, so a stance foot stays fixed in
the world and a swing foot follows its arc. Finally the root height is shifted so the
lowest sole point is on the ground in every frame. A plan whose foot targets cannot be
reached within the joint limits is scaled down until they can (``Motion.source`` then
says ``synthetic:<kind> (scale s)``), so every clip respects the limits without foot sliding.

Everything is sized from the robot: leg length, hip height and foot spacing from forward
kinematics of the default pose, joint ranges from the model. Deterministic for a seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np

from study import quat
from study.motions import motion as motion_mod
from study.motions.motion import FPS

KINDS = ("stand", "squat", "arm_swing", "torso_twist", "step_in_place", "walk")
SCALES = (1.0, 0.75, 0.55, 0.4, 0.3, 0.2)  # plan intensities tried until the feet are reachable
FOOT_TOL = 1e-3  # m, IK position error accepted for a foot target


# ----------------------------------------------------------------------------- robot kinematics


@dataclass(frozen=True, eq=False)
class _Leg:
    side: str
    foot: int  # body id
    qadr: np.ndarray  # qpos addresses of the leg's hinge joints (hip first)
    dadr: np.ndarray  # their dof addresses
    lo: np.ndarray
    hi: np.ndarray
    soles: np.ndarray  # sole contact geom ids of this foot


@dataclass(frozen=True, eq=False)
class _Kin:
    legs: tuple[_Leg, _Leg]
    root0: np.ndarray  # default qpos
    foot_pos0: np.ndarray  # (2, 3) world foot origins at the default pose
    foot_quat0: np.ndarray  # (2, 4)
    sole_radius: float
    leg_len: float  # hip to ankle along the straight leg
    hip_h: float  # vertical hip-to-foot distance at the default pose
    upper: np.ndarray  # indices (into joint_names) of joints the plan moves directly
    lo: np.ndarray  # (N,) limits of all actuated joints
    hi: np.ndarray


def _hinge(model, j) -> bool:
    return int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE)


@lru_cache(maxsize=16)
def _kin_cached(robot) -> _Kin:
    return _kinematics(robot)


def _kinematics(robot) -> _Kin:
    model = robot.mj_model
    free = [j for j in range(model.njnt) if int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE)]
    if not free:
        raise ValueError(f"robot {robot.name}: no floating base (free joint); synthetic motions need one")
    root_body = int(model.jnt_bodyid[free[0]])
    d = mujoco.MjData(model)
    d.qpos[:] = robot.default_qpos
    mujoco.mj_kinematics(model, d)
    chains = []
    for foot_name in robot.feet:
        joints, b = [], model.body(foot_name).id
        while b != root_body and b > 0:
            for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
                if _hinge(model, j):
                    joints.append(j)
            b = int(model.body_parentid[b])
        chains.append(joints[::-1])
    # Joints above both legs (e.g. a waist between the root and the hips) are planned
    # directly, like the upper body; the IK moves only each leg's own joints.
    shared = set(chains[0]) & set(chains[1])
    chains = [[j for j in c if j not in shared] for c in chains]
    legs = []
    radius = robot.physics.sphere_radius
    for side, foot_name, joints in zip(("left", "right"), robot.feet, chains):
        if len(joints) < 3:
            raise ValueError(f"robot {robot.name}: foot {foot_name!r} is not on a chain of >= 3 own hinges below "
                             "the root")
        foot = model.body(foot_name).id
        lim = np.array([model.jnt_range[j] if model.jnt_limited[j] else (-math.pi, math.pi) for j in joints], float)
        soles = np.array([g for g in range(model.ngeom) if model.geom(g).name.startswith(f"{side}_foot_contact")])
        if soles.size == 0:
            raise ValueError(f"robot {robot.name}: no sole contact geoms '{side}_foot_contact*' on the built model")
        legs.append(_Leg(side, foot, np.array([model.jnt_qposadr[j] for j in joints]),
                         np.array([model.jnt_dofadr[j] for j in joints]), lim[:, 0], lim[:, 1], soles))
    foot_pos0 = np.array([d.xpos[leg.foot] for leg in legs])
    hip = d.xanchor[chains[0][0]]
    # Straight-leg length: hip anchor -> each later joint anchor -> foot origin.
    pts = [d.xanchor[j] for j in chains[0]] + [foot_pos0[0]]
    leg_len = float(sum(np.linalg.norm(b - a) for a, b in zip(pts[:-1], pts[1:])))
    leg_joints = {a for leg in legs for a in leg.qadr}
    motors = {m for ch in robot.closed_chains for m in ch.motor_mjcf}
    upper = np.array([i for i, (adr, mj) in enumerate(zip(robot.qpos_adr, robot.mjcf_joint_names))
                      if adr not in leg_joints and mj not in motors], int)
    return _Kin(tuple(legs), np.array(robot.default_qpos, float), foot_pos0,
                np.array([d.xquat[leg.foot] for leg in legs]), radius, leg_len, float(hip[2] - foot_pos0[0, 2]),
                upper, robot.joint_limits[:, 0].copy(), robot.joint_limits[:, 1].copy())


# ----------------------------------------------------------------------------- plans


@dataclass
class _Plan:
    root: np.ndarray  # (F, 3) offset of the root position from the default
    rpy: np.ndarray  # (F, 3) root roll, pitch, yaw
    feet: np.ndarray  # (F, 2, 3) offset of each foot origin from its default
    foot_yaw: np.ndarray  # (F, 2)
    upper: np.ndarray  # (F, N) absolute targets of the joints in kin.upper (other columns unused)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _envelope(t, T, ramp=0.6):
    """0 at both ends, 1 in the middle, smooth ramps of ``ramp`` seconds."""
    return _smoothstep(np.minimum(t, T - t) / ramp)


def _rpy_quat(rpy):
    r, p, y = rpy[:, 0], rpy[:, 1], rpy[:, 2]
    z = np.zeros_like(r)
    qr = np.stack([np.cos(r / 2), np.sin(r / 2), z, z], -1)
    qp = np.stack([np.cos(p / 2), z, np.sin(p / 2), z], -1)
    qy = np.stack([np.cos(y / 2), z, z, np.sin(y / 2)], -1)
    return quat.mul(qy, quat.mul(qp, qr))


def _joint_ids(robot, kin, *patterns):
    """Directly planned joints whose canonical name contains one of ``patterns``."""
    out = []
    for i in kin.upper:
        n = robot.joint_names[i].lower()
        if any(p in n for p in patterns):
            out.append(int(i))
    return out


def _osc(plan, robot, kin, ids, amp, phase_t, sign=1.0):
    """Add amp * wave to joints ``ids`` (wave given per frame), kept 3 % inside the limits."""
    for i in ids:
        lo, hi = kin.lo[i], kin.hi[i]
        m = 0.03 * (hi - lo)
        plan.upper[:, i] = np.clip(plan.upper[:, i] + sign * amp * phase_t, lo + m, hi - m)


def _base_plan(robot, kin, F) -> _Plan:
    up = np.tile(robot.default_joint_pos, (F, 1)).astype(float)
    return _Plan(np.zeros((F, 3)), np.zeros((F, 3)), np.zeros((F, 2, 3)), np.zeros((F, 2)), up)


def _gait(t, T, stride, period, swing_h, sway, first, ds_frac):
    """Foot offsets (F, 2, 3) and root offsets (F, 3) for stepping (stride 0: in place).

    Steps start after 0.6 s, one every ``period`` s (the last ``ds_frac`` of it in double
    support). Each step lands half a stride ahead of the other foot (so after the first,
    a swing covers a full stride); the last brings the feet together. Horizontal foot
    motion happens in the middle 80 % of a swing, so feet lift and land vertically. The
    root follows the mean of the feet and sways toward the stance foot.
    """
    F = t.size
    feet = np.zeros((F, 2, 3))
    x = [0.0, 0.0]
    t_sw = period * (1.0 - ds_frac)
    t_cur, k, steps = 0.6, 0, []
    while t_cur + 2 * period + t_sw <= T - 0.4:
        i = (first + k) % 2
        tgt = x[1 - i] + 0.5 * stride
        steps.append((i, t_cur, x[i], tgt))
        x[i] = tgt
        t_cur += period
        k += 1
    i = (first + k) % 2
    steps.append((i, t_cur, x[i], x[1 - i]))
    x[i] = x[1 - i]
    sway_y = np.zeros(F)
    # Each foot holds its last landing position between its swings.
    for i in (0, 1):
        for (_, ts, x0, x1) in (s for s in steps if s[0] == i):
            ph = (t - ts) / t_sw
            during = (ph >= 0) & (ph <= 1)
            feet[during, i, 0] = x0 + (x1 - x0) * _smoothstep((ph[during] - 0.1) / 0.8)
            feet[ph > 1, i, 0] = x1
            feet[during, i, 2] = swing_h * np.sin(np.pi * ph[during])
    for (i, ts, _, _) in steps:
        ph = (t - ts) / period
        during = (ph >= 0) & (ph <= 1)
        side = 1.0 if i == 1 else -1.0  # shift toward the stance foot (left is +y)
        sway_y[during] += side * sway * np.sin(np.pi * ph[during])
    root = np.zeros((F, 3))
    root[:, 0] = feet[:, :, 0].mean(1)
    root[:, 1] = sway_y
    return feet, root


def _plan(robot, kin, kind, T, rng, scale) -> _Plan:
    F = int(round(T * FPS)) + 1
    t = np.arange(F) / FPS
    env = _envelope(t, T)
    plan = _base_plan(robot, kin, F)
    L, H = kin.leg_len, kin.hip_h
    half_w = 0.5 * abs(kin.foot_pos0[0, 1] - kin.foot_pos0[1, 1])
    sp = _joint_ids(robot, kin, "shoulder_pitch")
    sr = _joint_ids(robot, kin, "shoulder_roll")
    el = _joint_ids(robot, kin, "elbow")
    wy = _joint_ids(robot, kin, "waist_yaw", "torso")
    hd = [i for i in kin.upper if robot.groups[i] == "head"]
    arms = [int(i) for i in kin.upper if robot.groups[i] == "arm"]

    def wave(f, ph=0.0):
        return np.sin(2 * np.pi * f * t + ph) * env

    if kind == "stand":
        f = rng.uniform(0.2, 0.35)
        plan.root[:, 1] = scale * rng.uniform(0.3, 0.5) * half_w * wave(f)
        plan.root[:, 2] = -scale * rng.uniform(0.01, 0.03) * H * (1 - np.cos(2 * np.pi * 2 * f * t)) / 2 * env
        _osc(plan, robot, kin, arms, 0.08 * scale, wave(rng.uniform(0.3, 0.6), rng.uniform(0, 6.28)))
        _osc(plan, robot, kin, hd, 0.2 * scale, wave(rng.uniform(0.2, 0.4)))
    elif kind == "squat":
        f = rng.uniform(0.25, 0.4)
        depth = scale * rng.uniform(0.25, 0.4) * H
        s = (1 - np.cos(2 * np.pi * f * t)) / 2 * env
        plan.root[:, 2] = -depth * s
        plan.root[:, 0] = -0.15 * depth * s
        plan.rpy[:, 1] = scale * rng.uniform(0.15, 0.3) * s
        _osc(plan, robot, kin, arms, 0.1 * scale, wave(2 * f))
    elif kind == "arm_swing":
        f = rng.uniform(0.4, 0.8)
        a = rng.uniform(0.5, 0.9) * scale
        for i in sp:
            sgn = 1.0 if robot.joint_names[i].startswith("left") else -1.0
            _osc(plan, robot, kin, [i], a, wave(f), sgn)
        _osc(plan, robot, kin, el, 0.4 * scale, (1 - np.cos(2 * np.pi * 2 * f * t)) / 2 * env)
        for i in sr:
            sgn = 1.0 if robot.joint_names[i].startswith("left") else -1.0
            _osc(plan, robot, kin, [i], 0.25 * scale, np.abs(wave(f / 2)), sgn)
        plan.root[:, 1] = 0.2 * half_w * scale * wave(f / 2)
    elif kind == "torso_twist":
        f = rng.uniform(0.25, 0.45)
        a_waist = rng.uniform(0.3, 0.6) * scale
        _osc(plan, robot, kin, wy, a_waist, wave(f))
        plan.rpy[:, 2] = (0.12 if wy else 0.3) * scale * wave(f)
        for i in sp:
            sgn = 1.0 if robot.joint_names[i].startswith("left") else -1.0
            _osc(plan, robot, kin, [i], 0.3 * scale, wave(f), sgn)
    elif kind in ("step_in_place", "walk"):
        period = rng.uniform(0.55, 0.7)
        stride = scale * rng.uniform(0.45, 0.65) * L if kind == "walk" else 0.0
        swing_h = scale * rng.uniform(0.08, 0.14) * L
        sway = rng.uniform(0.15, 0.3) * half_w * scale
        feet, root = _gait(t, T, stride, period, swing_h, sway, int(rng.integers(2)), rng.uniform(0.15, 0.25))
        plan.feet = feet
        plan.root = root
        plan.root[:, 2] = -0.04 * H * env
        for i in sp:  # arms swing against the legs
            own = 0 if robot.joint_names[i].startswith("left") else 1
            rel = feet[:, own, 0] - root[:, 0]
            _osc(plan, robot, kin, [i], 0.5 * scale, rel / max(0.5 * stride, 0.05), 1.0)
    else:
        raise ValueError(f"unknown synthetic motion kind {kind!r}; valid: {', '.join(KINDS)}")
    return plan


# ----------------------------------------------------------------------------- IK


def _dls(J, e, lam):
    return J.T @ np.linalg.solve(J @ J.T + lam * lam * np.eye(J.shape[0]), e)


def _solve_legs(model, d, q, kin, tpos, tquat, jacp, jacr, iters=40):
    """Move the leg joints of ``q`` so each foot reaches its target; returns the position errors (2,).

    Stops when both feet are within 1 um and either their orientations match or the
    orientation task has stalled (legs with fewer than 6 joints cannot match it fully).
    """
    errs = np.zeros(2)
    last_step = np.inf
    for it in range(iters + 1):
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        steps = []
        for k, leg in enumerate(kin.legs):
            ep = tpos[k] - d.xpos[leg.foot]
            eo = quat.log(quat.mul(tquat[k], quat.conj(d.xquat[leg.foot])))
            errs[k] = np.linalg.norm(ep)
            steps.append((leg, ep, eo))
        if it == iters or (errs.max() < 1e-6 and (last_step < 1e-7 or all(
                np.abs(eo).max() < 1e-5 for _, _, eo in steps))):
            break
        last_step = 0.0
        for leg, ep, eo in steps:
            mujoco.mj_jacBody(model, d, jacp, jacr, leg.foot)
            Jp, Jo = jacp[:, leg.dadr], jacr[:, leg.dadr]
            dq1 = _dls(Jp, ep, 1e-4)
            N = np.eye(len(leg.dadr)) - _dls(Jp, Jp, 1e-4)
            JoN = Jo @ N
            dq = dq1 + N @ _dls(JoN, eo - Jo @ dq1, 1e-2)
            m = np.abs(dq).max()
            if m > 0.3:
                dq *= 0.3 / m
            new = np.clip(q[leg.qadr] + dq, leg.lo, leg.hi)
            last_step = max(last_step, float(np.abs(new - q[leg.qadr]).max()))
            q[leg.qadr] = new
    return errs


def _realize(robot, kin, plan) -> tuple[np.ndarray, float]:
    """qpos (F, nq) for a plan, grounded; and the worst foot IK error (m)."""
    model = robot.mj_model
    d = mujoco.MjData(model)
    F = plan.root.shape[0]
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    qs = np.tile(kin.root0, (F, 1))
    qs[:, :3] += plan.root
    qs[:, 3:7] = _rpy_quat(plan.rpy)
    qs[:, robot.qpos_adr[kin.upper]] = plan.upper[:, kin.upper]
    yawq = np.stack([np.cos(plan.foot_yaw / 2), 0 * plan.foot_yaw, 0 * plan.foot_yaw, np.sin(plan.foot_yaw / 2)], -1)
    tquat = quat.mul(yawq, np.broadcast_to(kin.foot_quat0, yawq.shape))
    tpos = kin.foot_pos0[None] + plan.feet
    worst = 0.0
    q = kin.root0.copy()
    sole_min = np.zeros(F)
    for f in range(F):
        legs_prev = q.copy()
        q = qs[f].copy()
        for leg in kin.legs:
            q[leg.qadr] = legs_prev[leg.qadr]
        errs = _solve_legs(model, d, q, kin, tpos[f], tquat[f], jacp, jacr)
        worst = max(worst, float(errs.max()))
        qs[f] = q
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        sole_min[f] = min(d.geom_xpos[leg.soles, 2].min() for leg in kin.legs) - kin.sole_radius
    qs[:, 2] -= sole_min
    return qs, worst


# ----------------------------------------------------------------------------- public


def synthesize(robot, kind: str, seconds: float = 6.0, seed: int = 0) -> motion_mod.Motion:
    """One synthetic clip of ``kind`` lasting ``seconds`` (deterministic for a seed)."""
    robot = motion_mod.as_robot(robot)
    if kind not in KINDS:
        raise ValueError(f"unknown synthetic motion kind {kind!r}; valid: {', '.join(KINDS)}")
    if not seconds >= 1.0:
        raise ValueError(f"synthetic {kind}: seconds {seconds} must be at least 1")
    kin = _kin_cached(robot)
    errs = []
    for scale in SCALES:
        rng = np.random.default_rng([seed, KINDS.index(kind)])
        plan = _plan(robot, kin, kind, seconds, rng, scale)
        qpos, err = _realize(robot, kin, plan)
        errs.append(err)
        if err < FOOT_TOL:
            src = f"synthetic:{kind}" + ("" if scale == 1.0 else f" (scale {scale})")
            return motion_mod.from_qpos(robot, qpos, FPS, f"{kind}_{seed}", src)
    raise RuntimeError(f"robot {robot.name}: synthetic {kind} feet unreachable at every scale {SCALES} "
                       f"(foot IK errors {[round(e, 4) for e in errs]} m)")


def synthetic_corpus(robot, seed: int = 0, seconds: float = 6.0) -> list[motion_mod.Motion]:
    """One clip of each kind; clip lengths are drawn around ``seconds`` (x0.7 .. x1.3, at least 3 s)."""
    robot = motion_mod.as_robot(robot)
    rng = np.random.default_rng(seed)
    lengths = np.round(np.maximum(3.0, seconds * rng.uniform(0.7, 1.3, len(KINDS))) * FPS) / FPS  # whole frames
    return [synthesize(robot, k, float(s), seed) for k, s in zip(KINDS, lengths)]
