"""Figures and tables of the paper, rendered from ``results/<sweep>/*.parquet``.

Every figure is drawn from the parquet schema of ``docs/CONTRACTS.md`` and only from
cells with status ``done``; a figure whose data is absent is skipped and named in the
returned list, never filled in. Files go to ``<out>/<sweep>/<kind>_<context>.{png,pdf}``.

Conventions:

- Methods are labelled ``Any2Any (LoRA)`` (lora with alignment), ``Scratch``,
  ``Full FT (align)``, ``Full FT (no align)``, ``Adapter``, ``Prefix``; a label gets a
  scope or rank suffix when that key varies among cells of the same method.
- A *context* is a comparison setting: pair, backbone, data fraction, GPU count and the
  training corpus (cells.parquet ``corpus``), so cells of two corpora are never drawn side by
  side; the index says, in one line per sweep, when its cells span several corpora or predate
  the record (``data.corpus_note``). Radar,
  training-curve and cost-table figures are drawn at the sweep's largest data fraction
  and smallest GPU count; the data-fraction and GPU-budget panels vary those keys.
- Seed bands: mean +/- standard deviation over seeds (and cells sharing a label).
- "Final" values are each seed's mean over its last ``FINAL_FRAC`` (10 %) of logged iterations,
  then the mean (bar) and s.d. (error bar) over seeds: the same numbers as the claims tables
  (``study.report.claims``), so a figure and its table cannot rank cells differently.
- Radar axes are ratios to the best compared method on that axis (success: v / max v;
  errors and smoothness: min v / v), so the best method reaches the outer ring and
  outward is better; raw values are printed under each axis label.
- Cost table: trainable % and FPS from ``cells``; collection and learning cost are the
  mean seconds per iteration (``collect_s``, ``learn_s``) from ``curves``.
- Every plot has a y-axis label. Rewards are per control step; ``curves`` logs the raw
  terms, and the total is sum_k w_k * term_k (``study.rl.rewards``). Tracking terms (w > 0) are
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
  legends and captions, never "Upper-body moves" or "LAFAN".
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
import argparse
import os
import sys

import pandas as pd

from study import paths
from study.report import claims
from study.report.data import (
    RADAR_AXES, Sweep, context_keys, corpus_note, join_cells, seed_count, find_sweeps, load_sweeps,
)
from study.report.canvas import FigureList, Rendered
from study.report.figures import render


def show(sweeps: dict[str, Sweep], out_dir: str | os.PathLike, kinds: Iterable[str]) -> Rendered:
    """Render ``kinds`` and display them in a notebook; prints what is missing."""
    from IPython.display import Image, Markdown, display

    r = render(sweeps, out_dir, kinds)
    for a in r.artifacts:
        print(f"[{a.sweep}] {a.kind}: {a.caption}")
        display(Markdown(a.table_md) if a.table_md is not None else Image(filename=str(a.paths[0])))
    for s in r.skipped:
        print(f"missing: {s}")
    for s in r.notes:
        print(s)
    return r


def eval_summary(sw: Sweep) -> pd.DataFrame | None:
    """Deployment metrics per context, method and set: mean over seeds (None without eval)."""
    if sw.eval is None:
        return None
    ev = join_cells(sw.eval, sw.cells)
    cols = ["n_clips", *(c for c, *_ in RADAR_AXES)]
    g = ev.groupby([*context_keys(sw.cells), "label", "set"], dropna=False)
    out = g[cols].mean()
    out["seeds"] = g["seed"].nunique()
    return out.reset_index()


def _readme(readme: Path, sweeps: dict[str, Sweep], rendered: Rendered) -> None:
    lines = ["# Results", "", "Rendered by `study figures` from the parquet files beside this page "
             "(done cells only). Regenerate with `make figures`.", ""]
    if not sweeps:
        lines += ["No sweep results here yet.", ""]
    for name, sw in sweeps.items():
        n_done = len(sw.cells)
        seeds = seed_count(sw.curves) if sw.curves is not None else 0
        rev = ", ".join(sorted(set(sw.cells["git_rev"].astype(str)))) if n_done else "-"
        lines += [f"## {name}", "", f"{n_done} of {sw.n_cells} cells done; up to {seeds} seeds per cell; git {rev}.", ""]
        note = corpus_note(sw.cells)
        if note:
            lines += [note, ""]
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
    _place(readme, lines)


INDEX_MARKERS = ("<!-- figures:begin -->", "<!-- figures:end -->")


def _place(readme: Path, lines: list[str]) -> None:
    """Write the figure index to ``readme``: the whole file, or, where the file has the
    ``INDEX_MARKERS``, only between them (headings one level down), the hand-written rest kept."""
    old = readme.read_text() if readme.is_file() else ""
    begin, end = INDEX_MARKERS
    i, j = old.find(begin), old.find(end)
    if i < 0 or j < i:
        readme.write_text("\n".join(lines))
        return
    body = ["#" + l if l.startswith("#") else l for l in lines]
    readme.write_text(old[:i + len(begin)] + "\n" + "\n".join(body).rstrip("\n") + "\n" + old[j:])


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
    out.notes = rendered.notes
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
        if results.is_dir():  # the figure index says so too, rather than listing figures of results now gone
            print(f"README        {figures(results, args.out)[-1]}")
        if args.readme:
            return _fill_readme(args.readme, results, args.block)
        return 1
    out = figures(results, args.out, args.sweep or None)
    for a in out.artifacts:
        print(f"{a.kind:13s} {a.paths[0]}")
    for s in out.skipped:
        print(f"skipped       {s}")
    for s in out.notes:
        print(f"note          {s}")
    print(f"README        {out[-1]}")
    return _fill_readme(args.readme, results, args.block) if args.readme else 0


def _fill_readme(readme, results, block=None) -> int:
    """Write the claims block (study.report.claims) of ``results`` between the ``block`` markers of
    ``readme``; 2 when it has none."""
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
                   help="also write the paper's claims beside the measurements (study.report.claims) between "
                        "the results markers of this file (make figures: README.md)")
    p.add_argument("--block", default=None, metavar="NAME",
                   help="with --readme: fill the results:NAME:begin/end markers instead, the block of a "
                        "second results root (make figures: --results results/gpu --block gpu)")
    p.set_defaults(func=_cli)
