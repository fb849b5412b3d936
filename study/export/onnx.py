"""The target robot's actor as one ONNX graph, built from a policy file's weights (``study export-onnx``).

The graph computes what evaluation deploys (``train.make_train``'s ``act`` with no sampling, then
``Env.ctrl``), from the target's observation to its joint-position targets:

1. the observation: one float32 input ``obs`` (batch, D), the actor's terms (``schema.PROP_TERMS``
   then ``schema.REF_TERMS``) one after another, each ``(steps, size)`` row-major (history terms
   oldest step first, reference terms nearest frame first; ``obs_layout``, ``flatten_obs``);
2. the alignment's observation map (``schema.to_source``): joint terms times ``Phi^T``, the last
   action times ``Phi_action^T``, into the source's ``prop`` (H, d_prop) and ``ref`` (F, d_ref);
3. the observation normalizer (``ppo.norm_apply``: (x - mean) / (std + 0.01), clipped to +-10);
4. the source network's actor with its PEFT modules: LoRA merged into the weights
   (``peft.merge_lora``), Adapter and Prefix kept as layers (a Transformer's prefix and prompt
   keys and values, which do not depend on the observation, as constants); modules outside
   the scope (mask 0) are left out, which is exact;
5. the action map back (``Phi_action_plus``), the clip to +-100 of ``Env.step`` -> output
   ``action`` (the target's action units; the next observation's ``last_action``), and
   ``default_joint_pos + action_scale * action`` -> output ``joint_pos_target`` (rad).

The graph is built with the ``onnx`` package's helper API (opset ``OPSET``) and run with
onnxruntime. Its ``metadata_props`` hold what a controller needs (``METADATA_KEYS``; JSON values):
joint names in order, kp, kd, action scale, default pose, control period and the observation
layout. MLP, Transformer and Sonic-style actors; every method (scratch, full, lora, adapter, prefix).
``policy_file`` is the policy file's path as given to ``export`` (a relative path stays relative, so
a file made on one machine does not carry its folder layout): ``study eval --onnx FILE`` finds the
policy file from it when run from the directory the export ran in, or takes it as its argument.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from dataclasses import dataclass, asdict
from pathlib import Path

import jax
import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from study import align as align_mod, schema as obs_mod
from study.policy import nets, peft
from study.rl import policy_file, train
from study.rl.env import ACTION_CLIP  # Env.step / Env.ctrl clip the policy action to it
from study.rl.ppo import NORM_CLIP, NORM_EPS  # ppo.norm_apply's defaults, which the graph's normalizer uses
from study.robots import model as robots_mod
from study.robots.config import DT_CONTROL

__all__ = ["FORMAT", "OPSET", "INPUT", "OUTPUTS", "METADATA_KEYS", "Term", "obs_layout", "layout_for", "flatten_obs",
           "build", "export", "metadata", "layout_of", "session", "run", "bench_step", "format_bench",
           "register_cli"]

FORMAT = "study-onnx-policy/1"  # metadata "format": what this module writes
OPSET = 17
INPUT = "obs"
OUTPUTS = ("action", "joint_pos_target")
METADATA_KEYS = ("format", "robot", "source_robot", "backbone", "method", "align", "action_units", "joint_names",
                 "kp", "kd", "action_scale", "default_joint_pos", "control_dt", "action_clip", "observation",
                 "outputs", "policy_file", "iteration")


# --------------------------------------------------------------------------- observation layout


@dataclass(frozen=True)
class Term:
    """One observation term in the flat input: ``obs[:, offset : offset + steps * size]``."""

    name: str
    kind: str  # "history" (oldest step first) | "reference" (nearest future frame first)
    steps: int
    size: int
    offset: int

    @property
    def width(self) -> int:
        return self.steps * self.size


def obs_layout(n_joints: int, n_bodies: int, history: int, future_frames: int) -> tuple[Term, ...]:
    """The actor's terms in input order, for a robot with these joints and tracked bodies."""
    sizes = obs_mod.term_sizes(n_joints, n_bodies)
    out, off = [], 0
    for kind, names, steps in (("history", obs_mod.PROP_TERMS, history), ("reference", obs_mod.REF_TERMS,
                                                                          future_frames)):
        for name in names:
            out.append(Term(name, kind, int(steps), int(sizes[name]), off))
            off += int(steps) * int(sizes[name])
    return tuple(out)


