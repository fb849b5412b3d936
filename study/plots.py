"""Figures and tables of the paper, rendered from ``results/<sweep>/*.parquet``.

Every figure is drawn from the parquet schema of ``docs/CONTRACTS.md`` and only from
cells with status ``done``; a figure whose data is absent is skipped and named in the
returned list, never filled in. Files go to ``<out>/<sweep>/<kind>_<context>.{png,pdf}``.

Conventions:

- Methods are labelled ``Any2Any (LoRA)`` (lora with alignment), ``Scratch``,
  ``Full FT (align)``, ``Full FT (no align)``, ``Adapter``, ``Prefix``; a label gets a
  scope or rank suffix when that key varies among cells of the same method.
- A *context* is a comparison setting: pair, backbone, data fraction, GPU count. Radar,
  training-curve and cost-table figures are drawn at the sweep's largest data fraction
  and smallest GPU count; the data-fraction and GPU-budget panels vary those keys.
- Seed bands: mean +/- standard deviation over seeds (and cells sharing a label).
- "Final" values are each seed's mean over its last ``FINAL_FRAC`` (10 %) of logged iterations,
  then the mean (bar) and s.d. (error bar) over seeds: the same numbers as the claims tables
  (``study.claims``), so a figure and its table cannot rank cells differently.
- Radar axes are ratios to the best compared method on that axis (success: v / max v;
  errors and smoothness: min v / v), so the best method reaches the outer ring and
  outward is better; raw values are printed under each axis label.
- Cost table: trainable % and FPS from ``cells``; collection and learning cost are the
  mean seconds per iteration (``collect_s``, ``learn_s``) from ``curves``.
- Every plot has a y-axis label. Rewards are per control step; ``curves`` logs the raw
  terms, and the total is sum_k w_k * term_k (``study.rewards``). Tracking terms (w > 0) are
  drawn raw (0..1, the weight in the panel title); penalties (w < 0: action_rate,
  joint_limit) are drawn as their contribution w * term, which is negative, and titled
  "penalty". The weights are each cell's own (``config_json``: cell.env.rewards.weights, over
  the ``RewardConfig`` defaults).
- Bars start at 0 (the axis always holds 0), with each bar's value printed on it, so bar
  lengths compare; the curves beside them show the small differences.
- Held-out sets: an eval row's ``source`` column (real | retargeted | synthetic, '+' when
  mixed) says where a set's clips came from; where eval.parquet has no such column, the
  built-in robots' sets (``mjcf = "builtin:..."``: no clips of their own) count as
  synthetic and the others as unknown. A set built from synthetic clips is named
  "<set> set (synthetic clips)" (partly: "... (partly synthetic clips)") in titles,
  legends and captions, never "OMOMO" or "LAFAN".
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

if "matplotlib.pyplot" not in sys.modules:
    matplotlib.use("Agg")
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from study import metrics, paths

TABLES = ("cells", "curves", "eval")
TERMS = (
    "anchor_pos",
    "anchor_ori",
    "body_pos",
    "body_ori",
    "body_lin_vel",
    "body_ang_vel",
    "joint_pos",
    "action_rate",
    "joint_limit",
)
REQUIRED = {
    "cells": (
        "sweep", "cell_id", "group_id", "source", "target", "pair", "backbone", "method",
        "align", "rank", "scope", "data_fraction", "gpus", "gpus_used", "num_envs",
        "iterations", "seeds", "trainable_params", "total_params", "trainable_pct", "status",
        "reason", "compile_s", "wall_s", "fps", "git_rev", "config_json",
    ),
    "curves": (
        "sweep", "cell_id", "seed", "iteration", "env_steps", "reward_total",
        *(f"reward_{t}" for t in TERMS), "episode_length", "fps", "collect_s", "learn_s",
        "kl", "lr", "value_loss", "policy_loss", "entropy",
    ),
    # backend and source are read where present (older results lack them)
    "eval": ("sweep", "cell_id", "seed", *(c for c in metrics.EVAL_COLUMNS if c not in ("backend", "source"))),
}
CONTEXT = ("pair", "backbone", "data_fraction", "gpus")
HELDOUT = ("static", "lafan")
FINAL_FRAC = 0.10  # the "final" window: each seed's last 10 % of logged iterations (at least one)
SET_NAMES = {"static": "OMOMO (static)", "lafan": "LAFAN", "train": "train"}
CLIP_SOURCES = ("real", "retargeted", "synthetic")  # eval rows' ``source`` (joined with '+' if mixed)
ANY2ANY = "Any2Any (LoRA)"
SCRATCH = "Scratch"
METHOD_ORDER = (
    ANY2ANY, "LoRA (no align)", "Adapter", "Adapter (no align)", "Prefix",
    "Prefix (no align)", "Full FT (align)", "Full FT (no align)", SCRATCH,
)
COLORS = {
    ANY2ANY: "#d62728", "LoRA (no align)": "#ff7f0e", "Adapter": "#2ca02c",
    "Adapter (no align)": "#98df8a", "Prefix": "#9467bd", "Prefix (no align)": "#c5b0d5",
    "Full FT (align)": "#1f77b4", "Full FT (no align)": "#17becf", SCRATCH: "#7f7f7f",
}
RADAR_AXES = (  # column, name, unit, higher is better
    ("success_rate", "Success rate", "%", True),
    ("window_success_rate", "Window success", "%", True),
    ("mpjpe_mm", "MPJPE", "mm", False),
    ("base_pos_err_cm", "Base pos. err.", "cm", False),
    ("base_ori_err_deg", "Base ori. err.", "deg", False),
    ("smoothness_mm_per_frame", "Smoothness", "mm/frame", False),
)
KINDS = ("radar", "curves", "data_fraction", "gpu_budget", "scope", "peft", "rank", "cost")


# ----------------------------------------------------------------------------- data


@dataclass(frozen=True)
class Sweep:
    """One sweep's tables, restricted to done cells, with ``label`` added to ``cells``."""

    name: str
    path: Path
    cells: pd.DataFrame
    curves: pd.DataFrame | None
    eval: pd.DataFrame | None
    n_cells: int  # all rows of cells.parquet, any status
    not_done: pd.DataFrame | None = None  # cell_id, status, reason of the other cells


def method_label(method: str, align: bool) -> str:
    """Display name of a method (see the module docstring)."""
    align = bool(align)
    if method == "scratch":
        return SCRATCH
    if method == "lora":
        return ANY2ANY if align else "LoRA (no align)"
    if method == "full":
        return "Full FT (align)" if align else "Full FT (no align)"
    if method in ("adapter", "prefix"):
        return method.capitalize() + ("" if align else " (no align)")
    raise ValueError(f"unknown method {method!r}; valid: scratch, full, lora, adapter, prefix")


def _scope_num(s) -> int:
    m = re.fullmatch(r"S(\d+)", str(s))
    return int(m.group(1)) if m else 0


