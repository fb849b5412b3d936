"""Kinematic alignment (paper Sec. 3.3.1): S, D, J, Phi, Phi+, the action maps, observation map, jit.

Pairs with a real robot (g1, h1, oli, luna, t1) need the upstream files and are marked ``shared``:
without ../shared/robots they are skipped with a reason that says so; the toy pairs always run.
"""

import argparse
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from study import align, schema as obs_mod
from study.robots import model as robots
from study.robots import config as robot_config

TOY_PAIRS = (("toy_a", "toy_b"), ("toy_b", "toy_a"))
REAL = frozenset(robot_config.real_names())
# A test of a real robot needs the upstream files: skipped, with the reason, when they are absent
# (tests/conftest.py), and an error, not a skip, when they are there and the robot does not build.
needs_shared_robots = pytest.mark.shared


def pairs(*ps):
    """Parameters of (source, target) pairs, those with a real robot marked ``shared``."""
    return [pytest.param(p, id=f"{p[0]}->{p[1]}", marks=[needs_shared_robots] if set(p) & REAL else []) for p in ps]


def load(name):
    return robots.load(name)


def make(source, target, mode="aligned", **kw):
    return align.make(load(source), load(target), mode=mode, **kw)


def rand_obs(rng, robot, steps, future, batch=(3,)):
    """Random target observation terms: history terms (steps, size), reference terms (future, size)."""
    sizes = obs_mod.term_sizes(robot.num_joints, len(robot.tracked_bodies))
    return {t: rng.normal(size=(*batch, future if t in obs_mod.REF_TERMS else steps, sizes[t])).astype(np.float32)
            for t in obs_mod.ALL_TERMS}


# --------------------------------------------------------------------------- round trip, every pair


@pytest.mark.parametrize("mode", align.MODES)
@pytest.mark.parametrize("pair", pairs(*TOY_PAIRS, *align.PAIRS, ("luna", "g1"), ("luna", "luna")))
def test_round_trip_identity_on_matched_joints(pair, mode):
    al = make(*pair, mode=mode)
    t, n = al.T, al.N
    assert al.S.shape == (t, n) and al.D.shape == (t, t) and al.J.shape == (t, t)
    assert al.Phi.shape == (t, n) and al.Phi_plus.shape == (n, t)
    matched = al.matched
    np.testing.assert_allclose(al.Phi_plus @ al.Phi, np.diag(matched.astype(float)), atol=1e-6)
    assert al.round_trip_error() < 1e-6
    # Dropped target joints: zero columns of S and Phi, zero rows of Phi+.
    assert not al.S[:, ~matched].any() and not al.Phi[:, ~matched].any() and not al.Phi_plus[~matched].any()
    # Padded source joints: zero rows of S.
    pad = [al.source_joints.index(nm) for nm in al.padded]
    assert not al.S[pad].any()
    # S is the partial injection, exactly.
    assert set(np.unique(al.S)) <= {0.0, 1.0}
    assert (al.S.sum(0) == matched).all() and (al.S.sum(1) <= 1).all()
    for j in np.flatnonzero(matched):
        assert al.S[al.pi[j], j] == 1.0
    assert len(al.padded) == t - matched.sum() and len(al.dropped) == n - matched.sum()
    # Phi = J D^-1 S and Phi+ = S^T D J^-1 as the paper writes them.
    np.testing.assert_allclose(al.Phi, al.J @ np.linalg.inv(al.D) @ al.S, atol=1e-12)
    np.testing.assert_allclose(al.Phi_plus, al.S.T @ al.D @ np.linalg.inv(al.J), atol=1e-12)


def test_names_match_by_canonical_semantics():
    al = make("toy_a", "toy_b")
    for j, nm in enumerate(al.target_joints):
        if al.pi[j] >= 0:
            assert al.source_joints[al.pi[j]] == nm
    assert al.padded == ("waist_yaw",)
    assert al.dropped == ("left_shoulder_yaw", "right_shoulder_yaw")


