"""Observation content at a known state and clip (study.rl.env): every term equals the value
computed here independently (numpy and MuJoCo's float64 kinematics), the future frames are the
ones the docstring promises (frame + 1 + k * stride, clamped at the clip's last frame), and the
history moves oldest first.

The clips are hand-built for toy_a: the root drifts in the plane, turns (yaw 0.05 rad a frame) and
is rolled by 0.1 rad (which lifts the left foot off the ground and presses the right one into it),
and every joint moves away from the default pose a little more each frame, so each frame of each
clip is told apart by its values.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from study.motions import motion
from study.rl import env as env_mod
from study.robots import model as robots

DT = 0.02
H, F, STRIDE = 3, 3, 2  # history steps, future frames, control steps between them (future_dt 0.04 s)
ATOL = 5e-5  # float32 MJX kinematics against float64 MuJoCo
L0, L1 = 12, 8  # frames of clip 0 and clip 1 (clip 1 sits right after clip 0 in the bank)


# ----------------------------------------------------------------------------- numpy reference


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def _mat(q):
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, np.float64))
    return m.reshape(3, 3)


def _rz(psi):
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _yaw(R):
    return math.atan2(R[1, 0], R[0, 0])


def _qpos_clip(robot, frames, xy0, dxy, yaw_rate, joint_rate):
    pattern = np.sin(1.3 * np.arange(robot.num_joints) + 0.5)
    q = np.tile(robot.default_qpos, (frames, 1))
    for f in range(frames):
        q[f, 0:2] = np.asarray(xy0) + f * np.asarray(dxy)
        h, r = 0.5 * yaw_rate * f, 0.5 * 0.1
        q[f, 3:7] = _qmul([math.cos(h), 0, 0, math.sin(h)], [math.cos(r), math.sin(r), 0, 0])
        q[f, robot.qpos_adr] = robot.default_joint_pos + joint_rate * f * pattern
    return q


class Kin:
    """Float64 MuJoCo kinematics of one qpos: tracked body poses and the foot-sphere heights."""

    def __init__(self, robot, qpos):
        m = robot.mj_model
        d = mujoco.MjData(m)
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        ids = list(robot.tracked_body_ids)
        self.pos = d.xpos[ids].copy()
        self.R = np.stack([d.xmat[i].reshape(3, 3) for i in ids])
        spheres = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{s}_foot_contact{i}")
                   for s in ("left", "right") for i in range(4)]
        self.sphere_z = d.geom_xpos[spheres, 2].reshape(2, 4)


def _fd_qvel(robot, q0, q1):
    """qvel between two frames by hand: world linear velocity, root-frame angular velocity, joint rates."""
    v = np.zeros(robot.mj_model.nv)
    v[0:3] = (q1[0:3] - q0[0:3]) / DT
    dq = _qmul(q0[3:7] * [1, -1, -1, -1], q1[3:7])  # conj(q0) q1, in q0's frame
    n = np.linalg.norm(dq[1:])
    v[3:6] = 2 * math.atan2(n, dq[0]) * dq[1:] / n / DT if n > 0 else 0.0
    v[robot.qvel_adr] = (q1[robot.qpos_adr] - q0[robot.qpos_adr]) / DT
    return v


def expected(robot, clip, qpos, qvel, idx, last_action):
    """Every observation term by hand. ``clip``: the Motion the reference frames ``idx`` (future
    frames, the next one first) come from; the robot is at ``qpos`` / ``qvel``."""
    k = Kin(robot, qpos)
    a = robot.anchor_index
    Ra, pa = k.R[a], k.pos[a]
    Rroot = _mat(qpos[3:7])
    default = np.asarray(robot.default_joint_pos)
    nxt = idx[0]
    ref_p, ref_q = clip.body_pos[nxt], clip.body_quat[nxt]
    Rref_a = _mat(ref_q[a])
    turn = _rz(_yaw(Ra) - _yaw(Rref_a))
    origin = np.array([pa[0], pa[1], ref_p[a, 2]])
    ref_rel = origin + (ref_p - ref_p[a]) @ turn.T
    ori = []
    for i in idx:
        rel = Ra.T @ _mat(clip.body_quat[i, a])
        ori.append(np.concatenate([rel[:, 0], rel[:, 1]]))
    return {
        "base_ang_vel": qvel[3:6],
        "projected_gravity": Rroot.T @ np.array([0.0, 0.0, -1.0]),
        "joint_pos": qpos[robot.qpos_adr] - default,
        "joint_vel": qvel[robot.qvel_adr],
        "last_action": np.asarray(last_action, np.float64),
        "base_lin_vel": Rroot.T @ qvel[0:3],
        "body_pos": ((k.pos - pa) @ Ra).reshape(-1),
        "body_pos_err": ((ref_rel - k.pos) @ Ra).reshape(-1),
        "foot_contact": (k.sphere_z.min(-1) < robot.physics.sphere_radius + 0.005).astype(np.float64),
        "ref_joint_pos": clip.joint_pos[idx] - default,
        "ref_joint_vel": clip.joint_vel[idx],
        "ref_anchor_ori": np.stack(ori),
        "ref_anchor_pos": (clip.body_pos[idx, a] - pa) @ Ra,
    }


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def toy():
    return robots.load("toy_a")


@pytest.fixture(scope="module")
def clips(toy):
    c0 = motion.from_qpos(toy, _qpos_clip(toy, L0, (0.0, 0.0), (0.02, -0.01), 0.05, 0.02), motion.FPS, "c0", "test")
    c1 = motion.from_qpos(toy, _qpos_clip(toy, L1, (1.0, 1.0), (-0.01, 0.0), -0.03, -0.015), motion.FPS, "c1",
                          "test")
    return c0, c1


@pytest.fixture(scope="module")
def setup(toy, clips):
    noise = env_mod.ObsNoise(projected_gravity=0.0, base_ang_vel=0.0, joint_pos=0.0, joint_vel=0.0)
    cfg = env_mod.EnvConfig(history=H, future_frames=F, future_dt=STRIDE * DT, randomize=False, joint_noise=0.0,
                            obs_noise=noise)
    env = env_mod.make_env(toy, cfg)
    bank = env_mod.make_bank(toy, list(clips))
    reset_at = jax.jit(env.reset_at)
    advance = jax.jit(env.advance)
    return env, bank, reset_at, advance


def _obs(env, state):
    return {k: np.asarray(v, np.float64) for k, v in env.observe(state).items()}


def _check(got: dict, want: dict, terms, step=None):
    for term in terms:
        g = got[term] if step is None else got[term][step]
        np.testing.assert_allclose(g, want[term], atol=ATOL, rtol=1e-5, err_msg=term)


# ----------------------------------------------------------------------------- future frames


@pytest.mark.parametrize("clip,frame,want", [
    (0, 0, [1, 3, 5]),
    (0, 4, [5, 7, 9]),
    (0, 8, [9, 11, 11]),  # clamped at clip 0's last frame, 11
    (0, 10, [11, 11, 11]),
    (0, 11, [11, 11, 11]),
    (1, 2, [3, 5, 7]),
    (1, 5, [6, 7, 7]),  # clip 1 has 8 frames: its last is 7
])
def test_future_frames_by_hand(setup, clip, frame, want):
    env, bank = setup[:2]
    got = env.future_frames(bank, jnp.int32(clip), jnp.int32(frame))
    assert np.asarray(got).tolist() == want


def test_future_stride_is_future_dt_over_the_control_period():
    assert env_mod.EnvConfig(future_dt=0.1).future_stride == 5
    assert env_mod.EnvConfig(future_dt=0.04).future_stride == 2


# ----------------------------------------------------------------------------- the observation at a reset


@pytest.fixture(scope="module")
def at_frame4(toy, clips, setup):
    """toy_a reset exactly onto clip 0, frame 4 (no joint noise): the observation and the hand values."""
    env, bank, reset_at, _ = setup
    c0 = clips[0]
    state = reset_at(bank, jnp.int32(0), jnp.int32(4), jax.random.key(0))
    want = expected(toy, c0, c0.qpos[4], _fd_qvel(toy, c0.qpos[4], c0.qpos[5]), [5, 7, 9], np.zeros(toy.num_joints))
    return _obs(env, state), want


PROP = ("base_ang_vel", "projected_gravity", "joint_pos", "joint_vel", "last_action")
PRIV = ("base_lin_vel", "body_pos", "body_pos_err", "foot_contact")
REF = ("ref_joint_pos", "ref_joint_vel", "ref_anchor_ori", "ref_anchor_pos")


@pytest.mark.parametrize("term", PROP)
def test_proprioception_at_a_known_state(at_frame4, term):
    got, want = at_frame4
    _check(got, want, [term], step=-1)


@pytest.mark.parametrize("term", PRIV)
def test_privileged_terms_at_a_known_state(at_frame4, term):
    got, want = at_frame4
    _check(got, want, [term], step=-1)


@pytest.mark.parametrize("term", REF)
def test_reference_terms_at_a_known_state(at_frame4, term):
    got, want = at_frame4
    _check(got, want, [term])


def test_the_hand_state_is_not_degenerate(at_frame4):
    """The values the tests above compare are far from zero (at least 100 times their tolerance),
    so a flipped sign shows: the root moves and turns, the reference is ahead of the robot, the roll
    lifts the left foot only."""
    _, want = at_frame4
    assert want["foot_contact"].tolist() == [0.0, 1.0]
    for term in ("base_ang_vel", "base_lin_vel", "body_pos_err", "joint_vel", "ref_anchor_pos",
                 "projected_gravity", "body_pos", "ref_joint_vel"):
        assert np.abs(want[term]).max() > 100 * ATOL, term
    assert np.abs(want["ref_anchor_ori"] - [1, 0, 0, 0, 1, 0]).max() > 0.05  # the reference turns away


def test_history_at_a_reset_is_the_first_observation_repeated(at_frame4):
    got, _ = at_frame4
    for term in PROP + PRIV:
        assert got[term].shape[0] == H
        for s in range(H - 1):
            np.testing.assert_array_equal(got[term][s], got[term][-1], err_msg=term)
    for term in REF:
        assert got[term].shape[0] == F


# ----------------------------------------------------------------------------- the clip's end


@pytest.mark.parametrize("clip,frame,idx", [(0, 9, [10, 11, 11]), (1, 6, [7, 7, 7])])
def test_reference_clamps_at_the_clips_last_frame(toy, clips, setup, clip, frame, idx):
    """Near its end a clip shows its own last frame again, never the next clip's first frames."""
    env, bank, reset_at, _ = setup
    m = clips[clip]
    state = reset_at(bank, jnp.int32(clip), jnp.int32(frame), jax.random.key(1))
    got = _obs(env, state)
    want = expected(toy, m, m.qpos[frame], _fd_qvel(toy, m.qpos[frame], m.qpos[frame + 1]), idx,
                    np.zeros(toy.num_joints))
    _check(got, want, REF)


