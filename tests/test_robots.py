"""Robots: the built models against their upstream MJCFs, standing, closed chains, bad input, CLI, export.

The real robots (g1, h1, oli, luna, t1) need the upstream files and are marked ``shared``;
the built-in toy robots always run.
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from pathlib import Path

import mujoco
import numpy as np
import pytest

from study import align, paths
from study.robots import model as robots, toy as toy_robots
from study.robots import config as robot_config
from study.rl.cell import NetConfig

REAL = ("g1", "h1", "oli", "luna", "t1")
TOYS = ("toy_a", "toy_b")


def _real(name):
    return pytest.param(name, marks=pytest.mark.shared, id=name)


ALL = [_real(n) for n in REAL] + [pytest.param(n, id=n) for n in TOYS]
REAL_ONLY = [_real(n) for n in REAL]
# MJX on the CPU compiles for 20-60 s per robot, so the jitted hold runs on Luna (closed chains,
# ball joints, equalities: what MJX most likely gets wrong); every robot holds in MuJoCo, every
# robot's MJX environment steps finite (test_train.test_env_every_robot_random_actions), and the
# toys' MJX rollouts match MuJoCo's (test_evaluate.test_mjx_and_mujoco_agree).
MJX_HOLD = [_real("luna")]

N_CONTROL = 100  # 2 s at 50 Hz
# The deployment gains are compliant (10 Hz natural frequency on the armature, as
# mjlab/BeyondMimic; Oli 5 Hz as in its release): the ankles alone are weaker than m g h, so
# a robot that only holds its pose folds and falls within ~1.5 s, as on the real hardware
# without a policy. This is a model sanity test (masses, feet, pose, chains), so stiffen kp
# x10. kd stays as deployed: x10 (or x sqrt 10) on the light feet and forearms exceeds what
# explicit Euler at 5 ms can damp stably (kd h / I > 2), and the damping ratio stays 0.6..0.7.
KP_SCALE = 10.0
HOLD_HEIGHT_TOL = 0.03  # m, anchor height change over 2 s
HOLD_TILT_TOL = 10.0  # deg, anchor tilt from vertical


@pytest.fixture(autouse=True)
def _clear_cache():
    robots._CACHE.clear()
    robots._BUILT_XML.clear()
    yield
    robots._CACHE.clear()
    robots._BUILT_XML.clear()


def _stiff(model: mujoco.MjModel) -> mujoco.MjModel:
    m = copy.deepcopy(model)
    m.actuator_gainprm[:, 0] *= KP_SCALE
    m.actuator_biasprm[:, 1] *= KP_SCALE
    return m


def _tilt_deg(zz) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.asarray(zz), -1.0, 1.0)))


def _eq_residual(model, data) -> float:
    rows = data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY
    return float(np.abs(data.efc_pos[rows]).max()) if rows.any() else 0.0


# ----------------------------------------------------------------------------- build


@pytest.mark.parametrize("name", ALL)
def test_builds_in_mujoco_and_mjx(name):
    from mujoco import mjx

    r = robots.load(name)
    m = r.mj_model
    assert m.nu == r.num_joints == len(r.mjcf_joint_names) == len(r.groups)
    assert not any(m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH for g in range(m.ngeom))
    # four sole spheres per foot, and one sphere each on the pelvis, knees, elbows and hands, against the floor
    assert m.nmesh == 0 and m.npair == 8 + len(robot_config.Physics().body_contacts)
    assert m.opt.timestep * r.physics.substeps == pytest.approx(robot_config.DT_CONTROL)
    assert set(r.groups) <= set(robot_config.GROUPS)
    lo, hi = r.joint_limits.T
    assert np.all((lo <= r.default_joint_pos) & (r.default_joint_pos <= hi))
    assert np.all(r.kp > 0) and np.all(r.kd > 0) and np.all(r.action_scale > 0)
    assert r.tracked_bodies[r.anchor_index] == r.anchor_body
    mjx.put_model(m)  # every robot's model is accepted by MJX


@pytest.mark.parametrize("name", ALL)
def test_pd_hold_stands_in_mujoco(name):
    r = robots.load(name)
    m = _stiff(r.mj_model)
    d = mujoco.MjData(m)
    d.qpos[:] = r.default_qpos
    d.ctrl[:] = r.default_joint_pos
    mujoco.mj_forward(m, d)
    assert _eq_residual(m, d) < 1e-6  # the standing pose closes every chain
    a = m.body(r.anchor_body).id
    h0 = d.xpos[a, 2]
    heights, ups, eq = [], [], []
    for _ in range(N_CONTROL):
        for _ in range(r.physics.substeps):
            mujoco.mj_step(m, d)
        heights.append(d.xpos[a, 2])
        ups.append(d.xmat[a, 8])
        eq.append(_eq_residual(m, d))
    assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
    assert np.abs(np.array(heights) - h0).max() < HOLD_HEIGHT_TOL, f"{name}: anchor height moved"
    assert _tilt_deg(ups).max() < HOLD_TILT_TOL, f"{name}: tilted {_tilt_deg(ups).max():.1f} deg"
    assert np.abs(d.qpos[r.qpos_adr] - r.default_joint_pos).max() < 0.1
    assert max(eq) < 1e-3, f"{name}: closed chains open by {max(eq) * 1e3:.2f} mm"  # m


@pytest.mark.slow
@pytest.mark.parametrize("name", MJX_HOLD)
def test_pd_hold_stands_in_mjx(name):
    """A jitted, vmapped PD hold (2 envs, lax.scan over 100 control steps x 4 substeps)."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    r = robots.load(name)
    mx = mjx.put_model(_stiff(r.mj_model))
    a = r.mj_model.body(r.anchor_body).id
    target = jnp.asarray(r.default_joint_pos, jnp.float32)

    def rollout(qpos):
        d = mjx.make_data(mx).replace(qpos=qpos, ctrl=target)

        def control_step(d, _):
            d = jax.lax.fori_loop(0, r.physics.substeps, lambda _, d: mjx.step(mx, d), d)
            return d, (d.xpos[a, 2], d.xmat[a, 2, 2])

        d, (h, zz) = jax.lax.scan(control_step, d, None, length=N_CONTROL)
        return h, zz, d.qpos, d.qvel

    q0 = np.tile(r.default_qpos, (2, 1))
    q0[1, r.qpos_adr] += 0.02  # the second env starts slightly off the pose
    h, zz, q, v = jax.jit(jax.vmap(rollout))(jnp.asarray(q0, jnp.float32))
    h, zz, q, v = map(np.asarray, (h, zz, q, v))
    assert np.isfinite(q).all() and np.isfinite(v).all()
    assert np.abs(h - h[:, :1]).max() < HOLD_HEIGHT_TOL
    assert _tilt_deg(zz).max() < HOLD_TILT_TOL
    assert np.abs(q[:, r.qpos_adr] - r.default_joint_pos).max() < 0.1


