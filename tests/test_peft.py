"""PEFT: scope table, identity at init, what a gradient step may touch, vmapped cells,
LoRA merging, parameter counts and the ``study peft`` command."""

import argparse
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.flatten_util import ravel_pytree

from study import schema as obs_mod
from study.policy import nets, peft
from study.robots.config import BODY_KEYS

# Tests compile many small programs; LLVM's optimizations cost more than they save here.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}
jit = functools.partial(jax.jit, compiler_options=FAST_COMPILE if jax.default_backend() == "cpu" else None)

SMALL = dict(steps=3, ref_steps=2, prop_dim=7, ref_dim=5, priv_dim=9, action_dim=4, hidden=(16, 12, 8), d_model=8,
             n_layers=2, n_heads=2, enc_hidden=(12,), fsq_levels=(8, 5, 5), fsq_codes=2, prop_embed=6)


PEFT_KW = dict(rank=3, max_rank=6, alpha=6.0, critic_rank=2, critic_alpha=4.0, adapter_dim=3, prefix_len=2)
ALL_SITES = [(net, s) for net, sites in nets.SITES.items() for s in sites]


def spec(backbone, **kw):
    return nets.NetSpec(backbone, **{**SMALL, **kw})


def gspec(backbone):
    """Spec for the gradient tests: a one-layer Transformer (a backward pass through two
    layers compiles twice as long and checks nothing more about sites)."""
    return spec(backbone, n_layers=1) if backbone == "transformer" else spec(backbone)


@functools.lru_cache(maxsize=None)
def base_params(s):
    return jit(nets.init, static_argnums=1)(jax.random.key(0), s)


@functools.lru_cache(maxsize=None)
def _adapt(s, ps):
    """(masks) -> the base network of ``s`` adapted by ``ps`` (one compile per static spec)."""
    f, base = jit(lambda b, m: peft.adapt(jax.random.key(1), b, ps, m)), base_params(s)
    return lambda m: f(base, m)


def adapted(s, ps, seed=None):
    """The adapted network of cell ``ps`` (its delta perturbed with ``seed``, if given, so each
    module acts); cells of one static spec get the same delta values."""
    model = _adapt(s, ps.static())(peft.masks(ps))
    return model if seed is None else perturb(model, seed)


def stack(models):
    """Several cells' networks on a leading axis, as a vmapped group holds them."""
    return jax.tree.map(lambda *x: jnp.stack(x), *models)


def obs(s, n=6, seed=0):
    rng = np.random.default_rng(seed)
    f = lambda t, d: jnp.asarray(rng.standard_normal((n, t, d)), jnp.float32)
    ref = f(s.ref_steps, s.ref_dim)
    return {"prop": f(s.steps, s.prop_dim), "ref": ref}, {"priv": f(s.steps, s.priv_dim), "ref": ref}


def perturb(model, seed=2, scale=0.3):
    """Move every delta leaf off its init (in numpy: no per-shape compiles)."""
    rng = np.random.default_rng(seed)
    leaves, treedef = jax.tree_util.tree_flatten(model)
    roles = jax.tree_util.tree_leaves(peft.roles(model))
    return treedef.unflatten([jnp.asarray(np.asarray(x) + scale * rng.standard_normal(x.shape), jnp.float32)
                              if r == "delta" else x for x, r in zip(leaves, roles)])


def forward(model, o_a, o_c):
    return model.actor(o_a), model.critic(o_c)


def _loss(model, o_a, o_c):
    a, v = forward(model, o_a, o_c)
    return jnp.mean(jnp.square(a - 1.0)) + jnp.mean(jnp.square(v - 1.0)), (a, v)


