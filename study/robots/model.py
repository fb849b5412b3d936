"""Robots: project-written configs (robots/*.toml) plus the real MJCF -> a mesh-free MJX model.

A config declares what the MJCF cannot: the canonical semantic name of every actuated
joint, the family, tracked bodies, feet and sole, standing pose, gains and closed
chains. ``build`` transforms the upstream MJCF with ``mujoco.MjSpec``: visual meshes
and all collision geometry are dropped, each foot gets four sphere contacts with an
explicit foot-floor pair, actuators become position servos with the configured gains,
and the physics options are fixed for 50 Hz control. Everything measured (hip axis,
limits, mass, height) is read from the compiled model, so a built model exported to
a folder and loaded back gives the same Robot. The hip-pitch axes are read in the
pelvis frame (the free-joint body) at the standing pose, so an inclination that comes
from a rotated body and one written into the joint axis read the same.

Configs are found in ``--robots DIR`` / ``ANY2ANY_ROBOTS`` before the project's
``robots/`` (``paths.robot_config_dirs``); docs/ADDING_A_ROBOT.md walks through a new one.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from study import paths
from study.robots import toy as toy_robots
from study.robots.config import (BODY_KEYS, GROUPS, ClosedChain, ConfigError, Physics, config_path, one_line,
                                 read_config, validate)


@dataclass(frozen=True, eq=False)
class Robot:
    """A built robot: the MuJoCo model plus the joint semantics the harness needs."""

    name: str
    display: str
    family: str
    model_kind: str
    model_note: str
    source_file: str
    config_file: str
    mj_model: mujoco.MjModel = field(repr=False)
    physics: Physics
    joint_names: tuple[str, ...]
    mjcf_joint_names: tuple[str, ...]
    groups: tuple[str, ...]
    qpos_adr: np.ndarray
    qvel_adr: np.ndarray
    joint_limits: np.ndarray  # (N, 2) rad
    default_joint_pos: np.ndarray  # (N,) rad
    default_qpos: np.ndarray  # (nq,)
    kp: np.ndarray  # (N,) N m / rad
    kd: np.ndarray  # (N,) N m s / rad
    effort_limit: np.ndarray  # (N,) N m, the torque the simulation clamps at (actuator forcerange)
    action_scale: np.ndarray  # (N,) rad per unit action: action_scale_factor x the MJCF's effort limit / kp
    body_keys: tuple[str, ...]
    tracked_bodies: tuple[str, ...]
    tracked_body_ids: np.ndarray
    anchor_body: str
    anchor_index: int  # index of the anchor in tracked_bodies
    feet: tuple[str, ...]
    foot_body_ids: np.ndarray
    hip_pitch_axis: dict  # side -> (3,) unit hip-pitch axis in the pelvis frame at the standing pose
    hip_inclination_deg: float  # mean angle of those axes from the pelvis y axis
    closed_chains: tuple[ClosedChain, ...]
    root_height: float
    height: float
    mass: float
    paper: dict

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def dof_split(self) -> dict[str, int]:
        return {g: sum(1 for x in self.groups if x == g) for g in GROUPS}


# ----------------------------------------------------------------------------- configs


# ----------------------------------------------------------------------------- build


def _source_spec(cfg: dict, assets) -> tuple[mujoco.MjSpec, str]:
    src = cfg["mjcf"]
    if src.startswith("builtin:"):
        return mujoco.MjSpec.from_string(toy_robots.xml(src.split(":", 1)[1])), src
    path = paths.find_asset(src, assets, near=Path(cfg["__file__"]).parent)
    try:
        return mujoco.MjSpec.from_file(str(path)), str(path)
    except Exception as e:  # mujoco's parse errors name the line; add the file
        raise ConfigError(f"{path}: MuJoCo could not parse it: {one_line(e)}") from None


def _strip(spec: mujoco.MjSpec) -> None:
    """Drop every geom, mesh, texture, material, sensor, key, tendon-free extras and actuator."""
    # Default classes may name a material (e.g. T1's class "t1"); the materials go, so clear
    # that field in every class in use, or the geoms added later would inherit a dangling name.
    classes = {spec.default} | {spec.find_default(x.childclass) for x in spec.bodies if x.childclass}
    classes |= {spec.find_default(x.classname.name) for x in spec.geoms if x.classname.name}
    for c in classes:
        if c is not None:
            c.geom.material = ""
    for g in list(spec.geoms):
        spec.delete(g)
    for coll in (spec.meshes, spec.textures, spec.materials, spec.sensors, spec.keys, spec.actuators,
                 spec.pairs, spec.excludes):
        for x in list(coll):
            spec.delete(x)


def _mjcf_joint_info(model: mujoco.MjModel, cfg: dict):
    """Check config joints against the compiled upstream model's actuators."""
    f = cfg["__file__"]
    act_joints = []
    for i in range(model.nu):
        if model.actuator_trntype[i] != mujoco.mjtTrn.mjTRN_JOINT:
            raise ConfigError(f"{f}: MJCF actuator {model.actuator(i).name!r} does not drive a joint")
        act_joints.append(model.joint(int(model.actuator_trnid[i, 0])).name)
    mjcf_of = {canon: spec[0] for canon, spec in cfg["joints"].items()}
    all_joints = {model.joint(j).name for j in range(model.njnt)}
    for canon, mj in mjcf_of.items():
        if mj not in all_joints:
            raise ConfigError(f"{f}: joints.{canon} names MJCF joint {mj!r}, which is not in the MJCF")
    canon_of = {mj: canon for canon, mj in mjcf_of.items()}
    unmapped = [j for j in act_joints if j not in canon_of]
    if unmapped:
        raise ConfigError(f"{f}: MJCF actuator joint(s) {unmapped} are not mapped in [joints]")
    not_actuated = [c for c, mj in mjcf_of.items() if mj not in act_joints]
    if not_actuated:
        raise ConfigError(f"{f}: joints {not_actuated} are not driven by any MJCF actuator")
    return act_joints, canon_of


