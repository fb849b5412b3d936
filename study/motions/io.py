"""Readers for the reference-motion file formats of ``../shared/motions/SOURCES.md``.

Every reader validates what it reads and returns ``Raw`` records: root position,
root quaternion (wxyz, unit), joint angles in the *file's* documented joint order,
and the stored frame rate. ``to_qpos`` then places a record into a robot's MuJoCo
qpos layout (free base position, base quaternion wxyz, each joint at its
``jnt_qposadr``), matching the file's joint names to the robot's MJCF joint names.

Formats (``parse`` dispatches on the extension, then on the content):

=================  =========================================================================
``unitree_csv``    Unitree LAFAN1 CSV: no header, ``x y z qx qy qz qw`` + joints; 36 columns
                   (G1 29-DoF) or 26 (H1 19-DoF). Root quaternion **xyzw**.
``kimodo_csv``     The same layout with the quaternion **wxyz** (ProtoMotions Kimodo clips).
                   Rule: a CSV whose path contains ``kimodo`` is wxyz, every other CSV xyzw;
                   ``quat_order=`` overrides, and a clip that is upright only under the
                   other order is refused with a message that says so.
``mjlab_npz``      mjlab / BeyondMimic training NPZ: ``fps``, ``joint_pos`` (N, 29, G1 order),
                   ``body_pos_w`` / ``body_quat_w`` (N, B, wxyz); the root is body 0.
``holosoma_npz``   holosoma NPZ: ``joint_pos`` is the full MuJoCo qpos (root xyz, quat wxyz,
                   joints named by ``joint_names``), ``fps``.
``study_npz``      the harness's own layout (``study.motions.motion.save``), recognised by its
                   ``format`` key.
``asap_pkl``       ASAP / HumanoidVerse joblib pickle ``{clip: {root_trans_offset, root_rot
                   (xyzw), dof, fps}}``; 23-DoF (G1 without wrists), 29-DoF or Oli 31-DoF.
``gmt_pkl``        GMT plain pickle ``{fps, root_pos, root_rot (xyzw), dof_pos (23)}``.
``any2any_npy``    Any2Any "wbt_lite_mlp" ``.npy`` (a pickled dict: ``dof_pos_vel``,
                   ``body_states``, ``dof_names``, ``body_names``, ``fps``). The quaternion
                   convention is not fixed upstream, so it is decided by forward
                   kinematics: the order under which the stored body positions are
                   reproduced wins, and neither matching is an error.
=================  =========================================================================

Pickles are never unpickled with ``pickle.load``: ``study.motions.unpickle`` resolves
only numpy's array/dtype/scalar reconstruction functions, a few inert builtins and
joblib's ``NumpyArrayWrapper`` (whose raw array bytes it reads itself); any other
global, a persistent id or a BUILD on anything but an array raises
``UnsafePickleError`` before any of the file's code could run.

23-DoF G1 clips are expanded to the 29-DoF robot with the six wrist joints at zero.
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from study.motions.errors import WrongRobotError, format_error
from study.motions.unpickle import restricted_load

QUAT_TOL = 1e-3  # |norm - 1| above this is an error; below it the quaternion is normalized
# GMT pickles store un-normalized root quaternions (norms 0.961-0.997 in all four files of
# SOURCES.md, varying smoothly, as after filtering); MuJoCo normalizes qpos quaternions, so
# GMT clips get a wider tolerance, and the note on the clip gives the range found.
GMT_QUAT_TOL = 0.05
MOTION_EXTS = (".csv", ".npz", ".pkl", ".npy")
STUDY_FORMAT = "study.motion/1"


# ----------------------------------------------------------------------------- joint orders


@dataclass(frozen=True)
class JointOrder:
    """A documented joint order of a file format (names are MJCF joint names)."""

    name: str
    robot: str  # the robot this order belongs to
    joints: tuple[str, ...]
    zero_fill: tuple[str, ...] = ()  # robot joints the file leaves out; they are set to 0 rad


G1_29 = JointOrder("G1 29-DoF", "g1", (
    "left_hip_pitch_joint", "left_hip_roll_joint", "left_hip_yaw_joint", "left_knee_joint",
    "left_ankle_pitch_joint", "left_ankle_roll_joint",
    "right_hip_pitch_joint", "right_hip_roll_joint", "right_hip_yaw_joint", "right_knee_joint",
    "right_ankle_pitch_joint", "right_ankle_roll_joint",
    "waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint",
    "left_shoulder_pitch_joint", "left_shoulder_roll_joint", "left_shoulder_yaw_joint", "left_elbow_joint",
    "left_wrist_roll_joint", "left_wrist_pitch_joint", "left_wrist_yaw_joint",
    "right_shoulder_pitch_joint", "right_shoulder_roll_joint", "right_shoulder_yaw_joint", "right_elbow_joint",
    "right_wrist_roll_joint", "right_wrist_pitch_joint", "right_wrist_yaw_joint",
))
_WRISTS = tuple(j for j in G1_29.joints if "wrist" in j)
G1_23 = JointOrder("G1 23-DoF (no wrists)", "g1", G1_29.joints[:19] + G1_29.joints[22:26], zero_fill=_WRISTS)
H1_19 = JointOrder("H1 19-DoF", "h1", (
    "left_hip_yaw", "left_hip_roll", "left_hip_pitch", "left_knee", "left_ankle",
    "right_hip_yaw", "right_hip_roll", "right_hip_pitch", "right_knee", "right_ankle",
    "torso",
    "left_shoulder_pitch", "left_shoulder_roll", "left_shoulder_yaw", "left_elbow",
    "right_shoulder_pitch", "right_shoulder_roll", "right_shoulder_yaw", "right_elbow",
))
# Any2Any's Oli-native (Isaac Lab runtime) order, from ANY2ANY_OLI_FORMAT.md.
OLI_31 = JointOrder("Oli 31-DoF (Isaac Lab order)", "oli", tuple(f"{n}_joint" for n in (
    "left_hip_pitch", "right_hip_pitch", "waist_yaw", "left_hip_roll", "right_hip_roll", "waist_roll",
    "left_hip_yaw", "right_hip_yaw", "waist_pitch", "left_knee", "right_knee", "head_yaw",
    "left_shoulder_pitch", "right_shoulder_pitch", "left_ankle_pitch", "right_ankle_pitch", "head_pitch",
    "left_shoulder_roll", "right_shoulder_roll", "left_ankle_roll", "right_ankle_roll", "left_shoulder_yaw",
    "right_shoulder_yaw", "left_elbow", "right_elbow", "left_wrist_yaw", "right_wrist_yaw", "left_wrist_pitch",
    "right_wrist_pitch", "left_wrist_roll", "right_wrist_roll")))

# Body order of the mjlab/BeyondMimic G1 NPZ (body_pos_w etc.): mjlab g1.xml, no names in the file.
MJLAB_G1_BODIES = ("pelvis",) + tuple(
    f"{side}_{link}_link" for side in ("left", "right")
    for link in ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")) + (
    "waist_yaw_link", "waist_roll_link", "torso_link") + tuple(
    f"{side}_{link}_link" for side in ("left", "right")
    for link in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw"))

CSV_ORDERS = {7 + len(G1_29.joints): G1_29, 7 + len(H1_19.joints): H1_19}  # columns -> order
DOF_ORDERS = {23: G1_23, 29: G1_29, 31: OLI_31}  # pickle dof count -> order


def _norm(name: str) -> str:
    return str(name).removesuffix("_joint")


# ----------------------------------------------------------------------------- records


@dataclass(frozen=True, eq=False)
class Raw:
    """One validated clip as stored in a file, before it is placed in a robot's qpos."""

    path: str
    name: str
    format: str
    fps: float
    root_pos: np.ndarray  # (F, 3)
    root_quat: np.ndarray  # (F, 4) wxyz, unit
    joints: np.ndarray  # (F, J) rad, in ``order.joints``
    order: JointOrder
    notes: tuple[str, ...] = ()
    # any2any_npy only: the root quaternion is decided by FK (see module doc).
    quat_candidates: dict = field(default_factory=dict)  # order -> (F, 4) wxyz
    body_check: tuple = ()  # (body names, (F, B, 3) positions) to decide it

    @property
    def frames(self) -> int:
        return int(self.joints.shape[0])

    @property
    def robot(self) -> str:
        return self.order.robot