# ----------------------------------------------------------------------------- upstream match


@pytest.mark.parametrize("name", REAL_ONLY)
def test_matches_upstream_mjcf(name):
    r = robots.load(name)
    up = robots.upstream_model(name)
    m = r.mj_model
    names_up = [up.joint(j).name for j in range(up.njnt)]
    names_built = [m.joint(j).name for j in range(m.njnt)]
    assert names_built == names_up  # same joints, same order
    for j, jn in enumerate(names_up):
        k = j  # same order, so the same index (the free joint has no name)
        assert m.jnt_type[k] == up.jnt_type[j]
        np.testing.assert_allclose(m.jnt_axis[k], up.jnt_axis[j], atol=1e-9, err_msg=jn)
        assert m.jnt_limited[k] == up.jnt_limited[j], jn
        np.testing.assert_allclose(m.jnt_range[k], up.jnt_range[j], atol=1e-9, err_msg=jn)
    # policy order = the upstream actuator order
    act_up = [up.joint(int(up.actuator_trnid[i, 0])).name for i in range(up.nu)]
    assert list(r.mjcf_joint_names) == act_up
    assert r.mass == pytest.approx(float(up.body_mass.sum()), rel=0.01)
    np.testing.assert_allclose(sorted(m.body_mass[m.body_mass > 0]), sorted(up.body_mass[up.body_mass > 0]))
    # and the paper's DoF split (l/a/w/h), where the paper lists the robot
    s = r.dof_split()
    if "dof" in r.paper:
        assert r.paper["dof"] == f"{r.num_joints} ({s['leg']}/{s['arm']}/{s['waist']}/{s['head']})"


@pytest.mark.parametrize("name", REAL_ONLY)
def test_size_is_plausible_against_the_paper(name):
    """Height and mass of the built model against the nominal values of the paper's Table 1."""
    r = robots.load(name)
    assert 0.55 < r.root_height < 1.1
    if "height" in r.paper:
        assert abs(r.height - r.paper["height"]) < 0.1, f"{name}: height {r.height:.2f} m"
        assert abs(r.mass - r.paper["mass"]) / r.paper["mass"] < 0.15, f"{name}: mass {r.mass:.1f} kg"
    # the sole touches the floor at the standing pose, no sphere below it
    d = mujoco.MjData(r.mj_model)
    d.qpos[:] = r.default_qpos
    mujoco.mj_kinematics(r.mj_model, d)
    z = [d.geom_xpos[g, 2] for g in range(r.mj_model.ngeom) if "_foot_contact" in r.mj_model.geom(g).name]
    assert len(z) == 8 and min(z) == pytest.approx(r.physics.sphere_radius, abs=2e-3)


@pytest.mark.parametrize("name, expected", [
    pytest.param(n, x, marks=pytest.mark.shared, id=n) for n, x in (("g1", 0.0), ("h1", 0.0), ("t1", 0.0),
                                                                    ("oli", 25.0), ("luna", 30.0))
] + [pytest.param("toy_a", 0.0, id="toy_a"), pytest.param("toy_b", 20.0, id="toy_b")])
def test_hip_inclination(name, expected):
    r = robots.load(name)
    assert r.hip_inclination_deg == pytest.approx(expected, abs=0.1)
    for side in ("left", "right"):
        a = r.hip_pitch_axis[side]
        assert abs(a[0]) < 1e-6 and a[1] > 0  # in the y-z plane, pointing left


# Hip inclination in the pelvis frame. toy_b writes its 20 deg into the hip-pitch joint axis; the
# same robot can be written with the hip-pitch *body* turned about x and the joint along the
# body's y (the child body turned back, so everything below is unchanged). jnt_axis then reads
# (0, 1, 0), but the axis in the pelvis frame, the inclination and D_r must be those of toy_b.


def _rot_x(angle: float) -> np.ndarray:
    return np.array([math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0])


def _quat_mat(q) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, float))
    return m.reshape(3, 3)


def _toy_b_with_rotated_hip_bodies(body_deg: float, axis_deg: float) -> str:
    """toy_b's MJCF with each hip-pitch body turned about x by body_deg and its joint axis at axis_deg in it.

    Left turns by -body_deg, right by +body_deg (mirrored), as the axes of toy_robots do; the
    joint axis is (0, cos b, -/+ sin b) with b = axis_deg in the turned body, so the pelvis-frame
    inclination is body_deg + axis_deg. Inertia and child frames are turned back.
    """
    spec = mujoco.MjSpec.from_string(toy_robots.xml("toy_b"))
    for side, s in (("left", 1), ("right", -1)):
        q = _rot_x(-s * math.radians(body_deg))
        r = _quat_mat(q)
        body = spec.body(f"{side}_hip_pitch_link")
        body.quat = q
        body.ipos = r.T @ np.asarray(body.ipos, float)
        b = math.radians(axis_deg)
        spec.joint(f"{side}_hip_pitch_joint").axis = [0.0, math.cos(b), -s * math.sin(b)]
        child = spec.body(f"{side}_hip_roll_link")
        child.quat = _rot_x(s * math.radians(body_deg))
        child.pos = r.T @ np.asarray(child.pos, float)
    return spec.to_xml()


