"""The environment and the compiled training step: shapes, no NaN, determinism, one compile,
NaN isolation between vmapped cells, a tiny run that must learn, checkpoint round trip."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from study import checkpoint, env as env_mod, nets, peft, ppo, robots, synthetic, train

SMALL_PPO = ppo.PPOConfig(num_steps=8, epochs=2, minibatches=2)
SMALL_NET = train.NetConfig(hidden=(32, 32), d_model=32, n_layers=1, n_heads=2, enc_hidden=(32,))


def _cell(**kw):
    base = dict(source="toy_a", target="toy_a", num_envs=8, iterations=3, ppo=SMALL_PPO, net=SMALL_NET,
                env=env_mod.EnvConfig(history=2))
    base.update(kw)
    return train.Cell(**base)


@pytest.fixture(scope="module")
def toy_motions():
    r = robots.load("toy_a")
    return [synthetic.synthesize(r, "stand", 2.0, 0), synthetic.synthesize(r, "squat", 2.0, 0)]


@pytest.fixture(scope="module")
def group2(toy_motions):
    """Two seeds of one cell as one vmapped program (compiled once for the module)."""
    return train.make_group([_cell(seed=0), _cell(seed=1)], motions=toy_motions)


# --------------------------------------------------------------------------- environment, every robot


@pytest.mark.shared
@pytest.mark.slow
@pytest.mark.parametrize("name", ["g1", "h1", "oli", "luna", "t1", "toy_b"])
def test_env_every_robot_random_actions(name):
    """reset and step jit, observation shapes as declared, finite over 100 steps of random actions."""
    _env_random_rollout(name)


def test_env_toy_random_actions():
    _env_random_rollout("toy_a")


def _env_random_rollout(name, steps=100):
    r = robots.load(name)
    m = synthetic.synthesize(r, "squat", 2.0, 0)
    env = env_mod.make_env(r, env_mod.EnvConfig(history=2))
    bank = env_mod.make_bank(r, [m])
    probs = jnp.ones(1)
    keys = jax.random.split(jax.random.key(0), 2)
    state = jax.vmap(lambda k: env.reset(bank, k, probs))(keys)
    sizes = env.term_sizes()
    for k, v in env.observe(state).items():
        assert v.shape == (2, env.steps, sizes[k]), (k, v.shape)

    @jax.jit
    def roll(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (2, r.num_joints), minval=-1.0, maxval=1.0)
            s, rew, done, trunc, info = jax.vmap(env.step, in_axes=(None, 0, 0, None))(bank, s, a, probs)
            return s, (rew, done, info["terms"])
        return jax.lax.scan(body, state, jax.random.split(key, steps))

    state, (rew, done, terms) = roll(state, jax.random.key(1))
    assert rew.shape == (steps, 2)
    assert np.isfinite(np.asarray(rew)).all()
    assert np.isfinite(np.asarray(state.data.qpos)).all()
    for k, v in terms.items():
        assert np.isfinite(np.asarray(v)).all(), k
    for k, v in env.observe(state).items():
        assert np.isfinite(np.asarray(v)).all(), k


# --------------------------------------------------------------------------- backbones on the env's shapes


@pytest.mark.parametrize("backbone", ["mlp", "transformer", "sonic"])
def test_backbones_on_env_observations(backbone, toy_motions):
    """Every backbone consumes the source-layout observation the trainer builds (jit, shapes, finite)."""
    cell = _cell(backbone=backbone)
    prog = train.make_train(cell, motions=toy_motions)
    spec = prog.net_spec
    params = nets.init(jax.random.key(0), spec)
    env = prog.env
    state = env.reset(prog.bank, jax.random.key(1), jnp.ones(prog.n_clips) / prog.n_clips)
    hist = env.observe(state)
    norm = ppo.norm_init({"prop": (spec.steps, spec.prop_dim), "ref": (spec.steps, spec.ref_dim),
                          "priv": (spec.steps, spec.priv_dim)})
    trainable = {"net": params, "log_std": jnp.zeros(spec.action_dim)}
    masks = peft.masks(cell.peft_spec)
    a = jax.jit(prog.act)(trainable, {}, norm, masks, hist)
    assert a.shape == (robots.load("toy_a").num_joints,)
    assert np.isfinite(np.asarray(a)).all()


# --------------------------------------------------------------------------- the training step


def _run(group, n):
    state = group.init(group.keys, group.masks, group.clip_weight)
    out = []
    for _ in range(n):
        state, m = group.step(state)
        out.append(jax.device_get(m))
    return state, out


def test_step_shapes_and_one_compilation(group2):
    state, ms = _run(group2, 3)
    assert state.iteration.shape == (2,)
    assert np.all(np.asarray(state.iteration) == 3)
    for m in ms:
        for k, v in m.items():
            assert v.shape == (2,), k
            assert np.isfinite(v).all(), k
    # The jitted step compiled once: dtypes and weak types of the state are stable across iterations.
    assert group2.step._cache_size() == 1
    # "lr" is the mean rate the minibatch steps used (inside the adaptive bounds); "lr_last" is the carried one.
    np.testing.assert_array_equal(ms[-1]["lr_last"], np.asarray(state.lr))
    lo, hi = np.asarray(state.hp["lr_min"]), np.asarray(state.hp["lr_max"])
    for m in ms:
        assert np.all((m["lr"] >= lo * (1 - 1e-6)) & (m["lr"] <= hi * (1 + 1e-6)))


def test_same_seed_same_metrics(group2):
    _, a = _run(group2, 2)
    _, b = _run(group2, 2)
    for ma, mb in zip(a, b):
        for k in ma:
            np.testing.assert_array_equal(ma[k], mb[k], err_msg=k)
    # Different seeds explore differently.
    assert a[-1]["reward_total"][0] != a[-1]["reward_total"][1]


def test_diverging_cell_is_stopped_and_isolated(group2):
    """A NaN in one member's parameters marks that member failed and leaves the other untouched."""
    state = group2.init(group2.keys, group2.masks, group2.clip_weight)
    clean, m_clean = group2.step(state)
    state = group2.init(group2.keys, group2.masks, group2.clip_weight)
    poisoned = state.replace(trainable=jax.tree.map(lambda x: x.at[1].set(jnp.nan), state.trainable))
    bad, m_bad = group2.step(poisoned)
    assert int(m_bad["status"][1]) == 1 and int(m_bad["status"][0]) == 0
    for k in ("reward_total", "value_loss", "kl"):
        np.testing.assert_allclose(np.asarray(m_bad[k])[0], np.asarray(m_clean[k])[0], rtol=1e-6, err_msg=k)
    # The stopped member keeps its (poisoned) parameters instead of updating them further.
    leaf = jax.tree.leaves(bad.trainable)[0]
    assert np.isnan(np.asarray(leaf[1])).all()