# ----------------------------------------------------------------------------- history


def test_history_moves_oldest_first(toy, clips, setup):
    """Two steps taken by hand (``advance`` with the robot put at clip 0's frames 6, then 10): the
    history holds the reset observation, then the two new ones; the frame advances one a step and
    the reference follows it (frames 5 then 6: future frames 6, 8, 10 then 7, 9, 11)."""
    env, bank, reset_at, advance = setup
    c0 = clips[0]
    n = toy.num_joints
    a1 = np.linspace(-0.3, 0.3, n).astype(np.float32)
    a2 = np.linspace(0.2, -0.1, n).astype(np.float32)
    s0 = reset_at(bank, jnp.int32(0), jnp.int32(4), jax.random.key(0))
    data_a = reset_at(bank, jnp.int32(0), jnp.int32(6), jax.random.key(0)).data
    data_b = reset_at(bank, jnp.int32(0), jnp.int32(10), jax.random.key(0)).data
    s1, _ = advance(bank, s0, data_a, jnp.asarray(a1))
    s2, _ = advance(bank, s1, data_b, jnp.asarray(a2))
    assert int(s1.frame) == 5 and int(s2.frame) == 6 and int(s2.t) == 2
    o0 = expected(toy, c0, c0.qpos[4], _fd_qvel(toy, c0.qpos[4], c0.qpos[5]), [5, 7, 9], np.zeros(n))
    oa = expected(toy, c0, c0.qpos[6], _fd_qvel(toy, c0.qpos[6], c0.qpos[7]), [6, 8, 10], a1)
    ob = expected(toy, c0, c0.qpos[10], _fd_qvel(toy, c0.qpos[10], c0.qpos[11]), [7, 9, 11], a2)
    got = _obs(env, s2)
    for step, want in enumerate((o0, oa, ob)):
        _check(got, want, PROP + PRIV, step=step)
    _check(got, ob, REF)
    np.testing.assert_allclose(got["last_action"], np.stack([np.zeros(n), a1, a2]), atol=1e-7)