def layout_for(cell, target) -> tuple[Term, ...]:
    """The input layout of ``cell``'s actor on the Robot ``target`` (its history and future frames)."""
    return obs_layout(target.num_joints, len(target.tracked_bodies), cell.env.history, cell.env.future_frames)


def flatten_obs(obs: dict, layout: tuple[Term, ...]) -> np.ndarray:
    """Observation terms {term: (..., steps, size)} -> the graph's input (..., D), float32."""
    parts = []
    for t in layout:
        if t.name not in obs:
            raise ValueError(f"observation lacks term {t.name!r} of the ONNX policy's layout")
        v = np.asarray(obs[t.name], np.float32)
        if v.shape[-2:] != (t.steps, t.size):
            raise ValueError(f"observation term {t.name!r} is {v.shape}; the ONNX policy takes (..., {t.steps}, "
                             f"{t.size})")
        parts.append(v.reshape(v.shape[:-2] + (t.width,)))
    return np.concatenate(parts, -1)


# --------------------------------------------------------------------------- graph builder


class _Graph:
    """Nodes and float32 constants of one graph, with fresh value names."""

    def __init__(self):
        self.nodes: list = []
        self.inits: list = []
        self._n = 0

    def _name(self, hint: str) -> str:
        self._n += 1
        return f"{hint}_{self._n}"

    def const(self, a, hint: str = "c", dtype=np.float32) -> str:
        name = self._name(hint)
        self.inits.append(numpy_helper.from_array(np.array(a, dtype, order="C"), name))  # 0-d stays 0-d
        return name

    def ints(self, values, hint: str = "i") -> str:
        return self.const(np.asarray(values, np.int64), hint, np.int64)

    def op(self, op_type: str, *inputs: str, hint: str | None = None, out: str | None = None, **attrs) -> str:
        out = out or self._name(hint or op_type.lower())
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], name=out, **attrs))
        return out

    # ------------------------------------------------------------------ the networks' pieces
    def gelu(self, x: str) -> str:
        """0.5 x erfc(-x / sqrt 2) (jax.nn.gelu, exact), as 0.5 x (1 + erf(x / sqrt 2))."""
        e = self.op("Erf", self.op("Mul", x, self.const(np.sqrt(0.5))))
        return self.op("Mul", self.op("Mul", self.const(0.5), x), self.op("Add", self.const(1.0), e), hint="gelu")

    def reshape(self, x: str, shape) -> str:
        """Reshape; a 0 in ``shape`` keeps that axis (the batch)."""
        return self.op("Reshape", x, self.ints(shape))

    def layer_norm(self, ln: nets.LayerNorm, x: str, eps: float = nets.LN_EPS) -> str:
        mu = self.op("ReduceMean", x, axes=[-1], keepdims=1)
        xc = self.op("Sub", x, mu)
        var = self.op("ReduceMean", self.op("Mul", xc, xc), axes=[-1], keepdims=1)
        inv = self.op("Reciprocal", self.op("Sqrt", self.op("Add", var, self.const(eps))))
        return self.op("Add", self.op("Mul", self.op("Mul", xc, inv), self.const(ln.scale)), self.const(ln.bias),
                       hint="ln")


def _on(m) -> float:
    return float(np.asarray(m.on))


def _linear(g: _Graph, m, x: str, where: str) -> str:
    """A linear of the actor, with the PEFT module that wraps it (LoRA merged beforehand)."""
    if isinstance(m, nets.Linear):
        return g.op("Add", g.op("MatMul", x, g.const(m.w, "w")), g.const(m.b, "b"), hint="linear")
    if isinstance(m, peft.Prompt):  # the site's projection is unchanged; its prompts act in attention
        return _linear(g, m.base, x, where)
    if isinstance(m, peft.Offset):
        on = _on(m)
        if on == 0.0:
            return _linear(g, m.base, x, where)
        return _linear(g, m.base, g.op("Add", x, g.const(np.float32(on) * np.asarray(m.offset, np.float32))), where)
    if isinstance(m, peft.Adapter):
        on = _on(m)
        if on == 0.0:
            return _linear(g, m.base, x, where)

        def bottleneck(h):
            z = _linear(g, m.up, g.gelu(_linear(g, m.down, h, where)), where)
            return z if on == 1.0 else g.op("Mul", g.const(on), z)
        if m.pre:
            return _linear(g, m.base, g.op("Add", x, bottleneck(x)), where)
        y = _linear(g, m.base, x, where)
        return g.op("Add", y, bottleneck(y), hint="adapter")
    raise ValueError(f"{where}: a {type(m).__name__} module in the actor is not supported by the ONNX export")