ROOT_XYZW = ("root x", "root y", "root z", "root qx", "root qy", "root qz", "root qw")  # CSV, pickles
ROOT_WXYZ = ("root x", "root y", "root z", "root qw", "root qx", "root qy", "root qz")  # MuJoCo qpos, kimodo


def joint_labels(names) -> tuple[str, ...]:
    """Column labels for joint angles, in the order of ``names``."""
    return tuple(f"joint {n}" for n in names)


def check_finite(path, what: str, a: np.ndarray, labels=None) -> None:
    """Refuse NaN/inf; the message names the first frame and, with ``labels`` (one per index of axis 1:
    ``joint <name>``, ``root qx``, ``body <name>``), what the bad column holds."""
    bad = ~np.isfinite(a)
    if not bad.any():
        return
    idx = np.argwhere(bad)[0]
    msg = f"{int(bad.sum())} NaN/inf value(s) in {what}"
    if len(idx) < 2:
        raise format_error(path, f"{msg} (first at frame {idx[0]})")
    c = int(idx[1])
    axis = "column" if a.ndim == 2 else "index"
    if labels is None or len(labels) != a.shape[1]:
        raise format_error(path, f"{msg} (first at frame {idx[0]}, {axis} {c})")
    cols = [int(k) for k in np.nonzero(bad.reshape(bad.shape[0], bad.shape[1], -1).any(axis=(0, 2)))[0]]
    others = [labels[k] for k in cols if k != c]
    also = ""
    if others:
        also = "; also in " + ", ".join(others[:4]) + (f" and {len(others) - 4} more" if len(others) > 4 else "")
    raise format_error(path, f"{msg}: first at frame {idx[0]} in {labels[c]} ({axis} {c}){also}")


