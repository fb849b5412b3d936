"""The radar figure: Any2Any vs Scratch on the deployment metrics, per pair and held-out set, each
axis the ratio to the best method, with the 95 % interval of success, window success and MPJPE
drawn as a radial bar (``report.uncertainty``: a bootstrap over clips, pooled over seeds).

Conventions: ``report.plots``' docstring."""

from __future__ import annotations

from pathlib import Path
import math

import numpy as np
from matplotlib.figure import Figure

from study.report import canvas
from study.report.canvas import Artifact, Rendered
from study.report.data import (
    ANY2ANY, HELDOUT, RADAR_AXES, SCRATCH, Sweep, context_slug, context_title, contexts, heldout_source,
    join_cells, ordered_labels, seed_count, set_name,
)
from study.report.uncertainty import Estimate, Held

COLUMNS = tuple(c for c, *_ in RADAR_AXES)


def radar(sw: Sweep, out_dir: Path, rendered: Rendered, palette) -> None:
    """Radar per pair and held-out benchmark: Any2Any vs Scratch on the deployment metrics."""
    if sw.eval is None:
        rendered.skipped.append(f"radar [{sw.name}]: no eval.parquet")
        return
    ev = join_cells(sw.eval, sw.cells)
    held = Held(sw.eval, str(sw.path / "eval.parquet"))
    made = 0
    for ctx, cells in contexts(sw.cells):
        cmp_cells = cells[cells["base_label"].isin([ANY2ANY, SCRATCH])]
        if not {ANY2ANY, SCRATCH} <= set(cmp_cells["base_label"]):
            continue
        order = ordered_labels(cmp_cells)
        pal = palette(cmp_cells)
        sub = ev[ev["cell_id"].isin(cmp_cells["cell_id"])]
        for s in [s for s in HELDOUT if s in set(sub["set"])]:
            rows = sub[sub["set"] == s]
            if not {ANY2ANY, SCRATCH} <= set(rows["base_label"]):
                continue
            labels = [l for l in order if l in set(rows["label"])]
            cid = {l: rows.loc[rows["label"] == l, "cell_id"].iloc[0] for l in labels}
            est = {l: {c: held.estimate(cid[l], s, c) for c in COLUMNS} for l in labels}
            raw = np.array([[est[l][c].value for c in COLUMNS] for l in labels], dtype=np.float64)
            sname = set_name(s, heldout_source(rows))
            stem = f"radar_{context_slug(ctx, sw.cells)}_{s}"
            fig = _draw(raw, labels, est, pal, f"{context_title(ctx, sw.cells)} - {sname}", sname)
            paths_ = canvas.save(fig, out_dir / sw.name, stem, tight=True)
            a2a = next(l for l in labels if l.startswith(ANY2ANY))
            rendered.artifacts.append(Artifact("radar", sw.name, stem, paths_,
                                               caption(a2a, est[a2a], est[SCRATCH], ctx["pair"], sname, seed_count(rows))))
            made += 1
    if not made:
        rendered.skipped.append(f"radar [{sw.name}]: no held-out (static/lafan) eval rows for both {ANY2ANY} and Scratch")


def caption(label: str, a: dict, b: dict, pair: str, sname: str, seeds: int) -> str:
    """The figure index's line: success, window success and MPJPE of the two methods, each with its interval."""
    def pct(e: Estimate) -> str:
        return e.text(sd=False)

    def mm(e: Estimate) -> str:
        return e.text(1.0, 1, "", sd=False)

    return (f"{label} vs Scratch on {pair}, {sname} ({seeds} seeds; 95 % intervals over clips): "
            f"success {pct(a['success_rate'])} vs {pct(b['success_rate'])}, "
            f"window success {pct(a['window_success_rate'])} vs {pct(b['window_success_rate'])}, "
            f"MPJPE {mm(a['mpjpe_mm'])} vs {mm(b['mpjpe_mm'])} mm.")


def _draw(raw, labels, est, pal, title: str, sname: str) -> Figure:
    score = scores(raw)
    fig = Figure(figsize=(5.6, 6.2))
    ax = fig.add_subplot(projection="polar")
    ax.set_theta_offset(math.pi / 2)  # the first axis on top: no axis under the radial label on the left
    ang = np.linspace(0, 2 * np.pi, len(RADAR_AXES), endpoint=False)
    top = 1.05
    for i, l in enumerate(labels):
        v = np.append(score[i], score[i][0])
        a = np.append(ang, ang[0])
        ax.plot(a, v, color=pal[l], lw=2, label=l)
        ax.fill(a, v, color=pal[l], alpha=0.15)
        for j, c in enumerate(COLUMNS):  # the interval, in the axis' ratio
            e = est[l][c]
            if math.isnan(e.lo):
                continue
            lo, hi = sorted(interval_scores(raw[:, j], e.lo, e.hi, RADAR_AXES[j][3]))
            ax.plot([ang[j] + 0.04 * (i - 0.5)] * 2, [lo, hi], color=pal[l], lw=3, alpha=0.6, solid_capstyle="butt")
            top = max(top, hi)
    ticks = []
    for j, (c, name, unit, _) in enumerate(RADAR_AXES):
        ticks.append(f"{name} ({unit})\n" + " | ".join(fmt(c, raw[i, j]) for i in range(len(labels))))
    ax.set_xticks(ang)
    ax.set_xticklabels(ticks, fontsize=7)
    ax.tick_params(axis="x", pad=14)
    ax.set_ylim(0, top)
    ax.set_yticks([0.25, 0.5, 0.75, 1.0])
    ax.set_yticklabels([])
    ax.set_ylabel("ratio to the best method", fontsize=7, labelpad=36)
    ax.set_title(title, fontsize=9, pad=26)
    fig.legend(*ax.get_legend_handles_labels(), loc="lower center", ncol=len(labels), fontsize=7,
               title=f"held-out: {sname}", title_fontsize=7, bbox_to_anchor=(0.5, 0.04))
    fig.text(0.5, 0.0, "each axis: ratio to the best method (outer ring = best, outward is better); raw values in "
             "legend order;\nbars: 95 % intervals over clips (success, window success, MPJPE)", ha="center", fontsize=6)
    fig.subplots_adjust(top=0.82, bottom=0.2)
    return fig


def scores(raw: np.ndarray) -> np.ndarray:
    """Each method's value on each axis as a ratio to the best method (1 = best, outward is better)."""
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


def interval_scores(col: np.ndarray, lo: float, hi: float, higher: bool) -> tuple[float, float]:
    """An interval's ends on an axis' ratio scale (``scores``: the best method's value is 1)."""
    ok = col[~np.isnan(col)]
    if higher:
        best = ok.max()
        return (lo / best, hi / best) if best > 0 else (0.0, 0.0)
    best = ok.min()
    return tuple(best / x if x > 0 else 1.0 for x in (hi, lo))


def fmt(col: str, v: float) -> str:
    """A raw value as the axis label shows it: rates in %, the rest in their unit."""
    if np.isnan(v):
        return "n/a"
    unit = dict((c, u) for c, _, u, _ in RADAR_AXES)[col]
    return f"{100 * v:.1f}" if unit == "%" else f"{v:.1f}"
