"""Sweeps: a grid file in ``sweeps/`` -> cells -> vmapped groups -> ``results/<sweep>/*.parquet``.

Sweep file (TOML, validated on load; every file in ``sweeps/`` documents its own grid)::

    name = "scope"                 # the results folder: results/<name>/
    description = "..."
    seeds = [0, 1, 2]              # the seeds of every cell (a scale section may override)
    max_group = 27                 # optional: most runs (cell x seed) in one vmapped program
    ckpt_every = 50                # optional: iterations between checkpoints
    export = "checkpoints/{scale}/{target}_{backbone}.npz"   # optional: where a done cell's
                                   # first-seed policy is copied (fields: scale, source, target,
                                   # backbone, method); sources.toml publishes source policies so
                                   # the transfer sweeps' [pretrain] finds them

    [defaults]                     # fixed settings every cell starts from (no axes here)
    source = "oli"
    target = "luna"

    [grid]                         # every key is a Cell field; a list is an axis (cartesian product)
    backbone = ["mlp", "transformer"]
    method = "lora"
    scope = ["S1", "S2", "S3"]

    [[include]]                    # extra sub-grids (baselines): also start from [defaults]
    method = "scratch"
    backbone = ["mlp", "transformer"]

    [pretrain]                     # or [[pretrain]]: source policies the transfer cells need
    robot = "oli"
    backbone = ["mlp", "transformer"]
    # ckpt = "checkpoints/{scale}/{robot}_{backbone}.npz"   (the default; relative to results)

    [eval]                         # held-out evaluation after training (study.evaluate.evaluate_policy)
    sets = ["static", "lafan"]     # other keys are evaluate_policy keywords (window_s, max_clips, ...)

    [scale.gpu]                    # the scale knob: sizes applied to every cell, chosen with --scale
    num_envs = 4096
    iterations = 300
    ppo.num_steps = 24
    pretrain.iterations = 20000    # pretrain.* only for the pretraining runs, eval.* for [eval]
    # pretrain.ckpt = "checkpoints/cpu_long/{robot}_{backbone}.npz"   (this scale's sources, if not [pretrain]'s)
    [scale.cpu]
    num_envs = 8
    iterations = 4
    net.hidden = [64, 64]
    seeds = [0]

Rules. Keys are Cell fields (``study.train.Cell``) with nested settings as dotted keys or
sub-tables (``ppo.num_steps``, ``net.hidden``, ``env.rewards.weights.joint_pos``);
``pair = "g1->oli"`` sets source and target. A list is an axis, except for tuple-valued fields
(``net.hidden = [64, 64]`` is one value; ``net.hidden = [[64, 64], [128, 128]]`` an axis).
Unknown keys or values are errors that list the valid ones. A key set in the chosen scale
section may not also be set in [defaults], [grid], [[include]] or [pretrain]: sizes live in
one place. Settings a method ignores are normalized (scope is ``-`` and rank unused for
scratch and full, the adapter width only matters for adapter, ...), so grid points that
differ only there collapse into one cell. A scratch cell of pair ``a->b`` is the target's own
policy trained from scratch (source = target = b) and is recorded under the pair ``a->b`` it
is the baseline for. Relative paths in a sweep file are relative to the results folder.

Scheduling. A *cell* is a grid point without its seed; its seeds run together. Cells whose
runs share static shapes (``Cell.static_key()``) and iteration count form one *group*,
trained as one vmapped program (``train.make_group``/``train.train_group``), in chunks of at
most ``max_group`` runs that never split a cell. Groups run in file order after the source
policies they need have been pretrained (or reused from ``<results>/checkpoints``).
Executors: ``inline`` (this process), ``local`` (submitit's LocalExecutor: one job at a time,
each a fresh process) and ``slurm`` (submitit: every group its own job, ``gpus_per_node`` from
the group; ``[slurm]``/``[scale.X.slurm]`` tables go to ``update_parameters``).

Results. ``results/<sweep>/{cells,curves,eval}.parquet`` as docs/CONTRACTS.md fixes them,
rewritten atomically (temporary file, then ``os.replace``) after every group; rows are
replaced by cell_id, never appended twice. Each group trains in ``runs/<group_id>/``
(checkpoints, ``curves.jsonl``, policies, ``result.json`` once finished, ``attempts.jsonl``,
and ``<cell_id>.json``, the cell's resolved config, also in the ``config_json`` column).
``events.jsonl`` beside the parquet files logs every start, skip, finish and failure.
Rerunning skips done cells, resumes running ones from their last checkpoint, retries
failed ones only with ``--retry-failed``, and evaluates done cells that lack evaluation.
``--time-budget`` stops cleanly (checkpoint, cells stay ``running``; exit code 3).

Columns this module cannot fill from ``train.train_group`` are left empty (NaN), never
invented: ``collect_s``/``learn_s`` (rollout and update run as one fused program) and the
evaluation columns when ``study.evaluate`` is absent.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import hashlib
import importlib.util
import inspect
import itertools
import json
import math
import os
import shutil
import socket
import string
import subprocess
import sys
import time
import tomllib
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from study import logs, metrics, paths, peft, train

__all__ = [
    "SweepError", "SweepFile", "CellPlan", "GroupPlan", "PretrainPlan", "Plan", "load", "expand",
    "group_cells", "state_shardings", "shard_state", "shard_group", "devices_for", "run", "run_group_job",
    "register_cli", "main", "CELL_COLUMNS", "CURVE_COLUMNS", "EVAL_COLUMNS",
]

log = logs.module_logger("study.sweep", "sweep")

# ----------------------------------------------------------------------------- schema

TERMS = ("anchor_pos", "anchor_ori", "body_pos", "body_ori", "body_lin_vel", "body_ang_vel", "joint_pos",
         "action_rate", "joint_limit")
CELL_COLUMNS = (
    "sweep", "cell_id", "group_id", "source", "target", "pair", "backbone", "method", "align", "rank", "scope",
    "data_fraction", "gpus", "gpus_used", "num_envs", "iterations", "seeds", "trainable_params", "total_params",
    "trainable_pct", "status", "reason", "compile_s", "wall_s", "fps", "git_rev", "config_json",
)
CURVE_COLUMNS = (
    "sweep", "cell_id", "seed", "iteration", "env_steps", "reward_total", *(f"reward_{t}" for t in TERMS),
    "episode_length", "fps", "collect_s", "learn_s", "kl", "lr", "value_loss", "policy_loss", "entropy",
)
EVAL_COLUMNS = ("sweep", "cell_id", "seed", *metrics.EVAL_COLUMNS)
_INT_COLS = {"rank", "gpus", "gpus_used", "num_envs", "iterations", "trainable_params", "total_params", "seed",
             "iteration", "n_clips", "n_left_out", "n_windows"}
_FLOAT_COLS = {"data_fraction", "trainable_pct", "compile_s", "wall_s", "fps", "env_steps", "reward_total",
               "episode_length", "collect_s", "learn_s", "kl", "lr", "value_loss", "policy_loss", "entropy",
               "success_rate", "tracked_frac", "mpjpe_mm", "base_pos_err_cm", "base_ori_err_deg", "smoothness_mm_per_frame",
               "window_success_rate", "window_tracked_frac", "window_mpjpe_mm", *(f"reward_{t}" for t in TERMS)}

STATUSES = ("done", "failed", "diverged", "running")
EXECUTORS = ("inline", "local", "slurm")
TOP_KEYS = ("name", "description", "seeds", "max_group", "ckpt_every", "export", "defaults", "grid", "include",
            "pretrain",
            "eval", "scale", "slurm")
SCALE_SPECIAL = ("seeds", "max_group", "ckpt_every", "pretrain", "eval", "slurm")
PRETRAIN_KEYS = ("robot", "backbone", "ckpt", "seed")
EXPORT_FIELDS = ("scale", "source", "target", "backbone", "method")  # what an `export` path may use
DEFAULT_CKPT = "checkpoints/{scale}/{robot}_{backbone}.npz"  # per scale: a CPU-scale source never shadows a GPU one
RECORD_KEYS = ("source", "target", "pair", "backbone", "method", "align", "rank", "scope", "data_fraction", "gpus",
               "num_envs", "iterations")
EXIT_OK, EXIT_FAILED, EXIT_INCOMPLETE = 0, 1, 3
DEFAULT_STARTUP_S = 60.0  # assumed time to build and compile a group before its first iteration


class SweepError(ValueError):
    """A sweep file or a sweep run is invalid; the message names the file, the key and the valid choices."""


def _leaf_defaults() -> tuple[dict[str, Any], set[str]]:
    """Every settable Cell setting as a dotted path -> its default, and the container paths."""
    leaves: dict[str, Any] = {}
    containers: set[str] = set()

    def walk(obj, prefix):
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            p = prefix + f.name
            if p == "seed":
                continue
            if dataclasses.is_dataclass(v):
                containers.add(p)
                walk(v, p + ".")
            elif isinstance(v, dict):
                containers.add(p)
                for k, x in v.items():
                    leaves[f"{p}.{k}"] = x
            else:
                leaves[p] = v

    walk(train.Cell(), "")
    return leaves, containers


_LEAVES, _CONTAINERS = _leaf_defaults()


# ----------------------------------------------------------------------------- valid ranges


def _show(v) -> str:
    """A value as the sweep file spells it (TOML): true, "text", [1, 2], -6."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_show(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_show(x)}" for k, x in v.items()) + "}"
    return repr(v)


@dataclass(frozen=True)
class Range:
    """The valid values of one numeric setting: an integer or a finite number between optional bounds."""

    kind: str  # "int" | "float" (a float setting also takes an integer: 1 is 1.0)
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False  # lo itself is excluded
    hi_open: bool = False

    def describe(self, plural: bool = False) -> str:
        noun = ("integers" if plural else "an integer") if self.kind == "int" else \
            ("numbers" if plural else "a number")
        lo, hi = self.lo, self.hi
        if lo is not None and hi is not None:
            return f"{noun} in {'(' if self.lo_open else '['}{lo:g}, {hi:g}{')' if self.hi_open else ']'}"
        if lo is not None:
            return f"{noun} {'>' if self.lo_open else '>='} {lo:g}"
        if hi is not None:
            return f"{noun} {'<' if self.hi_open else '<='} {hi:g}"
        return ("finite " if self.kind == "float" else "") + noun

    def ok(self, v) -> bool:
        if isinstance(v, bool) or not isinstance(v, int if self.kind == "int" else (int, float)):
            return False
        if not math.isfinite(v):
            return False
        if self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo):
            return False
        if self.hi is not None and (v >= self.hi if self.hi_open else v > self.hi):
            return False
        return True

    def convert(self, v):
        return float(v) if self.kind == "float" else v


@dataclass(frozen=True)
class ListRange:
    """A list-valued setting: its length and the range of every element; ``ordered``: low <= high."""

    item: Range
    min_len: int = 1
    max_len: int | None = None
    ordered: bool = False
    unique: bool = False

    def describe(self) -> str:
        items = ("distinct " if self.unique else "") + self.item.describe(plural=True)
        if self.max_len == self.min_len:
            what = f"a list of {self.min_len} {items}"
        elif self.min_len > 1:
            what = f"a list of at least {self.min_len} {items}"
        elif self.min_len == 1:
            what = f"a non-empty list of {items}"
        else:
            what = f"a list of {items}"
        return what + (" (low <= high)" if self.ordered else "")

    def ok(self, v) -> bool:
        if not isinstance(v, (list, tuple)) or len(v) < self.min_len:
            return False
        if self.max_len is not None and len(v) > self.max_len:
            return False
        if not all(self.item.ok(x) for x in v):
            return False
        if self.ordered and list(v) != sorted(v):
            return False
        return not (self.unique and len(set(v)) != len(v))

    def convert(self, v):
        return tuple(self.item.convert(x) for x in v)


_COUNT = Range("int", 1)  # sizes, counts, widths: >= 1
_INDEX = Range("int", 0)  # seeds and other indices: >= 0
_POS = Range("float", 0.0, lo_open=True)  # > 0
_NONNEG = Range("float", 0.0)  # >= 0
_REAL = Range("float")  # any finite number
_FRACTION = Range("float", 0.0, 1.0, lo_open=True)  # (0, 1]
_SPAN = ListRange(_POS, 2, 2, ordered=True)  # [low, high], 0 < low <= high

