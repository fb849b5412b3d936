"""Actor and critic networks (paper Sec. 3.2) as Equinox modules: MLP, causal Transformer, Sonic-style.

A policy's networks are one pytree, ``ActorCritic(actor, critic)``. A net's fields are its
injection sites (``SITES``; the critic's "in" site is the field ``in_``) and every linear layer
is a ``Linear`` inside its site, so PEFT (``study.policy.peft``) adapts a site by wrapping the
linears of that subtree with modules of its own (``eqx.tree_at``), and the forward passes here do
not know which method, if any, runs. The Transformer's ``embed`` (positional and modality
embeddings) is a field but not a site; layer norms live inside ``backbone``.

Observations arrive already normalized (``study.schema``): ``steps`` = H history steps of
proprioception / privileged state, ``ref_steps`` = F future reference frames:

- actor: ``{"prop": (..., H, prop_dim), "ref": (..., F, ref_dim)}`` -> action mean
  ``(..., action_dim)``;
- critic: ``{"priv": (..., H, priv_dim), "ref": (..., F, ref_dim)}`` -> value ``(...,)``.

The MLP flattens each group and sums their input projections (one layer on the
concatenation); the Transformer reads F reference tokens then H proprioception tokens
(causal, the action from the last token); the Sonic-style encoder reads the F frames.
The critic's "in" site holds two linears, ``in/priv`` and ``in/ref``.

A parameter's name (``name_of``) is its path with the containers left out:
``actor/backbone/l0/w`` for ``actor.backbone.layers[0].w``, a wrapped linear's ``base``
dropped. Names fix the order in which ``materialize`` draws initial values, and they are the
layout of the dict checkpoints ``study.policy.io`` converts. The Gaussian log-std of the
policy is not part of these networks (the trainer keeps it beside them).
"""

from __future__ import annotations

import abc
import math
import numbers
from dataclasses import dataclass
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = [
    "BACKBONES",
    "SITES",
    "NetSpec",
    "Linear",
    "LayerNorm",
    "Stack",
    "CriticIn",
    "Block",
    "Blocks",
    "Embed",
    "PromptSite",
    "ActorCritic",
    "init",
    "site_field",
    "fsq",
    "attend",
    "Rand",
    "materialize",
    "name_of",
    "linears",
    "linear_sites",
    "param_count",
]

BACKBONES = ("mlp", "transformer", "sonic")
SITES = {"actor": ("backbone", "ref_in", "prop_in", "out"), "critic": ("backbone", "in", "out")}
# Transformer actor: token order within a step is (ref, prop); index into embed.mod.
_MODALITY = {"ref_in": 0, "prop_in": 1}
_ACTOR_OUT_GAIN = 0.01  # small initial actions, as PPO implementations do
_NEG = -1e30  # additive logit for masked (future) attention positions
_CONTAINERS = ("layers", "blocks", "base")  # fields left out of a parameter's name


def site_field(site: str) -> str:
    """The attribute of a net that holds ``site`` ("in" is a Python keyword: ``in_``)."""
    return "in_" if site == "in" else site


# --------------------------------------------------------------------------- spec


