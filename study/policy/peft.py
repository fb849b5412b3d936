"""Parameter-efficient fine-tuning (paper Sec. 3.3.2 and the ablations): LoRA, Adapter,
Prefix, plus the scratch and full fine-tuning baselines, and the injection scopes S1-S9.

Design: ``adapt`` wraps the linears of *every* site of both networks (``study.policy.nets``)
in a module of the method (``eqx.tree_at``), and which sites are in effect is data: each
wrapper holds its site's 0/1 scope mask ``on``, and LoRA's rank is a 0/1 mask over
``max_rank`` columns. So cells that differ only in scope, rank or alpha share one compiled
program and can be ``jax.vmap``-ed together over their masks (``masks``).
``partition`` splits an adapted network into what trains (the wrappers' own parameters;
everything for scratch and full) and what stays frozen (the base network and the masks),
with ``eqx.partition``; ``eqx.combine`` puts them back together.

Every module starts as the identity, so the adapted policy starts as the pretrained one:

- LoRA on each linear of a site: ``y = x W + b + on * s * (x A diag(r)) B`` with A
  (din, max_rank) random, B (max_rank, dout) zero, r the rank mask and
  ``s = alpha / sum(r)`` (``alpha / sqrt(sum(r))`` with rsLoRA). The actor and the critic
  have their own rank and alpha (the released code: actor r64 / alpha 128, critic
  r32 / alpha 32, the defaults here).
- Adapter (bottleneck ``d -> adapter_dim -> d``, GELU, residual; down random, up zero)
  on each linear of a site: after the linear's output, except on "out" sites, where it
  sits on the head's input features instead. An adapter on the output itself would
  act on the 29-d action or the 1-d value, where a bottleneck is no bottleneck and the
  correction could not see the state; on the head's input it corrects the features.
- Prefix. Transformer: the "backbone" site gets learned per-layer key/value prefix tokens
  (prefix_len per head, ``PrefixBlocks``); in-sites get learned prompt tokens in the site's
  input space (``Prompt``), which pass through the frozen projection and blocks; "out" gets
  an additive input prefix like the MLP. Real tokens attend to the prefix in a
  separate softmax whose result is added to the attention output (the decomposed view
  of prefix tuning, He et al. 2022, without the rescaling of the real-token part):
  with value prefixes zero, and prompt gates (tanh, per layer and head) zero, it is
  exactly the pretrained network. MLP and Sonic have no token sequence to prepend to,
  so each linear of a site gets a learned additive prefix (zero init) on its input
  (``Offset``): a soft prompt in the site's input space. Through the frozen W it amounts
  to a shift of that linear's bias confined to the row space of W, which is the MLP's
  analogue of conditioning the input only (the paper finds prefix the weakest mechanism).

Masked-out modules get exactly zero gradients; with Adam (no weight decay) they stay
at their initial values. A wrapper's parameters are named as its linear's with their own
field added (``actor/backbone/l0/A``; ``nets.name_of``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from study import schema as obs_mod
from study.schema import SCOPES
from study.policy import nets
from study.robots.config import BODY_KEYS

__all__ = [
    "METHODS",
    "PEFT_METHODS",
    "SCOPES",
    "PeftSpec",
    "LoRA",
    "Adapter",
    "Offset",
    "PrefixBlocks",
    "Prompt",
    "masks",
    "adapt",
    "partition",
    "roles",
    "unwrap",
    "merge_lora",
    "count_params",
    "register_cli",
]

METHODS = ("scratch", "full", "lora", "adapter", "prefix")
PEFT_METHODS = ("lora", "adapter", "prefix")
SITES = nets.SITES
NO_SCOPE = "-"  # scratch and full train everything; results record their scope as "-"


# --------------------------------------------------------------------------- spec


@dataclass(frozen=True)
class PeftSpec:
    """How a pretrained policy is adapted. Hashable (usable as a static jit argument).

    rank / critic_rank: LoRA's effective rank on the actor / critic (data, <= max_rank, the
    static width of A and B). alpha / critic_alpha: LoRA scale numerators (data); rslora
    scales by alpha/sqrt(rank) instead of alpha/rank. adapter_dim: adapter bottleneck
    width. prefix_len: prefix/prompt tokens.
    scope: S1..S9 (``"-"`` allowed for scratch and full).
    """

    method: str
    rank: int = 64
    max_rank: int = 64
    alpha: float = 128.0
    critic_rank: int = 32
    critic_alpha: float = 32.0
    rslora: bool = False
    adapter_dim: int = 32
    prefix_len: int = 4
    scope: str = "S7"

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown PEFT method {self.method!r}; valid: {', '.join(METHODS)}")
        valid_scopes = tuple(SCOPES) + ((NO_SCOPE,) if self.method not in PEFT_METHODS else ())
        if self.scope not in valid_scopes:
            raise ValueError(f"unknown scope {self.scope!r} for method {self.method!r}; "
                             f"valid: {', '.join(valid_scopes)}")
        for name in ("rank", "critic_rank", "max_rank", "adapter_dim", "prefix_len"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise ValueError(f"PeftSpec.{name} must be a positive int, got {v!r}")
            object.__setattr__(self, name, int(v))  # numpy ints from configs hash like ints
        for name in ("rank", "critic_rank"):
            if getattr(self, name) > self.max_rank:
                raise ValueError(f"PeftSpec.{name} ({getattr(self, name)}) exceeds max_rank ({self.max_rank}); "
                                 "raise max_rank")
        for name in ("alpha", "critic_alpha"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, numbers.Real) and math.isfinite(v) and v > 0):
                raise ValueError(f"PeftSpec.{name} must be a positive finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        if not isinstance(self.rslora, bool):
            raise ValueError(f"PeftSpec.rslora must be a bool, got {self.rslora!r}")

    @property
    def is_peft(self) -> bool:
        return self.method in PEFT_METHODS

    def static(self) -> PeftSpec:
        """The fields that shape the program, with data fields set to fixed values.

        Cells whose ``static()`` are equal can share one compiled, vmapped program.
        """
        return dataclasses.replace(self, rank=1, alpha=1.0, critic_rank=1, critic_alpha=1.0,
                                   scope="S9" if self.is_peft else NO_SCOPE)

    def replace(self, **kw) -> PeftSpec:
        return dataclasses.replace(self, **kw)


def _active(spec: PeftSpec) -> dict[str, tuple[str, ...]]:
    return dict(SITES) if spec.scope == NO_SCOPE else SCOPES[spec.scope]


def masks(peft_spec: PeftSpec) -> dict:
    """Data that selects scope, rank and alpha inside one program.

    ``{"actor": {site: 0/1}, "critic": {site: 0/1}, "rank": {net: (max_rank,) first `rank`
    ones}, "alpha": {net: scalar}}``, all float32 arrays (stack several on a leading axis to
    vmap cells).
    """
    active = _active(peft_spec)
    out = {net: {s: jnp.float32(s in active[net]) for s in sites} for net, sites in SITES.items()}
    ranks = {"actor": peft_spec.rank, "critic": peft_spec.critic_rank}
    out["rank"] = {n: (jnp.arange(peft_spec.max_rank) < r).astype(jnp.float32) for n, r in ranks.items()}
    out["alpha"] = {"actor": jnp.float32(peft_spec.alpha), "critic": jnp.float32(peft_spec.critic_alpha)}
    return out


# --------------------------------------------------------------------------- wrappers
# Each wrapper names its own trainable fields (DELTA) and its mask fields (MASKS); the rest of
# its leaves belong to the wrapped, frozen module ``base``.


def _gelu(x: jax.Array) -> jax.Array:
    return jax.nn.gelu(x, approximate=False)


class LoRA(eqx.Module):
    """``base(x) + on * s * ((x A) * rank) B`` on a linear (module docstring)."""

    DELTA = ("A", "B")
    MASKS = ("on", "rank", "alpha")

    base: nets.Linear
    A: Any  # (din, max_rank)
    B: Any  # (max_rank, dout)
    on: Any  # () scope mask
    rank: Any  # (max_rank,) rank mask
    alpha: Any  # () scale numerator
    rslora: bool = eqx.field(static=True, default=False)

    def gain(self) -> jax.Array:
        n = jnp.sum(self.rank)
        return self.on * (self.alpha / (jnp.sqrt(n) if self.rslora else n))

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.base(x) + self.gain() * (((x @ self.A) * self.rank) @ self.B)  # (..., dout)

    def merged(self) -> nets.Linear:
        """The linear with ``on * s * A diag(rank) B`` folded into its weight."""
        return nets.Linear(w=self.base.w + self.gain() * ((self.A * self.rank) @ self.B), b=self.base.b)


class Adapter(eqx.Module):
    """Bottleneck residual on a linear's output (``pre`` False) or on its input ("out" sites)."""

    DELTA = ("down", "up")
    MASKS = ("on",)

    base: nets.Linear
    down: nets.Linear  # d -> adapter_dim
    up: nets.Linear  # adapter_dim -> d
    on: Any
    pre: bool = eqx.field(static=True, default=False)

    def __call__(self, x: jax.Array) -> jax.Array:
        if self.pre:
            return self.base(x + self.on * self.up(_gelu(self.down(x))))
        y = self.base(x)
        return y + self.on * self.up(_gelu(self.down(y)))