# Learning rates and gradient clip of a PPO training phase (study.ppo.Rates: ppo.pretrain.*, ppo.adapt.*)
_RATES = {"lr": _POS, "lr_min": _POS, "lr_max": _POS, "critic_lr": _POS, "max_grad_norm": _POS, "kl_target": _POS}

# Every numeric setting a sweep file can make, as it is spelled in a table: Cell fields by their
# dotted path, then the file's own keys (seeds, max_group, ...), [pretrain], [eval] and [slurm]
# keys with that prefix. One table, so a setting's range is stated once; a Cell field without an
# entry here is only type-checked (test_sweep.py checks that every numeric Cell field has one).
RANGES: dict[str, Range | ListRange] = {
    # PEFT (study.peft.PeftSpec)
    "rank": _COUNT, "max_rank": _COUNT, "alpha": _POS, "critic_rank": _COUNT, "critic_alpha": _POS,
    "adapter_dim": _COUNT, "prefix_len": _COUNT,
    # sizes
    "data_fraction": _FRACTION, "num_envs": _COUNT, "iterations": _COUNT, "gpus": _COUNT,
    # PPO (study.ppo.PPOConfig)
    "ppo.num_steps": _COUNT, "ppo.epochs": _COUNT, "ppo.minibatches": _COUNT, "ppo.clip": _POS,
    "ppo.value_clip": _REAL,  # <= 0 disables value clipping
    "ppo.gamma": _FRACTION, "ppo.lam": Range("float", 0.0, 1.0), "ppo.entropy_coef": _NONNEG,
    "ppo.value_coef": _NONNEG, "ppo.reward_scale": _POS, "ppo.lr_factor": Range("float", 1.0, lo_open=True),
    "ppo.diverge_kl": _POS, "ppo.diverge_iters": _COUNT, "ppo.diverge_value_loss": _POS,
    **{p: _RATES[p.rsplit(".", 1)[1]] for p in _LEAVES if p.startswith("ppo.") and p.rsplit(".", 1)[1] in _RATES},
    # environment (study.env.EnvConfig, study.rewards.RewardConfig, study.metrics.Termination)
    "env.history": _COUNT, "env.future_frames": _COUNT, "env.future_dt": _POS, "env.episode_s": _POS,
    "env.joint_noise": _NONNEG, "env.push_interval_s": _SPAN, "env.push_vel": _NONNEG, "env.friction_range": _SPAN,
    "env.mass_scale_range": _SPAN,
    **{p: _REAL for p in _LEAVES if p.startswith("env.rewards.weights.")},  # penalties are negative
    **{p: _POS for p in _LEAVES if p.startswith("env.rewards.sigma_")},
    **{f"env.termination.{k}": _POS for k in ("root_height", "root_tilt", "body_height")},
    # networks (study.train.NetConfig)
    "net.hidden": ListRange(_COUNT, 2), "net.enc_hidden": ListRange(_COUNT, 0), "net.d_model": _COUNT,
    "net.n_layers": _COUNT, "net.n_heads": _COUNT, "net.init_std": _POS,
    # the sweep file's own settings (top level or a scale section)
    "seeds": ListRange(_INDEX, 1, unique=True), "max_group": _COUNT, "ckpt_every": _COUNT,
    "pretrain.seed": _INDEX,
    # [eval] (study.evaluate.evaluate_policy keywords)
    "eval.seeds": ListRange(_INDEX, 1, unique=True), "eval.window_s": _POS, "eval.max_clips": _COUNT,
    "eval.num_envs": _COUNT,
    # [slurm] (submitit's update_parameters; other keys pass through unchecked)
    "slurm.timeout_min": _COUNT, "slurm.nodes": _COUNT, "slurm.tasks_per_node": _COUNT,
    "slurm.cpus_per_task": _COUNT, "slurm.gpus_per_node": _INDEX, "slurm.mem_gb": _POS,
}


def _check_range(key: str, v, where: str, label: str | None = None):
    """Check ``v`` against ``RANGES[key]``; returns it converted (ints -> floats for float settings,
    lists -> tuples). ``label`` is the name the message gives the setting (default: ``key``)."""
    r = RANGES[key]
    if not r.ok(v):
        inf = isinstance(v, float) and not math.isfinite(v)
        raise SweepError(f"{where}: {label or key} = {_show(v)}: must be {r.describe()}{' (finite)' if inf else ''}")
    return r.convert(v)


def _choices() -> dict[str, tuple]:
    from study import metrics, motion, ppo, robots

    names = tuple(robots.names())
    out = {"source": names, "target": names, "backbone": tuple(train.BACKBONES), "method": tuple(peft.METHODS),
           "align": tuple(train.ALIGN_MODES), "scope": tuple(peft.SCOPES) + (peft.NO_SCOPE,),
           "motions": tuple(motion.SPLITS), "ppo.schedule": tuple(ppo.SCHEDULES)}
    if "env.termination.tilt" in _LEAVES and hasattr(metrics, "TILTS"):
        out["env.termination.tilt"] = tuple(metrics.TILTS)
    return out


def _valid_at(prefix: str) -> list[str]:
    """The keys valid directly under ``prefix`` ('' for the top level)."""
    names = set()
    for p in list(_LEAVES) + sorted(_CONTAINERS):
        if p.startswith(prefix):
            names.add(p[len(prefix):].split(".")[0])
    if not prefix:
        names.add("pair")
    return sorted(names)


def _flatten(table: dict, where: str, prefix: str = "", allow: Sequence[str] = (), label: str = "") -> dict[str, Any]:
    """A (possibly nested) TOML table of settings -> {dotted path: value}, keys validated.
    ``label`` prefixes the keys' names in messages (``pretrain.`` in a scale section)."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        p = prefix + k
        if not prefix and k in allow:
            out[p] = v
        elif p in _CONTAINERS:
            if not isinstance(v, dict):
                raise SweepError(f"{where}: {label + p!r} is a table of settings (keys: "
                                 f"{', '.join(_valid_at(p + '.'))}); got {_show(v)}")
            out.update(_flatten(v, where, p + ".", label=label))
        elif p in _LEAVES or p == "pair":
            if isinstance(v, dict):
                raise SweepError(f"{where}: {label + p!r} is a single setting, not a table")
            out[p] = v
        elif p == "seed":
            raise SweepError(f"{where}: '{label}seed' is not a grid key: list the seeds as `seeds = [...]` at the "
                             f"top level of the file (or in a scale section)")
        else:
            valid = _valid_at(prefix) + ([a for a in allow] if not prefix else [])
            raise SweepError(f"{where}: unknown key {label + p!r}; valid: {', '.join(sorted(set(valid)))}")
    return out


def _is_axis(path: str, v) -> bool:
    if not isinstance(v, list):
        return False
    if isinstance(_LEAVES.get(path), tuple):  # checked values are tuples; an axis of them is a list
        return len(v) > 0 and all(isinstance(x, (list, tuple)) for x in v)
    return True


def _check_value(path: str, v, where: str, choices: dict, label: str = ""):
    """Type-, range- and choice-check one value of a setting; returns it converted (lists -> tuples).
    ``label`` prefixes the setting's name in messages (``pretrain.`` in a scale section)."""
    if path == "pair":
        if not (isinstance(v, str) and v.count("->") == 1):
            raise SweepError(f"{where}: {label}pair must look like 'g1->oli', got {v!r}")
        for side, name in zip(("source", "target"), v.split("->")):
            _check_value(side, name.strip(), where, choices, label)
        return v.replace(" ", "")
    if path in RANGES:
        return _check_range(path, v, where, label + path)
    d = _LEAVES[path]
    bad = None
    if isinstance(d, bool):
        if not isinstance(v, bool):
            bad = "true or false"
    elif isinstance(d, int):
        if isinstance(v, bool) or not isinstance(v, int):
            bad = "an integer"
    elif isinstance(d, float) or d is None:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            bad = "a finite number"
        else:
            v = float(v)
    elif isinstance(d, str):
        if not isinstance(v, str):
            bad = "a string"
    elif isinstance(d, tuple):
        kind = type(d[0]) if d else None
        if not isinstance(v, list):
            bad = "a list"
        elif kind is not None and not all(isinstance(x, (int, float) if kind is float else kind)
                                          and not isinstance(x, bool) for x in v):
            bad = f"a list of {kind.__name__}"
        else:
            v = tuple(float(x) if kind is float else x for x in v)
    if bad:
        raise SweepError(f"{where}: {label}{path} = {_show(v)}: must be {bad}")
    if path in choices and v not in choices[path]:
        raise SweepError(f"{where}: {label}{path} = {v!r} is not valid; valid: {', '.join(map(str, choices[path]))}")
    return v


def _check_table(flat: dict, where: str, choices: dict, axes_ok: bool, label: str = "") -> dict:
    out = {}
    for p, v in flat.items():
        if _is_axis(p, v):
            if not axes_ok:
                raise SweepError(f"{where}: {label}{p} = {_show(v)} is a list (an axis); axes are only allowed in "
                                 f"[grid] and [[include]]")
            if not v:
                raise SweepError(f"{where}: axis {label}{p} is empty")
            vals = [_check_value(p, x, where, choices, label) for x in v]
            if len(set(map(repr, vals))) != len(vals):
                raise SweepError(f"{where}: axis {label}{p} repeats a value: {_show(v)}")
            out[p] = vals
        else:
            out[p] = _check_value(p, v, where, choices, label)
    return out


# ----------------------------------------------------------------------------- sweep file


@dataclass(frozen=True)
class SweepFile:
    """A validated sweep file (the tables as flat {dotted path: value} dicts)."""

    path: Path
    name: str
    description: str
    seeds: tuple
    max_group: int | None
    ckpt_every: int
    defaults: dict
    grids: tuple  # ((where, flat table), ...): [grid] then each [[include]]
    pretrain: tuple  # (flat entry, ...)
    eval: dict
    slurm: dict
    scales: dict  # name -> {"cell": flat, "seeds", "max_group", "ckpt_every", "pretrain": flat, "eval", "slurm"}
    export: str = ""  # path template: a done cell's first-seed policy is copied there (source policies)


def _check_slurm(t: dict, where: str, label: str = "") -> dict:
    """A [slurm] table: its known numeric keys range-checked, the rest passed to submitit as they are."""
    for k, v in t.items():
        if f"slurm.{k}" in RANGES:
            _check_range(f"slurm.{k}", v, where, label + k)
    return t


