"""The environment and the compiled training step: shapes, no NaN, determinism, one compile,
NaN isolation between vmapped cells, a tiny run that must learn, checkpoint round trip."""

from __future__ import annotations

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from study import schema as obs_mod
from study.motions import synthetic
from study.policy import nets, peft
from study.rl import checkpoint, env as env_mod, policy_file, ppo, train
from study.robots import model as robots
from study.rl import cell as cell_mod
from study.rl.cell import NetConfig

SMALL_PPO = ppo.PPOConfig(num_steps=8, epochs=2, minibatches=2)
SMALL_NET = NetConfig(hidden=(32, 32), d_model=32, n_layers=1, n_heads=2, enc_hidden=(32,))


def _cell(**kw):
    base = dict(source="toy_a", target="toy_a", num_envs=8, iterations=3, ppo=SMALL_PPO, net=SMALL_NET,
                env=env_mod.EnvConfig(history=2, future_frames=2))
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


def _real(name):
    return pytest.param(name, marks=pytest.mark.shared, id=name)


@pytest.mark.slow
@pytest.mark.parametrize("name", [_real(n) for n in ("g1", "h1", "oli", "luna", "t1")])
def test_env_every_robot_random_actions(name):
    """reset and step jit, observation shapes as declared, finite over 100 steps of random actions.
    (The toy robots' environments run in the training tests: toy_a's in every one below, group2's
    rollouts included, toy_b's in the transfer tests and the smoke sweep.)"""
    _env_random_rollout(name)


def _env_random_rollout(name, steps=100):
    r = robots.load(name)
    m = synthetic.synthesize(r, "squat", 2.0, 0)
    env = env_mod.make_env(r, env_mod.EnvConfig(history=2, future_frames=3))
    bank = env_mod.make_bank(r, [m])
    probs = jnp.ones(1)

    @jax.jit  # reset, observe and the rollout as one program: one compilation (eager MJX costs 20 s more)
    def run(keys, key):
        state = jax.vmap(lambda k: env.reset(bank, k, probs))(keys)
        first = env.observe(state)

        def body(s, k):
            a = jax.random.uniform(k, (2, r.num_joints), minval=-1.0, maxval=1.0)
            s, rew, done, trunc, info = jax.vmap(env.step, in_axes=(None, 0, 0, None))(bank, s, a, probs)
            return s, (rew, done, info["terms"])
        state, out = jax.lax.scan(body, state, jax.random.split(key, steps))
        return first, state, out, env.observe(state)

    first, state, (rew, done, terms), last = run(jax.random.split(jax.random.key(0), 2), jax.random.key(1))
    sizes = env.term_sizes()
    for k, v in first.items():
        t = env.future if k in obs_mod.REF_TERMS else env.steps
        assert v.shape == (2, t, sizes[k]), (k, v.shape)
    assert rew.shape == (steps, 2)
    assert np.isfinite(np.asarray(rew)).all()
    assert np.isfinite(np.asarray(state.data.qpos)).all()
    for k, v in terms.items():
        assert np.isfinite(np.asarray(v)).all(), k
    for k, v in last.items():
        assert np.isfinite(np.asarray(v)).all(), k