def _robot_dir(tmp_path, monkeypatch, name: str, src: str = "toy_b", mjcf_xml: str | None = None) -> str:
    """A robot config folder outside the repo, on ANY2ANY_ROBOTS: robots/<src>.toml renamed, MJCF beside it."""
    folder = tmp_path / "my_robots"
    folder.mkdir(exist_ok=True)
    text = (paths.PROJECT_ROOT / "robots" / f"{src}.toml").read_text()
    text = text.replace(f'name = "{src}"', f'name = "{name}"', 1)
    if mjcf_xml is not None:
        (folder / f"{name}.xml").write_text(mjcf_xml)
        text = text.replace(f'mjcf = "builtin:{src}"', f'mjcf = "{name}.xml"', 1)  # found beside the config
    (folder / f"{name}.toml").write_text(text)
    monkeypatch.setenv("ANY2ANY_ROBOTS", str(folder))
    return str(folder / f"{name}.toml")


def test_hip_inclination_from_a_rotated_body(tmp_path, monkeypatch):
    _robot_dir(tmp_path, monkeypatch, "tilted_body", mjcf_xml=_toy_b_with_rotated_hip_bodies(20.0, 0.0))
    tilted, toy_b, toy_a = robots.load("tilted_body"), robots.load("toy_b"), robots.load("toy_a")
    m = tilted.mj_model
    mj = dict(zip(tilted.joint_names, tilted.mjcf_joint_names))
    np.testing.assert_allclose(m.jnt_axis[m.joint(mj["left_hip_pitch"]).id], [0, 1, 0], atol=1e-6)  # in its body
    assert tilted.hip_inclination_deg == pytest.approx(toy_b.hip_inclination_deg, abs=1e-3)
    assert tilted.hip_inclination_deg == pytest.approx(20.0, abs=1e-3)
    for side in ("left", "right"):
        np.testing.assert_allclose(tilted.hip_pitch_axis[side], toy_b.hip_pitch_axis[side], atol=1e-5)
        assert align.signed_inclination(tilted.hip_pitch_axis[side], side) == pytest.approx(math.radians(20), abs=1e-5)
    # the same robot: same standing pose and body positions
    np.testing.assert_allclose(tilted.default_qpos, toy_b.default_qpos, atol=1e-5)
    d1, d2 = mujoco.MjData(m), mujoco.MjData(toy_b.mj_model)
    d1.qpos[:], d2.qpos[:] = tilted.default_qpos, toy_b.default_qpos
    mujoco.mj_kinematics(m, d1), mujoco.mj_kinematics(toy_b.mj_model, d2)
    np.testing.assert_allclose(d1.xpos[tilted.tracked_body_ids], d2.xpos[toy_b.tracked_body_ids], atol=1e-5)
    # and the same alignment, the tilted robot as target and as source
    pairs = ((align.make(toy_a, tilted), align.make(toy_a, toy_b)), (align.make(tilted, toy_a), align.make(toy_b, toy_a)))
    for a, b in pairs:
        assert [blk[:2] for blk in a.hip_blocks] == [blk[:2] for blk in b.hip_blocks] and len(a.hip_blocks) == 2
        np.testing.assert_allclose(a.D, b.D, atol=1e-5)
        np.testing.assert_allclose(a.Phi, b.Phi, atol=1e-5)
        assert not np.allclose(a.D, np.eye(a.T))


def test_hip_inclination_rotated_body_and_axis_cancel(tmp_path, monkeypatch):
    """A body turned +20 deg with its joint axis turned back 20 deg in it is an orthogonal hip."""
    _robot_dir(tmp_path, monkeypatch, "tilted_back", mjcf_xml=_toy_b_with_rotated_hip_bodies(20.0, -20.0))
    r = robots.load("tilted_back")
    assert r.hip_inclination_deg == pytest.approx(0.0, abs=1e-3)
    al = align.make("toy_a", r)
    np.testing.assert_allclose(al.D, np.eye(al.T), atol=1e-5)


# Semantic check of the canonical names: at the standing pose each joint turns about the world
# axis its name says (inclined hips within 31 deg of y), shoulder yaw about the upper arm and
# the elbow across it.
_AXIS_OF = {"hip_pitch": 1, "hip_roll": 0, "hip_yaw": 2, "knee": 1, "ankle_pitch": 1, "ankle_roll": 0,
            "waist_yaw": 2, "waist_roll": 0, "waist_pitch": 1, "head_yaw": 2, "head_pitch": 1,
            "shoulder_pitch": 1, "shoulder_roll": 0}


@pytest.mark.parametrize("name", ALL)
def test_canonical_names_match_the_joint_axes(name):
    r = robots.load(name)
    m = r.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = r.default_qpos
    mujoco.mj_kinematics(m, d)
    mjcf_of = dict(zip(r.joint_names, r.mjcf_joint_names))
    for ch in r.closed_chains:
        mjcf_of.update(zip(ch.serial, ch.serial_mjcf))
    checked = 0
    for canon, mj in mjcf_of.items():
        key = re.sub(r"^(left|right)_", "", canon)
        if key in _AXIS_OF:
            axis = d.xaxis[m.joint(mj).id]
            assert abs(axis[_AXIS_OF[key]]) > math.cos(math.radians(31)), f"{name}: {canon} ({mj}) turns about {axis}"
            checked += 1
    assert checked >= 8
    for side in ("left", "right"):
        if f"{side}_shoulder_yaw" not in mjcf_of:
            continue
        yaw, elbow = m.joint(mjcf_of[f"{side}_shoulder_yaw"]).id, m.joint(mjcf_of[f"{side}_elbow"]).id
        arm = d.xanchor[elbow] - d.xanchor[yaw]
        arm /= np.linalg.norm(arm)
        assert abs(d.xaxis[yaw] @ arm) > 0.9, f"{name}: {side}_shoulder_yaw is not along the upper arm"
        assert abs(d.xaxis[elbow] @ arm) < 0.3, f"{name}: {side}_elbow is not across the upper arm"


