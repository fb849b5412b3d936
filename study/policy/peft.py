"""Parameter-efficient fine-tuning (paper Sec. 3.3.2 and the ablations): LoRA, Adapter,
Prefix, plus the scratch and full fine-tuning baselines, and the injection scopes S1-S9.

Design: the delta parameters cover *every* site of both networks, and which sites are
in effect is data (``masks``): each site's contribution is multiplied by a 0/1 scope
mask, and LoRA's rank is a 0/1 mask over ``max_rank`` columns. So cells that differ
only in scope, rank or alpha share one compiled program and can be ``jax.vmap``-ed
together over their masks.

Every module starts as the identity, so the adapted policy starts as the pretrained one:

- LoRA on each linear of a site: ``y = x W + b + m * s * (x A diag(r)) B`` with A
  (din, max_rank) random, B (max_rank, dout) zero, r the rank mask and
  ``s = alpha / sum(r)`` (``alpha / sqrt(sum(r))`` with rsLoRA). The actor and the critic
  have their own rank and alpha (the released code: actor r64 / alpha 128, critic
  r32 / alpha 32, the defaults here).
- Adapter (bottleneck ``d -> adapter_dim -> d``, GELU, residual; down random, up zero)
  on each linear of a site: after the linear's output, except on "out" sites, where it
  sits on the head's input features instead. An adapter on the output itself would
  act on the 29-d action or the 1-d value, where a bottleneck is no bottleneck and the
  correction could not see the state; on the head's input it corrects the features.
- Prefix. Transformer: "backbone" sites get learned per-layer key/value prefix tokens
  (prefix_len per head); in-sites get learned prompt tokens in the site's input space,
  which pass through the frozen projection and blocks (``nets.prompt_kv``); "out" gets
  an additive input prefix like the MLP. Real tokens attend to the prefix in a
  separate softmax whose result is added to the attention output (the decomposed view
  of prefix tuning, He et al. 2022, without the rescaling of the real-token part):
  with value prefixes zero, and prompt gates (tanh, per layer and head) zero, it is
  exactly the pretrained network. MLP and Sonic have no token sequence to prepend to,
  so each linear of a site gets a learned additive prefix (zero init) on its input:
  a soft prompt in the site's input space. Through the frozen W it amounts to a shift
  of that linear's bias confined to the row space of W, which is the MLP's analogue
  of conditioning the input only (the paper finds prefix the weakest mechanism).

Masked-out modules get exactly zero gradients; with Adam (no weight decay) they stay
at their initial values.

``apply`` functions read only the *static* fields of ``PeftSpec`` (method, max_rank,
rslora, adapter_dim, prefix_len); rank, alpha and scope reach them through ``masks``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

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
    "init",
    "masks",
    "actor_apply",
    "critic_apply",
    "hooks",
    "split",
    "combine",
    "merge_lora",
    "count_params",
    "register_cli",
]

METHODS = ("scratch", "full", "lora", "adapter", "prefix")
PEFT_METHODS = ("lora", "adapter", "prefix")
SITES = nets.SITES
NO_SCOPE = "-"  # scratch and full train everything; results record their scope as "-"

Params = dict[str, Any]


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


# --------------------------------------------------------------------------- init and masks


def _adapter_pos(site: str) -> str:
    """Where the adapter of a linear sits: on the head's input for "out", else after the output."""
    return "pre" if site == "out" else "post"


def init(key: jax.Array, net_spec: nets.NetSpec, peft_spec: PeftSpec) -> Params:
    """Delta parameters for every site of both networks (empty for scratch and full).

    Layout mirrors the base tree: ``delta[net][site][...]``. LoRA and Adapter modules
    and MLP/Sonic prefixes sit at the path of their linear; Transformer prefixes at
    ``delta[net]["backbone"]["kv"]`` (k, v: (n_layers, H, P, dh)) and
    ``delta[net][in_site]`` (tokens (P, din), gate (n_layers, H)).
    """
    if not peft_spec.is_peft:
        return {}
    base = jax.eval_shape(lambda k: nets.init(k, net_spec), jax.random.key(0))
    delta: Params = {net: {site: {} for site in sites} for net, sites in SITES.items()}
    method, r, a, n_pre = peft_spec.method, peft_spec.max_rank, peft_spec.adapter_dim, peft_spec.prefix_len
    transformer = net_spec.backbone == "transformer"
    for path, lin in nets.iter_linears(base):
        site = path[1]
        din, dout = lin["w"].shape
        if method == "lora":
            # the usual LoRA A init, uniform(+-1/sqrt(fan_in)); B = 0 makes the start exact
            mod = {"A": nets.Rand((din, r), 1.0 / math.sqrt(din), "uniform"), "B": jnp.zeros((r, dout))}
        elif method == "adapter":
            d = din if _adapter_pos(site) == "pre" else dout
            mod = {"down": {"w": nets.Rand((d, a), 1.0 / math.sqrt(d)), "b": jnp.zeros((a,))},
                   "up": {"w": jnp.zeros((a, d)), "b": jnp.zeros((d,))}}
        else:  # prefix
            if transformer and site != "out":
                continue  # transformer in-sites and backbone get tokens, below
            mod = {"offset": jnp.zeros((din,))}
        _set(delta, path, mod)
    if method == "prefix" and transformer:
        L, H, dh = net_spec.n_layers, net_spec.n_heads, net_spec.head_dim
        dims = {"ref_in": net_spec.ref_dim, "prop_in": net_spec.prop_dim, "in": net_spec.priv_dim}
        for net, sites in SITES.items():
            delta[net]["backbone"] = {"kv": {"k": nets.Rand((L, H, n_pre, dh), 1.0), "v": jnp.zeros((L, H, n_pre, dh))}}
            for site in (s for s in sites if s in dims):
                # prompts live in normalized-observation space, so unit scale is in distribution
                delta[net][site] = {"tokens": nets.Rand((n_pre, dims[site]), 1.0), "gate": jnp.zeros((L, H))}
    return nets.materialize(delta, key)


