"""The sweep driver: skip done cells, resume running ones, run the rest group by group under a
time budget (inline, local or Slurm executor), backfill evaluation, and write the parquet rows."""

from __future__ import annotations

from pathlib import Path
from typing import Any
import dataclasses
import json
import math
import subprocess
import time

import jax
import numpy as np

from study import files, logs
from study.evaluation import sets as eval_sets
from study.policy import peft
from study.rl import checkpoint, policy_file, train
from study.schema import CURVE_COLUMNS
from study.sweep.job import progress_bar, run_group_job
from study.sweep.plan import CellPlan, GroupPlan, Plan, PretrainPlan, canonical, short_hash, group_plan, group_cells
from study.sweep.spec import (
    DEFAULT_STARTUP_S, EXECUTORS, EXIT_FAILED, EXIT_INCOMPLETE, EXIT_OK, RECORD_KEYS, SweepError,
)
from study.sweep.store import (
    UNKNOWN_CORPUS, ResultStore, read_attempts, log_event, read_curves, read_json, git_rev,
)

log = logs.module_logger("study.sweep", "sweep")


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
           "corpus": _corpus(result), "git_rev": rev, "config_json": canonical(_cell_config(plan, c, group_id))}
    if result is not None and result.get("params"):
        p = result["params"][member_idx[0]]
        row.update(trainable_params=p["trainable"], total_params=p["total"], trainable_pct=p["pct"],
                   gpus_used=result.get("gpus_used"), compile_s=result.get("compile_s"), wall_s=result.get("wall_s"))
    if curves:
        fps = [x["fps"] for x in curves if x["iteration"] > 1] or [x["fps"] for x in curves]
        row["fps"] = float(np.median(fps))
    return row


def _corpus(result) -> str:
    """The cells row's ``corpus``: the digest of the clips its group trained on (the job's result);
    "unknown" for a finished training whose result predates the record; "" before training reports."""
    if result is not None and result.get("corpus"):
        return str(result["corpus"])
    return UNKNOWN_CORPUS if result is not None and result.get("finished") else ""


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
            "members": members, "members_key": short_hash(members, 16), "ckpt_every": plan.ckpt_every,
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


def _ckpt_mb(gp: GroupPlan) -> float:
    """Upper estimate (MB) of a group's learner checkpoint: per run its trainable arrays as allocated
    (a LoRA's at max_rank, not its masked rank) and their two Adam moments, plus the environment
    state up to ``train.ENV_STATE_MAX_MB``."""
    m = gp.members[0]
    skel = policy_file.skeleton(m)
    trainable = peft.partition(skel["net"], m.peft_spec)[0]
    n = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(trainable)) + skel["log_std"].size * 4
    return len(gp.members) * 3 * n / 1e6 + train.ENV_STATE_MAX_MB


def _iteration_env_steps(gp: GroupPlan) -> int:
    """Environment steps one iteration of a group's program takes, all its runs together."""
    m = gp.members[0]
    return len(gp.members) * m.total_envs * m.ppo.num_steps


def _program_rate(gp: GroupPlan) -> float | None:
    """env-steps/s of a group's program over its last attempt (median iteration time, all its runs)."""
    rows = read_curves(gp.run_dir)
    att = read_attempts(gp.run_dir)
    start = att[-1]["from"] if att else 0
    its = [r["iter_s"] for r in rows if r.get("member") == 0 and r["iteration"] > start and r.get("iter_s")]
    if not its:
        return None
    return _iteration_env_steps(gp) / float(np.median(its))


def _read_rates(path: Path | None) -> tuple[list[float], list[float]]:
    """The program rates (env-steps/s) and startups (s) in a rate file; none when it is absent."""
    if path is None or not Path(path).exists():
        return [], []
    rates, startups = [], []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError as e:
            raise SweepError(f"{path}: line {n}: not JSON: {e}") from None
        for key, out in (("env_steps_per_s", rates), ("startup_s", startups)):
            v = row.get(key) if isinstance(row, dict) else None
            try:
                if v is not None:
                    out.append(float(v))
            except (ValueError, TypeError) as e:
                raise SweepError(f"{path}: line {n}: field {key}: {e!r}") from None
    return rates, startups


def _missing_sources(plan: Plan, retry_failed: bool) -> list:
    """The pretraining runs whose source file is absent and that a selected cell this run would train needs."""
    status = ResultStore(plan.folder).status()
    ended = ("done",) if retry_failed else ("done", "failed", "diverged")
    keys = sorted({c.pretrain for c in plan.selected
                   if c.pretrain and status.get(c.cell_id, {}).get("status") not in ended})
    return [plan.pretrains[k] for k in keys if not plan.pretrains[k].ckpt.exists()]