# ----------------------------------------------------------------------------- closed chains


@pytest.mark.shared
def test_luna_closed_chains():
    r = robots.load("luna")
    m = r.mj_model
    assert r.model_kind == "closed_chain" and m.neq == 6
    chains = {c.name: c for c in r.closed_chains}
    assert chains["left_ankle"].motors == ("left_ankle_motor_a", "left_ankle_motor_b")
    assert chains["left_ankle"].serial == ("left_ankle_pitch", "left_ankle_roll")
    assert chains["right_ankle"].serial == ("right_ankle_pitch", "right_ankle_roll")
    assert chains["waist"].motors == ("waist_motor_a", "waist_motor_b")
    assert chains["waist"].serial == ("waist_roll", "waist_pitch")
    # the serial joints are passive: the policy acts on the motors only
    for c in r.closed_chains:
        assert not set(c.serial_mjcf) & set(r.mjcf_joint_names)
        assert set(c.motor_mjcf) <= set(r.mjcf_joint_names)
    # the standing pose is consistent: chains closed, serial ankle pitch as configured
    d = mujoco.MjData(m)
    d.qpos[:] = r.default_qpos
    mujoco.mj_forward(m, d)
    assert _eq_residual(m, d) < 1e-6
    qadr = lambda j: m.jnt_qposadr[m.joint(j).id]  # noqa: E731
    cfg = robot_config.read_config("luna")
    assert d.qpos[qadr("left_ankle_pitch_joint")] == pytest.approx(cfg["default_pose"]["ankle_pitch"])
    # which serial joint each motor pair moves: close the loops with the motors fixed
    motors = {m.joint(j).id for c in r.closed_chains for j in c.motor_mjcf}
    actuated = {int(m.actuator_trnid[i, 0]) for i in range(m.nu)}
    serial = {c.name: [m.joint(j).id for j in c.serial_mjcf] for c in r.closed_chains}

    def serial_after(chain, da, db):
        q = r.default_qpos.copy()
        a, b = chains[chain].motor_mjcf
        q[qadr(a)] += da
        q[qadr(b)] += db
        q, res = robots._close_chains(m, q, actuated)  # all motors fixed, serial + rods free
        assert res < 1e-8 and motors <= actuated
        return np.array([q[m.jnt_qposadr[j]] - r.default_qpos[m.jnt_qposadr[j]] for j in serial[chain]])

    pitch, roll = serial_after("left_ankle", 0.05, 0.05)  # A and B together: ankle pitch
    assert abs(pitch) > 0.04 and abs(roll) < 0.01
    pitch, roll = serial_after("left_ankle", 0.05, -0.05)  # A against B: ankle roll
    assert abs(roll) > 0.05 and abs(pitch) < 0.01
    w_roll, w_pitch = serial_after("waist", 0.05, 0.05)
    assert abs(w_pitch) > 0.04 and abs(w_roll) < 0.01
    w_roll, w_pitch = serial_after("waist", 0.05, -0.05)
    assert abs(w_roll) > 0.04 and abs(w_pitch) < 0.01


@pytest.mark.shared
def test_oli_runs_its_serial_model():
    r = robots.load("oli")
    assert r.model_kind == "serial" and r.mj_model.neq == 0 and r.closed_chains == ()
    assert r.source_file.endswith("HU_D04_01_serial.xml")
    assert "J_r is not exercised" in r.model_note
    assert r.dof_split() == {"leg": 12, "arm": 14, "waist": 3, "head": 2}


# The torque Oli's simulation clamps at, per actuator group of the released Isaac Lab config
# (Ming827/any2any_sonic2Oli, envs/manager_env/robots/oli.py: effort_limit_sim), the MJCF's
# ctrlrange that rates the motors, and the action scales the release hard-codes.
OLI_GROUPS = {  # group: (canonical-name regex, release clamp N m, MJCF ctrlrange N m, action scale rad)
    "legs": (r"hip|knee", 139.0, 140.0, 0.2511),
    "feet": (r"ankle", 93.0, 42.0, 0.1121),
    "waist": (r"waist", 93.0, 42.0, 0.1121),
    "arms": (r"shoulder|elbow", 87.0, 42.0, 0.1200),
    "head_wrist": (r"head|wrist", 15.0, 19.0, 0.3141),
}


@pytest.mark.shared
def test_oli_clamps_torque_at_the_release_limits_with_its_action_scales():
    r = robots.load("oli")
    m = r.mj_model
    up = robots.upstream_model("oli")
    seen = set()
    for group, (rx, clamp, rated, scale) in OLI_GROUPS.items():
        ids = [i for i, n in enumerate(r.joint_names) if re.search(rx, n)]
        assert ids, group
        seen |= set(ids)
        np.testing.assert_array_equal(m.actuator_forcerange[ids], np.tile([-clamp, clamp], (len(ids), 1)), err_msg=group)
        assert m.actuator_forcelimited[ids].all(), group
        np.testing.assert_array_equal(r.effort_limit[ids], clamp, err_msg=group)
        np.testing.assert_allclose(r.action_scale[ids], scale, atol=5e-5, err_msg=group)
        np.testing.assert_array_equal(m.actuator_user[ids, 0], rated, err_msg=group)
        for i in ids:  # the upstream motor's ctrlrange is the rated effort
            a = [k for k in range(up.nu) if up.actuator_trnid[k, 0] == up.joint(r.mjcf_joint_names[i]).id]
            np.testing.assert_array_equal(up.actuator_ctrlrange[a[0]], [-rated, rated], err_msg=r.joint_names[i])
    assert seen == set(range(r.num_joints))
    # the clamp is on the PD torque: a target far off saturates at the limit, in both directions
    d = mujoco.MjData(m)
    d.qpos[:] = r.default_qpos
    for sign in (1.0, -1.0):
        d.ctrl[:] = r.default_joint_pos + sign * 3.0
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(d.actuator_force, sign * r.effort_limit, rtol=1e-12)