def _as_float(path, what: str, a, ndim: int, last: int | None = None, labels=None) -> np.ndarray:
    """``a`` as float64 of ``ndim`` dimensions, finite; ``labels`` name the indices of axis 1 in
    messages (or a function of the shape that returns them, for orders known from the width)."""
    try:
        a = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise format_error(path, f"{what} is not numeric ({e})") from None
    if a.ndim != ndim or (last is not None and a.shape[-1] != last):
        want = f"{ndim}-D" + (f" with last axis {last}" if last is not None else "")
        raise format_error(path, f"{what} has shape {a.shape}, expected {want}")
    if a.shape[0] == 0:
        raise format_error(path, f"{what} has no frames")
    check_finite(path, what, a, labels(a.shape) if callable(labels) else labels)
    return a


def _qpos_labels(joint_names) -> Callable[[tuple], tuple | None]:
    """Labels of a MuJoCo qpos (root xyz, wxyz, joints) when its width matches ``joint_names``."""
    names = tuple(str(n) for n in np.asarray(joint_names).reshape(-1))
    return lambda shape: ROOT_WXYZ + joint_labels(names) if shape[1] == 7 + len(names) else None


def _dof_labels(shape) -> tuple | None:
    """Labels of a pickle's joint array from its documented order (DOF_ORDERS by width)."""
    o = DOF_ORDERS.get(shape[1])
    return joint_labels(o.joints) if o is not None else None


def unit_quat(path, q: np.ndarray, what: str = "root quaternion", tol: float = QUAT_TOL) -> np.ndarray:
    """Check |q| = 1 within ``tol`` (error naming the frame otherwise) and normalize."""
    n = np.linalg.norm(q, axis=-1)
    bad = np.abs(n - 1.0) > tol
    if bad.any():
        i = np.argwhere(bad)[0]
        raise format_error(path, f"non-unit {what}: norm {n[tuple(i)]:.6f} at frame {i[0]} "
                         f"({int(bad.sum())} frame(s) off by more than {tol:g})")
    return q / n[..., None]