def load(path) -> SweepFile:
    """Read and validate a sweep file (every scale section is checked by expanding it)."""
    path = Path(path)
    if not path.is_file():
        raise SweepError(f"sweep file {path} does not exist")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"{path}: not valid TOML: {e}") from e
    where = str(path)
    unknown = sorted(set(raw) - set(TOP_KEYS))
    if unknown:
        raise SweepError(f"{where}: unknown top-level key(s) {unknown}; valid: {', '.join(TOP_KEYS)}")
    name = raw.get("name")
    if not (isinstance(name, str) and name and all(c.isalnum() or c in "_-" for c in name)):
        raise SweepError(f"{where}: `name` (the results folder) must be a non-empty word of letters, digits, _ or -; "
                         f"got {name!r}")
    choices = _choices()
    seeds = _check_range("seeds", raw.get("seeds", [0]), where)
    max_group = raw.get("max_group")
    if max_group is not None:
        max_group = _check_range("max_group", max_group, where)
    ckpt_every = _check_range("ckpt_every", raw.get("ckpt_every", 50), where)
    export = _check_export(raw.get("export", ""), where)

    def table(v, what):
        if not isinstance(v, dict):
            raise SweepError(f"{where}: [{what}] must be a table")
        return v

    defaults = _check_table(_flatten(table(raw.get("defaults", {}), "defaults"), f"{where} [defaults]"),
                            f"{where} [defaults]", choices, axes_ok=False)
    grids = []
    if "grid" in raw:
        g = table(raw["grid"], "grid")
        grids.append((f"{where} [grid]", _check_table(_flatten(g, f"{where} [grid]"), f"{where} [grid]", choices, True)))
    inc = raw.get("include", [])
    if not (isinstance(inc, list) and all(isinstance(x, dict) for x in inc)):
        raise SweepError(f"{where}: include must be an array of tables ([[include]])")
    for i, t in enumerate(inc):
        w = f"{where} [[include]] #{i + 1}"
        grids.append((w, _check_table(_flatten(t, w), w, choices, True)))
    if not grids:
        raise SweepError(f"{where}: no cells: give a [grid] table and/or [[include]] tables")
    pre = raw.get("pretrain", [])
    pre = [pre] if isinstance(pre, dict) else pre
    if not (isinstance(pre, list) and all(isinstance(x, dict) for x in pre)):
        raise SweepError(f"{where}: pretrain must be a table ([pretrain]) or an array of tables ([[pretrain]])")
    pretrain = []
    for i, t in enumerate(pre):
        w = f"{where} [pretrain]" + (f" #{i + 1}" if len(pre) > 1 else "")
        pretrain.append(_check_pretrain(t, w, choices))
    ev = _check_eval(table(raw.get("eval", {}), "eval"), f"{where} [eval]")
    slurm = _check_slurm(table(raw.get("slurm", {}), "slurm"), f"{where} [slurm]")
    scales_raw = table(raw.get("scale", {}), "scale")
    if not scales_raw:
        raise SweepError(f"{where}: no [scale.<name>] section (e.g. [scale.cpu] and [scale.gpu])")
    scales = {}
    for sname, st in scales_raw.items():
        w = f"{where} [scale.{sname}]"
        st = table(st, f"scale.{sname}")
        special = {k: st[k] for k in SCALE_SPECIAL if k in st}
        pre_t = dict(table(special.get("pretrain", {}), f"scale.{sname}.pretrain"))
        pre_ckpt = pre_t.pop("ckpt", None)  # where this scale's sources live, e.g. another scale's exports
        if pre_ckpt is not None and (not isinstance(pre_ckpt, str) or not pre_ckpt.endswith(".npz")):
            raise SweepError(f"{w}: pretrain.ckpt must be a .npz path (may use {{robot}}, {{backbone}}, {{scale}}), "
                             f"got {pre_ckpt!r}")
        cell = _check_table(_flatten({k: v for k, v in st.items() if k not in SCALE_SPECIAL}, w), w, choices, False)
        for k in cell:
            for tw, t in [(f"{where} [defaults]", defaults)] + list(grids) + [(f"{where} [pretrain]", p) for p in pretrain]:
                if k in t:
                    raise SweepError(f"{w}: {k} is also set in {tw.removeprefix(where).strip()}; set it in one place "
                                     f"(sizes belong in the scale sections)")
        s = {"cell": cell,
             "seeds": _check_range("seeds", special["seeds"], w) if "seeds" in special else seeds,
             "max_group": _check_range("max_group", special["max_group"], w) if "max_group" in special else max_group,
             "ckpt_every": _check_range("ckpt_every", special["ckpt_every"], w) if "ckpt_every" in special
             else ckpt_every,
             "pretrain": _check_table(_flatten(pre_t, w, label="pretrain."), w, choices, False, label="pretrain."),
             "pretrain_ckpt": pre_ckpt,
             "eval": _check_eval(table(special.get("eval", {}), f"scale.{sname}.eval"), w, label="eval."),
             "slurm": _check_slurm(table(special.get("slurm", {}), f"scale.{sname}.slurm"), w, label="slurm.")}
        scales[sname] = s
    sf = SweepFile(path=path, name=name, description=str(raw.get("description", "")), seeds=seeds,
                   max_group=max_group, ckpt_every=ckpt_every, defaults=defaults, grids=tuple(grids),
                   pretrain=tuple(pretrain), eval=ev, slurm=slurm, scales=scales, export=export)
    for sname in scales:  # every scale must expand to valid cells
        expand(sf, sname, results=Path("/nonexistent-results"))
    return sf


def _check_export(v, where: str) -> str:
    """`export = "checkpoints/{scale}/{target}_{backbone}.npz"`: a path template of EXPORT_FIELDS."""
    if v == "":
        return ""
    if not isinstance(v, str) or not v.endswith(".npz"):
        raise SweepError(f"{where}: export must be a .npz path template, got {v!r}")
    try:
        fields = {f for _, f, _, _ in string.Formatter().parse(v) if f is not None}
    except ValueError as e:
        raise SweepError(f"{where}: export {v!r}: {e}") from None
    bad = sorted(fields - set(EXPORT_FIELDS))
    if bad:
        raise SweepError(f"{where}: export {v!r} uses unknown field(s) {bad}; valid: {', '.join(EXPORT_FIELDS)}")
    return v


def _check_pretrain(t: dict, where: str, choices: dict) -> dict:
    if "robot" not in t or "backbone" not in t:
        raise SweepError(f"{where}: needs `robot` and `backbone` (and optionally ckpt, seed, or Cell settings)")
    robot = _check_value("source", t["robot"], where, choices)
    bbs = t["backbone"] if isinstance(t["backbone"], list) else [t["backbone"]]
    bbs = [_check_value("backbone", b, where, choices) for b in bbs]
    ckpt = t.get("ckpt", DEFAULT_CKPT)
    if not isinstance(ckpt, str) or not ckpt:
        raise SweepError(f"{where}: ckpt must be a path (may use {{robot}}, {{backbone}}, {{scale}}), got {ckpt!r}")
    if len(bbs) > 1 and "{backbone}" not in ckpt:
        raise SweepError(f"{where}: several backbones need {{backbone}} in ckpt, got {ckpt!r}")
    seed = _check_range("pretrain.seed", t.get("seed", 0), where, "seed")
    rest = {k: v for k, v in t.items() if k not in PRETRAIN_KEYS}
    cell = _check_table(_flatten(rest, where), where, choices, False)
    for k in ("source", "target", "pair", "method", "backbone", "source_ckpt"):
        if k in cell:
            raise SweepError(f"{where}: {k} is fixed for pretraining (scratch on `robot`); remove it")
    return {"robot": robot, "backbones": tuple(bbs), "ckpt": ckpt, "seed": seed, "cell": cell}


def _check_eval(t: dict, where: str, label: str = "") -> dict:
    """An [eval] table (``label`` = ``eval.`` in a scale section): sets, seeds, enabled, and
    evaluate_policy keywords, each type- and range-checked."""
    out = dict(t)
    if "sets" in out:
        from study import motion

        s = out["sets"]
        if not (isinstance(s, list) and s and all(isinstance(x, str) for x in s)):
            raise SweepError(f"{where}: {label}sets = {_show(s)}: must be a non-empty list of set names")
        bad = [x for x in s if x not in motion.SPLITS]
        if bad:
            raise SweepError(f"{where}: unknown evaluation set(s) {bad}; valid: {', '.join(motion.SPLITS)}")
    if "seeds" in out:
        out["seeds"] = _check_range("eval.seeds", out["seeds"], where, label + "seeds")
    if "enabled" in out and not isinstance(out["enabled"], bool):
        raise SweepError(f"{where}: {label}enabled = {_show(out['enabled'])}: must be true or false")
    kw = {k: v for k, v in out.items() if k not in ("sets", "seeds", "enabled")}
    if kw and importlib.util.find_spec("study.evaluate") is not None:
        from study import evaluate

        valid = [p for p in inspect.signature(evaluate.evaluate_policy).parameters
                 if p not in ("policy_path", "sets", "motions", "robot")]
        bad = sorted(set(kw) - set(valid))
        if bad:
            raise SweepError(f"{where}: unknown evaluation key(s) {bad}; valid: sets, seeds, enabled, {', '.join(valid)}")
        backends = getattr(evaluate, "BACKENDS", None)
        if "backend" in kw and backends is not None and kw["backend"] not in backends:
            raise SweepError(f"{where}: {label}backend = {_show(kw['backend'])} is not valid; valid: "
                             f"{', '.join(backends)}")
        if "motions_dir" in kw and not isinstance(kw["motions_dir"], str):
            raise SweepError(f"{where}: {label}motions_dir = {_show(kw['motions_dir'])}: must be a path (a string)")
    for k in kw:
        if f"eval.{k}" in RANGES:
            out[k] = _check_range(f"eval.{k}", kw[k], where, label + k)
    return out


# ----------------------------------------------------------------------------- expansion


@dataclass(frozen=True)
class CellPlan:
    """One parquet cell: a grid point without its seed. ``cell`` is the trained config (seed = first seed)."""

    cell_id: str
    index: int
    record: dict  # the cells.parquet grid keys (source and pair as declared)
    cell: train.Cell
    seeds: tuple
    settings: dict  # the declared settings (flat), for logs and wandb config
    pretrain: str | None  # key of the PretrainPlan it needs
    export: Path | None = None  # where its first-seed policy is copied once done (SweepFile.export)

    @property
    def members(self) -> tuple:
        return tuple(dataclasses.replace(self.cell, seed=s) for s in self.seeds)


@dataclass(frozen=True)
class PretrainPlan:
    key: str  # "robot/backbone"
    robot: str
    backbone: str
    ckpt: Path
    cell: train.Cell
    run_dir: Path


@dataclass(frozen=True)
class GroupPlan:
    """Cells trained as one vmapped program: ``members`` are the runs, ``member_index[i][j]`` is the
    member of cell i's seed j."""

    group_id: str
    cells: tuple
    members: tuple
    member_index: tuple
    run_dir: Path


@dataclass(frozen=True)
class Plan:
    sweep: SweepFile
    scale: str
    results: Path
    folder: Path
    cells: tuple  # every cell of the grid
    selected: tuple  # after --only
    pretrains: dict
    max_group: int | None
    ckpt_every: int
    eval: dict
    slurm: dict
    collapsed: int  # grid points merged into an equal cell

    @property
    def name(self) -> str:
        return self.sweep.name


def _canon(x) -> str:
    return json.dumps(x, sort_keys=True, default=list, separators=(",", ":"))


def _hash(x, n: int = 8) -> str:
    return hashlib.sha1(_canon(x).encode()).hexdigest()[:n]


def _set_path(d: dict, path: str, value) -> None:
    parts = path.split(".")
    for p in parts[:-1]:
        d = d[p]
    d[parts[-1]] = list(value) if isinstance(value, tuple) else value


def _normalize(d: dict) -> dict:
    """Reset settings the cell's method ignores to their defaults (so equal runs are one cell)."""
    base = train.Cell()
    m = d["method"]
    if m != "lora":
        for k in ("rank", "max_rank", "alpha", "rslora"):
            d[k] = getattr(base, k)
    if m != "adapter":
        d["adapter_dim"] = base.adapter_dim
    if m != "prefix":
        d["prefix_len"] = base.prefix_len
    if m not in peft.PEFT_METHODS:
        d["scope"] = peft.NO_SCOPE
    if m == "scratch":
        d["align"] = "aligned"
        d["source_ckpt"] = ""
    return d


def _resolve_path(p: str, results: Path, scale: str, **fmt) -> Path:
    p = Path(p.format(scale=scale, **fmt))
    return p if p.is_absolute() else results / p


def _cell_from(d: dict, where: str) -> train.Cell:
    try:
        return train.Cell.from_dict(d)
    except (ValueError, TypeError) as e:
        raise SweepError(f"{where}: {e}") from e