@pytest.mark.shared
def test_effort_limit_also_sets_a_joints_own_force_range(tmp_path, monkeypatch):
    """G1's joints carry an actuatorfrcrange, which clamps too: a config limit is written there as well,
    and the action scale stays the MJCF's."""
    stock = robots.load("g1")
    _write_config(tmp_path, monkeypatch, "g1", "g1_strong", ("[joints]", '[effort_limit]\n"knee" = 200.0\n\n[joints]'))
    r = robots.load("g1_strong")
    m = r.mj_model
    knees = [i for i, n in enumerate(r.joint_names) if "knee" in n]
    rest = [i for i in range(r.num_joints) if i not in knees]
    jids = m.actuator_trnid[:, 0]
    np.testing.assert_array_equal(m.actuator_forcerange[knees, 1], 200.0)
    np.testing.assert_array_equal(m.jnt_actfrcrange[jids[knees], 1], 200.0)
    np.testing.assert_array_equal(m.actuator_forcerange[rest], stock.mj_model.actuator_forcerange[rest])
    np.testing.assert_array_equal(m.jnt_actfrcrange[jids[rest]], stock.mj_model.jnt_actfrcrange[jids[rest]])
    np.testing.assert_allclose(r.action_scale, stock.action_scale, rtol=1e-12)
    assert stock.effort_limit[knees[0]] == 139.0


# ----------------------------------------------------------------------------- bad input


def _write_config(tmp_path, monkeypatch, src: str, new_name: str, *edits: tuple[str, str]) -> str:
    """Copy robots/<src>.toml under a new robot name into tmp_path, apply text edits, use that dir."""
    text = (paths.PROJECT_ROOT / "robots" / f"{src}.toml").read_text()
    text = text.replace(f'name = "{src}"', f'name = "{new_name}"', 1)
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new, 1)
    (tmp_path / f"{new_name}.toml").write_text(text)
    monkeypatch.setattr(paths, "ROBOT_CONFIG_DIR", tmp_path)
    return str(tmp_path / f"{new_name}.toml")


def test_unknown_robot_names_file_and_valid_robots():
    with pytest.raises(robot_config.ConfigError, match=r"unknown robot 'nope'.*nope\.toml.*valid robots: .*toy_a"):
        robots.load("nope")


