"""Reward terms on a case worked on paper: two bodies, two joints (study.rl.rewards).

The case (body 1 is the anchor; positions in m, world frame):

    reference  body 0 at (1, 0, 1), body 1 at (0, 0, 1), both upright with no yaw
    robot      body 0 at (2, 4, 1), body 1 at (2, 3, 0.9), both turned 90 deg about z
               (heading +90 deg), body 0 also rolled by THETA about its own x axis

The reference seen from the robot's anchor (xy and heading of the robot anchor, heights of
the reference) puts body 1 at (2, 3, 1) and body 0 at (2, 3, 1) + Rz(90)(1, 0, 0) = (2, 4, 1).
Every expected value below is written out from that picture, not from the code.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from study.rl import rewards

THETA = 0.2  # rad, robot body 0's roll
S = math.sqrt(0.5)


def _qz(deg):
    h = math.radians(deg) / 2
    return [math.cos(h), 0.0, 0.0, math.sin(h)]


YAW90 = _qz(90.0)
# qz(90) * qx(THETA): the heading of +90 deg, then a roll about the body's own x axis
YAW90_ROLL = [S * math.cos(THETA / 2), S * math.sin(THETA / 2), S * math.sin(THETA / 2), S * math.cos(THETA / 2)]

REF = {
    "body_pos": [[1.0, 0.0, 1.0], [0.0, 0.0, 1.0]],
    "body_quat": [[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]],
    "body_lin_vel": [[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
    "body_ang_vel": [[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]],
}
ROBOT = {
    "body_pos": [[2.0, 4.0, 1.0], [2.0, 3.0, 0.9]],
    "body_quat": [YAW90_ROLL, YAW90],
    "body_lin_vel": [[0.5, 0.0, 0.0], [0.0, 2.0, 0.0]],
    "body_ang_vel": [[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]],
}
ANCHOR = 1
JOINT_POS = [0.1, -0.2]
REF_JOINT_POS = [0.3, 0.1]
ACTION = [0.5, -0.5]
LAST_ACTION = [0.2, 0.1]
LIMITS = [[-1.0, 1.0], [-0.5, 0.5]]

# distinct sigmas, so a kernel that reads another term's sigma is caught
CFG = rewards.RewardConfig(sigma_anchor_pos=4.0, sigma_anchor_ori=2.0, sigma_body_pos=0.3, sigma_body_ori=0.4,
                           sigma_body_lin_vel=1.5, sigma_body_ang_vel=3.0, sigma_joint_pos=0.5)

# The terms by hand (CFG's sigmas):
HAND = {
    # |(0,0,1) - (2,3,0.9)|^2 = 4 + 9 + 0.01
    "anchor_pos": math.exp(-13.01 / 4.0 ** 2),
    # upright vs heading 90 deg: a 90 deg rotation
    "anchor_ori": math.exp(-(math.pi / 2) ** 2 / 2.0 ** 2),
    # relative reference (2,4,1), (2,3,1) vs robot (2,4,1), (2,3,0.9): squared errors 0, 0.01
    "body_pos": math.exp(-(0.0 + 0.01) / 2 / 0.3 ** 2),
    # relative reference orientations: both heading 90 deg; robot body 0 rolled THETA, body 1 not
    "body_ori": math.exp(-(THETA ** 2 + 0.0) / 2 / 0.4 ** 2),
    # (1,0,0) - (0.5,0,0) -> 0.25; (0,0,0) - (0,2,0) -> 4
    "body_lin_vel": math.exp(-(0.25 + 4.0) / 2 / 1.5 ** 2),
    # (0,0,1) - (0,0,-1) -> 4; 0
    "body_ang_vel": math.exp(-(4.0 + 0.0) / 2 / 3.0 ** 2),
    # (0.1 - 0.3)^2 = 0.04, (-0.2 - 0.1)^2 = 0.09
    "joint_pos": math.exp(-(0.04 + 0.09) / 2 / 0.5 ** 2),
    # (0.5 - 0.2)^2 + (-0.5 - 0.1)^2
    "action_rate": 0.09 + 0.36,
}


def _compute(cfg=CFG, ref=REF, robot=ROBOT, joint_pos=JOINT_POS, joint_pos_abs=None, action=ACTION,
             last_action=LAST_ACTION, limits=LIMITS):
    arr = lambda d: {k: jnp.asarray(v, jnp.float32) for k, v in d.items()}  # noqa: E731
    joint_abs = joint_pos if joint_pos_abs is None else joint_pos_abs
    terms = rewards.compute(cfg, ref=arr(ref), robot_bodies=arr(robot), anchor_index=ANCHOR,
                            joint_pos=jnp.asarray(joint_pos, jnp.float32),
                            ref_joint_pos=jnp.asarray(REF_JOINT_POS, jnp.float32),
                            action=jnp.asarray(action, jnp.float32), last_action=jnp.asarray(last_action, jnp.float32),
                            joint_pos_abs=jnp.asarray(joint_abs, jnp.float32),
                            limits=jnp.asarray(limits, jnp.float32))
    return {k: float(v) for k, v in terms.items()}


@pytest.fixture(scope="module")
def terms():
    return _compute()


def test_every_term_is_computed(terms):
    assert set(terms) == set(rewards.TERMS)


@pytest.mark.parametrize("name", sorted(HAND))
def test_term_value_by_hand(terms, name):
    assert terms[name] == pytest.approx(HAND[name], rel=1e-5, abs=1e-7)


def test_tracking_terms_are_one_on_a_perfect_match():
    """The robot exactly on the reference (same poses and velocities, same joints): every tracking
    kernel is exp(0) = 1, and no action change costs nothing."""
    t = _compute(robot=REF, joint_pos=REF_JOINT_POS, action=LAST_ACTION)
    for k in ("anchor_pos", "anchor_ori", "body_pos", "body_ori", "body_lin_vel", "body_ang_vel", "joint_pos"):
        assert t[k] == pytest.approx(1.0, abs=1e-6), k
    assert t["action_rate"] == 0.0


def test_kernels_fall_as_the_error_grows():
    """Doubling every error lowers every tracking term (a kernel with the wrong sign would rise)."""
    far = {k: (np.asarray(ROBOT[k]) - np.asarray(REF[k])) * 2 + np.asarray(REF[k]) for k in
           ("body_pos", "body_lin_vel", "body_ang_vel")}
    far["body_quat"] = ROBOT["body_quat"]
    base, t = _compute(), _compute(robot=far, joint_pos=[-0.1, -0.5])
    for k in ("anchor_pos", "body_lin_vel", "body_ang_vel", "joint_pos"):
        assert t[k] < base[k] < 1.0, k


# ----------------------------------------------------------------------------- the joint-limit penalty


@pytest.mark.parametrize("joint_abs,want", [
    ([0.0, 0.0], 0.0),  # inside both ranges
    ([1.0, -0.5], 0.0),  # exactly on a bound: no cost
    ([1.3, 0.0], 0.3),  # joint 0 above its upper bound by 0.3
    ([0.0, -0.7], 0.2),  # joint 1 below its lower bound by 0.2
    ([-1.25, 0.0], 0.25),  # joint 0 below its lower bound
    ([0.0, 0.9], 0.4),  # joint 1 above its upper bound
    ([1.3, -0.7], 0.5),  # both at once: the excesses add
])
def test_joint_limit_penalty_both_bounds(joint_abs, want):
    assert _compute(joint_pos_abs=joint_abs)["joint_limit"] == pytest.approx(want, abs=1e-6)


def test_joint_limit_reads_the_absolute_angles():
    """The penalty is taken on ``joint_pos_abs``, whatever the tracked joint positions are."""
    t = _compute(joint_pos=[5.0, 5.0], joint_pos_abs=[0.0, 0.0])
    assert t["joint_limit"] == 0.0


# ----------------------------------------------------------------------------- the reference alignment


def test_relative_ref_bodies_with_a_known_heading_offset():
    """Reference anchor at (5, 5, 0.8) with heading 30 deg, robot anchor at (1, 2, 0.7) with heading
    120 deg: the reference is turned by the 90 deg between them about the robot anchor's xy, at the
    reference's heights. A body 1 m ahead (+x) of the reference anchor and 0.2 m above lands 1 m along
    +y of the robot anchor: (1, 3, 1.0); its orientation (heading 30 deg) becomes heading 120 deg."""
    ref_pos = jnp.asarray([[5.0, 5.0, 0.8], [6.0, 5.0, 1.0]], jnp.float32)
    ref_quat = jnp.asarray([_qz(30.0), _qz(30.0)], jnp.float32)
    anchor_pos = jnp.asarray([1.0, 2.0, 0.7], jnp.float32)
    anchor_quat = jnp.asarray(_qz(120.0), jnp.float32)
    pos, rot = rewards.relative_ref_bodies(ref_pos, ref_quat, ref_pos[0], ref_quat[0], anchor_pos, anchor_quat)
    np.testing.assert_allclose(np.asarray(pos), [[1.0, 2.0, 0.8], [1.0, 3.0, 1.0]], atol=1e-6)
    want = np.asarray([_qz(120.0), _qz(120.0)])
    got = np.asarray(rot)
    got = got * np.sign(np.sum(got * want, -1, keepdims=True))  # q and -q are one rotation
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_relative_ref_bodies_ignores_the_robot_anchor_tilt_and_height():
    """Only the robot anchor's xy and heading count: a pitched, lower robot anchor gives the same result."""
    ref_pos = jnp.asarray([[0.0, 0.0, 1.0], [0.0, 0.5, 1.2]], jnp.float32)
    ref_quat = jnp.asarray([_qz(0.0), _qz(0.0)], jnp.float32)
    h = math.radians(20.0) / 2
    pitched = jnp.asarray([math.cos(h), 0.0, math.sin(h), 0.0], jnp.float32)  # 20 deg pitch, heading 0
    pos, _ = rewards.relative_ref_bodies(ref_pos, ref_quat, ref_pos[0], ref_quat[0],
                                         jnp.asarray([3.0, 0.0, 0.4], jnp.float32), pitched)
    np.testing.assert_allclose(np.asarray(pos), [[3.0, 0.0, 1.0], [3.0, 0.5, 1.2]], atol=1e-6)


