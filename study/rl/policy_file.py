"""Policy files: what a trained cell leaves (its adapted networks, action std and observation
normalizer) in one checkpoint (``study.rl.checkpoint``), the skeleton a file is read into, rebuilt
from the file's own config, and the converter of policies of the first file format.

A policy tree is ``{"net": nets.ActorCritic (with the PEFT wrappers of its method), "log_std":
(A,), "norm": ppo normalizer over {"prop", "ref", "priv"}}``; the file's config is the cell
(``Cell.to_dict``) plus ``robot`` and ``task_version``, and ``corpus`` (``corpus.digest`` of the
clips it trained on; ``set_corpus`` adds it once training has written the file; files written
before lack it: ``corpus_of`` says "unknown").
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from study import schema as obs_mod
from study.policy import nets, peft
from study.rl import checkpoint, ppo
from study.rl.cell import Cell, TASK_VERSION
from study.robots import model as robots_mod

__all__ = ["net_spec", "like", "config", "cell_of", "skeleton", "load", "save", "read", "source_mismatch",
           "load_source", "convert_v1", "register_cli", "set_corpus", "corpus_of"]

# Keys of a policy file's config besides the cell's (``config``, ``set_corpus``).
META_KEYS = ("robot", "task_version", "corpus")
UNKNOWN_CORPUS = obs_mod.UNKNOWN_CORPUS  # the corpus of a file written before files recorded it


def net_spec(cell: Cell, source) -> nets.NetSpec:
    """The networks' shapes: the cell's sizes on the source robot's observation and action layout
    (the networks act in the source's joint space)."""
    dm = obs_mod.dims(source.num_joints, len(source.tracked_bodies))
    nc = cell.net
    return nets.NetSpec(backbone=cell.backbone, steps=cell.env.history, ref_steps=cell.env.future_frames,
                        prop_dim=dm.prop, ref_dim=dm.ref, priv_dim=dm.priv, action_dim=source.num_joints,
                        hidden=tuple(nc.hidden), d_model=nc.d_model, n_layers=nc.n_layers, n_heads=nc.n_heads,
                        enc_hidden=tuple(nc.enc_hidden))


def like(spec: nets.NetSpec, pspec: peft.PeftSpec | None = None) -> dict:
    """The skeleton (structure, shapes and dtypes; no values) of a policy of these networks adapted
    by ``pspec`` (None: the plain networks of a source policy)."""
    def build(key):
        model = nets.init(key, spec)
        if pspec is not None:
            model = peft.adapt(key, model, pspec, peft.masks(pspec))
        groups = {"prop": (spec.steps, spec.prop_dim), "ref": (spec.ref_steps, spec.ref_dim),
                  "priv": (spec.steps, spec.priv_dim)}
        return {"net": model, "log_std": jnp.zeros((spec.action_dim,), jnp.float32), "norm": ppo.norm_init(groups)}
    return jax.eval_shape(build, jax.random.key(0))


def config(cell: Cell) -> dict:
    """A policy file's config: the cell, the robot it acts on and its task version."""
    d = cell.to_dict()
    d["robot"] = cell.target
    d["task_version"] = cell.task_version
    return d


def cell_of(cfg: dict, path) -> Cell:
    """The cell of a policy file's config; a config that is not a cell is an error naming the file."""
    if "target" not in cfg:
        raise ValueError(f"{path}: checkpoint config has no cell (target robot unknown)")
    try:
        return Cell.from_dict({k: v for k, v in cfg.items() if k not in META_KEYS})
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: checkpoint config is not a cell: {e}") from e


def set_corpus(path, digest: str) -> Path:
    """Record in a policy file the corpus (``study.motions.corpus.digest``) its cell trained on."""
    if not isinstance(digest, str) or not digest:
        raise ValueError(f"{path}: corpus digest {digest!r}: expected a non-empty string")
    return checkpoint.amend(path, config={"corpus": digest})


def corpus_of(cfg: dict) -> str:
    """The training corpus a policy file's config names; "unknown" for files written before it was recorded."""
    return str(cfg.get("corpus") or UNKNOWN_CORPUS)


def skeleton(cell: Cell, source=None) -> dict:
    """The skeleton of the policy file ``cell`` leaves (``source``: its source Robot, loaded if None)."""
    source = robots_mod.load(cell.source) if source is None else source
    return like(net_spec(cell, source), cell.peft_spec)


def load(path) -> tuple[dict, dict, int, dict]:
    """A policy file -> (policy tree, config, iteration, extra), its skeleton rebuilt from its config."""
    cfg = checkpoint.header(path)[0]
    return read(path, cell_of(cfg, path))


# --------------------------------------------------------------------------- files of PEFT cells
# A PEFT cell trains its wrappers; its base network and masks stay the source policy's. Its file
# holds what training changed (wrappers, std, normalizer) and names where the rest comes from:
# extra["frozen"] = {"source": the source file relative to the policy file, "digest": SHA-256 of
# the frozen leaves}. A G1 -> H1 LoRA run's file is then 2.3 MB, not 11 (a GPU call's runs must come back
# in 64 MiB); `read` rebuilds the frozen half from the source, the way training did, and refuses
# a source whose rebuild is not bit for bit what was trained.


def _digest(frozen) -> str:
    """SHA-256 of a tree's array leaves (dtype, shape and bytes, in tree order)."""
    h = hashlib.sha256()
    for x in jax.tree.leaves(frozen):
        a = np.ascontiguousarray(np.asarray(x))
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _frozen_from_source(source_path, cell: Cell, spec: nets.NetSpec):
    """The frozen half of ``cell``'s adapted networks built from the source file, as training builds it."""
    src = load_source(source_path, cell, spec)
    adapted = peft.adapt(jax.random.key(0), src["net"], cell.peft_spec, peft.masks(cell.peft_spec))
    return jax.tree.map(np.asarray, peft.partition(adapted, cell.peft_spec)[1])


def save(path, tree: dict, cell: Cell, iteration: int, extra: dict | None = None) -> Path:
    """Write the policy ``tree`` of ``cell``. A PEFT cell whose source is a file stores its trained
    half and a reference to that file (see above); any other cell stores every weight."""
    path = Path(path)
    extra = dict(extra or {})
    src = Path(cell.source_ckpt) if cell.source_ckpt else None
    if not cell.peft_spec.is_peft or src is None or not src.is_file():
        return checkpoint.save(path, tree, config(cell), iteration, extra=extra)
    trainable, frozen = peft.partition(tree["net"], cell.peft_spec)
    extra["frozen"] = {"source": os.path.relpath(src.resolve(), path.parent.resolve()), "digest": _digest(frozen)}
    return checkpoint.save(path, {**tree, "net": trainable}, config(cell), iteration, extra=extra)


def read(path, cell: Cell) -> tuple[dict, dict, int, dict]:
    """A policy file of ``cell`` -> (policy tree with every weight, config, iteration, extra)."""
    path = Path(path)
    source = robots_mod.load(cell.source)
    skel = skeleton(cell, source)
    frozen_ref = checkpoint.header(path)[2].get("frozen")
    if frozen_ref is None:
        return checkpoint.load(path, like=skel)
    tr_like, _ = peft.partition(skel["net"], cell.peft_spec)
    tree, cfg, it, extra = checkpoint.load(path, like={**skel, "net": tr_like})
    near = path.parent / frozen_ref["source"]
    candidates = [near] + ([Path(cell.source_ckpt)] if cell.source_ckpt else [])
    found = next((c for c in candidates if c.is_file()), None)
    if found is None:
        raise checkpoint.CheckpointError(
            f"{path}: holds the weights its training changed; the frozen rest is its source policy's, "
            f"{near} (or {cell.source_ckpt}), which does not exist: put the source there")
    frozen = _frozen_from_source(found, cell, net_spec(cell, source))
    if _digest(frozen) != frozen_ref["digest"]:
        raise checkpoint.CheckpointError(
            f"{path}: its source {found} does not give the frozen weights it was trained with (digest "
            "differs): the source file was changed or replaced since")
    return {**tree, "net": eqx.combine(tree["net"], frozen)}, cfg, it, extra


# --------------------------------------------------------------------------- first-format files


def _v1_name(role: str, name: tuple[str, ...], backbone: str) -> str:
    """Where a leaf of the networks (by ``nets.name_of`` and ``peft.roles``) was in a first-format policy."""
    if role == "base":
        return "net/" + "/".join(name)
    if role == "mask":
        net, site, field = name[0], name[1], name[-1]
        return f"masks/{net}/{site}" if field == "on" else f"masks/{field}/{net}"
    if backbone == "transformer" and len(name) == 3 and name[1] == "backbone" and name[2] in ("k", "v"):
        name = name[:2] + ("kv",) + name[2:]  # the key/value prefix lived under backbone/kv
    return "delta/" + "/".join(name)


def convert_v1(src, dst=None, source=None) -> Path:
    """Write the first-format policy ``src`` (``policy_<k>.npz``, ``<robot>_<backbone>.npz``) in this
    format at ``dst`` (default: beside it, ``.eqx``); values and config unchanged. Returns ``dst``."""
    src = Path(src)
    dst = src.with_suffix(checkpoint.SUFFIX) if dst is None else Path(dst)
    arrays, meta = checkpoint.read_v1(src)
    if not any(k.startswith("net/") for k in arrays):
        raise checkpoint.CheckpointError(f"checkpoint {src} holds no policy networks (a learner checkpoint? "
                                         "those are not converted: train the run again)")
    cfg = meta.get("config", {})
    cell = cell_of(cfg, src)
    tmpl = skeleton(cell, source)
    roles = jax.tree.leaves(peft.roles(tmpl["net"]))
    net_leaves = jax.tree_util.tree_flatten_with_path(tmpl["net"])[0]
    names = [_v1_name(r, nets.name_of(p), cell.backbone) for (p, _), r in zip(net_leaves, roles)]
    others = {k: v for k, v in tmpl.items() if k != "net"}  # log_std, norm: named by their dict paths
    rest = jax.tree_util.tree_flatten_with_path(others)[0]
    names += ["/".join(nets.name_of(p)) for p, _ in rest]
    want = [x for _, x in net_leaves] + [x for _, x in rest]
    leaves = []
    for name, w in zip(names, want):
        if name not in arrays:
            raise checkpoint.CheckpointError(f"checkpoint {src}: array {name!r} of the policy is missing")
        a = arrays[name]
        if a.shape != w.shape or a.dtype != w.dtype:
            raise checkpoint.CheckpointError(f"checkpoint {src}: {name!r} is {a.dtype}{a.shape}, the policy of its "
                                             f"config needs {w.dtype}{w.shape}")
        leaves.append(np.asarray(a))
    tree = {"net": jax.tree.unflatten(jax.tree.structure(tmpl["net"]), leaves[:len(net_leaves)]),
            **jax.tree.unflatten(jax.tree.structure(others), leaves[len(net_leaves):])}
    return checkpoint.save(dst, tree, cfg, int(meta.get("iteration", 0)), extra=meta.get("extra") or {})


def register_cli(subparsers) -> None:
    """``study convert-policy``: first-format policy files to this format."""
    p = subparsers.add_parser("convert-policy", help="convert policy files of the first format (.npz) to .eqx",
                              description="Rewrite first-format policy files (.npz) as .eqx files beside them "
                                          "(values and config unchanged; the .npz is kept).")
    p.add_argument("paths", nargs="+", help="policy files (.npz)")
    p.set_defaults(func=_cmd_convert)


def _cmd_convert(args: argparse.Namespace) -> int:
    for path in args.paths:  # a bad file ends the command with one line (study.cli's expected errors)
        print(f"{path} -> {convert_v1(path)}")
    return 0


# The settings a source policy's networks are shaped by (``net_spec``), as dotted paths of a cell's dict.
SHAPE_FIELDS = ("backbone", "net.hidden", "net.d_model", "net.n_layers", "net.n_heads", "net.enc_hidden",
                "env.history", "env.future_frames")


def source_mismatch(cfg: dict, want: dict, fields=("target", *SHAPE_FIELDS)) -> str | None:
    """Why a policy file's config ``cfg`` cannot serve where ``want`` (a cell's dict) is asked for:
    its task version, or the first of ``fields`` (dotted paths) that differs; None when it can."""
    version = cfg.get("task_version", 1)
    if version != TASK_VERSION:
        return (f"trained on task version {version}, this harness runs version {TASK_VERSION} "
                "(observation, action units or networks changed)")
    for field in fields:
        a, b = cfg, want
        for part in field.split("."):
            if not isinstance(a, dict) or part not in a:
                return f"not a policy file of this harness (no {field} in its config)"
            a, b = a[part], b[part]
        if json.dumps(a, sort_keys=True, default=list) != json.dumps(b, sort_keys=True, default=list):  # tuple == list
            return f"trained with {field} = {a!r}, where {b!r} is asked for"
    return None


def load_source(path, cell: Cell, spec: nets.NetSpec) -> dict:
    """The source policy of a transfer cell, read into the plain networks of ``spec`` after its
    config is checked against the cell (``source_mismatch``: task version, robot, network shapes)."""
    why = source_mismatch(checkpoint.header(path)[0], {**cell.to_dict(), "target": cell.source})
    if why is not None:
        raise ValueError(f"{path}: {why}; train the source again, or give the cell another")
    return jax.tree.map(jnp.asarray, checkpoint.load(path, like=like(spec))[0])