@functools.lru_cache(maxsize=None)
def forwards(ps):
    """One program: (model, o_a, o_c) -> (adapted, frozen, (merged, merged network)).

    Adapted and frozen outputs come from one compilation, so that "exactly equal" does
    not depend on two compilations rounding alike. merged (LoRA only) runs the plain
    networks on ``merge_lora``'s weights (None for other methods).
    """
    def f(model, o_a, o_c):
        merged = peft.merge_lora(model) if ps.method == "lora" else None
        return (forward(model, o_a, o_c), forward(peft.unwrap(model), o_a, o_c),
                merged and (forward(merged, o_a, o_c), merged))
    return jit(f)


@functools.lru_cache(maxsize=None)
def programs(ps):
    """(one, many), compiled once per static spec and shared by the tests below.

    one(trainable, frozen, o_a, o_c) -> ((loss, (action, value)), grads). many: the same
    vmapped over cells (their networks stacked), plus one Adam step from a fresh state ->
    (loss, grads, new, state). Adam runs on the raveled trainable tree: the same elementwise
    update, in a program a fraction of the size.
    """
    opt = optax.adam(1e-2)

    def one(trainable, frozen, o_a, o_c):
        return jax.value_and_grad(lambda tr: _loss(eqx.combine(tr, frozen), o_a, o_c), has_aux=True)(trainable)

    def step(trainable, frozen, o_a, o_c):
        (loss, _), g = one(trainable, frozen, o_a, o_c)
        flat, unravel = ravel_pytree(trainable)
        state = opt.init(flat)
        updates, state = opt.update(ravel_pytree(g)[0], state, flat)
        return loss, g, unravel(optax.apply_updates(flat, updates)), state

    return jit(one), jit(jax.vmap(step, in_axes=(0, 0, None, None)))


def site_of(model, net, site):
    return getattr(getattr(model, net), nets.site_field(site))


def site_changed(before, after, net, site):
    return any(not np.array_equal(a, b) for a, b in
               zip(jax.tree_util.tree_leaves(site_of(before, net, site)),
                   jax.tree_util.tree_leaves(site_of(after, net, site))))


# --------------------------------------------------------------------------- specs and table


def test_scope_table_is_the_papers():
    # Actor: Backbone, Ref. In., Prop. In., Out. | Critic: Backbone, In., Out.  (1 = checkmark)
    paper = {
        "S1": (1, 0, 0, 0, 0, 0, 0),
        "S2": (1, 0, 0, 0, 1, 0, 0),
        "S3": (1, 1, 0, 0, 1, 0, 0),
        "S4": (1, 0, 1, 0, 1, 0, 0),
        "S5": (1, 0, 0, 1, 1, 0, 0),
        "S6": (1, 0, 0, 0, 1, 1, 0),
        "S7": (1, 0, 1, 1, 1, 0, 0),
        "S8": (1, 1, 1, 1, 0, 0, 0),
        "S9": (1, 1, 1, 1, 1, 1, 1),
    }
    cols = [("actor", "backbone"), ("actor", "ref_in"), ("actor", "prop_in"), ("actor", "out"),
            ("critic", "backbone"), ("critic", "in"), ("critic", "out")]
    assert list(peft.SCOPES) == list(paper)
    for name, row in paper.items():
        got = tuple(int(site in peft.SCOPES[name][net]) for net, site in cols)
        assert got == row, name
    assert peft.PeftSpec("lora").scope == "S7"
    m = peft.masks(peft.PeftSpec("lora", scope="S7"))
    assert [float(m[net][site]) for net, site in cols] == [1, 0, 1, 1, 1, 0, 0]


def test_peft_spec_validation():
    with pytest.raises(ValueError, match="scratch, full, lora, adapter, prefix"):
        peft.PeftSpec("dora")
    with pytest.raises(ValueError, match="S1, S2, S3, S4, S5, S6, S7, S8, S9"):
        peft.PeftSpec("lora", scope="S10")
    with pytest.raises(ValueError, match="max_rank"):
        peft.PeftSpec("lora", rank=65)
    with pytest.raises(ValueError, match="critic_rank"):
        peft.PeftSpec("lora", rank=8, max_rank=16)  # the default critic rank 32 does not fit
    with pytest.raises(ValueError, match="critic_alpha"):
        peft.PeftSpec("lora", critic_alpha=-1.0)
    with pytest.raises(ValueError, match="alpha"):
        peft.PeftSpec("lora", alpha=0.0)
    with pytest.raises(ValueError, match="rank"):
        peft.PeftSpec("lora", rank=0)
    with pytest.raises(ValueError, match="scope"):
        peft.PeftSpec("lora", scope="-")
    assert peft.PeftSpec("full", scope="-").scope == "-"