# ----------------------------------------------------------------------------- the total


def test_total_is_the_weighted_sum_by_hand():
    """Terms 1..9 in TERMS order under the default weights:
    0.5*1 + 0.5*2 + 3 + 4 + 5 + 6 + 7 - 0.1*8 - 10*9 = -64.3."""
    t = {k: float(i + 1) for i, k in enumerate(rewards.TERMS)}
    assert float(rewards.total(rewards.RewardConfig(), t)) == pytest.approx(-64.3, abs=1e-9)


def test_total_reads_each_terms_own_weight():
    """One weight changed at a time moves the total by exactly that term's value times the change."""
    t = {k: float(i + 1) for i, k in enumerate(rewards.TERMS)}
    base = float(rewards.total(rewards.RewardConfig(), t))
    for i, k in enumerate(rewards.TERMS):
        cfg = rewards.RewardConfig.from_dict({"weights": {k: rewards.RewardConfig().weights[k] + 1.0}})
        assert float(rewards.total(cfg, t)) == pytest.approx(base + (i + 1), abs=1e-9), k


def test_total_of_the_hand_case(terms):
    """The step reward of the hand case under CFG's default weights, from the hand values."""
    w = {"anchor_pos": 0.5, "anchor_ori": 0.5, "body_pos": 1.0, "body_ori": 1.0, "body_lin_vel": 1.0,
         "body_ang_vel": 1.0, "joint_pos": 1.0, "action_rate": -0.1, "joint_limit": -10.0}
    hand = dict(HAND, joint_limit=0.0)  # JOINT_POS is inside LIMITS
    want = sum(w[k] * hand[k] for k in w)
    assert float(rewards.total(CFG, terms)) == pytest.approx(want, rel=1e-5)


def test_default_weights_and_sigmas_are_the_papers():
    """The numbers every training reward is made of, written out: a changed default changes the study."""
    cfg = rewards.RewardConfig()
    assert cfg.weights == {"anchor_pos": 0.5, "anchor_ori": 0.5, "body_pos": 1.0, "body_ori": 1.0,
                           "body_lin_vel": 1.0, "body_ang_vel": 1.0, "joint_pos": 1.0, "action_rate": -0.1,
                           "joint_limit": -10.0}
    assert (cfg.sigma_anchor_pos, cfg.sigma_anchor_ori, cfg.sigma_body_pos, cfg.sigma_body_ori,
            cfg.sigma_body_lin_vel, cfg.sigma_body_ang_vel, cfg.sigma_joint_pos) == (0.3, 0.4, 0.3, 0.4, 1.0, 3.14, 0.5)