class Offset(eqx.Module):
    """A learned additive prefix on a linear's input (Prefix on the MLP, Sonic and "out" sites)."""

    DELTA = ("offset",)
    MASKS = ("on",)

    base: nets.Linear
    offset: Any  # (din,)
    on: Any

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.base(x + self.on * self.offset)


class PrefixBlocks(eqx.Module):
    """Learned per-layer key/value prefixes on the Transformer's blocks (the "backbone" site)."""

    DELTA = ("k", "v")
    MASKS = ("on",)

    base: nets.Blocks
    k: Any  # (L, H, P, dh)
    v: Any  # (L, H, P, dh)
    on: Any

    def __call__(self, x: jax.Array, prefixes=()) -> jax.Array:
        own = (jnp.broadcast_to(self.on, self.k.shape[:1]), self.k, self.v)
        return self.base(x, (own,) + tuple(prefixes))

    def kv(self, x: jax.Array):
        return self.base.kv(x)


class Prompt(nets.PromptSite):
    """Learned prompt tokens in an in-site's input space (Prefix on a Transformer's ref_in,
    prop_in and the critic's in); the site's own projection is unchanged."""

    DELTA = ("tokens", "gate")
    MASKS = ("on",)

    base: Any  # the site's module: a Linear, or the critic's CriticIn
    tokens: Any  # (P, din)
    gate: Any  # (L, H), through tanh
    on: Any
    site: str = eqx.field(static=True, default="prop_in")

    def __call__(self, *x):
        return self.base(*x)

    def prompt(self, net):
        k, v = net.prompt_kv(self.site, self.base, self.tokens)
        return self.on * jnp.tanh(self.gate)[..., None, None], k, v


