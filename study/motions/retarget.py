"""Robot-to-robot motion retargeting: scaled keypoints, differential IK (mink), grounded feet.

``retarget(motion, target)`` turns a Motion of one robot into a Motion of another and returns
it with a ``Report`` of its quality. Four steps:

1. **Keypoints, scaled** (``study.motions.keypoints.scaled_keypoints``). The canonical tracked bodies
   (``study.robots.config.BODY_KEYS``: pelvis, hips, knees, feet, torso, shoulders, elbows, hands) of the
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

Cache (``study.motions.retarget_cache``, ``study motions retarget``): ``corpus.cache_dir(target, split)``,
i.e. ``results/cache/retarget/<target>/*.npz`` for ``train`` and
``results/cache/retarget/<target>/heldout/<static|lafan>/*.npz`` for the held-out sets, the
layout ``motion.corpus`` reads. Files are ``<clip>__<source robot>.npz``; ``quality.csv`` and
``quality.json`` beside them hold one row per clip. A clip from a held-out source is refused
for the train cache.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import mink
import mujoco
import numpy as np

from study import quat
from study.motions import motion as motion_mod
from study.motions.keypoints import Settings, body_geometry, foot_slide, scaled_keypoints, sole_heights, stance
from study.motions.motion import FPS, Motion, as_robot

RESTART_WAIT = 10  # frames between two IK restarts
POOR_ERROR_M = 0.25  # a frame whose worst keypoint misses by more than this is a poor frame
RANGE_TOL = 0.01  # rad (or m): a joint this close to an end of its range is at its limit
QUALITY_FIELDS = ("file", "clip", "source_robot", "target_robot", "source", "frames", "seconds", "scale",
                  "kp_err_mean_m", "kp_err_max_m", "foot_slide_cm_s", "source_foot_slide_cm_s", "stance_height_cm",
                  "penetration_cm", "stance_fraction", "ground_shift_cm", "limit_violations", "chain_residual_m",
                  "ik_restarts", "ik_seconds", "ik_fps", "poor_frames", "range_bound")


# ----------------------------------------------------------------------------- report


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
    target = as_robot(target)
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
    b = body_geometry(target)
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
    target = as_robot(target)
    source = as_robot(source if source is not None else m.robot)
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
        seconds=float(out.duration), scale=float(body_geometry(target).leg / body_geometry(source).leg),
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