def test_action_rate_is_taken_in_the_policys_units():
    """A transfer's action-rate penalty is the change of its policy's own output (the source's
    action units), not of the target's: with the target's action scale halved, one step from rest
    with the source action a costs |a|^2 on the acting dims, where the target's units cost 4 |a|^2.
    (A scratch cell has no alignment map: its robot's own units.)"""
    from study import align

    src = robots.load("toy_a")
    tgt = dataclasses.replace(robots.load("toy_b"), action_scale=robots.load("toy_b").action_scale / 2)
    al = align.make(src, tgt, action_units="radians")  # the map that keeps radians (0.1 source units -> 0.2 here)
    # source dims the alignment only permutes onto one target joint (the hips' mixing left out)
    nz = np.abs(al.Phi_plus) > 0  # (N, T)
    plain = [int(al.pi[j]) for j in range(al.N) if al.pi[j] >= 0 and nz[j].sum() == 1
             and nz[:, al.pi[j]].sum() == 1 and al.Phi_plus[j, al.pi[j]] == 1.0]
    assert len(plain) >= 10
    a_src = np.zeros(al.T, np.float32)
    a_src[plain] = 0.1  # 0.1 source units on each
    a_tgt = jnp.asarray(a_src @ al.Phi_action_plus.T, jnp.float32)  # (N,) 0.2 target units on each image
    m = synthetic.synthesize(tgt, "stand", 2.0, 0)
    bank = env_mod.make_bank(tgt, [m])
    cfg = env_mod.EnvConfig(history=2, future_frames=2, randomize=False)
    env = env_mod.make_env(tgt, cfg, rate_map=al.Phi_action)
    state = jax.jit(env.reset)(bank, jax.random.key(0), jnp.ones(1))  # at rest: last action 0 (eager MJX: 20 s more)
    _, _, _, _, info = jax.jit(env.step)(bank, state, a_tgt, jnp.ones(1))
    n = len(plain)
    assert float(jnp.sum(a_tgt ** 2)) == pytest.approx(n * 0.2 ** 2, rel=1e-5)  # the target's units
    assert float(info["terms"]["action_rate"]) == pytest.approx(n * 0.1 ** 2, rel=1e-4)  # the policy's
    assert env_mod.make_env(tgt, cfg).rate_map is None
    # the map as data (what a training program passes: its members may differ in it) costs the same
    plain_env = env_mod.make_env(tgt, cfg)
    _, _, _, _, info2 = jax.jit(plain_env.step)(bank, state, a_tgt, jnp.ones(1), jnp.asarray(al.Phi_action))
    assert float(info2["terms"]["action_rate"]) == float(info["terms"]["action_rate"])


@pytest.mark.shared
def test_a_real_robot_does_not_train_on_the_stand_in_corpus(tmp_path, monkeypatch):
    """H1 without its retargeted clips while a motion corpus is present: an error naming the command
    that builds them, not a run on synthetic clips; without any corpus the synthetic one is the default."""
    from study import paths

    monkeypatch.setattr(paths, "RESULTS_DIR", tmp_path / "results")  # no retarget cache
    (tmp_path / "motions" / "train").mkdir(parents=True)
    h1 = robots.load("h1")
    with pytest.raises(ValueError, match="study motions retarget --source g1 --target h1"):
        train.load_motions(h1, "train", motions_dir=tmp_path / "motions")
    monkeypatch.setattr(paths, "motions_dir", lambda m=None: None)  # a fresh machine: no corpus at all
    assert all(m.source.startswith("synthetic:") for m in train.load_motions(h1, "train"))
    toy = train.load_motions(robots.load("toy_b"), "train", motions_dir=tmp_path / "motions")
    assert toy and all(m.source.startswith("synthetic:") for m in toy)  # the toy robots' corpus is synthetic


# --------------------------------------------------------------------------- backbones on the env's shapes


@pytest.mark.parametrize("backbone", ["mlp", "transformer", "sonic"])
def test_backbones_on_env_observations(backbone, toy_motions):
    """Every backbone consumes the source-layout observation the trainer builds (jit, shapes, finite)."""
    cell = _cell(backbone=backbone)
    prog = train.make_train(cell, motions=toy_motions)
    spec = prog.net_spec
    params = nets.init(jax.random.key(0), spec)
    env = prog.env
    reset_observe = jax.jit(lambda k: env.observe(env.reset(prog.bank, k, jnp.ones(prog.n_clips) / prog.n_clips)))
    o = reset_observe(jax.random.key(1))  # jitted: eager MJX costs 20 s more
    norm = ppo.norm_init({"prop": (spec.steps, spec.prop_dim), "ref": (spec.ref_steps, spec.ref_dim),
                          "priv": (spec.steps, spec.priv_dim)})
    net, frozen = peft.partition(params, cell.peft_spec)
    a = jax.jit(prog.act)({"net": net, "log_std": jnp.zeros(spec.action_dim)}, frozen, norm, o)
    assert a.shape == (robots.load("toy_a").num_joints,)
    assert np.isfinite(np.asarray(a)).all()


# --------------------------------------------------------------------------- the training step