def test_masks_are_data_and_cells_share_a_program():
    a = peft.PeftSpec("lora", rank=4, scope="S2")
    b = peft.PeftSpec("lora", rank=16, alpha=8.0, critic_rank=8, critic_alpha=2.0, scope="S9")
    assert a.static() == b.static() and hash(a.static()) == hash(b.static())
    assert a.static() != peft.PeftSpec("lora", rank=8, critic_rank=8, max_rank=32).static()
    m = peft.masks(a)
    np.testing.assert_array_equal(m["rank"]["actor"], [1] * 4 + [0] * 60)
    np.testing.assert_array_equal(m["rank"]["critic"], [1] * 32 + [0] * 32)  # the released critic r32
    assert float(m["alpha"]["actor"]) == 128.0 and float(m["alpha"]["critic"]) == 32.0
    st = jax.tree.map(lambda *x: np.stack(x), peft.masks(a), peft.masks(b))
    assert st["rank"]["actor"].shape == (2, 64) and st["actor"]["out"].shape == (2,)
    np.testing.assert_array_equal(st["critic"]["in"], [0.0, 1.0])
    np.testing.assert_array_equal(st["alpha"]["critic"], [32.0, 2.0])
    assert a.static() != peft.PeftSpec("adapter").static()


# --------------------------------------------------------------------------- identity at init