def test_checkpoint_round_trip_and_resume(group2, tmp_path):
    out = train.train_group(group2, tmp_path / "run", iterations=2, ckpt_every=1)
    assert out["finished"] and out["iteration"] == 2
    ck = checkpoint.latest(tmp_path / "run")
    like = jax.device_get(train.learner_tree(out["state"]))
    tree, cfg, it, _ = checkpoint.load(ck, like=like)
    assert it == 2
    for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(like)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    restored = train.restore_learner(group2.init(group2.keys, group2.masks, group2.clip_weight), tree)
    assert int(restored.iteration[0]) == 2
    # Resuming continues from iteration 2 and keeps the earlier curve rows exactly once.
    more = train.train_group(group2, tmp_path / "run", iterations=3, ckpt_every=1)
    its = [(r["member"], r["iteration"]) for r in more["curves"]]
    assert sorted(its) == sorted({(k, i) for k in (0, 1) for i in (1, 2, 3)})
    # The policy file loads back into a transfer cell's source.
    pol, pcfg, _, _ = checkpoint.load(more["policies"][0])
    assert pcfg["robot"] == "toy_a" and set(pol) >= {"net", "log_std", "norm"}


def test_data_fraction_masks_are_deterministic():
    w = train.clip_weights(8, 0.25)
    assert w.sum() == 2
    np.testing.assert_array_equal(w, train.clip_weights(8, 0.25))
    assert train.clip_weights(8, 1.0).sum() == 8
    assert train.clip_weights(3, 0.25).sum() == 1  # at least one clip


def test_unknown_cell_field_lists_valid_ones():
    with pytest.raises(ValueError, match="valid"):
        train.Cell.from_dict({"sourse": "g1"})
    with pytest.raises(ValueError, match="source_ckpt"):
        train.Cell(method="lora")


# --------------------------------------------------------------------------- a tiny run that must learn


@pytest.mark.slow
def test_tiny_run_learns():
    """A slow arm swing on the toy robot, from a very noisy initial policy (std 1): within 40
    iterations the tracking reward rises clearly and the policy narrows its action noise.

    (Learning to balance needs millions of samples; what a CPU run can show in a minute is
    the policy learning to track the arms and to stop the noise that topples it.)"""
    r = robots.load("toy_a")
    clip = [synthetic.synthesize(r, "arm_swing", 4.0, 0)]
    cell = train.Cell(source="toy_a", target="toy_a", num_envs=64, iterations=40, seed=0,
                      ppo=ppo.PPOConfig(num_steps=16, epochs=4, minibatches=2),
                      net=train.NetConfig(hidden=(64, 64), init_std=1.0),
                      env=env_mod.EnvConfig(history=1, randomize=False, episode_s=1.0))
    group = train.make_group([cell], motions=clip)
    _, ms = _run(group, cell.iterations)
    reward = np.array([m["reward_total"][0] for m in ms])
    joint = np.array([m["reward_joint_pos"][0] for m in ms])
    std = np.array([m["action_std"][0] for m in ms])
    assert reward[-5:].mean() > reward[:5].mean() + 0.8, reward
    assert joint[-5:].mean() > joint[:5].mean() + 0.03, joint
    assert std[-1] < 0.9 * std[0], std