def test_same_robot_is_identity():
    for name in ("toy_a", "toy_b"):
        al = make(name, name)
        np.testing.assert_array_equal(al.Phi, np.eye(al.T))
        np.testing.assert_array_equal(al.Phi_plus, np.eye(al.T))


@needs_shared_robots
def test_closed_chain_robot_to_itself_is_identity():
    al = make("luna", "luna")  # J = J_source^-1 J_target = I
    np.testing.assert_allclose(al.Phi, np.eye(al.T), atol=1e-12)


# --------------------------------------------------------------------------- no-alignment baseline


def test_mode_none_pads_and_truncates_in_target_order():
    a, b = load("toy_a"), load("toy_b")  # 19 and 20 joints
    trunc = align.make(a, b, mode="none")  # target 20 -> source 19: truncate
    np.testing.assert_array_equal(trunc.Phi, np.eye(19, 20))
    np.testing.assert_array_equal(trunc.Phi_plus, np.eye(20, 19))
    assert trunc.dropped == (b.joint_names[19],) and trunc.padded == ()
    pad = align.make(b, a, mode="none")  # target 19 -> source 20: zero-pad
    np.testing.assert_array_equal(pad.Phi, np.eye(20, 19))
    assert pad.padded == (b.joint_names[19],) and pad.dropped == ()
    x = np.arange(19.0)
    np.testing.assert_array_equal(np.asarray(align.to_source_joints(pad, x)), np.r_[x, 0.0])
    np.testing.assert_array_equal(pad.D, np.eye(20))
    np.testing.assert_array_equal(pad.J, np.eye(20))


def test_unknown_mode_raises():
    a, b = load("toy_a"), load("toy_b")
    with pytest.raises(ValueError, match="valid: aligned, none"):
        align.make(a, b, mode="partial")


# --------------------------------------------------------------------------- D_r


def test_hip_block_is_the_papers_form():
    a = math.radians(30.0)
    c, s = math.cos(a), math.sin(a)
    np.testing.assert_allclose(align.hip_block(a, "left"), [[c, 0.0], [-s, 1.0]], atol=0)
    np.testing.assert_allclose(align.hip_block(a, "right"), [[c, 0.0], [s, 1.0]], atol=0)
    np.testing.assert_array_equal(align.hip_block(0.0, "left"), np.eye(2))


def _expected_D(t, idx, left, right):
    d = np.eye(t)
    for (ip, iy), blk in ((idx["left"], left), (idx["right"], right)):
        d[np.ix_([ip, iy], [ip, iy])] = blk
    return d


def test_D_inclined_source_is_H():
    """toy_b (20 deg) -> toy_a (orthogonal): D_r has the paper's blocks exactly."""
    al = make("toy_b", "toy_a")
    c, s = math.cos(math.radians(20.0)), math.sin(math.radians(20.0))
    idx = {side: (al.source_joints.index(f"{side}_hip_pitch"), al.source_joints.index(f"{side}_hip_yaw"))
           for side in ("left", "right")}
    expected = _expected_D(al.T, idx, [[c, 0.0], [-s, 1.0]], [[c, 0.0], [s, 1.0]])
    np.testing.assert_allclose(al.D, expected, atol=1e-6)  # the MJCF axis is written to 6 digits