def _stack(g: _Graph, s, x: str, where: str) -> str:
    if not isinstance(s, nets.Stack):
        raise ValueError(f"{where}: a {type(s).__name__} site in the actor is not supported by the ONNX export")
    for i, layer in enumerate(s.layers):
        x = _linear(g, layer, x, where)
        if s.act_last or i < len(s.layers) - 1:
            x = g.gelu(x)
    return x


def _fsq(g: _Graph, z: str, spec: nets.NetSpec) -> str:
    """nets.fsq in the forward pass (its straight-through term written out as JAX computes it)."""
    half, offset, shift, scale = nets.fsq_grid(spec.fsq_levels)
    zc = g.reshape(z, (0, spec.fsq_codes, len(spec.fsq_levels)))  # (N, codes, levels)
    bounded = g.op("Sub", g.op("Mul", g.op("Tanh", g.op("Add", zc, g.const(shift))), g.const(half)),
                   g.const(offset))
    rounded = g.op("Add", bounded, g.op("Sub", g.op("Round", bounded), bounded))
    code = g.op("Div", rounded, g.const(scale))
    return g.reshape(code, (0, spec.code_dim))


def _heads(g: _Graph, x: str, t: int, nh: int, dh: int) -> str:
    """(N, T, d) -> (N, heads, T, dh)."""
    return g.op("Transpose", g.reshape(x, (0, t, nh, dh)), perm=[0, 2, 1, 3])


def _softmax_attend(g: _Graph, q: str, kt: str, v: str, dh: int, mask=None) -> str:
    logits = g.op("Div", g.op("MatMul", q, kt), g.const(math.sqrt(dh)))
    if mask is not None:
        logits = g.op("Where", g.const(mask, "mask", np.bool_), logits, g.const(nets._NEG))
    return g.op("MatMul", g.op("Softmax", logits, axis=-1), v)


def _blocks(g: _Graph, bb, x: str, prefixes: list, spec: nets.NetSpec, t: int, where: str) -> str:
    """nets.Blocks on tokens x (N, T, d); prefixes: [(scale (L, ...), k (L, H, P, dh), v)] as numpy."""
    if not isinstance(bb, nets.Blocks):
        raise ValueError(f"{where}: a {type(bb).__name__} backbone is not supported by the ONNX export")
    nh, dh, d = spec.n_heads, spec.head_dim, spec.d_model
    causal = np.tril(np.ones((t, t), bool))
    for i, blk in enumerate(bb.blocks):
        h = g.layer_norm(blk.ln1, x)
        q, k, v = (_heads(g, _linear(g, f, h, where), t, nh, dh) for f in (blk.q, blk.k, blk.v))
        att = _softmax_attend(g, q, g.op("Transpose", k, perm=[0, 1, 3, 2]), v, dh, causal)  # (N, H, T, dh)
        extra = None
        for scale, pk, pv in prefixes:
            term = _softmax_attend(g, q, g.const(np.swapaxes(pk[i], -1, -2)), g.const(pv[i]), dh)
            term = g.op("Mul", g.const(scale[i]), term)
            extra = term if extra is None else g.op("Add", extra, term)
        if extra is not None:
            att = g.op("Add", att, extra)
        att = g.reshape(g.op("Transpose", att, perm=[0, 2, 1, 3]), (0, t, d))
        x = g.op("Add", x, _linear(g, blk.o, att, where))
        ff = _linear(g, blk.fc2, g.gelu(_linear(g, blk.fc1, g.layer_norm(blk.ln2, x), where)), where)
        x = g.op("Add", x, ff, hint="block")
    return g.layer_norm(bb.ln_f, x)


