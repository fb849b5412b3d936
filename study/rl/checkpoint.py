"""Checkpoints: a pytree's leaves in Equinox's serialization plus a JSON header, in one ``.eqx`` file.

A file is a magic line, one JSON header line (config, iteration, extra, every leaf's name,
dtype and shape, the SHA-256 of the leaves) and then the leaves as
``eqx.tree_serialise_leaves`` writes them. ``header`` reads the config without the
arrays; ``load`` needs ``like``, a tree of the saved structure (arrays or
``jax.ShapeDtypeStruct``: a fresh state, or a policy's skeleton built from its config), and
checks every leaf against it before it reads one. Typed PRNG keys are stored as their key
data by the callers (``train.learner_tree``). Writes are atomic.

Files of the first format (``.npz`` archives) are recognized and refused with the command
that converts a policy (``study convert-policy``); ``read_v1`` reads them for it.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import zipfile
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import numpy as np

from study import files

__all__ = ["CheckpointError", "save", "load", "header", "amend", "latest", "prune", "ckpt_path", "iteration_of",
           "read_v1", "SUFFIX"]

FORMAT = "study-checkpoint"
VERSION = 2
MAGIC = f"{FORMAT} {VERSION}\n".encode()
SUFFIX = ".eqx"
CKPT_RE = re.compile(r"^ckpt_(\d+)\.eqx$")


class CheckpointError(ValueError):
    """A checkpoint file is missing, corrupt, foreign or does not match its template; the message
    names the file."""


# --------------------------------------------------------------------------- names


def ckpt_path(folder, iteration: int) -> Path:
    """`folder/ckpt_000123.eqx`."""
    return Path(folder) / f"ckpt_{int(iteration):06d}{SUFFIX}"


def iteration_of(path) -> int | None:
    """Iteration number in a `ckpt_NNNNNN.eqx` name, else None."""
    m = CKPT_RE.match(Path(path).name)
    return int(m.group(1)) if m else None


def _leaf_table(tree) -> list[list]:
    """[[name, dtype, shape], ...] of the array leaves, in serialization order."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [[jax.tree_util.keystr(p), str(np.dtype(x.dtype)), list(np.shape(x))] for p, x in flat]


# --------------------------------------------------------------------------- save


def _json_default(o):
    if isinstance(o, (np.generic, np.ndarray, jax.Array)):
        return np.asarray(o).tolist()
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    raise TypeError(f"{type(o).__name__} is not JSON serializable")


def save(path, tree, config: dict, iteration: int, extra: dict | None = None) -> Path:
    """Write `tree` (a pytree of arrays: dicts, tuples, Equinox modules, optimizer states), the
    JSON-able `config` and `extra`, and `iteration` to `path` atomically. Returns the path."""
    path = Path(path)
    for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if not hasattr(x, "dtype") or jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            raise TypeError(f"checkpoint {path}: leaf {jax.tree_util.keystr(p)} is not a plain array "
                            f"({type(x).__name__}); store PRNG keys as jax.random.key_data")
    body = io.BytesIO()
    eqx.tree_serialise_leaves(body, tree)
    blob = body.getvalue()
    head = {"iteration": int(iteration), "config": config, "extra": extra or {}, "leaves": _leaf_table(tree),
            "sha256": hashlib.sha256(blob).hexdigest()}
    return _write(path, head, blob)


def _write(path: Path, head: dict, blob: bytes) -> Path:
    """The file: MAGIC, the header as one JSON line, the serialised leaves; atomic."""
    try:
        line = json.dumps(head, default=_json_default)
    except (TypeError, ValueError) as e:
        raise TypeError(f"checkpoint {path}: config/extra must be JSON serializable: {e}") from e
    with files.atomic(path) as f:
        f.write(MAGIC)
        f.write(line.encode("utf-8") + b"\n")
        f.write(blob)
    return path


def amend(path, config: dict | None = None, extra: dict | None = None) -> Path:
    """Add the keys of ``config`` and ``extra`` to a checkpoint's header, its arrays (and their
    SHA-256) unchanged; atomic. Returns the path."""
    path = Path(path)
    head, blob = _read(path, body=True)
    head["config"] = {**head["config"], **(config or {})}
    head["extra"] = {**head["extra"], **(extra or {})}
    return _write(path, head, blob)


# --------------------------------------------------------------------------- load