def test_D_inclined_target_inverse_is_H():
    """toy_a (orthogonal) -> toy_b (20 deg): D_r^-1 (target -> source) has the paper's blocks."""
    al = make("toy_a", "toy_b")
    c, s = math.cos(math.radians(20.0)), math.sin(math.radians(20.0))
    idx = {side: (al.source_joints.index(f"{side}_hip_pitch"), al.source_joints.index(f"{side}_hip_yaw"))
           for side in ("left", "right")}
    expected_inv = _expected_D(al.T, idx, [[c, 0.0], [-s, 1.0]], [[c, 0.0], [s, 1.0]])
    np.testing.assert_allclose(np.linalg.inv(al.D), expected_inv, atol=1e-6)
    expected = _expected_D(al.T, idx, [[1 / c, 0.0], [s / c, 1.0]], [[1 / c, 0.0], [-s / c, 1.0]])
    np.testing.assert_allclose(al.D, expected, atol=1e-6)
    # Target hip pitch theta -> source pitch cos a * theta, source yaw -/+ sin a * theta.
    theta = 0.1
    x = np.zeros(al.N)
    x[al.target_joints.index("left_hip_pitch")] = theta
    x[al.target_joints.index("right_hip_pitch")] = theta
    y = np.asarray(align.to_source_joints(al, x))
    np.testing.assert_allclose(y[[idx["left"][0], idx["left"][1], idx["right"][0], idx["right"][1]]],
                               [c * theta, -s * theta, c * theta, s * theta], atol=1e-6)


def test_D_both_inclined_composes_and_zero_is_identity():
    names = ("left_hip_pitch", "left_hip_yaw", "right_hip_pitch", "right_hip_yaw")
    a_s, a_t = math.radians(25.0), math.radians(30.0)
    d, d_inv, _ = align.hip_decoupling(names, a_s, a_t)
    k = math.sin(a_t - a_s) / math.cos(a_s)
    g = math.cos(a_t) / math.cos(a_s)
    expected_inv = np.array([[g, 0, 0, 0], [-k, 1, 0, 0], [0, 0, g, 0], [0, 0, k, 1]])
    np.testing.assert_allclose(d_inv, expected_inv, atol=1e-12)
    np.testing.assert_allclose(d @ d_inv, np.eye(4), atol=1e-12)
    d0, d0_inv, blocks = align.hip_decoupling(names, 0.0, 0.0)
    np.testing.assert_array_equal(d0, np.eye(4))
    assert blocks == ()
    np.testing.assert_array_equal(make("toy_a", "toy_a").D, np.eye(19))


def _hip_rotation(robot, values):
    """Orientation of the left hip-yaw link relative to the pelvis with the given joint values."""
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[3:7] = [1, 0, 0, 0]
    for name, v in values.items():
        d.qpos[robot.qpos_adr[robot.joint_names.index(name)]] = v
    mujoco.mj_kinematics(m, d)
    pel = d.xmat[m.body("pelvis").id].reshape(3, 3)
    return pel.T @ d.xmat[m.body("left_hip_yaw_link").id].reshape(3, 3)


def test_D_sign_matches_the_kinematics():
    """A small inclined-hip pitch on toy_b equals, to first order, the mapped pitch + yaw on toy_a."""
    a, b = load("toy_a"), load("toy_b")
    al = align.make(a, b)
    theta = 1e-3
    x = np.zeros(b.num_joints)
    x[b.joint_names.index("left_hip_pitch")] = theta
    y = np.asarray(align.to_source_joints(al, x), float)
    r_b = _hip_rotation(b, {"left_hip_pitch": theta})
    r_a = _hip_rotation(a, {n: y[a.joint_names.index(n)] for n in ("left_hip_pitch", "left_hip_yaw")})
    r_wrong = _hip_rotation(a, {"left_hip_pitch": y[0], "left_hip_yaw": -y[a.joint_names.index("left_hip_yaw")]})
    err = np.abs(r_a - r_b).max()
    assert err < 1e-2 * theta  # second order
    assert np.abs(r_wrong - r_b).max() > 0.5 * theta  # the mirrored sign would be first-order wrong


# --------------------------------------------------------------------------- hand-worked small case