def _actor(g: _Graph, actor, prop: str, ref: str, where: str) -> str:
    """The actor's action mean (N, A_source) from normalized prop (N, H, d_prop) and ref (N, F, d_ref)."""
    s = actor.spec
    flat_prop = lambda: g.reshape(prop, (0, s.steps * s.prop_dim))  # noqa: E731
    flat_ref = lambda: g.reshape(ref, (0, s.ref_steps * s.ref_dim))  # noqa: E731
    if isinstance(actor, nets.MLPActor):
        h = g.gelu(g.op("Add", _linear(g, actor.ref_in, flat_ref(), where), _linear(g, actor.prop_in, flat_prop(),
                                                                                    where)))
        return _linear(g, actor.out, _stack(g, actor.backbone, h, where), where)
    if isinstance(actor, nets.SonicActor):
        code = _fsq(g, _stack(g, actor.ref_in, flat_ref(), where), s)
        p = g.gelu(_linear(g, actor.prop_in, flat_prop(), where))
        return _linear(g, actor.out, _stack(g, actor.backbone, g.op("Concat", code, p, axis=-1), where), where)
    if isinstance(actor, nets.TransformerActor):
        t = s.ref_steps + s.steps
        mod = np.asarray(actor.embed.mod, np.float32)
        r = g.op("Add", _linear(g, actor.ref_in, ref, where), g.const(mod[nets._MODALITY["ref_in"]]))
        p = g.op("Add", _linear(g, actor.prop_in, prop, where), g.const(mod[nets._MODALITY["prop_in"]]))
        x = g.op("Add", g.op("Concat", r, p, axis=1), g.const(actor.embed.pos))  # (N, F + H, d)
        bb, prefixes = actor.backbone, []
        if isinstance(bb, peft.PrefixBlocks):
            if _on(bb) != 0.0:
                prefixes.append((np.broadcast_to(np.float32(_on(bb)), bb.k.shape[:1]), bb.k, bb.v))
            bb = bb.base
        for site in (actor.ref_in, actor.prop_in):  # nets._prompts: the in-sites' prompt tokens
            if isinstance(site, nets.PromptSite) and _on(site) != 0.0:
                prefixes.append(jax.tree.map(np.asarray, site.prompt(actor)))
        prefixes = [tuple(np.asarray(a, np.float32) for a in p) for p in prefixes]
        x = _blocks(g, bb, x, prefixes, s, t, where)
        last = g.op("Gather", x, g.ints(t - 1), axis=1)  # (N, d): the current step's prop token
        return _linear(g, actor.out, last, where)
    raise ValueError(f"{where}: a {type(actor).__name__} actor is not supported by the ONNX export")


# --------------------------------------------------------------------------- the policy's graph


def build(tree: dict, cell, maps: dict, target, where: str = "policy") -> tuple[onnx.ModelProto, tuple[Term, ...]]:
    """The ONNX model of a policy tree (``policy_file.read``) of ``cell`` acting on the Robot ``target``
    through the alignment ``maps`` (``train.alignment_maps``), and its input layout. ``where`` (the
    policy file) names errors."""
    actor = jax.tree.map(lambda x: np.asarray(x) if isinstance(x, (jax.Array, np.ndarray)) else x, tree["net"].actor)
    if cell.method == "lora":
        actor = peft.merge_lora(actor)
    layout = layout_for(cell, target)
    dim = sum(t.width for t in layout)
    phi = np.asarray(maps["phi"], np.float32)  # (T, N): source joints from target joints
    phi_a = np.asarray(maps["phi_action"], np.float32)  # (T, N)
    phi_ap = np.asarray(maps["phi_action_plus"], np.float32)  # (N, T)
    norm = tree["norm"]
    g = _Graph()
    groups = {}
    for kind in ("history", "reference"):  # -> prop (N, H, d_prop), ref (N, F, d_ref), source layout
        parts = []
        for t in (t for t in layout if t.kind == kind):
            v = g.op("Slice", INPUT, g.ints([t.offset]), g.ints([t.offset + t.width]), g.ints([1]), hint=t.name)
            v = g.reshape(v, (0, t.steps, t.size))
            if t.name in obs_mod.JOINT_TERMS:
                v = g.op("MatMul", v, g.const(phi.T))
            elif t.name in obs_mod.ACTION_TERMS:
                v = g.op("MatMul", v, g.const(phi_a.T))
            parts.append(v)
        x = g.op("Concat", *parts, axis=-1)  # source layout, (N, steps, d)
        key = "prop" if kind == "history" else "ref"
        mean, var = (np.asarray(norm[f][key], np.float32) for f in ("mean", "var"))
        x = g.op("Div", g.op("Sub", x, g.const(mean)), g.const(np.sqrt(var) + np.float32(NORM_EPS)))
        groups[key] = g.op("Clip", x, g.const(-NORM_CLIP), g.const(NORM_CLIP), hint=f"{key}_norm")
    a_src = _actor(g, actor, groups["prop"], groups["ref"], where)  # (N, A_source)
    a = g.op("Clip", g.op("MatMul", a_src, g.const(phi_ap.T)), g.const(-ACTION_CLIP), g.const(ACTION_CLIP),
             out=OUTPUTS[0])
    g.op("Add", g.const(target.default_joint_pos), g.op("Mul", g.const(target.action_scale), a), out=OUTPUTS[1])
    n = target.num_joints
    graph = helper.make_graph(
        g.nodes, "policy", [helper.make_tensor_value_info(INPUT, TensorProto.FLOAT, ["batch", dim])],
        [helper.make_tensor_value_info(o, TensorProto.FLOAT, ["batch", n]) for o in OUTPUTS], g.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="study")
    model.ir_version = 8  # onnxruntime releases back to 1.10 read IR 8 with opset 17
    onnx.checker.check_model(model, full_check=True)
    return model, layout