def expand(sf: SweepFile, scale: str, results=None, only: Sequence[str] = ()) -> Plan:
    """Expand a sweep file at a scale into cells (and the pretraining runs they need)."""
    if scale not in sf.scales:
        raise SweepError(f"{sf.path}: no scale {scale!r}; defined: {', '.join(sf.scales)}")
    sc = sf.scales[scale]
    results = Path(results) if results is not None else paths.RESULTS_DIR
    folder = results / sf.name
    base_dict = json.loads(_canon(dataclasses.asdict(train.Cell())))

    # pretraining runs
    pretrains: dict[str, PretrainPlan] = {}
    for entry in sf.pretrain:
        for bb in entry["backbones"]:
            d = copy.deepcopy(base_dict)
            for p, v in list(sf.defaults.items()) + list(sc["cell"].items()) + list(entry["cell"].items()) \
                    + list(sc["pretrain"].items()):
                if p in ("source", "target", "pair", "method", "backbone", "align", "source_ckpt", "rank", "scope",
                         "data_fraction"):
                    continue
                _set_path(d, p, v)
            d.update(source=entry["robot"], target=entry["robot"], backbone=bb, method="scratch", seed=entry["seed"])
            d = _normalize(d)
            key = f"{entry['robot']}/{bb}"
            w = f"{sf.path} [pretrain] {key}"
            if key in pretrains:
                raise SweepError(f"{w}: declared twice")
            cell = _cell_from(d, w)
            ckpt = _resolve_path(sc.get("pretrain_ckpt") or entry["ckpt"], results, scale, robot=entry["robot"],
                                 backbone=bb)
            same = [k for k, pre in pretrains.items() if pre.ckpt == ckpt]
            if same:  # e.g. a scale's pretrain.ckpt without {robot} or {backbone}
                raise SweepError(f"{w}: its checkpoint {ckpt} is also {same[0]}'s; give each source its own "
                                 f"path (use {{robot}} and {{backbone}} in ckpt)")
            h = _hash({k: v for k, v in cell.to_dict().items() if k != "source_ckpt"})
            pretrains[key] = PretrainPlan(key=key, robot=entry["robot"], backbone=bb, ckpt=ckpt, cell=cell,
                                          run_dir=results / "checkpoints" / "runs" / f"{entry['robot']}_{bb}-{h}")

    cells: list[CellPlan] = []
    seen: dict[str, int] = {}
    collapsed = 0
    raw_points = []
    for where, table in sf.grids:
        axes = [(k, v) for k, v in table.items() if _is_axis(k, v)]
        fixed = {k: v for k, v in table.items() if not _is_axis(k, v)}
        if "pair" in table and ("source" in table or "target" in table):
            raise SweepError(f"{where}: give either pair or source/target, not both")
        for combo in itertools.product(*[v for _, v in axes]):
            pt = dict(fixed)
            pt.update(zip([k for k, _ in axes], combo))
            raw_points.append((where, pt))
    for where, pt in raw_points:
        settings = {**sf.defaults, **pt}
        if "pair" in pt:
            settings.pop("source", None)
            settings.pop("target", None)
        d = copy.deepcopy(base_dict)
        for p, v in list(settings.items()) + list(sc["cell"].items()):
            if p == "pair":
                d["source"], d["target"] = v.split("->")
            else:
                _set_path(d, p, v)
        d = _normalize(d)
        declared_source = d["source"]
        pre_key = None
        if d["method"] != "scratch":
            if not d["source_ckpt"]:
                pre_key = f"{d['source']}/{d['backbone']}"
                if pre_key not in pretrains:
                    have = ", ".join(pretrains) or "none"
                    raise SweepError(f"{where}: cell {d['source']}->{d['target']} ({d['method']}, {d['backbone']}) "
                                     f"needs a pretrained {pre_key} policy: declare it in [pretrain] "
                                     f"(declared: {have}) or set source_ckpt")
                pre = pretrains[pre_key]
                d["source_ckpt"] = str(pre.ckpt)
                _check_compatible(pre.cell, d, where)
            else:
                d["source_ckpt"] = str(_resolve_path(d["source_ckpt"], results, scale))
        else:
            d["source"] = d["target"]  # scratch: the target's own policy
        d["seed"] = sc["seeds"][0]
        cell = _cell_from(d, where)
        try:
            cell.static_key()  # PeftSpec validation (scope, ranks)
        except ValueError as e:
            raise SweepError(f"{where}: {e}") from e
        record = {"source": declared_source, "target": cell.target, "pair": f"{declared_source}->{cell.target}",
                  "backbone": cell.backbone, "method": cell.method, "align": cell.align == "aligned",
                  "rank": cell.rank if cell.method == "lora" else None, "scope": cell.peft_spec.scope,
                  "data_fraction": cell.data_fraction, "gpus": cell.gpus, "num_envs": cell.num_envs,
                  "iterations": cell.iterations}
        ident = {"record": record, "cell": {k: v for k, v in cell.to_dict().items() if k not in ("seed", "source_ckpt")},
                 "seeds": list(sc["seeds"])}
        h = _hash(ident)
        if h in seen:
            collapsed += 1
            continue
        seen[h] = len(cells)
        cells.append(CellPlan(cell_id=h, index=len(cells), record=record, cell=cell, seeds=tuple(sc["seeds"]),
                              settings={k: (list(v) if isinstance(v, tuple) else v) for k, v in settings.items()},
                              pretrain=pre_key))
    # readable ids from the cell alone (adding cells to a grid never renames the others), then the hash
    cells = [dataclasses.replace(c, cell_id=_slug(c.record) + "-" + c.cell_id) for c in cells]
    if sf.export:
        owner: dict[Path, str] = {}
        for i, c in enumerate(cells):
            r = c.record
            dst = _resolve_path(sf.export, results, scale, source=r["source"], target=r["target"],
                                backbone=r["backbone"], method=r["method"])
            if dst in owner:
                raise SweepError(f"{sf.path}: export {sf.export!r} sends cells {owner[dst]} and {c.cell_id} to one "
                                 f"file {dst}; add fields ({', '.join(EXPORT_FIELDS)}) to tell them apart")
            owner[dst] = c.cell_id
            cells[i] = dataclasses.replace(c, export=dst)
    selected = _select(cells, only)
    return Plan(sweep=sf, scale=scale, results=results, folder=folder, cells=tuple(cells), selected=tuple(selected),
                pretrains=pretrains, max_group=sc["max_group"], ckpt_every=sc["ckpt_every"],
                eval={**sf.eval, **sc["eval"]}, slurm={**sf.slurm, **sc["slurm"]}, collapsed=collapsed)


def _slug(r: dict) -> str:
    toks = [r["pair"].replace("->", "-"), r["backbone"], r["method"]]
    if not r["align"]:
        toks.append("noalign")
    if r["scope"] != peft.NO_SCOPE:
        toks.append(r["scope"])
    if r["rank"] is not None:
        toks.append(f"r{r['rank']}")
    if r["data_fraction"] != 1.0:
        toks.append(f"df{r['data_fraction']:g}")
    if r["gpus"] != 1:
        toks.append(f"g{r['gpus']}")
    return "-".join(toks)


def _check_compatible(pre: train.Cell, d: dict, where: str) -> None:
    """A transfer cell must use the network its pretrained source policy has."""
    p = pre.to_dict()
    for path in ("backbone", "net", "env.history"):
        a, b = p, d
        for part in path.split("."):
            a, b = a[part], b[part]
        if _canon(a) != _canon(b):
            raise SweepError(f"{where}: {path} = {b!r} differs from the pretrained source policy's {a!r}; "
                             f"set it in [defaults] or the scale section so both use it")


def _match(v, s: str) -> bool:
    if isinstance(v, bool):
        return s.lower() in ("true", "1", "yes", "aligned") if v else s.lower() in ("false", "0", "no", "none")
    if isinstance(v, (int, float)) and v is not None:
        try:
            return math.isclose(float(s), float(v))
        except ValueError:
            return False
    if isinstance(v, (list, tuple)):
        return s.replace(" ", "") in (_canon(list(v)), ",".join(map(str, v)))
    return str(v) == s


def _select(cells: Sequence[CellPlan], only: Sequence[str]) -> list[CellPlan]:
    """``--only KEY=VAL[,VAL...]``: same key ORs its values, different keys AND."""
    if not only:
        return list(cells)
    want: dict[str, list[str]] = {}
    for o in only:
        if "=" not in o:
            raise SweepError(f"--only {o!r}: expected KEY=VALUE")
        k, v = o.split("=", 1)
        want.setdefault(k.strip(), []).extend(x.strip() for x in v.split(","))
    valid = ["cell_id", "source", "pair", "scope", "rank"] + [p for p in _LEAVES]
    for k in want:
        if k not in valid:
            raise SweepError(f"--only {k}: unknown key; valid: {', '.join(sorted(set(valid)))}")

    def value(c: CellPlan, k):
        if k == "cell_id":
            return c.cell_id
        if k in ("source", "pair", "scope", "rank"):
            return c.record[k]
        d = c.cell.to_dict()
        for part in k.split("."):
            d = d[part]
        return d

    out = [c for c in cells if all(any(_match(value(c, k), s) for s in vs) for k, vs in want.items())]
    if not out:
        raise SweepError(f"--only {' '.join(only)} selects no cell of the grid")
    return out


def group_cells(cells: Sequence[CellPlan], max_group: int | None = None, run_root=None) -> list[GroupPlan]:
    """Cells whose runs share static shapes and iteration count -> vmapped groups (chunks of whole cells)."""
    buckets: dict[tuple, list[CellPlan]] = {}
    for c in cells:
        buckets.setdefault((c.cell.static_key(), c.cell.iterations), []).append(c)
    out = []
    for bucket in buckets.values():
        chunks, cur, n = [], [], 0
        for c in bucket:
            k = len(c.seeds)
            if max_group is not None and k > max_group:
                raise SweepError(f"cell {c.cell_id} has {k} seeds, more than max_group = {max_group}")
            if cur and max_group is not None and n + k > max_group:
                chunks.append(cur)
                cur, n = [], 0
            cur.append(c)
            n += k
        if cur:
            chunks.append(cur)
        out += [_make_group_plan(ch, run_root) for ch in chunks]
    return out


def _make_group_plan(cells: Sequence[CellPlan], run_root=None) -> GroupPlan:
    members, index, keys = [], [], {}
    for c in cells:
        idx = []
        for m in c.members:
            k = _canon(m.to_dict())
            if k not in keys:
                keys[k] = len(members)
                members.append(m)
            idx.append(keys[k])
        index.append(tuple(idx))
    m0 = members[0]
    ident = [{k: v for k, v in m.to_dict().items() if k != "source_ckpt"} for m in members]
    gid = f"{m0.method}-{m0.target}-{m0.backbone}-k{len(members)}-{_hash(ident)}"
    run_dir = (Path(run_root) / gid) if run_root is not None else Path("runs") / gid
    return GroupPlan(group_id=gid, cells=tuple(cells), members=tuple(members), member_index=tuple(index),
                     run_dir=run_dir)


# ----------------------------------------------------------------------------- devices and sharding


def devices_for(cell: train.Cell, devices=None) -> tuple[list, str]:
    """The devices a cell's group runs on: up to ``cell.gpus`` of those present, dividing the env count.

    Returns (devices, note); the note says when fewer devices than asked are used (emulation:
    the cell still runs ``cell.total_envs`` environments, on what there is)."""
    import jax

    avail = list(devices) if devices is not None else jax.devices()
    n = min(cell.gpus, len(avail))
    while n > 1 and cell.total_envs % n:
        n -= 1
    note = ""
    if n < cell.gpus:
        note = (f"asked for {cell.gpus} GPUs, {len(avail)} device(s) present: running {cell.total_envs} environments "
                f"({cell.num_envs} per GPU x {cell.gpus}) on {n} {avail[0].platform} device(s)")
    return avail[:n], note


def state_shardings(state, devices):
    """Shardings for a (K, ...) TrainState: env_state leaves split on their env axis (axis 1) over a
    1-D mesh of ``devices``, everything else (parameters, optimizer, normalizer, keys) replicated."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    import jax

    mesh = Mesh(np.asarray(list(devices)), ("env",))
    rep = NamedSharding(mesh, P())
    split = NamedSharding(mesh, P(None, "env"))
    n = len(devices)

    def env_leaf(x):
        if len(x.shape) < 2 or x.shape[1] % n:
            raise ValueError(f"shard_state: env_state leaf of shape {x.shape} has no env axis divisible by {n} devices")
        return split

    out = jax.tree.map(lambda x: rep, state)
    return out.replace(env_state=jax.tree.map(env_leaf, state.env_state))


def shard_state(state, devices):
    """Place a group's TrainState on ``devices``: environments sharded on axis 1, the rest replicated."""
    import jax

    return jax.device_put(state, state_shardings(state, devices))


