"""The paper's figures, each drawn from a ``Sweep`` by its renderer (radar, curves, data fraction,
GPU budget, scope, PEFT, rank, cost; the held-out progress of runs between calls is
``report.progress``'s); ``render`` draws those a sweep has data for and names the rest.

Conventions: ``report.plots``' docstring."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
import math
import os
import sys

import matplotlib

if "matplotlib.pyplot" not in sys.modules:
    matplotlib.use("Agg")
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from study.report.data import (
    ANY2ANY, COLORS, FINAL_FRAC, HELDOUT, KINDS, SCRATCH, Sweep, TERMS, seed_band, final_stats,
    format_key, join_cells, ordered_labels, to_pct, scope_number, seed_count, context_slug, context_title,
    contexts, corpus_note, heldout_source, reward_weights, set_name,
)
from study.report import canvas
from study.report import radar as radar_mod
from study.report.uncertainty import Held
from study.report.canvas import Artifact, Rendered
from study.report.progress import progress
from study.report.tables import cost_table, table_latex, table_markdown


def _color(label: str, base: str, variants: list[str]) -> str:
    if label == base and base in COLORS:
        return COLORS[base]
    if len(variants) > 1:
        cmap = matplotlib.colormaps["viridis"]
        return matplotlib.colors.to_hex(cmap(variants.index(label) / max(1, len(variants) - 1) * 0.9))
    return COLORS.get(base, "#333333")


def _palette(cells: pd.DataFrame) -> dict[str, str]:
    order = ordered_labels(cells)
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
    """Radar per pair and held-out benchmark: Any2Any vs Scratch on the deployment metrics (``report.radar``)."""
    radar_mod.radar(sw, out_dir, rendered, _palette)


_radar_scores = radar_mod.scores
_radar_fmt = radar_mod.fmt


def curves(sw: Sweep, out_dir: Path, rendered: Rendered) -> None:
    """Training curves with seed bands: total and per-term rewards, methods overlaid."""
    if sw.curves is None:
        rendered.skipped.append(f"curves [{sw.name}]: no curves.parquet")
        return
    cv = join_cells(sw.curves, sw.cells)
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
        order = [l for l in ordered_labels(cells) if l in set(sub["label"])]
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
                b = seed_band(d, ycol)
                ax.plot(b["iteration"], b["mean"], color=pal[l], lw=1.4, label=l)
                ax.fill_between(b["iteration"], b["mean"] - b["std"], b["mean"] + b["std"], color=pal[l], alpha=0.2, lw=0)
                if col == "reward_total":
                    finals[l] = final_stats(d, col)[0]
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
        fig.suptitle(f"Training rewards per step, {context_title(ctx, sw.cells)} (mean +/- std over seeds; "
                     "penalties as their negative contribution weight x term)", fontsize=10)
        fig.tight_layout()
        stem = f"curves_{context_slug(ctx, sw.cells)}"
        paths_ = canvas.save(fig, out_dir / sw.name, stem)
        last = int(sub["iteration"].max())
        pens = [t for t in TERMS if panels.get(f"reward_{t}", ("",))[0].startswith("contrib_")]
        cap = (f"Total and per-term rewards vs iteration on {context_title(ctx, sw.cells)} ({seed_count(sub)} seeds; "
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
    ev = join_cells(sw.eval, sw.cells)
    held = Held(sw.eval, str(sw.path / "eval.parquet"))
    for ctx, cells in contexts(sw.cells, vary=("data_fraction",)):
        sub = ev[ev["cell_id"].isin(cells["cell_id"])]
        sets = [s for s in HELDOUT if s in set(sub["set"])] or sorted(set(sub["set"]))
        if sub.empty or sub["data_fraction"].nunique() < 2:
            continue
        order = [l for l in ordered_labels(cells) if l in set(sub["label"])]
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
                    fracs = sorted(set(d["data_fraction"]))
                    est = [held.estimate(d.loc[d["data_fraction"] == f, "cell_id"].iloc[0], s, col) for f in fracs]
                    x = np.array([to_pct(f) for f in fracs])
                    y = scale * np.array([e.value for e in est])
                    # the 95 % interval over clips; the seeds' s.d. where the rows have no per-clip outcomes
                    err = np.array([[e.value - e.lo, e.hi - e.value] if not math.isnan(e.lo) else
                                    [0.0 if math.isnan(e.sd) else e.sd] * 2 for e in est]).T * scale
                    ax.errorbar(x, y, yerr=err, color=pal[l], marker="o", capsize=3, label=l)
                    unit = "" if scale == 1.0 else " %"
                    bits.append(f"{l} {ylabel.split(' (')[0]} on {snames[s]}: "
                                + ", ".join(f"{xi:g}% {e.text(scale, 1, unit, sd=False)}" for xi, e in zip(x, est)))
                ax.set_ylabel(ylabel, fontsize=8)
                ax.set_xticks(sorted({to_pct(f) for f in rows["data_fraction"]}))
                ax.tick_params(labelsize=7)
                if i == 0:
                    ax.set_title(snames[s], fontsize=9)
                if i == len(DATA_METRICS) - 1:
                    ax.set_xlabel("adaptation data (%)", fontsize=8)
        synth = [n for n in snames.values() if "synthetic" in n]
        only = synth and len(synth) == len(snames) and not any("partly" in n for n in synth)
        axes[0, 0].legend(fontsize=7, title_fontsize=7, title=None if not synth else
                          "synthetic held-out clips" if only else "partly synthetic held-out clips")
        kind = "held-out" + (" sets of synthetic clips" if only else ", partly synthetic clips" if synth else "")
        fig.suptitle(f"Data efficiency, {context_title(ctx, sw.cells)} ({kind}; mean over seeds, bars: 95 % interval "
                     "over clips, or s.d. over seeds without per-clip outcomes)", fontsize=10)
        fig.tight_layout()
        stem = f"data_fraction_{context_slug(ctx, sw.cells)}"
        paths_ = canvas.save(fig, out_dir / sw.name, stem)
        rendered.artifacts.append(Artifact("data_fraction", sw.name, stem, paths_,
                                           "Held-out metrics vs data fraction (95 % intervals over clips): "
                                           + "; ".join(bits) + "."))


def gpu_budget(sw: Sweep, out_dir: Path, rendered: Rendered) -> None:
    """Reward vs iteration per GPU count, and throughput (fps) vs GPUs used."""
    if sw.curves is None:
        rendered.skipped.append(f"gpu_budget [{sw.name}]: no curves.parquet")
        return
    cv = join_cells(sw.curves, sw.cells)
    styles = ["-", "--", ":", "-."]
    for ctx, cells in contexts(sw.cells, vary=("gpus",)):
        sub = cv[cv["cell_id"].isin(cells["cell_id"])]
        if sub.empty:
            continue
        order = [l for l in ordered_labels(cells) if l in set(sub["label"])]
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
                b = seed_band(d, "reward_total")
                col = cmap(0.8 * j / max(1, len(counts) - 1))
                name = f"{l}, {format_key(n)} GPU" + ("" if used == n else f" (used {used})")
                ax1.plot(b["iteration"], b["mean"], styles[i % len(styles)], color=col, label=name, lw=1.3)
                ax1.fill_between(b["iteration"], b["mean"] - b["std"], b["mean"] + b["std"], color=col, alpha=0.15, lw=0)
            g = cells[cells["label"] == l].groupby("gpus")
            fps, used = g["fps"].mean(), g["gpus_used"].max()
            ax2.plot(fps.index.astype(float), fps.to_numpy() / 1e3, styles[i % len(styles)], marker="o",
                     color=_palette(cells)[l], label=l)
            for n, v in fps.items():
                ax2.annotate(f"used {format_key(used.loc[n])}", (float(n), v / 1e3), textcoords="offset points",
                             xytext=(5, 4), fontsize=6)
            bits.append(f"{l}: " + ", ".join(f"{format_key(n)} GPU (used {format_key(used.loc[n])}) {v / 1e3:.1f} k fps"
                                             for n, v in fps.items()))
        ax1.set_xlabel("iteration", fontsize=8)
        ax1.set_ylabel("total reward", fontsize=8)
        ax1.set_title("(a) reward vs GPU budget", fontsize=9)
        ax1.legend(fontsize=6)
        ax2.set_xlabel("GPUs asked (GPUs used annotated)", fontsize=8)
        ax2.set_ylabel("env steps / s (k)", fontsize=8)
        ax2.set_title("(b) throughput", fontsize=9)
        ax2.set_xticks([float(c) for c in counts], [format_key(c) for c in counts])
        ax2.legend(fontsize=6)
        for ax in (ax1, ax2):
            ax.tick_params(labelsize=7)
        fig.suptitle(f"Compute budget, {context_title(ctx, sw.cells)}", fontsize=10)
        fig.tight_layout()
        stem = f"gpu_budget_{context_slug(ctx, sw.cells)}"
        paths_ = canvas.save(fig, out_dir / sw.name, stem)
        rendered.artifacts.append(Artifact("gpu_budget", sw.name, stem, paths_,
                                           "Total reward per GPU count (" + ", ".join(format_key(c) for c in counts)
                                           + ") and throughput: " + "; ".join(bits) + "."))


def _final_table(sub: pd.DataFrame, key: str, cols: Sequence[str]) -> pd.DataFrame:
    rows = []
    for k, d in sub.groupby(key, sort=False):
        r = {key: k}
        for c in cols:
            r[c], r[c + "_std"], r["n"] = final_stats(d, c)
        rows.append(r)
    return pd.DataFrame(rows)


def _reference_lines(ax, sub: pd.DataFrame, col: str, labels: Sequence[str], pal: dict) -> None:
    for l in labels:
        d = sub[sub["label"] == l]
        if not d.empty:
            v = final_stats(d, col)[0]
            ax.axhline(v, color=pal[l], ls="--", lw=1, label=f"{l} ({v:.3f})")


def scope(sw: Sweep, out_dir: Path, rendered: Rendered) -> None:
    """LoRA injection scope S1..S9: final joint-pos and total reward per scope, and curves."""
    if sw.curves is None:
        rendered.skipped.append(f"scope [{sw.name}]: no curves.parquet")
        return
    cv = join_cells(sw.curves, sw.cells)
    cols = ("reward_joint_pos", "reward_total")
    for ctx, cells in contexts(sw.cells):
        sc = cells[cells["scope"].astype(str).str.fullmatch(r"S\d+")]
        if sc["scope"].nunique() < 2:
            continue
        others = [l for l in ordered_labels(cells) if l not in set(sc["label"])]
        sub = cv[cv["cell_id"].isin(cells["cell_id"])]
        ssub = sub[sub["cell_id"].isin(sc["cell_id"])].copy()
        ssub["scope_key"] = ssub["scope"].astype(str)
        if sc["base_label"].nunique() > 1:
            ssub["scope_key"] = ssub["base_label"] + " " + ssub["scope_key"]
        keys = sorted(ssub["scope_key"].unique(), key=lambda k: (k.rsplit(" ", 1)[0] if " " in k else "", scope_number(k.split()[-1])))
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
            refs = [final_stats(sub[sub["label"] == l], c)[0] for l in others if (sub["label"] == l).any()]
            lo = min([0.0, (tab[c] - tab[c + "_std"]).min(), *refs])
            hi = max([0.0, (tab[c] + tab[c + "_std"]).max(), *refs])
            pad = 0.08 * (hi - lo) if hi > lo else 1.0
            ax.set_ylim(lo - pad if lo < 0 else 0.0, hi + pad if hi > 0 else 0.0)
            ax = axes[1, j]
            for k in keys:
                b = seed_band(ssub[ssub["scope_key"] == k], c)
                ax.plot(b["iteration"], b["mean"], color=kcol[k], lw=1.2, label=k)
                ax.fill_between(b["iteration"], b["mean"] - b["std"], b["mean"] + b["std"], color=kcol[k], alpha=0.12, lw=0)
            ax.set_xlabel("iteration", fontsize=8)
            ax.set_ylabel(ylabels[c][1], fontsize=8)
            ax.set_title(c.removeprefix("reward_").replace("_", " ") + " reward", fontsize=9)
            ax.legend(fontsize=6, ncol=2)
            for a in axes[:, j]:
                a.tick_params(labelsize=7)
        fig.suptitle(f"LoRA injection scope, {context_title(ctx, sw.cells)} (mean +/- std over seeds)", fontsize=10)
        fig.tight_layout()
        stem = f"scope_{context_slug(ctx, sw.cells)}"
        paths_ = canvas.save(fig, out_dir / sw.name, stem)
        best_j = tab["reward_joint_pos"].idxmax()
        best_t = tab["reward_total"].idxmax()
        cap = (f"Final joint-pos and total reward per injection scope ({', '.join(keys)}) on {context_title(ctx, sw.cells)}: "
               f"best joint-pos {best_j} ({tab.loc[best_j, 'reward_joint_pos']:.3g}), "
               f"best total {best_t} ({tab.loc[best_t, 'reward_total']:.3g}).")
        rendered.artifacts.append(Artifact("scope", sw.name, stem, paths_, cap))


def peft(sw: Sweep, out_dir: Path, rendered: Rendered) -> None:
    """PEFT and alignment ablation: joint-pos and total reward curves per method."""
    if sw.curves is None:
        rendered.skipped.append(f"peft [{sw.name}]: no curves.parquet")
        return
    cv = join_cells(sw.curves, sw.cells)
    made = 0
    for ctx, cells in contexts(sw.cells):
        bases = set(cells["base_label"]) - {SCRATCH}
        if len(bases) < 2:
            continue
        sub = cv[cv["cell_id"].isin(cells["cell_id"])]
        order = [l for l in ordered_labels(cells) if l in set(sub["label"])]
        pal = _palette(cells)
        fig = Figure(figsize=(9.5, 3.6))
        axes = fig.subplots(1, 2)
        for ax, c in zip(axes, ("reward_joint_pos", "reward_total")):
            for l in order:
                b = seed_band(sub[sub["label"] == l], c)
                ax.plot(b["iteration"], b["mean"], color=pal[l], lw=1.4, label=l)
                ax.fill_between(b["iteration"], b["mean"] - b["std"], b["mean"] + b["std"], color=pal[l], alpha=0.15, lw=0)
            ax.set_xlabel("iteration", fontsize=8)
            ax.set_ylabel("joint-pos term (0-1)" if c == "reward_joint_pos" else "total reward / step", fontsize=8)
            ax.set_title(c.removeprefix("reward_").replace("_", " ") + " reward", fontsize=9)
            ax.tick_params(labelsize=7)
            _env_axis(ax, sub)
        axes[0].legend(fontsize=6)
        fig.suptitle(f"Alignment and PEFT ablation, {context_title(ctx, sw.cells)} (mean +/- std over seeds)", fontsize=10)
        fig.tight_layout()
        stem = f"peft_{context_slug(ctx, sw.cells)}"
        paths_ = canvas.save(fig, out_dir / sw.name, stem)
        cap = ("Joint-pos and total reward curves; final total reward " +
               ", ".join(f"{l} {final_stats(sub[sub['label'] == l], 'reward_total')[0]:.3g}" for l in order) +
               f" on {context_title(ctx, sw.cells)}.")
        rendered.artifacts.append(Artifact("peft", sw.name, stem, paths_, cap))
        made += 1
    if not made:
        rendered.skipped.append(f"peft [{sw.name}]: fewer than two adapted methods in any context")


def rank(sw: Sweep, out_dir: Path, rendered: Rendered) -> None:
    """LoRA rank ablation: final rewards vs rank (trainable % annotated) and curves."""
    if sw.curves is None:
        rendered.skipped.append(f"rank [{sw.name}]: no curves.parquet")
        return
    cv = join_cells(sw.curves, sw.cells)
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
            bits += [f"r={format_key(r)} total {v:.3g} ({pct.loc[r]:.2f} % trainable)" for r, v in zip(tab["rank"], tab["reward_total"])]
        ranks = sorted(lc["rank"].unique())
        cmap = matplotlib.colormaps["viridis"]
        for i, r in enumerate(ranks):
            b = seed_band(sub[sub["rank"] == r], "reward_total")
            col = cmap(0.9 * i / max(1, len(ranks) - 1))
            axes[2].plot(b["iteration"], b["mean"], color=col, label=f"r={format_key(r)}", lw=1.2)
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
            ax.set_xticks([float(r) for r in ranks], [format_key(r) for r in ranks])
            ax.minorticks_off()
        fig.suptitle(f"LoRA rank, {context_title(ctx, sw.cells)} (trainable % annotated)", fontsize=10)
        fig.tight_layout()
        stem = f"rank_{context_slug(ctx, sw.cells)}"
        paths_ = canvas.save(fig, out_dir / sw.name, stem)
        rendered.artifacts.append(Artifact("rank", sw.name, stem, paths_, "Final rewards vs LoRA rank: " + "; ".join(bits) + "."))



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
        stem = f"cost_{context_slug(ctx, sw.cells)}"
        p_md, p_tex = folder / f"{stem}.md", folder / f"{stem}.tex"
        p_md.write_text(md)
        p_tex.write_text(tex)
        cap = f"Cost and final reward per method on {context_title(ctx, sw.cells)} ({len(tab)} methods)."
        rendered.artifacts.append(Artifact("cost", sw.name, stem, [p_md, p_tex], cap, table_md=md))
        made += 1
    if not made:
        rendered.skipped.append(f"cost [{sw.name}]: fewer than two methods in any context")


RENDERERS = {"radar": radar, "curves": curves, "data_fraction": data_fraction, "gpu_budget": gpu_budget,
             "scope": scope, "peft": peft, "rank": rank, "cost": cost, "progress": progress}


def _is_scope(c: pd.DataFrame) -> pd.Series:
    return c["scope"].astype(str).str.fullmatch(r"S\d+")


ANY_STATUS = ("progress",)  # kinds drawn for cells that are not done
APPLIES = {  # does the sweep's grid call for this figure (cells only)
    "radar": lambda c: any({ANY2ANY, SCRATCH} <= set(g["base_label"]) for _, g in contexts(c)),
    "curves": lambda c: len(c) > 0,
    "data_fraction": lambda c: c["data_fraction"].nunique() > 1,
    "gpu_budget": lambda c: c["gpus"].nunique() > 1,
    "scope": lambda c: c.loc[_is_scope(c), "scope"].nunique() > 1,
    "peft": lambda c: any(len(set(g["base_label"]) - {SCRATCH}) > 1 for _, g in contexts(c)),
    "rank": lambda c: c.loc[c["method"] == "lora", "rank"].nunique() > 1,
    "cost": lambda c: any(g["label"].nunique() > 1 for _, g in contexts(c)),
    "progress": lambda c: True,  # the renderer checks its table, which holds cells of any status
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
    "progress": "progress.parquet rows (study sweep progress)",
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
        note = corpus_note(sw.cells)  # each figure keeps corpora apart (contexts); the index says which
        if note:
            out.notes.append(f"{name}: {note}")
        for k in kinds:
            if (k in ANY_STATUS or not sw.cells.empty) and APPLIES[k](sw.cells):
                RENDERERS[k](sw, Path(out_dir), out)
    made = {a.kind for a in out.artifacts}
    out.skipped += [f"{k}: no sweep has {NEEDS[k]}" for k in kinds if k not in made and sweeps]
    return out