def _meta(cell, target, layout, policy_path, iteration: int) -> dict[str, str]:
    """The controller's facts as metadata_props (JSON values); ``policy_file`` as given (not resolved)."""
    obs = {"input": INPUT, "size": sum(t.width for t in layout), "history": cell.env.history,
           "future_frames": cell.env.future_frames, "future_dt": cell.env.future_dt,
           "order": "terms in order, each (steps, size) row-major; history oldest step first, reference nearest "
                    "frame first (frame t + 1 + k * future_dt / control_dt)",
           "terms": [{**asdict(t), "width": t.width} for t in layout]}
    f = lambda a: [float(x) for x in np.asarray(a, np.float64)]  # noqa: E731
    d = {"format": FORMAT, "robot": target.name, "source_robot": cell.source, "backbone": cell.backbone,
         "method": cell.method, "align": cell.align, "action_units": cell.action_units,
         "joint_names": list(target.joint_names), "kp": f(target.kp), "kd": f(target.kd),
         "action_scale": f(target.action_scale), "default_joint_pos": f(target.default_joint_pos),
         "control_dt": DT_CONTROL, "action_clip": ACTION_CLIP, "observation": obs,
         "outputs": {OUTPUTS[0]: "action in the robot's action units (clipped to +-action_clip); the next "
                                 "observation's last_action",
                     OUTPUTS[1]: "joint position targets (rad): default_joint_pos + action_scale * action, for PD "
                                 "control with kp, kd"},
         "policy_file": str(policy_path), "iteration": int(iteration)}
    assert tuple(d) == METADATA_KEYS
    return {k: json.dumps(v) for k, v in d.items()}


def export(policy_path, out) -> dict:
    """Write the ONNX policy of the policy file ``policy_path`` at ``out``; returns its metadata (decoded).
    The metadata's ``policy_file`` is ``policy_path`` as given, relative to the current directory if it is."""

    policy_path, out = Path(policy_path), Path(out)
    if out.suffix != ".onnx":
        raise ValueError(f"--out {out}: write a .onnx file")
    tree, cfg, iteration, _ = policy_file.load(policy_path)
    cell = policy_file.cell_of(cfg, policy_path)
    source, target = robots_mod.load(cell.source), robots_mod.load(cell.target)
    maps = train.alignment_maps(align_mod.make(source, target, mode=cell.align, action_units=cell.action_units))
    model, layout = build(tree, cell, maps, target, where=str(policy_path))
    for k, v in _meta(cell, target, layout, policy_path, iteration).items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save_model(model, str(out))
    return metadata(out)


# --------------------------------------------------------------------------- reading and running