WRAPPERS = (LoRA, Adapter, Offset, PrefixBlocks, Prompt)


def _is_wrapper(x) -> bool:
    return isinstance(x, WRAPPERS)


# --------------------------------------------------------------------------- adapt and partition


def _wrap_linears(sub, wrap):
    return jax.tree.map(lambda x: wrap(x) if isinstance(x, nets.Linear) else x, sub,
                        is_leaf=lambda x: isinstance(x, nets.Linear))


def _wrap_site(sub, net: str, site: str, spec: PeftSpec, m: dict, net_spec: nets.NetSpec):
    on = m[net][site]
    r, a, n_pre = spec.max_rank, spec.adapter_dim, spec.prefix_len
    if spec.method == "lora":
        # the usual LoRA A init, uniform(+-1/sqrt(fan_in)); B = 0 makes the start exact
        return _wrap_linears(sub, lambda lin: LoRA(
            base=lin, A=nets.Rand((lin.w.shape[0], r), 1.0 / math.sqrt(lin.w.shape[0]), "uniform"),
            B=jnp.zeros((r, lin.w.shape[1])), on=on, rank=m["rank"][net], alpha=m["alpha"][net],
            rslora=spec.rslora))
    if spec.method == "adapter":
        def adapter(lin):
            pre = site == "out"  # on the head's input; elsewhere after the linear's output
            d = lin.w.shape[0] if pre else lin.w.shape[1]
            return Adapter(base=lin, down=nets.Linear(w=nets.Rand((d, a), 1.0 / math.sqrt(d)), b=jnp.zeros((a,))),
                           up=nets.Linear(w=jnp.zeros((a, d)), b=jnp.zeros((d,))), on=on, pre=pre)
        return _wrap_linears(sub, adapter)
    # prefix
    if net_spec.backbone != "transformer" or site == "out":
        return _wrap_linears(sub, lambda lin: Offset(base=lin, offset=jnp.zeros((lin.w.shape[0],)), on=on))
    L, H, dh = net_spec.n_layers, net_spec.n_heads, net_spec.head_dim
    if site == "backbone":
        return PrefixBlocks(base=sub, k=nets.Rand((L, H, n_pre, dh), 1.0), v=jnp.zeros((L, H, n_pre, dh)), on=on)
    din = {"ref_in": net_spec.ref_dim, "prop_in": net_spec.prop_dim, "in": net_spec.priv_dim}[site]
    # prompts live in normalized-observation space, so unit scale is in distribution
    return Prompt(base=sub, tokens=nets.Rand((n_pre, din), 1.0), gate=jnp.zeros((L, H)), on=on, site=site)