def shard_group(group: train.Group, devices) -> train.Group:
    """The same group with init/step compiled for ``devices`` (explicit in/out shardings, so the
    state stays sharded across iterations and a restored checkpoint is placed the same way)."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

    devices = list(devices)
    if len(devices) <= 1:
        return group
    abstract = jax.eval_shape(jax.vmap(group.program.init), group.keys, group.masks, group.clip_weight, group.hp)
    sh = state_shardings(abstract, devices)
    rep = NamedSharding(Mesh(np.asarray(devices), ("env",)), P())
    init = jax.jit(jax.vmap(group.program.init), out_shardings=sh)
    step = jax.jit(jax.vmap(group.program.step), in_shardings=(sh,), out_shardings=(sh, rep), donate_argnums=0)
    return dataclasses.replace(group, init=init, step=step)


_GROUP_CACHE: dict[tuple, train.Group] = {}


def _regroup(template: train.Group, cells: Sequence[train.Cell]) -> train.Group:
    """A built group's program for other cells of the same static key and count (what make_group
    computes per cell: masks, clip weights, keys, PPO numbers)."""
    return dataclasses.replace(template, cells=tuple(cells), **train.group_data(cells, template.program.n_clips))


def build_group(members: Sequence[train.Cell], devices=None) -> train.Group:
    """make_group (plus sharding over several devices), reusing this process's compiled program
    for a group of the same static key, size and devices."""
    members = tuple(members)
    devices = list(devices) if devices is not None else None
    key = (members[0].static_key(), len(members), tuple(str(d) for d in devices or ()))
    if key in _GROUP_CACHE:
        return _regroup(_GROUP_CACHE[key], members)
    g = train.make_group(members)
    if devices is not None and len(devices) > 1:
        g = shard_group(g, devices)
    while len(_GROUP_CACHE) >= 4:
        _GROUP_CACHE.pop(next(iter(_GROUP_CACHE)))
    _GROUP_CACHE[key] = g
    return g


def _params(program: train.Program, cell: train.Cell) -> dict:
    """Trainable/total parameters of one cell as train.make_train counts them (log_std included)."""
    c = peft.count_params(program.net_spec, cell.peft_spec)
    t_dim = program.net_spec.action_dim
    trainable, total = c["trainable"] + t_dim, c["total"] + t_dim
    return {"trainable": int(trainable), "total": int(total), "pct": 100.0 * trainable / total}


# ----------------------------------------------------------------------------- files


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _atomic_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None


def _event(folder: Path, event: str, **kw) -> None:
    """Append one line to <sweep>/events.jsonl (append-only; O_APPEND keeps lines whole across processes)."""
    folder.mkdir(parents=True, exist_ok=True)
    line = json.dumps({"t": round(time.time(), 3), "pid": os.getpid(), "event": event, **kw}, default=str) + "\n"
    fd = os.open(folder / "events.jsonl", os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line.encode())
    finally:
        os.close(fd)


def events(folder) -> list[dict]:
    """The events of a sweep folder (see ``_event``)."""
    p = Path(folder) / "events.jsonl"
    if not p.exists():
        return []
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()]


def _frame(rows: list[dict], columns: Sequence[str]):
    import pandas as pd

    df = pd.DataFrame(rows, columns=list(columns))
    for c in columns:
        if c in _INT_COLS:
            df[c] = pd.array([None if (v is None or (isinstance(v, float) and math.isnan(v))) else int(v)
                              for v in df[c]], dtype="Int64")
        elif c in _FLOAT_COLS:
            df[c] = pd.to_numeric(df[c], errors="coerce").astype("float64")
        elif c == "align":
            df[c] = df[c].astype(bool)
        else:
            df[c] = df[c].astype(object).where(df[c].notna(), "")
            df[c] = df[c].astype(str)
    return df


class ResultStore:
    """The three parquet files of a sweep, replaced by cell_id and rewritten atomically."""

    TABLES = {"cells": CELL_COLUMNS, "curves": CURVE_COLUMNS, "eval": EVAL_COLUMNS}

    def __init__(self, folder: Path):
        import pandas as pd

        self.folder = Path(folder)
        self.frames = {}
        for t, cols in self.TABLES.items():
            f = self.folder / f"{t}.parquet"
            if f.exists():
                try:
                    df = pd.read_parquet(f)
                except Exception as e:
                    raise SweepError(f"{f} is unreadable ({type(e).__name__}: {e}); move it away to start over") from e
                missing = [c for c in cols if c not in df.columns]
                if missing:
                    raise SweepError(f"{f}: missing columns {missing} (schema: docs/CONTRACTS.md)")
                self.frames[t] = df[list(cols)]
            else:
                self.frames[t] = _frame([], cols)

    def status(self) -> dict[str, dict]:
        df = self.frames["cells"]
        return {r["cell_id"]: r for r in df.to_dict("records")}

    def eval_cells(self) -> set[tuple[str, int]]:
        """(cell_id, seed) pairs that have evaluation rows."""
        df = self.frames["eval"]
        return {(c, int(s)) for c, s in zip(df["cell_id"], df["seed"])}

    def update(self, cells: list[dict] | None = None, curves: list[dict] | None = None,
               evals: list[dict] | None = None, replace_ids: Sequence[str] | None = None) -> None:
        """Replace the rows of ``replace_ids`` (default: the ids in ``cells``) in each table given (None:
        untouched) and write curves, then eval, then cells, each atomically."""
        import pandas as pd

        ids = set(replace_ids) if replace_ids is not None else {r["cell_id"] for r in cells or []}
        for t, rows in (("curves", curves), ("eval", evals), ("cells", cells)):
            if rows is None:
                continue
            old = self.frames[t]
            old = old[~old["cell_id"].isin(ids)]
            new = _frame(rows, self.TABLES[t])
            df = pd.concat([old, new], ignore_index=True) if len(old) else new
            if t == "curves":
                df = df.sort_values(["cell_id", "seed", "iteration"], kind="stable").reset_index(drop=True)
            self.frames[t] = df
            self._write(t)

    def drop(self, ids: Sequence[str]) -> None:
        ids = set(ids)
        for t in ("curves", "eval", "cells"):
            self.frames[t] = self.frames[t][~self.frames[t]["cell_id"].isin(ids)].reset_index(drop=True)
            self._write(t)

    def _write(self, t: str) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / f"{t}.parquet"
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        self.frames[t].to_parquet(tmp, index=False)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)


def git_rev() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=paths.PROJECT_ROOT, capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=paths.PROJECT_ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return (rev + ("-dirty" if dirty else "")) if rev else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


# ----------------------------------------------------------------------------- the job (one group)


def _bar(total, desc, position=0, initial=0, disable=False, unit="it"):
    from tqdm import tqdm

    tty = sys.stderr.isatty()
    return tqdm(total=total, desc=desc, position=position, initial=initial, leave=position == 0,
                dynamic_ncols=True, mininterval=0.5 if tty else 10.0, disable=disable, unit=unit, file=sys.stderr)


class _Wandb:
    """One wandb run per (cell, seed), logged live; offline unless WANDB_MODE says otherwise."""

    def __init__(self, cfg: dict, folder: Path):
        self.runs = []
        try:
            import wandb

            mode = os.environ.get("WANDB_MODE", "offline")
            for r in cfg["runs"]:
                run = wandb.init(project=cfg.get("project", "any2any"), id=r["id"], name=r["name"],
                                 group=cfg.get("group"), job_type=r["job_type"], config=r["config"], mode=mode,
                                 resume="allow", reinit="create_new", settings=wandb.Settings(silent=True))
                self.runs.append((r["member"], run))
        except Exception as e:  # logging must never stop training
            log.warning("wandb disabled for this group: %s: %s", type(e).__name__, e)
            _event(folder, "wandb_error", error=f"{type(e).__name__}: {e}")
            self.finish()
            self.runs = []

    def log(self, it: int, metrics: dict) -> None:
        for k, run in self.runs:
            try:
                run.log({m: float(np.asarray(v)[k]) for m, v in metrics.items()}, step=int(it))
            except Exception as e:
                log.warning("wandb log failed: %s", e)

    def summary(self, member: int, values: dict) -> None:
        for k, run in self.runs:
            if k == member:
                for key, v in values.items():
                    run.summary[key] = v

    def finish(self) -> None:
        for _, run in self.runs:
            try:
                run.finish()
            except Exception:
                pass


def run_group_job(job: dict) -> dict:
    """Train (or resume) one group, then evaluate its policies; picklable for submitit.

    ``job`` is JSON-able (see ``_job_payload``). Writes ``result.json`` in the run folder once
    training is finished (the durable record a later invocation ingests) and returns it, or
    ``{"finished": False, ...}`` when stopped by the time budget, or ``{"error": ...}``."""
    t_job = time.time()
    run_dir = Path(job["run_dir"])
    folder = Path(job["folder"])
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = _lock(run_dir)
    if lock is False:
        msg = f"{run_dir} is in use by another process (a job of an earlier invocation?)"
        log.warning("group %s: %s; leaving it alone", job["group_id"], msg)
        _event(folder, "group_busy", group_id=job["group_id"])
        return {"finished": False, "interrupted": msg}
    try:
        members = [train.Cell.from_dict(d) for d in job["members"]]
        res_path = run_dir / "result.json"
        result = _read_json(res_path)
        if result is not None and result.get("members_key") != job["members_key"]:
            raise RuntimeError(f"{res_path} belongs to other runs than this group's; move {run_dir} away")
        if result is None or not result.get("finished"):
            if job.get("mode") == "eval":
                return {"error": f"no finished training in {run_dir} to evaluate"}
            result = _train_job(job, members, run_dir, folder, t_job)
            if not result.get("finished"):
                return result
        if job.get("copy_policy_to"):
            _atomic_copy(run_dir / result["policies"][0], Path(job["copy_policy_to"]))
            _event(folder, "pretrain_saved", ckpt=job["copy_policy_to"], group_id=job["group_id"])
        if job.get("eval") is not None:
            result = _eval_job(job, result, run_dir, folder, t_job)
        return result
    except Exception as e:
        tb = traceback.format_exc()
        log.error("group %s failed: %s\n%s", job["group_id"], e, tb)
        _event(folder, "group_error", group_id=job["group_id"], error=f"{type(e).__name__}: {e}")
        return {"error": f"{type(e).__name__}: {e}", "traceback": tb, "finished": False}
    finally:
        if lock is not None:
            lock.close()


def _lock(run_dir: Path):
    """An exclusive lock on the run folder (released when the process ends, even by SIGKILL), so
    two jobs never train the same group. None where the filesystem has no flock, False if held."""
    import fcntl

    f = open(run_dir / ".lock", "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        return False
    except OSError as e:
        log.warning("no lock on %s (%s): make sure no other job trains this group", run_dir, e)
        f.close()
        return None
    f.seek(0)
    f.truncate()
    f.write(json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "t": time.time()}))
    f.flush()
    return f


def _train_job(job: dict, members, run_dir: Path, folder: Path, t_job: float) -> dict:
    devices, note = devices_for(members[0])
    if note:
        log.info("group %s: %s", job["group_id"], note)
    _event(folder, "group_start", group_id=job["group_id"], members=len(members), host=socket.gethostname(),
           devices=len(devices))
    group = build_group(members, devices)
    total = max(m.iterations for m in members)
    bars = []  # created at the first iteration, so its rate leaves out building and compiling
    wb = _Wandb(job["wandb"], folder) if job.get("wandb") else None
    first = {}
    budget = job.get("time_budget_s")

    def on_it(it, metrics):
        if not first:
            first["it"] = it - 1
            first["startup_s"] = time.time() - t_job
            bars.append(_bar(total, job.get("label", job["group_id"])[:40], position=job.get("position", 0),
                             initial=it - 1, disable=not job.get("progress", True)))
        bar = bars[0]
        bar.update(it - bar.n)
        bar.set_postfix(reward=f"{float(np.mean(metrics['reward_total'])):.3f}",
                        joint=f"{float(np.mean(metrics['reward_joint_pos'])):.3f}",
                        kl=f"{float(np.mean(metrics['kl'])):.4f}", refresh=False)
        if wb is not None:
            wb.log(it, metrics)

    train_budget = None
    if budget is not None:  # leave a margin for the last iteration, the checkpoint and the parquet write
        train_budget = max(1.0, budget - min(15.0, 0.05 * budget) - (time.time() - t_job))
    try:
        out = train.train_group(group, run_dir, iterations=total, ckpt_every=job["ckpt_every"], on_iteration=on_it,
                                time_budget_s=train_budget, log=lambda line: log.info("group %s: %s", job["group_id"], line))
    finally:
        for bar in bars:
            bar.close()
    out.pop("state", None)  # the final state lives on in the checkpoint and the policy files
    attempt = {"t": time.time(), "host": socket.gethostname(), "from": first.get("it", out["iteration"]),
               "to": out["iteration"], "finished": bool(out["finished"]), "compile_s": out["compile_s"],
               "wall_s": out["wall_s"], "startup_s": first.get("startup_s"), "gpus_used": len(devices)}
    with open(run_dir / "attempts.jsonl", "a") as f:
        f.write(json.dumps(attempt) + "\n")
    attempts = _attempts(run_dir)
    params = [_params(group.program, m) for m in members]
    result = {"group_id": job["group_id"], "members_key": job["members_key"], "finished": bool(out["finished"]),
              "iteration": int(out["iteration"]), "status": [int(s) for s in out["status"]],
              "policies": [Path(p).name for p in out["policies"]], "gpus_used": len(devices),
              "device_note": note, "params": params, "compile_s": float(sum(a["compile_s"] for a in attempts)),
              "wall_s": float(sum(a["wall_s"] for a in attempts)), "startup_s": first.get("startup_s"),
              "eval": {}, "eval_note": ""}
    _event(folder, "group_end" if out["finished"] else "group_stopped", group_id=job["group_id"],
           iteration=out["iteration"], compile_s=out["compile_s"], wall_s=out["wall_s"])
    if wb is not None:
        if out["finished"]:
            for k in range(len(members)):
                wb.summary(k, {"status": int(out["status"][k]), "trainable_pct": params[k]["pct"]})
        wb.finish()
    if out["finished"]:
        _atomic_write_text(run_dir / "result.json", json.dumps(result, indent=1))
    return result


def evaluator_status() -> tuple[bool, str]:
    """(available, why not): whether study.evaluate.evaluate_policy exists."""
    if importlib.util.find_spec("study.evaluate") is None:
        return False, "study.evaluate is not installed (no module study/evaluate.py)"
    try:
        from study import evaluate
    except Exception as e:
        return False, f"study.evaluate failed to import: {type(e).__name__}: {e}"
    if not hasattr(evaluate, "evaluate_policy"):
        return False, "study.evaluate has no evaluate_policy"
    return True, ""


def _eval_job(job: dict, result: dict, run_dir: Path, folder: Path, t_job: float) -> dict:
    ev = job["eval"]
    want = [c for c in EVAL_COLUMNS if c not in ("sweep", "cell_id", "seed")]
    stored = result.get("eval", {})

    def complete(k) -> bool:  # rows written before a column joined the schema are evaluated again
        rows = stored.get(str(k))
        return bool(rows) and all(c in r for r in rows for c in want)

    todo = [k for k in job.get("eval_members", []) if result["status"][k] == 0 and not complete(k)]
    if not todo:
        return result
    ok, why = evaluator_status()
    if not ok:
        msg = f"evaluation skipped: {why}"
        log.warning("group %s: %s; eval.parquet gets no rows for it", job["group_id"], msg)
        _event(folder, "eval_skipped", group_id=job["group_id"], reason=why)
        result["eval_note"] = msg
        return result
    from study import evaluate

    kwargs = {k: v for k, v in ev.items() if k not in ("sets", "seeds", "enabled")}
    sets = tuple(ev.get("sets", evaluate.SETS))
    budget = job.get("time_budget_s")
    errors = dict(result.get("eval_errors", {}))
    for k in todo:
        if budget is not None and time.time() - t_job > budget:
            result["eval_note"] = "evaluation postponed: time budget used up (runs on the next invocation)"
            log.info("group %s: %s", job["group_id"], result["eval_note"])
            break
        policy = run_dir / result["policies"][k]
        t0 = time.time()
        try:
            rows = evaluate.evaluate_policy(str(policy), sets=sets, **kwargs)
        except Exception as e:
            errors[str(k)] = f"{type(e).__name__}: {e}"
            log.error("group %s: evaluation of %s failed: %s", job["group_id"], policy.name, e)
            _event(folder, "eval_error", group_id=job["group_id"], member=k, error=errors[str(k)])
            continue
        result["eval"][str(k)] = [{c: r.get(c) for c in want} for r in rows]
        _event(folder, "eval_done", group_id=job["group_id"], member=k, seconds=round(time.time() - t0, 2))
        _atomic_write_text(run_dir / "result.json", json.dumps({**result, "eval_errors": errors}, indent=1))
    result["eval_errors"] = errors
    _atomic_write_text(run_dir / "result.json", json.dumps(result, indent=1))
    return result


# ----------------------------------------------------------------------------- the driver


def _cell_config(plan: Plan, c: CellPlan, group_id: str) -> dict:
    return {"sweep": plan.name, "file": str(plan.sweep.path), "scale": plan.scale, "cell_id": c.cell_id,
            "group_id": group_id, "record": c.record, "seeds": list(c.seeds), "settings": c.settings,
            "cell": {k: v for k, v in c.cell.to_dict().items() if k != "seed"}}


def _cell_row(plan: Plan, c: CellPlan, group_id: str, status: str, reason: str, rev: str, result=None,
              member_idx=(), curves=None) -> dict:
    r = c.record
    row = {"sweep": plan.name, "cell_id": c.cell_id, "group_id": group_id, **{k: r[k] for k in RECORD_KEYS},
           "gpus_used": None, "seeds": ",".join(map(str, c.seeds)), "trainable_params": None, "total_params": None,
           "trainable_pct": None, "status": status, "reason": reason, "compile_s": None, "wall_s": None, "fps": None,
           "git_rev": rev, "config_json": _canon(_cell_config(plan, c, group_id))}
    if result is not None and result.get("params"):
        p = result["params"][member_idx[0]]
        row.update(trainable_params=p["trainable"], total_params=p["total"], trainable_pct=p["pct"],
                   gpus_used=result.get("gpus_used"), compile_s=result.get("compile_s"), wall_s=result.get("wall_s"))
    if curves:
        fps = [x["fps"] for x in curves if x["iteration"] > 1] or [x["fps"] for x in curves]
        row["fps"] = float(np.median(fps))
    return row


def _curve_rows(plan: Plan, c: CellPlan, member_idx, rows: list[dict]) -> list[dict]:
    out = []
    for seed, k in zip(c.seeds, member_idx):
        for x in rows:
            if x["member"] != k:
                continue
            # collect_s / learn_s: NaN unless train_group times rollout and update separately
            d = {"sweep": plan.name, "cell_id": c.cell_id, "seed": seed, "iteration": x["iteration"],
                 "env_steps": x["env_steps"], "collect_s": x.get("collect_s", math.nan),
                 "learn_s": x.get("learn_s", math.nan)}
            for col in CURVE_COLUMNS:
                if col not in d and col not in ("sweep", "cell_id"):
                    d[col] = x.get(col, math.nan)
            out.append(d)
    return out


def _attempts(run_dir: Path) -> list[dict]:
    p = Path(run_dir) / "attempts.jsonl"
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()] if p.exists() else []


def _read_curves(run_dir: Path) -> list[dict]:
    p = run_dir / "curves.jsonl"
    if not p.exists():
        return []
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()]


class _Runner:
    """Executes job payloads: inline (here), or through a submitit executor (local / slurm)."""

    def __init__(self, kind: str, plan: Plan):
        self.kind = kind
        self.plan = plan
        self.executor = None
        if kind != "inline":
            import submitit

            folder = plan.folder / "runs" / "_submitit" / "%j"
            if kind == "local":
                self.executor = submitit.LocalExecutor(folder=folder)
            else:
                self.executor = submitit.AutoExecutor(folder=folder, cluster="slurm")

    @property
    def parallel(self) -> bool:
        return self.kind == "slurm"

    def submit(self, payload: dict):
        if self.kind == "inline":
            return ("done", run_group_job(payload))
        gpus = int(payload.get("gpus", 1))
        timeout = max(10, int(math.ceil((payload.get("time_budget_s") or 7 * 24 * 3600) / 60)) + 10)
        if self.kind == "local":
            n = min(gpus, _local_gpu_count())
            self.executor.update_parameters(timeout_min=timeout, gpus_per_node=n)
        else:
            params = {"timeout_min": timeout, "gpus_per_node": gpus, "nodes": 1, "tasks_per_node": 1,
                      "name": f"{self.plan.name}-{payload['group_id']}"[:60]}
            params.update(self.plan.slurm)
            self.executor.update_parameters(**params)
        job = self.executor.submit(run_group_job, payload)
        log.info("submitted %s as %s job %s (log: %s)", payload["group_id"], self.kind, job.job_id,
                 job.paths.stderr)
        return ("job", job)

    @staticmethod
    def done(handle) -> bool:
        return handle[0] == "done" or handle[1].done()

    @staticmethod
    def result(handle) -> dict:
        if handle[0] == "done":
            return handle[1]
        try:
            return handle[1].result()
        except Exception as e:
            if type(e).__name__ == "UncompletedJobError":  # timed out or preempted: resume next time
                return {"finished": False, "interrupted": f"job {handle[1].job_id} did not complete: {str(e)[-500:]}"}
            return {"error": f"job {handle[1].job_id} failed: {type(e).__name__}: {str(e)[-2000:]}", "finished": False}


def _local_gpu_count() -> int:
    try:
        out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=20).stdout
        return sum(1 for line in out.splitlines() if line.startswith("GPU "))
    except (OSError, subprocess.SubprocessError):
        return 0


def _job_payload(plan: Plan, gp: GroupPlan, *, time_budget_s, progress, wandb_cfg, eval_members, mode="train",
                 copy_policy_to=None, label=None, position=0) -> dict:
    members = [m.to_dict() for m in gp.members]
    eval_cfg = None
    if plan.eval.get("enabled", True) and eval_members:
        eval_cfg = {k: (list(v) if isinstance(v, tuple) else v) for k, v in plan.eval.items()}
    return {"sweep": plan.name, "folder": str(plan.folder), "group_id": gp.group_id, "run_dir": str(gp.run_dir),
            "members": members, "members_key": _hash(members, 16), "ckpt_every": plan.ckpt_every,
            "time_budget_s": time_budget_s, "progress": progress, "wandb": wandb_cfg, "eval": eval_cfg,
            "eval_members": sorted(set(eval_members)), "mode": mode, "copy_policy_to": copy_policy_to,
            "gpus": gp.members[0].gpus, "label": label or gp.group_id, "position": position}


def _wandb_cfg(plan: Plan, gp: GroupPlan, enabled: bool, project: str) -> dict | None:
    if not enabled:
        return None
    runs = []
    for c, idx in zip(gp.cells, gp.member_index):
        for seed, k in zip(c.seeds, idx):
            runs.append({"member": k, "id": f"{plan.name}-{c.cell_id}-s{seed}"[:120],
                         "name": f"{c.cell_id} s{seed}", "job_type": c.record["method"],
                         "config": {"sweep": plan.name, "scale": plan.scale, "cell_id": c.cell_id,
                                    "group_id": gp.group_id, "seed": seed, **c.record, **c.settings,
                                    "cell": c.cell.to_dict()}})
    return {"project": project, "group": plan.name, "runs": runs}


def run(plan: Plan, *, retry_failed: bool = False, time_budget: float | None = None, executor: str = "inline",
        use_wandb: bool = False, wandb_project: str = "any2any", progress: bool = True, prune: bool = False,
        evaluate: bool = True) -> int:
    """Run (or continue) a sweep. Returns 0 when every selected cell is done, 1 when some failed,
    3 when stopped by the time budget with work left (run again to continue)."""
    if executor not in EXECUTORS:
        raise SweepError(f"--executor {executor!r}; valid: {', '.join(EXECUTORS)}")
    t0 = time.time()
    deadline = None if time_budget is None else t0 + float(time_budget)
    folder = plan.folder
    folder.mkdir(parents=True, exist_ok=True)
    store = ResultStore(folder)
    rev = git_rev()
    known = {c.cell_id for c in plan.cells}
    status = store.status()
    orphans = sorted(set(status) - known)
    if orphans:
        scales = {json.loads(status[i]["config_json"]).get("scale") for i in orphans if status[i]["config_json"]}
        if prune:
            store.drop(orphans)
            log.info("pruned %d cell(s) not in this grid from %s", len(orphans), folder)
            status = store.status()
        elif scales - {plan.scale}:
            raise SweepError(f"{folder} holds cells of scale {sorted(map(str, scales - {plan.scale}))}, this run is scale "
                             f"{plan.scale!r}: use another --results folder, or --prune to delete them")
        else:
            log.warning("%d cell(s) in %s are not in this grid (edited grid?), e.g. %s; --prune removes them",
                        len(orphans), folder / "cells.parquet", orphans[0])
    _event(folder, "sweep_start", scale=plan.scale, executor=executor, cells=len(plan.selected),
           time_budget=time_budget, file=str(plan.sweep.path))
    if plan.collapsed:
        log.info("%d grid point(s) collapsed into equal cells (settings their method ignores)", plan.collapsed)

    todo, skipped = [], []
    for c in plan.selected:
        st = status.get(c.cell_id, {}).get("status")
        if st == "done" or (st in ("failed", "diverged") and not retry_failed):
            skipped.append((c, st))
        else:
            todo.append(c)
    for c, st in skipped:
        _event(folder, "skip", cell_id=c.cell_id, status=st)
    n_failed_prev = sum(1 for _, st in skipped if st in ("failed", "diverged"))
    if skipped:
        log.info("skipping %d cell(s) already done%s", sum(1 for _, s in skipped if s == "done"),
                 f" and {n_failed_prev} failed (rerun them with --retry-failed)" if n_failed_prev else "")

    # evaluation backfill: done cells without eval rows
    ev_ok, ev_why = evaluator_status()
    do_eval = evaluate and plan.eval.get("enabled", True)
    if not do_eval:
        log.info("evaluation off (%s)", "--no-eval" if not evaluate else "[eval] enabled = false")
    elif not ev_ok:
        log.warning("evaluation will be skipped: %s; eval.parquet gets no rows", ev_why)
    have_eval = store.eval_cells()
    eval_seeds = plan.eval.get("seeds")

    def eval_members(gp: GroupPlan) -> list[int]:
        if not (do_eval and ev_ok):
            return []
        out = []
        for c, idx in zip(gp.cells, gp.member_index):
            out += [k for s, k in zip(c.seeds, idx) if eval_seeds is None or s in eval_seeds]
        return out

    backfill = [c for c, st in skipped if st == "done" and do_eval and ev_ok
                and any((c.cell_id, s) not in have_eval for s in c.seeds if eval_seeds is None or s in eval_seeds)]
    eval_note = f"evaluation skipped: {ev_why}" if do_eval and not ev_ok else ""

    # groups: keep the grouping of cells already started (their run folders hold checkpoints)
    run_root = folder / "runs"
    running_groups: dict[str, list[CellPlan]] = {}
    for c in todo:
        row = status.get(c.cell_id)
        if row is not None and row["status"] == "running" and row["group_id"]:
            running_groups.setdefault(row["group_id"], []).append(c)
    groups, placed = [], set()
    for gid, cs in running_groups.items():
        gp = _make_group_plan(cs, run_root)
        if gp.group_id == gid:
            groups.append(gp)
            placed |= {c.cell_id for c in cs}
    groups += group_cells([c for c in todo if c.cell_id not in placed], plan.max_group, run_root)
    groups.sort(key=lambda g: min(c.index for c in g.cells))
    if retry_failed:
        for gp in groups:
            if any(status.get(c.cell_id, {}).get("status") in ("failed", "diverged") for c in gp.cells) and gp.run_dir.exists():
                dst = gp.run_dir.with_name(f"{gp.group_id}.failed-{int(time.time())}")
                gp.run_dir.rename(dst)
                log.info("retrying group %s: previous run folder moved to %s", gp.group_id, dst.name)

    # pretraining the transfer cells need
    need = sorted({c.pretrain for g in groups for c in g.cells if c.pretrain})
    pre_jobs = []
    for key in need:
        pre = plan.pretrains[key]
        if pre.ckpt.exists():
            _check_ckpt(pre)
            log.info("pretrained %s: reusing %s", key, pre.ckpt)
            _event(folder, "pretrain_reuse", key=key, ckpt=str(pre.ckpt))
        else:
            pre_jobs.append(pre)

    n_cells = sum(len(g.cells) for g in groups)
    log.info("sweep %s (scale %s): %d cell(s) to run in %d group(s)%s; %d pretraining run(s); executor %s",
             plan.name, plan.scale, n_cells, len(groups), f" ({len(skipped)} skipped)" if skipped else "",
             len(pre_jobs), executor)
    runner = _Runner(executor, plan)
    outer = _bar(n_cells, f"sweep {plan.name}", position=0, disable=not progress or not n_cells, unit="cell")
    failed_now: list[str] = []
    incomplete = False
    startup_obs: list[float] = []
    pre_state: dict[str, str] = {}  # key -> "done" | "failed: ..." | "incomplete"

    def remaining():
        return None if deadline is None else deadline - time.time()

    def can_start(run_dir: Path) -> bool:
        """Start only what can reach its first iteration in the time left: the estimate is this
        run folder's last startup, else the slowest startup seen in this invocation, else 60 s."""
        r = remaining()
        if r is None:
            return True
        past = [a.get("startup_s") for a in _attempts(run_dir) if a.get("startup_s")]
        est = past[-1] if past else (max(startup_obs) if startup_obs else DEFAULT_STARTUP_S)
        return r > est

    # payload queue: pretrains first, then groups in order (a group waits for its pretrains)
    queue: list[tuple[str, Any]] = [("pretrain", p) for p in pre_jobs] + [("group", g) for g in groups]
    inflight: list[tuple[str, Any, Any]] = []
    pos = 1 if executor == "inline" else 0

    def launch(kind, item):
        if kind == "pretrain":
            gp = _make_group_plan([CellPlan(cell_id=f"pretrain-{item.robot}-{item.backbone}", index=-1, record={},
                                            cell=item.cell, seeds=(item.cell.seed,), settings={}, pretrain=None)],
                                  None)
            gp = dataclasses.replace(gp, run_dir=item.run_dir)
            log.info("pretraining %s (%d iterations, %d envs) in %s -> %s", item.key, item.cell.iterations,
                     item.cell.total_envs, item.run_dir, item.ckpt)
            _event(folder, "pretrain_start", key=item.key, run_dir=str(item.run_dir))
            payload = _job_payload(plan, gp, time_budget_s=remaining(), progress=progress, wandb_cfg=None,
                                   eval_members=[], copy_policy_to=str(item.ckpt), label=f"pretrain {item.key}",
                                   position=pos)
        else:
            rows = []
            for c in item.cells:
                prev = status.get(c.cell_id, {})
                reason = "resuming from the last checkpoint" if prev.get("status") == "running" else "started"
                rows.append(_cell_row(plan, c, item.group_id, "running", reason, rev))
                _atomic_write_text(item.run_dir / f"{c.cell_id}.json",
                                   json.dumps(_cell_config(plan, c, item.group_id), indent=1))
            _atomic_write_text(item.run_dir / "group.json", json.dumps(
                {"group_id": item.group_id, "cells": [c.cell_id for c in item.cells],
                 "member_index": [list(i) for i in item.member_index],
                 "members": [m.to_dict() for m in item.members]}, indent=1))
            store.update(rows, replace_ids=[c.cell_id for c in item.cells])
            log.info("group %s: %d cell(s), %d run(s), %d iterations, %d envs per run", item.group_id, len(item.cells),
                     len(item.members), item.members[0].iterations, item.members[0].total_envs)
            payload = _job_payload(plan, item, time_budget_s=remaining(), progress=progress,
                                   wandb_cfg=_wandb_cfg(plan, item, use_wandb, wandb_project),
                                   eval_members=eval_members(item), position=pos)
        inflight.append((kind, item, runner.submit(payload)))

    def finish(kind, item, res):
        nonlocal incomplete
        if res.get("startup_s"):
            startup_obs.append(float(res["startup_s"]))
        if kind == "pretrain":
            if res.get("error"):
                pre_state[item.key] = f"pretraining {item.key} failed: {res['error']}"
            elif not res.get("finished"):
                pre_state[item.key] = "incomplete"
                incomplete = True
                log.info("pretraining %s stopped at iteration %s (time budget); rerun to continue", item.key,
                         res.get("iteration"))
            else:
                pre_state[item.key] = "done"
            return
        _ingest(plan, store, item, res, rev, failed_now, eval_note)
        if not res.get("error") and not res.get("finished"):
            incomplete = True
        outer.update(len(item.cells))

    try:
        while queue or inflight:
            # launch what may start (one at a time unless the executor runs jobs in parallel)
            i = 0
            while i < len(queue) and (runner.parallel or not inflight):
                kind, item = queue[i]
                deps = sorted({c.pretrain for c in item.cells if c.pretrain}) if kind == "group" else []
                state = {d: pre_state.get(d, "done" if plan.pretrains[d].ckpt.exists() else "pending") for d in deps}
                if "pending" in state.values():
                    i += 1  # waits for its pretraining run (queued or in flight)
                    continue
                queue.pop(i)
                if "incomplete" in state.values():
                    incomplete = True  # its pretraining did not finish in this invocation
                    continue
                bad = [v for v in state.values() if v != "done"]
                if bad:
                    rows = [_cell_row(plan, c, item.group_id, "failed", bad[0][:500], rev) for c in item.cells]
                    store.update(rows, replace_ids=[c.cell_id for c in item.cells])
                    failed_now += [c.cell_id for c in item.cells]
                    outer.update(len(item.cells))
                    continue
                if not can_start(item.run_dir):
                    incomplete = True
                    name = item.key if kind == "pretrain" else item.group_id
                    if kind == "pretrain":
                        pre_state[item.key] = "incomplete"
                    log.info("time budget: not starting %s (%.0f s left)", name, remaining())
                    _event(folder, "budget_stop", item=name)
                    continue
                launch(kind, item)
            if not inflight:
                if queue:  # nothing in flight can unblock what is left
                    incomplete = True
                    queue.clear()
                continue
            # collect finished work
            progressed = False
            for entry in list(inflight):
                kind, item, handle = entry
                if runner.done(handle):
                    inflight.remove(entry)
                    finish(kind, item, runner.result(handle))
                    progressed = True
            if not progressed:
                time.sleep(2.0)
        # evaluation backfill for done cells
        if backfill and not (deadline is not None and remaining() <= 0):
            _backfill_eval(plan, store, backfill, status, runner, progress, eval_members, remaining)
    finally:
        outer.close()
    n_failed = n_failed_prev + len(failed_now)
    _event(folder, "sweep_end", failed=len(failed_now), incomplete=incomplete, wall_s=round(time.time() - t0, 2))
    final = store.status()
    done = sum(1 for c in plan.selected if final.get(c.cell_id, {}).get("status") == "done")
    log.info("sweep %s: %d/%d cell(s) done, %d failed%s; results in %s (%.0f s)", plan.name, done,
             len(plan.selected), n_failed, ", stopped by the time budget (run again to continue)" if incomplete else "",
             folder, time.time() - t0)
    if incomplete:
        return EXIT_INCOMPLETE
    return EXIT_FAILED if n_failed else EXIT_OK