def metadata(path) -> dict:
    """The metadata of an ONNX policy this module wrote, decoded; another file is an error naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such ONNX file")
    try:
        model = onnx.load_model(str(path), load_external_data=False)
    except Exception as e:  # a truncated or foreign file: protobuf's errors name no file
        raise ValueError(f"{path}: not an ONNX model ({type(e).__name__}: {e})") from e
    props = {p.key: p.value for p in model.metadata_props}
    if props.get("format") != json.dumps(FORMAT):
        raise ValueError(f"{path}: metadata 'format' is {props.get('format')!r}, not {FORMAT!r} (not an ONNX policy "
                         "written by study export-onnx)")
    missing = [k for k in METADATA_KEYS if k not in props]
    if missing:
        raise ValueError(f"{path}: metadata lacks {missing[0]!r}")
    return {k: json.loads(props[k]) for k in METADATA_KEYS}


def layout_of(meta: dict) -> tuple[Term, ...]:
    """The input layout an ONNX policy's metadata records."""
    return tuple(Term(t["name"], t["kind"], t["steps"], t["size"], t["offset"]) for t in meta["observation"]["terms"])


def session(path, threads: int = 1):
    """An onnxruntime CPU session of the ONNX policy at ``path`` on ``threads`` threads (1: a controller's)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def run(sess, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(action, joint_pos_target), each (batch, N), of flat observations (batch, D)."""
    a, q = sess.run(list(OUTPUTS), {INPUT: np.ascontiguousarray(obs, np.float32)})
    return a, q


# --------------------------------------------------------------------------- timing and evaluation


def bench_step(path, calls: int = 2000, warmup: int = 100, threads: int = 1, seed: int = 0) -> dict:
    """Time one policy step (one observation, batch 1) of the ONNX policy at ``path`` on ``threads``
    CPU threads: ``calls`` timed ``session.run`` calls after ``warmup`` untimed ones, each on a
    fresh standard-normal observation. Times in ms per step."""
    import onnxruntime as ort

    if calls < 1 or warmup < 0 or threads < 1:
        raise ValueError(f"{path}: bench needs calls >= 1, warmup >= 0, threads >= 1 (got {calls}, {warmup}, "
                         f"{threads})")
    meta = metadata(path)
    sess = session(path, threads)
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((warmup + calls, 1, meta["observation"]["size"])).astype(np.float32)
    for i in range(warmup):
        run(sess, obs[i])
    times = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        run(sess, obs[warmup + i])
        times[i] = time.perf_counter() - t0
    ms = times * 1e3
    return {"onnx": str(path), "robot": meta["robot"], "backbone": meta["backbone"], "method": meta["method"],
            "obs_size": meta["observation"]["size"], "threads": threads, "calls": calls,
            "median_ms": float(np.median(ms)), "mean_ms": float(ms.mean()), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max()), "budget_ms": DT_CONTROL * 1e3, "onnxruntime": ort.__version__,
            "cpu": platform.processor() or platform.machine(), "date": time.strftime("%Y-%m-%d %H:%M")}


def format_bench(r: dict) -> str:
    """One line of bench_step's result."""
    return (f"{r['onnx']}: {r['robot']} {r['backbone']} {r['method']}, one policy step on {r['threads']} CPU "
            f"thread(s): median {r['median_ms']:.3f} ms, mean {r['mean_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms "
            f"over {r['calls']} calls ({100 * r['median_ms'] / r['budget_ms']:.1f} % of the {r['budget_ms']:g} ms "
            f"control period)")


# --------------------------------------------------------------------------- CLI


def register_cli(subparsers) -> None:
    """``study export-onnx POLICY --out FILE.onnx``."""
    p = subparsers.add_parser("export-onnx", help="write a policy file's target actor as one ONNX graph",
                              description="The target robot's actor, from its observation to its joint position "
                                          "targets (normalizer, alignment maps, the adapted network, action scale "
                                          "and default pose), as one ONNX file with the controller's facts in its "
                                          "metadata.")
    p.add_argument("policy", help="policy file (.eqx)")
    p.add_argument("--out", required=True, help="the ONNX file to write (.onnx)")
    p.set_defaults(func=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    meta = export(args.policy, args.out)
    obs = meta["observation"]
    print(f"{args.policy} -> {args.out}: {meta['robot']} ({len(meta['joint_names'])} joints), {meta['backbone']} "
          f"{meta['method']} from {meta['source_robot']}; input {INPUT} ({obs['size']},) = {len(obs['terms'])} terms, "
          f"history {obs['history']}, {obs['future_frames']} future frames {obs['future_dt']:g} s apart; outputs "
          f"{', '.join(OUTPUTS)}")
    return 0