def adapt(key: jax.Array, model: nets.ActorCritic, spec: PeftSpec, m: dict) -> nets.ActorCritic:
    """``model`` with every linear (and, for a Transformer's prefix, every backbone and in-site)
    wrapped in the method's module, gated by masks ``m`` (``masks``); unchanged for scratch and
    full. ``key`` draws the wrappers' random initial values."""
    if not spec.is_peft:
        return model
    net_spec = model.actor.spec
    for net, sites in SITES.items():
        for site in sites:
            where = lambda t, net=net, site=site: getattr(getattr(t, net), nets.site_field(site))  # noqa: E731
            model = eqx.tree_at(where, model, _wrap_site(where(model), net, site, spec, m, net_spec))
    return nets.materialize(model, key)


def roles(model) -> Any:
    """The role of every leaf of an adapted network: "delta" (a wrapper's own parameter),
    "mask" or "base" (the wrapped network)."""
    def of(x):
        if not _is_wrapper(x):
            return jax.tree.map(lambda _: "base", x)
        fields = x.DELTA + x.MASKS
        return eqx.tree_at(lambda w: tuple(getattr(w, n) for n in fields), jax.tree.map(lambda _: "base", x),
                           tuple(jax.tree.map(lambda _, n=n: "delta" if n in x.DELTA else "mask", getattr(x, n))
                                 for n in fields))
    return jax.tree.map(of, model, is_leaf=_is_wrapper)


def partition(model, spec: PeftSpec):
    """(trainable, frozen) halves of a network (``eqx.partition``; ``eqx.combine`` inverts it):
    PEFT trains the wrappers' parameters, the base network and the masks stay frozen;
    scratch and full train everything. Build the optimizer over ``trainable`` only, so
    frozen parameters carry no state."""
    if not spec.is_peft:
        return eqx.partition(model, True)
    return eqx.partition(model, jax.tree.map(lambda r: r == "delta", roles(model)))


def unwrap(model):
    """The network without its PEFT wrappers: the base network they adapt."""
    return jax.tree.map(lambda x: x.base if _is_wrapper(x) else x, model, is_leaf=_is_wrapper)


def merge_lora(model):
    """The network with every LoRA folded into its linear (for export): run without wrappers it
    reproduces the adapted outputs. Other PEFT methods do not merge."""
    others = [type(x).__name__ for x in jax.tree.leaves(model, is_leaf=_is_wrapper)
              if _is_wrapper(x) and not isinstance(x, LoRA)]
    if others:
        raise ValueError(f"only LoRA merges into the base weights; the network has {others[0]} modules")
    return jax.tree.map(lambda x: x.merged() if isinstance(x, LoRA) else x, model,
                        is_leaf=lambda x: isinstance(x, LoRA))


# --------------------------------------------------------------------------- counting