def _check_ckpt(pre: PretrainPlan) -> None:
    """A present source checkpoint must match the network the grid asks for."""
    from study import checkpoint

    _, cfg, _, _ = checkpoint.load(pre.ckpt)
    want = pre.cell.to_dict()
    for path in ("target", "backbone", "net", "env.history"):
        a, b = cfg, want
        try:
            for part in path.split("."):
                a, b = a[part], b[part]
        except (KeyError, TypeError):
            raise SweepError(f"{pre.ckpt}: not a policy checkpoint of this harness (no {path} in its config)")
        if _canon(a) != _canon(b):
            raise SweepError(f"{pre.ckpt} was trained with {path} = {a!r}, this grid needs {b!r}: move it away to "
                             f"pretrain again, or give [pretrain] ckpt another path (e.g. with {{scale}})")


def _ingest(plan: Plan, store: ResultStore, gp: GroupPlan, res: dict, rev: str, failed_now: list,
            eval_note: str = "") -> None:
    """Turn a group's result into parquet rows (cells, curves, eval) and write them."""
    ids = [c.cell_id for c in gp.cells]
    if res.get("error"):
        reason = res["error"].splitlines()[0][:500]
        rows = [_cell_row(plan, c, gp.group_id, "failed", reason, rev) for c in gp.cells]
        store.update(rows, replace_ids=ids)
        failed_now += ids
        log.error("group %s failed: %s", gp.group_id, reason)
        return
    curves = _read_curves(gp.run_dir)
    cell_rows, curve_rows, eval_rows = [], [], []
    finished = bool(res.get("finished"))
    for c, idx in zip(gp.cells, gp.member_index):
        mine = [x for x in curves if x["member"] in idx]
        curve_rows += _curve_rows(plan, c, idx, mine)
        if not finished:
            why = res.get("interrupted") or (f"stopped at iteration {res.get('iteration')}/{c.cell.iterations} "
                                             "(time budget)")
            status, reason = "running", f"{why}; the next run resumes it"
        else:
            bad = [(s, res["status"][k]) for s, k in zip(c.seeds, idx) if res["status"][k] != 0]
            if bad:
                # non-finite runs fail; runs that diverged but stayed finite end as diverged (train.STATUS)
                status = "failed" if any(code == 1 for _, code in bad) else "diverged"
                reason = "; ".join(f"seed {s_}: {train.STATUS.get(code, f'status {code}')}" for s_, code in bad) \
                    + " (training stopped for that run)"
                failed_now.append(c.cell_id)
            else:
                status, reason = "done", ""
            notes = [res.get("device_note", ""), res.get("eval_note", "") or eval_note]
            errs = res.get("eval_errors", {})
            if any(str(k) in errs for k in idx):
                notes.append("evaluation failed: " + "; ".join(errs[str(k)] for k in idx if str(k) in errs))
            reason = "; ".join(x for x in [reason] + notes if x)[:1000]
        for seed, k in zip(c.seeds, idx):
            for r in res.get("eval", {}).get(str(k), []):
                eval_rows.append({"sweep": plan.name, "cell_id": c.cell_id, "seed": seed, **r})
        if status == "done" and c.export is not None:
            _atomic_copy(gp.run_dir / f"policy_{idx[0]}.npz", c.export)
            log.info("cell %s: policy (seed %d) exported to %s", c.cell_id, c.seeds[0], c.export)
            _event(plan.folder, "export", cell_id=c.cell_id, seed=c.seeds[0], path=str(c.export))
        row = _cell_row(plan, c, gp.group_id, status, reason, rev, res, idx, mine)
        cell_rows.append(row)
        log.info("cell %s: %s%s", c.cell_id, status, f" ({reason})" if reason else "")
    store.update(cell_rows, curve_rows, eval_rows if finished else None, replace_ids=ids)
    _event(plan.folder, "group_written", group_id=gp.group_id, cells=ids, finished=finished,
           eval_rows=len(eval_rows))