def _add_labels(cells: pd.DataFrame) -> pd.DataFrame:
    cells = cells.copy()
    cells["base_label"] = [method_label(m, a) for m, a in zip(cells["method"], cells["align"])]
    labels = cells["base_label"].copy()
    for base, idx in cells.groupby("base_label").groups.items():
        sub = cells.loc[idx]
        for key, fmt in (("scope", "{}"), ("rank", "r={}")):
            if sub[key].astype(str).nunique() > 1:
                labels.loc[idx] = labels.loc[idx] + [" " + fmt.format(_fmt_key(v)) for v in sub[key]]
    cells["label"] = labels
    return cells


def _fmt_key(v) -> str:
    if isinstance(v, (float, np.floating)) and float(v).is_integer():
        return str(int(v))
    return str(v)


def _label_order(cells: pd.DataFrame) -> list[str]:
    def key(row):
        b = row["base_label"]
        try:
            r = float(row["rank"])
        except (TypeError, ValueError):
            r = 0.0
        return (METHOD_ORDER.index(b) if b in METHOD_ORDER else len(METHOD_ORDER), _scope_num(row["scope"]),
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
    n_cells = len(cells)
    not_done = cells.loc[cells["status"] != "done", ["cell_id", "status", "reason"]].reset_index(drop=True)
    cells = _add_labels(cells[cells["status"] == "done"].reset_index(drop=True))
    done = set(cells["cell_id"])
    for t in ("curves", "eval"):
        df = tables[t]
        if df is not None:
            df = df[df["cell_id"].isin(done)].reset_index(drop=True)
            tables[t] = df if len(df) else None
    ev = tables["eval"]
    if ev is not None:  # a set evaluated on synthetic clips is named "<set>_synthetic" (study.evaluate)
        syn = ev["set"].astype(str).str.endswith("_synthetic")
        if syn.any():
            ev = ev.copy()
            ev.loc[syn, "set"] = ev.loc[syn, "set"].str.removesuffix("_synthetic")
            ev["source"] = ev["source"] if "source" in ev.columns else None
            ev.loc[syn, "source"] = "synthetic"
            tables["eval"] = ev
    return Sweep(name, folder, cells, tables["curves"], tables["eval"], n_cells, not_done)


# Sweeps that are checks of the pipeline, not results: rendered only when named (`--sweep smoke`).
CHECK_SWEEPS = ("smoke",)


def load_sweeps(results_dir: str | os.PathLike, sweeps: Iterable[str] | None = None) -> dict[str, Sweep]:
    """All (or the named) sweeps under ``results_dir``, the pipeline checks (``CHECK_SWEEPS``) only
    when named; a named sweep that is absent raises."""
    names = list(sweeps) if sweeps else [n for n in find_sweeps(results_dir) if n not in CHECK_SWEEPS]
    return {n: load_sweep(results_dir, n) for n in names}


def _join(df: pd.DataFrame, cells: pd.DataFrame) -> pd.DataFrame:
    cols = ["cell_id", "label", "base_label", "method", "align", "rank", "scope", "trainable_pct",
            *CONTEXT, "gpus_used", "target"]
    return df.merge(cells[cols], on="cell_id", how="inner")


def reward_weights(cells: pd.DataFrame) -> pd.DataFrame:
    """Reward weight of each term per cell (index cell_id, one column per term): the cell's
    ``config_json`` (cell.env.rewards.weights) over the defaults of ``study.rewards.RewardConfig``."""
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
            from study.rewards import RewardConfig

            defaults = dict(RewardConfig().weights)
        rows[cid] = {t: float({**defaults, **(w or {})}.get(t, math.nan)) for t in TERMS}
    return pd.DataFrame.from_dict(rows, orient="index", columns=list(TERMS))


def _builtin_robot(name) -> bool:
    """A built-in robot (``mjcf = "builtin:..."``): it has no clips of its own, only synthetic ones."""
    try:
        from study import robots

        return str(robots.read_config(str(name)).get("mjcf", "")).startswith("builtin:")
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
    keys = [k for k in CONTEXT if k not in vary]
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
    return {k for k in CONTEXT if cells[k].astype(str).nunique() > 1}


def _slug(ctx: dict, cells: pd.DataFrame) -> str:
    var = _varying(cells)
    parts = [str(ctx["pair"])]
    for k in ("backbone", "data_fraction", "gpus"):
        if k in ctx and k in var:
            parts.append(_ctx_value(k, ctx[k]).replace(" ", "").replace("%", ""))
    return re.sub(r"[^A-Za-z0-9_.=+-]+", "-", "_".join(parts).replace("->", "-"))


def _ctx_value(k: str, v) -> str:
    if k == "data_fraction":
        return f"data {_pct(v):g}%"
    if k == "gpus":
        return f"{_fmt_key(v)} gpu"
    return str(v)


def _title(ctx: dict, cells: pd.DataFrame) -> str:
    var = _varying(cells)
    bits = [str(ctx["pair"])]
    for k in ("backbone", "data_fraction", "gpus"):
        if k in ctx and k in var:
            bits.append(_ctx_value(k, ctx[k]))
    return ", ".join(bits)


def _pct(frac) -> float:
    f = float(frac)
    return f * 100.0 if f <= 1.0 else f


def _band(curves: pd.DataFrame, col: str) -> pd.DataFrame:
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


def _final(curves: pd.DataFrame, col: str) -> tuple[float, float, int]:
    """(mean, s.d., n) over the (cell, seed) runs of each run's mean over its last FINAL_FRAC."""
    v = run_windows(curves, col, FINAL_FRAC).to_numpy(dtype=np.float64)
    return float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else 0.0, len(v)


def _seed_count(df: pd.DataFrame) -> int:
    return int(df.groupby("cell_id")["seed"].nunique().max())


# ----------------------------------------------------------------------------- output


@dataclass
class Artifact:
    """One rendered figure or table."""

    kind: str
    sweep: str
    name: str
    paths: list[Path]
    caption: str
    table_md: str | None = None


@dataclass
class Rendered:
    """What a render produced, and what was skipped and why."""

    artifacts: list[Artifact] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)

    def paths(self) -> list[Path]:
        return [p for a in self.artifacts for p in a.paths]

    def images(self) -> list[Path]:
        return [p for p in self.paths() if p.suffix == ".png"]

    def summary(self) -> str:
        lines = [f"{a.kind:13s} {a.paths[0]}  {a.caption}" for a in self.artifacts]
        lines += [f"skipped       {s}" for s in self.skipped]
        return "\n".join(lines) if lines else "nothing rendered"


class FigureList(list):
    """``list[Path]`` of written files, with ``skipped`` reasons and ``artifacts``."""

    skipped: list[str]
    artifacts: list[Artifact]


def _save(fig: Figure, out: Path, stem: str, tight: bool = False) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for ext in ("png", "pdf"):
        p = out / f"{stem}.{ext}"
        # no creation date in the PDF: the same parquet renders the same bytes (committed figures
        # change only when their data does)
        fig.savefig(p, dpi=120 if ext == "png" else None, bbox_inches="tight" if tight else None,
                    metadata={"CreationDate": None} if ext == "pdf" else None)
        written.append(p)
    return written


def _color(label: str, base: str, variants: list[str]) -> str:
    if label == base and base in COLORS:
        return COLORS[base]
    if len(variants) > 1:
        cmap = matplotlib.colormaps["viridis"]
        return matplotlib.colors.to_hex(cmap(variants.index(label) / max(1, len(variants) - 1) * 0.9))
    return COLORS.get(base, "#333333")


