"""Which clips training starts its episodes on (study.rl.train): the sampling distribution from
the per-clip failure EMA and the data-fraction mask, exactly; the EMA update of one training
iteration; and, through the environment's own reset, a masked clip is never drawn and every
clip is drawn at its probability, at a phase that is never its last frame."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from study.motions import motion
from study.rl import env as env_mod, metrics, ppo, train
from study.rl.cell import NetConfig
from study.robots import model as robots


def _probs(fail, weight):
    return np.asarray(train._clip_probs(jnp.asarray(fail, jnp.float32), jnp.asarray(weight, jnp.float32)))


# ----------------------------------------------------------------------------- the distribution


def test_clip_probs_by_hand():
    """p_c proportional to w_c (fail_c + 0.2): fails (0, 0.3, 0.8, 0.5) with clip 2 masked out give
    (0.2, 0.5, 0, 0.7) / 1.4."""
    np.testing.assert_allclose(_probs([0.0, 0.3, 0.8, 0.5], [1, 1, 0, 1]), [1 / 7, 5 / 14, 0.0, 0.5], rtol=1e-6)


def test_clip_probs_uniform_before_any_failure():
    np.testing.assert_allclose(_probs([0, 0, 0, 0], [1, 1, 1, 1]), [0.25] * 4, rtol=1e-6)
    np.testing.assert_allclose(_probs([0, 0, 0, 0], [0, 1, 1, 0]), [0, 0.5, 0.5, 0], rtol=1e-6)


def test_clip_probs_floor_keeps_solved_clips_in_play():
    """A clip that never fails keeps the 0.2 floor: against one that always fails, 0.2 : 1.2."""
    np.testing.assert_allclose(_probs([0.0, 1.0], [1, 1]), [1 / 7, 6 / 7], rtol=1e-6)


def test_masked_clip_gets_nothing_however_often_it_fails():
    np.testing.assert_allclose(_probs([0.0, 1.0, 0.0], [1, 0, 1]), [0.5, 0.0, 0.5], rtol=1e-6)


def test_clip_weights_keep_the_fraction():
    """ceil(fraction * C) clips kept (at least one), each kept clip weight 1, the rest 0."""
    for n, frac, kept in ((8, 0.25, 2), (8, 0.5, 4), (10, 0.25, 3), (3, 0.1, 1), (5, 1.0, 5)):
        w = train.clip_weights(n, frac)
        assert set(w.tolist()) <= {0.0, 1.0} and w.sum() == kept, (n, frac)


# ----------------------------------------------------------------------------- sampling through reset


LENGTHS = (6, 4, 8, 5)
MASKED = 2


@pytest.fixture(scope="module")
def resets():
    """2000 environments reset (Env.reset, vmapped) under the distribution of fails (0.3, 0.8, 0.9, 0)
    with clip 2 masked out: probabilities (0.5, 1.0, 0, 0.2) / 1.7."""
    toy = robots.load("toy_a")
    clips = [motion.from_qpos(toy, np.tile(toy.default_qpos, (n, 1)), motion.FPS, f"c{i}", "test")
             for i, n in enumerate(LENGTHS)]
    env = env_mod.make_env(toy, env_mod.EnvConfig(history=1, future_frames=1, randomize=False))
    bank = env_mod.make_bank(toy, clips)
    weight = np.ones(len(LENGTHS))
    weight[MASKED] = 0
    probs = train._clip_probs(jnp.asarray([0.3, 0.8, 0.9, 0.0]), jnp.asarray(weight, jnp.float32))
    draw = jax.jit(jax.vmap(lambda k: env.reset(bank, k, probs)))
    s = draw(jax.random.split(jax.random.key(0), 2000))
    return np.asarray(s.clip), np.asarray(s.frame), np.asarray(probs)


def test_a_masked_clip_is_never_drawn(resets):
    clip, _, probs = resets
    assert probs[MASKED] == 0.0
    assert not (clip == MASKED).any()


def test_clips_are_drawn_at_their_probabilities(resets):
    clip, _, probs = resets
    n = len(clip)
    np.testing.assert_allclose(probs, np.array([0.5, 1.0, 0.0, 0.2]) / 1.7, rtol=1e-6)
    for c, p in enumerate(probs):
        k = (clip == c).sum()
        assert abs(k - n * p) <= 5 * np.sqrt(n * p * (1 - p)) + 1e-9, (c, k, n * p)


def test_the_phase_is_uniform_over_all_frames_but_the_last(resets):
    """A reset starts at frame 0 .. length - 2 (the last frame leaves no step to take), each alike."""
    clip, frame, _ = resets
    for c, length in enumerate(LENGTHS):
        f = frame[clip == c]
        if c == MASKED:
            continue
        assert set(f.tolist()) == set(range(length - 1)), c
        counts = np.bincount(f, minlength=length - 1)
        p = 1 / (length - 1)
        assert np.all(np.abs(counts - len(f) * p) <= 5 * np.sqrt(len(f) * p * (1 - p))), (c, counts)


# ----------------------------------------------------------------------------- the failure EMA


@pytest.mark.slow
def test_failure_ema_over_two_iterations():
    """Three clips: 0 always fails (its reference bodies are 1 m above the pose it resets to), 1 is
    the same but masked out by the data-fraction weights, 2 is a 3-frame standing clip whose episodes
    all end at its last frame within the 2-step rollout without failing. The EMA
    fail <- 0.9 fail + 0.1 rate (rate: failures over ended episodes, per clip) is then
    (0.1, 0, 0) after one iteration and (0.19, 0, 0) after two: the masked clip is never played,
    the clip that only ends by truncation counts no failure."""
    toy = robots.load("toy_a")
    stand = motion.from_qpos(toy, np.tile(toy.default_qpos, (12, 1)), motion.FPS, "stand", "test")
    up = dataclasses.replace(stand, name="up", body_pos=stand.body_pos + np.array([0.0, 0.0, 1.0]))
    short = motion.from_qpos(toy, np.tile(toy.default_qpos, (3, 1)), motion.FPS, "short", "test")
    term = metrics.Termination(root_height=0.25, root_tilt=3.0, body_height=0.3, tilt="geodesic")
    cell = train.Cell(source="toy_a", target="toy_a", num_envs=8, iterations=2,
                      ppo=ppo.PPOConfig(num_steps=2, epochs=1, minibatches=1), net=NetConfig(hidden=(8, 8)),
                      env=env_mod.EnvConfig(history=1, future_frames=1, randomize=False, termination=term))
    g = train.make_group([cell], motions=[up, up, short])
    state = g.init(g.keys, g.masks, jnp.asarray([[1.0, 0.0, 1.0]]), g.hp)
    np.testing.assert_array_equal(np.asarray(state.clip_fail), [[0.0, 0.0, 0.0]])
    state, m1 = g.step(state)
    np.testing.assert_allclose(np.asarray(state.clip_fail), [[0.1, 0.0, 0.0]], atol=1e-6)
    state, m2 = g.step(state)
    np.testing.assert_allclose(np.asarray(state.clip_fail), [[0.19, 0.0, 0.0]], atol=1e-6)
    assert 0.0 < float(m1["fail_frac"][0]) < 1.0  # both clip 0 (failures) and clip 2 (truncations) ended
