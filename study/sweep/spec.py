"""A sweep file's schema and checks: its keys, the parquet columns, the valid range of every
value, and the checks ``plan.load`` runs (a one-line ``SweepError`` naming the file and field)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence
import dataclasses
import inspect
import json
import math
import string

from study import align
from study.evaluation import evaluate
from study.motions import corpus
from study.policy import peft
from study.rl import metrics, ppo, train
from study.rl.cell import ALIGN_MODES, BACKBONES, RECIPES
from study.robots import config as robot_config




STATUSES = ("done", "failed", "diverged", "running")


EXECUTORS = ("inline", "local", "slurm")


# The paper's claim a sweep measures (its `claim` key): report/claims renders one block per claim, in this order.
TOP_KEYS = ("name", "description", "claim", "seeds", "max_group", "ckpt_every", "export", "defaults", "grid", "include",
            "pretrain",
            "eval", "scale", "slurm")


SCALE_SPECIAL = ("seeds", "max_group", "ckpt_every", "pretrain", "eval", "slurm")


PRETRAIN_KEYS = ("robot", "backbone", "ckpt", "seed")


EXPORT_FIELDS = ("scale", "source", "target", "backbone", "method")  # what an `export` path may use


DEFAULT_CKPT = "checkpoints/{scale}/{robot}_{backbone}.eqx"  # per scale: a CPU-scale source never shadows a GPU one


RECORD_KEYS = ("source", "target", "pair", "backbone", "method", "recipe", "align", "action_units", "rank", "scope",
               "data_fraction", "gpus", "num_envs", "iterations")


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


LEAVES, _CONTAINERS = _leaf_defaults()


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


# Learning rates and gradient clip of a PPO training phase (study.rl.ppo.Rates: ppo.pretrain.*, ppo.adapt.*)
_RATES = {"lr": _POS, "lr_min": _POS, "lr_max": _POS, "critic_lr": _POS, "max_grad_norm": _POS, "kl_target": _POS}


# Every numeric setting a sweep file can make, as it is spelled in a table: Cell fields by their
# dotted path, then the file's own keys (seeds, max_group, ...), [pretrain], [eval] and [slurm]
# keys with that prefix. One table, so a setting's range is stated once; a Cell field without an
# entry here is only type-checked (test_sweep.py checks that every numeric Cell field has one).
RANGES: dict[str, Range | ListRange] = {
    # PEFT (study.policy.peft.PeftSpec)
    "rank": _COUNT, "max_rank": _COUNT, "alpha": _POS, "critic_rank": _COUNT, "critic_alpha": _POS,
    "adapter_dim": _COUNT, "prefix_len": _COUNT,
    # sizes
    "data_fraction": _FRACTION, "num_envs": _COUNT, "iterations": _COUNT, "gpus": _COUNT,
    # PPO (study.rl.ppo.PPOConfig)
    "ppo.num_steps": _COUNT, "ppo.epochs": _COUNT, "ppo.minibatches": _COUNT, "ppo.clip": _POS,
    "ppo.value_clip": _REAL,  # <= 0 disables value clipping
    "ppo.gamma": _FRACTION, "ppo.lam": Range("float", 0.0, 1.0), "ppo.entropy_coef": _NONNEG,
    "ppo.value_coef": _NONNEG, "ppo.reward_scale": _POS, "ppo.lr_factor": Range("float", 1.0, lo_open=True),
    "ppo.diverge_kl": _POS, "ppo.diverge_iters": _COUNT, "ppo.diverge_value_loss": _POS,
    **{p: _RATES[p.rsplit(".", 1)[1]] for p in LEAVES if p.startswith("ppo.") and p.rsplit(".", 1)[1] in _RATES},
    # environment (study.rl.env.EnvConfig, study.rl.rewards.RewardConfig, study.rl.metrics.Termination)
    "env.history": _COUNT, "env.future_frames": _COUNT, "env.future_dt": _POS, "env.episode_s": _POS,
    "env.joint_noise": _NONNEG, "env.push_interval_s": _SPAN, "env.push_vel": _NONNEG, "env.friction_range": _SPAN,
    "env.mass_scale_range": _SPAN,
    **{p: _NONNEG for p in LEAVES if p.startswith("env.obs_noise.")},
    **{p: _REAL for p in LEAVES if p.startswith("env.rewards.weights.")},  # penalties are negative
    **{p: _POS for p in LEAVES if p.startswith("env.rewards.sigma_")},
    **{f"env.termination.{k}": _POS for k in ("root_height", "root_tilt", "body_height")},
    # networks (study.rl.cell.NetConfig)
    "net.hidden": ListRange(_COUNT, 2), "net.enc_hidden": ListRange(_COUNT, 0), "net.d_model": _COUNT,
    "net.n_layers": _COUNT, "net.n_heads": _COUNT, "net.init_std": _POS,
    # the sweep file's own settings (top level or a scale section)
    "seeds": ListRange(_INDEX, 1, unique=True), "max_group": _COUNT, "ckpt_every": _COUNT,
    "pretrain.seed": _INDEX,
    # [eval] (study.evaluation.evaluate.evaluate_policy keywords)
    "eval.seeds": ListRange(_INDEX, 1, unique=True), "eval.window_s": _POS, "eval.window_stride_s": _POS, "eval.max_clips": _COUNT,
    "eval.num_envs": _COUNT,
    # [slurm] (submitit's update_parameters; other keys pass through unchecked)
    "slurm.timeout_min": _COUNT, "slurm.nodes": _COUNT, "slurm.tasks_per_node": _COUNT,
    "slurm.cpus_per_task": _COUNT, "slurm.gpus_per_node": _INDEX, "slurm.mem_gb": _POS,
}


def check_range(key: str, v, where: str, label: str | None = None):
    """Check ``v`` against ``RANGES[key]``; returns it converted (ints -> floats for float settings,
    lists -> tuples). ``label`` is the name the message gives the setting (default: ``key``)."""
    r = RANGES[key]
    if not r.ok(v):
        inf = isinstance(v, float) and not math.isfinite(v)
        raise SweepError(f"{where}: {label or key} = {_show(v)}: must be {r.describe()}{' (finite)' if inf else ''}")
    return r.convert(v)


def valid_choices() -> dict[str, tuple]:
    names = tuple(robot_config.names())
    out = {"source": names, "target": names, "backbone": tuple(BACKBONES), "method": tuple(peft.METHODS),
           "align": tuple(ALIGN_MODES), "action_units": tuple(align.ACTION_UNITS), "recipe": tuple(RECIPES), "scope": tuple(peft.SCOPES) + (peft.NO_SCOPE,),
           "motions": tuple(corpus.SPLITS), "ppo.schedule": tuple(ppo.SCHEDULES)}
    if "env.termination.tilt" in LEAVES and hasattr(metrics, "TILTS"):
        out["env.termination.tilt"] = tuple(metrics.TILTS)
    return out


def _valid_at(prefix: str) -> list[str]:
    """The keys valid directly under ``prefix`` ('' for the top level)."""
    names = set()
    for p in list(LEAVES) + sorted(_CONTAINERS):
        if p.startswith(prefix):
            names.add(p[len(prefix):].split(".")[0])
    if not prefix:
        names.add("pair")
    return sorted(names)


def flatten(table: dict, where: str, prefix: str = "", allow: Sequence[str] = (), label: str = "") -> dict[str, Any]:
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
            out.update(flatten(v, where, p + ".", label=label))
        elif p in LEAVES or p == "pair":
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


def is_axis(path: str, v) -> bool:
    if not isinstance(v, list):
        return False
    if isinstance(LEAVES.get(path), tuple):  # checked values are tuples; an axis of them is a list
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
        return check_range(path, v, where, label + path)
    d = LEAVES[path]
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


def check_table(flat: dict, where: str, choices: dict, axes_ok: bool, label: str = "") -> dict:
    out = {}
    for p, v in flat.items():
        if is_axis(p, v):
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
    claim: str = ""  # the paper's claim this sweep measures (one of schema.CLAIMS), "" for none (smoke)


def check_slurm(t: dict, where: str, label: str = "") -> dict:
    """A [slurm] table: its known numeric keys range-checked, the rest passed to submitit as they are."""
    for k, v in t.items():
        if f"slurm.{k}" in RANGES:
            check_range(f"slurm.{k}", v, where, label + k)
    return t


def check_export(v, where: str) -> str:
    """`export = "checkpoints/{scale}/{target}_{backbone}.eqx"`: a path template of EXPORT_FIELDS."""
    if v == "":
        return ""
    if not isinstance(v, str) or not v.endswith(".eqx"):
        raise SweepError(f"{where}: export must be a .eqx path template, got {v!r}")
    try:
        fields = {f for _, f, _, _ in string.Formatter().parse(v) if f is not None}
    except ValueError as e:
        raise SweepError(f"{where}: export {v!r}: {e}") from None
    bad = sorted(fields - set(EXPORT_FIELDS))
    if bad:
        raise SweepError(f"{where}: export {v!r} uses unknown field(s) {bad}; valid: {', '.join(EXPORT_FIELDS)}")
    return v


def check_pretrain(t: dict, where: str, choices: dict) -> dict:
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
    seed = check_range("pretrain.seed", t.get("seed", 0), where, "seed")
    rest = {k: v for k, v in t.items() if k not in PRETRAIN_KEYS}
    cell = check_table(flatten(rest, where), where, choices, False)
    for k in ("source", "target", "pair", "method", "backbone", "source_ckpt"):
        if k in cell:
            raise SweepError(f"{where}: {k} is fixed for pretraining (scratch on `robot`); remove it")
    return {"robot": robot, "backbones": tuple(bbs), "ckpt": ckpt, "seed": seed, "cell": cell}


def check_eval(t: dict, where: str, label: str = "") -> dict:
    """An [eval] table (``label`` = ``eval.`` in a scale section): sets, seeds, enabled, and
    evaluate_policy keywords, each type- and range-checked."""
    out = dict(t)
    if "sets" in out:
        s = out["sets"]
        if not (isinstance(s, list) and s and all(isinstance(x, str) for x in s)):
            raise SweepError(f"{where}: {label}sets = {_show(s)}: must be a non-empty list of set names")
        bad = [x for x in s if x not in corpus.SPLITS]
        if bad:
            raise SweepError(f"{where}: unknown evaluation set(s) {bad}; valid: {', '.join(corpus.SPLITS)}")
    if "seeds" in out:
        out["seeds"] = check_range("eval.seeds", out["seeds"], where, label + "seeds")
    if "enabled" in out and not isinstance(out["enabled"], bool):
        raise SweepError(f"{where}: {label}enabled = {_show(out['enabled'])}: must be true or false")
    kw = {k: v for k, v in out.items() if k not in ("sets", "seeds", "enabled")}
    if kw:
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
            out[k] = check_range(f"eval.{k}", kw[k], where, label + k)
    return out