def _palette(cells: pd.DataFrame) -> dict[str, str]:
    order = _label_order(cells)
    base = dict(zip(cells["label"], cells["base_label"]))
    out = {}
    for lab in order:
        variants = [l for l in order if base[l] == base[lab]]
        out[lab] = _color(lab, base[lab], variants)
    return out


def _env_axis(ax, curves: pd.DataFrame) -> None:
    """Top axis in env steps when env_steps is one linear function of iteration."""
    x = curves["iteration"].to_numpy(np.float64)
    y = curves["env_steps"].to_numpy(np.float64)
    if len(np.unique(x)) < 2:
        return
    a, b = np.polyfit(x, y, 1)
    if a <= 0 or not np.allclose(a * x + b, y, rtol=1e-6, atol=0.5):
        return
    sec = ax.secondary_xaxis("top", functions=(lambda i: a * i + b, lambda s: (s - b) / a))
    sec.set_xlabel("env steps", fontsize=7)
    sec.tick_params(labelsize=6)


# ----------------------------------------------------------------------------- figures


def radar(sw: Sweep, out_dir: Path, rendered: Rendered) -> None:
    """Radar per pair and held-out benchmark: Any2Any vs Scratch on the deployment metrics."""
    if sw.eval is None:
        rendered.skipped.append(f"radar [{sw.name}]: no eval.parquet")
        return
    ev = _join(sw.eval, sw.cells)
    made = 0
    for ctx, cells in contexts(sw.cells):
        cmp_cells = cells[cells["base_label"].isin([ANY2ANY, SCRATCH])]
        if not {ANY2ANY, SCRATCH} <= set(cmp_cells["base_label"]):
            continue
        order = _label_order(cmp_cells)
        pal = _palette(cmp_cells)
        sub = ev[ev["cell_id"].isin(cmp_cells["cell_id"])]
        sets = [s for s in HELDOUT if s in set(sub["set"])]
        for s in sets:
            rows = sub[sub["set"] == s]
            if not {ANY2ANY, SCRATCH} <= set(rows["base_label"]):
                continue
            labels = [l for l in order if l in set(rows["label"])]
            sname = set_name(s, heldout_source(rows))
            means = rows.groupby("label")[[c for c, *_ in RADAR_AXES]].mean()
            raw = np.array([[means.loc[l, c] for c, *_ in RADAR_AXES] for l in labels], dtype=np.float64)
            score = _radar_scores(raw)
            fig = Figure(figsize=(5.2, 5.0))
            ax = fig.add_subplot(projection="polar")
            ang = np.linspace(0, 2 * np.pi, len(RADAR_AXES), endpoint=False)
            for i, l in enumerate(labels):
                v = np.append(score[i], score[i][0])
                a = np.append(ang, ang[0])
                ax.plot(a, v, color=pal[l], lw=2, label=l)
                ax.fill(a, v, color=pal[l], alpha=0.15)
            ticks = []
            for j, (c, name, unit, _) in enumerate(RADAR_AXES):
                vals = [_radar_fmt(c, raw[i, j]) for i in range(len(labels))]
                ticks.append(f"{name} ({unit})\n" + " | ".join(vals))
            ax.set_xticks(ang)
            ax.set_xticklabels(ticks, fontsize=7)
            ax.tick_params(axis="x", pad=16)
            ax.set_ylim(0, 1.05)
            ax.set_yticks([0.25, 0.5, 0.75, 1.0])
            ax.set_yticklabels([])
            ax.set_ylabel("ratio to the best method", fontsize=7, labelpad=28)
            ax.set_title(f"{_title(ctx, sw.cells)} - {sname}", fontsize=9, pad=18)
            ax.legend(loc="upper right", bbox_to_anchor=(1.3, 1.12), fontsize=7, title=f"held-out: {sname}",
                      title_fontsize=7)
            fig.text(0.5, -0.02, "each axis: ratio to the best method (outer ring = best, outward is better); "
                     "raw values in legend order", ha="center", fontsize=6)
            stem = f"radar_{_slug(ctx, sw.cells)}_{s}"
            paths_ = _save(fig, out_dir / sw.name, stem, tight=True)
            a2a = labels.index(next(l for l in labels if l.startswith(ANY2ANY)))
            scr = labels.index(SCRATCH)
            cap = (
                f"{labels[a2a]} vs Scratch on {ctx['pair']}, {sname} "
                f"({_seed_count(rows)} seeds): success {100 * raw[a2a, 0]:.1f} % vs {100 * raw[scr, 0]:.1f} %, "
                f"MPJPE {raw[a2a, 1]:.1f} vs {raw[scr, 1]:.1f} mm."
            )
            rendered.artifacts.append(Artifact("radar", sw.name, stem, paths_, cap))
            made += 1
    if not made:
        rendered.skipped.append(f"radar [{sw.name}]: no held-out (static/lafan) eval rows for both {ANY2ANY} and Scratch")


def _radar_scores(raw: np.ndarray) -> np.ndarray:
    score = np.zeros_like(raw)
    for j, (_, _, _, higher) in enumerate(RADAR_AXES):
        v = raw[:, j]
        ok = ~np.isnan(v)
        if not ok.any():
            continue
        if higher:
            best = v[ok].max()
            score[ok, j] = v[ok] / best if best > 0 else 0.0
        else:
            best = v[ok].min()
            with np.errstate(divide="ignore", invalid="ignore"):
                score[ok, j] = np.where(v[ok] > 0, best / v[ok], 1.0)
    return score


def _radar_fmt(col: str, v: float) -> str:
    if np.isnan(v):
        return "n/a"
    return f"{100 * v:.1f}" if col == "success_rate" else f"{v:.1f}"


