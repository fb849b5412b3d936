"""A reference motion: the per-robot ``Motion`` at the 50 Hz control rate, built, windowed, saved and loaded.

A ``Motion`` holds the root pose, joint positions and velocities (policy order,
motor coordinates for closed chains) and the world poses and velocities of the
robot's tracked bodies from forward kinematics. ``from_qpos`` builds one from any
MuJoCo qpos sequence: it validates, clips joint-limit violations (and reports them
on ``Motion.clipped``), resamples to 50 Hz (linear for positions and joint angles,
slerp for quaternions), solves the closed chains of robots that have them, runs
``mj_kinematics`` per frame, and takes finite differences for all velocities.

Source file formats live in ``motions.io``; a robot's corpus of clips in ``motions.corpus``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import mujoco
import numpy as np

from study import files, quat
from study.motions import io as motion_io
from study.motions.errors import MotionFormatError, WrongRobotError
from study.robots import model as robots

FPS = 50.0  # control rate (study.robots.model.DT_CONTROL = 0.02 s)
LIMIT_TOL = 1e-6  # rad; excess below this is float rounding: clipped, not reported
FORMAT = motion_io.STUDY_FORMAT



# ----------------------------------------------------------------------------- types


@dataclass(frozen=True)
class JointClip:
    """One joint that left its range: frames affected and the worst excess."""

    joint: str
    frames: int
    max_excess: float  # rad (m for slide joints)


@dataclass(frozen=True)
class LimitReport:
    """Joint-limit violations found (and clipped) while building a Motion.

    Counted in source frames; closed-chain motors, solved after resampling, add their
    violations counted in 50 Hz frames.
    """

    joints: tuple[JointClip, ...] = ()
    frames: int = 0  # frames with at least one violation
    total_frames: int = 0  # source frames checked

    def __bool__(self) -> bool:
        return bool(self.joints)

    def summary(self) -> str:
        if not self.joints:
            return "none"
        worst = max(self.joints, key=lambda c: c.max_excess)
        per = ", ".join(f"{c.joint} ({c.frames} fr, {c.max_excess:.3f})" for c in self.joints)
        return (f"{len(self.joints)} joint(s) in {self.frames}/{self.total_frames} frames, worst {worst.joint} "
                f"by {worst.max_excess:.3f} rad: {per}")

    def merged(self, other: "LimitReport") -> "LimitReport":
        if not other:
            return self
        by = {c.joint: c for c in self.joints}
        for c in other.joints:
            o = by.get(c.joint)
            by[c.joint] = c if o is None else JointClip(c.joint, o.frames + c.frames, max(o.max_excess, c.max_excess))
        return LimitReport(tuple(by.values()), self.frames + other.frames, self.total_frames)

    def to_json(self) -> str:
        return json.dumps({"joints": [[c.joint, c.frames, c.max_excess] for c in self.joints],
                           "frames": self.frames, "total_frames": self.total_frames})

    @classmethod
    def from_json(cls, s: str) -> "LimitReport":
        d = json.loads(s)
        return cls(tuple(JointClip(j, int(n), float(e)) for j, n, e in d["joints"]), int(d["frames"]),
                   int(d["total_frames"]))


@dataclass(frozen=True, eq=False)
class Motion:
    """A reference motion for one robot at the control rate (numpy arrays, F frames).

    Fields as in docs/CONTRACTS.md, plus ``qpos`` (the full MuJoCo qpos per frame, passive
    closed-chain joints included; the environment resets from it) and ``clipped`` (the
    joint-limit violations that were clipped).
    """

    robot: str
    name: str
    source: str
    fps: float
    root_pos: np.ndarray  # (F, 3)
    root_quat: np.ndarray  # (F, 4) wxyz
    joint_pos: np.ndarray  # (F, N) robot.joint_names order
    joint_vel: np.ndarray  # (F, N)
    body_pos: np.ndarray  # (F, B, 3) robot.tracked_bodies
    body_quat: np.ndarray  # (F, B, 4) wxyz
    body_lin_vel: np.ndarray  # (F, B, 3) world frame
    body_ang_vel: np.ndarray  # (F, B, 3) world frame
    qpos: np.ndarray | None = None  # (F, nq)
    clipped: LimitReport = field(default_factory=LimitReport)

    @property
    def num_frames(self) -> int:
        return int(self.joint_pos.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.num_frames - 1) / self.fps

    def frames(self, start: int, stop: int, name: str | None = None) -> "Motion":
        """Frames [start, stop) as a new Motion (velocities kept as computed on the whole clip)."""
        if not 0 <= start < stop <= self.num_frames:
            raise ValueError(f"motion {self.name!r}: frames [{start}, {stop}) outside 0..{self.num_frames}")
        s = slice(start, stop)
        return replace(self, name=name or self.name, root_pos=self.root_pos[s], root_quat=self.root_quat[s],
                       joint_pos=self.joint_pos[s], joint_vel=self.joint_vel[s], body_pos=self.body_pos[s],
                       body_quat=self.body_quat[s], body_lin_vel=self.body_lin_vel[s],
                       body_ang_vel=self.body_ang_vel[s], qpos=None if self.qpos is None else self.qpos[s])


ARRAY_FIELDS = ("root_pos", "root_quat", "joint_pos", "joint_vel", "body_pos", "body_quat", "body_lin_vel",
                "body_ang_vel")


# ----------------------------------------------------------------------------- building motions


def as_robot(robot):
    return robots.load(robot) if isinstance(robot, str) else robot


def qpos_labels(model) -> tuple[str, ...]:
    """What each qpos entry of a model holds, for messages: ``root x`` .. ``root qz`` for a free
    joint (the root), ``joint <name>`` for a hinge or slide, ``joint <name> qw`` .. for a ball."""
    out = [""] * model.nq
    for j in range(model.njnt):
        t, adr = int(model.jnt_type[j]), int(model.jnt_qposadr[j])
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"#{j}"
        if t == int(mujoco.mjtJoint.mjJNT_FREE):
            parts = motion_io.ROOT_WXYZ if adr == 0 else tuple(f"joint {name} {c}" for c in
                                                                ("x", "y", "z", "qw", "qx", "qy", "qz"))
        elif t == int(mujoco.mjtJoint.mjJNT_BALL):
            parts = tuple(f"joint {name} {c}" for c in ("qw", "qx", "qy", "qz"))
        else:
            parts = (f"joint {name}",)
        out[adr:adr + len(parts)] = parts
    return tuple(out)


def _quat_adrs(model) -> list[int]:
    out = []
    for j in range(model.njnt):
        t = int(model.jnt_type[j])
        if t == int(mujoco.mjtJoint.mjJNT_FREE):
            out.append(int(model.jnt_qposadr[j]) + 3)
        elif t == int(mujoco.mjtJoint.mjJNT_BALL):
            out.append(int(model.jnt_qposadr[j]))
    return out


def scalar_joints(model) -> list[int]:
    """Hinge and slide joint ids in model order: the joints a joint-angle clip stores (free and ball excluded)."""
    return [j for j in range(model.njnt)
            if int(model.jnt_type[j]) in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))]


def resample(model, qpos: np.ndarray, fps: float, target: float = FPS) -> np.ndarray:
    """Resample a qpos sequence from ``fps`` to ``target`` Hz over the same time span.

    Output frame k is at time k / target for k = 0 .. floor(duration * target): joint
    angles and positions are interpolated linearly, quaternions (free and ball joints) by
    slerp after making the sequence sign-continuous.
    """
    qpos = np.asarray(qpos, np.float64)
    F = qpos.shape[0]
    if F == 1 or abs(fps - target) < 1e-9:
        return qpos.copy()
    n = int(math.floor((F - 1) / fps * target + 1e-9)) + 1
    s = np.arange(n) * (fps / target)
    i0 = np.minimum(np.floor(s).astype(np.int64), F - 2)
    a = np.clip(s - i0, 0.0, 1.0)
    out = (1.0 - a)[:, None] * qpos[i0] + a[:, None] * qpos[i0 + 1]
    for adr in _quat_adrs(model):
        q = quat.continuous(qpos[:, adr:adr + 4])
        out[:, adr:adr + 4] = quat.slerp(q[i0], q[i0 + 1], a)
    return out


def clip_limits(robot, qpos: np.ndarray, tol: float = LIMIT_TOL) -> tuple[np.ndarray, LimitReport]:
    """Clip every limited hinge/slide joint into its range; report excess beyond ``tol``.

    (SOURCES.md counts H1 frames "beyond limits" with tol = 0.02 rad.)
    """
    model = robot.mj_model
    canon = dict(zip(robot.mjcf_joint_names, robot.joint_names))
    qpos = np.array(qpos, np.float64)
    entries, any_bad = [], np.zeros(qpos.shape[0], bool)
    for j in scalar_joints(model):
        if not model.jnt_limited[j]:
            continue
        lo, hi = model.jnt_range[j]
        adr = model.jnt_qposadr[j]
        col = qpos[:, adr]
        excess = np.maximum(lo - col, col - hi)
        bad = excess > tol
        if bad.any():
            name = model.joint(j).name
            entries.append(JointClip(canon.get(name, name), int(bad.sum()), float(excess.max())))
            any_bad |= bad
        qpos[:, adr] = np.clip(col, lo, hi)
    return qpos, LimitReport(tuple(entries), int(any_bad.sum()), int(qpos.shape[0]))


def _fd(x: np.ndarray, dt: float) -> np.ndarray:
    if x.shape[0] < 2:
        return np.zeros_like(x)
    return np.gradient(x, dt, axis=0)


def angular_velocity(q: np.ndarray, dt: float) -> np.ndarray:
    """World-frame angular velocity (F, ..., 3) of a unit-quaternion sequence (F, ..., 4).

    Central differences of orientation, w_k = log(q_{k+1} q_{k-1}^*) / (2 dt), one-sided at the ends.
    """
    F = q.shape[0]
    out = np.zeros(q.shape[:-1] + (3,))
    if F < 2:
        return out
    out[1:-1] = quat.log(quat.mul(q[2:], quat.conj(q[:-2]))) / (2 * dt)
    out[0] = quat.log(quat.mul(q[1], quat.conj(q[0]))) / dt
    out[-1] = quat.log(quat.mul(q[-1], quat.conj(q[-2]))) / dt
    return out


def forward_kinematics(robot, qpos: np.ndarray, body_ids=None) -> tuple[np.ndarray, np.ndarray]:
    """World positions (F, B, 3) and quaternions (F, B, 4) of bodies (default: tracked) per frame."""
    model = robot.mj_model
    ids = np.asarray(robot.tracked_body_ids if body_ids is None else body_ids)
    d = mujoco.MjData(model)
    F = qpos.shape[0]
    pos = np.empty((F, len(ids), 3))
    quat = np.empty((F, len(ids), 4))
    for f in range(F):
        d.qpos[:] = qpos[f]
        mujoco.mj_kinematics(model, d)
        pos[f] = d.xpos[ids]
        quat[f] = d.xquat[ids]
    return pos, quat


def _chain_dofs(robot) -> tuple[np.ndarray, list[int]]:
    """Dofs the closed-chain solve moves (chain motors and passive linkage joints) and their joints."""
    model = robot.mj_model
    actuated = set(robot.mjcf_joint_names)
    motors = {m for ch in robot.closed_chains for m in ch.motor_mjcf}
    serial = {s for ch in robot.closed_chains for s in ch.serial_mjcf}
    ndof = {int(mujoco.mjtJoint.mjJNT_BALL): 3, int(mujoco.mjtJoint.mjJNT_HINGE): 1,
            int(mujoco.mjtJoint.mjJNT_SLIDE): 1}
    dofs, joints = [], []
    for j in range(model.njnt):
        t = int(model.jnt_type[j])
        name = model.joint(j).name
        if t == int(mujoco.mjtJoint.mjJNT_FREE):
            continue
        if name in motors or (name not in actuated and name not in serial):
            joints.append(j)
            dofs += list(range(model.jnt_dofadr[j], model.jnt_dofadr[j] + ndof[t]))
    return np.array(dofs, int), joints


def _eq_residual(model, d, jac_tmp, rows):
    """Residual and Jacobian (rows, nv) of the active connect/joint equality constraints."""
    res, jac = [], []
    for e in rows:
        t = int(model.eq_type[e])
        if t == int(mujoco.mjtEq.mjEQ_CONNECT):
            o1, o2 = int(model.eq_obj1id[e]), int(model.eq_obj2id[e])
            if int(model.eq_objtype[e]) == int(mujoco.mjtObj.mjOBJ_SITE):
                p1, p2 = d.site_xpos[o1].copy(), d.site_xpos[o2].copy()
                b1, b2 = int(model.site_bodyid[o1]), int(model.site_bodyid[o2])
            else:
                b1, b2 = o1, o2
                p1 = d.xpos[b1] + d.xmat[b1].reshape(3, 3) @ model.eq_data[e, 0:3]
                p2 = d.xpos[b2] + d.xmat[b2].reshape(3, 3) @ model.eq_data[e, 3:6]
            mujoco.mj_jac(model, d, jac_tmp[0], None, p1, b1)
            mujoco.mj_jac(model, d, jac_tmp[1], None, p2, b2)
            res.append(p1 - p2)
            jac.append(jac_tmp[0] - jac_tmp[1])
        else:  # joint equality: q1 = poly(q2)
            j1, j2 = int(model.eq_obj1id[e]), int(model.eq_obj2id[e])
            c = model.eq_data[e, :5]
            q1 = d.qpos[model.jnt_qposadr[j1]]
            row = np.zeros((1, model.nv))
            row[0, model.jnt_dofadr[j1]] = 1.0
            if j2 >= 0:
                q2 = d.qpos[model.jnt_qposadr[j2]]
                res.append(np.array([q1 - (c[0] + c[1] * q2 + c[2] * q2 ** 2 + c[3] * q2 ** 3 + c[4] * q2 ** 4)]))
                row[0, model.jnt_dofadr[j2]] -= c[1] + 2 * c[2] * q2 + 3 * c[3] * q2 ** 2 + 4 * c[4] * q2 ** 3
            else:
                res.append(np.array([q1 - c[0]]))
            jac.append(row)
    return np.concatenate(res), np.concatenate(jac, 0)


def solve_closed_chains(robot, qpos: np.ndarray, label: str = "", tol: float = 1e-6) -> np.ndarray:
    """Close the kinematic loops of every frame: chain motors and passive linkage joints follow.

    The root, the serial joints (``ClosedChain.serial``) and the other actuated joints are
    held; the motor and linkage (e.g. rod ball) joints are solved by damped Gauss-Newton on
    the residuals of the model's connect and joint equality constraints, warm-started from
    the previous frame. Robots without equality constraints are returned unchanged.
    """
    model = robot.mj_model
    rows = [e for e in range(model.neq) if model.eq_active0[e]]
    if not rows:
        return qpos
    supported = (int(mujoco.mjtEq.mjEQ_CONNECT), int(mujoco.mjtEq.mjEQ_JOINT))
    bad = [model.eq(e).name or str(e) for e in rows if int(model.eq_type[e]) not in supported]
    if bad:
        raise ValueError(f"robot {robot.name}: closed-chain equality constraint(s) {bad} are neither connect nor "
                         "joint constraints; only those can be solved")
    dofs, joints = _chain_dofs(robot)
    if dofs.size == 0:
        raise ValueError(f"robot {robot.name}: the model has equality constraints but no motor or linkage joint "
                         "to solve them with (check closed_chain in its config)")
    adrs = np.concatenate([np.arange(model.jnt_qposadr[j], model.jnt_qposadr[j] + (
        4 if int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_BALL) else 1)) for j in joints])
    d = mujoco.MjData(model)
    jac_tmp = np.zeros((2, 3, model.nv))
    out = np.array(qpos, np.float64)
    prev = None
    v = np.zeros(model.nv)
    for f in range(out.shape[0]):
        q = out[f]
        if prev is not None:
            q[adrs] = prev
        for _ in range(60):
            d.qpos[:] = q
            mujoco.mj_kinematics(model, d)
            mujoco.mj_comPos(model, d)
            r, J = _eq_residual(model, d, jac_tmp, rows)
            err = np.abs(r).max()
            if err < tol:
                break
            Js = J[:, dofs]
            dq = -Js.T @ np.linalg.solve(Js @ Js.T + 1e-8 * np.eye(len(r)), r)
            m = np.abs(dq).max()
            if m > 0.2:
                dq *= 0.2 / m
            v[:] = 0
            v[dofs] = dq
            mujoco.mj_integratePos(model, q, v, 1.0)
        else:
            raise ValueError(f"{label or robot.name}: closed chains of robot {robot.name} do not close at frame {f} "
                             f"(residual {err:.2e} m after 60 iterations); the serial joints are out of the "
                             "linkage's reach")
        prev = q[adrs].copy()
    return out


def _check_qpos(model, qpos, fps, label) -> tuple[np.ndarray, float]:
    try:
        qpos = np.asarray(qpos, np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{label}: qpos is not numeric ({e})") from None
    if qpos.ndim != 2 or qpos.shape[1] != model.nq or qpos.shape[0] < 1:
        raise ValueError(f"{label}: qpos has shape {qpos.shape}, expected (frames >= 1, nq={model.nq})")
    try:
        motion_io.check_finite(label, "qpos", qpos, qpos_labels(model))
    except MotionFormatError as e:
        raise ValueError(str(e)) from None
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        raise ValueError(f"{label}: fps {fps!r} is not a number") from None
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"{label}: fps {fps} must be positive")
    qpos = qpos.copy()
    for adr in _quat_adrs(model):
        try:
            qpos[:, adr:adr + 4] = motion_io.unit_quat(label, qpos[:, adr:adr + 4], f"quaternion at qpos[{adr}:{adr + 4}]")
        except MotionFormatError as e:
            raise ValueError(str(e)) from None
    return qpos, fps


def from_qpos(robot, qpos, fps, name: str, source: str) -> Motion:
    """Build a Motion from a MuJoCo qpos sequence (F, nq) at ``fps``.

    Steps: validate (shape, finite, unit quaternions; small norm errors are normalized),
    clip joint-limit violations (reported on ``Motion.clipped``, counted in source
    frames), resample to 50 Hz, solve closed chains (robots with equality constraints:
    motor and linkage joints follow the serial joints), forward kinematics per frame,
    finite-difference velocities at 50 Hz.
    """
    robot = as_robot(robot)
    model = robot.mj_model
    label = f"{source} ({name})" if source else name
    qpos, fps = _check_qpos(model, qpos, fps, label)
    qpos, report = clip_limits(robot, qpos)
    q = resample(model, qpos, fps, FPS)
    if model.neq:
        q = solve_closed_chains(robot, q, label)
        q, extra = clip_limits(robot, q)
        report = report.merged(extra)
    dt = 1.0 / FPS
    pos, body_q = forward_kinematics(robot, q)
    quat_c = quat.continuous(body_q)
    joint_pos = q[:, robot.qpos_adr]
    return Motion(
        robot=robot.name, name=name, source=source, fps=FPS, root_pos=q[:, :3].copy(), root_quat=q[:, 3:7].copy(),
        joint_pos=joint_pos, joint_vel=_fd(joint_pos, dt), body_pos=pos, body_quat=quat_c,
        body_lin_vel=_fd(pos, dt), body_ang_vel=angular_velocity(quat_c, dt), qpos=q, clipped=report)


# ----------------------------------------------------------------------------- windows


def windows(motion: Motion, length_s: float, stride_s: float | None = None) -> list[Motion]:
    """Cut a clip into windows of ``length_s`` seconds, every ``stride_s`` (default: back to back).

    Windows start at frames 0, s, 2s, ... while they fit; if frames remain after the last
    one, a final window ends at the last frame (so every frame is covered). A clip no
    longer than one window is returned whole. Names are ``<clip>[start:stop]``.
    """
    if not (length_s > 0 and math.isfinite(length_s)):
        raise ValueError(f"windows: length_s {length_s} must be positive")
    n = max(1, int(round(length_s * motion.fps)))
    s = n if stride_s is None else int(round(stride_s * motion.fps))
    if s < 1:
        raise ValueError(f"windows: stride_s {stride_s} is below one frame at {motion.fps} fps")
    F = motion.num_frames
    if F <= n:
        return [motion.frames(0, F, f"{motion.name}[0:{F}]")]
    starts = list(range(0, F - n + 1, s))
    if starts[-1] + n < F:
        starts.append(F - n)
    return [motion.frames(a, a + n, f"{motion.name}[{a}:{a + n}]") for a in starts]


# ----------------------------------------------------------------------------- files


def save(motion: Motion, path, robot=None, derived: bool = True) -> Path:
    """Write a Motion in the harness's NPZ layout (atomic: temp file, then rename).

    Keys: ``format`` (``study.motion/1``), robot, name, source, fps, the Motion arrays,
    ``qpos``, ``joint_names`` and ``body_names`` (to detect a changed robot config on load)
    and ``clipped`` (the limit report as JSON). Strings are 0-d unicode arrays, so the file
    loads with ``allow_pickle=False``. ``derived=False`` stores qpos alone (about a tenth of
    the size): ``load_npz`` rebuilds the other arrays with ``from_qpos`` (forward kinematics
    and finite differences of the 50 Hz qpos, so the same arrays to float rounding).
    """
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    robot = as_robot(motion.robot if robot is None else robot)
    if robot.name != motion.robot:
        raise ValueError(f"save: motion {motion.name!r} is for {motion.robot!r}, not {robot.name!r}")
    data = {
        "format": np.array(FORMAT), "robot": np.array(motion.robot), "name": np.array(motion.name),
        "source": np.array(motion.source), "fps": np.array(float(motion.fps)),
        "joint_names": np.array(robot.joint_names), "body_names": np.array(robot.tracked_bodies),
        "clipped": np.array(motion.clipped.to_json()),
    }
    if derived:
        for k in ARRAY_FIELDS:
            data[k] = np.asarray(getattr(motion, k), np.float64 if k in ("root_pos", "root_quat", "joint_pos")
                                 else np.float32)
    elif abs(motion.fps - FPS) > 1e-9:
        raise ValueError(f"save: a qpos-only file needs a {FPS:g} fps motion, {motion.name!r} is at {motion.fps}")
    qpos = motion.qpos
    if qpos is None:
        qpos = np.tile(robot.default_qpos, (motion.num_frames, 1))
        qpos[:, :3], qpos[:, 3:7], qpos[:, robot.qpos_adr] = motion.root_pos, motion.root_quat, motion.joint_pos
    data["qpos"] = np.asarray(qpos, np.float64)
    with files.atomic(path) as f:
        np.savez(f, **data)
    return path


def is_study_npz(path) -> bool:
    path = Path(path)
    if path.suffix.lower() != ".npz" or not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            return "format" in z.files
    except Exception:
        return False


def load_npz(path, robot=None) -> Motion:
    """Read a Motion written by ``save``; with ``robot``, check it matches that robot's config."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise MotionFormatError(f"{path}: no such file") from None
    except Exception as e:
        raise MotionFormatError(f"{path}: not a readable NPZ ({e})") from None
    if str(d.get("format", "")) != FORMAT:
        raise MotionFormatError(f"{path}: not a study motion NPZ (format key {d.get('format')!r}, expected {FORMAT!r})")
    base = {"robot", "name", "source", "fps", "joint_names", "body_names", "qpos"}
    have = set(ARRAY_FIELDS) & set(d)
    if base - set(d) or have and have != set(ARRAY_FIELDS):
        lack = (base | (set(ARRAY_FIELDS) if have else set())) - set(d)
        raise MotionFormatError(f"{path}: study motion NPZ lacks key(s) {sorted(lack)}")
    derived = bool(have)  # False: a qpos-only file (save(..., derived=False))
    arrs = {k: np.asarray(d[k], np.float64) for k in (ARRAY_FIELDS if derived else ()) + ("qpos",)}
    F = arrs["qpos"].shape[0]
    jn, bn = tuple(map(str, d["joint_names"])), tuple(map(str, d["body_names"]))
    labels = {"qpos": motion_io.ROOT_WXYZ + motion_io.joint_labels(jn),  # as save() writes it (free root)
              "root_pos": motion_io.ROOT_WXYZ[:3], "root_quat": motion_io.ROOT_WXYZ[3:]}
    labels.update({k: motion_io.joint_labels(jn) for k in ("joint_pos", "joint_vel")})
    labels.update({k: tuple(f"body {b}" for b in bn) for k in ("body_pos", "body_quat", "body_lin_vel",
                                                               "body_ang_vel")})
    for k, v in arrs.items():
        if v.shape[0] != F:
            raise MotionFormatError(f"{path}: {k} has {v.shape[0]} frames, qpos {F}")
        motion_io.check_finite(path, k, v, labels.get(k) if v.ndim > 1 else None)
    name = str(d["robot"])
    if robot is not None or not derived:
        robot = as_robot(robot if robot is not None else name)
        if name != robot.name:
            raise WrongRobotError(f"{path}: motion is for robot {name!r}, not {robot.name!r}")
        if jn != robot.joint_names or bn != robot.tracked_bodies or arrs["qpos"].shape[1] != robot.mj_model.nq:
            raise MotionFormatError(f"{path}: saved for another version of robot {name!r} (joints, tracked bodies or "
                                    "nq differ from robots/" f"{name}.toml); rebuild it")
    clipped = LimitReport.from_json(str(d["clipped"])) if "clipped" in d else LimitReport()
    if not derived:
        if abs(float(d["fps"]) - FPS) > 1e-9:
            raise MotionFormatError(f"{path}: a qpos-only motion must be at {FPS:g} fps, fps is {float(d['fps'])}")
        m = from_qpos(robot, arrs["qpos"], FPS, str(d["name"]), str(d["source"]))
        return replace(m, clipped=clipped)
    return Motion(robot=name, name=str(d["name"]), source=str(d["source"]), fps=float(d["fps"]),
                  clipped=clipped, **arrs)