@pytest.mark.parametrize("method", peft.PEFT_METHODS)
@pytest.mark.parametrize("backbone", nets.BACKBONES)
def test_untrained_modules_leave_the_network_unchanged(backbone, method):
    # two Transformer layers for prefix (per-layer prefixes), one elsewhere (faster to compile)
    s = spec(backbone) if method == "prefix" else gspec(backbone)
    ps = peft.PeftSpec(method, scope="S9", **PEFT_KW)
    o = obs(s)
    (a, v), (a0, v0), _ = forwards(ps.static())(adapted(s, ps), *o)
    # Equal up to float rounding: XLA may fuse ``x @ W + x @ A @ B`` (B = 0) in another order than
    # ``x @ W``; a module that acted at init would move the outputs by orders of magnitude more.
    np.testing.assert_allclose(a, a0, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(v, v0, rtol=1e-5, atol=1e-6)
    # and the modules do act once trained (a perturbed delta moves the outputs)
    (a1, v1), _, _ = forwards(ps.static())(adapted(s, ps, seed=2), *o)
    assert not np.allclose(a1, a0) and not np.allclose(v1, v0)


@pytest.mark.parametrize("method", ["scratch", "full"])
def test_baselines_have_no_delta_and_train_the_base(method):
    s, ps = spec("mlp"), peft.PeftSpec(method)
    base = base_params(s)
    assert peft.adapt(jax.random.key(0), base, ps, peft.masks(ps)) is base
    trainable, frozen = peft.partition(base, ps)
    assert jax.tree.structure(trainable) == jax.tree.structure(base) and jax.tree.leaves(frozen) == []
    lora = peft.PeftSpec("lora")
    model = adapted(s, lora)
    tr, fr = peft.partition(model, lora)
    roles = jax.tree.leaves(peft.roles(model))
    assert len(jax.tree.leaves(tr)) == roles.count("delta") > 0
    assert len(jax.tree.leaves(fr)) == roles.count("base") + roles.count("mask")
    assert jax.tree.structure(peft.unwrap(eqx.combine(tr, fr))) == jax.tree.structure(base)


def test_roles_name_the_wrappers_fields():
    s = spec("mlp")
    model = adapted(s, peft.PeftSpec("lora", scope="S7", **PEFT_KW))
    out = model.actor.out
    assert isinstance(out, peft.LoRA) and isinstance(out.base, nets.Linear)
    r = peft.roles(model).actor.out
    assert (r.A, r.B, r.on, r.rank, r.alpha, r.base.w, r.base.b) == ("delta",) * 2 + ("mask",) * 3 + ("base",) * 2
    assert isinstance(peft.unwrap(model).actor.out, nets.Linear)


# --------------------------------------------------------------------------- gradient steps


@pytest.mark.parametrize("method", peft.PEFT_METHODS)
@pytest.mark.parametrize("backbone", nets.BACKBONES)
def test_adam_step_touches_only_the_scope(backbone, method):
    s = gspec(backbone)
    cells = [peft.PeftSpec(method, scope=sc, **PEFT_KW) for sc in ("S7", "S9")]
    ps = cells[0].static()
    trainable, frozen = peft.partition(stack([adapted(s, c) for c in cells]), ps)
    # the two scopes as one vmapped program, as a sweep runs them
    _, _, new, state = programs(ps)[1](trainable, frozen, *obs(s))
    # optimizer state exists only for the delta: Adam's mu and nu (+ a step count)
    n_state = sum(x.size for x in jax.tree_util.tree_leaves(state)) // 2  # per cell
    assert n_state == 2 * nets.param_count(trainable) // 2 + 1
    new, before = jax.device_get((new, trainable))  # index on the host: eager slicing compiles per shape
    for i, cell in enumerate(cells):
        after_i, before_i = (jax.tree_util.tree_map(lambda x: x[i], t) for t in (new, before))
        for net, site in ALL_SITES:
            expect = site in peft.SCOPES[cell.scope][net]
            assert site_changed(before_i, after_i, net, site) == expect, (cell.scope, net, site)


@pytest.mark.parametrize("backbone", nets.BACKBONES)
def test_full_finetuning_moves_every_base_parameter(backbone):
    s, ps = gspec(backbone), peft.PeftSpec("full")
    base = base_params(s)
    trainable, frozen = peft.partition(stack([base]), ps)
    _, _, new, _ = programs(ps)[1](trainable, frozen, *obs(s))
    flat_old = jax.tree_util.tree_flatten_with_path(base)[0]
    flat_new = [x[0] for x in jax.tree_util.tree_leaves(jax.device_get(new))]
    assert len(flat_old) == len(flat_new)
    for (path, old), upd in zip(flat_old, flat_new):
        assert not np.array_equal(old, upd), jax.tree_util.keystr(path)


# --------------------------------------------------------------------------- vmapped cells


SCOPE_PAIR = [dict(scope="S7"), dict(scope="S4")]
RANK_PAIR = [dict(rank=2, alpha=2.0), dict(rank=5, alpha=7.0)]
VMAP_CASES = [(m, "scope", SCOPE_PAIR) for m in peft.PEFT_METHODS] + [("lora", "rank-alpha", RANK_PAIR)]
VMAP_CASES = [("mlp",) + c for c in VMAP_CASES] + [
    ("transformer", "lora", "rank-alpha", RANK_PAIR),
    ("transformer", "prefix", "scope", [dict(scope="S3"), dict(scope="S6")]),  # prompts of ref_in vs critic in
    ("sonic", "adapter", "scope", SCOPE_PAIR),
]


@pytest.mark.parametrize("backbone,method,differ,diffs", VMAP_CASES, ids=[f"{c[0]}-{c[1]}-{c[2]}" for c in VMAP_CASES])
def test_vmapped_cells_match_one_at_a_time(backbone, method, differ, diffs):
    s = gspec(backbone)
    cells = [peft.PeftSpec(method, **{**PEFT_KW, **d}) for d in diffs]
    ps = cells[0].static()
    models = [adapted(s, c, seed=3) for c in cells]  # the same delta values, the cells' own masks
    one, many = programs(ps)  # the programs of the tests above: nothing new to compile
    o = obs(s)
    lv, gv, _, _ = jax.device_get(many(*peft.partition(stack(models), ps), *o))
    singles = jax.device_get([one(*peft.partition(m, ps), *o) for m in models])
    assert not np.isclose(singles[0][0][0], singles[1][0][0])  # the cells do differ
    for i, ((l1, _), g1) in enumerate(singles):
        np.testing.assert_allclose(lv[i], l1, rtol=1e-5)
        jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a[i], b, rtol=1e-4, atol=1e-6), gv, g1)
        for net, site in ALL_SITES:  # masked-out sites get exactly zero gradient
            if site not in peft.SCOPES[cells[i].scope][net]:
                assert all(not np.any(x) for x in jax.tree_util.tree_leaves(site_of(g1, net, site)))