@pytest.mark.shared
def test_missing_assets_dir_from_argument(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(paths.AssetError, match=rf"--assets {re.escape(str(missing))}: no such directory"):
        robots.load("g1", assets=missing)


@pytest.mark.shared
def test_missing_assets_dir_from_environment(tmp_path, monkeypatch):
    missing = tmp_path / "nowhere"
    monkeypatch.setenv("ANY2ANY_ASSETS", str(missing))
    with pytest.raises(paths.AssetError, match=rf"ANY2ANY_ASSETS={re.escape(str(missing))}: no such directory"):
        robots.load("h1")


def test_missing_assets_dir_from_cli(tmp_path, capsys):
    from study import cli

    rc = cli.main(["robots", "--names", "g1", "--assets", str(tmp_path / "nowhere")], modules=("study.robots.cli",))
    err = capsys.readouterr().err
    assert rc != 0 and f"--assets {tmp_path / 'nowhere'}: no such directory" in err and err.count("\n") == 1


def test_config_joint_absent_from_mjcf(tmp_path, monkeypatch):
    f = _write_config(tmp_path, monkeypatch, "toy_a", "bad_joint",
                      ('left_knee = ["left_knee_joint", "leg"]', 'left_knee = ["left_knee_jnt", "leg"]'))
    with pytest.raises(robot_config.ConfigError) as e:
        robots.load("bad_joint")
    assert f in str(e.value) and "joints.left_knee" in str(e.value) and "'left_knee_jnt'" in str(e.value)


def test_mjcf_actuator_not_mapped(tmp_path, monkeypatch):
    f = _write_config(tmp_path, monkeypatch, "toy_a", "bad_unmapped", ('waist_yaw = ["waist_yaw_joint", "waist"]\n', ""))
    with pytest.raises(robot_config.ConfigError) as e:
        robots.load("bad_unmapped")
    assert f in str(e.value) and "waist_yaw_joint" in str(e.value) and "[joints]" in str(e.value)


@pytest.mark.parametrize("edit, field", [
    (('torso = "torso_link"', 'torso = "chest_link"'), "bodies.torso"),
    (('feet = ["left_ankle_roll_link"', 'feet = ["left_foot"'), "feet"),
    (('"knee" = 0.4', '"knee" = 3.0'), "default_pose"),
    (('model = "serial"', 'model = "parallel"'), "'model'"),
    (('gains = { mode = "armature"', 'gain_override = { "knee" = 50.0 }\ngains = { mode = "armature"'), "gain_override"),
])
def test_bad_field_names_file_and_field(tmp_path, monkeypatch, edit, field):
    f = _write_config(tmp_path, monkeypatch, "toy_a", "bad_field", edit)
    with pytest.raises(robot_config.ConfigError) as e:
        robots.load("bad_field")
    assert f in str(e.value) and field in str(e.value)


@pytest.mark.shared
@pytest.mark.parametrize("edit, field", [
    (('serial = ["left_ankle_pitch_joint", "left_ankle_roll_joint"]', 'serial = ["left_ankle_pitch_joint", "left_ankle_yaw_joint"]'),
     "left_ankle_yaw_joint"),
    (('motors = ["waist_A_joint", "waist_B_joint"]', 'motors = ["waist_A_joint", "waist_roll_joint"]'), "waist_roll_joint"),
    (('model = "closed_chain"', 'model = "serial"'), "model = 'serial'"),
    (('left_hand = "left_wrist_yaw_link"', 'left_hand = "left_hand_link"'), "bodies.left_hand"),
])
def test_bad_closed_chain_config(tmp_path, monkeypatch, edit, field):
    f = _write_config(tmp_path, monkeypatch, "luna", "bad_luna", edit)
    with pytest.raises(robot_config.ConfigError) as e:
        robots.load("bad_luna")
    assert f in str(e.value) and field in str(e.value)


@pytest.mark.shared
def test_bad_frame_parent(tmp_path, monkeypatch):
    f = _write_config(tmp_path, monkeypatch, "h1", "bad_frame", ('parent = "left_elbow_link"', 'parent = "left_forearm"'))
    with pytest.raises(robot_config.ConfigError) as e:
        robots.load("bad_frame")
    assert f in str(e.value) and "frames.left_hand_point.parent" in str(e.value) and "left_forearm" in str(e.value)


def test_hip_pitch_axis_pointing_right_is_an_error(tmp_path, monkeypatch):
    """A left hip pitch about -y would turn the other way than its source: one line naming the field."""
    spec = mujoco.MjSpec.from_string(toy_robots.xml("toy_a"))
    j = spec.joint("left_hip_pitch_joint")
    j.axis, j.range = [0, -1, 0], [-2.5, 2.5]
    f = _robot_dir(tmp_path, monkeypatch, "flipped", src="toy_a", mjcf_xml=spec.to_xml())
    with pytest.raises(robot_config.ConfigError) as e:
        robots.load("flipped")
    assert str(e.value).startswith(f"{f}: joints.left_hip_pitch: MJCF joint 'left_hip_pitch_joint' turns about")


# ----------------------------------------------------------------------------- configs outside the repo


def test_new_robot_from_a_folder_outside_the_repo(tmp_path, monkeypatch):
    """A config on ANY2ANY_ROBOTS builds with robots.load and aligns to a built-in source."""
    f = _robot_dir(tmp_path, monkeypatch, "newbot", src="toy_b")
    assert "newbot" in robot_config.names() and "toy_a" in robot_config.names()  # the repo's robots/ is still searched
    new = robots.load("newbot")
    assert new.name == "newbot" and new.config_file == f and new.num_joints == 20
    assert new.hip_inclination_deg == pytest.approx(20.0, abs=0.1)
    al = align.make("toy_a", "newbot")
    assert al.pair == "toy_a->newbot" and len(al.hip_blocks) == 2
    assert al.round_trip_error() < 1e-9
    # and a policy of the built-in source adapts to it: 2 LoRA iterations from an untrained toy_a source
    import jax

    from study.motions import synthetic
    from study.rl import env as env_mod, ppo, train

    small = dict(num_envs=4, ppo=ppo.PPOConfig(num_steps=4, epochs=1, minibatches=2),
                 net=NetConfig(hidden=(16, 16)), env=env_mod.EnvConfig(history=2, future_frames=2))
    src_clips = [synthetic.synthesize(robots.load("toy_a"), "stand", 1.0, 0)]
    src = train.make_group([train.Cell(source="toy_a", target="toy_a", **small)], motions=src_clips)
    policy = jax.device_get(train.policy_tree(jax.tree.map(lambda x: x[0], src.initial_state())))
    cell = train.Cell(source="toy_a", target="newbot", method="lora", rank=4, critic_rank=4, max_rank=4,
                      source_ckpt="(in memory)", iterations=2, **small)
    group = train.make_group([cell], motions=[synthetic.synthesize(new, "stand", 1.0, 0)], source_policy=policy)
    out = train.train_group(group, tmp_path / "adapt", iterations=2)
    assert out["finished"] and out["status"] == [0] and len(out["curves"]) == 2


def test_robot_folder_is_searched_before_the_repo(tmp_path, monkeypatch):
    f = _robot_dir(tmp_path, monkeypatch, "toy_a", src="toy_a")
    assert robot_config.config_path("toy_a") == Path(f)
    assert robots.load("toy_a").config_file == f


def test_missing_robot_folder_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("ANY2ANY_ROBOTS", str(tmp_path / "nowhere"))
    with pytest.raises(paths.AssetError, match=r"ANY2ANY_ROBOTS=.*nowhere: no such directory"):
        robots.load("toy_a")


def test_name_must_equal_the_file_name(tmp_path, monkeypatch):
    f = _robot_dir(tmp_path, monkeypatch, "newbot")
    Path(f).rename(Path(f).with_name("otherbot.toml"))
    with pytest.raises(robot_config.ConfigError) as e:
        robots.load("otherbot")
    msg = str(e.value)
    assert msg.startswith(f"{Path(f).with_name('otherbot.toml')}: name: 'newbot'") and "valid: 'otherbot'" in msg


@pytest.mark.parametrize("edit, field", [
    (("half = [0.08, 0.035]", "half = [0.08, 0.035, 0.01]"), "sole.half"),
    (("half = [0.08, 0.035]", "half = [0.08]"), "sole.half"),
    (("center = [0.03, 0.0, -0.04]", "center = [0.03, -0.04]"), "sole.center"),
    (('feet = ["left_ankle_roll_link", "right_ankle_roll_link"]', 'feet = ["left_ankle_roll_link"]'), "feet"),
    (('"knee" = 0.4', '"knee" = "bent"'), "default_pose.knee"),
    (("[joints]", '[effort_limit]\n"elbw" = 10.0\n\n[joints]'), "effort_limit.elbw"),  # matches no joint
    (("[joints]", '[effort_limit]\n"knee" = 0.0\n\n[joints]'), "effort_limit.knee"),
    (("[joints]", '[effort_limit]\n"knee" = -5\n\n[joints]'), "effort_limit.knee"),
    (("[joints]", '[effort_limit]\n"knee" = "strong"\n\n[joints]'), "effort_limit.knee"),
    (("[joints]", '[effort_limit]\n"knee(" = 10.0\n\n[joints]'), "effort_limit.knee("),
    (("[joints]", 'effort_limit = 10.0\n\n[joints]'), "effort_limit"),
])
def test_bad_field_is_one_line_naming_file_and_field(tmp_path, monkeypatch, edit, field):
    f = _write_config(tmp_path, monkeypatch, "toy_a", "bad_field", edit)
    with pytest.raises(robot_config.ConfigError) as e:
        robots.load("bad_field")
    msg = str(e.value)
    assert msg.startswith(f"{f}: {field}: ") and "; valid: " in msg and "\n" not in msg


def test_mjcf_parse_error_is_one_line(tmp_path, monkeypatch):
    _robot_dir(tmp_path, monkeypatch, "broken", mjcf_xml='<mujoco><worldbody><body name="a"><joint typo="1"/>'
                                                         "</body></worldbody></mujoco>")
    with pytest.raises(robot_config.ConfigError) as e:
        robots.load("broken")
    assert "broken.xml: MuJoCo could not parse it" in str(e.value) and "\n" not in str(e.value)


def test_sole_measured_from_a_mesh_foot(tmp_path, monkeypatch):
    """study robots sole: the foot's collision mesh (vertices in the MJCF) bounds the suggested sole."""
    spec = mujoco.MjSpec.from_string(toy_robots.xml("toy_b"))
    lo, hi = np.array([-0.05, -0.03, -0.06]), np.array([0.15, 0.04, 0.0])
    verts = [c for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2]) for c in (x, y, z)]
    spec.add_mesh(name="foot_mesh", uservert=verts)
    for side in ("left", "right"):
        spec.body(f"{side}_ankle_roll_link").add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname="foot_mesh",
                                                      pos=[0.01, 0, 0], contype=1, conaffinity=1)
        spec.body(f"{side}_ankle_roll_link").add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.5, 0, 0],
                                                      contype=0, conaffinity=0, group=1)  # visual: ignored
    _robot_dir(tmp_path, monkeypatch, "meshfoot", mjcf_xml=spec.to_xml())
    left, right = robots.sole_from_mjcf("meshfoot")
    assert left["body"] == "left_ankle_roll_link" and len(left["geoms"]) == 1 and not left["no_mesh"]
    np.testing.assert_allclose(left["lo"], lo + [0.01, 0, 0], atol=1e-6)
    np.testing.assert_allclose(left["hi"], hi + [0.01, 0, 0], atol=1e-6)
    np.testing.assert_allclose(left["sole"]["center"], [0.06, 0.005, -0.06], atol=1e-6)
    np.testing.assert_allclose(left["sole"]["half"], [0.10, 0.035], atol=1e-6)
    assert robots.load("meshfoot").num_joints == 20  # and the build drops the mesh