def _backfill_eval(plan, store, cells, status, runner, progress, eval_members, remaining) -> None:
    """Evaluate done cells that have no eval rows (e.g. trained before study.evaluate existed)."""
    by_group: dict[str, list[CellPlan]] = {}
    for c in cells:
        by_group.setdefault(status[c.cell_id]["group_id"], []).append(c)
    for gid, cs in by_group.items():
        run_dir = plan.folder / "runs" / gid
        meta = _read_json(run_dir / "group.json")
        if meta is None or not (run_dir / "result.json").exists():
            log.warning("cannot evaluate %s: %s has no finished training", ", ".join(c.cell_id for c in cs), run_dir)
            continue
        members = tuple(train.Cell.from_dict(d) for d in meta["members"])
        index = {cid: tuple(i) for cid, i in zip(meta["cells"], meta["member_index"])}
        all_cells = {c.cell_id: c for c in plan.cells}
        gcells = tuple(all_cells[i] for i in meta["cells"] if i in all_cells)
        gp = GroupPlan(group_id=gid, cells=gcells, members=members,
                       member_index=tuple(index[c.cell_id] for c in gcells), run_dir=run_dir)
        want = {c.cell_id for c in cs}
        sub = dataclasses.replace(gp, cells=tuple(c for c in gp.cells if c.cell_id in want),
                                  member_index=tuple(i for c, i in zip(gp.cells, gp.member_index) if c.cell_id in want))
        log.info("evaluating %d done cell(s) of group %s", len(sub.cells), gid)
        payload = _job_payload(plan, gp, time_budget_s=remaining(), progress=progress, wandb_cfg=None,
                               eval_members=eval_members(sub), mode="eval")
        payload["members_key"] = _hash([m.to_dict() for m in members], 16)
        res = runner.result(_wait(runner, runner.submit(payload)))
        if res.get("error"):
            log.error("evaluation of group %s failed: %s", gid, res["error"])
            continue
        rows = []
        for c, idx in zip(sub.cells, sub.member_index):
            for seed, k in zip(c.seeds, idx):
                for r in res.get("eval", {}).get(str(k), []):
                    rows.append({"sweep": plan.name, "cell_id": c.cell_id, "seed": seed, **r})
        if rows:
            store.update(evals=rows, replace_ids=[c.cell_id for c in sub.cells])