def load_all(path, robot, quat_order: str | None = None, fps: float | None = None) -> list[Motion]:
    """Every clip of a motion file as Motions for ``robot`` (format by extension and content)."""
    robot = as_robot(robot)
    if is_study_npz(path):
        return [load_npz(path, robot)]
    return [from_qpos(robot, q, raw.fps, raw.name, str(path))
            for raw, q in motion_io.read(path, robot, quat_order, fps)]


def load(path, robot, clip: str | None = None, quat_order: str | None = None, fps: float | None = None) -> Motion:
    """One Motion from a file; ``clip`` picks one clip of a multi-clip pickle."""
    robot = as_robot(robot)
    if is_study_npz(path):
        return load_npz(path, robot)
    items = motion_io.read(path, robot, quat_order, fps)
    if clip is not None:
        items = [(r, q) for r, q in items if r.name == clip]
        if not items:
            names = [r.name for r in motion_io.parse(path, quat_order, fps)]
            raise MotionFormatError(f"{path}: no clip {clip!r}; clips: {names}")
    elif len(items) > 1:
        raise MotionFormatError(f"{path}: holds {len(items)} clips {[r.name for r, _ in items]}; pass clip=NAME "
                                "(or use load_all)")
    raw, q = items[0]
    return from_qpos(robot, q, raw.fps, raw.name, str(path))


def motion_files(folder) -> tuple[list[Path], list[Path]]:
    """(motion files, other files) under a folder, recursively, sorted."""
    mine, other = [], []
    for p in sorted(Path(folder).rglob("*")):
        if p.is_file():
            (mine if p.suffix.lower() in motion_io.MOTION_EXTS else other).append(p)
    return mine, other
