"""The progress figure: held-out metrics of runs at the iterations ``study sweep progress``
evaluated them, against env-steps and training time (runs that resume across calls, any status)."""

from __future__ import annotations

from pathlib import Path
import math

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from study.report import canvas
from study.report.canvas import Artifact, Rendered
from study.report.data import Sweep, heldout_source, set_name


PROGRESS_METRICS = (  # column, y label, scale
    ("window_success_rate", "window success (%)", 100.0),
    ("success_rate", "whole-clip success (%)", 100.0),
    ("window_mpjpe_mm", "window MPJPE (mm)", 1.0),
)
SET_MARKERS = {"static": "o", "lafan": "s"}


def device_minutes(prog: pd.DataFrame) -> tuple[np.ndarray, str]:
    """Training time of progress rows in minutes, and its axis label: GPU-minutes (wall x GPUs) where
    every row trained on GPUs, CPU wall minutes where none did, device-minutes for a mix."""
    gpus = prog["gpus_used"].fillna(0).to_numpy(np.float64)
    minutes = prog["train_s"].to_numpy(np.float64) * np.maximum(gpus, 1.0) / 60.0
    label = ("GPU-minutes" if (gpus > 0).all() else "CPU minutes (wall)" if (gpus == 0).all()
             else "device-minutes (GPU-minutes, or CPU wall minutes)")
    return minutes, label + " of training, compile included"


def runs_by_name(prog: pd.DataFrame):
    """(run name, its rows) of each run of a progress table: a run is a cell, and its seed where the
    cell has several."""
    seeds = prog.groupby("cell_id")["seed"].nunique()
    for (cid, seed), run in prog.groupby(["cell_id", "seed"], sort=True):
        r0 = run.iloc[0]
        yield f"{r0['pair']} {r0['backbone']} {r0['base_label']}" + (f" seed {seed}" if seeds[cid] > 1 else ""), run


def runs(prog: pd.DataFrame):
    """(run name, held-out set name, that set's rows by iteration) of each run and set."""
    for name, run in runs_by_name(prog):
        for s, d in run.groupby("set", sort=False):
            yield name, set_name(s, heldout_source(d)), d.sort_values("iteration")


STOP_SUCCESS = 0.8  # GPU queue step 2's rule: train until window success reaches this on every held-out set,
STOP_FLAT = 2      # or has not risen for this many evaluations (one a call) in a row


def stop_rule(prog: pd.DataFrame) -> str:
    """The stopping rule of a source run (one cell and seed, every set it was evaluated on): stop once
    its window success is ``STOP_SUCCESS`` on every set, or once the last ``STOP_FLAT`` evaluations
    raised it on no set above its best before them; else continue."""
    by = {s: d.sort_values("iteration")["window_success_rate"].to_numpy() for s, d in prog.groupby("set")}
    last = ", ".join(f"{set_name(s)} {100 * v[-1]:.0f} %" for s, v in sorted(by.items()))
    if all(v[-1] >= STOP_SUCCESS for v in by.values()):
        return f"stop: window success {last}, at least {100 * STOP_SUCCESS:.0f} % on every set"
    if all(len(v) > STOP_FLAT and v[-STOP_FLAT:].max() <= v[:-STOP_FLAT].max() for v in by.values()):
        return f"stop: window success {last}, no rise on any set over the last {STOP_FLAT} evaluations"
    return (f"continue: window success {last} (stop at {100 * STOP_SUCCESS:.0f} % on every set, or after "
            f"{STOP_FLAT} evaluations without a rise)")


def _timed(sw: Sweep) -> tuple[pd.DataFrame, str]:
    """The sweep's progress rows with ``minutes`` (``device_minutes``) added, and what they count."""
    minutes, tlabel = device_minutes(sw.progress)
    return sw.progress.assign(minutes=minutes), tlabel


def table(sw: Sweep) -> tuple[str, str]:
    """The progress table in markdown (a row per run, set and evaluated iteration, the deployment
    metrics), and what its minutes count (``device_minutes``)."""
    prog, tlabel = _timed(sw)
    return _markdown(prog), tlabel


def _with_interval(r, col: str, scale: float, digits: int, unit: str = "") -> str:
    """"30.0 % [10.0, 50.0]": a progress row's value and its 95 % interval over clips, where the row has one
    (rows written before the interval columns show the value alone)."""
    v, lo, hi = getattr(r, col), getattr(r, f"{col}_lo", math.nan), getattr(r, f"{col}_hi", math.nan)
    out = f"{scale * v:.{digits}f}{unit}"
    return out if lo is None or pd.isna(lo) else out + f" [{scale * lo:.{digits}f}, {scale * hi:.{digits}f}]"