def _wait(runner: _Runner, handle):
    while not runner.done(handle):
        time.sleep(2.0)
    return handle


# ----------------------------------------------------------------------------- show


def describe(plan: Plan, groups: Sequence[GroupPlan] | None = None) -> str:
    """The expanded cells, groups and pretraining runs of a plan, with counts (``study sweep show``)."""
    groups = groups if groups is not None else group_cells(plan.selected, plan.max_group, plan.folder / "runs")
    status = {}
    if (plan.folder / "cells.parquet").exists():
        try:
            status = {k: v["status"] for k, v in ResultStore(plan.folder).status().items()}
        except SweepError:
            status = {}
    runs = sum(len(c.seeds) for c in plan.selected)
    lines = [f"sweep {plan.name} ({plan.sweep.path}), scale {plan.scale}: {len(plan.selected)} cell(s)"
             + (f" of {len(plan.cells)}" if len(plan.selected) != len(plan.cells) else "")
             + f", {runs} run(s) (seeds {','.join(map(str, plan.cells[0].seeds))}), {len(groups)} group(s), "
             f"{len(plan.pretrains)} pretraining run(s)"]
    if plan.sweep.description:
        lines.append(plan.sweep.description)
    if plan.collapsed:
        lines.append(f"({plan.collapsed} grid point(s) collapsed into equal cells)")
    if plan.pretrains:
        lines += ["", "pretrain:"]
        for p in plan.pretrains.values():
            lines.append(f"  {p.key:22s} {p.cell.iterations} iterations, {p.cell.total_envs} envs -> {p.ckpt} "
                         f"[{'present' if p.ckpt.exists() else 'to train'}]")
    cols = ("cell_id", "pair", "backbone", "method", "align", "scope", "rank", "data_fraction", "gpus", "num_envs",
            "iterations", "seeds", "status")
    rows = []
    for c in plan.selected:
        r = c.record
        rows.append([c.cell_id, r["pair"], r["backbone"], r["method"], "yes" if r["align"] else "no", r["scope"],
                     "-" if r["rank"] is None else str(r["rank"]), f"{r['data_fraction']:g}", str(r["gpus"]),
                     str(r["num_envs"]), str(r["iterations"]), ",".join(map(str, c.seeds)),
                     status.get(c.cell_id, "-")])
    w = [max(len(x[i]) for x in rows + [list(cols)]) for i in range(len(cols))]
    lines += ["", "cells:", "  " + "  ".join(h.ljust(w[i]) for i, h in enumerate(cols))]
    lines += ["  " + "  ".join(v.ljust(w[i]) for i, v in enumerate(x)) for x in rows]
    lines += ["", "groups (one vmapped program each):"]
    for g in groups:
        m = g.members[0]
        lines.append(f"  {g.group_id}: {len(g.cells)} cell(s), {len(g.members)} run(s) x {m.total_envs} envs, "
                     f"{m.iterations} iterations, {m.gpus} GPU(s)")
        lines += [f"    {c.cell_id}" for c in g.cells]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- CLI


def _cmd_run(args) -> int:
    try:
        sf = load(args.file)
        plan = expand(sf, args.scale, args.results, args.only or ())
        return run(plan, retry_failed=args.retry_failed, time_budget=args.time_budget, executor=args.executor,
                   use_wandb=args.wandb, wandb_project=args.wandb_project, progress=not args.no_progress,
                   prune=args.prune, evaluate=not args.no_eval)
    except SweepError as e:
        if getattr(args, "debug", False):  # study --debug: the traceback
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2


def _cmd_show(args) -> int:
    try:
        sf = load(args.file)
        plan = expand(sf, args.scale, args.results, args.only or ())
    except SweepError as e:
        if getattr(args, "debug", False):
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(describe(plan))
    return 0


def register_cli(subparsers) -> None:
    """``study sweep run FILE --scale ...`` and ``study sweep show FILE --scale ...``."""
    p = subparsers.add_parser("sweep", help="run or show a sweep grid (sweeps/*.toml)")
    sp = p.add_subparsers(dest="sweep_command", metavar="{run,show}")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("file", help="sweep file (sweeps/<name>.toml)")
    common.add_argument("--scale", required=True,
                        help="scale section of the file: cpu (tiny), gpu (the paper's budget) or another it defines")
    common.add_argument("--results", default=str(paths.RESULTS_DIR), help="results folder (default: %(default)s)")
    common.add_argument("--only", action="append", metavar="KEY=VAL[,VAL]",
                        help="run/show only cells with these values (repeatable; e.g. scope=S1,S7 backbone=mlp)")
    r = sp.add_parser("run", parents=[common], help="run the grid (skips done cells, resumes running ones)")
    r.add_argument("--retry-failed", action="store_true", help="rerun failed cells (from scratch)")
    r.add_argument("--time-budget", type=float, default=None, metavar="SECONDS",
                   help="stop cleanly after this long (checkpoint; exit code 3); the next run continues")
    r.add_argument("--executor", choices=EXECUTORS, default="inline",
                   help="inline: this process; local: submitit local jobs; slurm: submitit Slurm jobs")
    r.add_argument("--wandb", action="store_true", help="log one wandb run per cell and seed (offline unless WANDB_MODE)")
    r.add_argument("--wandb-project", default=os.environ.get("WANDB_PROJECT", "any2any"))
    r.add_argument("--no-progress", action="store_true", help="no progress bars")
    r.add_argument("--no-eval", action="store_true", help="skip the held-out evaluation")
    r.add_argument("--prune", action="store_true", help="delete result rows of cells that are not in the grid")
    r.set_defaults(func=_cmd_run)
    s = sp.add_parser("show", parents=[common], help="print the expanded cells and groups")
    s.set_defaults(func=_cmd_show)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def main(argv: list[str] | None = None) -> int:
    """``python -m study.sweep run|show ...`` (the same commands as ``study sweep``)."""
    parser = argparse.ArgumentParser(prog="study")
    sub = parser.add_subparsers(dest="command")
    register_cli(sub)
    args = parser.parse_args(["sweep"] + list(sys.argv[1:] if argv is None else argv))
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