def _run(group, n):
    state = group.initial_state()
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
    # scratch updates its observation normalizer
    assert np.all(np.asarray(state.norm["count"]) > 0)
    # The jitted step compiled once: dtypes and weak types of the state are stable across iterations.
    assert group2.step_fn._cache_size() == 1
    # "lr" is the mean rate the minibatch steps used (inside the adaptive bounds); "lr_last" is the carried one.
    np.testing.assert_array_equal(ms[-1]["lr_last"], np.asarray(ppo.actor_lr(state.opt_state)))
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
    state = group2.initial_state()
    clean, m_clean = group2.step(state)
    state = group2.initial_state()
    poisoned = state.replace(trainable=jax.tree.map(lambda x: x.at[1].set(jnp.nan), state.trainable))
    bad, m_bad = group2.step(poisoned)
    assert int(m_bad["status"][1]) == 1 and int(m_bad["status"][0]) == 0
    for k in ("reward_total", "value_loss", "kl"):
        np.testing.assert_allclose(np.asarray(m_bad[k])[0], np.asarray(m_clean[k])[0], rtol=1e-6, err_msg=k)
    # The stopped member keeps its (poisoned) parameters instead of updating them further.
    leaf = jax.tree.leaves(bad.trainable)[0]
    assert np.isnan(np.asarray(leaf[1])).all()


def test_finite_divergence_ends_the_cell_as_diverged(group2):
    """A KL above ppo.diverge_kl for diverge_iters iterations in a row stops that member (status 2);
    a value loss above diverge_value_loss stops it at once (status 3). Both are data of the program."""
    state = group2.initial_state()
    hp = dict(state.hp)
    hp["diverge_kl"] = jnp.asarray([1e9, -1.0])  # member 1: every KL counts as too large
    hp["diverge_iters"] = jnp.asarray([5.0, 2.0])
    s1, m1 = group2.step(state.replace(hp=hp))
    assert m1["status"].tolist() == [0, 0] and np.asarray(s1.bad_kl).tolist() == [0, 1]
    before = np.asarray(jax.tree.leaves(s1.trainable)[0][1])
    s2, m2 = group2.step(s1)
    assert m2["status"].tolist() == [0, 2] and train.STATUS[2] == "diverged: KL"
    np.testing.assert_array_equal(np.asarray(jax.tree.leaves(s2.trainable)[0][1]), before)  # kept, not updated
    state = group2.initial_state()  # the step donated the first state's buffers
    hp = dict(state.hp)
    hp["diverge_value_loss"] = jnp.asarray([-1.0, 1e9])
    _, m3 = group2.step(state.replace(hp=hp))
    assert m3["status"].tolist() == [3, 0]


def test_ppo_numbers_are_data_of_one_program(group2, toy_motions):
    """Cells that differ in learning rate, clip and entropy coefficient share one compiled program:
    the state their group builds runs in the program group2 compiled for two default cells."""
    a = _cell()
    b = _cell(ppo=SMALL_PPO.replace(clip=0.1, entropy_coef=0.0,
                                    pretrain=dataclasses.replace(SMALL_PPO.pretrain, lr=3e-4)))
    assert a.static_key() == b.static_key() == group2.cells[0].static_key()
    g = train.make_group([a, b], motions=toy_motions)
    state = g.initial_state()
    np.testing.assert_allclose(np.asarray(ppo.actor_lr(state.opt_state)), [1e-3, 3e-4], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(state.hp["clip"]), [0.2, 0.1], rtol=1e-6)
    _, m = group2.step(state)
    assert group2.step_fn._cache_size() == 1  # no second compilation for the other numbers
    np.testing.assert_allclose(np.asarray(m["lr"])[1] / np.asarray(m["lr"])[0], 0.3, rtol=0.5)
    assert _cell(ppo=SMALL_PPO.replace(num_steps=4)).static_key() != a.static_key()  # shapes stay static


def _trained_source(group2) -> dict:
    """Member 0 of group2 after one iteration, as a transfer cell's in-memory source policy."""
    state, _ = group2.step(group2.initial_state())
    return jax.device_get(train.policy_tree(jax.tree.map(lambda x: x[0], state)))


