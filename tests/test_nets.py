"""Backbones: shapes, sites, the MLP's split first layer, causality, FSQ."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from study.policy import nets

# Tests compile many small programs; LLVM's optimizations cost more than they save here.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}
jit = functools.partial(jax.jit, compiler_options=FAST_COMPILE if jax.default_backend() == "cpu" else None)

SMALL = dict(steps=3, ref_steps=2, prop_dim=7, ref_dim=5, priv_dim=9, action_dim=4, hidden=(16, 12, 8), d_model=8,
             n_layers=2, n_heads=2, enc_hidden=(12,), fsq_levels=(8, 5, 5), fsq_codes=2, prop_embed=6)


def spec(backbone, **kw):
    return nets.NetSpec(backbone, **{**SMALL, **kw})


@functools.lru_cache(maxsize=None)
def params(s, seed=0):
    """Jitted init (one compile per spec), cached across tests."""
    return jit(nets.init, static_argnums=1)(jax.random.key(seed), s)


def obs(s, lead=(4,), seed=0):
    """Normalized-looking observations from numpy (no per-shape compiles)."""
    rng = np.random.default_rng(seed)
    f = lambda t, d: jnp.asarray(rng.standard_normal(lead + (t, d)), jnp.float32)
    ref = f(s.ref_steps, s.ref_dim)
    return {"prop": f(s.steps, s.prop_dim), "ref": ref}, {"priv": f(s.steps, s.priv_dim), "ref": ref}


def test_spec_validation():
    with pytest.raises(ValueError, match="mlp, transformer, sonic"):
        spec("gru")
    with pytest.raises(ValueError, match="divisible"):
        spec("transformer", d_model=10, n_heads=4)
    with pytest.raises(ValueError, match="hidden"):
        spec("mlp", hidden=(16,))
    with pytest.raises(ValueError, match="fsq_levels"):
        spec("sonic", fsq_levels=(8, 1))
    assert spec("mlp", hidden=[16, 8]).hidden == (16, 8)  # lists become tuples (hashable spec)
    hash(spec("sonic"))


actor_jit = jit(lambda p, o: p.actor(o))
critic_jit = jit(lambda p, o: p.critic(o))


@pytest.mark.parametrize("backbone", nets.BACKBONES)
def test_shapes_jit_finite(backbone):
    s = spec(backbone)
    p = params(s)
    o_a, o_c = obs(s, (2, 3))
    a, v = actor_jit(p, o_a), critic_jit(p, o_c)
    assert a.shape == (2, 3, s.action_dim) and v.shape == (2, 3)
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(v))
    assert float(jnp.std(a)) > 0 and float(jnp.std(v)) > 0
    # no batch dims at all: one observation gives the same numbers as its batched row
    one = lambda o: jax.tree_util.tree_map(lambda x: x[1, 2], o)
    a1, v1 = actor_jit(p, one(o_a)), critic_jit(p, one(o_c))
    assert a1.shape == (s.action_dim,) and v1.shape == ()
    np.testing.assert_allclose(a1, a[1, 2], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(v1, v[1, 2], rtol=1e-5, atol=1e-6)


def test_bad_obs_shape_is_explained():
    s = spec("mlp")
    p = params(s)
    o_a, _ = obs(s)
    with pytest.raises(ValueError, match="prop"):
        p.actor({"prop": o_a["prop"][..., :-1], "ref": o_a["ref"]})
    with pytest.raises(ValueError, match="priv"):
        p.critic(o_a)


EXPECTED_LINEARS = {
    # (net, site) -> number of linears
    "mlp": {("actor", "ref_in"): 1, ("actor", "prop_in"): 1, ("actor", "backbone"): 2, ("actor", "out"): 1,
            ("critic", "in"): 2, ("critic", "backbone"): 2, ("critic", "out"): 1},
    "transformer": {("actor", "ref_in"): 1, ("actor", "prop_in"): 1, ("actor", "backbone"): 12, ("actor", "out"): 1,
                    ("critic", "in"): 2, ("critic", "backbone"): 12, ("critic", "out"): 1},
    "sonic": {("actor", "ref_in"): 2, ("actor", "prop_in"): 1, ("actor", "backbone"): 3, ("actor", "out"): 1,
              ("critic", "in"): 2, ("critic", "backbone"): 2, ("critic", "out"): 1},
}


@pytest.mark.parametrize("backbone", nets.BACKBONES)
def test_every_linear_has_one_site_and_apply_uses_exactly_those(backbone):
    s = spec(backbone)
    sites = nets.linear_sites(s)
    counts = {}
    for path, site in sites.items():
        assert site in nets.SITES[path[0]], path
        counts[(path[0], site)] = counts.get((path[0], site), 0) + 1
    assert counts == EXPECTED_LINEARS[backbone]

    # every linear, wrapped in a recorder, is called exactly once per forward pass
    p = params(s)
    seen = []

    class Record(eqx.Module):
        base: nets.Linear
        name: tuple = eqx.field(static=True)

        def __call__(self, x):
            assert self.base.w.shape[0] == x.shape[-1]
            seen.append(self.name)
            return self.base(x)

    is_lin = lambda x: isinstance(x, nets.Linear)  # noqa: E731
    flat, tdef = jax.tree_util.tree_flatten_with_path(p, is_leaf=is_lin)
    recorded = jax.tree.unflatten(tdef, [Record(x, nets.name_of(q)) if is_lin(x) else x for q, x in flat])
    o_a, o_c = obs(s)
    jax.eval_shape(lambda p: p.actor(o_a), recorded)  # traces, no compile
    jax.eval_shape(lambda p: p.critic(o_c), recorded)
    assert sorted(seen) == sorted(sites) and len(seen) == len(set(seen))


def test_mlp_first_layer_is_linear_of_concatenated_windows():
    s = spec("mlp")
    p = params(s, 1)
    o_a, o_c = obs(s)
    a = p.actor
    x = np.concatenate([np.reshape(o_a["ref"], (4, -1)), np.reshape(o_a["prop"], (4, -1))], -1)
    w = np.concatenate([a.ref_in.w, a.prop_in.w], 0)
    gelu = lambda z: jax.nn.gelu(z, approximate=False)
    h = gelu(x @ w + a.ref_in.b + a.prop_in.b)
    for layer in a.backbone.layers:
        h = gelu(h @ layer.w + layer.b)
    expect = h @ a.out.w + a.out.b
    np.testing.assert_allclose(actor_jit(p, o_a), expect, rtol=1e-5, atol=1e-5)


def test_transformer_is_causal_and_reads_current_step():
    s = spec("transformer")
    p = params(s, 2)
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.standard_normal((2, 6, s.d_model)), jnp.float32)
    bump = jnp.asarray(rng.standard_normal((2, s.d_model)), jnp.float32)
    blocks = jit(lambda x: p.actor.backbone(x))
    y, y2 = blocks(x), blocks(x.at[:, -1].add(bump))
    np.testing.assert_allclose(y[:, :-1], y2[:, :-1], rtol=1e-6, atol=1e-6)  # past tokens ignore the future
    assert not np.allclose(y[:, -1], y2[:, -1])
    # the action depends on the oldest step of the window (through attention)
    o_a, _ = obs(s)
    o_b = {"prop": o_a["prop"].at[:, 0].multiply(-1.0), "ref": o_a["ref"]}
    assert not np.allclose(actor_jit(p, o_a), actor_jit(p, o_b))


def test_prompt_kv_shapes():
    s = spec("transformer")
    p = params(s)
    k, v = jax.eval_shape(lambda p: p.actor.prompt_kv("prop_in", p.actor.prop_in, jnp.ones((3, s.prop_dim))), p)
    assert k.shape == v.shape == (s.n_layers, s.n_heads, 3, s.head_dim)
    k, v = jax.eval_shape(lambda p: p.critic.prompt_kv("in", p.critic.in_, jnp.ones((3, s.priv_dim))), p)
    assert k.shape == v.shape == (s.n_layers, s.n_heads, 3, s.head_dim)


def test_names_are_the_first_formats_layout_and_fix_the_draw_order():
    s = spec("transformer")
    names = [nets.name_of(q) for q, _ in jax.tree_util.tree_flatten_with_path(params(s))[0]]
    assert ("actor", "backbone", "l1", "fc2", "w") in names and ("critic", "in", "priv", "b") in names
    assert ("actor", "embed", "pos") in names and ("actor", "backbone", "ln_f", "scale") in names
    assert len(set(names)) == len(names)
    # materialize draws in name order, whatever the order of the fields: swapping two leaves' places
    # in the tree leaves every leaf's value with its name
    a = nets.materialize({"b": nets.Rand((2,), 1.0), "a": (nets.Rand((3,), 1.0),)}, jax.random.key(0))
    b = nets.materialize({"a": (nets.Rand((3,), 1.0),), "b": nets.Rand((2,), 1.0)}, jax.random.key(0))
    np.testing.assert_array_equal(a["b"], b["b"])
    z = np.asarray(jax.random.normal(jax.random.key(0), (5,)))
    np.testing.assert_array_equal(a["a"][0], z[:3])  # "a/l0" sorts before "b"


def test_fsq_grid_and_straight_through_gradient():
    levels = (8, 5, 3)
    z = jnp.asarray(3.0 * np.random.default_rng(0).standard_normal((1000, 3)), jnp.float32)
    q = jit(nets.fsq, static_argnums=1)(z, levels)
    half = np.array([4, 2, 1])
    ints = np.asarray(q) * half
    np.testing.assert_allclose(ints, np.round(ints), atol=1e-5)  # on the integer grid
    for j, L in enumerate(levels):
        assert len(np.unique(np.round(ints[:, j]))) == L  # all L levels used, no more
    assert np.all(np.abs(q) <= 1.0)
    g = jit(jax.grad(lambda z: jnp.sum(nets.fsq(z, levels) * jnp.arange(1.0, 4.0))))(z[:5])
    assert np.all(np.abs(g) > 0)
    # straight-through: the gradient is that of the bounded (unrounded) map
    lv = np.array(levels, np.float32)
    h = (lv - 1) * (1 - 1e-3) / 2
    shift = np.arctanh(np.where(lv % 2 == 0, 0.5, 0.0) / h)
    expect = (1 - np.tanh(np.asarray(z[:5]) + shift) ** 2) * h / np.floor(lv / 2) * np.arange(1.0, 4.0)
    np.testing.assert_allclose(g, expect, rtol=1e-4, atol=1e-6)


def test_sonic_encoder_gets_gradient_through_fsq():
    s = spec("sonic")
    p = params(s)
    o_a, _ = obs(s)
    g = jit(jax.grad(lambda p: jnp.sum(p.actor(o_a) ** 2)))(p)
    for name, lin in nets.linears(g.actor.ref_in):
        assert float(jnp.abs(lin.w).max()) > 0, name


def test_param_count():
    s = spec("mlp", steps=2, ref_steps=3, prop_dim=3, ref_dim=2, priv_dim=4, action_dim=2, hidden=(4, 3))
    p = params(s)
    # actor: ref_in (3*2)*4+4, prop_in (2*3)*4+4, backbone 4*3+3, out 3*2+2;
    # critic: in/priv (2*4)*4+4, in/ref (3*2)*4+4, backbone 15, out 3+1
    assert nets.param_count(p.actor) == 28 + 28 + 15 + 8
    assert nets.param_count(p.critic) == 36 + 28 + 15 + 4