def curves(sw: Sweep, out_dir: Path, rendered: Rendered) -> None:
    """Training curves with seed bands: total and per-term rewards, methods overlaid."""
    if sw.curves is None:
        rendered.skipped.append(f"curves [{sw.name}]: no curves.parquet")
        return
    cv = _join(sw.curves, sw.cells)
    cols = ["reward_total"] + [f"reward_{t}" for t in TERMS if cv[f"reward_{t}"].notna().any()]
    weights = reward_weights(sw.cells)
    for ctx, cells in contexts(sw.cells):
        sub = cv[cv["cell_id"].isin(cells["cell_id"])].copy()
        if sub.empty:
            continue
        panels = {"reward_total": ("reward_total", "total", "reward / step")}
        for col in cols[1:]:
            t = col.removeprefix("reward_")
            w = weights.loc[sub["cell_id"], t].to_numpy(np.float64)
            wtxt = "/".join(f"{v:g}" for v in sorted(set(w.tolist())))
            name = t.replace("_", " ")
            if np.all(w <= 0) and np.any(w < 0):  # a penalty: its (negative) contribution to the total
                sub[f"contrib_{t}"] = w * sub[col].to_numpy(np.float64)
                panels[col] = (f"contrib_{t}", f"{name} penalty: weight x term (w={wtxt})", "weight x term (reward / step)")
            else:
                panels[col] = (col, f"{name} (term, w={wtxt})", "term value (0-1)")
        order = [l for l in _label_order(cells) if l in set(sub["label"])]
        pal = _palette(cells)
        ncol = 5
        nrow = math.ceil(len(cols) / ncol)
        fig = Figure(figsize=(3.0 * ncol, 2.5 * nrow + 0.6))
        axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
        finals = {}
        for ax, col in zip(axes, cols):
            ycol, title, ylabel = panels[col]
            for l in order:
                d = sub[sub["label"] == l]
                b = _band(d, ycol)
                ax.plot(b["iteration"], b["mean"], color=pal[l], lw=1.4, label=l)
                ax.fill_between(b["iteration"], b["mean"] - b["std"], b["mean"] + b["std"], color=pal[l], alpha=0.2, lw=0)
                if col == "reward_total":
                    finals[l] = _final(d, col)[0]
            if ycol.startswith("contrib_"):
                ax.axhline(0.0, color="0.5", lw=0.6, zorder=0)
                ax.set_ylim(top=max(0.0, ax.get_ylim()[1]))
            ax.set_title(title, fontsize=7)
            ax.tick_params(labelsize=6)
            ax.set_xlabel("iteration", fontsize=7)
            ax.set_ylabel(ylabel, fontsize=7)
            if col == "reward_total":
                _env_axis(ax, sub)
        for ax in axes[len(cols):]:
            ax.set_visible(False)
        axes[0].legend(fontsize=6)
        fig.suptitle(f"Training rewards per step, {_title(ctx, sw.cells)} (mean +/- std over seeds; "
                     "penalties as their negative contribution weight x term)", fontsize=10)
        fig.tight_layout()
        stem = f"curves_{_slug(ctx, sw.cells)}"
        paths_ = _save(fig, out_dir / sw.name, stem)
        last = int(sub["iteration"].max())
        pens = [t for t in TERMS if panels.get(f"reward_{t}", ("",))[0].startswith("contrib_")]
        cap = (f"Total and per-term rewards vs iteration on {_title(ctx, sw.cells)} ({_seed_count(sub)} seeds; "
               + (f"penalties {', '.join(pens)} drawn as weight x term, below 0" if pens else "no penalty terms")
               + "); "
               "final total reward " + ", ".join(f"{l} {finals[l]:.3g}" for l in order) +
               f" (mean of each seed's last {FINAL_FRAC:.0%} of {last} iterations).")
        rendered.artifacts.append(Artifact("curves", sw.name, stem, paths_, cap))


DATA_METRICS = (  # rows of the data-efficiency figure: column, axis label, scale to the axis unit
    ("success_rate", "success rate (%)", 100.0),
    ("window_success_rate", "window success (%)", 100.0),
    ("window_tracked_frac", "window tracked (%)", 100.0),  # separates methods where none succeeds yet
    ("mpjpe_mm", "MPJPE (mm)", 1.0),
)


def data_fraction(sw: Sweep, out_dir: Path, rendered: Rendered) -> None:
    """Held-out success rate, tracked share and MPJPE vs adaptation-data fraction, per method and set."""
    if sw.eval is None:
        rendered.skipped.append(f"data_fraction [{sw.name}]: no eval.parquet")
        return
    ev = _join(sw.eval, sw.cells)
    for ctx, cells in contexts(sw.cells, vary=("data_fraction",)):
        sub = ev[ev["cell_id"].isin(cells["cell_id"])]
        sets = [s for s in HELDOUT if s in set(sub["set"])] or sorted(set(sub["set"]))
        if sub.empty or sub["data_fraction"].nunique() < 2:
            continue
        order = [l for l in _label_order(cells) if l in set(sub["label"])]
        pal = _palette(cells)
        snames = {s: set_name(s, heldout_source(sub[sub["set"] == s])) for s in sets}
        fig = Figure(figsize=(4.2 * len(sets), 2.6 * len(DATA_METRICS)))
        axes = fig.subplots(len(DATA_METRICS), len(sets), squeeze=False)
        bits = []
        for j, s in enumerate(sets):
            rows = sub[sub["set"] == s]
            for i, (col, ylabel, scale) in enumerate(DATA_METRICS):
                ax = axes[i, j]
                for l in order:
                    d = rows[rows["label"] == l]
                    if d.empty:
                        continue
                    g = d.groupby("data_fraction")[col]
                    x = np.array([_pct(f) for f in g.groups])
                    y = scale * g.mean().to_numpy()
                    sd = scale * g.std(ddof=1).fillna(0.0).to_numpy()
                    ax.errorbar(x, y, yerr=sd, color=pal[l], marker="o", capsize=3, label=l)
                    bits.append(f"{l} {ylabel.split(' (')[0]} on {snames[s]}: "
                                + ", ".join(f"{xi:g}% {yi:.1f}" for xi, yi in zip(x, y)))
                ax.set_ylabel(ylabel, fontsize=8)
                ax.set_xticks(sorted({_pct(f) for f in rows["data_fraction"]}))
                ax.tick_params(labelsize=7)
                if i == 0:
                    ax.set_title(snames[s], fontsize=9)
                if i == len(DATA_METRICS) - 1:
                    ax.set_xlabel("adaptation data (%)", fontsize=8)
        synth = [n for n in snames.values() if "synthetic" in n]
        only = synth and len(synth) == len(snames) and not any("partly" in n for n in synth)
        axes[0, 0].legend(fontsize=7, title_fontsize=7, title=None if not synth else
                          "synthetic held-out clips" if only else "partly synthetic held-out clips")
        held = "held-out" + (" sets of synthetic clips" if only else ", partly synthetic clips" if synth else "")
        fig.suptitle(f"Data efficiency, {_title(ctx, sw.cells)} ({held}, mean +/- std over seeds)", fontsize=10)
        fig.tight_layout()
        stem = f"data_fraction_{_slug(ctx, sw.cells)}"
        paths_ = _save(fig, out_dir / sw.name, stem)
        rendered.artifacts.append(Artifact("data_fraction", sw.name, stem, paths_,
                                           "Held-out metrics vs data fraction: " + "; ".join(bits) + "."))