def test_aligned_and_unaligned_cells_are_one_program(group2):
    """The alignment is data: LoRA cells that differ only in align mode and action units share one
    program, and each member trains as the same cell in a group of its own does."""
    pol = _trained_source(group2)
    tgt = robots.load("toy_b")
    motions = [synthetic.synthesize(tgt, "stand", 2.0, 0), synthetic.synthesize(tgt, "squat", 2.0, 0)]
    kw = dict(target="toy_b", method="lora", source_ckpt="(in memory)", rank=4, critic_rank=4, max_rank=4, alpha=8.0)
    cells = [_cell(**kw), _cell(align="none", **kw), _cell(action_units="radians", **kw)]
    assert len({c.static_key() for c in cells}) == 1
    g = train.make_group(cells, motions=motions, source_policy=pol)
    maps = jax.device_get(g.maps)
    assert not np.array_equal(maps["phi"][0], maps["phi"][1])  # the modes' maps differ, as data
    # (toy_a and toy_b have equal action scales: the radian-preserving map equals the paper's here)
    _, m = g.step(g.initial_state())
    for k, c in enumerate(cells):
        alone = train.make_group([c], motions=motions, source_policy=pol)
        _, m1 = alone.step(alone.initial_state())
        for name in ("reward_total", "reward_action_rate", "value_loss", "kl"):
            np.testing.assert_allclose(np.asarray(m[name])[k], np.asarray(m1[name])[0], rtol=2e-5, atol=1e-7,
                                       err_msg=f"{c.align}/{c.action_units}: {name}")


def test_the_source_policy_is_data_of_init_not_a_constant(group2, toy_motions):
    """A transfer cell's init takes the pretrained source as an argument: its program is the same text
    for two sources of one shape (a constant source made an H1 LoRA init 9.6 MB of compiled cache), and
    the state it builds holds that source's numbers."""
    pol = _trained_source(group2)
    other = jax.tree.map(lambda x: x + 0.5 if np.issubdtype(np.asarray(x).dtype, np.floating) else x, pol)
    cell = _cell(method="lora", source_ckpt="(in memory)", rank=4, critic_rank=4, max_rank=4, alpha=8.0)
    texts = []
    for p in (pol, other):
        g = train.make_group([cell], motions=toy_motions, source_policy=p)
        texts.append(g.init_fn.lower(g.keys, g.masks, g.clip_weight, g.hp, g.maps, g.bank, g.program.source).as_text())
        st = g.initial_state()
        np.testing.assert_array_equal(np.asarray(st.trainable["log_std"][0]), np.asarray(p["log_std"]))
        np.testing.assert_array_equal(np.asarray(st.norm["mean"]["prop"][0]), np.asarray(p["norm"]["mean"]["prop"]))
    assert texts[0] == texts[1]