def _read(path, body: bool):
    """(header dict, leaves bytes or None) of a checkpoint, checked."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        with open(path, "rb") as f:
            magic = f.readline()
            if magic.startswith(b"PK"):
                raise CheckpointError(
                    f"checkpoint {path} is of the harness's first format (an .npz archive); convert a policy "
                    f"with `study convert-policy {path}`, and delete a run folder whose learner checkpoints "
                    "are of it to train that run again")
            if magic != MAGIC:
                raise CheckpointError(f"checkpoint {path} is not a {FORMAT} {VERSION} file")
            head = json.loads(f.readline().decode("utf-8"))
            blob = f.read() if body else None
    except CheckpointError:
        raise
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint {path} is corrupt or unreadable: {type(e).__name__}: {e}") from e
    for field in ("iteration", "config", "extra", "leaves", "sha256"):
        if field not in head:
            raise CheckpointError(f"checkpoint {path}: header field {field!r} is missing")
    if blob is not None and hashlib.sha256(blob).hexdigest() != head["sha256"]:
        raise CheckpointError(f"checkpoint {path} is corrupt: its leaves do not match their SHA-256 "
                              "(truncated or changed)")
    return head, blob


def header(path) -> tuple[dict, int, dict]:
    """(config, iteration, extra) of a checkpoint, without reading its arrays."""
    head, _ = _read(path, body=False)
    return head["config"], int(head["iteration"]), head["extra"]


def digest(path, check: bool = False) -> str:
    """The SHA-256 of a checkpoint's arrays, from its header (``check``: read them and verify it)."""
    head, _ = _read(path, body=check)
    return head["sha256"]


def load(path, like) -> tuple[Any, dict, int, dict]:
    """Read a checkpoint into the structure of ``like`` -> (tree, config, iteration, extra).

    Every saved leaf's name, dtype and shape must be the template's; the first that differs
    is named in the error."""
    path = Path(path)
    head, blob = _read(path, body=True)
    want = _leaf_table(like)
    got = head["leaves"]
    if len(got) != len(want):
        raise CheckpointError(f"checkpoint {path} has {len(got)} leaves, the template has {len(want)}")
    for g, w in zip(got, want):
        if list(g) != list(w):
            raise CheckpointError(f"checkpoint {path}: leaf {g[0]} {g[1]}{tuple(g[2])} does not match the "
                                  f"template's {w[0]} {w[1]}{tuple(w[2])}")
    try:
        tree = eqx.tree_deserialise_leaves(io.BytesIO(blob), like)
    except (ValueError, EOFError, RuntimeError) as e:
        raise CheckpointError(f"checkpoint {path} could not be read into its template: {e}") from e
    return tree, head["config"], int(head["iteration"]), head["extra"]


def read_v1(path) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays (by their "/"-joined key path) and header of a first-format ``.npz`` checkpoint."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "__meta__" not in z.files:
                raise CheckpointError(f"checkpoint {path} has no __meta__ entry (not a study checkpoint)")
            meta = json.loads(z["__meta__"].tobytes().decode("utf-8"))
            arrays = {}
            for name, info in meta["leaves"].items():
                a = z[name]
                if "bits" in info:
                    a = a.view(np.dtype(info["dtype"]))
                arrays[name.replace("%2F", "/").replace("%25", "%")] = a
    except CheckpointError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint {path} is not a readable first-format checkpoint: {e}") from e
    return arrays, meta


# --------------------------------------------------------------------------- run folders


def _ckpts(folder) -> list[tuple[int, Path]]:
    folder = Path(folder)
    if not folder.is_dir():
        return []
    out = [(iteration_of(p), p) for p in folder.iterdir() if p.is_file() and iteration_of(p) is not None]
    return sorted(out)


def latest(folder) -> Path | None:
    """The `ckpt_NNNNNN.eqx` of highest iteration in `folder`, or None. A folder holding only
    checkpoints of the first format (`ckpt_NNNNNN.npz`) is an error naming it: a resume would
    otherwise start the run over without saying so."""
    found = _ckpts(folder)
    if not found and Path(folder).is_dir() and any(Path(folder).glob("ckpt_*.npz")):
        raise CheckpointError(f"{folder}: its learner checkpoints are of the harness's first format (.npz), "
                              "which this harness does not resume; delete the folder to train the run again")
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