# --------------------------------------------------------------------------- merging and counting


@pytest.mark.parametrize("backbone,rslora", [("mlp", True), ("mlp", False), ("transformer", False),
                                            ("sonic", False)])
def test_merged_lora_reproduces_adapted_outputs(backbone, rslora):
    s = gspec(backbone)
    ps = peft.PeftSpec("lora", scope="S9", **{**PEFT_KW, "rslora": rslora})
    model = adapted(s, ps, seed=2)
    (a, v), _, ((am, vm), merged) = forwards(ps.static())(model, *obs(s))
    np.testing.assert_allclose(am, a, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(vm, v, rtol=1e-5, atol=1e-5)
    # by hand for one linear: W + (alpha / r, or alpha / sqrt r) A[:, :r] B[:r]
    d = model.actor.out
    scale = ps.alpha / (np.sqrt(ps.rank) if rslora else ps.rank)
    expect = d.base.w + scale * np.asarray(d.A)[:, :ps.rank] @ np.asarray(d.B)[:ps.rank]
    np.testing.assert_allclose(merged.actor.out.w, expect, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(merged.actor.out.b, d.base.b)
    with pytest.raises(ValueError, match="LoRA"):
        peft.merge_lora(adapted(s, peft.PeftSpec("adapter", **PEFT_KW)))


TINY = dict(steps=2, ref_steps=3, prop_dim=3, ref_dim=2, priv_dim=4, action_dim=2, hidden=(4, 3))
# MLP base: actor ref_in (3*2)*4+4=28, prop_in (2*3)*4+4=28, backbone 4*3+3=15, out 3*2+2=8 (79);
# critic in/priv (2*4)*4+4=36, in/ref (3*2)*4+4=28, backbone 15, out 3*1+1=4 (83). Total 162.


def test_count_params_by_hand():
    s = nets.NetSpec("mlp", **TINY)
    # LoRA r=2 on S7: actor backbone 2*(4+3)=14, prop_in 2*(6+4)=20, out 2*(3+2)=10; critic r=1: backbone 7
    c = peft.count_params(s, peft.PeftSpec("lora", rank=2, critic_rank=1, max_rank=8, scope="S7"))
    assert (c["base"], c["trainable"], c["total"]) == (162, 51, 213)
    assert c["trainable_pct"] == pytest.approx(100 * 51 / 213)
    rows = {(r["net"], r["site"]): r for r in c["sites"]}
    assert rows[("actor", "prop_in")] == dict(net="actor", site="prop_in", linears=1, base=28, added=20,
                                              trainable=True)
    assert rows[("actor", "ref_in")]["added"] == 0 and not rows[("actor", "ref_in")]["trainable"]
    # adapter d=2 on S1: actor backbone l0 output 3 -> down 3*2+2, up 2*3+3 = 17
    c = peft.count_params(s, peft.PeftSpec("adapter", adapter_dim=2, scope="S1"))
    assert (c["trainable"], c["total"]) == (17, 179)
    # S9: post-adapters on outputs of width 4 (ref_in, prop_in, critic in/priv, in/ref: 4*2+2 + 2*4+4 = 22
    # each) and 3 (both backbone l0: 17); "out" adapters sit on the head's 3 input features (17 each)
    assert peft.count_params(s, peft.PeftSpec("adapter", adapter_dim=2, scope="S9"))["trainable"] == 4 * 22 + 4 * 17
    # prefix on S5: input offsets of actor backbone l0 (4) and out (3), critic backbone l0 (4)
    assert peft.count_params(s, peft.PeftSpec("prefix", scope="S5"))["trainable"] == 11
    full = peft.count_params(s, peft.PeftSpec("full"))
    assert (full["trainable"], full["total"], full["trainable_pct"]) == (162, 162, 100.0)


def test_count_params_transformer_prefix_by_hand():
    s = nets.NetSpec("transformer", **TINY, d_model=4, n_layers=1, n_heads=2)
    # block: ln1 8, q/k/v/o 4*(4*4+4)=80, ln2 8, fc1 4*16+16=80, fc2 16*4+4=68; + ln_f 8 -> 252
    # actor: ref_in 2*4+4=12, prop_in 3*4+4=16, embed pos (3+2)*4 + mod 2*4 = 28, out 4*2+2=10 -> 318
    # critic: in/priv 4*4+4=20, in/ref 2*4+4=12, embed pos 20 + mod 8 = 28, out 4+1=5 -> 317
    c = peft.count_params(s, peft.PeftSpec("prefix", prefix_len=3, scope="S7"))
    # S7: actor backbone k,v 2*(1 layer*2 heads*3*2)=24; prop_in prompts 3*3 + gate 1*2 = 11;
    # out input offset 4; critic backbone 24
    assert (c["base"], c["trainable"], c["total"]) == (635, 63, 698)
    rows = {(r["net"], r["site"]): r for r in c["sites"]}
    assert rows[("actor", "embed")] == dict(net="actor", site="embed", linears=0, base=28, added=0, trainable=False)


# --------------------------------------------------------------------------- CLI


def _run_cli(argv, capsys):
    parser = argparse.ArgumentParser()
    peft.register_cli(parser.add_subparsers())
    args = parser.parse_args(["peft"] + argv)
    rc = args.func(args)
    return rc, capsys.readouterr().out


def test_cli_site_table(capsys):
    rc, out = _run_cli(["--backbone", "mlp", "--method", "lora", "--rank", "16", "--scope", "S7"], capsys)
    assert rc == 0
    d = obs_mod.dims(29, len(BODY_KEYS))  # the G1 task the CLI defaults to
    s = nets.NetSpec("mlp", steps=10, ref_steps=10, prop_dim=d.prop, ref_dim=d.ref, priv_dim=d.priv, action_dim=29)
    c = peft.count_params(s, peft.PeftSpec("lora", rank=16, scope="S7"))
    assert f"{c['trainable']:,}" in out and f"{c['trainable_pct']:.2f} %" in out
    lines = {tuple(line.split()[:2]): line.split() for line in out.splitlines() if line.startswith(("actor", "critic"))}
    assert lines[("actor", "ref_in")][-1] == "no" and lines[("actor", "prop_in")][-1] == "yes"
    assert lines[("critic", "backbone")][-2] == f"{32 * (512 + 256) + 32 * (256 + 128):,}"  # critic rank 32


def test_cli_all_scopes(capsys):
    rc, out = _run_cli(["--backbone", "transformer", "--method", "adapter", "--all-scopes", "--d-model", "16",
                        "--n-heads", "2"], capsys)
    assert rc == 0
    head = out.splitlines()[1].split()
    assert head[-9:] == list(peft.SCOPES)
    ref_row = next(line for line in out.splitlines() if line.startswith("actor/ref_in")).split()[1:]
    assert [x != "." for x in ref_row] == [sc in ("S3", "S8", "S9") for sc in peft.SCOPES]
    rc, out = _run_cli(["--method", "lora", "--scope", "S12"], capsys)
    assert rc == 2 and "S12" in out