def gpu_budget(sw: Sweep, out_dir: Path, rendered: Rendered) -> None:
    """Reward vs iteration per GPU count, and throughput (fps) vs GPUs used."""
    if sw.curves is None:
        rendered.skipped.append(f"gpu_budget [{sw.name}]: no curves.parquet")
        return
    cv = _join(sw.curves, sw.cells)
    styles = ["-", "--", ":", "-."]
    for ctx, cells in contexts(sw.cells, vary=("gpus",)):
        sub = cv[cv["cell_id"].isin(cells["cell_id"])]
        if sub.empty:
            continue
        order = [l for l in _label_order(cells) if l in set(sub["label"])]
        counts = sorted(cells["gpus"].unique())
        cmap = matplotlib.colormaps["plasma"]
        fig = Figure(figsize=(9.5, 3.6))
        ax1, ax2 = fig.subplots(1, 2)
        bits = []
        for i, l in enumerate(order):
            for j, n in enumerate(counts):
                d = sub[(sub["label"] == l) & (sub["gpus"] == n)]
                if d.empty:
                    continue
                used = int(d["gpus_used"].iloc[0])
                b = _band(d, "reward_total")
                col = cmap(0.8 * j / max(1, len(counts) - 1))
                name = f"{l}, {_fmt_key(n)} GPU" + ("" if used == n else f" (used {used})")
                ax1.plot(b["iteration"], b["mean"], styles[i % len(styles)], color=col, label=name, lw=1.3)
                ax1.fill_between(b["iteration"], b["mean"] - b["std"], b["mean"] + b["std"], color=col, alpha=0.15, lw=0)
            g = cells[cells["label"] == l].groupby("gpus")
            fps, used = g["fps"].mean(), g["gpus_used"].max()
            ax2.plot(fps.index.astype(float), fps.to_numpy() / 1e3, styles[i % len(styles)], marker="o",
                     color=_palette(cells)[l], label=l)
            for n, v in fps.items():
                ax2.annotate(f"used {_fmt_key(used.loc[n])}", (float(n), v / 1e3), textcoords="offset points",
                             xytext=(5, 4), fontsize=6)
            bits.append(f"{l}: " + ", ".join(f"{_fmt_key(n)} GPU (used {_fmt_key(used.loc[n])}) {v / 1e3:.1f} k fps"
                                             for n, v in fps.items()))
        ax1.set_xlabel("iteration", fontsize=8)
        ax1.set_ylabel("total reward", fontsize=8)
        ax1.set_title("(a) reward vs GPU budget", fontsize=9)
        ax1.legend(fontsize=6)
        ax2.set_xlabel("GPUs asked (GPUs used annotated)", fontsize=8)
        ax2.set_ylabel("env steps / s (k)", fontsize=8)
        ax2.set_title("(b) throughput", fontsize=9)
        ax2.set_xticks([float(c) for c in counts], [_fmt_key(c) for c in counts])
        ax2.legend(fontsize=6)
        for ax in (ax1, ax2):
            ax.tick_params(labelsize=7)
        fig.suptitle(f"Compute budget, {_title(ctx, sw.cells)}", fontsize=10)
        fig.tight_layout()
        stem = f"gpu_budget_{_slug(ctx, sw.cells)}"
        paths_ = _save(fig, out_dir / sw.name, stem)
        rendered.artifacts.append(Artifact("gpu_budget", sw.name, stem, paths_,
                                           "Total reward per GPU count (" + ", ".join(_fmt_key(c) for c in counts)
                                           + ") and throughput: " + "; ".join(bits) + "."))


def _final_table(sub: pd.DataFrame, key: str, cols: Sequence[str]) -> pd.DataFrame:
    rows = []
    for k, d in sub.groupby(key, sort=False):
        r = {key: k}
        for c in cols:
            r[c], r[c + "_std"], r["n"] = _final(d, c)
        rows.append(r)
    return pd.DataFrame(rows)


def _reference_lines(ax, sub: pd.DataFrame, col: str, labels: Sequence[str], pal: dict) -> None:
    for l in labels:
        d = sub[sub["label"] == l]
        if not d.empty:
            v = _final(d, col)[0]
            ax.axhline(v, color=pal[l], ls="--", lw=1, label=f"{l} ({v:.3f})")


def scope(sw: Sweep, out_dir: Path, rendered: Rendered) -> None:
    """LoRA injection scope S1..S9: final joint-pos and total reward per scope, and curves."""
    if sw.curves is None:
        rendered.skipped.append(f"scope [{sw.name}]: no curves.parquet")
        return
    cv = _join(sw.curves, sw.cells)
    cols = ("reward_joint_pos", "reward_total")
    for ctx, cells in contexts(sw.cells):
        sc = cells[cells["scope"].astype(str).str.fullmatch(r"S\d+")]
        if sc["scope"].nunique() < 2:
            continue
        others = [l for l in _label_order(cells) if l not in set(sc["label"])]
        sub = cv[cv["cell_id"].isin(cells["cell_id"])]
        ssub = sub[sub["cell_id"].isin(sc["cell_id"])].copy()
        ssub["scope_key"] = ssub["scope"].astype(str)
        if sc["base_label"].nunique() > 1:
            ssub["scope_key"] = ssub["base_label"] + " " + ssub["scope_key"]
        keys = sorted(ssub["scope_key"].unique(), key=lambda k: (k.rsplit(" ", 1)[0] if " " in k else "", _scope_num(k.split()[-1])))
        if not keys:
            continue
        tab = _final_table(ssub, "scope_key", cols).set_index("scope_key").loc[keys]
        pal = _palette(cells)
        cmap = matplotlib.colormaps["viridis"]
        kcol = {k: cmap(0.9 * i / max(1, len(keys) - 1)) for i, k in enumerate(keys)}
        fig = Figure(figsize=(10, 6.4))
        axes = fig.subplots(2, 2)
        ylabels = {"reward_joint_pos": ("final joint-pos term (0-1)", "joint-pos term (0-1)"),
                   "reward_total": ("final total reward / step", "total reward / step")}
        for j, c in enumerate(cols):
            ax = axes[0, j]
            x = np.arange(len(keys))
            bars = ax.bar(x, tab[c], yerr=tab[c + "_std"], color=[kcol[k] for k in keys], capsize=3)
            # bar lengths encode the values: the axis holds 0, and each bar carries its value
            for rect, v, k in zip(bars, tab[c], keys):
                r, g, b, _ = kcol[k]
                ax.text(rect.get_x() + rect.get_width() / 2, v / 2, f"{v:.3f}", ha="center", va="center",
                        rotation=90, fontsize=6, color="white" if 0.299 * r + 0.587 * g + 0.114 * b < 0.5 else "black")
            ax.set_xticks(x)
            ax.set_xticklabels(keys, fontsize=7)
            ax.set_title(f"final {c.removeprefix('reward_').replace('_', ' ')} reward", fontsize=9)
            ax.set_ylabel(ylabels[c][0], fontsize=8)
            _reference_lines(ax, sub, c, others, pal)
            if others:
                ax.legend(fontsize=6)
            refs = [_final(sub[sub["label"] == l], c)[0] for l in others if (sub["label"] == l).any()]
            lo = min([0.0, (tab[c] - tab[c + "_std"]).min(), *refs])
            hi = max([0.0, (tab[c] + tab[c + "_std"]).max(), *refs])
            pad = 0.08 * (hi - lo) if hi > lo else 1.0
            ax.set_ylim(lo - pad if lo < 0 else 0.0, hi + pad if hi > 0 else 0.0)
            ax = axes[1, j]
            for k in keys:
                b = _band(ssub[ssub["scope_key"] == k], c)
                ax.plot(b["iteration"], b["mean"], color=kcol[k], lw=1.2, label=k)
                ax.fill_between(b["iteration"], b["mean"] - b["std"], b["mean"] + b["std"], color=kcol[k], alpha=0.12, lw=0)
            ax.set_xlabel("iteration", fontsize=8)
            ax.set_ylabel(ylabels[c][1], fontsize=8)
            ax.set_title(c.removeprefix("reward_").replace("_", " ") + " reward", fontsize=9)
            ax.legend(fontsize=6, ncol=2)
            for a in axes[:, j]:
                a.tick_params(labelsize=7)
        fig.suptitle(f"LoRA injection scope, {_title(ctx, sw.cells)} (mean +/- std over seeds)", fontsize=10)
        fig.tight_layout()
        stem = f"scope_{_slug(ctx, sw.cells)}"
        paths_ = _save(fig, out_dir / sw.name, stem)
        best_j = tab["reward_joint_pos"].idxmax()
        best_t = tab["reward_total"].idxmax()
        cap = (f"Final joint-pos and total reward per injection scope ({', '.join(keys)}) on {_title(ctx, sw.cells)}: "
               f"best joint-pos {best_j} ({tab.loc[best_j, 'reward_joint_pos']:.3g}), "
               f"best total {best_t} ({tab.loc[best_t, 'reward_total']:.3g}).")
        rendered.artifacts.append(Artifact("scope", sw.name, stem, paths_, cap))