def run(plan: Plan, *, retry_failed: bool = False, time_budget: float | None = None, executor: str = "inline",
        use_wandb: bool = False, wandb_project: str = "any2any", progress: bool = True, prune: bool = False,
        evaluate: bool = True, pretrain: bool = True, max_unfinished_mb: float | None = None,
        rate_file: Path | None = None, train_cells: bool = True) -> int:
    """Run (or continue) a sweep. Returns 0 when every selected cell is done, 1 when some failed,
    3 when stopped by the time budget with work left (run again to continue). ``pretrain=False``
    stops with a SweepError, before anything runs, if a source the cells need is not present
    (a GPU slice step after an unfinished source step must not start a second source).
    ``max_unfinished_mb`` (with a time budget): a group whose learner checkpoint would be larger is
    not started when, at the fastest program rate seen in this run, it could not finish in the time
    left (a GPU call returns 64 MiB: such a group stopped at the budget would come back without it).
    ``train_cells=False`` (``--eval-only``): only the evaluation backfill of done cells runs; no cell
    or source is trained (what is not done is left as it is, exit 3), so results a GPU wrote can be
    evaluated on a CPU without a CPU starting their unfinished runs.
    ``rate_file``: a JSON-lines file of those rates and the groups' startup times, shared by the
    sweeps of one GPU call (read at the start, a line appended per group), so a later step's first
    group has an estimate too."""
    if executor not in EXECUTORS:
        raise SweepError(f"--executor {executor!r}; valid: {', '.join(EXECUTORS)}")
    t0 = time.time()
    deadline = None if time_budget is None else t0 + float(time_budget)
    folder = plan.folder
    if not pretrain:
        missing = _missing_sources(plan, retry_failed)
        if missing:
            raise SweepError(f"{plan.sweep.path}: source(s) not present and pretraining is off (--no-pretrain): "
                             + "; ".join(f"{p.key} at {p.ckpt}" for p in missing)
                             + " (train them first: sweeps/sources.toml at this scale exports them there)")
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
    log_event(folder, "sweep_start", scale=plan.scale, executor=executor, cells=len(plan.selected),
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
        log_event(folder, "skip", cell_id=c.cell_id, status=st)
    n_failed_prev = sum(1 for _, st in skipped if st in ("failed", "diverged"))
    if skipped:
        log.info("skipping %d cell(s) already done%s", sum(1 for _, s in skipped if s == "done"),
                 f" and {n_failed_prev} failed (rerun them with --retry-failed)" if n_failed_prev else "")

    # evaluation backfill: done cells without eval rows
    do_eval = evaluate and plan.eval.get("enabled", True)
    if not do_eval:
        log.info("evaluation off (%s)", "--no-eval" if not evaluate else "[eval] enabled = false")
    have_eval = _current_evals(plan, store) if do_eval else set()
    eval_seeds = plan.eval.get("seeds")

    def eval_members(gp: GroupPlan) -> list[int]:
        if not do_eval:
            return []
        out = []
        for c, idx in zip(gp.cells, gp.member_index):
            out += [k for s, k in zip(c.seeds, idx) if eval_seeds is None or s in eval_seeds]
        return out

    backfill = [c for c, st in skipped if st == "done" and do_eval
                and any((c.cell_id, s) not in have_eval for s in c.seeds if eval_seeds is None or s in eval_seeds)]

    # groups: keep the grouping of cells already started (their run folders hold checkpoints)
    run_root = folder / "runs"
    running_groups: dict[str, list[CellPlan]] = {}
    for c in todo:
        row = status.get(c.cell_id)
        if row is not None and row["status"] == "running" and row["group_id"]:
            running_groups.setdefault(row["group_id"], []).append(c)
    groups, placed = [], set()
    for gid, cs in running_groups.items():
        gp = group_plan(cs, run_root)
        if gp.group_id == gid:
            groups.append(gp)
            placed |= {c.cell_id for c in cs}
    groups += group_cells([c for c in todo if c.cell_id not in placed], plan.max_group, run_root)
    groups.sort(key=lambda g: min(c.index for c in g.cells))
    untrained = 0
    if not train_cells and groups:
        untrained = sum(len(g.cells) for g in groups)
        log.info("--eval-only: %d cell(s) not done are left untrained (%s)", untrained,
                 ", ".join(g.group_id for g in groups))
        log_event(folder, "eval_only", untrained=untrained)
        groups = []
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
            log_event(folder, "pretrain_reuse", key=key, ckpt=str(pre.ckpt))
        else:
            pre_jobs.append(pre)
    n_cells = sum(len(g.cells) for g in groups)
    log.info("sweep %s (scale %s): %d cell(s) to run in %d group(s)%s; %d pretraining run(s); executor %s",
             plan.name, plan.scale, n_cells, len(groups), f" ({len(skipped)} skipped)" if skipped else "",
             len(pre_jobs), executor)
    runner = _Runner(executor, plan)
    outer = progress_bar(n_cells, f"sweep {plan.name}", position=0, disable=not progress or not n_cells, unit="cell")
    failed_now: list[str] = []
    incomplete = False  # stopped with work left (time budget, an unfinished source)
    # env-steps/s of the programs run so far (max_unfinished_mb's estimate) and their startups (s)
    rates, startup_obs = _read_rates(rate_file)
    pre_state: dict[str, str] = {}  # key -> "done" | "failed: ..." | "incomplete"

    def remaining():
        return None if deadline is None else deadline - time.time()

    def startup_estimate(run_dir: Path) -> float:
        """This run folder's last startup, else the slowest seen in this invocation or the rate file, else 60 s."""
        past = [a.get("startup_s") for a in read_attempts(run_dir) if a.get("startup_s")]
        return past[-1] if past else max(startup_obs, default=DEFAULT_STARTUP_S)

    def can_start(run_dir: Path) -> bool:
        """Start only what can reach its first iteration in the time left (``startup_estimate``)."""
        r = remaining()
        return r is None or r > startup_estimate(run_dir)

    def too_big_to_stop(gp: GroupPlan) -> str | None:
        """Why a group may not start: its checkpoint over max_unfinished_mb and no time to finish."""
        r = remaining()
        if max_unfinished_mb is None or r is None or not rates:
            return None
        mb = _ckpt_mb(gp)
        if mb <= max_unfinished_mb:
            return None
        ck = checkpoint.latest(gp.run_dir)
        left = gp.members[0].iterations - (checkpoint.iteration_of(ck) if ck is not None else 0)
        need = startup_estimate(gp.run_dir) + left * _iteration_env_steps(gp) / max(rates)
        if need <= r:
            return None
        return (f"its checkpoint (about {mb:.0f} MB, over --max-unfinished-mb {max_unfinished_mb:g}) would not "
                f"come back if the budget stopped it, and its {left} iterations need about {need:.0f} s at "
                f"{max(rates):,.0f} env-steps/s ({r:.0f} s left)")

    # payload queue: pretrains first, then groups in order (a group waits for its pretrains)
    queue: list[tuple[str, Any]] = [("pretrain", p) for p in pre_jobs] + [("group", g) for g in groups]
    inflight: list[tuple[str, Any, Any]] = []
    pos = 1 if executor == "inline" else 0

    def launch(kind, item):
        if kind == "pretrain":
            gp = group_plan([CellPlan(cell_id=f"pretrain-{item.robot}-{item.backbone}", index=-1, record={},
                                            cell=item.cell, seeds=(item.cell.seed,), settings={}, pretrain=None)],
                                  None)
            gp = dataclasses.replace(gp, run_dir=item.run_dir)
            log.info("pretraining %s (%d iterations, %d envs) in %s -> %s", item.key, item.cell.iterations,
                     item.cell.total_envs, item.run_dir, item.ckpt)
            log_event(folder, "pretrain_start", key=item.key, run_dir=str(item.run_dir))
            payload = _job_payload(plan, gp, time_budget_s=remaining(), progress=progress, wandb_cfg=None,
                                   eval_members=[], copy_policy_to=str(item.ckpt), label=f"pretrain {item.key}",
                                   position=pos)
        else:
            rows = []
            for c in item.cells:
                prev = status.get(c.cell_id, {})
                reason = "resuming from the last checkpoint" if prev.get("status") == "running" else "started"
                rows.append(_cell_row(plan, c, item.group_id, "running", reason, rev))
                files.write_text(item.run_dir / f"{c.cell_id}.json",
                                   json.dumps(_cell_config(plan, c, item.group_id), indent=1))
            files.write_text(item.run_dir / "group.json", json.dumps(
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
        _ingest(plan, store, item, res, rev, failed_now)
        rate = _program_rate(item) if max_unfinished_mb is not None else None
        if rate:
            rates.append(rate)
        if rate_file is not None and (rate or res.get("startup_s")):
            files.append_line(rate_file, json.dumps({"sweep": plan.name, "group_id": item.group_id,
                                                     "runs": len(item.members), "env_steps_per_s": rate,
                                                     "startup_s": res.get("startup_s")}))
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
                    log_event(folder, "budget_stop", item=name)
                    continue
                why = too_big_to_stop(item) if kind == "group" else None
                if why:
                    incomplete = True
                    log.info("time budget: not starting %s: %s", item.group_id, why)
                    log_event(folder, "budget_stop", item=item.group_id, reason=why)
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
    log_event(folder, "sweep_end", failed=len(failed_now), incomplete=incomplete or bool(untrained),
              wall_s=round(time.time() - t0, 2))
    final = store.status()
    done = sum(1 for c in plan.selected if final.get(c.cell_id, {}).get("status") == "done")
    why = (f", {untrained} left untrained (--eval-only)" if untrained else "") + \
        (", stopped by the time budget (run again to continue)" if incomplete else "")
    log.info("sweep %s: %d/%d cell(s) done, %d failed%s; results in %s (%.0f s)", plan.name, done,
             len(plan.selected), n_failed, why, folder, time.time() - t0)
    if incomplete or untrained:
        return EXIT_INCOMPLETE
    return EXIT_FAILED if n_failed else EXIT_OK


def _check_ckpt(pre: PretrainPlan) -> None:
    """A present source checkpoint must be of this task version and the network the grid asks for
    (the pretraining cell's net as a whole, the shapes and the robot)."""
    why = policy_file.source_mismatch(checkpoint.header(pre.ckpt)[0], pre.cell.to_dict(),
                                      ("target", "net", *policy_file.SHAPE_FIELDS))
    if why is not None:
        raise SweepError(f"{pre.ckpt}: {why}: move it away to pretrain again, or give [pretrain] ckpt another "
                         "path (e.g. with {scale})")


def _ingest(plan: Plan, store: ResultStore, gp: GroupPlan, res: dict, rev: str, failed_now: list) -> None:
    """Turn a group's result into parquet rows (cells, curves, eval) and write them."""
    ids = [c.cell_id for c in gp.cells]
    if res.get("error"):
        reason = res["error"].splitlines()[0][:500]
        rows = [_cell_row(plan, c, gp.group_id, "failed", reason, rev) for c in gp.cells]
        store.update(rows, replace_ids=ids)
        failed_now += ids
        log.error("group %s failed: %s", gp.group_id, reason)
        return
    curves = read_curves(gp.run_dir)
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
            notes = [res.get("device_note", ""), res.get("eval_note", "")]
            errs = res.get("eval_errors", {})
            if any(str(k) in errs for k in idx):
                notes.append("evaluation failed: " + "; ".join(errs[str(k)] for k in idx if str(k) in errs))
            reason = "; ".join(x for x in [reason] + notes if x)[:1000]
        for seed, k in zip(c.seeds, idx):
            for r in res.get("eval", {}).get(str(k), []):
                eval_rows.append({"sweep": plan.name, "cell_id": c.cell_id, "seed": seed, **r})
        if status == "done" and c.export is not None:
            files.copy(gp.run_dir / f"policy_{idx[0]}{checkpoint.SUFFIX}", c.export)
            log.info("cell %s: policy (seed %d) exported to %s", c.cell_id, c.seeds[0], c.export)
            log_event(plan.folder, "export", cell_id=c.cell_id, seed=c.seeds[0], path=str(c.export))
        row = _cell_row(plan, c, gp.group_id, status, reason, rev, res, idx, mine)
        cell_rows.append(row)
        log.info("cell %s: %s%s", c.cell_id, status, f" ({reason})" if reason else "")
    store.update(cell_rows, curve_rows, eval_rows if finished else None, replace_ids=ids)
    log_event(plan.folder, "group_written", group_id=gp.group_id, cells=ids, finished=finished,
           eval_rows=len(eval_rows))


def _current_evals(plan: Plan, store) -> set[tuple[str, int]]:
    """(cell_id, seed) pairs whose evaluation rows were made with the plan's [eval] settings (sets,
    windows, max_clips); the others are logged with the reason and evaluated again."""
    out = set()
    for key, rows in store.eval_rows().items():
        why = eval_sets.rows_match_eval(rows, plan.eval)
        if why is None:
            out.add(key)
        else:
            log.info("cell %s seed %d: its evaluation was made with other [eval] settings (%s); evaluating again",
                     key[0], key[1], why)
    return out


def _backfill_eval(plan, store, cells, status, runner, progress, eval_members, remaining) -> None:
    """Evaluate done cells that have no eval rows (e.g. trained before study.evaluation.evaluate existed)."""
    by_group: dict[str, list[CellPlan]] = {}
    for c in cells:
        by_group.setdefault(status[c.cell_id]["group_id"], []).append(c)
    for gid, cs in by_group.items():
        run_dir = plan.folder / "runs" / gid
        meta = read_json(run_dir / "group.json")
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
        payload["members_key"] = short_hash([m.to_dict() for m in members], 16)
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
