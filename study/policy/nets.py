"""Actor and critic networks (paper Sec. 3.2): MLP, causal Transformer and Sonic-style.

Parameters are plain nested dicts of arrays, ``{"actor": {...}, "critic": {...}}``.
Every linear layer is a dict ``{"w": (din, dout), "b": (dout,)}`` and its path starts
``(net, site, ...)``: the second key is its injection site (``SITES``), so PEFT finds
the linears of a site by walking ``params[net][site]``. The only top-level key that is
not a site is the Transformer's ``"embed"`` (positional and modality embeddings, no
linears). Layer norms live inside the ``"backbone"`` subtree.

Observations arrive already normalized (``study.schema``): ``steps`` = H history steps of
proprioception / privileged state, ``ref_steps`` = F future reference frames:

- actor: ``{"prop": (..., H, prop_dim), "ref": (..., F, ref_dim)}`` -> action mean
  ``(..., action_dim)``;
- critic: ``{"priv": (..., H, priv_dim), "ref": (..., F, ref_dim)}`` -> value ``(...,)``.

The MLP flattens each group and sums their input projections (one layer on the
concatenation); the Transformer reads F reference tokens then H proprioception tokens
(causal, the action from the last token); the Sonic-style encoder reads the F frames.
The critic's "in" site holds two linears, ``in/priv`` and ``in/ref``.

The apply functions take optional ``Hooks`` through which PEFT rewrites every linear
call and, for the Transformer, adds extra attention terms; without hooks they are the
plain networks. The Gaussian log-std of the policy is not part of these networks (the
trainer keeps it beside them).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

__all__ = [
    "BACKBONES",
    "SITES",
    "NetSpec",
    "Hooks",
    "init",
    "actor_apply",
    "critic_apply",
    "dense",
    "fsq",
    "Rand",
    "materialize",
    "linear_sites",
    "iter_linears",
    "get_path",
    "param_count",
    "prompt_kv",
]

BACKBONES = ("mlp", "transformer", "sonic")
SITES = {"actor": ("backbone", "ref_in", "prop_in", "out"), "critic": ("backbone", "in", "out")}
# Transformer actor: token order within a step is (ref, prop); index into embed["mod"].
_MODALITY = {"ref_in": 0, "prop_in": 1}
_ACTOR_OUT_GAIN = 0.01  # small initial actions, as PPO implementations do
_NEG = -1e30  # additive logit for masked (future) attention positions

Params = dict[str, Any]
Path = tuple[str, ...]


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


@dataclass(frozen=True)
class Hooks:
    """Optional rewrites of the plain forward pass (how PEFT injects itself).

    linear(path, p, x) -> y replaces ``dense(p, x)`` for the linear at ``path``.
    attention(net, layer, q) -> extra, with q (..., heads, T, head_dim), returns a term
    of the same shape added to the attention output of that layer before its "o"
    projection (Transformer only).
    """

    linear: Callable[[Path, Params, jax.Array], jax.Array] | None = None
    attention: Callable[[str, int, jax.Array], jax.Array] | None = None


# --------------------------------------------------------------------------- layers


def dense(p: Params, x: jax.Array) -> jax.Array:
    """The plain linear layer: x (..., din) @ w (din, dout) + b."""
    return x @ p["w"] + p["b"]


def _lin(p: Params, path: Path, x: jax.Array, hooks: Hooks | None) -> jax.Array:
    if hooks is not None and hooks.linear is not None:
        return hooks.linear(path, p, x)
    return dense(p, x)


@dataclass(frozen=True)
class Rand:
    """A random leaf to be filled by ``materialize``: normal(0, scale) or uniform(-scale, scale)."""

    shape: tuple[int, ...]
    scale: float
    kind: str = "normal"


def materialize(tree: Any, key: jax.Array) -> Any:
    """Replace every ``Rand`` leaf of a nested dict with random values from one draw.

    One ``jax.random.normal`` call for the whole tree: each separate call inlines its
    own threefry, and a few dozen of them make init compile for seconds.
    """
    leaves: list[tuple[tuple, Rand]] = []

    def collect(t, path):
        if isinstance(t, Rand):
            leaves.append((path, t))
        elif isinstance(t, Mapping):
            for k in sorted(t):
                collect(t[k], path + (k,))

    collect(tree, ())
    if not leaves:
        return tree
    sizes = [math.prod(r.shape) for _, r in leaves]
    flat = jax.random.normal(key, (sum(sizes),), jnp.float32)
    # normal -> uniform(-1, 1), once for the whole draw
    uniform = 2.0 * jax.scipy.special.ndtr(flat) - 1.0 if any(r.kind == "uniform" for _, r in leaves) else None
    out = _copy(tree)
    start = 0
    for (path, r), n in zip(leaves, sizes):
        z = (uniform if r.kind == "uniform" else flat)[start:start + n].reshape(r.shape)
        start += n
        node = out
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = r.scale * z
    return out


def _copy(tree: Any) -> Any:
    return {k: _copy(v) for k, v in tree.items()} if isinstance(tree, Mapping) else tree


def _linear_init(din: int, dout: int, gain: float = 1.0, fan_in: int | None = None) -> Params:
    return {"w": Rand((din, dout), gain / math.sqrt(fan_in or din)), "b": jnp.zeros((dout,), jnp.float32)}


def _ln_init(d: int) -> Params:
    return {"scale": jnp.ones((d,), jnp.float32), "bias": jnp.zeros((d,), jnp.float32)}


def _layer_norm(p: Params, x: jax.Array, eps: float = 1e-5) -> jax.Array:
    mu = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mu), axis=-1, keepdims=True)
    return (x - mu) * jax.lax.rsqrt(var + eps) * p["scale"] + p["bias"]


def _gelu(x: jax.Array) -> jax.Array:
    return jax.nn.gelu(x, approximate=False)


def _flat(x: jax.Array) -> jax.Array:
    """(..., steps, dim) -> (..., steps * dim)."""
    return x.reshape(x.shape[:-2] + (x.shape[-2] * x.shape[-1],))


def fsq(z: jax.Array, levels: tuple[int, ...]) -> jax.Array:
    """Finite scalar quantization of z (..., len(levels)) with a straight-through gradient.

    Each dimension is bounded by a shifted tanh to (L-1)/2 around a grid of L integers,
    rounded (identity gradient), and rescaled to about [-1, 1].
    """
    lv = jnp.asarray(levels, jnp.float32)
    half = (lv - 1.0) * (1.0 - 1e-3) / 2.0
    offset = jnp.where(jnp.asarray(levels) % 2 == 0, 0.5, 0.0)
    shift = jnp.arctanh(offset / half)
    bounded = jnp.tanh(z + shift) * half - offset
    rounded = bounded + jax.lax.stop_gradient(jnp.round(bounded) - bounded)
    return rounded / jnp.floor(lv / 2.0)


# --------------------------------------------------------------------------- init


def _mlp_stack(widths: tuple[int, ...]) -> Params:
    """Linears widths[i] -> widths[i+1], named l0, l1, ..."""
    return {f"l{i}": _linear_init(widths[i], widths[i + 1]) for i in range(len(widths) - 1)}


def _mlp_critic_init(spec: NetSpec) -> Params:
    fan = spec.steps * spec.priv_dim + spec.ref_steps * spec.ref_dim  # one layer on the concatenation
    return {
        "in": {"priv": _linear_init(spec.steps * spec.priv_dim, spec.hidden[0], fan_in=fan),
               "ref": _linear_init(spec.ref_steps * spec.ref_dim, spec.hidden[0], fan_in=fan)},
        "backbone": _mlp_stack(spec.hidden),
        "out": _linear_init(spec.hidden[-1], 1),
    }


def _blocks_init(spec: NetSpec) -> Params:
    d, f = spec.d_model, spec.ff_mult * spec.d_model
    out: Params = {
        f"l{i}": {
            "ln1": _ln_init(d),
            "q": _linear_init(d, d),
            "k": _linear_init(d, d),
            "v": _linear_init(d, d),
            "o": _linear_init(d, d),
            "ln2": _ln_init(d),
            "fc1": _linear_init(d, f),
            "fc2": _linear_init(f, d),
        }
        for i in range(spec.n_layers)
    }
    out["ln_f"] = _ln_init(d)
    return out


def init(key: jax.Array, spec: NetSpec) -> Params:
    """Random parameters ``{"actor": ..., "critic": ...}`` for ``spec`` (jit it: one program)."""
    s, f, d = spec.steps, spec.ref_steps, spec.d_model
    if spec.backbone == "mlp":
        fan = f * spec.ref_dim + s * spec.prop_dim  # the two projections act as one layer on the concatenation
        actor = {
            "ref_in": _linear_init(f * spec.ref_dim, spec.hidden[0], fan_in=fan),
            "prop_in": _linear_init(s * spec.prop_dim, spec.hidden[0], fan_in=fan),
            "backbone": _mlp_stack(spec.hidden),
            "out": _linear_init(spec.hidden[-1], spec.action_dim, _ACTOR_OUT_GAIN),
        }
        critic = _mlp_critic_init(spec)
    elif spec.backbone == "transformer":
        actor = {
            "ref_in": _linear_init(spec.ref_dim, d),
            "prop_in": _linear_init(spec.prop_dim, d),
            "embed": {"pos": Rand((f + s, d), 0.02), "mod": Rand((2, d), 0.02)},
            "backbone": _blocks_init(spec),
            "out": _linear_init(d, spec.action_dim, _ACTOR_OUT_GAIN),
        }
        critic = {
            "in": {"priv": _linear_init(spec.priv_dim, d), "ref": _linear_init(spec.ref_dim, d)},
            "embed": {"pos": Rand((f + s, d), 0.02), "mod": Rand((2, d), 0.02)},
            "backbone": _blocks_init(spec),
            "out": _linear_init(d, 1),
        }
    else:  # sonic
        actor = {
            "ref_in": _mlp_stack((f * spec.ref_dim,) + spec.enc_hidden + (spec.code_dim,)),
            "prop_in": _linear_init(s * spec.prop_dim, spec.prop_embed),
            "backbone": _mlp_stack((spec.code_dim + spec.prop_embed,) + spec.hidden),
            "out": _linear_init(spec.hidden[-1], spec.action_dim, _ACTOR_OUT_GAIN),
        }
        critic = _mlp_critic_init(spec)
    return materialize({"actor": actor, "critic": critic}, key)


# --------------------------------------------------------------------------- transformer


def _heads(x: jax.Array, n_heads: int) -> jax.Array:
    """(..., T, d) -> (..., H, T, d/H)."""
    x = x.reshape(x.shape[:-1] + (n_heads, x.shape[-1] // n_heads))
    return jnp.swapaxes(x, -2, -3)


def _block(p: Params, path: Path, x: jax.Array, spec: NetSpec, hooks: Hooks | None, layer: int):
    """Pre-LN causal decoder block on x (..., T, d). Returns (x, k, v), k/v (..., H, T, dh)."""
    h = _layer_norm(p["ln1"], x)
    q = _heads(_lin(p["q"], path + ("q",), h, hooks), spec.n_heads)
    k = _heads(_lin(p["k"], path + ("k",), h, hooks), spec.n_heads)
    v = _heads(_lin(p["v"], path + ("v",), h, hooks), spec.n_heads)
    t = x.shape[-2]
    logits = jnp.einsum("...htd,...hsd->...hts", q, k) / math.sqrt(spec.head_dim)  # (..., H, T, T)
    logits = jnp.where(jnp.tril(jnp.ones((t, t), bool)), logits, _NEG)
    att = jnp.einsum("...hts,...hsd->...htd", jax.nn.softmax(logits, axis=-1), v)  # (..., H, T, dh)
    if hooks is not None and hooks.attention is not None:
        att = att + hooks.attention(path[0], layer, q)
    att = jnp.swapaxes(att, -2, -3)
    att = att.reshape(att.shape[:-2] + (spec.d_model,))  # (..., T, d)
    x = x + _lin(p["o"], path + ("o",), att, hooks)
    h = _layer_norm(p["ln2"], x)
    x = x + _lin(p["fc2"], path + ("fc2",), _gelu(_lin(p["fc1"], path + ("fc1",), h, hooks)), hooks)
    return x, k, v


def _blocks(bp: Params, net: str, x: jax.Array, spec: NetSpec, hooks: Hooks | None) -> jax.Array:
    for i in range(spec.n_layers):
        x, _, _ = _block(bp[f"l{i}"], (net, "backbone", f"l{i}"), x, spec, hooks, i)
    return _layer_norm(bp["ln_f"], x)


def _tokens(ref: jax.Array, prop: jax.Array, emb: Params) -> jax.Array:
    """(..., F, d) reference and (..., H, d) proprioception tokens -> (..., F + H, d), with the
    positional and modality embeddings: ref_0 .. ref_{F-1}, prop_{t-H+1} .. prop_t."""
    ref = ref + emb["mod"][_MODALITY["ref_in"]]
    prop = prop + emb["mod"][_MODALITY["prop_in"]]
    return jnp.concatenate([ref, prop], axis=-2) + emb["pos"]


def _actor_tokens(a: Params, obs: Mapping[str, jax.Array], hooks: Hooks | None) -> jax.Array:
    """Actor tokens (..., F + H, d): the future reference frames, then the proprioception history."""
    ref = _lin(a["ref_in"], ("actor", "ref_in"), obs["ref"], hooks)
    prop = _lin(a["prop_in"], ("actor", "prop_in"), obs["prop"], hooks)
    return _tokens(ref, prop, a["embed"])


def prompt_kv(params: Params, spec: NetSpec, net: str, site: str, tokens: jax.Array):
    """Keys and values that learned prompt tokens present to each Transformer layer.

    tokens (P, din) live in the input space of ``site`` (an in-site): they go through
    that site's frozen projection (and modality embedding) and then through the frozen
    decoder blocks as a causal sequence of their own. Because a prompt placed before
    the window only attends to itself under a causal mask, its per-layer keys and
    values do not depend on the observation. Returns k, v each (n_layers, H, P, dh).
    """
    if spec.backbone != "transformer":
        raise ValueError(f"prompt_kv needs the transformer backbone, not {spec.backbone!r}")
    p = params[net]
    if net == "actor":
        x = dense(p[site], tokens) + p["embed"]["mod"][_MODALITY[site]]  # (P, d)
    else:  # the critic's prompts live in its privileged-state input space
        x = dense(p[site]["priv"], tokens) + p["embed"]["mod"][_MODALITY["prop_in"]]
    ks, vs = [], []
    for i in range(spec.n_layers):
        x, k, v = _block(p["backbone"][f"l{i}"], (net, "backbone", f"l{i}"), x, spec, None, i)
        ks.append(k)
        vs.append(v)
    return jnp.stack(ks), jnp.stack(vs)


# --------------------------------------------------------------------------- apply


def _check(obs: Mapping[str, jax.Array], key: str, steps: int, dim: int):
    """obs[key] must end in (steps, dim)."""
    if key not in obs:
        raise ValueError(f"observation dict lacks {key!r}; has {sorted(obs)}")
    if tuple(obs[key].shape[-2:]) != (steps, dim):
        raise ValueError(f"obs[{key!r}] must end in (steps, dim) = {(steps, dim)}, got {tuple(obs[key].shape)}")


def _mlp_stack_apply(p: Params, path: Path, h: jax.Array, n: int, hooks, act_last: bool = True) -> jax.Array:
    for i in range(n):
        h = _lin(p[f"l{i}"], path + (f"l{i}",), h, hooks)
        if act_last or i < n - 1:
            h = _gelu(h)
    return h


def actor_apply(params: Params, spec: NetSpec, obs: Mapping[str, jax.Array], hooks: Hooks | None = None) -> jax.Array:
    """Action mean (..., action_dim) from {"prop": (..., H, prop_dim), "ref": (..., F, ref_dim)}."""
    _check(obs, "prop", spec.steps, spec.prop_dim)
    _check(obs, "ref", spec.ref_steps, spec.ref_dim)
    a = params["actor"]
    if spec.backbone == "mlp":
        h = _gelu(_lin(a["ref_in"], ("actor", "ref_in"), _flat(obs["ref"]), hooks)
                  + _lin(a["prop_in"], ("actor", "prop_in"), _flat(obs["prop"]), hooks))  # (..., hidden[0])
        h = _mlp_stack_apply(a["backbone"], ("actor", "backbone"), h, len(spec.hidden) - 1, hooks)
        return _lin(a["out"], ("actor", "out"), h, hooks)
    if spec.backbone == "transformer":
        x = _blocks(a["backbone"], "actor", _actor_tokens(a, obs, hooks), spec, hooks)  # (..., F + H, d)
        return _lin(a["out"], ("actor", "out"), x[..., -1, :], hooks)  # current step's (prop) token
    # sonic: motion encoder -> FSQ code; decoder on [code, projected proprioception]
    z = _mlp_stack_apply(a["ref_in"], ("actor", "ref_in"), _flat(obs["ref"]), len(spec.enc_hidden) + 1, hooks,
                         act_last=False)  # (..., code_dim)
    code = fsq(z.reshape(z.shape[:-1] + (spec.fsq_codes, len(spec.fsq_levels))), spec.fsq_levels)
    code = code.reshape(z.shape)
    prop = _gelu(_lin(a["prop_in"], ("actor", "prop_in"), _flat(obs["prop"]), hooks))  # (..., prop_embed)
    h = _mlp_stack_apply(a["backbone"], ("actor", "backbone"), jnp.concatenate([code, prop], -1), len(spec.hidden),
                         hooks)
    return _lin(a["out"], ("actor", "out"), h, hooks)


def critic_apply(params: Params, spec: NetSpec, obs: Mapping[str, jax.Array], hooks: Hooks | None = None) -> jax.Array:
    """Value (...,) from {"priv": (..., H, priv_dim), "ref": (..., F, ref_dim)}."""
    _check(obs, "priv", spec.steps, spec.priv_dim)
    _check(obs, "ref", spec.ref_steps, spec.ref_dim)
    c = params["critic"]
    if spec.backbone == "transformer":
        ref = _lin(c["in"]["ref"], ("critic", "in", "ref"), obs["ref"], hooks)
        priv = _lin(c["in"]["priv"], ("critic", "in", "priv"), obs["priv"], hooks)
        x = _blocks(c["backbone"], "critic", _tokens(ref, priv, c["embed"]), spec, hooks)  # (..., F + H, d)
        return _lin(c["out"], ("critic", "out"), x[..., -1, :], hooks)[..., 0]
    h = _gelu(_lin(c["in"]["priv"], ("critic", "in", "priv"), _flat(obs["priv"]), hooks)
              + _lin(c["in"]["ref"], ("critic", "in", "ref"), _flat(obs["ref"]), hooks))
    h = _mlp_stack_apply(c["backbone"], ("critic", "backbone"), h, len(spec.hidden) - 1, hooks)
    return _lin(c["out"], ("critic", "out"), h, hooks)[..., 0]


# --------------------------------------------------------------------------- introspection


def _is_linear(x: Any) -> bool:
    return isinstance(x, Mapping) and set(x) == {"w", "b"}


def iter_linears(tree: Params, prefix: Path = ()) -> Iterator[tuple[Path, Params]]:
    """All (path, linear) pairs of a parameter tree, in a stable (sorted) order."""
    if _is_linear(tree):
        yield prefix, tree
        return
    if isinstance(tree, Mapping):
        for k in sorted(tree):
            yield from iter_linears(tree[k], prefix + (k,))


def get_path(tree: Params, path: Path) -> Any:
    """tree[path[0]][path[1]]...; None where a key is missing."""
    for k in path:
        if not isinstance(tree, Mapping) or k not in tree:
            return None
        tree = tree[k]
    return tree


def linear_sites(spec: NetSpec) -> dict[Path, str]:
    """{path: site} for every linear of the networks of ``spec`` (shapes only, no compute)."""
    shapes = jax.eval_shape(lambda k: init(k, spec), jax.random.key(0))
    return {path: path[1] for path, _ in iter_linears(shapes)}


def param_count(tree: Any) -> int:
    """Number of scalars in a pytree of arrays (or ShapeDtypeStructs)."""
    return int(sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))