def peft(sw: Sweep, out_dir: Path, rendered: Rendered) -> None:
    """PEFT and alignment ablation: joint-pos and total reward curves per method."""
    if sw.curves is None:
        rendered.skipped.append(f"peft [{sw.name}]: no curves.parquet")
        return
    cv = _join(sw.curves, sw.cells)
    made = 0
    for ctx, cells in contexts(sw.cells):
        bases = set(cells["base_label"]) - {SCRATCH}
        if len(bases) < 2:
            continue
        sub = cv[cv["cell_id"].isin(cells["cell_id"])]
        order = [l for l in _label_order(cells) if l in set(sub["label"])]
        pal = _palette(cells)
        fig = Figure(figsize=(9.5, 3.6))
        axes = fig.subplots(1, 2)
        for ax, c in zip(axes, ("reward_joint_pos", "reward_total")):
            for l in order:
                b = _band(sub[sub["label"] == l], c)
                ax.plot(b["iteration"], b["mean"], color=pal[l], lw=1.4, label=l)
                ax.fill_between(b["iteration"], b["mean"] - b["std"], b["mean"] + b["std"], color=pal[l], alpha=0.15, lw=0)
            ax.set_xlabel("iteration", fontsize=8)
            ax.set_ylabel("joint-pos term (0-1)" if c == "reward_joint_pos" else "total reward / step", fontsize=8)
            ax.set_title(c.removeprefix("reward_").replace("_", " ") + " reward", fontsize=9)
            ax.tick_params(labelsize=7)
            _env_axis(ax, sub)
        axes[0].legend(fontsize=6)
        fig.suptitle(f"Alignment and PEFT ablation, {_title(ctx, sw.cells)} (mean +/- std over seeds)", fontsize=10)
        fig.tight_layout()
        stem = f"peft_{_slug(ctx, sw.cells)}"
        paths_ = _save(fig, out_dir / sw.name, stem)
        cap = ("Joint-pos and total reward curves; final total reward " +
               ", ".join(f"{l} {_final(sub[sub['label'] == l], 'reward_total')[0]:.3g}" for l in order) +
               f" on {_title(ctx, sw.cells)}.")
        rendered.artifacts.append(Artifact("peft", sw.name, stem, paths_, cap))
        made += 1
    if not made:
        rendered.skipped.append(f"peft [{sw.name}]: fewer than two adapted methods in any context")


def rank(sw: Sweep, out_dir: Path, rendered: Rendered) -> None:
    """LoRA rank ablation: final rewards vs rank (trainable % annotated) and curves."""
    if sw.curves is None:
        rendered.skipped.append(f"rank [{sw.name}]: no curves.parquet")
        return
    cv = _join(sw.curves, sw.cells)
    for ctx, cells in contexts(sw.cells):
        lc = cells[cells["method"] == "lora"]
        if lc["rank"].nunique() < 2:
            continue
        sub = cv[cv["cell_id"].isin(lc["cell_id"])]
        fig = Figure(figsize=(10, 3.5))
        axes = fig.subplots(1, 3)
        bits = []
        for base in sorted(set(lc["base_label"])):
            d = sub[sub["base_label"] == base]
            tab = _final_table(d, "rank", ("reward_joint_pos", "reward_total")).sort_values("rank")
            pct = lc[lc["base_label"] == base].groupby("rank")["trainable_pct"].mean()
            col = COLORS.get(base, "#333333")
            for ax, c in zip(axes[:2], ("reward_joint_pos", "reward_total")):
                ax.errorbar(tab["rank"].astype(float), tab[c], yerr=tab[c + "_std"], marker="o", capsize=3, color=col, label=base)
                for r, v in zip(tab["rank"], tab[c]):
                    ax.annotate(f"{pct.loc[r]:.2f}%", (float(r), v), textcoords="offset points", xytext=(0, 6),
                                ha="center", fontsize=6)
            bits += [f"r={_fmt_key(r)} total {v:.3g} ({pct.loc[r]:.2f} % trainable)" for r, v in zip(tab["rank"], tab["reward_total"])]
        ranks = sorted(lc["rank"].unique())
        cmap = matplotlib.colormaps["viridis"]
        for i, r in enumerate(ranks):
            b = _band(sub[sub["rank"] == r], "reward_total")
            col = cmap(0.9 * i / max(1, len(ranks) - 1))
            axes[2].plot(b["iteration"], b["mean"], color=col, label=f"r={_fmt_key(r)}", lw=1.2)
            axes[2].fill_between(b["iteration"], b["mean"] - b["std"], b["mean"] + b["std"], color=col, alpha=0.12, lw=0)
        for ax, t, yl in zip(axes, ("final joint-pos reward", "final total reward", "total reward"),
                             ("final joint-pos term (0-1)", "final total reward / step", "total reward / step")):
            ax.set_title(t, fontsize=9)
            ax.set_ylabel(yl, fontsize=8)
            ax.tick_params(labelsize=7)
            ax.legend(fontsize=6)
        axes[0].set_xlabel("LoRA rank", fontsize=8)
        axes[1].set_xlabel("LoRA rank", fontsize=8)
        axes[2].set_xlabel("iteration", fontsize=8)
        for ax in axes[:2]:
            ax.set_xscale("log", base=2)
            ax.set_xticks([float(r) for r in ranks], [_fmt_key(r) for r in ranks])
            ax.minorticks_off()
        fig.suptitle(f"LoRA rank, {_title(ctx, sw.cells)} (trainable % annotated)", fontsize=10)
        fig.tight_layout()
        stem = f"rank_{_slug(ctx, sw.cells)}"
        paths_ = _save(fig, out_dir / sw.name, stem)
        rendered.artifacts.append(Artifact("rank", sw.name, stem, paths_, "Final rewards vs LoRA rank: " + "; ".join(bits) + "."))


COST_COLUMNS = (  # column, header, format, lower is better
    ("trainable_pct", "Trainable params (%)", "{:.2f}", True),
    ("fps_k", "FPS (k)", "{:.1f}", False),
    ("collect_s", "Collection cost (s/iter)", "{:.3f}", True),
    ("learn_s", "Learning cost (s/iter)", "{:.3f}", True),
    ("reward_joint_pos", "Joint reward", "{:.3f}", False),
    ("reward_total", "Total reward", "{:.2f}", False),
)


