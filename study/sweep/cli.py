"""``study sweep run|show|progress FILE --scale S`` (and ``python -m study.sweep``): run a plan, print
its cells and groups with their status, or evaluate its runs between calls (``study.sweep.progress``)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence
import argparse
import functools
import os
import sys

from study import paths
from study.sweep.driver import run
from study.sweep import progress
from study.sweep.plan import GroupPlan, Plan, expand, group_cells, load
from study.sweep.spec import EXECUTORS, SweepError
from study.sweep.store import ResultStore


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


def _one_line_errors(cmd):
    """A sweep command that a SweepError ends with one line and exit 2 (``study --debug``: the traceback)."""
    @functools.wraps(cmd)
    def wrapped(args) -> int:
        try:
            return cmd(args)
        except SweepError as e:
            if getattr(args, "debug", False):
                raise
            print(f"error: {e}", file=sys.stderr)
            return 2
    return wrapped


def _plan(args) -> Plan:
    return expand(load(args.file), args.scale, args.results, args.only or ())


@_one_line_errors
def _cmd_run(args) -> int:
    if args.eval_only and args.no_eval:
        raise SweepError("--eval-only with --no-eval: nothing would run")
    return run(_plan(args), retry_failed=args.retry_failed, time_budget=args.time_budget, executor=args.executor,
               use_wandb=args.wandb, wandb_project=args.wandb_project, progress=not args.no_progress,
               prune=args.prune, evaluate=not args.no_eval, pretrain=not args.no_pretrain,
               max_unfinished_mb=args.max_unfinished_mb, rate_file=args.rate_file, train_cells=not args.eval_only)


@_one_line_errors
def _cmd_progress(args) -> int:
    plan = _plan(args)
    n = progress.record(plan)
    print(f"{plan.folder / 'progress.parquet'}: {n} row(s) added")
    return 0


@_one_line_errors
def _cmd_show(args) -> int:
    print(describe(_plan(args)))
    return 0


def register_cli(subparsers) -> None:
    """``study sweep run|show|progress FILE --scale ...``."""
    p = subparsers.add_parser("sweep", help="run or show a sweep grid (sweeps/*.toml)")
    sp = p.add_subparsers(dest="sweep_command", metavar="{run,show,progress}")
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
    r.add_argument("--eval-only", action="store_true",
                   help="evaluate the done cells that lack held-out results and train nothing (exit 3 if cells "
                        "are not done): for results a GPU wrote, on a CPU")
    r.add_argument("--no-pretrain", action="store_true",
                   help="stop (one line, nothing run) if a source the cells need is not present, instead of pretraining it")
    r.add_argument("--max-unfinished-mb", type=float, default=None, metavar="MB",
                   help="with --time-budget: do not start a group whose learner checkpoint is over MB unless it "
                        "can finish in the time left (at the fastest program rate seen in this run)")
    r.add_argument("--rate-file", type=Path, default=None, metavar="FILE",
                   help="JSON lines of program rates shared by the sweeps of one call: --max-unfinished-mb reads "
                        "the rates seen by earlier sweeps from it, and each group adds its own")
    r.add_argument("--prune", action="store_true", help="delete result rows of cells that are not in the grid")
    r.set_defaults(func=_cmd_run)
    s = sp.add_parser("show", parents=[common], help="print the expanded cells and groups")
    s.set_defaults(func=_cmd_show)
    g = sp.add_parser("progress", parents=[common],
                      help="evaluate running and done runs at their policy files' iterations (progress.parquet)")
    g.set_defaults(func=_cmd_progress)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def main(argv: list[str] | None = None) -> int:
    """``python -m study.sweep run|show|progress ...`` (the same commands as ``study sweep``)."""
    parser = argparse.ArgumentParser(prog="study")
    sub = parser.add_subparsers(dest="command")
    register_cli(sub)
    args = parser.parse_args(["sweep"] + list(sys.argv[1:] if argv is None else argv))
    return int(args.func(args) or 0)