def _markdown(prog: pd.DataFrame) -> str:
    lines = ["| run | held-out set | iteration | env-steps | minutes | success | window success | MPJPE mm "
             "| base pos. cm | base ori. deg | smoothness mm/frame |", "|---" * 11 + "|"]
    for name, sname, d in runs(prog):
        lines += [f"| {name} | {sname} | {int(r.iteration)} | {r.env_steps / 1e6:.1f}M | {r.minutes:.1f} "
                  f"| {_with_interval(r, 'success_rate', 100.0, 1, ' %')} "
                  f"| {_with_interval(r, 'window_success_rate', 100.0, 1, ' %')} | {_with_interval(r, 'mpjpe_mm', 1.0, 0)} "
                  f"| {r.base_pos_err_cm:.1f} | {r.base_ori_err_deg:.1f} | {r.smoothness_mm_per_frame:.0f} |"
                  for r in d.itertuples()]
    return "\n".join(lines) + "\n"


def progress(sw: Sweep, out_dir: Path, rendered: Rendered) -> None:
    """Held-out success and MPJPE at the iterations each run was evaluated (``study sweep progress``),
    against env-steps and training time: the runs that resume across calls, any status."""
    if sw.progress is None:
        return
    prog, tlabel = _timed(sw)
    fig = Figure(figsize=(9.0, 2.6 * len(PROGRESS_METRICS)))
    axes = fig.subplots(len(PROGRESS_METRICS), 2, squeeze=False)
    colors = matplotlib.colormaps["tab10"]
    bits, names = [], []
    for name, sname, d in runs(prog):
        names += [name] if name not in names else []
        lab, color = f"{name}, {sname}", colors(names.index(name) % 10)
        for i, (col, ylabel, scale) in enumerate(PROGRESS_METRICS):
            for j, x in enumerate((d["env_steps"] / 1e6, d["minutes"])):
                axes[i, j].plot(x, scale * d[col], color=color, marker=SET_MARKERS.get(d["set"].iloc[0], "^"),
                                ls="-" if d["set"].iloc[0] == "static" else "--", label=lab if (i, j) == (0, 0) else None)
                if f"{col}_lo" in d.columns and d[f"{col}_lo"].notna().any():  # the 95 % interval over clips
                    lo, hi = scale * d[f"{col}_lo"], scale * d[f"{col}_hi"]
                    axes[i, j].fill_between(x, lo, hi, color=color, alpha=0.15, lw=0)
                    # and bars at the points, so an interval shows where a run has one evaluation
                    axes[i, j].errorbar(x, scale * d[col], yerr=[scale * d[col] - lo, hi - scale * d[col]], fmt="none",
                                        ecolor=color, elinewidth=0.8, capsize=2)
        last = d.iloc[-1]
        bits.append(f"{lab} at iteration {int(last['iteration'])} ({last['env_steps'] / 1e6:.1f}M env-steps, "
                    f"{last['minutes']:.1f} min): window success {100 * last['window_success_rate']:.0f} %, "
                    f"whole clips {100 * last['success_rate']:.0f} %")
    for i, (_, ylabel, scale) in enumerate(PROGRESS_METRICS):
        for j, xlabel in enumerate(("env-steps (millions)", tlabel)):
            ax = axes[i, j]
            ax.set_xlim(left=0.0)  # from the start of training
            if scale == 100.0:
                ax.set_ylim(-3.0, 103.0)
            ax.set_ylabel(ylabel, fontsize=8)
            ax.tick_params(labelsize=7)
            if i == len(PROGRESS_METRICS) - 1:
                ax.set_xlabel(xlabel, fontsize=8)
    axes[0, 0].legend(fontsize=6)
    fig.suptitle(f"Held-out metrics during training [{sw.name}] (study sweep progress; bands: 95 % intervals "
                 "over clips, where recorded)", fontsize=10)
    fig.tight_layout()
    paths_ = canvas.save(fig, out_dir / sw.name, "progress")
    md = out_dir / sw.name / "progress.md"
    md.write_text(_markdown(prog))
    rendered.artifacts.append(Artifact("progress", sw.name, "progress", [*paths_, md],
                                       f"Held-out metrics during training ({tlabel}): " + "; ".join(bits) + "."))