def cost_table(cells: pd.DataFrame, curves: pd.DataFrame) -> pd.DataFrame:
    """Per-method cost table (one row per label) from done cells and their curves."""
    cv = _join(curves, cells)
    rows = []
    for l in _label_order(cells):
        c = cells[cells["label"] == l]
        d = cv[cv["label"] == l]
        if d.empty:
            continue
        fps = c["fps"].astype(float)
        fps_v = fps.mean() if fps.notna().any() else d["fps"].mean()
        rows.append({
            "method": l,
            "trainable_pct": float(c["trainable_pct"].mean()),
            "fps_k": float(fps_v) / 1e3,
            "collect_s": float(d["collect_s"].mean()),
            "learn_s": float(d["learn_s"].mean()),
            "reward_joint_pos": _final(d, "reward_joint_pos")[0],
            "reward_total": _final(d, "reward_total")[0],
        })
    return pd.DataFrame(rows)


def _best(table: pd.DataFrame) -> dict[str, int]:
    out = {}
    for c, _, _, lower in COST_COLUMNS:
        v = table[c]
        if v.notna().any() and len(v) > 1:
            out[c] = int(v.idxmin() if lower else v.idxmax())
    return out


def table_markdown(table: pd.DataFrame) -> str:
    """Markdown of ``cost_table`` (best value per column in bold)."""
    best = _best(table)
    head = "| Method | " + " | ".join(h for _, h, _, _ in COST_COLUMNS) + " |"
    sep = "| --- |" + " ---: |" * len(COST_COLUMNS)
    lines = [head, sep]
    for i, r in table.iterrows():
        cells_ = []
        for c, _, f, _ in COST_COLUMNS:
            s = "n/a" if pd.isna(r[c]) else f.format(r[c])
            cells_.append(f"**{s}**" if best.get(c) == i else s)
        lines.append(f"| {r['method']} | " + " | ".join(cells_) + " |")
    return "\n".join(lines) + "\n"


def _tex(s: str) -> str:
    return s.replace("\\", r"\textbackslash{}").replace("%", r"\%").replace("&", r"\&").replace("_", r"\_").replace("->", r"$\to$")