def test_canonical_vocabulary_covers_every_config():
    """Every [joints] key of robots/*.toml is a canonical name or a closed-chain motor."""
    for path in sorted((paths.PROJECT_ROOT / "robots").glob("*.toml")):
        cfg = tomllib.loads(path.read_text())
        motors = {m for ch in cfg.get("closed_chain", []) for m in ch["motors"]}
        for canon, (mj, _) in cfg["joints"].items():
            assert canon in robot_config.JOINT_KEYS or mj in motors, f"{path.name}: {canon}"
        assert set(cfg["bodies"]) == set(robot_config.BODY_KEYS), path.name


# ----------------------------------------------------------------------------- CLI, export


def _cli(monkeypatch, capsys, argv):
    from study import cli

    # Only the robots command is under test; other command modules are tested on their own.
    # (main's default binds COMMAND_MODULES when it is defined, so pass the modules explicitly.)
    assert cli.main(argv, modules=("study.robots.cli",)) == 0
    return capsys.readouterr().out


@pytest.mark.shared
def test_cli_table_lists_every_robot(monkeypatch, capsys):
    out = _cli(monkeypatch, capsys, ["robots"])
    lines = out.strip().splitlines()
    assert lines[0].split()[:2] == ["robot", "model"]
    rows = {ln.split()[0]: ln for ln in lines[1:]}
    assert set(rows) == set(robot_config.names()) >= set(REAL) | set(TOYS)
    assert "closed_chain" in rows["luna"] and "left_ankle, right_ankle, waist" in rows["luna"]
    assert "31 (12/14/3/2)" in rows["oli"] and "25.0" in rows["oli"] and "30.0" in rows["luna"]
    assert "19 (10/8/1/0)" in rows["h1"]


def test_cli_table_toys(monkeypatch, capsys):
    out = _cli(monkeypatch, capsys, ["robots", "--names", "toy_a", "toy_b"])
    assert [ln.split()[0] for ln in out.strip().splitlines()] == ["robot", "toy_a", "toy_b"]


