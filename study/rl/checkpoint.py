"""Exact checkpoints: a pytree of arrays plus config, iteration and extra, in one .npz.

Each leaf is stored under its key path (``params/actor/layers/0/kernel``); a JSON
``__meta__`` entry holds the config, iteration, extra, every leaf's dtype and shape
and the container skeleton (dict / list / tuple / None), so `load` rebuilds the
tree without pickle. dtypes numpy cannot store natively (bfloat16 and other
ml_dtypes) are stored as raw unsigned bits; typed PRNG keys (`jax.random.key`) as
their key data with the implementation's name. Writes are atomic.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import zipfile
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from study import files

__all__ = ["CheckpointError", "save", "load", "header", "latest", "prune", "ckpt_path", "iteration_of"]

FORMAT = "study-checkpoint"
VERSION = 1
META_KEY = "__meta__"
ROOT_KEY = "__root__"
CKPT_RE = re.compile(r"^ckpt_(\d+)\.npz$")


class CheckpointError(ValueError):
    """A checkpoint file is missing, corrupt or incomplete; the message names the file."""


# --------------------------------------------------------------------------- names


def ckpt_path(folder, iteration: int) -> Path:
    """`folder/ckpt_000123.npz`."""
    return Path(folder) / f"ckpt_{int(iteration):06d}.npz"


def iteration_of(path) -> int | None:
    """Iteration number in a `ckpt_NNNNNN.npz` name, else None."""
    m = CKPT_RE.match(Path(path).name)
    return int(m.group(1)) if m else None


def _escape(part: str) -> str:
    return part.replace("%", "%25").replace("/", "%2F")


def _key_name(entry) -> str:
    if isinstance(entry, jax.tree_util.DictKey):
        return str(entry.key)
    if isinstance(entry, jax.tree_util.SequenceKey):
        return str(entry.idx)
    if isinstance(entry, jax.tree_util.GetAttrKey):
        return entry.name
    if isinstance(entry, jax.tree_util.FlattenedIndexKey):
        return str(entry.key)
    return str(entry)


# --------------------------------------------------------------------------- save


def _is_leaf_node(x) -> bool:
    return jax.tree.structure(x).num_nodes == 1 and jax.tree.structure(x).num_leaves == 1


def _encode(x, path: tuple[str, ...], arrays: dict, leaves: dict):
    """Skeleton of `x` (JSON-able); fills `arrays` (npz name -> np.ndarray) and `leaves` (meta)."""
    if x is None:
        return {"t": "none"}
    if isinstance(x, dict):
        for k in x:
            if not isinstance(k, str):
                raise TypeError(f"checkpoint dict keys must be str, got {k!r} at {'/'.join(path) or '<root>'}")
        keys = sorted(x)  # jax's order
        return {"t": "dict", "k": keys, "c": [_encode(x[k], path + (k,), arrays, leaves) for k in keys]}
    if isinstance(x, list) or (type(x) is tuple):
        return {"t": type(x).__name__, "c": [_encode(v, path + (str(i),), arrays, leaves) for i, v in enumerate(x)]}
    if not _is_leaf_node(x):
        # any other pytree node (namedtuple, dataclass, optax state): children by key
        kids, _ = jax.tree_util.tree_flatten_with_path(x, is_leaf=lambda y: y is not x)
        names = [_key_name(p[0]) for p, _ in kids]
        return {"t": "node", "type": type(x).__qualname__, "k": names,
                "c": [_encode(v, path + (n,), arrays, leaves) for n, (_, v) in zip(names, kids)]}
    name = "/".join(_escape(p) for p in path) or ROOT_KEY
    if name == META_KEY or name in arrays:
        raise ValueError(f"checkpoint key {name!r} is reserved or duplicated")
    info: dict[str, Any] = {}
    if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        info["prng"] = str(jax.random.key_impl(x))
        x = jax.random.key_data(x)
    a = np.asarray(x)
    if a.dtype == object:
        raise TypeError(f"checkpoint leaf {name!r} is not an array (got {type(x).__name__})")
    native = a.dtype.isbuiltin == 1  # 2: a user dtype (ml_dtypes), which .npy cannot describe
    info["dtype"] = str(a.dtype) if native else a.dtype.name
    info["shape"] = list(a.shape)
    if not native:  # bfloat16, float8, int4 ...: store the raw bits
        info["bits"] = f"uint{8 * a.dtype.itemsize}"
        a = a.view(info["bits"])
    arrays[name] = a if a.flags.c_contiguous else a.copy(order="C")  # (ascontiguousarray makes 0-d 1-d)
    leaves[name] = info
    return {"t": "leaf", "k": name}


def _json_default(o):
    if isinstance(o, (np.generic, np.ndarray, jax.Array)):
        return np.asarray(o).tolist()
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    raise TypeError(f"{type(o).__name__} is not JSON serializable")


def save(path, tree, config: dict, iteration: int, extra: dict | None = None) -> Path:
    """Write `tree` (arrays in dicts/lists/tuples/pytree nodes), the JSON-able `config`
    and `extra` and `iteration` to `path` atomically. Returns the path."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {}
    leaves: dict[str, dict] = {}
    skeleton = _encode(tree, (), arrays, leaves)
    meta = {"format": FORMAT, "version": VERSION, "iteration": int(iteration),
            "config": config, "extra": extra, "structure": skeleton, "leaves": leaves}
    try:
        blob = json.dumps(meta, default=_json_default)
    except (TypeError, ValueError) as e:
        raise TypeError(f"checkpoint {path}: config/extra must be JSON serializable: {e}") from e
    arrays[META_KEY] = np.frombuffer(blob.encode("utf-8"), np.uint8)

    with files.atomic(path) as f:
        np.savez(f, **arrays)
    return path