def table_latex(table: pd.DataFrame) -> str:
    """LaTeX (booktabs) of ``cost_table`` (best value per column in bold)."""
    best = _best(table)
    lines = [r"\begin{tabular}{l" + "c" * len(COST_COLUMNS) + "}", r"\toprule",
             "Method & " + " & ".join(_tex(h) for _, h, _, _ in COST_COLUMNS) + r" \\", r"\midrule"]
    for i, r in table.iterrows():
        vals = []
        for c, _, f, _ in COST_COLUMNS:
            s = "n/a" if pd.isna(r[c]) else f.format(r[c])
            vals.append(rf"\textbf{{{s}}}" if best.get(c) == i else s)
        lines.append(_tex(str(r["method"])) + " & " + " & ".join(vals) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def cost(sw: Sweep, out_dir: Path, rendered: Rendered) -> None:
    """Cost table per context with at least two methods, as .md and .tex files."""
    if sw.curves is None:
        rendered.skipped.append(f"cost [{sw.name}]: no curves.parquet")
        return
    made = 0
    for ctx, cells in contexts(sw.cells):
        if cells["label"].nunique() < 2:
            continue
        tab = cost_table(cells, sw.curves)
        if len(tab) < 2:
            continue
        md, tex = table_markdown(tab), table_latex(tab)
        folder = out_dir / sw.name
        folder.mkdir(parents=True, exist_ok=True)
        stem = f"cost_{_slug(ctx, sw.cells)}"
        p_md, p_tex = folder / f"{stem}.md", folder / f"{stem}.tex"
        p_md.write_text(md)
        p_tex.write_text(tex)
        cap = f"Cost and final reward per method on {_title(ctx, sw.cells)} ({len(tab)} methods)."
        rendered.artifacts.append(Artifact("cost", sw.name, stem, [p_md, p_tex], cap, table_md=md))
        made += 1
    if not made:
        rendered.skipped.append(f"cost [{sw.name}]: fewer than two methods in any context")


RENDERERS = {"radar": radar, "curves": curves, "data_fraction": data_fraction, "gpu_budget": gpu_budget,
             "scope": scope, "peft": peft, "rank": rank, "cost": cost}


def _is_scope(c: pd.DataFrame) -> pd.Series:
    return c["scope"].astype(str).str.fullmatch(r"S\d+")


APPLIES = {  # does the sweep's grid call for this figure (cells only)
    "radar": lambda c: any({ANY2ANY, SCRATCH} <= set(g["base_label"]) for _, g in contexts(c)),
    "curves": lambda c: len(c) > 0,
    "data_fraction": lambda c: c["data_fraction"].nunique() > 1,
    "gpu_budget": lambda c: c["gpus"].nunique() > 1,
    "scope": lambda c: c.loc[_is_scope(c), "scope"].nunique() > 1,
    "peft": lambda c: any(len(set(g["base_label"]) - {SCRATCH}) > 1 for _, g in contexts(c)),
    "rank": lambda c: c.loc[c["method"] == "lora", "rank"].nunique() > 1,
    "cost": lambda c: any(g["label"].nunique() > 1 for _, g in contexts(c)),
}
NEEDS = {
    "radar": f"done {ANY2ANY} and Scratch cells of one setting with eval on static/lafan",
    "curves": "done cells with curves",
    "data_fraction": "done cells at two or more data fractions, with eval",
    "gpu_budget": "done cells at two or more GPU counts, with curves",
    "scope": "done cells at two or more scopes S1..S9, with curves",
    "peft": "two or more adapted methods (lora/adapter/prefix/full) of one setting, with curves",
    "rank": "done LoRA cells at two or more ranks, with curves",
    "cost": "two or more methods of one setting, with curves",
}


def render(sweeps: dict[str, Sweep], out_dir: str | os.PathLike, kinds: Iterable[str] = KINDS) -> Rendered:
    """Render the given kinds of figure for each loaded sweep whose grid calls for them."""
    kinds = list(kinds)
    bad = [k for k in kinds if k not in RENDERERS]
    if bad:
        raise ValueError(f"unknown figure kinds {bad}; valid: {', '.join(KINDS)}")
    out = Rendered()
    if not sweeps:
        out.skipped.append("no sweep found (no <results>/<sweep>/cells.parquet)")
    for name, sw in sweeps.items():
        if sw.cells.empty:
            out.skipped.append(f"{name}: no done cells ({sw.n_cells} in cells.parquet)")
            continue
        for k in kinds:
            if APPLIES[k](sw.cells):
                RENDERERS[k](sw, Path(out_dir), out)
    made = {a.kind for a in out.artifacts}
    out.skipped += [f"{k}: no sweep has {NEEDS[k]}" for k in kinds if k not in made and sweeps]
    return out


def show(sweeps: dict[str, Sweep], out_dir: str | os.PathLike, kinds: Iterable[str]) -> Rendered:
    """Render ``kinds`` and display them in a notebook; prints what is missing."""
    from IPython.display import Image, Markdown, display

    r = render(sweeps, out_dir, kinds)
    for a in r.artifacts:
        print(f"[{a.sweep}] {a.kind}: {a.caption}")
        display(Markdown(a.table_md) if a.table_md is not None else Image(filename=str(a.paths[0])))
    for s in r.skipped:
        print(f"missing: {s}")
    return r


def eval_summary(sw: Sweep) -> pd.DataFrame | None:
    """Deployment metrics per context, method and set: mean over seeds (None without eval)."""
    if sw.eval is None:
        return None
    ev = _join(sw.eval, sw.cells)
    cols = ["n_clips", *(c for c, *_ in RADAR_AXES)]
    g = ev.groupby([*CONTEXT, "label", "set"], dropna=False)
    out = g[cols].mean()
    out["seeds"] = g["seed"].nunique()
    return out.reset_index()


def _readme(readme: Path, sweeps: dict[str, Sweep], rendered: Rendered) -> None:
    lines = ["# Results", "", "Rendered by `study figures` from the parquet files beside this page "
             "(done cells only). Regenerate with `make figures`.", ""]
    for name, sw in sweeps.items():
        n_done = len(sw.cells)
        seeds = _seed_count(sw.curves) if sw.curves is not None else 0
        rev = ", ".join(sorted(set(sw.cells["git_rev"].astype(str)))) if n_done else "-"
        lines += [f"## {name}", "", f"{n_done} of {sw.n_cells} cells done; up to {seeds} seeds per cell; git {rev}.", ""]
        if sw.not_done is not None and len(sw.not_done):
            lines += [f"- {r.cell_id}: {r.status}" + (f" ({r.reason})" if str(r.reason) not in ("", "nan", "None") else "")
                      for r in sw.not_done.itertuples()] + [""]
        for a in [a for a in rendered.artifacts if a.sweep == name]:
            if a.table_md is not None:
                rel = os.path.relpath(a.paths[0], readme.parent)
                lines += [f"**{a.name}** ([md]({rel}), [tex]({os.path.relpath(a.paths[1], readme.parent)})): {a.caption}",
                          "", a.table_md]
            else:
                png = next(p for p in a.paths if p.suffix == ".png")
                lines += [f"![{a.name}]({os.path.relpath(png, readme.parent)})", "", a.caption, ""]
    if rendered.skipped:
        lines += ["## Not rendered", ""] + [f"- {s}" for s in rendered.skipped] + [""]
    readme.write_text("\n".join(lines))


def figures(results_dir: str | os.PathLike | None = None, out_dir: str | os.PathLike | None = None,
            sweeps: Iterable[str] | None = None) -> FigureList:
    """Render every figure with data under ``results_dir`` and write the results README.

    The README goes to ``results_dir/README.md`` when ``out_dir`` lies inside
    ``results_dir`` (the default ``results/figures``), else to ``out_dir/README.md``.
    Returns the written files; ``.skipped`` lists what was not rendered and why.
    """
    results_dir = Path(results_dir if results_dir is not None else paths.RESULTS_DIR)
    out_dir = Path(out_dir) if out_dir is not None else results_dir / "figures"
    loaded = load_sweeps(results_dir, sweeps)
    rendered = render(loaded, out_dir)
    inside = out_dir.resolve().is_relative_to(results_dir.resolve())
    readme = (results_dir if inside else out_dir) / "README.md"
    readme.parent.mkdir(parents=True, exist_ok=True)
    _readme(readme, loaded, rendered)
    out = FigureList(rendered.paths() + [readme])
    out.skipped = rendered.skipped
    out.artifacts = rendered.artifacts
    return out


def run_notebooks(nb_paths: Iterable[str | os.PathLike], results_dir: str | os.PathLike | None = None,
                  out_dir: str | os.PathLike | None = None, timeout: int = 300) -> list[Path]:
    """Execute notebooks headless (nbclient) in their own folder; raises on a failing cell.

    ``results_dir``/``out_dir`` reach the kernel as ``ANY2ANY_RESULTS``/``ANY2ANY_FIGURES``.
    Nothing is written back to the notebooks.
    """
    import nbformat
    from nbclient import NotebookClient

    env = {}
    if results_dir is not None:
        env["ANY2ANY_RESULTS"] = str(Path(results_dir).resolve())
    if out_dir is not None:
        env["ANY2ANY_FIGURES"] = str(Path(out_dir).resolve())
    old = {k: os.environ.get(k) for k in env}
    done = []
    try:
        os.environ.update(env)
        for p in map(Path, nb_paths):
            nb = nbformat.read(p, as_version=4)
            NotebookClient(nb, timeout=timeout, kernel_name="python3",
                           resources={"metadata": {"path": str(p.resolve().parent)}}).execute()
            done.append(p)
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return done


def _cli(args: argparse.Namespace) -> int:
    results = Path(args.results)
    names = find_sweeps(results)
    if args.sweep:
        missing = [s for s in args.sweep if s not in names]
        if missing:
            print(f"no results for sweep(s) {missing} under {results}; found: {names or 'none'}", file=sys.stderr)
            return 2
    elif not names:
        print(f"no sweep results under {results} (expected <sweep>/cells.parquet)", file=sys.stderr)
        if args.readme:
            return _fill_readme(args.readme, results, args.block)
        return 1
    out = figures(results, args.out, args.sweep or None)
    for a in out.artifacts:
        print(f"{a.kind:13s} {a.paths[0]}")
    for s in out.skipped:
        print(f"skipped       {s}")
    print(f"README        {out[-1]}")
    return _fill_readme(args.readme, results, args.block) if args.readme else 0


def _fill_readme(readme, results, block=None) -> int:
    """Write the claims block (study.claims) of ``results`` between the ``block`` markers of
    ``readme``; 2 when it has none."""
    from study import claims

    shown = Path(os.path.relpath(Path(results).resolve(), Path(readme).resolve().parent)).as_posix()
    if not claims.update_readme(readme, claims.claims_markdown(results, shown), block):
        begin, end = claims.markers(block)
        print(f"{readme}: no {begin} ... {end} markers to fill", file=sys.stderr)
        return 2
    print(f"claims        {readme} (Results block {block or 'results'}: {shown})")
    return 0


def register_cli(subparsers) -> None:
    """Add the ``figures`` subcommand."""
    p = subparsers.add_parser("figures", help="render figures and tables from results/<sweep>/*.parquet")
    p.add_argument("--results", default=str(paths.RESULTS_DIR), help="results folder (default: %(default)s)")
    p.add_argument("--out", default=None, help="output folder (default: <results>/figures)")
    p.add_argument("--sweep", action="append", default=None, metavar="NAME",
                   help="sweep to render (repeatable; default: every sweep found)")
    p.add_argument("--readme", default=None, metavar="PATH",
                   help="also write the paper's claims beside the measurements (study.claims) between "
                        "the results markers of this file (make figures: README.md)")
    p.add_argument("--block", default=None, metavar="NAME",
                   help="with --readme: fill the results:NAME:begin/end markers instead, the block of a "
                        "second results root (make figures: --results results/gpu --block gpu)")
    p.set_defaults(func=_cli)
