"""The reference bank: clips back to back (no padding), passed to the programs as data (their size
does not grow with the corpus), and the training-only observation noise."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from study.motions import synthetic
from study.rl import env as env_mod, train
from study.rl.cell import NetConfig
from study.rl import ppo
from study.robots import model as robots

SMALL_PPO = ppo.PPOConfig(num_steps=4, epochs=1, minibatches=1)
SMALL_NET = NetConfig(hidden=(16, 16), d_model=16, n_layers=1, n_heads=2, enc_hidden=(16,))


@pytest.fixture(scope="module")
def toy():
    return robots.load("toy_a")


def test_clips_are_stored_back_to_back(toy):
    a = synthetic.synthesize(toy, "stand", 1.0, 0).frames(0, 5)  # 5 frames at 50 Hz
    b = synthetic.synthesize(toy, "squat", 1.0, 0).frames(0, 15)
    bank = env_mod.make_bank(toy, [a, b])
    assert bank.joint_pos.shape[0] == a.num_frames + b.num_frames  # no padding to the longest
    assert bank.offset.tolist() == [0, a.num_frames] and bank.length.tolist() == [a.num_frames, b.num_frames]
    env = env_mod.make_env(toy, env_mod.EnvConfig(history=1, future_frames=3, future_dt=0.04))
    ref = env.ref_at(bank, 1, 7)
    np.testing.assert_allclose(ref["joint_pos"], b.joint_pos[7], atol=1e-6)
    np.testing.assert_allclose(ref["body_quat"], b.body_quat[7], atol=1e-6)
    np.testing.assert_allclose(ref["qpos"], b.qpos[7], atol=1e-6)
    # future frames of clip 0 clamp at its own last frame, never reading clip 1's rows
    assert env.future_frames(bank, 0, 1).tolist() == np.minimum([2, 4, 6], a.num_frames - 1).tolist() != [2, 4, 6]
    assert env.future_frames(bank, 1, 1).tolist() == [2, 4, 6]
    np_bank = jax.tree.map(np.asarray, bank)
    np.testing.assert_allclose(np_bank.body_pos[np_bank.clip_rows(1)], b.body_pos, atol=1e-6)


def _lowered_size(toy, seconds: float) -> int:
    """Characters of the lowered training step of a cell whose two clips last ``seconds`` each."""
    motions = [synthetic.synthesize(toy, "stand", seconds, 0), synthetic.synthesize(toy, "squat", seconds, 1)]
    cell = train.Cell(source="toy_a", target="toy_a", num_envs=2, iterations=1, ppo=SMALL_PPO, net=SMALL_NET,
                      env=env_mod.EnvConfig(history=1, future_frames=1))
    prog = train.make_train(cell, motions=motions)
    args = (jax.random.key(0), {}, jnp.ones(prog.n_clips), prog.hp, prog.bank)
    state = jax.eval_shape(prog.init, *args[:4], prog.maps, prog.bank, prog.source)
    return len(jax.jit(prog.step).lower(state, prog.bank).as_text())


def test_program_size_does_not_grow_with_the_corpus(toy):
    """A 20x longer corpus gives the same program: the bank is an argument, not a constant in it
    (a closed-over bank of 2 x 1000 frames would add megabytes of literal to the text)."""
    small, large = _lowered_size(toy, 1.0), _lowered_size(toy, 20.0)
    assert abs(large - small) < 0.001 * small, (small, large)


def test_observation_noise_in_training_steps_only(toy):
    """Env.step adds the uniform noise to the four proprioception terms, within their widths; the
    evaluation's path (Env.advance without a key) is the same with the noise on or off."""
    m = synthetic.synthesize(toy, "stand", 1.0, 0)
    bank = env_mod.make_bank(toy, [m])
    noise = env_mod.ObsNoise(projected_gravity=0.05, base_ang_vel=0.2, joint_pos=0.01, joint_vel=0.5)
    cfg = env_mod.EnvConfig(history=2, future_frames=1, randomize=False, joint_noise=0.0, obs_noise=noise)
    env = env_mod.make_env(toy, cfg)
    quiet = env_mod.make_env(toy, dataclasses.replace(cfg, obs_noise=env_mod.ObsNoise(0.0, 0.0, 0.0, 0.0)))
    state = env.reset_at(bank, 0, 0, jax.random.key(0))
    a = jnp.zeros(toy.num_joints)

    @jax.jit
    def both(state):
        stepped, *_ = env.step(bank, state, a, jnp.ones(1))
        data = env.physics(state, env.ctrl(a))
        clean, _ = env.advance(bank, state, data, a)
        quiet_clean, _ = quiet.advance(bank, state, data, a)
        return stepped.hist, clean.hist, quiet_clean.hist

    noisy, clean, quiet_clean = jax.device_get(both(state))
    for term in env_mod.NOISE_TERMS:
        d = noisy[term][-1] - clean[term][-1]
        w = getattr(noise, term)
        assert np.all(np.abs(d) <= w + 1e-6) and np.abs(d).max() > 0.1 * w, term
    for term in ("last_action", "body_pos", "base_lin_vel"):
        np.testing.assert_allclose(noisy[term][-1], clean[term][-1], atol=1e-6)
    for term in clean:
        np.testing.assert_array_equal(clean[term], quiet_clean[term])
    assert not env_mod.ObsNoise(0.0, 0.0, 0.0, 0.0).on and env_mod.EnvConfig().obs_noise.on  # on by default
    with pytest.raises(ValueError, match=r"env.obs_noise: unknown field\(s\) \['gravity'\]; valid"):
        env_mod.EnvConfig.from_dict({"obs_noise": {"gravity": 0.1}})