@dataclass(frozen=True)
class NetSpec:
    """Shapes of an actor-critic pair. Hashable, so it can be a static jit argument.

    steps is the history length H, ref_steps the number F of future reference frames. hidden: MLP widths (also the critic of the MLP and
    Sonic backbones, and the Sonic dynamics decoder). d_model, n_layers, n_heads,
    ff_mult: Transformer. enc_hidden, fsq_levels, fsq_codes, prop_embed: Sonic motion
    encoder widths, FSQ levels per code dimension, number of FSQ codes, and width of
    the proprioception projection fed to the decoder.
    """

    backbone: str
    steps: int
    prop_dim: int
    ref_dim: int
    priv_dim: int
    action_dim: int
    ref_steps: int = 1
    hidden: tuple[int, ...] = (512, 256, 128)
    d_model: int = 128
    n_layers: int = 2
    n_heads: int = 4
    ff_mult: int = 4
    enc_hidden: tuple[int, ...] = (512, 256)
    fsq_levels: tuple[int, ...] = (8, 8, 8, 5, 5)
    fsq_codes: int = 4
    prop_embed: int = 256

    def __post_init__(self):
        for name in ("hidden", "enc_hidden", "fsq_levels"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        if self.backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {self.backbone!r}; valid: {', '.join(BACKBONES)}")
        for name in ("steps", "ref_steps", "prop_dim", "ref_dim", "priv_dim", "action_dim", "d_model", "n_layers",
                     "n_heads", "ff_mult", "fsq_codes", "prop_embed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise ValueError(f"NetSpec.{name} must be a positive int, got {v!r}")
            object.__setattr__(self, name, int(v))  # numpy ints from configs hash like ints
        if len(self.hidden) < 2 or min(self.hidden) < 1:
            raise ValueError(f"NetSpec.hidden needs >= 2 positive widths (input layer + backbone), got {self.hidden}")
        if min(self.enc_hidden, default=1) < 1:
            raise ValueError(f"NetSpec.enc_hidden widths must be positive, got {self.enc_hidden}")
        if not self.fsq_levels or min(self.fsq_levels) < 2:
            raise ValueError(f"NetSpec.fsq_levels must be non-empty with every level >= 2, got {self.fsq_levels}")
        if self.d_model % self.n_heads:
            raise ValueError(f"NetSpec.d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")

    @property
    def head_dim(self) -> int:
        return self.d_model // self.n_heads

    @property
    def code_dim(self) -> int:
        """Width of the Sonic FSQ code (fsq_codes x len(fsq_levels))."""
        return self.fsq_codes * len(self.fsq_levels)


# --------------------------------------------------------------------------- layers


def _gelu(x: jax.Array) -> jax.Array:
    return jax.nn.gelu(x, approximate=False)


def _flat(x: jax.Array) -> jax.Array:
    """(..., steps, dim) -> (..., steps * dim)."""
    return x.reshape(x.shape[:-2] + (x.shape[-2] * x.shape[-1],))


class Linear(eqx.Module):
    """x (..., din) @ w (din, dout) + b (dout,)."""

    w: Any
    b: Any

    def __call__(self, x: jax.Array) -> jax.Array:
        return x @ self.w + self.b


LN_EPS = 1e-5  # LayerNorm's default eps (the ONNX export writes the same)


class LayerNorm(eqx.Module):
    scale: Any  # (d,)
    bias: Any  # (d,)

    def __call__(self, x: jax.Array, eps: float = LN_EPS) -> jax.Array:
        mu = jnp.mean(x, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(x - mu), axis=-1, keepdims=True)
        return (x - mu) * jax.lax.rsqrt(var + eps) * self.scale + self.bias


class Stack(eqx.Module):
    """Linears with GELU after each (after the last one too unless ``act_last`` is False)."""

    layers: tuple
    act_last: bool = eqx.field(static=True, default=True)

    def __call__(self, h: jax.Array) -> jax.Array:
        for i, layer in enumerate(self.layers):
            h = layer(h)
            if self.act_last or i < len(self.layers) - 1:
                h = _gelu(h)
        return h


class CriticIn(eqx.Module):
    """The critic's "in" site: projections of the privileged-state and reference groups."""

    priv: Any
    ref: Any

    def __call__(self, priv: jax.Array, ref: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.priv(priv), self.ref(ref)


def fsq(z: jax.Array, levels: tuple[int, ...]) -> jax.Array:
    """Finite scalar quantization of z (..., len(levels)) with a straight-through gradient.

    Each dimension is bounded by a shifted tanh to (L-1)/2 around a grid of L integers,
    rounded (identity gradient), and rescaled to about [-1, 1].
    """
    half, offset, shift, scale = fsq_grid(levels)
    bounded = jnp.tanh(z + shift) * half - offset
    rounded = bounded + jax.lax.stop_gradient(jnp.round(bounded) - bounded)
    return rounded / scale


def fsq_grid(levels: tuple[int, ...]):
    """``fsq``'s constants per dimension, (len(levels),) each: the tanh's half range, the offset of an
    even grid, the shift that centres it, and the scale that maps the integers to about [-1, 1]."""
    lv = jnp.asarray(levels, jnp.float32)
    half = (lv - 1.0) * (1.0 - 1e-3) / 2.0
    offset = jnp.where(jnp.asarray(levels) % 2 == 0, 0.5, 0.0)
    return half, offset, jnp.arctanh(offset / half), jnp.floor(lv / 2.0)


# --------------------------------------------------------------------------- transformer


def _heads(x: jax.Array, n_heads: int) -> jax.Array:
    """(..., T, d) -> (..., H, T, d/H)."""
    x = x.reshape(x.shape[:-1] + (n_heads, x.shape[-1] // n_heads))
    return jnp.swapaxes(x, -2, -3)


def attend(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
    """Softmax attention of q (..., H, T, dh) over prefix keys and values k, v (H, P, dh)."""
    w = jax.nn.softmax(jnp.einsum("...htd,hpd->...htp", q, k) / math.sqrt(q.shape[-1]), axis=-1)
    return jnp.einsum("...htp,hpd->...htd", w, v)


class Block(eqx.Module):
    """Pre-LN causal decoder block."""

    ln1: LayerNorm
    q: Any
    k: Any
    v: Any
    o: Any
    ln2: LayerNorm
    fc1: Any
    fc2: Any
    n_heads: int = eqx.field(static=True)

    def __call__(self, x: jax.Array, prefixes=()):
        """x (..., T, d); prefixes: ((scale, k (H, P, dh), v), ...) whose attention terms, times
        scale, are added to the output of this layer's attention before its "o" projection.
        Returns (x, k, v), k and v (..., H, T, dh)."""
        h = self.ln1(x)
        q, k, v = (_heads(f(h), self.n_heads) for f in (self.q, self.k, self.v))
        t, d = x.shape[-2], x.shape[-1]
        logits = jnp.einsum("...htd,...hsd->...hts", q, k) / math.sqrt(d // self.n_heads)  # (..., H, T, T)
        logits = jnp.where(jnp.tril(jnp.ones((t, t), bool)), logits, _NEG)
        att = jnp.einsum("...hts,...hsd->...htd", jax.nn.softmax(logits, axis=-1), v)  # (..., H, T, dh)
        if prefixes:
            extra = None
            for scale, pk, pv in prefixes:
                term = scale * attend(q, pk, pv)
                extra = term if extra is None else extra + term
            att = att + extra
        att = jnp.swapaxes(att, -2, -3)
        att = att.reshape(att.shape[:-2] + (d,))  # (..., T, d)
        x = x + self.o(att)
        x = x + self.fc2(_gelu(self.fc1(self.ln2(x))))
        return x, k, v


class Blocks(eqx.Module):
    """The Transformer's decoder blocks and final layer norm (the "backbone" site)."""

    blocks: tuple
    ln_f: LayerNorm

    def __call__(self, x: jax.Array, prefixes=()) -> jax.Array:
        """x (..., T, d); prefixes: ((scale (L, ...), k (L, H, P, dh), v), ...), one entry per layer."""
        for i, block in enumerate(self.blocks):
            x, _, _ = block(x, tuple((s[i], k[i], v[i]) for s, k, v in prefixes))
        return self.ln_f(x)

    def kv(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Keys and values each layer computes for x (P, d) as a causal sequence of its own:
        (L, H, P, dh) each."""
        ks, vs = [], []
        for block in self.blocks:
            x, k, v = block(x)
            ks.append(k)
            vs.append(v)
        return jnp.stack(ks), jnp.stack(vs)


class Embed(eqx.Module):
    """Positional (F + H, d) and modality (2, d) embeddings of the Transformer's tokens."""

    pos: Any
    mod: Any

    def __call__(self, ref: jax.Array, prop: jax.Array) -> jax.Array:
        """(..., F, d) reference and (..., H, d) proprioception tokens -> (..., F + H, d):
        ref_0 .. ref_{F-1}, prop_{t-H+1} .. prop_t."""
        ref = ref + self.mod[_MODALITY["ref_in"]]
        prop = prop + self.mod[_MODALITY["prop_in"]]
        return jnp.concatenate([ref, prop], axis=-2) + self.pos


class PromptSite(eqx.Module):
    """An in-site module that also presents learned prompt tokens to the Transformer's attention
    (PEFT prefix on a Transformer; ``study.policy.peft.Prompt``)."""

    @abc.abstractmethod
    def prompt(self, net) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(scale (L, H, 1, 1), k (L, H, P, dh), v (L, H, P, dh)) for ``net``'s backbone."""


def _prompts(net, sites) -> tuple:
    return tuple(m.prompt(net) for m in sites if isinstance(m, PromptSite))


# --------------------------------------------------------------------------- nets


def _check(obs, key: str, steps: int, dim: int):
    """obs[key] must end in (steps, dim)."""
    if key not in obs:
        raise ValueError(f"observation dict lacks {key!r}; has {sorted(obs)}")
    if tuple(obs[key].shape[-2:]) != (steps, dim):
        raise ValueError(f"obs[{key!r}] must end in (steps, dim) = {(steps, dim)}, got {tuple(obs[key].shape)}")


def _check_actor(spec: NetSpec, obs):
    _check(obs, "prop", spec.steps, spec.prop_dim)
    _check(obs, "ref", spec.ref_steps, spec.ref_dim)


def _check_critic(spec: NetSpec, obs):
    _check(obs, "priv", spec.steps, spec.priv_dim)
    _check(obs, "ref", spec.ref_steps, spec.ref_dim)


class _FlatActor(eqx.Module):
    """The fields of the actors that read flattened windows (MLP, Sonic): its four sites."""

    ref_in: Any
    prop_in: Any
    backbone: Any
    out: Any
    spec: NetSpec = eqx.field(static=True)


class MLPActor(_FlatActor):
    def __call__(self, obs) -> jax.Array:
        """Action mean (..., action_dim) from {"prop": (..., H, prop_dim), "ref": (..., F, ref_dim)}."""
        _check_actor(self.spec, obs)
        h = _gelu(self.ref_in(_flat(obs["ref"])) + self.prop_in(_flat(obs["prop"])))  # (..., hidden[0])
        return self.out(self.backbone(h))


class SonicActor(_FlatActor):
    """Motion encoder (ref_in) -> FSQ code; decoder (backbone) on [code, projected proprioception]."""

    def __call__(self, obs) -> jax.Array:
        _check_actor(self.spec, obs)
        s = self.spec
        z = self.ref_in(_flat(obs["ref"]))  # (..., code_dim)
        code = fsq(z.reshape(z.shape[:-1] + (s.fsq_codes, len(s.fsq_levels))), s.fsq_levels).reshape(z.shape)
        prop = _gelu(self.prop_in(_flat(obs["prop"])))  # (..., prop_embed)
        return self.out(self.backbone(jnp.concatenate([code, prop], -1)))


class TransformerActor(eqx.Module):
    ref_in: Any
    prop_in: Any
    embed: Embed
    backbone: Any
    out: Any
    spec: NetSpec = eqx.field(static=True)

    def __call__(self, obs) -> jax.Array:
        _check_actor(self.spec, obs)
        tokens = self.embed(self.ref_in(obs["ref"]), self.prop_in(obs["prop"]))
        x = self.backbone(tokens, _prompts(self, (self.ref_in, self.prop_in)))  # (..., F + H, d)
        return self.out(x[..., -1, :])  # the current step's (prop) token

    def prompt_kv(self, site: str, proj, tokens: jax.Array):
        """Per-layer keys and values of prompt tokens (P, din) in ``site``'s input space: through
        the site's projection ``proj`` and modality embedding, then the decoder blocks as a causal
        sequence of their own (a prompt before the window attends only to itself, so its keys
        and values do not depend on the observation). (L, H, P, dh) each."""
        return self.backbone.kv(proj(tokens) + self.embed.mod[_MODALITY[site]])


class MLPCritic(eqx.Module):
    in_: Any
    backbone: Any
    out: Any
    spec: NetSpec = eqx.field(static=True)

    def __call__(self, obs) -> jax.Array:
        """Value (...,) from {"priv": (..., H, priv_dim), "ref": (..., F, ref_dim)}."""
        _check_critic(self.spec, obs)
        priv, ref = self.in_(_flat(obs["priv"]), _flat(obs["ref"]))
        return self.out(self.backbone(_gelu(priv + ref)))[..., 0]


class TransformerCritic(eqx.Module):
    in_: Any
    embed: Embed
    backbone: Any
    out: Any
    spec: NetSpec = eqx.field(static=True)

    def __call__(self, obs) -> jax.Array:
        _check_critic(self.spec, obs)
        priv, ref = self.in_(obs["priv"], obs["ref"])
        x = self.backbone(self.embed(ref, priv), _prompts(self, (self.in_,)))  # (..., F + H, d)
        return self.out(x[..., -1, :])[..., 0]

    def prompt_kv(self, site: str, proj, tokens: jax.Array):
        """As the actor's; the critic's prompts live in its privileged-state input space."""
        return self.backbone.kv(proj.priv(tokens) + self.embed.mod[_MODALITY["prop_in"]])


class ActorCritic(eqx.Module):
    actor: Any
    critic: Any


# --------------------------------------------------------------------------- init


@dataclass(frozen=True)
class Rand:
    """A random leaf to be filled by ``materialize``: normal(0, scale) or uniform(-scale, scale)."""

    shape: tuple[int, ...]
    scale: float
    kind: str = "normal"


def name_of(path) -> tuple[str, ...]:
    """A parameter's name from its pytree key path (module docstring): containers left out,
    sequence entries as l0, l1, ..., the field ``in_`` as "in"."""
    out = []
    for e in path:
        if isinstance(e, jax.tree_util.GetAttrKey):
            if e.name not in _CONTAINERS:
                out.append("in" if e.name == "in_" else e.name)
        elif isinstance(e, jax.tree_util.SequenceKey):
            out.append(f"l{e.idx}")
        elif isinstance(e, jax.tree_util.DictKey):
            out.append(str(e.key))
        else:
            out.append(str(e))
    return tuple(out)


def materialize(tree: Any, key: jax.Array) -> Any:
    """Replace every ``Rand`` leaf of a pytree with random values from one draw, in name order.

    One ``jax.random.normal`` call for the whole tree: each separate call inlines its
    own threefry, and a few dozen of them make init compile for seconds.
    """
    is_rand = lambda x: isinstance(x, Rand)  # noqa: E731
    flat, treedef = jax.tree_util.tree_flatten_with_path(tree, is_leaf=is_rand)
    leaves = [x for _, x in flat]
    order = sorted((name_of(p), i) for i, (p, x) in enumerate(flat) if is_rand(x))
    if not order:
        return tree
    rands = [leaves[i] for _, i in order]
    sizes = [math.prod(r.shape) for r in rands]
    z_all = jax.random.normal(key, (sum(sizes),), jnp.float32)
    # normal -> uniform(-1, 1), once for the whole draw
    uniform = 2.0 * jax.scipy.special.ndtr(z_all) - 1.0 if any(r.kind == "uniform" for r in rands) else None
    start = 0
    for (_, i), r, n in zip(order, rands, sizes):
        leaves[i] = r.scale * (uniform if r.kind == "uniform" else z_all)[start:start + n].reshape(r.shape)
        start += n
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _linear(din: int, dout: int, gain: float = 1.0, fan_in: int | None = None) -> Linear:
    return Linear(w=Rand((din, dout), gain / math.sqrt(fan_in or din)), b=jnp.zeros((dout,), jnp.float32))


def _ln(d: int) -> LayerNorm:
    return LayerNorm(scale=jnp.ones((d,), jnp.float32), bias=jnp.zeros((d,), jnp.float32))


def _stack(widths: tuple[int, ...], act_last: bool = True) -> Stack:
    """Linears widths[i] -> widths[i+1]."""
    return Stack(tuple(_linear(widths[i], widths[i + 1]) for i in range(len(widths) - 1)), act_last)


def _mlp_critic(spec: NetSpec) -> MLPCritic:
    fan = spec.steps * spec.priv_dim + spec.ref_steps * spec.ref_dim  # one layer on the concatenation
    return MLPCritic(in_=CriticIn(priv=_linear(spec.steps * spec.priv_dim, spec.hidden[0], fan_in=fan),
                                  ref=_linear(spec.ref_steps * spec.ref_dim, spec.hidden[0], fan_in=fan)),
                     backbone=_stack(spec.hidden), out=_linear(spec.hidden[-1], 1), spec=spec)


def _blocks(spec: NetSpec) -> Blocks:
    d, f = spec.d_model, spec.ff_mult * spec.d_model
    return Blocks(blocks=tuple(Block(ln1=_ln(d), q=_linear(d, d), k=_linear(d, d), v=_linear(d, d), o=_linear(d, d),
                                     ln2=_ln(d), fc1=_linear(d, f), fc2=_linear(f, d), n_heads=spec.n_heads)
                               for _ in range(spec.n_layers)),
                  ln_f=_ln(d))


def _embed(spec: NetSpec) -> Embed:
    return Embed(pos=Rand((spec.ref_steps + spec.steps, spec.d_model), 0.02), mod=Rand((2, spec.d_model), 0.02))


def init(key: jax.Array, spec: NetSpec) -> ActorCritic:
    """Random networks for ``spec`` (jit it: one program)."""
    s, f, d = spec.steps, spec.ref_steps, spec.d_model
    if spec.backbone == "mlp":
        fan = f * spec.ref_dim + s * spec.prop_dim  # the two projections act as one layer on the concatenation
        actor = MLPActor(ref_in=_linear(f * spec.ref_dim, spec.hidden[0], fan_in=fan),
                         prop_in=_linear(s * spec.prop_dim, spec.hidden[0], fan_in=fan),
                         backbone=_stack(spec.hidden),
                         out=_linear(spec.hidden[-1], spec.action_dim, _ACTOR_OUT_GAIN), spec=spec)
        critic = _mlp_critic(spec)
    elif spec.backbone == "transformer":
        actor = TransformerActor(ref_in=_linear(spec.ref_dim, d), prop_in=_linear(spec.prop_dim, d),
                                 embed=_embed(spec), backbone=_blocks(spec),
                                 out=_linear(d, spec.action_dim, _ACTOR_OUT_GAIN), spec=spec)
        critic = TransformerCritic(in_=CriticIn(priv=_linear(spec.priv_dim, d), ref=_linear(spec.ref_dim, d)),
                                   embed=_embed(spec), backbone=_blocks(spec), out=_linear(d, 1), spec=spec)
    else:  # sonic
        actor = SonicActor(ref_in=_stack((f * spec.ref_dim,) + spec.enc_hidden + (spec.code_dim,), act_last=False),
                           prop_in=_linear(s * spec.prop_dim, spec.prop_embed),
                           backbone=_stack((spec.code_dim + spec.prop_embed,) + spec.hidden),
                           out=_linear(spec.hidden[-1], spec.action_dim, _ACTOR_OUT_GAIN), spec=spec)
        critic = _mlp_critic(spec)
    return materialize(ActorCritic(actor=actor, critic=critic), key)


# --------------------------------------------------------------------------- introspection


def linears(tree: Any) -> list[tuple[tuple[str, ...], Linear]]:
    """Every (name, Linear) of a network, in tree order."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree, is_leaf=lambda x: isinstance(x, Linear))
    return [(name_of(p), x) for p, x in flat if isinstance(x, Linear)]


def linear_sites(spec: NetSpec) -> dict[tuple[str, ...], str]:
    """{name: site} for every linear of the networks of ``spec`` (shapes only, no compute)."""
    shapes = jax.eval_shape(lambda k: init(k, spec), jax.random.key(0))
    return {name: name[1] for name, _ in linears(shapes)}


def param_count(tree: Any) -> int:
    """Number of scalars in a pytree of arrays (or ShapeDtypeStructs)."""
    return int(sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))