def _set(tree: dict, path: tuple[str, ...], value: Any):
    for k in path[:-1]:
        tree = tree.setdefault(k, {})
    tree[path[-1]] = value


def masks(peft_spec: PeftSpec) -> Params:
    """Data that selects scope, rank and alpha inside one program.

    ``{"actor": {site: 0/1}, "critic": {site: 0/1}, "rank": {net: (max_rank,) first `rank`
    ones}, "alpha": {net: scalar}}``, all float32 arrays (stack several on a leading axis to
    vmap cells).
    """
    active = _active(peft_spec)
    out: Params = {net: {s: jnp.float32(s in active[net]) for s in sites} for net, sites in SITES.items()}
    ranks = {"actor": peft_spec.rank, "critic": peft_spec.critic_rank}
    out["rank"] = {n: (jnp.arange(peft_spec.max_rank) < r).astype(jnp.float32) for n, r in ranks.items()}
    out["alpha"] = {"actor": jnp.float32(peft_spec.alpha), "critic": jnp.float32(peft_spec.critic_alpha)}
    return out


def _lora_scale(m: Params, net: str, rslora: bool) -> jax.Array:
    n = jnp.sum(m["rank"][net])
    return m["alpha"][net] / (jnp.sqrt(n) if rslora else n)


# --------------------------------------------------------------------------- apply


def _gelu(x: jax.Array) -> jax.Array:
    return jax.nn.gelu(x, approximate=False)