def test_cli_robots_flag_finds_a_config_folder(tmp_path, monkeypatch, capsys):
    folder = tmp_path / "elsewhere"
    folder.mkdir()
    text = (paths.PROJECT_ROOT / "robots" / "toy_a.toml").read_text().replace('name = "toy_a"', 'name = "flagbot"')
    (folder / "flagbot.toml").write_text(text)
    # the flag sets ANY2ANY_ROBOTS for the process: setting it here first makes monkeypatch restore its
    # earlier state (unset) after the test, so later tests do not see the folder
    monkeypatch.setenv("ANY2ANY_ROBOTS", str(folder))
    out = _cli(monkeypatch, capsys, ["robots", "--robots", str(folder), "--names", "flagbot"])
    assert [ln.split()[0] for ln in out.strip().splitlines()] == ["robot", "flagbot"]


def _no_asset_folder(tmp_path, monkeypatch):
    """An asset search that finds nothing: no ../shared, no ANY2ANY_ASSETS, no menagerie package."""
    monkeypatch.setattr(paths, "SHARED_DIR", tmp_path / "no_shared")
    monkeypatch.delenv("ANY2ANY_ASSETS", raising=False)
    monkeypatch.delenv("ANY2ANY_BUILT", raising=False)
    monkeypatch.delenv("ANY2ANY_ROBOTS", raising=False)
    monkeypatch.setattr(paths, "_menagerie_dir", lambda: None)


def test_cli_without_asset_folder_shows_the_builtin_robots(tmp_path, monkeypatch, capsys):
    _no_asset_folder(tmp_path, monkeypatch)
    lines = _cli(monkeypatch, capsys, ["robots"]).strip().splitlines()
    assert [ln.split()[0] for ln in lines[:-1]] == ["robot", "toy_a", "toy_b"]
    real = [n for n in robot_config.names() if n not in TOYS]
    assert lines[-1].startswith("not built, no robot asset folder") and ", ".join(real) in lines[-1]
    assert "--assets DIR or ANY2ANY_ASSETS=DIR" in lines[-1] and str(tmp_path / "no_shared" / "robots") in lines[-1]


def test_cli_marks_robots_it_cannot_build(tmp_path, monkeypatch, capsys):
    """With an asset folder that lacks a robot's MJCF, that row says so and where it looked; the rest build."""
    _no_asset_folder(tmp_path, monkeypatch)
    assets = tmp_path / "assets"
    assets.mkdir()
    monkeypatch.setenv("ANY2ANY_ASSETS", str(assets))
    f = _robot_dir(tmp_path, monkeypatch, "ghost", src="toy_a")
    Path(f).write_text(Path(f).read_text().replace('mjcf = "builtin:toy_a"', 'mjcf = "vendor/ghost.xml"'))
    repo = tmp_path / "repo_robots"  # the repo's configs, toys only (fast)
    repo.mkdir()
    for n in TOYS:
        (repo / f"{n}.toml").write_text((paths.PROJECT_ROOT / "robots" / f"{n}.toml").read_text())
    monkeypatch.setattr(paths, "ROBOT_CONFIG_DIR", repo)
    lines = _cli(monkeypatch, capsys, ["robots"]).strip().splitlines()
    rows = {ln.split()[0]: ln for ln in lines[1:]}
    assert set(rows) == {"ghost", "toy_a", "toy_b"} and "20.0" in rows["toy_b"]
    assert rows["ghost"].split()[1:3] == ["not", "built:"] and "'vendor/ghost.xml' not found in" in rows["ghost"]
    assert f"ANY2ANY_ASSETS ({assets})" in rows["ghost"] and f"config folder ({Path(f).parent})" in rows["ghost"]


def test_cli_notes_joint_names_outside_the_vocabulary(tmp_path, monkeypatch, capsys):
    f = _robot_dir(tmp_path, monkeypatch, "typo", src="toy_a")
    text = Path(f).read_text().replace('left_elbow = ["left_elbow_joint"', 'left_elbw = ["left_elbow_joint"')
    Path(f).write_text(text)
    lines = _cli(monkeypatch, capsys, ["robots", "--names", "typo"]).strip().splitlines()
    assert lines[1].split()[0] == "typo" and lines[-1].startswith("note: typo: joint(s) left_elbw are not canonical")
    assert "left_elbw" in align.make("toy_a", "typo").dropped


def test_cli_vocab_prints_the_canonical_names(monkeypatch, capsys):
    out = _cli(monkeypatch, capsys, ["robots", "vocab"])
    words = set(out.split())
    assert set(robot_config.JOINT_KEYS) <= words and set(robot_config.BODY_KEYS) <= words


@pytest.mark.parametrize("name", ALL)
def test_export_round_trip(name, tmp_path, monkeypatch):
    built = robots.load(name)
    path = robots.export(name, tmp_path)
    assert path == tmp_path / f"{name}.xml" and path.is_file()
    robots._CACHE.clear()
    monkeypatch.setenv("ANY2ANY_BUILT", str(tmp_path))
    monkeypatch.setenv("ANY2ANY_ASSETS", str(tmp_path / "no_assets"))  # the export needs no upstream files
    again = robots.load(name)
    assert again is not built and again.source_file == str(path)
    assert again.joint_names == built.joint_names and again.mjcf_joint_names == built.mjcf_joint_names
    np.testing.assert_allclose(again.mj_model.body_mass, built.mj_model.body_mass)
    assert again.mass == pytest.approx(built.mass)
    np.testing.assert_allclose(again.default_qpos, built.default_qpos, atol=1e-9)
    # MuJoCo's XML writer keeps 6 significant digits, so derived gains agree to ~1e-6 relative.
    for field in ("default_joint_pos", "kp", "kd", "action_scale", "effort_limit", "joint_limits", "tracked_body_ids"):
        np.testing.assert_allclose(getattr(again, field), getattr(built, field), rtol=1e-5, atol=1e-9, err_msg=field)
    assert again.closed_chains == built.closed_chains
    assert again.hip_inclination_deg == pytest.approx(built.hip_inclination_deg)
    assert again.height == pytest.approx(built.height)