def _effort(model: mujoco.MjModel, jid: int, act_id: int, f: str = "") -> float:
    lo, hi = model.jnt_actfrcrange[jid]
    if model.jnt_actfrclimited[jid] and hi > 0:
        return float(max(abs(lo), abs(hi)))
    if model.actuator_forcelimited[act_id] and model.actuator_forcerange[act_id, 1] > 0:
        return float(np.abs(model.actuator_forcerange[act_id]).max())
    if model.actuator_gainprm[act_id, 0] == 1 and model.actuator_biastype[act_id] == 0 and model.actuator_ctrllimited[act_id]:
        return float(np.abs(model.actuator_ctrlrange[act_id]).max() * abs(model.actuator_gear[act_id, 0]))
    raise ConfigError(f"{f}: joints: MJCF joint {model.joint(jid).name!r} has no effort limit; valid: an "
                      f"actuatorfrcrange on the joint, a forcerange on its actuator, or a ctrlrange on its motor")


def _by_pattern(table: dict, canon: str, default=None):
    """Last matching regex key wins, so configs go from general to specific."""
    out = default
    for pat, val in (table or {}).items():
        if re.search(pat, canon):
            out = val
    return out


def _gains(cfg, upstream, canon_names, mjcf_names):
    f = cfg["__file__"]
    g = cfg.get("gains", {"mode": "armature"})
    mode = g.get("mode", "armature")
    kp, kd = [], []
    for canon, mj in zip(canon_names, mjcf_names):
        over = _by_pattern(cfg.get("gain_override", {}), canon)
        if over is not None:
            if not (isinstance(over, list) and len(over) == 2 and all(isinstance(x, (int, float)) for x in over)):
                raise ConfigError(f"{f}: gain_override for {canon!r} must be [kp, kd], got {over!r}")
            kp.append(float(over[0])), kd.append(float(over[1]))
            continue
        if mode != "armature":
            raise ConfigError(f"{f}: gains.mode {mode!r}: valid is 'armature' (with gain_override for the rest)")
        arm = float(upstream.dof_armature[upstream.jnt_dofadr[upstream.joint(mj).id]])
        if arm <= 0:
            raise ConfigError(f"{f}: joint {mj!r} has no armature in the MJCF; give it in [gain_override]")
        w = 2 * math.pi * g.get("natural_freq_hz", 10.0)
        z = g.get("damping_ratio", 2.0)
        kp.append(arm * w * w), kd.append(2 * z * arm * w)
    return np.array(kp), np.array(kd)