def _site(model, net: str, site: str):
    return getattr(getattr(model, net), nets.site_field(site))


def _net_fields(net_module) -> tuple[str, ...]:
    """A net's parameter fields as names ("in_" as "in")."""
    return tuple("in" if f.name == "in_" else f.name for f in dataclasses.fields(net_module)
                 if not f.metadata.get("static", False))


def count_params(net_spec: nets.NetSpec, peft_spec: PeftSpec) -> dict[str, Any]:
    """Trainable and total parameters as PEFT libraries report them.

    PEFT: trainable = modules of the active sites at the effective rank; total = base +
    those modules. Scratch/full: everything is trainable. ``sites`` is the per-site
    table (net, site, linears, base, added, trainable); the Transformer's embeddings
    are a row of their own (site "embed").
    """
    key = jax.random.key(0)
    base = jax.eval_shape(lambda k: nets.init(k, net_spec), key)
    adapted = jax.eval_shape(lambda k: adapt(k, nets.init(k, net_spec), peft_spec, masks(peft_spec)), key)
    active = _active(peft_spec)
    rows = []
    for net, sites in SITES.items():
        fields = _net_fields(getattr(base, net))
        for site in sites + tuple(sorted(set(fields) - set(sites))):
            on = site in active[net] if peft_spec.is_peft else True
            rank = peft_spec.rank if net == "actor" else peft_spec.critic_rank
            added = 0
            if peft_spec.is_peft and on:
                sub = _site(adapted, net, site)
                deltas = [x for x, r in zip(jax.tree.leaves(sub), jax.tree.leaves(roles(sub))) if r == "delta"]
                scale = (lambda n: n * rank // peft_spec.max_rank) if peft_spec.method == "lora" else (lambda n: n)
                added = sum(scale(math.prod(x.shape)) for x in deltas)
            rows.append({"net": net, "site": site, "linears": len(nets.linears(_site(base, net, site))),
                         "base": nets.param_count(_site(base, net, site)), "added": added, "trainable": on})
    base_total = sum(r["base"] for r in rows)
    added_total = sum(r["added"] for r in rows)
    trainable = added_total if peft_spec.is_peft else base_total
    total = base_total + added_total
    return {"trainable": trainable, "total": total, "base": base_total,
            "trainable_pct": 100.0 * trainable / total, "sites": rows}


# --------------------------------------------------------------------------- CLI


def _int_tuple(s: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in s.split(",") if v.strip())
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected comma-separated ints, got {s!r}") from e


def register_cli(subparsers) -> None:
    """``study peft``: per-site parameter table of a backbone under a PEFT method and scope."""
    p = subparsers.add_parser("peft", help="per-site trainable-parameter table of a PEFT configuration",
                              description="Per-site parameter table (defaults: G1 tracking dims).")
    p.add_argument("--backbone", default="mlp", choices=nets.BACKBONES)
    p.add_argument("--method", default="lora", choices=METHODS)
    p.add_argument("--rank", type=int, default=64, help="actor LoRA rank (default: %(default)s, the released code's)")
    p.add_argument("--alpha", type=float, default=128.0, help="actor LoRA alpha (default: %(default)s)")
    p.add_argument("--critic-rank", type=int, default=32, help="critic LoRA rank (default: %(default)s)")
    p.add_argument("--critic-alpha", type=float, default=32.0, help="critic LoRA alpha (default: %(default)s)")
    p.add_argument("--max-rank", type=int, default=64)
    p.add_argument("--rslora", action="store_true")
    p.add_argument("--adapter-dim", type=int, default=32)
    p.add_argument("--prefix-len", type=int, default=4)
    p.add_argument("--scope", default="S7", help=f"one of {', '.join(SCOPES)}")
    p.add_argument("--all-scopes", action="store_true", help="print S1..S9 side by side")
    # G1 tracking task (study.schema): 29 joints, the tracked bodies of study.robots.model.BODY_KEYS
    g1 = obs_mod.dims(29, len(BODY_KEYS))
    p.add_argument("--steps", type=int, default=10, help="history length H (env.history)")
    p.add_argument("--ref-steps", type=int, default=10, help="future reference frames F (env.future_frames)")
    p.add_argument("--prop-dim", type=int, default=g1.prop)
    p.add_argument("--ref-dim", type=int, default=g1.ref)
    p.add_argument("--priv-dim", type=int, default=g1.priv)
    p.add_argument("--action-dim", type=int, default=29)
    p.add_argument("--hidden", type=_int_tuple, default=(512, 256, 128))
    p.add_argument("--d-model", type=int, default=128)
    p.add_argument("--n-layers", type=int, default=2)
    p.add_argument("--n-heads", type=int, default=4)
    p.set_defaults(func=_cmd_peft)


def _cmd_peft(args) -> int:
    try:
        net_spec = nets.NetSpec(args.backbone, steps=args.steps, ref_steps=args.ref_steps, prop_dim=args.prop_dim,
                                ref_dim=args.ref_dim,
                                priv_dim=args.priv_dim, action_dim=args.action_dim, hidden=args.hidden,
                                d_model=args.d_model, n_layers=args.n_layers, n_heads=args.n_heads)
        spec = PeftSpec(args.method, rank=args.rank, max_rank=args.max_rank, alpha=args.alpha,
                        critic_rank=args.critic_rank, critic_alpha=args.critic_alpha, rslora=args.rslora,
                        adapter_dim=args.adapter_dim, prefix_len=args.prefix_len,
                        scope=args.scope if args.method in PEFT_METHODS else NO_SCOPE)
    except ValueError as e:
        print(f"error: {e}")
        return 2
    print(f"backbone {net_spec.backbone}  method {spec.method}"
          + (f"  rank {spec.rank}" + ("  rsLoRA" if spec.rslora else "") if spec.method == "lora" else "")
          + (f"  adapter_dim {spec.adapter_dim}" if spec.method == "adapter" else "")
          + (f"  prefix_len {spec.prefix_len}" if spec.method == "prefix" else ""))
    if args.all_scopes and spec.is_peft:
        print(_scopes_table(net_spec, spec))
    else:
        print(_site_table(count_params(net_spec, spec), spec))
    return 0


def _site_table(c: dict, spec: PeftSpec) -> str:
    head = ("net", "site", "linears", "base params", "added params", "trainable")
    rows = [(r["net"], r["site"], str(r["linears"]), f"{r['base']:,}", f"{r['added']:,}",
             "yes" if r["trainable"] else "no") for r in c["sites"]]
    widths = [max(len(x[i]) for x in [head] + rows) for i in range(len(head))]
    fmt = lambda x: "  ".join(v.ljust(w) if i < 2 else v.rjust(w) for i, (v, w) in enumerate(zip(x, widths)))
    lines = [f"scope {spec.scope}", fmt(head)] + [fmt(r) for r in rows]
    lines.append(f"trainable {c['trainable']:,} / total {c['total']:,} = {c['trainable_pct']:.2f} %")
    return "\n".join(lines)


def _scopes_table(net_spec: nets.NetSpec, spec: PeftSpec) -> str:
    counts = {s: count_params(net_spec, spec.replace(scope=s)) for s in SCOPES}
    labels = [f"{r['net']}/{r['site']}" for r in counts["S1"]["sites"] if r["site"] in SITES[r["net"]]]
    rows = []
    for lab in labels:
        cells = []
        for s in SCOPES:
            r = next(r for r in counts[s]["sites"] if f"{r['net']}/{r['site']}" == lab)
            cells.append(f"{r['added']:,}" if r["trainable"] else ".")
        rows.append([lab] + cells)
    rows.append(["trainable"] + [f"{counts[s]['trainable']:,}" for s in SCOPES])
    rows.append(["total"] + [f"{counts[s]['total']:,}" for s in SCOPES])
    rows.append(["trainable %"] + [f"{counts[s]['trainable_pct']:.2f}" for s in SCOPES])
    head = ["site (added params)"] + list(SCOPES)
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    fmt = lambda r: "  ".join(v.ljust(w) if i == 0 else v.rjust(w) for i, (v, w) in enumerate(zip(r, widths)))
    return "\n".join([fmt(head)] + [fmt(r) for r in rows])
