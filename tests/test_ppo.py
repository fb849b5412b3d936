"""PPO math: GAE, Gaussian helpers, loss, adaptive lr, normalizer, minibatch loop."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from study.rl import ppo


RATE_FIELDS = ("lr", "lr_min", "lr_max", "critic_lr", "max_grad_norm", "kl_target")


def hp(**kw):
    """hparams of a config; rate fields (lr, kl_target, ...) go to the pretraining phase."""
    rates = {k: kw.pop(k) for k in list(kw) if k in RATE_FIELDS}
    return ppo.hparams(ppo.PPOConfig.from_dict({**kw, "pretrain": rates}), "pretrain")


# --------------------------------------------------------------------------- config


def test_config_defaults_and_phases():
    c = ppo.PPOConfig()
    assert (c.num_steps, c.epochs, c.minibatches, c.clip, c.gamma, c.lam) == (24, 5, 4, 0.2, 0.99, 0.95)
    p, a = c.pretrain, c.adapt
    assert (p.lr, p.lr_min, p.lr_max, p.critic_lr, p.max_grad_norm) == (1e-3, 1e-5, 1e-2, None, 1.0)
    assert (a.lr, a.lr_min, a.lr_max, a.critic_lr, a.max_grad_norm, a.kl_target) == (5e-5, 2e-5, 2e-4, 1e-3, 0.1, 0.01)
    assert ppo.phase_of("scratch") == "pretrain"
    assert {ppo.phase_of(m) for m in ("full", "lora", "adapter", "prefix")} == {"adapt"}
    h = ppo.hparams(c, "adapt")
    assert all(v.shape == () and v.dtype == jnp.float32 for v in h.values())
    assert float(h["lr"]) == pytest.approx(5e-5) and float(h["critic_lr"]) == pytest.approx(1e-3)
    assert float(h["critic_follows"]) == 0.0 and float(h["max_grad_norm"]) == pytest.approx(0.1)
    hp0 = ppo.hparams(c, "pretrain")
    assert float(hp0["critic_follows"]) == 1.0 and float(hp0["critic_lr"]) == pytest.approx(1e-3)
    # a sub-table overrides only what it names
    c2 = ppo.PPOConfig.from_dict({"adapt": {"lr": 1e-4}})
    assert c2.adapt.lr == 1e-4 and c2.adapt.critic_lr == 1e-3 and c2.pretrain == c.pretrain


def test_config_rejects_unknown_and_bad_values():
    with pytest.raises(ValueError, match="valid: num_steps"):
        ppo.PPOConfig.from_dict({"gama": 0.9})
    with pytest.raises(ValueError, match="schedule"):
        ppo.PPOConfig(schedule="cosine")
    with pytest.raises(ValueError, match="ppo.adapt.lr 1.0 outside its bounds"):
        ppo.PPOConfig.from_dict({"adapt": {"lr": 1.0}})
    with pytest.raises(ValueError, match="unknown ppo.pretrain field"):
        ppo.PPOConfig.from_dict({"pretrain": {"learning_rate": 1e-3}})
    with pytest.raises(ValueError, match="ppo.pretrain.max_grad_norm must be a positive number"):
        ppo.PPOConfig.from_dict({"pretrain": {"max_grad_norm": 0.0}})
    with pytest.raises(ValueError, match="ppo.diverge_iters"):
        ppo.PPOConfig(diverge_iters=0)


def test_hparams_stack_and_vmap():
    cfgs = [ppo.PPOConfig(clip=0.1), ppo.PPOConfig(clip=0.3)]
    h = jax.tree.map(lambda *x: jnp.stack(x), *[ppo.hparams(c) for c in cfgs])
    assert h["clip"].shape == (2,)
    lr = jax.vmap(ppo.adapt_lr, in_axes=(0, None, 0))(h["lr"], 0.1, h)
    np.testing.assert_allclose(lr, [1e-3 / 1.5] * 2, rtol=1e-6)


def test_optimizer_chain_clip_adam_groups_and_injected_rates():
    params = {"net": {"actor": {"w": jnp.zeros(2)}, "critic": {"w": jnp.zeros(1)}}, "log_std": jnp.zeros(1)}
    labels = {"net": {"actor": {"w": "actor"}, "critic": {"w": "critic"}}, "log_std": "actor"}
    opt = ppo.make_optimizer(labels)
    st = ppo.set_rates(opt.init(params), 0.1, 0.01, 1.0)
    assert float(ppo.actor_lr(st)) == pytest.approx(0.1) and float(ppo.critic_lr(st)) == pytest.approx(0.01)
    # global norm of (3, 4, 0, 12) is 13 > 1: clipped to norm 1, then Adam's first step is -lr * sign
    g = {"net": {"actor": {"w": jnp.array([3.0, 4.0])}, "critic": {"w": jnp.array([12.0])}}, "log_std": jnp.zeros(1)}
    u, st2 = opt.update(g, st, params)
    np.testing.assert_allclose(u["net"]["actor"]["w"], [-0.1, -0.1], rtol=1e-5)
    np.testing.assert_allclose(u["net"]["critic"]["w"], [-0.01], rtol=1e-5)
    # the first moment holds (1 - b1) x the clipped gradient: the clip ran before Adam
    mu = jax.tree.leaves(st2[1].inner_states["critic"].inner_state.inner_state[0].mu)
    assert any(np.allclose(np.asarray(m), [0.1 * 12.0 / 13.0], rtol=1e-5) for m in mu if np.size(m) == 1)
    # rates are data: a vmapped batch of optimizer states with different learning rates
    sts = jax.vmap(lambda lr: ppo.set_rates(opt.init(params), lr, 0.01, 1.0))(jnp.array([0.1, 0.2]))
    us, _ = jax.vmap(lambda s: opt.update(g, s, params))(sts)
    np.testing.assert_allclose(us["net"]["actor"]["w"][:, 0], [-0.1, -0.2], rtol=1e-5)


# --------------------------------------------------------------------------- GAE


def test_gae_hand_computed_termination_and_truncation():
    # T=3, B=1, gamma=0.9, lam=0.8; t=1 terminates, t=2 is truncated (time limit).
    r = jnp.array([[1.0], [2.0], [3.0]])
    v = jnp.array([[0.5], [1.0], [1.5]])
    done = jnp.array([[0.0], [1.0], [1.0]])
    trunc = jnp.array([[0.0], [0.0], [1.0]])
    nv = jnp.array([[0.0], [0.0], [2.0]])  # value of the final state of the truncated step
    last = jnp.array([9.0])  # value after reset: must not leak into t=2
    adv, ret = ppo.gae(r, v, done, trunc, last, 0.9, 0.8, next_values=nv)
    # t=2: delta = 3 + 0.9*2.0 - 1.5 = 3.3, no chain (episode ended)
    # t=1: termination -> delta = 2 - 1.0 = 1.0, no chain
    # t=0: delta = 1 + 0.9*1.0 - 0.5 = 1.4; A = 1.4 + 0.9*0.8*1.0 = 2.12
    np.testing.assert_allclose(adv[:, 0], [2.12, 1.0, 3.3], rtol=1e-6)
    np.testing.assert_allclose(ret[:, 0], [2.62, 2.0, 4.8], rtol=1e-6)
    # without next_values the truncated step bootstraps with its own value 1.5:
    adv2, _ = ppo.gae(r, v, done, trunc, last, 0.9, 0.8)
    assert float(adv2[2, 0]) == pytest.approx(3 + 0.9 * 1.5 - 1.5)


def test_gae_bootstraps_last_value():
    # no episode end: A2 = 1 + 0.9*2 - 0 = 2.8; A1 = 0 + 0 - 0 + 0.72*2.8 = 2.016;
    # A0 = 1 + 0 - 0 + 0.72*2.016 = 2.45152
    r = jnp.array([[1.0], [0.0], [1.0]])
    z = jnp.zeros((3, 1))
    adv, ret = ppo.gae(r, z, z, z, jnp.array([2.0]), 0.9, 0.8)
    np.testing.assert_allclose(adv[:, 0], [2.45152, 2.016, 2.8], rtol=1e-6)
    np.testing.assert_allclose(ret, adv)


def _gae_loop(r, v, done, trunc, last, nv, g, l):
    T = r.shape[0]
    adv = np.zeros_like(r)
    a = np.zeros_like(r[0])
    for t in reversed(range(T)):
        nxt = last if t == T - 1 else v[t + 1]
        nxt = np.where(trunc[t] > 0, nv[t], nxt)
        term = done[t] * (1 - trunc[t])
        delta = r[t] + g * (1 - term) * nxt - v[t]
        a = delta + g * l * (1 - done[t]) * a
        adv[t] = a
    return adv


def test_gae_matches_loop_random_under_jit():
    rng = np.random.default_rng(0)
    T, B = 7, 5
    r, v, nv = (rng.normal(size=(T, B)).astype(np.float32) for _ in range(3))
    done = (rng.random((T, B)) < 0.3).astype(np.float32)
    trunc = done * (rng.random((T, B)) < 0.5)
    last = rng.normal(size=B).astype(np.float32)
    adv, ret = jax.jit(ppo.gae)(r, v, done, trunc, last, 0.99, 0.95, nv)
    want = _gae_loop(r, v, done, trunc, last, nv, 0.99, 0.95)
    np.testing.assert_allclose(adv, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, want + v, rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------- Gaussian


def test_gaussian_helpers():
    mean = jnp.array([[0.0, 1.0]])
    log_std = jnp.log(jnp.array([[1.0, 2.0]]))
    x = jnp.array([[0.5, 0.0]])
    want = sum(-0.5 * ((xi - m) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi)
               for xi, m, s in [(0.5, 0.0, 1.0), (0.0, 1.0, 2.0)])
    assert float(ppo.gaussian_log_prob(mean, log_std, x)[0]) == pytest.approx(want, rel=1e-6)
    assert float(ppo.gaussian_entropy(log_std)[0]) == pytest.approx(1 + math.log(2 * math.pi) + math.log(2), rel=1e-6)
    # KL(N(0,1) || N(1,4)) = log 2 + (1 + 1)/8 - 0.5
    kl = ppo.gaussian_kl(jnp.zeros(1), jnp.zeros(1), jnp.ones(1), jnp.log(jnp.array([2.0])))
    assert float(kl) == pytest.approx(math.log(2) + 0.25 - 0.5, rel=1e-6)
    assert float(ppo.gaussian_kl(mean, log_std, mean, log_std)[0]) == pytest.approx(0.0, abs=1e-7)
    s = ppo.gaussian_sample(jax.random.key(0), jnp.zeros((20000, 2)), jnp.log(jnp.array([0.5, 2.0])))
    np.testing.assert_allclose(np.std(s, axis=0), [0.5, 2.0], rtol=0.03)


# --------------------------------------------------------------------------- loss


def _loss_batch():
    ratios = np.array([0.9, 1.5, 0.5, 1.5], np.float32)
    actions = np.array([[0.1], [0.2], [-0.3], [0.0]], np.float32)
    new_logp = -0.5 * actions[:, 0] ** 2 - 0.5 * math.log(2 * math.pi)  # N(0, 1)
    batch = {
        "actions": jnp.asarray(actions),
        "log_prob": jnp.asarray(new_logp - np.log(ratios)),
        "value": jnp.zeros(4),
        "advantages": jnp.array([2.0, 2.0, 0.0, 0.0]),  # normalized: [1, 1, -1, -1]
        "returns": jnp.array([1.0, 1.0, -1.0, 0.0]),
    }
    return batch, ratios


def test_ppo_loss_hand_computed():
    batch, ratios = _loss_batch()
    new_mean = jnp.zeros((4, 1))
    new_log_std = jnp.zeros(1)
    new_value = jnp.array([0.1, 0.5, -0.5, 0.3])
    loss, m = ppo.ppo_loss(new_mean, new_log_std, new_value, batch, hp())
    # surrogate min(r A, clip(r) A): 0.9 (inside), 1.2 (clipped), -0.8 (clipped), -1.5 (unclipped)
    policy = -(0.9 + 1.2 - 0.8 - 1.5) / 4
    # value: max(unclipped, clipped) errors: 0.81, max(0.25, 0.64), max(0.25, 0.64), max(0.09, 0.04)
    value = (0.81 + 0.64 + 0.64 + 0.09) / 4
    ent = 0.5 * (1 + math.log(2 * math.pi))
    assert float(m["policy_loss"]) == pytest.approx(policy, abs=1e-5)
    assert float(m["value_loss"]) == pytest.approx(value, abs=1e-5)
    assert float(m["entropy"]) == pytest.approx(ent, abs=1e-5)
    assert float(loss) == pytest.approx(policy + value - 0.01 * ent, abs=1e-5)
    assert float(m["clip_frac"]) == pytest.approx(0.75)
    k3 = np.mean((ratios - 1) - np.log(ratios))
    assert float(m["approx_kl"]) == pytest.approx(k3, rel=1e-4)


def test_ppo_loss_switches_and_exact_kl():
    batch, _ = _loss_batch()
    new_value = jnp.array([0.1, 0.5, -0.5, 0.3])
    # no value clipping: plain MSE; no advantage normalization
    _, m = ppo.ppo_loss(jnp.zeros((4, 1)), jnp.zeros(1), new_value, batch,
                        hp(value_clip=0.0, normalize_advantages=False))
    assert float(m["value_loss"]) == pytest.approx((0.81 + 0.25 + 0.25 + 0.09) / 4, abs=1e-5)
    assert float(m["policy_loss"]) == pytest.approx(-(0.9 * 2 + 1.2 * 2) / 4, abs=1e-5)
    # exact KL(old || new) when the rollout's mean and log_std are in the batch
    b = {**batch, "mean": jnp.full((4, 1), 0.5), "log_std": jnp.zeros(1)}
    _, m = ppo.ppo_loss(jnp.zeros((4, 1)), jnp.zeros(1), new_value, b, hp())
    assert float(m["approx_kl"]) == pytest.approx(0.125, rel=1e-5)


def test_ppo_loss_grad_under_jit():
    batch, _ = _loss_batch()

    def f(p):
        return ppo.ppo_loss(p["mu"], p["ls"], p["v"], batch, hp())[0]

    p = {"mu": jnp.zeros((4, 1)), "ls": jnp.zeros(1), "v": jnp.zeros(4)}
    g = jax.jit(jax.grad(f))(p)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(g))
    # the value gradient points towards the return (1.0 > 0.0)
    assert float(g["v"][0]) < 0
    with pytest.raises(ValueError, match="lacks"):
        ppo.ppo_loss(p["mu"], p["ls"], p["v"], {"actions": batch["actions"]}, hp())


# --------------------------------------------------------------------------- adaptive lr


def test_adapt_lr_regimes():
    h = hp(lr=1e-3, kl_target=0.01, lr_min=1e-5, lr_max=1e-2)
    f = jax.jit(ppo.adapt_lr)
    assert float(f(1e-3, 0.05, h)) == pytest.approx(1e-3 / 1.5, rel=1e-6)  # kl > 2 target
    assert float(f(1e-3, 0.001, h)) == pytest.approx(1e-3 * 1.5, rel=1e-6)  # kl < target / 2
    assert float(f(1e-3, 0.01, h)) == pytest.approx(1e-3, rel=1e-6)  # in between
    assert float(f(1e-2, 0.0, h)) == pytest.approx(1e-2, rel=1e-6)  # upper bound
    assert float(f(1e-5, 1.0, h)) == pytest.approx(1e-5, rel=1e-6)  # lower bound
    assert float(f(1e-3, 0.05, hp(schedule="fixed"))) == pytest.approx(1e-3, rel=1e-6)


# --------------------------------------------------------------------------- normalizer


def test_normalizer_matches_numpy_over_updates():
    rng = np.random.default_rng(1)
    state = ppo.norm_init({"a": (3,), "b": (2, 2)})
    upd = jax.jit(ppo.norm_update)
    seen = {"a": [], "b": []}
    for n in (5, 17, 8):  # several batch sizes -> several compiles, kept tiny
        batch = {"a": rng.normal(2.0, 3.0, (n, 3)).astype(np.float32),
                 "b": rng.normal(-1.0, 0.5, (n, 2, 2)).astype(np.float32)}
        state = upd(state, batch)
        for k in seen:
            seen[k].append(batch[k])
    for k in seen:
        allx = np.concatenate(seen[k])
        np.testing.assert_allclose(state["mean"][k], allx.mean(0), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(state["var"][k], allx.var(0), rtol=1e-4, atol=1e-5)
    assert float(state["count"]) == 30.0
    y = ppo.norm_apply(state, {"a": jnp.asarray(seen["a"][0]), "b": jnp.asarray(seen["b"][0])}, clip=1.0)
    assert float(jnp.max(jnp.abs(y["a"]))) <= 1.0


def test_normalizer_mask_time_major_and_vmap():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(4, 6, 3)).astype(np.float32)  # (T, B, 3)
    mask = (rng.random((4, 6)) < 0.6).astype(np.float32)
    s = ppo.norm_update(ppo.norm_init({"o": (3,)}), {"o": x}, mask)
    sel = x[mask > 0]
    np.testing.assert_allclose(s["mean"]["o"], sel.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s["var"]["o"], sel.var(0), rtol=1e-4, atol=1e-6)
    # empty mask leaves the state unchanged
    s2 = ppo.norm_update(s, {"o": x}, jnp.zeros((4, 6)))
    np.testing.assert_allclose(s2["mean"]["o"], s["mean"]["o"])
    assert float(s2["count"]) == float(s["count"])
    # vmap over K independent normalizers, two updates each
    K = 3
    xs = [rng.normal(k, 1.0 + k, size=(K, 10, 3)).astype(np.float32) for k in range(2)]
    st = jax.vmap(lambda _: ppo.norm_init({"o": (3,)}))(jnp.arange(K))
    f = jax.jit(jax.vmap(ppo.norm_update))
    for xi in xs:
        st = f(st, {"o": xi})
    for k in range(K):
        allx = np.concatenate([xi[k] for xi in xs])
        np.testing.assert_allclose(st["mean"]["o"][k], allx.mean(0), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(st["var"]["o"][k], allx.var(0), rtol=1e-4, atol=1e-5)


# --------------------------------------------------------------------------- minibatches


def test_minibatch_epochs_visits_each_sample_n_epochs_times():
    N, E, M = 24, 3, 4
    batch = {"idx": jnp.arange(N), "x": jnp.arange(N, dtype=jnp.float32)[:, None] * jnp.ones((1, 2))}

    def update(counts, mb):
        assert mb["idx"].shape == (N // M,) and mb["x"].shape == (N // M, 2)
        return counts.at[mb["idx"]].add(1), {"m": jnp.mean(mb["x"])}

    counts, metrics = jax.jit(lambda k: ppo.minibatch_epochs(k, batch, E, M, update, jnp.zeros(N, jnp.int32)))(
        jax.random.key(0))
    np.testing.assert_array_equal(counts, np.full(N, E))
    assert float(metrics["m"]) == pytest.approx((N - 1) / 2)
    with pytest.raises(ValueError, match="not divisible"):
        ppo.minibatch_epochs(jax.random.key(0), {"idx": jnp.arange(10)}, 2, 4, update, jnp.zeros(10))


def test_minibatch_epochs_shuffles_per_epoch():
    N, E, M = 16, 2, 2

    def update(carry, mb):
        i, buf = carry
        return (i + 1, buf.at[i].set(mb["idx"])), {}

    (n, buf), _ = ppo.minibatch_epochs(jax.random.key(1), {"idx": jnp.arange(N)}, E, M, update,
                                       (0, jnp.zeros((E * M, N // M), jnp.int32)))
    assert int(n) == E * M
    epochs = np.asarray(buf).reshape(E, N)  # the visiting order of each epoch
    for order in epochs:
        np.testing.assert_array_equal(np.sort(order), np.arange(N))
    assert not np.array_equal(epochs[0], epochs[1])
    assert not np.array_equal(epochs[0], np.arange(N))


def test_minibatch_epochs_under_vmap_over_seeds():
    K, N = 3, 8
    batch = {"x": jnp.arange(K * N, dtype=jnp.float32).reshape(K, N)}

    def update(total, mb):
        return total + jnp.sum(mb["x"]), {"mx": jnp.max(mb["x"])}

    run = jax.vmap(lambda k, b: ppo.minibatch_epochs(k, b, 2, 4, update, jnp.float32(0.0)))
    totals, m = run(jax.random.split(jax.random.key(0), K), batch)
    np.testing.assert_allclose(totals, 2 * np.asarray(batch["x"]).sum(1))
    assert m["mx"].shape == (K,)