def _strip_meshes(spec) -> None:
    """Delete every mesh geom and mesh asset of an MjSpec, in place (models built without mesh files)."""
    for gm in list(spec.geoms):
        if gm.type == mujoco.mjtGeom.mjGEOM_MESH:
            spec.delete(gm)
    for m in list(spec.meshes):
        spec.delete(m)


def build_spec(name: str, assets=None, physics: Physics | None = None) -> tuple[mujoco.MjSpec, dict]:
    """The MjSpec transform of the upstream MJCF; returns the spec and the resolved config."""
    physics = physics or Physics()
    cfg = read_config(name)
    validate(cfg)
    f = cfg["__file__"]
    spec, src = _source_spec(cfg, assets)
    # Compile the upstream model once, meshes removed, to read actuators and armature.
    up = spec.copy()
    _strip_meshes(up)
    try:
        upstream = up.compile()
    except Exception as e:
        raise ConfigError(f"{src}: does not compile with meshes removed: {one_line(e)}") from None
    act_joints, canon_of = _mjcf_joint_info(upstream, cfg)
    canon_names = [canon_of[j] for j in act_joints]
    kp, kd = _gains(cfg, upstream, canon_names, act_joints)
    # The MJCF's effort limits rate the motors: the action scale is taken from them. The torque
    # the simulation clamps at is the same unless [effort_limit] gives another (e.g. Oli's, from
    # the released Isaac Lab actuator config).
    rated = np.array([_effort(upstream, upstream.joint(j).id, i, f) for i, j in enumerate(act_joints)])
    effort = np.array([float(_by_pattern(cfg.get("effort_limit"), c, r)) for c, r in zip(canon_names, rated)])

    _strip(spec)
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    opt = spec.option
    opt.timestep = physics.timestep
    opt.integrator = {"euler": mujoco.mjtIntegrator.mjINT_EULER,
                      "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST}[physics.integrator]
    opt.iterations = physics.iterations
    opt.ls_iterations = physics.ls_iterations
    opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    # Closed chains (Luna's ankles and waist). The upstream equality solref (1 ms) is below the
    # two-step floor MuJoCo clamps to, and with the default impedance (0.9..0.95) the loops give
    # ~6 mm at the rod ends under the robot's weight, so the ankle yields and the robot falls:
    # make them near-rigid. The rods' passive ball joints have ~5e-6 kg m^2 about the rod axis,
    # and their upstream damping (0.01) is unstable once damping is explicit (eulerdamp off):
    # give them a 1e-4 armature (mass unchanged).
    for eq in spec.equalities:
        eq.solref = [2 * physics.timestep, 1.0]
        eq.solimp = [0.999, 0.9999, 0.001, 0.5, 2.0]
    for jnt in spec.joints:
        if jnt.type == mujoco.mjtJoint.mjJNT_BALL and jnt.name not in act_joints:
            jnt.armature = max(float(jnt.armature), 1e-4)

    bodies = {b.name: b for b in spec.bodies}
    # Frames: massless, joint-free bodies welded to an MJCF body, for tracking points the
    # MJCF has no body for (e.g. H1's hand at the end of its forearm). Mass is unchanged.
    for fname, fr in (cfg.get("frames") or {}).items():
        if not (isinstance(fr, dict) and isinstance(fr.get("parent"), str) and len(fr.get("pos", ())) == 3):
            raise ConfigError(f"{f}: frames.{fname} must be {{ parent = BODY, pos = [x, y, z] }}, got {fr!r}")
        if fname in bodies:
            raise ConfigError(f"{f}: frames.{fname} clashes with an MJCF body of that name")
        if fr["parent"] not in bodies:
            raise ConfigError(f"{f}: frames.{fname}.parent names body {fr['parent']!r}, which is not in the MJCF")
        bodies[fname] = bodies[fr["parent"]].add_body(name=fname, pos=[float(x) for x in fr["pos"]])
    for key, bname in cfg["bodies"].items():
        if bname not in bodies:
            raise ConfigError(f"{f}: bodies.{key} names body {bname!r}, which is not in the MJCF")
    # Stick-figure visuals (no mass, no contact) so offscreen renders show the robot.
    for b in spec.bodies:
        if b.name == "world":
            continue
        for child in b.bodies:
            p = np.asarray(child.pos, float)
            if np.linalg.norm(p) > 1e-3:
                b.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.02, 0, 0], fromto=[0, 0, 0, *p],
                           contype=0, conaffinity=0, group=1, mass=0, density=0, rgba=[0.6, 0.65, 0.75, 1])
    world = spec.worldbody
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05], contype=0, conaffinity=0,
                   rgba=[0.3, 0.35, 0.4, 1])
    world.add_light(pos=[0, 0, 3], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
    feet = cfg["feet"]
    sole = cfg["sole"]
    r = physics.sphere_radius
    for side, fb in zip(("left", "right"), feet):
        if fb not in bodies:
            raise ConfigError(f"{f}: feet names body {fb!r}, which is not in the MJCF")
        cx, cy, cz = sole["center"]
        hx, hy = sole["half"]
        if side == "right":
            cy = -cy
        for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
            gname = f"{side}_foot_contact{i}"
            bodies[fb].add_geom(name=gname, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[r, 0, 0],
                                pos=[cx + sx * (hx - r), cy + sy * (hy - r), cz + r], contype=0, conaffinity=0,
                                group=3, mass=0, density=0, rgba=[0.9, 0.3, 0.2, 1])
            spec.add_pair(geomname1="floor", geomname2=gname, condim=3,
                          friction=[physics.friction, physics.friction, 0.005, 0.0001, 0.0001])
    for key, radius in physics.body_contacts:
        bname = cfg["bodies"].get(key)
        if bname is None or bname not in bodies:
            raise ConfigError(f"{f}: physics.body_contacts names body {key!r}, which [bodies] does not map; "
                              f"valid: {', '.join(sorted(cfg['bodies']))}")
        gname = f"{key}_floor_contact"
        bodies[bname].add_geom(name=gname, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[float(radius), 0, 0], pos=[0, 0, 0],
                               contype=0, conaffinity=0, group=3, mass=0, density=0, rgba=[0.2, 0.6, 0.9, 1])
        spec.add_pair(geomname1="floor", geomname2=gname, condim=3,
                      friction=[physics.friction, physics.friction, 0.005, 0.0001, 0.0001])
    # Position servos: the PD torque kp (ctrl - q) - kd qdot is clamped at forcerange. A joint's own
    # actuatorfrcrange (G1, T1) clamps it too, so a config limit is written there as well. user[0]
    # keeps the rated effort, so a model exported and loaded back has the same action scale.
    spec.nuser_actuator = 1
    joints = {j.name: j for j in spec.joints}
    for canon, mj, p, d, e, r in zip(canon_names, act_joints, kp, kd, effort, rated):
        spec.add_actuator(name=canon, target=mj, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                          gaintype=mujoco.mjtGain.mjGAIN_FIXED, gainprm=[p] + [0] * 9,
                          biastype=mujoco.mjtBias.mjBIAS_AFFINE, biasprm=[0, -p, -d] + [0] * 7,
                          forcelimited=True, forcerange=[-e, e], ctrllimited=False, userdata=[r])
        if e != r and upstream.jnt_actfrclimited[upstream.joint(mj).id]:
            joints[mj].actfrcrange = [-e, e]
    cfg = dict(cfg, _canon=canon_names, _mjcf=act_joints, _kp=kp, _kd=kd, _effort=effort, _rated_effort=rated,
               _source=src)
    return spec, cfg


def _hip_axes(model, cfg, qpos):
    """The hip-pitch axes in the pelvis frame at the standing pose ``qpos``, and their inclination.

    ``jnt_axis`` is in the joint's own body frame, which may itself be rotated (a hip-pitch
    body turned about x with its joint along the body's y is inclined in the pelvis frame);
    so the axis is taken in the world after forward kinematics (``xaxis``) and expressed in
    the frame of the root body, the one that carries the free joint. Joints above the hip
    pitch in the chain (e.g. H1's hip yaw and roll) enter at their standing angles.
    """
    f = cfg["__file__"]
    names_ = cfg.get("hip_pitch_joints")
    if names_ is None:
        mj = {c: s[0] for c, s in cfg["joints"].items()}
        names_ = [mj.get("left_hip_pitch"), mj.get("right_hip_pitch")]
    if not (isinstance(names_, list) and len(names_) == 2):
        raise ConfigError(f"{f}: hip_pitch_joints: {names_!r}; valid: [left MJCF joint, right MJCF joint]")
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(model, d)
    root = int(model.jnt_bodyid[0])
    r_root = d.xmat[root].reshape(3, 3)
    all_joints = {model.joint(j).name for j in range(model.njnt)}
    axes = {}
    for side, j in zip(("left", "right"), names_):
        if j is None:
            raise ConfigError(f"{f}: joints: no {side}_hip_pitch joint; valid: map {side}_hip_pitch in [joints], "
                              f"or name both MJCF joints in hip_pitch_joints")
        if j not in all_joints:
            raise ConfigError(f"{f}: hip_pitch_joints: {j!r} is not an MJCF joint")
        a = r_root.T @ np.asarray(d.xaxis[model.joint(j).id], float)
        a = a / np.linalg.norm(a)
        a[np.abs(a) < 1e-12] = 0.0  # rounding of the frame products; keeps orthogonal hips exactly orthogonal
        if a[1] <= 0:  # align.signed_inclination reads (0, cos a, -/+ sin a): y must point left
            field_ = "hip_pitch_joints" if cfg.get("hip_pitch_joints") else f"joints.{side}_hip_pitch"
            raise ConfigError(f"{f}: {field_}: MJCF joint {j!r} turns about {np.round(a, 3).tolist()} in the pelvis "
                              f"frame at the standing pose, so positive hip pitch turns the other way than on every "
                              f"other robot; valid: an axis with +y (flip the joint's axis and range in the MJCF)")
        axes[side] = a
    # Inclination: angle between the axis and the pelvis y axis.
    incl = [math.degrees(math.acos(min(1.0, abs(a[1])))) for a in axes.values()]
    return axes, float(np.mean(incl))


def _equality_residual(model, d):
    """Residual and dense Jacobian (rows x nv) of the equality constraints at d.qpos."""
    mujoco.mj_fwdPosition(model, d)
    rows = np.flatnonzero(d.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY)
    if mujoco.mj_isSparse(model):
        jac = np.zeros((d.nefc, model.nv))
        mujoco.mju_sparse2dense(jac, d.efc_J, d.efc_J_rownnz, d.efc_J_rowadr, d.efc_J_colind)
    else:
        jac = np.asarray(d.efc_J).reshape(d.nefc, model.nv)
    return np.array(d.efc_pos[rows]), jac[rows]


def _close_chains(model, q, fixed_jids, tol=1e-9, iters=100):
    """Make ``q`` satisfy the model's equality constraints by moving only the non-fixed joints.

    Gauss-Newton on the equality residuals over the dofs of joints not in ``fixed_jids``
    (the free base is always fixed). Used for closed-chain robots: the serial joints and
    the joints outside any chain are fixed at the default pose, the chain motors and the
    passive linkage joints (rods, ball joints) are solved for. Returns (q, max residual).
    """
    fixed = set(fixed_jids) | {j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE}
    free_dofs = np.array([dof for j in range(model.njnt) if j not in fixed
                          for dof in range(model.jnt_dofadr[j], model.jnt_dofadr[j] + _JNT_NDOF[int(model.jnt_type[j])])],
                         int)
    d = mujoco.MjData(model)
    d.qpos[:] = q
    r, jac = _equality_residual(model, d)
    for _ in range(iters):
        if r.size == 0 or np.abs(r).max() < tol or free_dofs.size == 0:
            break
        dq = np.zeros(model.nv)
        dq[free_dofs] = -np.linalg.lstsq(jac[:, free_dofs], r, rcond=None)[0]
        mujoco.mj_integratePos(model, d.qpos, dq, 1.0)
        r, jac = _equality_residual(model, d)
    return np.array(d.qpos), float(np.abs(r).max()) if r.size else 0.0


_JNT_NDOF = {int(mujoco.mjtJoint.mjJNT_FREE): 6, int(mujoco.mjtJoint.mjJNT_BALL): 3,
             int(mujoco.mjtJoint.mjJNT_SLIDE): 1, int(mujoco.mjtJoint.mjJNT_HINGE): 1}


def _standing(model, cfg, canon_names, qpos_adr, sole_geoms, foot_z_offset):
    f = cfg["__file__"]
    q = np.array(model.qpos0, float)
    pose = np.zeros(len(canon_names))
    for i, c in enumerate(canon_names):
        pose[i] = float(_by_pattern(cfg.get("default_pose", {}), c, 0.0))
    q[qpos_adr] = pose
    if model.jnt_type[0] != mujoco.mjtJoint.mjJNT_FREE:
        raise ConfigError(f"{f}: the first joint must be the floating base (free joint)")
    if model.neq:
        # Closed chains: default_pose names the serial joints (canonical names, e.g.
        # left_ankle_pitch); the chain motors and the passive linkage joints are solved so
        # that the equality constraints hold, so the standing pose is a consistent state.
        chain_motors, serial = set(), {}
        for ch in cfg.get("closed_chain", []):
            chain_motors |= {model.joint(m).id for m in ch["motors"]}
            names_ = ch.get("serial_names", [s.removesuffix("_joint") for s in ch["serial"]])
            for s, c in zip(ch["serial"], names_):
                serial[model.joint(s).id] = float(_by_pattern(cfg.get("default_pose", {}), c, 0.0))
        for j, v in serial.items():
            lo, hi = model.jnt_range[j]
            if model.jnt_limited[j] and not lo <= v <= hi:
                raise ConfigError(f"{f}: default_pose outside joint limits for serial joint {model.joint(j).name!r}")
            q[model.jnt_qposadr[j]] = v
        actuated = {int(model.actuator_trnid[i, 0]) for i in range(model.nu)}
        q, res = _close_chains(model, q, (actuated - chain_motors) | set(serial))
        if res > 1e-6:
            raise ConfigError(f"{f}: default_pose: the closed chains cannot be closed at this pose "
                              f"(equality residual {res:.2e} m); check default_pose and [[closed_chain]]")
        pose = q[qpos_adr].copy()
    q[3:7] = [1, 0, 0, 0]
    d = mujoco.MjData(model)
    d.qpos[:] = q
    mujoco.mj_kinematics(model, d)
    zmin = min(d.geom_xpos[g, 2] for g in sole_geoms) - foot_z_offset
    q[2] = q[2] - zmin
    return pose, q


def _finish(model: mujoco.MjModel, cfg: dict, physics: Physics) -> Robot:
    f = cfg["__file__"]
    canon_names = [model.actuator(i).name for i in range(model.nu)]
    jids = [int(model.actuator_trnid[i, 0]) for i in range(model.nu)]
    mjcf_names = [model.joint(j).name for j in jids]
    cfg_canon = {c: s for c, s in cfg["joints"].items()}
    groups = tuple(cfg_canon[c][1] for c in canon_names)
    qpos_adr = np.array([model.jnt_qposadr[j] for j in jids])
    qvel_adr = np.array([model.jnt_dofadr[j] for j in jids])
    limits = np.array([model.jnt_range[j] if model.jnt_limited[j] else [-math.pi, math.pi] for j in jids], float)
    kp = model.actuator_gainprm[:, 0].copy()
    kd = -model.actuator_biasprm[:, 2].copy()
    effort = model.actuator_forcerange[:, 1].copy()
    # the rated effort (the MJCF's) in user[0]; a model exported before it was kept there has none
    rated = model.actuator_user[:, 0].copy() if model.nuser_actuator >= 1 else effort
    action_scale = cfg.get("action_scale_factor", 0.25) * rated / kp
    canon_of = dict(zip(mjcf_names, canon_names))
    chains = []
    for ch in cfg.get("closed_chain", []):
        for key in ("name", "motors", "serial"):
            if key not in ch:
                raise ConfigError(f"{f}: closed_chain entry missing field {key!r}")
        for m in ch["motors"]:
            if m not in canon_of:
                raise ConfigError(f"{f}: closed_chain {ch['name']}: motor {m!r} is not an actuated MJCF joint")
        all_joints = {model.joint(j).name for j in range(model.njnt)}
        for s in ch["serial"]:
            if s not in all_joints:
                raise ConfigError(f"{f}: closed_chain {ch['name']}: serial joint {s!r} not in the MJCF")
        serial_canon = tuple(ch.get("serial_names", [s.removesuffix("_joint") for s in ch["serial"]]))
        chains.append(ClosedChain(ch["name"], tuple(canon_of[m] for m in ch["motors"]), serial_canon,
                                  tuple(ch["motors"]), tuple(ch["serial"])))
    if cfg["model"] == "closed_chain" and not chains:
        raise ConfigError(f"{f}: model = 'closed_chain' needs at least one [[closed_chain]] entry")
    if cfg["model"] == "serial" and (chains or model.neq):
        raise ConfigError(f"{f}: model = 'serial' but the MJCF has {model.neq} equality constraint(s) and the "
                          f"config {len(chains)} [[closed_chain]] entr(y/ies); use model = 'closed_chain'")
    sole_geoms = [g for g in range(model.ngeom) if model.geom(g).name.endswith(tuple(f"contact{i}" for i in range(4)))]
    r = physics.sphere_radius
    pose, qpos = _standing(model, cfg, canon_names, qpos_adr, sole_geoms, r)
    out_of_range = [c for c, p, (lo, hi) in zip(canon_names, pose, limits) if not lo <= p <= hi]
    if out_of_range:
        raise ConfigError(f"{f}: default_pose outside joint limits for {out_of_range}")
    body_keys = tuple(BODY_KEYS)
    tracked = tuple(cfg["bodies"][k] for k in body_keys)
    tracked_ids = np.array([model.body(b).id for b in tracked])
    anchor = cfg["bodies"][cfg["anchor"]]
    axes, incl = _hip_axes(model, cfg, qpos)
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(model, d)
    # Meshes are gone, so height is the highest body origin plus the config's head_top (m).
    height = float(d.xpos[1:, 2].max() + cfg.get("head_top", 0.1))
    return Robot(
        name=cfg["name"], display=cfg["display"], family=cfg["family"], model_kind=cfg["model"],
        model_note=cfg.get("model_note", ""), source_file=cfg.get("_source", cfg["mjcf"]), config_file=f,
        mj_model=model, physics=physics, joint_names=tuple(canon_names), mjcf_joint_names=tuple(mjcf_names),
        groups=groups, qpos_adr=qpos_adr, qvel_adr=qvel_adr, joint_limits=limits, default_joint_pos=pose,
        default_qpos=qpos, kp=kp, kd=kd, effort_limit=effort, action_scale=action_scale, body_keys=body_keys,
        tracked_bodies=tracked, tracked_body_ids=tracked_ids, anchor_body=anchor,
        anchor_index=tracked.index(anchor), feet=tuple(cfg["feet"]),
        foot_body_ids=np.array([model.body(b).id for b in cfg["feet"]]), hip_pitch_axis=axes,
        hip_inclination_deg=incl, closed_chains=tuple(chains), root_height=float(qpos[2]), height=height,
        mass=float(model.body_mass.sum()), paper=dict(cfg.get("paper", {})),
    )


_CACHE: dict = {}


def load(name: str, assets=None, physics: Physics | None = None) -> Robot:
    """Build (or fetch from cache) the named robot.

    With ``ANY2ANY_BUILT=DIR`` set and ``DIR/<name>.xml`` present (written by
    ``study robots export``), the built model is loaded directly: no upstream files needed.
    """
    physics = physics or Physics()
    key = (name, str(config_path(name)), str(assets), physics)
    if key in _CACHE:
        return _CACHE[key]
    built = os.environ.get("ANY2ANY_BUILT")
    if built and (Path(built) / f"{name}.xml").is_file() and physics == Physics():
        cfg = read_config(name)
        validate(cfg)
        model = mujoco.MjModel.from_xml_path(str(Path(built) / f"{name}.xml"))
        cfg["_source"] = str(Path(built) / f"{name}.xml")
        robot = _finish(model, cfg, physics)
    else:
        spec, cfg = build_spec(name, assets, physics)
        try:
            model = spec.compile()
        except Exception as e:
            raise ConfigError(f"{cfg['__file__']}: the built model does not compile: {one_line(e)}") from None
        robot = _finish(model, cfg, physics)
        _BUILT_XML[name] = spec
    _CACHE[key] = robot
    return robot


_BUILT_XML: dict = {}


def export(name: str, folder: str | os.PathLike, assets=None) -> Path:
    """Write the mesh-free built model as a standalone XML (it travels without ../shared)."""
    load(name, assets)
    spec = _BUILT_XML.get(name) or build_spec(name, assets)[0]
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    p = out / f"{name}.xml"
    p.write_text(spec.to_xml())
    return p


def upstream_model(name: str, assets=None) -> mujoco.MjModel:
    """The upstream MJCF compiled with meshes removed (for comparisons in tests)."""
    cfg = read_config(name)
    spec, _ = _source_spec(cfg, assets)
    for g in list(spec.geoms):
        if g.type == mujoco.mjtGeom.mjGEOM_MESH:
            spec.delete(g)
    for m in list(spec.meshes):
        spec.delete(m)
    return spec.compile()


def sole_from_mjcf(name: str, assets=None) -> list[dict]:
    """Measure each foot's sole from the upstream MJCF (meshes included), as a starting ``sole``.

    Needs only the config's ``mjcf`` and ``feet``. The collision geoms of each foot body and
    its subtree (``contype``/``conaffinity`` set, or named in a ``<pair>``; every geom if there
    is none) are bounded in the foot's body frame at qpos0: mesh vertices, or the corners of
    a primitive's bounding box. Where the meshes do not load, the primitives alone are
    measured and ``no_mesh`` says why. Returns per foot: body, geoms, lo, hi (3,), no_mesh
    and the sole (``center`` = [x, y of the box centre, lowest z], ``half`` = [x, y half extents]).
    """
    cfg = read_config(name)
    f = cfg["__file__"]
    feet = cfg.get("feet")
    if not (isinstance(feet, list) and len(feet) == 2):
        raise ConfigError(f"{f}: feet: {feet!r}; valid: [left foot body, right foot body]")
    spec, src = _source_spec(cfg, assets)
    no_mesh = ""
    try:
        model = spec.compile()
    except Exception as e:  # meshes missing: measure the primitive geoms, and say so
        no_mesh = one_line(e)
        _strip_meshes(spec)
        try:
            model = spec.compile()
        except Exception as e2:
            raise ConfigError(f"{src}: does not compile, with or without meshes: {one_line(e2)}") from None
    d = mujoco.MjData(model)
    mujoco.mj_kinematics(model, d)
    paired = {model.pair_geom1[i] for i in range(model.npair)} | {model.pair_geom2[i] for i in range(model.npair)}
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    out = []
    for fb in feet:
        if not any(model.body(b).name == fb for b in range(model.nbody)):
            raise ConfigError(f"{f}: feet names body {fb!r}, which is not in the MJCF")
        root = model.body(fb).id
        sub = [b for b in range(model.nbody) if b == root or _is_below(model, b, root)]
        geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] in sub]
        coll = [g for g in geoms if model.geom_contype[g] or model.geom_conaffinity[g] or g in paired] or geoms
        if not coll:
            raise ConfigError(f"{src}: foot body {fb!r} has no geoms to measure; give sole by hand")
        rb, pb = d.xmat[root].reshape(3, 3), d.xpos[root]
        pts = []
        for g in coll:
            if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
                i = int(model.geom_dataid[g])
                v = model.mesh_vert[model.mesh_vertadr[i]:model.mesh_vertadr[i] + model.mesh_vertnum[i]]
            else:
                v = model.geom_aabb[g, :3] + corners * model.geom_aabb[g, 3:]
            world = v @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
            pts.append((world - pb) @ rb)
        p = np.concatenate(pts)
        lo, hi = p.min(0), p.max(0)
        out.append(dict(body=fb, geoms=tuple(model.geom(g).name or f"#{g}" for g in coll), lo=lo, hi=hi,
                        no_mesh=no_mesh,
                        sole=dict(center=[float((lo[0] + hi[0]) / 2), float((lo[1] + hi[1]) / 2), float(lo[2])],
                                  half=[float((hi[0] - lo[0]) / 2), float((hi[1] - lo[1]) / 2)])))
    return out


def _is_below(model, b: int, root: int) -> bool:
    while b > 0:
        b = int(model.body_parentid[b])
        if b == root:
            return True
    return False


# ----------------------------------------------------------------------------- CLI