def test_adaptation_phase_settings_and_frozen_normalizer(group2, toy_motions, tmp_path):
    """A transfer cell trains with the adaptation rates (actor 5e-5, critic 1e-3, clip 0.1); a PEFT
    cell keeps the source's observation normalizer (full fine-tuning updates it, as scratch does:
    test_step_shapes_and_one_compilation)."""
    pol = _trained_source(group2)
    assert float(pol["norm"]["count"]) > 0  # a normalizer that has seen data
    cell = _cell(method="lora", source_ckpt="(in memory)", rank=4, critic_rank=4, max_rank=4, alpha=8.0)
    assert cell.phase == "adapt"
    g = train.make_group([cell], motions=toy_motions, source_policy=pol)
    # its action-rate penalty is taken in the source's action units (test_action_rate_is_taken_in_the_policys_units)
    # (the map is data: the cell's alignment maps in the state, phi_action the penalty's)
    np.testing.assert_array_equal(np.asarray(g.maps["phi_action"][0]), g.program.alignment.Phi_action)
    assert policy_file.config(cell)["task_version"] == cell_mod.TASK_VERSIONS["adapt"]
    st = g.initial_state()
    assert float(ppo.actor_lr(st.opt_state)[0]) == pytest.approx(5e-5)
    assert float(ppo.critic_lr(st.opt_state)[0]) == pytest.approx(1e-3)
    assert float(st.hp["max_grad_norm"][0]) == pytest.approx(0.1)
    before = jax.device_get(st.norm)  # the step donates st
    assert float(before["count"][0]) == float(pol["norm"]["count"])  # the source's normalizer
    new, m = g.step(st)
    assert np.isfinite(np.asarray(m["reward_total"])).all()
    for x, y in zip(jax.tree.leaves(before), jax.tree.leaves(new.norm)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # The adapted policy written in the first file format (an .npz of arrays by their dict paths:
    # net/<linear>/w, delta/<linear>/A, masks/<net>/<site>, ...) converts to the same policy.
    pol = jax.device_get(train.policy_tree(jax.tree.map(lambda x: x[0], new)))
    _write_v1(tmp_path / "policy_0.npz", pol, policy_file.config(cell))
    got, cfg, it, _ = policy_file.load(policy_file.convert_v1(tmp_path / "policy_0.npz"))
    assert cfg == json.loads(json.dumps(policy_file.config(cell))) and it == 7
    assert jax.tree.structure(got) == jax.tree.structure(pol)
    for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(pol)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    _check_peft_file_names_its_source(tmp_path, pol, cell, _trained_source(group2))
    # its learner checkpoint leaves the frozen half out (initial_state rebuilds it); a resume from it
    # gives bit for bit the uninterrupted run
    train.train_group(g, tmp_path / "run", iterations=2, ckpt_every=1)
    ck = checkpoint.latest(tmp_path / "run")
    assert checkpoint.header(ck)[0]["frozen"] == "rebuilt"
    assert not [p for p, _ in jax.tree_util.tree_flatten_with_path(checkpoint.load(
        ck, like=jax.device_get(train.learner_tree(g.initial_state())))[0])[0] if "frozen" in str(p)]
    more = train.train_group(g, tmp_path / "run", iterations=3, ckpt_every=1)
    straight = train.train_group(g, tmp_path / "straight", iterations=3, ckpt_every=10)
    assert more["resumed_from"] == 2
    for a, b in zip(jax.tree.leaves(jax.device_get(train.policy_tree(more["state"]))),
                    jax.tree.leaves(jax.device_get(train.policy_tree(straight["state"])))):
        np.testing.assert_array_equal(a, b)


def _check_peft_file_names_its_source(tmp_path, pol, cell, source_pol):
    """A PEFT cell's policy file holds its trained half and the digest of the frozen half, which
    `read` rebuilds from the source file, bit for bit; a missing or changed source is refused."""
    src = checkpoint.save(tmp_path / "src" / "toy_a_mlp.eqx", source_pol, policy_file.config(_cell()), 1)
    on_file = dataclasses.replace(cell, source_ckpt=str(src))
    full = policy_file.save(tmp_path / "full.eqx", pol, cell, 7)  # "(in memory)": no file to name
    part = policy_file.save(tmp_path / "runs" / "g" / "policy_0.eqx", pol, on_file, 7, extra={"status": 0})
    ref = checkpoint.header(part)[2]["frozen"]
    assert ref["source"] == "../../src/toy_a_mlp.eqx" and "frozen" not in checkpoint.header(full)[2]
    assert part.stat().st_size < 0.7 * full.stat().st_size
    for path, c in ((full, cell), (part, on_file)):
        got, cfg, it, extra = policy_file.read(path, c)
        assert it == 7 and jax.tree.structure(got) == jax.tree.structure(pol)
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(pol)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert policy_file.load(part)[3]["status"] == 0
    # a changed source: its rebuild is not what was trained
    changed = jax.tree.map(lambda x: x + 1.0 if x.dtype == np.float32 and x.ndim == 2 else x, source_pol)
    checkpoint.save(src, changed, policy_file.config(_cell()), 1)
    with pytest.raises(checkpoint.CheckpointError, match=r"policy_0.eqx: its source .*toy_a_mlp.eqx does not "
                                                         r"give the frozen weights it was trained with"):
        policy_file.read(part, on_file)
    src.unlink()
    with pytest.raises(checkpoint.CheckpointError, match=r"policy_0.eqx: holds the weights its training changed; "
                                                         r".*toy_a_mlp.eqx .*does not exist"):
        policy_file.read(part, on_file)


def _write_v1(path, pol, config):
    """A LoRA policy in the first format, written the way its writer laid it out."""
    arrays = {}
    is_lora = lambda x: isinstance(x, peft.LoRA)  # noqa: E731
    for q, x in jax.tree_util.tree_flatten_with_path(pol["net"], is_leaf=is_lora)[0]:
        name = "/".join(nets.name_of(q))
        if not is_lora(x):  # a leaf of an un-wrapped module (none in an MLP with LoRA on every linear)
            arrays["net/" + name] = x
            continue
        net, site = nets.name_of(q)[:2]
        arrays.update({f"net/{name}/w": x.base.w, f"net/{name}/b": x.base.b, f"delta/{name}/A": x.A,
                       f"delta/{name}/B": x.B, f"masks/{net}/{site}": x.on, f"masks/rank/{net}": x.rank,
                       f"masks/alpha/{net}": x.alpha})
    arrays["log_std"] = pol["log_std"]
    for group in ("mean", "var"):
        for k, v in pol["norm"][group].items():
            arrays[f"norm/{group}/{k}"] = v
    arrays["norm/count"] = pol["norm"]["count"]
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    leaves = {k: {"dtype": str(v.dtype), "shape": list(v.shape)} for k, v in arrays.items()}
    meta = {"format": "study-checkpoint", "version": 1, "iteration": 7, "config": config, "extra": {},
            "leaves": leaves}
    np.savez(path, __meta__=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)


def test_checkpoint_round_trip_and_bit_identical_resume(group2, tmp_path):
    out = train.train_group(group2, tmp_path / "run", iterations=2, ckpt_every=1)
    assert out["finished"] and out["iteration"] == 2 and out["resumed_from"] is None
    ck = checkpoint.latest(tmp_path / "run")
    like = jax.device_get(train.learner_tree(out["state"]))
    tree, cfg, it, _ = checkpoint.load(ck, like=like)
    assert it == 2 and cfg["env_state"] is True
    for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(like)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    restored = train.restore_learner(group2.initial_state(), tree)
    assert int(restored.iteration[0]) == 2
    # Resuming continues from iteration 2, keeps the earlier curve rows exactly once, says so,
    # and gives bit for bit what an uninterrupted run gives.
    said = []
    with pytest.MonkeyPatch.context() as mp:  # a run of another task version is not resumed
        mp.setitem(cell_mod.TASK_VERSIONS, "pretrain", cell_mod.TASK_VERSION + 1)
        with pytest.raises(ValueError, match="task version"):
            train.train_group(group2, tmp_path / "run", iterations=3, ckpt_every=1)
    more = train.train_group(group2, tmp_path / "run", iterations=3, ckpt_every=1, log=said.append)
    assert more["resumed_from"] == 2 and said and "resuming from iteration 2" in said[0]
    # the restored state has the fresh one's dtypes and placement: one compiled program for both calls
    assert sum(k[0] is group2.step_fn for k in train._COMPILED) == 1
    its = [(r["member"], r["iteration"]) for r in more["curves"]]
    assert sorted(its) == sorted({(k, i) for k in (0, 1) for i in (1, 2, 3)})
    straight = train.train_group(group2, tmp_path / "straight", iterations=3, ckpt_every=10)
    key = lambda r: (r["member"], r["iteration"])  # noqa: E731
    for r1, r2 in zip(sorted(more["curves"], key=key), sorted(straight["curves"], key=key)):
        for k in ("reward_total", "value_loss", "kl", "lr", "episode_length"):
            assert r1[k] == r2[k], (k, r1["iteration"], r1[k], r2[k])
    for a, b in zip(jax.tree.leaves(jax.device_get(more["state"].trainable)),
                    jax.tree.leaves(jax.device_get(straight["state"].trainable))):
        np.testing.assert_array_equal(a, b)
    # The policy file loads back (its skeleton rebuilt from its config) into a transfer cell's source.
    pol, pcfg, _, _ = policy_file.load(more["policies"][0])
    assert pcfg["robot"] == "toy_a" and pcfg["task_version"] == cell_mod.TASK_VERSION
    assert set(pol) == {"net", "log_std", "norm"}
    for a, b in zip(jax.tree.leaves(pol["net"]), jax.tree.leaves(jax.device_get(more["state"].trainable["net"]))):
        np.testing.assert_array_equal(a, b[0])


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
    for bad in (dict(iterations=0), dict(iterations=-6), dict(num_envs=0), dict(gpus=0), dict(seed=-1),
                dict(data_fraction=1.5)):
        with pytest.raises(ValueError, match=f"cell.{next(iter(bad))}"):
            train.Cell(**bad)
    for bad in (dict(history=0), dict(future_frames=0), dict(future_dt=0.0), dict(future_dt=0.03)):
        with pytest.raises(ValueError, match=f"env.{next(iter(bad))}"):
            env_mod.EnvConfig(**bad)


# --------------------------------------------------------------------------- a tiny run that must learn


@pytest.mark.slow
def test_tiny_run_learns():
    """A slow arm swing on the toy robot, from a very noisy initial policy (std 1): within 40
    iterations the tracking reward rises clearly and the policy narrows its action noise.

    (Learning to balance needs millions of samples; what a CPU run can show in a minute is
    the policy learning to track the arms and to stop the noise that topples it. Measured at 32
    envs, seed 0: reward +2.2 (asserted > 0.8), joint-position term +0.07 (> 0.03), action std
    x0.78 (< 0.9).)"""
    r = robots.load("toy_a")
    clip = [synthetic.synthesize(r, "arm_swing", 4.0, 0)]
    cell = train.Cell(source="toy_a", target="toy_a", num_envs=32, iterations=40, seed=0,
                      ppo=ppo.PPOConfig(num_steps=16, epochs=4, minibatches=2),
                      net=NetConfig(hidden=(64, 64), init_std=1.0),
                      env=env_mod.EnvConfig(history=1, future_frames=1, randomize=False, episode_s=1.0))
    group = train.make_group([cell], motions=clip)
    _, ms = _run(group, cell.iterations)
    reward = np.array([m["reward_total"][0] for m in ms])
    joint = np.array([m["reward_joint_pos"][0] for m in ms])
    std = np.array([m["action_std"][0] for m in ms])
    assert reward[-5:].mean() > reward[:5].mean() + 0.8, reward
    assert joint[-5:].mean() > joint[:5].mean() + 0.03, joint
    assert std[-1] < 0.9 * std[0], std


def test_resetting_only_ended_episodes_keeps_every_number():
    """Env.reset_done resets a batch's ended episodes after its step, ``chunk`` at a time, where each env's
    step builds a fresh episode and keeps it where it ended: on the same stepped batch the two give
    bit-identical states, with more episodes ending at once than one chunk holds. (Whole rollouts of two
    such programs agree only to float rounding: XLA rounds their unchanged parts differently, 1 ulp.)"""
    r = robots.load("toy_a")
    motions = [synthetic.synthesize(r, "squat", 1.0, 0), synthetic.synthesize(r, "stand", 1.5, 1)]
    # episodes of 0.1 s: the 16 envs' first episodes all end at their 5th step, together (> one chunk)
    cell = _cell(num_envs=16, env=env_mod.EnvConfig(history=2, future_frames=2, episode_s=0.1))
    prog = train.make_train(cell, motions=motions, reset_chunk=2)
    env, bank, probs = prog.env, prog.bank, jnp.asarray([0.5, 0.5])
    state = jax.jit(prog.init)(jax.random.key(3), peft.masks(cell.peft_spec), jnp.ones(prog.n_clips), prog.hp,
                               prog.maps, bank, prog.source).env_state
    actions = jnp.zeros((16, env.n))

    @jax.jit
    def both(state):
        stepped, _, done, _, info = jax.vmap(functools.partial(env.step, reset=False),
                                             in_axes=(None, 0, 0, None))(bank, state, actions, probs)
        in_step = jax.vmap(env.step, in_axes=(None, 0, 0, None))(bank, state, actions, probs)[0]
        return in_step, env.reset_done(bank, stepped, done, info["reset_key"], probs, 2), done

    ended = 0
    for _ in range(6):
        in_step, chunked, done = both(state)
        ended = max(ended, int(done.sum()))
        _assert_trees_equal(in_step, chunked)
        state = chunked
    assert ended > 4  # most of them at once: the loop ran three times or more


def _assert_trees_equal(a, b):
    """Every leaf equal, bit for bit (random keys by their data), naming the leaves that differ."""
    (fa, ta), (fb, tb) = jax.tree_util.tree_flatten_with_path(a), jax.tree_util.tree_flatten_with_path(b)
    assert ta == tb
    as_np = lambda x: np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x)  # noqa: E731
    bad = [jax.tree_util.keystr(p) for (p, x), (_, y) in zip(fa, fb) if not np.array_equal(as_np(x), as_np(y))]
    assert not bad, bad
