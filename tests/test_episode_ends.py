"""How an episode ends (study.rl.env.Env.step): failure terminates, the time limit and the clip's
end truncate, an ended episode is reset in place, and info['final_obs'] is the observation before
that reset (what PPO bootstraps a truncated episode from).

One environment and one compiled step serve every test: toy_a, 3 steps of history, a time limit
of 5 steps (0.1 s), no randomization, no noise, and a failure test written out here (not the
default, which is being changed): root height 0.25 m, body height 0.3 m, root angle 3 rad.
Resets draw clip 0 only. The clips:

  0 "stand"  40 frames of the standing pose (never fails, never ends in 5 steps)
  1 "short"  4 frames, the joints moving (its end comes after 3 steps)
  2 "lift"   20 frames of the standing pose whose *reference* bodies are 0.5 m higher from frame
             7 on (the robot starts on the ground, so reaching frame 7 fails the height tests)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from study.motions import motion
from study.rl import env as env_mod, metrics
from study.robots import model as robots

H, MAX_STEPS, LIFT_FROM = 3, 5, 7
TERM = metrics.Termination(root_height=0.25, root_tilt=3.0, body_height=0.3, tilt="geodesic")
PROBS = jnp.asarray([1.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def toy():
    return robots.load("toy_a")


@pytest.fixture(scope="module")
def clips(toy):
    stand = motion.from_qpos(toy, np.tile(toy.default_qpos, (40, 1)), motion.FPS, "stand", "test")
    q = np.tile(toy.default_qpos, (4, 1))
    q[:, toy.qpos_adr] += 0.03 * np.arange(4)[:, None] * np.sin(np.arange(toy.num_joints))[None]
    short = motion.from_qpos(toy, q, motion.FPS, "short", "test")
    base = motion.from_qpos(toy, np.tile(toy.default_qpos, (20, 1)), motion.FPS, "lift", "test")
    body_pos = base.body_pos.copy()
    body_pos[LIFT_FROM:, :, 2] += 0.5
    lift = dataclasses.replace(base, body_pos=body_pos)  # the reference only: resets use its qpos
    return stand, short, lift


@pytest.fixture(scope="module")
def setup(toy, clips):
    noise = env_mod.ObsNoise(projected_gravity=0.0, base_ang_vel=0.0, joint_pos=0.0, joint_vel=0.0)
    cfg = env_mod.EnvConfig(history=H, future_frames=2, future_dt=0.02, episode_s=MAX_STEPS * 0.02,
                            randomize=False, joint_noise=0.0, obs_noise=noise, termination=TERM)
    env = env_mod.make_env(toy, cfg)
    assert env.max_episode_steps == MAX_STEPS
    bank = env_mod.make_bank(toy, list(clips))
    return env, bank, jax.jit(env.reset_at), jax.jit(env.step)


def _run(setup, clip, frame, n, actions=None):
    """Reset at (clip, frame), take n steps; returns the states before each step and the outputs."""
    env, bank, reset_at, step = setup
    state = reset_at(bank, jnp.int32(clip), jnp.int32(frame), jax.random.key(3))
    states, outs = [], []
    for i in range(n):
        a = jnp.zeros(env.n) if actions is None else jnp.asarray(actions[i], jnp.float32)
        states.append(state)
        state, reward, done, trunc, info = step(bank, state, a, PROBS)
        outs.append({"reward": float(reward), "done": bool(done), "truncated": bool(trunc),
                     "failed": bool(info["failed"]), "clip": int(info["clip"]),
                     "length": int(info["episode_length"]), "info": info, "state": state})
    return states, outs


def _flags(outs):
    return [(o["done"], o["truncated"], o["failed"]) for o in outs]


# ----------------------------------------------------------------------------- the three ways to end


def test_time_limit_truncates(setup):
    _, outs = _run(setup, 0, 0, MAX_STEPS)
    assert _flags(outs) == [(False, False, False)] * (MAX_STEPS - 1) + [(True, True, False)]
    assert [o["length"] for o in outs] == [1, 2, 3, 4, 5]
    assert all(np.isfinite(o["reward"]) for o in outs)


def test_clip_end_truncates(setup):
    """Clip 1 has 4 frames: from frame 0 the third step reaches its last frame (3), before the time limit."""
    _, outs = _run(setup, 1, 0, 3)
    assert _flags(outs) == [(False, False, False), (False, False, False), (True, True, False)]
    assert outs[-1]["length"] == 3


def test_failure_terminates(setup):
    """From frame 4 of clip 2 the third step reaches frame 7, where the reference is 0.5 m up."""
    _, outs = _run(setup, 2, 4, 3)
    assert _flags(outs) == [(False, False, False), (False, False, False), (True, False, True)]


def test_failure_on_the_time_limit_step_is_a_termination(setup):
    """From frame 2 the fifth step both reaches the time limit and fails: terminated, not truncated."""
    _, outs = _run(setup, 2, 2, MAX_STEPS)
    assert _flags(outs) == [(False, False, False)] * (MAX_STEPS - 1) + [(True, False, True)]


def test_failure_is_the_terminations_thresholds():
    """The failure test the environment applies, on the thresholds given: strict '>' on each."""
    z = np.zeros(3)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    up = lambda dz: np.array([0.0, 0.0, dz])  # noqa: E731
    fail = lambda ref, robot, bz: bool(metrics.failure(ref, robot, q, q, np.array([bz]), np.zeros(1), TERM))  # noqa: E731
    assert not fail(up(0.25), z, 0.0) and fail(up(0.26), z, 0.0)  # root height
    assert not fail(z, z, 0.3) and fail(z, z, 0.31)  # a body's height


# ----------------------------------------------------------------------------- the reset


def test_an_ended_episode_is_reset_in_place(setup, clips):
    env, bank = setup[:2]
    _, outs = _run(setup, 1, 0, 3, actions=[np.full(env.n, 0.1)] * 3)
    new = outs[-1]["state"]
    assert outs[-1]["clip"] == 1  # info names the clip that ended
    assert int(new.clip) == 0  # the fresh episode drew clip 0 (PROBS)
    assert int(new.t) == 0 and 0 <= int(new.frame) <= len(clips[0].joint_pos) - 2
    np.testing.assert_array_equal(np.asarray(new.last_action), 0.0)
    for k, v in new.hist.items():  # a fresh history: the first observation, H times
        assert v.shape[0] == H
        np.testing.assert_array_equal(np.asarray(v[0]), np.asarray(v[-1]), err_msg=k)
    # a step that did not end keeps its episode going
    assert int(outs[0]["state"].clip) == 1 and int(outs[0]["state"].t) == 1


def test_final_obs_is_the_observation_before_the_reset(toy, setup, clips):
    """At the clip's end (3 steps of clip 1 with actions a1, a2, a3) final_obs is the episode's last
    observation: its action history is a1, a2, a3 (oldest first), its older history entries are those
    of the step before, and its reference is clip 1's last frame. The reset state's is not."""
    env = setup[0]
    acts = [np.full(env.n, 0.1 * (i + 1), np.float32) for i in range(3)]
    states, outs = _run(setup, 1, 0, 3, actions=acts)
    final = {k: np.asarray(v) for k, v in outs[-1]["info"]["final_obs"].items()}
    np.testing.assert_allclose(final["last_action"], np.stack(acts), atol=1e-7)
    before = states[-1]  # the state the last step started from
    for k, v in before.hist.items():
        np.testing.assert_array_equal(final[k][:-1], np.asarray(v)[1:], err_msg=k)
    default = np.asarray(toy.default_joint_pos)
    short = clips[1]
    np.testing.assert_allclose(final["ref_joint_pos"], short.joint_pos[[3, 3]] - default, atol=1e-6)
    np.testing.assert_allclose(final["ref_joint_vel"], short.joint_vel[[3, 3]], atol=1e-5)
    # the state after the reset observes clip 0 from a standing start
    fresh = {k: np.asarray(v) for k, v in env.observe(outs[-1]["state"]).items()}
    np.testing.assert_array_equal(fresh["last_action"], 0.0)
    np.testing.assert_allclose(fresh["ref_joint_pos"], clips[0].joint_pos[[0, 0]] - default, atol=1e-6)
    assert np.abs(final["ref_joint_pos"] - fresh["ref_joint_pos"]).max() > 0.05


def test_final_obs_of_a_step_that_did_not_end_is_the_next_observation(setup):
    env = setup[0]
    _, outs = _run(setup, 0, 0, 1, actions=[np.full(env.n, 0.05)])
    final = outs[0]["info"]["final_obs"]
    nxt = env.observe(outs[0]["state"])
    for k in final:
        np.testing.assert_array_equal(np.asarray(final[k]), np.asarray(nxt[k]), err_msg=k)