def _fps(path, v) -> float:
    try:
        f = float(np.asarray(v, dtype=np.float64).reshape(-1)[0])
    except (TypeError, ValueError, IndexError):
        raise format_error(path, f"fps {v!r} is not a number") from None
    if not (np.isfinite(f) and f > 0):
        raise format_error(path, f"fps {f} must be a positive finite number")
    return f


def _upright(q_wxyz: np.ndarray) -> float:
    """Mean world-z component of the body z axis: ~1 for an upright robot."""
    return float(np.mean(1.0 - 2.0 * (q_wxyz[:, 1] ** 2 + q_wxyz[:, 2] ** 2)))


def _reorder(q: np.ndarray, order: str) -> np.ndarray:
    if order == "wxyz":
        return q
    if order == "xyzw":
        return q[:, [3, 0, 1, 2]]
    raise ValueError(f"quat_order {order!r}: valid are 'xyzw', 'wxyz'")


def _root_quat(path, q: np.ndarray, order: str, check_other: bool = True,
               tol: float = QUAT_TOL) -> tuple[np.ndarray, tuple]:
    """Reorder to wxyz, refuse an order under which the clip is upright only read the other way."""
    notes = ()
    n = np.linalg.norm(q, axis=-1)
    small = np.abs(n - 1.0)
    qw = unit_quat(path, _reorder(q, order), tol=tol)
    if small.max() > 1e-6:
        notes = (f"root quaternion normalized (norms {n.min():.4f}..{n.max():.4f})",)
    if check_other:
        other = "wxyz" if order == "xyzw" else "xyzw"
        up, up_other = _upright(qw), _upright(_reorder(q, other) / n[:, None])
        if up < 0.3 and up_other > 0.7:
            raise format_error(path, f"root quaternion read as {order} gives a mean up-axis z of {up:.2f} "
                             f"(robot lying down) but {up_other:.2f} as {other}; pass quat_order={other!r} "
                             f"if the file really is {other}")
    return qw, notes


# ----------------------------------------------------------------------------- CSV