def _attend(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
    """Softmax attention of q (..., H, T, dh) over a prefix k, v (H, P, dh)."""
    w = jax.nn.softmax(jnp.einsum("...htd,hpd->...htp", q, k) / math.sqrt(q.shape[-1]), axis=-1)
    return jnp.einsum("...htp,hpd->...htd", w, v)


def hooks(base: Params, delta: Params, m: Params, net_spec: nets.NetSpec, peft_spec: PeftSpec,
          net: str) -> nets.Hooks | None:
    """The ``nets.Hooks`` that inject ``delta`` (gated by masks ``m``) into network ``net``."""
    method = peft_spec.method
    if method not in PEFT_METHODS:
        return None

    if method == "lora":
        def linear(path, p, x):
            y = nets.dense(p, x)
            d = nets.get_path(delta, path)
            if d is None:
                return y
            gain = m[path[0]][path[1]] * _lora_scale(m, path[0], peft_spec.rslora)
            return y + gain * (((x @ d["A"]) * m["rank"][path[0]]) @ d["B"])  # (..., dout)
        return nets.Hooks(linear=linear)

    if method == "adapter":
        def linear(path, p, x):
            d = nets.get_path(delta, path)
            if d is None:
                return nets.dense(p, x)
            gate = m[path[0]][path[1]]
            if _adapter_pos(path[1]) == "pre":
                return nets.dense(p, x + gate * nets.dense(d["up"], _gelu(nets.dense(d["down"], x))))
            y = nets.dense(p, x)
            return y + gate * nets.dense(d["up"], _gelu(nets.dense(d["down"], y)))
        return nets.Hooks(linear=linear)

    # prefix
    def linear(path, p, x):
        d = nets.get_path(delta, path)
        if not isinstance(d, Mapping) or "offset" not in d:
            return nets.dense(p, x)
        return nets.dense(p, x + m[path[0]][path[1]] * d["offset"])

    if net_spec.backbone != "transformer":
        return nets.Hooks(linear=linear)

    in_sites = [s for s in SITES[net] if s not in ("backbone", "out")]
    prompts = {s: nets.prompt_kv(base, net_spec, net, s, delta[net][s]["tokens"]) for s in in_sites}

    def attention(net_name, layer, q):
        kv = delta[net_name]["backbone"]["kv"]
        extra = m[net_name]["backbone"] * _attend(q, kv["k"][layer], kv["v"][layer])
        for s, (k, v) in prompts.items():
            gate = jnp.tanh(delta[net_name][s]["gate"][layer])[:, None, None]  # (H, 1, 1)
            extra = extra + m[net_name][s] * gate * _attend(q, k[layer], v[layer])
        return extra

    return nets.Hooks(linear=linear, attention=attention)


def actor_apply(base: Params, delta: Params, m: Params, net_spec: nets.NetSpec, peft_spec: PeftSpec,
                obs: Mapping[str, jax.Array]) -> jax.Array:
    """Adapted action mean; equals ``nets.actor_apply(base, ...)`` for scratch and full."""
    return nets.actor_apply(base, net_spec, obs, hooks(base, delta, m, net_spec, peft_spec, "actor"))


def critic_apply(base: Params, delta: Params, m: Params, net_spec: nets.NetSpec, peft_spec: PeftSpec,
                 obs: Mapping[str, jax.Array]) -> jax.Array:
    """Adapted value; equals ``nets.critic_apply(base, ...)`` for scratch and full."""
    return nets.critic_apply(base, net_spec, obs, hooks(base, delta, m, net_spec, peft_spec, "critic"))


# --------------------------------------------------------------------------- partition


def split(peft_spec: PeftSpec, base: Params, delta: Params) -> tuple[Params, Params]:
    """(trainable, frozen): the base network for scratch/full, else the delta (base frozen).

    Build the optimizer over ``trainable`` only, so frozen parameters carry no state.
    """
    return (delta, base) if peft_spec.is_peft else (base, delta)


def combine(peft_spec: PeftSpec, trainable: Params, frozen: Params) -> tuple[Params, Params]:
    """Inverse of ``split``: (base, delta)."""
    return (frozen, trainable) if peft_spec.is_peft else (trainable, frozen)


def merge_lora(base: Params, delta: Params, m: Params, peft_spec: PeftSpec) -> Params:
    """Base parameters with ``W + m * s * A diag(r) B`` folded in (for export).

    The merged network, run without hooks, reproduces the LoRA-adapted outputs.
    """
    if not peft_spec.is_peft:
        return base
    if peft_spec.method != "lora":
        raise ValueError(f"only LoRA merges into the base weights; method is {peft_spec.method!r}")
    merged = jax.tree_util.tree_map(lambda x: x, base)  # fresh containers, shared leaves
    for path, lin in nets.iter_linears(base):
        d = nets.get_path(delta, path)
        if d is None:
            continue
        gain = m[path[0]][path[1]] * _lora_scale(m, path[0], peft_spec.rslora)
        _set(merged, path, {"w": lin["w"] + gain * ((d["A"] * m["rank"][path[0]]) @ d["B"]), "b": lin["b"]})
    return merged


# --------------------------------------------------------------------------- counting


def _added(path_site_mods: Any, method: str, rank: int, max_rank: int) -> int:
    """Added parameters of one site's delta subtree at the effective LoRA rank."""
    if method == "lora":
        return sum(math.prod(x.shape) * rank // max_rank for x in jax.tree_util.tree_leaves(path_site_mods))
    return nets.param_count(path_site_mods)


def count_params(net_spec: nets.NetSpec, peft_spec: PeftSpec) -> dict[str, Any]:
    """Trainable and total parameters as PEFT libraries report them.

    PEFT: trainable = modules of the active sites at the effective rank; total = base +
    those modules. Scratch/full: everything is trainable. ``sites`` is the per-site
    table (net, site, linears, base, added, trainable); the Transformer's embeddings
    are a row of their own (site "embed").
    """
    key = jax.random.key(0)
    base = jax.eval_shape(lambda k: nets.init(k, net_spec), key)
    delta = jax.eval_shape(lambda k: init(k, net_spec, peft_spec), key)
    active = _active(peft_spec)
    rows = []
    for net, sites in SITES.items():
        for site in sites + tuple(sorted(set(base[net]) - set(sites))):
            on = site in active[net] if peft_spec.is_peft else True
            rank = peft_spec.rank if net == "actor" else peft_spec.critic_rank
            added = _added(delta[net][site], peft_spec.method, rank, peft_spec.max_rank) \
                if peft_spec.is_peft and on and site in delta[net] else 0
            rows.append({
                "net": net, "site": site, "linears": sum(1 for _ in nets.iter_linears(base[net][site])),
                "base": nets.param_count(base[net][site]), "added": added,
                "trainable": on,
            })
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