def test_hand_worked_three_joint_source_two_joint_target():
    src = ("left_hip_pitch", "left_hip_yaw", "left_knee")
    tgt = ("left_knee", "left_hip_pitch")
    m = align.matrices(src, tgt, alpha_source=0.0, alpha_target=math.radians(30.0))
    r3 = math.sqrt(3.0)
    np.testing.assert_array_equal(m["pi"], [2, 0])
    assert m["padded"] == ("left_hip_yaw",) and m["dropped"] == ()
    np.testing.assert_array_equal(m["S"], [[0, 1], [0, 0], [1, 0]])
    np.testing.assert_allclose(m["D"], [[2 / r3, 0, 0], [1 / r3, 1, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(m["D_inv"], [[r3 / 2, 0, 0], [-0.5, 1, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_array_equal(m["J"], np.eye(3))
    np.testing.assert_allclose(m["Phi"], [[0, r3 / 2], [0, -0.5], [1, 0]], atol=1e-15)
    np.testing.assert_allclose(m["Phi_plus"], [[0, 0, 1], [2 / r3, 0, 0]], atol=1e-15)
    np.testing.assert_allclose(m["Phi_plus"] @ m["Phi"], np.eye(2), atol=1e-15)


def test_hand_worked_closed_chain_and_dropped_joint():
    # Source: serial ankle (pitch, roll) and a knee; target: two ankle motors (already
    # given the serial semantics they are matched to) and a head joint the source lacks.
    src = ("left_ankle_pitch", "left_ankle_roll", "left_knee")
    tgt = ("left_ankle_pitch", "left_ankle_roll", "head_yaw")
    blk = np.array([[0.5, 0.5], [1.0, -1.0]])  # d(pitch, roll) / d(motor a, motor b)
    m = align.matrices(src, tgt, chain_blocks=[([0, 1], blk)])
    assert m["padded"] == ("left_knee",) and m["dropped"] == ("head_yaw",)
    np.testing.assert_array_equal(m["S"], [[1, 0, 0], [0, 1, 0], [0, 0, 0]])
    np.testing.assert_array_equal(m["J"], [[0.5, 0.5, 0], [1, -1, 0], [0, 0, 1]])
    np.testing.assert_allclose(m["Phi"], [[0.5, 0.5, 0], [1, -1, 0], [0, 0, 0]], atol=1e-15)
    np.testing.assert_allclose(m["Phi_plus"], [[1, 0.5, 0], [1, -0.5, 0], [0, 0, 0]], atol=1e-15)
    np.testing.assert_allclose(m["Phi_plus"] @ m["Phi"], np.diag([1, 1, 0]), atol=1e-15)
    # The same chain on the source side enters inverted, so source == target cancels.
    same = align.matrices(src, src, chain_blocks=[([0, 1], blk)], source_chain_blocks=[([0, 1], blk)])
    np.testing.assert_allclose(same["Phi"], np.eye(3), atol=1e-15)


# --------------------------------------------------------------------------- J_r from the real linkage


def _residual(model, data, qpos, eqs):
    """Connect-constraint violation from positions only (no MuJoCo Jacobians)."""
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    out = []
    for e in eqs:
        b1, b2 = model.eq_obj1id[e], model.eq_obj2id[e]
        p1 = data.xpos[b1] + data.xmat[b1].reshape(3, 3) @ model.eq_data[e, 0:3]
        p2 = data.xpos[b2] + data.xmat[b2].reshape(3, 3) @ model.eq_data[e, 3:6]
        out.append(p1 - p2)
    return np.concatenate(out)


def _close_loop(model, qpos, passive, eqs, iters=60):
    """Independent closure: Gauss-Newton with a finite-difference Jacobian over the passive dofs."""
    d = mujoco.MjData(model)
    q = qpos.copy()
    eps = 1e-7
    for _ in range(iters):
        r = _residual(model, d, q, eqs)
        if np.abs(r).max() < 1e-12:
            break
        jac = np.zeros((r.size, len(passive)))
        for k, dof in enumerate(passive):
            qp = q.copy()
            dq = np.zeros(model.nv)
            dq[dof] = eps
            mujoco.mj_integratePos(model, qp, dq, 1.0)
            jac[:, k] = (_residual(model, d, qp, eqs) - r) / eps
        step = np.zeros(model.nv)
        step[passive] = -np.linalg.lstsq(jac, r, rcond=None)[0]
        mujoco.mj_integratePos(model, q, step, 1.0)
    assert np.abs(_residual(model, d, q, eqs)).max() < 1e-10
    return q


@needs_shared_robots
def test_luna_J_matches_finite_differences_of_the_linkage():
    luna = load("luna")
    g1 = load("g1")
    al = align.make(g1, luna)
    m = luna.mj_model
    assert luna.closed_chains, "luna.toml declares no closed chain"
    h = 1e-3
    for ch in luna.closed_chains:
        mot = [m.joint(n).id for n in ch.motor_mjcf]
        ser = [m.joint(n).id for n in ch.serial_mjcf]
        # Passive: the serial joints and the unactuated joints (rods) on the motor links' subtrees.
        motor_bodies = {m.jnt_bodyid[j] for j in mot}
        rods = []
        for j in range(m.njnt):
            b = m.jnt_bodyid[j]
            while b > 0 and b not in motor_bodies:
                b = m.body_parentid[b]
            if b > 0 and j not in mot:
                rods.append(j)
        passive = []
        for j in ser + rods:
            width = 3 if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL else 1
            passive += list(range(m.jnt_dofadr[j], m.jnt_dofadr[j] + width))
        eqs = [e for e in range(m.neq) if {m.eq_obj1id[e], m.eq_obj2id[e]} & _subtree_bodies(m, motor_bodies)]
        q0 = _close_loop(m, luna.default_qpos, passive, eqs)
        fd = np.zeros((len(ser), len(mot)))
        for k, j in enumerate(mot):
            cols = []
            for sgn in (1, -1):
                q = q0.copy()
                q[m.jnt_qposadr[j]] += sgn * h
                q = _close_loop(m, q, passive, eqs)
                cols.append(q[[m.jnt_qposadr[s] for s in ser]])
            fd[:, k] = (cols[0] - cols[1]) / (2 * h)
        ids = [al.source_joints.index(s) for s in ch.serial]
        np.testing.assert_allclose(al.J[np.ix_(ids, ids)], fd, atol=1e-3, err_msg=ch.name)
        # The motors land on the source's serial joints of their chain.
        for mot_name, ser_name in zip(ch.motors, ch.serial):
            assert al.source_joints[al.pi[luna.joint_names.index(mot_name)]] == ser_name
        assert abs(np.linalg.det(fd)) > 0.1  # a usable, invertible linkage


def _subtree_bodies(m, roots):
    out = set()
    for b in range(m.nbody):
        x = b
        while x > 0:
            if x in roots:
                out.add(b)
                break
            x = m.body_parentid[x]
    return out


@needs_shared_robots
def test_luna_joint_observation_goes_through_the_chain():
    al = make("g1", "luna")
    luna = load("luna")
    x = np.zeros(al.N)
    a, b = luna.joint_names.index("left_ankle_motor_a"), luna.joint_names.index("left_ankle_motor_b")
    x[a] = x[b] = 0.1  # both motors together pitch the ankle
    y = np.asarray(align.to_source_joints(al, x))
    ip, ir = al.source_joints.index("left_ankle_pitch"), al.source_joints.index("left_ankle_roll")
    assert y[ip] == pytest.approx(0.1, abs=2e-3) and abs(y[ir]) < 2e-3
    np.testing.assert_allclose(np.asarray(align.to_target_joints(al, y)), x, atol=1e-6)


# --------------------------------------------------------------------------- G1 motion through H1


@needs_shared_robots
def test_g1_motion_to_h1_and_back_keeps_matched_joints():
    g1, h1 = load("g1"), load("h1")
    al = align.make(g1, h1)
    rng = np.random.default_rng(0)
    lo, hi = g1.joint_limits.T
    motion = rng.uniform(lo, hi, size=(50, g1.num_joints))  # 50 frames inside the G1 limits
    on_h1 = np.asarray(align.to_target_joint_pos(al, motion), float)
    assert on_h1.shape == (50, h1.num_joints)
    back = np.asarray(align.to_source_joint_pos(al, on_h1), float)
    kept = sorted(int(i) for i in al.pi[al.matched])
    np.testing.assert_allclose(back[:, kept], motion[:, kept], atol=1e-5)
    padded = [g1.joint_names.index(n) for n in al.padded]
    np.testing.assert_allclose(back[:, padded], np.broadcast_to(g1.default_joint_pos[padded], (50, len(padded))),
                               atol=1e-6)
    # Neither robot has an inclined hip: each H1 joint carries the G1 offset from the default
    # pose of the same-named joint (positions map as offsets, what the policies observe).
    for j, nm in enumerate(h1.joint_names):
        i = g1.joint_names.index(nm)
        np.testing.assert_allclose(on_h1[:, j] - h1.default_joint_pos[j], motion[:, i] - g1.default_joint_pos[i],
                                   atol=1e-5)


# --------------------------------------------------------------------------- action maps


ACTION_PAIRS = pairs(*TOY_PAIRS, *align.PAIRS[:6])


@pytest.mark.parametrize("pair", ACTION_PAIRS)
def test_default_action_map_is_the_papers_on_normalized_actions(pair):
    """The paper's a_r = Phi_r+ a~ on the source policy's output as it is, and the observed last
    action back with Phi_r; the "none" baseline maps actions by its Phi whatever the units."""
    al = make(*pair)
    assert al.action_units == "normalized"
    np.testing.assert_array_equal(al.Phi_action_plus, al.Phi_plus)
    np.testing.assert_array_equal(al.Phi_action, al.Phi)
    for units in align.ACTION_UNITS:
        none = make(*pair, mode="none", action_units=units)
        assert none.action_units == units
        np.testing.assert_array_equal(none.Phi_action_plus, none.Phi_plus)
        np.testing.assert_array_equal(none.Phi_action, none.Phi)


@needs_shared_robots
def test_g1_to_oli_action_map_is_the_release_scatter():
    """G1 -> Oli by hand, as the released code maps a G1 policy's normalized action: each Oli joint
    takes the same-named G1 joint's value (the wrists reorder), the head joints G1 lacks get 0, and
    the hips are turned onto Oli's inclined pitch axis: pitch / cos a, yaw + tan a * pitch on the
    left and - on the right (the release's hip_pitch_g1_to_oli, a = 25 deg)."""
    g1, oli = load("g1"), load("oli")
    al = align.make(g1, oli)
    # Oli's hip-pitch axes as read from the MJCF: left (0, cos a, -sin a), right (0, cos a, sin a)
    ul, ur = oli.hip_pitch_axis["left"], oli.hip_pitch_axis["right"]
    cos_a, tan_a = ul[1] / np.linalg.norm(ul), -ul[2] / ul[1]
    assert ur[2] / ur[1] == pytest.approx(tan_a) and math.degrees(math.atan(tan_a)) == pytest.approx(25.0, abs=0.05)
    rng = np.random.default_rng(5)
    a_g1 = rng.normal(size=(4, g1.num_joints))
    g = {n: a_g1[:, i] for i, n in enumerate(g1.joint_names)}
    j = oli.joint_names.index
    expected = np.zeros((4, oli.num_joints))
    for k, n in enumerate(oli.joint_names):
        if n in g:
            expected[:, k] = g[n]
    for side, sign in (("left", 1.0), ("right", -1.0)):
        expected[:, j(f"{side}_hip_pitch")] = g[f"{side}_hip_pitch"] / cos_a
        expected[:, j(f"{side}_hip_yaw")] = g[f"{side}_hip_yaw"] + sign * tan_a * g[f"{side}_hip_pitch"]
    assert not expected[:, [j("head_yaw"), j("head_pitch")]].any()
    np.testing.assert_allclose(a_g1 @ al.Phi_action_plus.T, expected, atol=1e-12)
    np.testing.assert_allclose(np.asarray(align.action_to_target(al.jax(), a_g1.astype(np.float32))), expected,
                               rtol=1e-5, atol=1e-5)
    # one G1 unit of left hip pitch alone: Oli pitch 1 / cos 25 deg, Oli yaw tan 25 deg, nothing else
    one = np.zeros(g1.num_joints)
    one[g1.joint_names.index("left_hip_pitch")] = 1.0
    out = al.Phi_action_plus @ one
    assert out[j("left_hip_pitch")] == pytest.approx(1.1034, abs=2e-3)
    assert out[j("left_hip_yaw")] == pytest.approx(0.4663, abs=2e-3)
    assert np.count_nonzero(out) == 2
    # a joint the alignment only permutes takes as many action units as the source gave it,
    # so its offset in radians scales by the two robots' action scales (G1 ankle 0.44 rad, Oli 0.11)
    ia, ja = g1.joint_names.index("left_ankle_pitch"), j("left_ankle_pitch")
    assert oli.action_scale[ja] == pytest.approx(0.1121, abs=5e-5) and g1.action_scale[ia] > 3 * oli.action_scale[ja]
    np.testing.assert_array_equal(expected[:, ja], a_g1[:, ia])


@pytest.mark.parametrize("pair", ACTION_PAIRS)
def test_radians_option_commands_the_same_offsets_in_radians(pair):
    """action_units="radians" (an ablation beyond the paper): a_r = diag(1/s_r) Phi+ diag(s_s) a~,
    back with diag(1/s_s) Phi diag(s_r). On a joint the alignment only permutes the source policy then
    commands the same offset in radians on the target, whatever the two robots' action scales."""
    src, tgt = load(pair[0]), load(pair[1])
    al = align.make(src, tgt, action_units="radians")
    assert al.action_units == "radians"
    s_s, s_r = src.action_scale, tgt.action_scale
    np.testing.assert_allclose(al.Phi_action_plus, np.diag(1 / s_r) @ al.Phi_plus @ np.diag(s_s), rtol=1e-12)
    np.testing.assert_allclose(al.Phi_action, np.diag(1 / s_s) @ al.Phi @ np.diag(s_r), rtol=1e-12)
    default = align.make(src, tgt)  # the joint maps themselves do not depend on the action units
    np.testing.assert_array_equal(al.Phi, default.Phi)
    np.testing.assert_array_equal(al.Phi_plus, default.Phi_plus)
    rng = np.random.default_rng(3)
    a_src = rng.normal(size=(5, al.T))
    off_src = a_src * s_s  # rad on the source
    off_tgt = np.asarray(align.action_to_target(al, a_src), float) * s_r  # rad on the target
    np.testing.assert_allclose(off_tgt, off_src @ al.Phi_plus.T, rtol=1e-5, atol=1e-6)
    plain = [j for j in range(al.N) if al.pi[j] >= 0 and np.count_nonzero(al.Phi_plus[j]) == 1
             and al.Phi_plus[j, al.pi[j]] == 1.0]
    assert plain, "some joints map one to one"
    for j in plain:
        np.testing.assert_allclose(off_tgt[:, j], off_src[:, al.pi[j]], rtol=1e-5, atol=1e-7)
    # the observed last action goes the other way: Phi_action+ Phi_action = I on matched joints, as Phi+ Phi
    np.testing.assert_allclose(al.Phi_action_plus @ al.Phi_action, np.diag(al.matched.astype(float)), atol=1e-6)


def test_unknown_action_units_raise():
    a, b = load("toy_a"), load("toy_b")
    with pytest.raises(ValueError, match=r"^alignment action_units 'rad'; valid: normalized, radians$"):
        align.make(a, b, action_units="rad")


# --------------------------------------------------------------------------- observation map


def test_obs_to_source_maps_joint_terms_and_places_groups():
    a, b = load("toy_a"), load("toy_b")
    al = align.make(a, b)
    rng = np.random.default_rng(1)
    H, F = 4, 3
    o = rand_obs(rng, b, H, F, batch=(2,))
    out = jax.jit(lambda x: obs_mod.to_source(x, jnp.asarray(al.Phi, jnp.float32),
                                               jnp.asarray(al.Phi_action, jnp.float32)))(o)
    d = obs_mod.dims(a.num_joints, len(a.tracked_bodies))
    assert out["prop"].shape == (2, H, d.prop) and out["ref"].shape == (2, F, d.ref)
    assert out["priv"].shape == (2, H, d.priv)
    sizes_s = obs_mod.term_sizes(a.num_joints, len(a.tracked_bodies))
    def mapped(t):
        if t in obs_mod.JOINT_TERMS:
            return o[t] @ al.Phi.T
        return o[t] @ al.Phi_action.T if t in obs_mod.ACTION_TERMS else o[t]
    for group, terms in (("prop", obs_mod.PROP_TERMS), ("ref", obs_mod.REF_TERMS),
                         ("priv", obs_mod.PROP_TERMS + obs_mod.PRIV_TERMS)):
        i = 0
        for t in terms:
            np.testing.assert_allclose(np.asarray(out[group])[..., i:i + sizes_s[t]], mapped(t), atol=1e-5,
                                       err_msg=f"{group}/{t}")
            i += sizes_s[t]
        assert i == out[group].shape[-1]


@pytest.mark.parametrize("pair", pairs(("toy_a", "toy_b"), ("g1", "luna")))
def test_jit_matches_numpy(pair):
    al = make(*pair)
    tgt = load(pair[1])
    rng = np.random.default_rng(2)
    arrs = al.jax()
    a_src = rng.normal(size=(7, al.T)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(jax.jit(align.action_to_target)(arrs, a_src)),
                               a_src @ al.Phi_action_plus.T, atol=1e-5)
    x = rng.normal(size=(7, al.N)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(jax.jit(align.to_source_joints)(arrs, x)), x @ al.Phi.T, atol=1e-5)
    np.testing.assert_allclose(np.asarray(jax.jit(align.action_to_source)(arrs, x)), x @ al.Phi_action.T, atol=1e-5)
    q = tgt.default_joint_pos + 0.1 * x
    np.testing.assert_allclose(np.asarray(jax.jit(align.to_source_joint_pos)(arrs, q)),
                               al.q_default_source + (q - al.q_default_target) @ al.Phi.T, atol=1e-5)
    # the pytree form vmaps
    batched = jax.vmap(lambda v: align.to_source_joints(arrs, v))(x)
    np.testing.assert_allclose(np.asarray(batched), x @ al.Phi.T, atol=1e-5)
    assert jnp.asarray(batched).dtype == jnp.float32


# --------------------------------------------------------------------------- CLI


def test_cli_prints_table_blocks_and_round_trip(capsys):
    parser = argparse.ArgumentParser()
    align.register_cli(parser.add_subparsers())
    args = parser.parse_args(["align", "toy_a", "toy_b"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "left_shoulder_yaw" in out and "(dropped)" in out and "waist_yaw" in out
    assert "D_r non-identity blocks" in out and "J_r: identity" in out
    assert "round trip max|Phi+ Phi - I| on matched joints: " in out
    assert "action units: normalized\n" in out
    args = parser.parse_args(["align", "toy_a", "toy_b", "--mode", "none"])
    assert args.func(args) == 0
    assert "D_r: identity" in capsys.readouterr().out
    args = parser.parse_args(["align", "toy_a", "toy_b", "--action-units", "radians"])
    assert args.func(args) == 0
    assert "action units: radians\n" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        parser.parse_args(["align", "toy_a", "toy_b", "--action-units", "rad"])
    assert "invalid choice: 'rad'" in capsys.readouterr().err