# --------------------------------------------------------------------------- load


def _decode(node, arrays: dict, path: Path):
    t = node.get("t")
    if t == "none":
        return None
    if t == "leaf":
        return arrays[node["k"]]
    kids = [_decode(c, arrays, path) for c in node["c"]]
    if t in ("dict", "node"):  # other pytree nodes come back as dicts of their children
        return dict(zip(node["k"], kids))
    if t == "list":
        return kids
    if t == "tuple":
        return tuple(kids)
    raise CheckpointError(f"checkpoint {path}: unknown structure node {t!r}")


def _read_leaf(z, name: str, info: dict, path: Path):
    if name not in z.files:
        raise CheckpointError(f"checkpoint {path}: array {name!r} is missing")
    a = z[name]
    if "bits" in info:
        if str(a.dtype) != info["bits"]:
            raise CheckpointError(f"checkpoint {path}: {name!r} has dtype {a.dtype}, expected {info['bits']}")
        a = a.view(jnp.dtype(info["dtype"]))
    if str(a.dtype) != info["dtype"] and a.dtype.name != info["dtype"]:
        raise CheckpointError(f"checkpoint {path}: {name!r} has dtype {a.dtype}, expected {info['dtype']}")
    if list(a.shape) != list(info["shape"]):
        raise CheckpointError(f"checkpoint {path}: {name!r} has shape {a.shape}, expected {info['shape']}")
    if "prng" in info:
        return jax.random.wrap_key_data(jnp.asarray(a), impl=info["prng"])
    return a


def _read_meta(z, path) -> dict:
    """The ``__meta__`` header of an open checkpoint archive, checked."""
    if META_KEY not in z.files:
        raise CheckpointError(f"checkpoint {path} has no {META_KEY} entry (not a study checkpoint)")
    meta = json.loads(z[META_KEY].tobytes().decode("utf-8"))
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path}: {META_KEY} is not a {FORMAT} header")
    return meta


_UNREADABLE = (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, UnicodeDecodeError)


@contextlib.contextmanager
def _open(path):
    """(the open archive, its checked header) of a checkpoint; a missing, corrupt or foreign file
    raises CheckpointError naming it, also for what the caller reads inside the ``with``."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            yield z, _read_meta(z, path)
    except CheckpointError:
        raise
    except _UNREADABLE as e:
        raise CheckpointError(f"checkpoint {path} is corrupt or unreadable: {type(e).__name__}: {e}") from e


def header(path) -> tuple[dict, int, dict]:
    """(config, iteration, extra) of a checkpoint, without reading its arrays."""
    with _open(path) as (_, meta):
        pass
    return meta.get("config", {}), int(meta.get("iteration", 0)), meta.get("extra", {})


def load(path, like=None):
    """Read a checkpoint -> (tree, config, iteration, extra).

    Leaves come back as numpy arrays of the saved dtype and shape (typed PRNG keys as
    jax key arrays). Containers are rebuilt as saved; other pytree nodes (namedtuples,
    optimizer states) come back as dicts unless `like` (a tree of the same structure,
    e.g. a fresh optimizer state) is given, whose structure is then used exactly."""
    path = Path(path)
    with _open(path) as (z, meta):
        for field in ("iteration", "config", "extra", "structure", "leaves"):
            if field not in meta:
                raise CheckpointError(f"checkpoint {path}: field {field!r} is missing from {META_KEY}")
        arrays = {name: _read_leaf(z, name, info, path) for name, info in meta["leaves"].items()}
    try:
        tree = _decode(meta["structure"], arrays, path)
    except (KeyError, TypeError, AttributeError) as e:
        raise CheckpointError(f"checkpoint {path}: structure does not match its arrays ({e})") from e
    if like is not None:
        got, want = jax.tree.leaves(tree), jax.tree.structure(like)
        if len(got) != want.num_leaves:
            raise CheckpointError(f"checkpoint {path} has {len(got)} leaves, the template has {want.num_leaves}")
        for a, b in zip(got, jax.tree.leaves(like)):
            if tuple(np.shape(a)) != tuple(np.shape(b)):
                raise CheckpointError(f"checkpoint {path}: leaf shape {np.shape(a)} does not match template {np.shape(b)}")
        tree = jax.tree.unflatten(want, got)
    return tree, meta["config"], int(meta["iteration"]), meta["extra"]


# --------------------------------------------------------------------------- run folders


def _ckpts(folder) -> list[tuple[int, Path]]:
    folder = Path(folder)
    if not folder.is_dir():
        return []
    out = [(iteration_of(p), p) for p in folder.iterdir() if p.is_file() and iteration_of(p) is not None]
    return sorted(out)


def latest(folder) -> Path | None:
    """The `ckpt_NNNNNN.npz` of highest iteration in `folder`, or None."""
    found = _ckpts(folder)
    return found[-1][1] if found else None


def prune(folder, keep: int = 2) -> list[Path]:
    """Delete all but the `keep` newest checkpoints of `folder`; returns the removed paths."""
    if keep < 0:
        raise ValueError(f"keep must be >= 0, got {keep}")
    found = _ckpts(folder)
    doomed = [p for _, p in (found[:-keep] if keep else found)]
    for p in doomed:
        p.unlink(missing_ok=True)
    return doomed