def _parse_csv(path: Path, quat_order: str | None, fps: float | None) -> list[Raw]:
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise format_error(path, "not a text file (a Unitree LAFAN1 CSV is comma-separated text)") from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines:
        raise format_error(path, "empty file")
    counts = np.fromiter((ln.count(",") + 1 for ln in lines), dtype=np.int64, count=len(lines))
    ncol = int(counts[0])
    bad = np.nonzero(counts != ncol)[0]
    if bad.size:
        r = int(bad[0])
        raise format_error(path, f"wrong column count: row {r + 1} has {counts[r]} columns, row 1 has {ncol} "
                         f"({bad.size} inconsistent row(s))")
    if ncol not in CSV_ORDERS:
        known = ", ".join(f"{c} ({o.name})" for c, o in CSV_ORDERS.items())
        raise format_error(path, f"wrong column count: {ncol} columns; a Unitree LAFAN1 CSV has 7 root columns "
                         f"plus the joints: {known}")
    order = CSV_ORDERS[ncol]
    try:
        data = np.loadtxt(lines, delimiter=",", dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise format_error(path, f"non-numeric value ({e}); the format has no header row") from None
    if quat_order is None:
        quat_order = "wxyz" if "kimodo" in str(path).lower() else "xyzw"
    root = ROOT_WXYZ if quat_order == "wxyz" else ROOT_XYZW
    check_finite(path, "the CSV values", data, root + joint_labels(order.joints))
    fmt = "kimodo_csv" if quat_order == "wxyz" else "unitree_csv"
    qw, notes = _root_quat(path, data[:, 3:7], quat_order)
    if fps is None:
        fps = _csv_fps(path)
        notes += (f"fps {fps:g} from the source rule (not stored in CSVs)",)
    else:
        fps = _fps(path, fps)
    return [Raw(str(path), path.stem, fmt, fps, data[:, :3], qw, data[:, 7:], order, notes)]


# Frame rates of the CSV sources (SOURCES.md): the CSVs do not store them.
CSV_FPS_RULES = (
    ("unitree_rl_lab_dances", 60.0), ("g1_moves", 60.0), ("kimodo", 30.0),
    ("unitree_rl_mjlab", 30.0), ("lafan", 30.0),
)


def _csv_fps(path: Path) -> float:
    s = str(path).lower()
    for key, fps in CSV_FPS_RULES:
        if key in s:
            return fps
    if "60hz" in s or "_60fps" in s:
        return 60.0
    if "30hz" in s or "_30fps" in s:
        return 30.0
    raise format_error(path, "CSV motions do not store their frame rate and this path matches no source of "
                     "SOURCES.md (g1_moves, unitree_rl_lab_dances: 60 fps; lafan, unitree_rl_mjlab, kimodo: "
                     "30 fps); pass fps= explicitly")


# ----------------------------------------------------------------------------- NPZ


def _open_npz(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except ValueError as e:
        if "allow_pickle" in str(e) or "Object arrays" in str(e):
            raise format_error(path, "the NPZ holds pickled object arrays; refusing to unpickle them") from None
        raise format_error(path, f"not a readable NPZ ({e})") from None
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise format_error(path, f"not a readable NPZ archive ({e})") from None


def _order_from_names(path, names) -> JointOrder:
    names = tuple(str(n) for n in np.asarray(names).reshape(-1))
    for o in (G1_29, H1_19, OLI_31):
        if {_norm(n) for n in names} == {_norm(n) for n in o.joints}:
            return JointOrder(o.name + " (names from file)", o.robot, names, o.zero_fill)
    return JointOrder(f"{len(names)} joints named in the file", "", names)


def _parse_npz(path: Path) -> list[Raw]:
    z = _open_npz(path)
    keys = set(z)
    if "format" in keys:
        fmt = str(z["format"])
        if fmt != STUDY_FORMAT:
            raise format_error(path, f"NPZ format {fmt!r} is not supported; this harness writes {STUDY_FORMAT!r}")
        need = {"robot", "name", "fps", "qpos", "joint_names"}
        if need - keys:
            raise format_error(path, f"study motion NPZ lacks key(s) {sorted(need - keys)}")
        qpos = _as_float(path, "qpos", z["qpos"], 2, labels=_qpos_labels(z["joint_names"]))
        fps = _fps(path, z["fps"])
        order = JointOrder(f"study motion ({z['robot']})", str(z["robot"]), ())
        return [Raw(str(path), str(z["name"]), "study_npz", fps, qpos[:, :3], unit_quat(path, qpos[:, 3:7]),
                    qpos[:, 7:], order, (f"robot {z['robot']}",))]
    if "joint_pos" not in keys or "fps" not in keys:
        raise format_error(path, f"unknown NPZ layout (keys {sorted(keys)}); known: study motion NPZ ('format' key), "
                         "mjlab/BeyondMimic (fps, joint_pos, body_pos_w, body_quat_w), holosoma (fps, joint_pos "
                         "= qpos, joint_names)")
    fps = _fps(path, z["fps"])
    jp = z["joint_pos"]
    if "joint_names" in keys:  # holosoma: joint_pos is the MuJoCo qpos
        names = np.asarray(z["joint_names"]).reshape(-1)
        qpos = _as_float(path, "joint_pos", jp, 2, labels=_qpos_labels(names))
        if qpos.shape[1] != 7 + names.size:
            raise format_error(path, f"holosoma NPZ: joint_pos has {qpos.shape[1]} columns, expected 7 + "
                             f"{names.size} joint_names = {7 + names.size}")
        qw, notes = _root_quat(path, qpos[:, 3:7], "wxyz")
        return [Raw(str(path), path.stem, "holosoma_npz", fps, qpos[:, :3], qw, qpos[:, 7:],
                    _order_from_names(path, names), notes)]
    if "body_pos_w" in keys and "body_quat_w" in keys:  # mjlab / BeyondMimic
        bodies = tuple(f"body {b}" for b in MJLAB_G1_BODIES)
        joints = _as_float(path, "joint_pos", jp, 2, labels=joint_labels(G1_29.joints))
        bp = _as_float(path, "body_pos_w", z["body_pos_w"], 3, 3, labels=bodies)
        bq = _as_float(path, "body_quat_w", z["body_quat_w"], 3, 4, labels=bodies)
        if not (bp.shape[0] == bq.shape[0] == joints.shape[0]):
            raise format_error(path, f"frame counts differ: joint_pos {joints.shape[0]}, body_pos_w {bp.shape[0]}, "
                             f"body_quat_w {bq.shape[0]}")
        if joints.shape[1] != len(G1_29.joints):
            raise format_error(path, f"mjlab NPZ with {joints.shape[1]} joints: only the G1 29-DoF order is "
                             "documented for this format (SOURCES.md 1c)")
        qw, notes = _root_quat(path, bq[:, 0], "wxyz")
        return [Raw(str(path), path.stem, "mjlab_npz", fps, bp[:, 0], qw, joints, G1_29,
                    notes + ("root = body 0 (pelvis) of body_pos_w/body_quat_w",))]
    raise format_error(path, f"unknown NPZ layout (keys {sorted(keys)}): joint_pos without joint_names (holosoma) "
                     "or body_pos_w/body_quat_w (mjlab)")


# ----------------------------------------------------------------------------- pickles


def _dof_order(path, n: int) -> JointOrder:
    if n not in DOF_ORDERS:
        raise format_error(path, f"{n} joint columns: no documented joint order "
                         f"(known: {', '.join(f'{k} = {o.name}' for k, o in DOF_ORDERS.items())})")
    return DOF_ORDERS[n]


def _pickle_clip(path: Path, name: str, fmt: str, d: dict, pos_key: str, dof_key: str) -> Raw:
    miss = [k for k in (pos_key, "root_rot", dof_key, "fps") if k not in d]
    if miss:
        raise format_error(path, f"clip {name!r} lacks key(s) {miss} (has {sorted(map(str, d))})")
    pos = _as_float(path, pos_key, d[pos_key], 2, 3, labels=ROOT_XYZW[:3])
    rot = _as_float(path, "root_rot", d["root_rot"], 2, 4, labels=ROOT_XYZW[3:])
    dof = _as_float(path, dof_key, d[dof_key], 2, labels=_dof_labels)
    if not (pos.shape[0] == rot.shape[0] == dof.shape[0]):
        raise format_error(path, f"clip {name!r}: frame counts differ ({pos_key} {pos.shape[0]}, root_rot "
                         f"{rot.shape[0]}, {dof_key} {dof.shape[0]})")
    order = _dof_order(path, dof.shape[1])
    qw, notes = _root_quat(path, rot, "xyzw", tol=GMT_QUAT_TOL if fmt == "gmt_pkl" else QUAT_TOL)
    if order.zero_fill:
        notes += (f"{order.name}: {len(order.zero_fill)} missing joints set to 0",)
    return Raw(str(path), name, fmt, _fps(path, d["fps"]), pos, qw, dof, order, notes)


def _parse_pkl(path: Path) -> list[Raw]:
    obj = restricted_load(path)
    if not isinstance(obj, dict) or not obj:
        raise format_error(path, f"pickle holds a {type(obj).__name__}, expected a motion dict")
    if "dof_pos" in obj and "root_pos" in obj:
        return [_pickle_clip(path, path.stem, "gmt_pkl", obj, "root_pos", "dof_pos")]
    if all(isinstance(v, dict) for v in obj.values()):
        out = []
        for name, clip in obj.items():
            if "dof" not in clip:
                raise format_error(path, f"clip {name!r} lacks key 'dof' (has {sorted(map(str, clip))}); "
                                 "expected an ASAP/HumanoidVerse motion")
            pos_key = "root_trans_offset" if "root_trans_offset" in clip else "root_pos"
            out.append(_pickle_clip(path, str(name), "asap_pkl", clip, pos_key, "dof"))
        return out
    raise format_error(path, f"unknown pickle layout (top-level keys {sorted(map(str, obj))[:8]}); known: GMT "
                     "(fps, root_pos, root_rot, dof_pos), ASAP ({clip: {root_trans_offset, root_rot, dof, fps}})")


def _parse_npy(path: Path) -> list[Raw]:
    data = path.read_bytes()
    fh = io.BytesIO(data)
    try:
        major, _ = np.lib.format.read_magic(fh)
        shape, _, dtype = (np.lib.format.read_array_header_1_0(fh) if major == 1
                           else np.lib.format.read_array_header_2_0(fh))
    except (ValueError, OSError) as e:
        raise format_error(path, f"not a .npy file ({e})") from None
    if not dtype.hasobject:
        raise format_error(path, f"plain {dtype} array of shape {shape}: a motion .npy (Any2Any wbt_lite_mlp) holds a "
                         "pickled dict")
    obj = restricted_load(path, data[fh.tell():])
    if isinstance(obj, np.ndarray) and obj.dtype.hasobject and obj.size == 1:
        obj = obj.reshape(()).item()
    if not isinstance(obj, dict):
        raise format_error(path, f".npy holds a {type(obj).__name__}, expected the Any2Any motion dict")
    need = ("dof_pos_vel", "body_states", "dof_names", "body_names")
    miss = [k for k in need if k not in obj]
    if miss:
        raise format_error(path, f"Any2Any .npy lacks key(s) {miss} (has {sorted(map(str, obj))})")
    dof_names = [str(n) for n in obj["dof_names"]]
    body_names = [str(n) for n in obj["body_names"]]
    dpv = _as_float(path, "dof_pos_vel", obj["dof_pos_vel"], 3, 2, labels=joint_labels(dof_names))
    bs = _as_float(path, "body_states", obj["body_states"], 3, 13, labels=tuple(f"body {b}" for b in body_names))
    if dpv.shape[1] != len(dof_names) or bs.shape[1] != len(body_names) or dpv.shape[0] != bs.shape[0]:
        raise format_error(path, f"shapes disagree: dof_pos_vel {dpv.shape}, {len(dof_names)} dof_names, body_states "
                         f"{bs.shape}, {len(body_names)} body_names")
    notes = ()
    fps = obj.get("fps")
    if fps is None:
        fps, notes = 50.0, ("no fps stored: 50 Hz assumed (as the Any2Any converter does)",)
    cands = {o: unit_quat(path, _reorder(bs[:, 0, 3:7], o)) for o in ("xyzw", "wxyz")}
    return [Raw(str(path), path.stem, "any2any_npy", _fps(path, fps), bs[:, 0, :3], cands["wxyz"], dpv[..., 0],
                _order_from_names(path, dof_names), notes, quat_candidates=cands,
                body_check=(tuple(body_names), bs[:, :, :3]))]


# ----------------------------------------------------------------------------- dispatch


def parse(path, quat_order: str | None = None, fps: float | None = None) -> list[Raw]:
    """Read and validate a motion file; one ``Raw`` per clip (ASAP pickles may hold several).

    ``quat_order`` and ``fps`` override the CSV rules (CSVs store neither); other formats
    store both, so giving them there is an error.
    """
    path = Path(path)
    if quat_order not in (None, "xyzw", "wxyz"):
        raise ValueError(f"quat_order {quat_order!r}: valid are None, 'xyzw', 'wxyz'")
    if not path.exists():
        raise format_error(path, "no such file")
    if not path.is_file():
        raise format_error(path, "not a file")
    ext = path.suffix.lower()
    if ext == ".csv":
        return _parse_csv(path, quat_order, fps)
    if quat_order is not None or fps is not None:
        raise format_error(path, f"quat_order/fps apply to CSV files only; {ext} files store their own")
    if ext == ".npz":
        return _parse_npz(path)
    if ext == ".pkl":
        return _parse_pkl(path)
    if ext == ".npy":
        return _parse_npy(path)
    raise format_error(path, f"unknown motion format {ext or '(no extension)'!r}; known: {', '.join(MOTION_EXTS)}")


def _joint_table(model) -> dict:
    import mujoco

    out = {}
    for j in range(model.njnt):
        if int(model.jnt_type[j]) in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            out[_norm(model.joint(j).name)] = j
    return out


def to_qpos(raw: Raw, robot) -> np.ndarray:
    """Place a clip in ``robot``'s qpos layout (F, nq); WrongRobotError when the joints do not match."""
    model = robot.mj_model
    if raw.format == "study_npz":
        if raw.order.robot != robot.name:
            raise WrongRobotError(f"{raw.path}: motion is for robot {raw.order.robot!r}, not {robot.name!r}")
        if raw.joints.shape[1] != model.nq - 7:
            raise format_error(raw.path, f"qpos has {raw.joints.shape[1] + 7} columns; robot {robot.name} has nq={model.nq}")
        return np.concatenate([raw.root_pos, raw.root_quat, raw.joints], 1)
    table = _joint_table(model)
    names = [_norm(n) for n in raw.order.joints]
    missing = [n for n in names if n not in table]
    if missing:
        raise WrongRobotError(
            f"{raw.path}: the file's joints ({raw.order.name}, for {raw.order.robot or 'an unnamed robot'}) do not "
            f"match robot {robot.name}: its MJCF has no joint(s) {missing[:6]}{' ...' if len(missing) > 6 else ''}")
    motors = {m for ch in robot.closed_chains for m in ch.motor_mjcf}
    covered = set(names) | {_norm(z) for z in raw.order.zero_fill}
    uncovered = [mj for mj in robot.mjcf_joint_names if _norm(mj) not in covered and mj not in motors]
    if uncovered:
        raise WrongRobotError(
            f"{raw.path}: the file ({raw.order.name}) does not drive robot {robot.name}'s joint(s) {uncovered[:6]}"
            f"{' ...' if len(uncovered) > 6 else ''}; retarget it to {robot.name} first")
    F = raw.frames
    qpos = np.tile(np.asarray(robot.default_qpos, np.float64), (F, 1))
    qpos[:, :3] = raw.root_pos
    qpos[:, 3:7] = raw.root_quat
    for z in raw.order.zero_fill:
        if _norm(z) in table:
            qpos[:, model.jnt_qposadr[table[_norm(z)]]] = 0.0
    adr = np.array([model.jnt_qposadr[table[n]] for n in names])
    qpos[:, adr] = raw.joints
    if raw.quat_candidates:
        qpos[:, 3:7] = _decide_quat_by_fk(raw, robot, qpos)
    return qpos


def _decide_quat_by_fk(raw: Raw, robot, qpos: np.ndarray) -> np.ndarray:
    import mujoco

    model = robot.mj_model
    names, pos = raw.body_check
    ids = [(i, model.body(n).id) for i, n in enumerate(names) if _body_id(model, n) >= 0]
    if len(ids) < 3:
        raise format_error(raw.path, f"only {len(ids)} of the file's bodies exist in robot {robot.name}; cannot decide "
                             "the quaternion order")
    frames = np.unique(np.linspace(0, raw.frames - 1, min(raw.frames, 12)).astype(int))
    d = mujoco.MjData(model)
    errs = {}
    for order, q in raw.quat_candidates.items():
        e = []
        for f in frames:
            d.qpos[:] = qpos[f]
            d.qpos[3:7] = q[f]
            mujoco.mj_kinematics(model, d)
            e.append(np.median([np.linalg.norm(d.xpos[b] - pos[f, i]) for i, b in ids]))
        errs[order] = float(np.max(e))
    best = min(errs, key=errs.get)
    if errs[best] > 0.02:
        raise format_error(raw.path, "stored body positions match forward kinematics under neither quaternion order "
                             f"(max median error xyzw {errs['xyzw']:.3f} m, wxyz {errs['wxyz']:.3f} m)")
    return raw.quat_candidates[best]


def _body_id(model, name: str) -> int:
    import mujoco

    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)


def read(path, robot, quat_order: str | None = None, fps: float | None = None) -> list[tuple[Raw, np.ndarray]]:
    """``parse`` + ``to_qpos``: each clip with its (F, nq) qpos for ``robot``."""
    return [(r, to_qpos(r, robot)) for r in parse(path, quat_order, fps)]


def robot_of(raw: Raw) -> str:
    """The robot a clip is documented for ('' when the file does not say)."""
    return raw.order.robot
