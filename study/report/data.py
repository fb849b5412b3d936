"""The sweeps' parquet tables loaded for reporting: one ``Sweep`` per results folder (done cells,
their curves and held-out rows, labels and contexts), and the run windows behind every "final" value.

The conventions of labels, contexts and final windows are ``report.plots``' (its docstring).

Every cell names the corpus it trained on (cells.parquet ``corpus``: ``study.motions.corpus.digest``);
the corpus is a context key, so no table, claim or figure sets cells of two corpora side by side, and
``corpus_note`` is the one line the report prints where a sweep's done cells span more than one (or
predate the column: read as "unknown")."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
import math
import os
import re

import numpy as np
import pandas as pd

from study import schema
from study.robots import config as robot_config


TABLES = ("cells", "curves", "eval", "progress")
TERMS = schema.REWARD_TERMS
REQUIRED = {  # the columns a table must have to be read (study.schema, the one definition)
    "cells": tuple(c for c in schema.CELL_COLUMNS if c not in schema.CELL_OPTIONAL),
    "curves": schema.CURVE_COLUMNS,
    "eval": tuple(c for c in schema.EVAL_COLUMNS if c not in schema.EVAL_OPTIONAL),
    "progress": tuple(c for c in schema.PROGRESS_COLUMNS if c not in schema.EVAL_OPTIONAL),
}
CONTEXT = ("pair", "backbone", "data_fraction", "gpus", "corpus")
UNKNOWN_CORPUS = schema.UNKNOWN_CORPUS  # results written before cells recorded their corpus
HELDOUT = ("static", "lafan")
FINAL_FRAC = 0.10  # the "final" window: each seed's last 10 % of logged iterations (at least one)
# the held-out sets by what they hold (results/README.md lists their clips per robot: sets.set_listing):
# "static" is g1-moves' upper-body moves (two with steps) and, for G1 only, one OMOMO box carry
SET_NAMES = {"static": "Upper-body moves (static)", "lafan": "LAFAN", "train": "train"}
CLIP_SOURCES = ("real", "retargeted", "synthetic")  # eval rows' ``source`` (joined with '+' if mixed)
ANY2ANY = "Any2Any (LoRA)"
SCRATCH = "Scratch"  # the paper's: adaptation PPO identical to source pretraining
SCRATCH_RELEASE = "Scratch (release)"  # the released code's: the adaptation rates, initial std 0.7
SCRATCHES = (SCRATCH, SCRATCH_RELEASE)
METHOD_ORDER = (
    ANY2ANY, "LoRA (no align)", "Adapter", "Adapter (no align)", "Prefix",
    "Prefix (no align)", "Full FT (align)", "Full FT (no align)", SCRATCH, SCRATCH_RELEASE,
)
COLORS = {
    ANY2ANY: "#d62728", "LoRA (no align)": "#ff7f0e", "Adapter": "#2ca02c",
    "Adapter (no align)": "#98df8a", "Prefix": "#9467bd", "Prefix (no align)": "#c5b0d5",
    "Full FT (align)": "#1f77b4", "Full FT (no align)": "#17becf", SCRATCH: "#7f7f7f",
    SCRATCH_RELEASE: "#bcbd22",
}
RADAR_AXES = (  # column, name, unit, higher is better
    ("success_rate", "Success rate", "%", True),
    ("window_success_rate", "Window success", "%", True),
    ("mpjpe_mm", "MPJPE", "mm", False),
    ("base_pos_err_cm", "Base pos. err.", "cm", False),
    ("base_ori_err_deg", "Base ori. err.", "deg", False),
    ("smoothness_mm_per_frame", "Smoothness", "mm/frame", False),
)
KINDS = ("radar", "curves", "data_fraction", "gpu_budget", "scope", "peft", "rank", "cost", "progress")


# ----------------------------------------------------------------------------- data


@dataclass(frozen=True)
class Sweep:
    """One sweep's tables, restricted to done cells, with ``label`` added to ``cells``; ``progress``
    (held-out metrics at the iterations a run was evaluated, any status) has the cell's pair, backbone,
    method label and status joined."""

    name: str
    path: Path
    cells: pd.DataFrame
    curves: pd.DataFrame | None
    eval: pd.DataFrame | None
    n_cells: int  # all rows of cells.parquet, any status
    not_done: pd.DataFrame | None = None  # cell_id, status, reason of the other cells
    progress: pd.DataFrame | None = None


def method_label(method: str, align: bool, recipe: str = "paper") -> str:
    """Display name of a method (see the module docstring); ``recipe`` tells the two Scratches apart."""
    align = bool(align)
    if method == "scratch":
        return SCRATCH_RELEASE if recipe == "release" else SCRATCH
    if method == "lora":
        return ANY2ANY if align else "LoRA (no align)"
    if method == "full":
        return "Full FT (align)" if align else "Full FT (no align)"
    if method in ("adapter", "prefix"):
        return method.capitalize() + ("" if align else " (no align)")
    raise ValueError(f"unknown method {method!r}; valid: scratch, full, lora, adapter, prefix")


def scope_number(s) -> int:
    m = re.fullmatch(r"S(\d+)", str(s))
    return int(m.group(1)) if m else 0


def _add_labels(cells: pd.DataFrame) -> pd.DataFrame:
    cells = cells.copy()
    recipes = cells["recipe"] if "recipe" in cells.columns else ["paper"] * len(cells)
    cells["base_label"] = [method_label(m, a, r) for m, a, r in zip(cells["method"], cells["align"], recipes)]
    labels = cells["base_label"].copy()
    for base, idx in cells.groupby("base_label").groups.items():
        sub = cells.loc[idx]
        for key, fmt in (("scope", "{}"), ("rank", "r={}")):
            if sub[key].astype(str).nunique() > 1:
                labels.loc[idx] = labels.loc[idx] + [" " + fmt.format(format_key(v)) for v in sub[key]]
    cells["label"] = labels
    return cells


def format_key(v) -> str:
    if isinstance(v, (float, np.floating)) and float(v).is_integer():
        return str(int(v))
    return str(v)


def ordered_labels(cells: pd.DataFrame) -> list[str]:
    def key(row):
        b = row["base_label"]
        try:
            r = float(row["rank"])
        except (TypeError, ValueError):
            r = 0.0
        return (METHOD_ORDER.index(b) if b in METHOD_ORDER else len(METHOD_ORDER), scope_number(row["scope"]),
                0.0 if math.isnan(r) else r)

    rows = cells.drop_duplicates("label")
    return [r["label"] for _, r in sorted(rows.iterrows(), key=lambda kv: key(kv[1]))]


def find_sweeps(results_dir: str | os.PathLike) -> list[str]:
    """Names of the sweeps under ``results_dir`` (folders with a cells.parquet)."""
    root = Path(results_dir)
    if not root.is_dir():
        return []
    return sorted(p.parent.name for p in root.glob("*/cells.parquet"))


def load_sweep(results_dir: str | os.PathLike, name: str) -> Sweep:
    """Read one sweep; checks the schema columns and keeps done cells only."""
    folder = Path(results_dir) / name
    if not (folder / "cells.parquet").is_file():
        raise FileNotFoundError(f"{folder / 'cells.parquet'}: no such file")
    tables: dict[str, pd.DataFrame | None] = {}
    for t in TABLES:
        f = folder / f"{t}.parquet"
        if not f.is_file():
            tables[t] = None
            continue
        df = pd.read_parquet(f)
        missing = [c for c in REQUIRED[t] if c not in df.columns]
        if missing:
            raise ValueError(f"{f}: missing columns {missing} (schema: docs/CONTRACTS.md)")
        tables[t] = df
    cells = tables["cells"]
    cells = schema.fill_cell_defaults(cells)  # corpus, recipe, action_units of tables written before them
    # a cell that has not reported its corpus ("") is as unknown as one written before the column
    cells = cells.assign(corpus=[str(v) if isinstance(v, str) and v else UNKNOWN_CORPUS for v in cells["corpus"]])
    n_cells = len(cells)
    prog = tables["progress"]
    if prog is not None and len(prog):
        who = _add_labels(cells)[["cell_id", "pair", "backbone", "base_label", "status"]]
        prog = prog.merge(who, on="cell_id", how="inner").sort_values(["cell_id", "seed", "set", "iteration"])
    prog = prog.reset_index(drop=True) if prog is not None and len(prog) else None
    not_done = cells.loc[cells["status"] != "done", ["cell_id", "status", "reason"]].reset_index(drop=True)
    cells = _add_labels(cells[cells["status"] == "done"].reset_index(drop=True))
    done = set(cells["cell_id"])
    for t in ("curves", "eval"):
        df = tables[t]
        if df is not None:
            df = df[df["cell_id"].isin(done)].reset_index(drop=True)
            tables[t] = df if len(df) else None
    ev = tables["eval"]
    if ev is not None:  # a set evaluated on synthetic clips is named "<set>_synthetic" (study.evaluation.evaluate)
        syn = ev["set"].astype(str).str.endswith("_synthetic")
        if syn.any():
            ev = ev.copy()
            ev.loc[syn, "set"] = ev.loc[syn, "set"].str.removesuffix("_synthetic")
            ev["source"] = ev["source"] if "source" in ev.columns else None
            ev.loc[syn, "source"] = "synthetic"
            tables["eval"] = ev
    return Sweep(name, folder, cells, tables["curves"], tables["eval"], n_cells, not_done, prog)


# Sweeps that are checks of the pipeline, not results: rendered only when named (`--sweep smoke`).
CHECK_SWEEPS = ("smoke",)


def load_sweeps(results_dir: str | os.PathLike, sweeps: Iterable[str] | None = None) -> dict[str, Sweep]:
    """All (or the named) sweeps under ``results_dir``, the pipeline checks (``CHECK_SWEEPS``) only
    when named; a named sweep that is absent raises."""
    names = list(sweeps) if sweeps else [n for n in find_sweeps(results_dir) if n not in CHECK_SWEEPS]
    return {n: load_sweep(results_dir, n) for n in names}


def context_keys(cells: pd.DataFrame) -> list[str]:
    """The ``CONTEXT`` keys a cells table has (``load_sweep`` gives every one; a table built by hand
    may lack ``corpus``)."""
    return [k for k in CONTEXT if k in cells.columns]


def corpora(cells: pd.DataFrame) -> dict[str, int]:
    """Cells per training corpus, by digest ("unknown": results without the record)."""
    if "corpus" not in cells.columns:
        return {UNKNOWN_CORPUS: len(cells)} if len(cells) else {}
    counts = cells["corpus"].astype(str).replace("", UNKNOWN_CORPUS).value_counts()
    return {str(k): int(counts[k]) for k in sorted(counts.index)}


def corpus_note(cells: pd.DataFrame) -> str | None:
    """One line when the cells' training corpora call for one: more than one corpus (each named,
    with its cells; they are compared only within a corpus), or a corpus not recorded; else None."""
    n = corpora(cells)
    if not n:
        return None
    unknown = f" ({UNKNOWN_CORPUS}: results written before cells recorded their corpus)" if UNKNOWN_CORPUS in n else ""
    if len(n) > 1:
        named = ", ".join(f"{k} ({v} cell{'s' if v != 1 else ''})" for k, v in n.items())
        return (f"Note: these cells trained on {len(n)} corpora: {named}{unknown}; cells are compared only within "
                "one corpus.")
    if UNKNOWN_CORPUS in n:
        return (f"Note: the training corpus of these cells is not recorded (corpus {UNKNOWN_CORPUS}: results written "
                "before cells recorded their corpus).")
    return None


def join_cells(df: pd.DataFrame, cells: pd.DataFrame) -> pd.DataFrame:
    cols = ["cell_id", "label", "base_label", "method", "align", "rank", "scope", "trainable_pct",
            *context_keys(cells), "gpus_used", "target"]
    return df.merge(cells[cols], on="cell_id", how="inner")


def reward_weights(cells: pd.DataFrame) -> pd.DataFrame:
    """Reward weight of each term per cell (index cell_id, one column per term): the cell's
    ``config_json`` (cell.env.rewards.weights) over the defaults, ``study.schema.REWARD_WEIGHTS``."""
    import json

    defaults = None
    rows = {}
    for cid, raw in zip(cells["cell_id"], cells["config_json"]):
        try:
            cfg = json.loads(raw) if isinstance(raw, str) and raw else {}
        except ValueError:
            cfg = {}
        w = ((cfg.get("cell") or {}).get("env") or {}).get("rewards", {}).get("weights") if isinstance(cfg, dict) else None
        if defaults is None:
            defaults = dict(schema.REWARD_WEIGHTS)
        rows[cid] = {t: float({**defaults, **(w or {})}.get(t, math.nan)) for t in TERMS}
    return pd.DataFrame.from_dict(rows, orient="index", columns=list(TERMS))


def _builtin_robot(name) -> bool:
    """A built-in robot (``mjcf = "builtin:..."``): it has no clips of its own, only synthetic ones."""
    try:
        return str(robot_config.read_config(str(name)).get("mjcf", "")).startswith("builtin:")
    except Exception:  # an unknown robot: nothing can be said about its clips
        return False


def heldout_source(rows: pd.DataFrame) -> str | None:
    """Where the clips of these eval rows came from: the kinds of ``CLIP_SOURCES`` joined with '+',
    or None when unknown. Rows without a ``source`` value count as synthetic when their target is a
    built-in robot, else as unknown (see the module docstring)."""
    kinds: set[str] = set()
    src = rows["source"] if "source" in rows.columns else pd.Series([None] * len(rows), index=rows.index)
    builtin: dict[str, bool] = {}
    for v, tgt in zip(src, rows["target"] if "target" in rows.columns else [None] * len(rows)):
        if isinstance(v, str) and v:
            kinds.update(k for k in v.split("+") if k)
        elif tgt is not None:
            if tgt not in builtin:
                builtin[tgt] = _builtin_robot(tgt)
            if builtin[tgt]:
                kinds.add("synthetic")
    return "+".join(sorted(kinds)) or None


def set_name(s: str, source: str | None = None) -> str:
    """Display name of held-out set ``s`` whose clips came from ``source`` (see heldout_source)."""
    kinds = set(source.split("+")) if source else set()
    if kinds == {"synthetic"}:
        return f"{s} set (synthetic clips)"
    if "synthetic" in kinds:
        return f"{SET_NAMES.get(s, s)} (partly synthetic clips)"
    return SET_NAMES.get(s, s)


def contexts(cells: pd.DataFrame, vary: Sequence[str] = (), main: bool = True):
    """(context dict, cells) per comparison setting; ``vary`` keys are left free."""
    keys = [k for k in context_keys(cells) if k not in vary]
    sub = cells
    if main:
        if "data_fraction" not in vary:
            sub = sub[sub["data_fraction"] == sub["data_fraction"].max()]
        if "gpus" not in vary:
            sub = sub[sub["gpus"] == sub["gpus"].min()]
    out = []
    for vals, g in sub.groupby(keys, dropna=False, sort=True):
        vals = vals if isinstance(vals, tuple) else (vals,)
        out.append((dict(zip(keys, vals)), g))
    return out


def _varying(cells: pd.DataFrame) -> set[str]:
    return {k for k in context_keys(cells) if cells[k].astype(str).nunique() > 1}


def context_slug(ctx: dict, cells: pd.DataFrame) -> str:
    var = _varying(cells)
    parts = [str(ctx["pair"])]
    for k in ("backbone", "data_fraction", "gpus", "corpus"):
        if k in ctx and k in var:
            parts.append(_ctx_value(k, ctx[k]).replace(" ", "").replace("%", ""))
    return re.sub(r"[^A-Za-z0-9_.=+-]+", "-", "_".join(parts).replace("->", "-"))


def _ctx_value(k: str, v) -> str:
    if k == "data_fraction":
        return f"data {to_pct(v):g}%"
    if k == "gpus":
        return f"{format_key(v)} gpu"
    if k == "corpus":
        return f"corpus {v}"
    return str(v)


def context_title(ctx: dict, cells: pd.DataFrame) -> str:
    var = _varying(cells)
    bits = [str(ctx["pair"])]
    for k in ("backbone", "data_fraction", "gpus", "corpus"):
        if k in ctx and k in var:
            bits.append(_ctx_value(k, ctx[k]))
    return ", ".join(bits)


def to_pct(frac) -> float:
    f = float(frac)
    return f * 100.0 if f <= 1.0 else f


def seed_band(curves: pd.DataFrame, col: str) -> pd.DataFrame:
    g = curves.groupby("iteration")
    out = pd.DataFrame({"mean": g[col].mean(), "std": g[col].std(ddof=1).fillna(0.0),
                        "env_steps": g["env_steps"].mean()})
    return out.reset_index()


def run_windows(curves: pd.DataFrame, col: str, frac: float, last: bool = True, stat: str = "mean",
                min_rows: int = 1) -> pd.Series:
    """Per (cell_id, seed) run: ``stat`` of ``col`` over its first (or last) ``frac`` of logged
    iterations (at least ``min_rows``). The one window rule of the figures and the claims tables."""
    out = {}
    for key, g in curves.sort_values("iteration").groupby(["cell_id", "seed"]):
        m = max(min_rows, math.ceil(frac * len(g)))
        out[key] = float(getattr((g.tail(m) if last else g.head(m))[col], stat)())
    return pd.Series(list(out.values()), dtype=float,
                     index=pd.MultiIndex.from_tuples(list(out), names=["cell_id", "seed"]))


def final_stats(curves: pd.DataFrame, col: str) -> tuple[float, float, int]:
    """(mean, s.d., n) over the (cell, seed) runs of each run's mean over its last FINAL_FRAC."""
    v = run_windows(curves, col, FINAL_FRAC).to_numpy(dtype=np.float64)
    return float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else 0.0, len(v)


def seed_count(df: pd.DataFrame) -> int:
    return int(df.groupby("cell_id")["seed"].nunique().max())
