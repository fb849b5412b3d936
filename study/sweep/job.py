"""One group's job: build (or reuse) its compiled program, train with checkpoints and a lock, then
evaluate its members on the held-out sets; runs in this process or a submitit worker."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence
import dataclasses
import json
import os
import socket
import sys
import time
import traceback

import numpy as np

from study import files, logs
from study.evaluation import evaluate, sets as eval_sets
from study.policy import peft
from study.rl import checkpoint, devices as devices_mod, metrics, policy_file, train
from study.schema import EVAL_METRIC_COLUMNS
from study.sweep.store import read_attempts, log_event, read_json

log = logs.module_logger("study.sweep", "sweep")


_GROUP_CACHE: dict[tuple, tuple[train.Group, str]] = {}  # static key -> (group, digest of its clips)


def _regroup(template: train.Group, cells: Sequence[train.Cell]) -> train.Group:
    """A built group's program for other cells of the same static key and count (what make_group
    computes per cell: masks, clip weights, keys, PPO numbers, alignment maps)."""
    return dataclasses.replace(template, cells=tuple(cells), **train.group_data(cells, template.program))


def build_group(members: Sequence[train.Cell], devices=None) -> train.Group:
    """make_group (plus sharding over several devices), reusing this process's compiled program
    for a group of the same static key, size and devices."""
    return build_group_corpus(members, devices)[0]


def build_group_corpus(members: Sequence[train.Cell], devices=None) -> tuple[train.Group, str]:
    """``build_group`` and the digest (``corpus.digest``) of the clips the group trains on: the
    target's training clips are loaded once, as make_train would (``train.training_clips``), and
    handed to make_group, so the digest is of the very clips in its bank."""
    members = tuple(members)
    devices = list(devices) if devices is not None else None
    key = (members[0].static_key(), len(members), tuple(str(d) for d in devices or ()))
    if key in _GROUP_CACHE:
        g, digest = _GROUP_CACHE[key]
        return _regroup(g, members), digest
    motions, digest = train.training_clips(members[0])
    g = train.make_group(members, motions=motions)
    if devices is not None and len(devices) > 1:
        g = devices_mod.shard_group(g, devices)
    while len(_GROUP_CACHE) >= 4:
        _GROUP_CACHE.pop(next(iter(_GROUP_CACHE)))
    _GROUP_CACHE[key] = (g, digest)
    return g, digest


def _check_corpus(run_dir: Path, digest: str) -> None:
    """A run resumed on other clips than its earlier attempts trained on would mix corpora: refused."""
    attempts = read_attempts(run_dir)
    seen = {a["corpus"] for a in attempts if a.get("corpus")}
    if any(not a.get("corpus") for a in attempts):
        log.warning("%s: %d earlier attempt(s) predate the corpus record (their clips are not known); this one "
                    "trains on corpus %s", run_dir, sum(1 for a in attempts if not a.get("corpus")), digest)
    if seen - {digest}:
        raise RuntimeError(f"{run_dir}: its earlier attempts trained on corpus {', '.join(sorted(seen))}, the clips "
                           f"now are corpus {digest} (clips added, removed or rebuilt since): move {run_dir} away "
                           "to train it again on these clips")


def _params(program: train.Program, cell: train.Cell) -> dict:
    """Trainable/total parameters of one cell as train.make_train counts them (log_std included)."""
    c = peft.count_params(program.net_spec, cell.peft_spec)
    t_dim = program.net_spec.action_dim
    trainable, total = c["trainable"] + t_dim, c["total"] + t_dim
    return {"trainable": int(trainable), "total": int(total), "pct": 100.0 * trainable / total}


def progress_bar(total, desc, position=0, initial=0, disable=False, unit="it"):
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
            log_event(folder, "wandb_error", error=f"{type(e).__name__}: {e}")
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
        log_event(folder, "group_busy", group_id=job["group_id"])
        return {"finished": False, "interrupted": msg}
    try:
        members = [train.Cell.from_dict(d) for d in job["members"]]
        res_path = run_dir / "result.json"
        result = read_json(res_path)
        if result is not None and result.get("members_key") != job["members_key"]:
            raise RuntimeError(f"{res_path} belongs to other runs than this group's; move {run_dir} away")
        if result is None or not result.get("finished"):
            if job.get("mode") == "eval":
                return {"error": f"no finished training in {run_dir} to evaluate"}
            result = _train_job(job, members, run_dir, folder, t_job)
            if not result.get("finished"):
                return result
        if job.get("copy_policy_to"):
            files.copy(run_dir / result["policies"][0], Path(job["copy_policy_to"]))
            log_event(folder, "pretrain_saved", ckpt=job["copy_policy_to"], group_id=job["group_id"])
        if job.get("eval") is not None:
            result = _eval_job(job, result, run_dir, folder, t_job)
        return result
    except Exception as e:
        tb = traceback.format_exc()
        log.error("group %s failed: %s\n%s", job["group_id"], e, tb)
        log_event(folder, "group_error", group_id=job["group_id"], error=f"{type(e).__name__}: {e}")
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
    devices, note = devices_mod.devices_for(members[0])
    if note:
        log.info("group %s: %s", job["group_id"], note)
    log_event(folder, "group_start", group_id=job["group_id"], members=len(members), host=socket.gethostname(),
           devices=len(devices))
    group, corpus_digest = build_group_corpus(members, devices)
    _check_corpus(run_dir, corpus_digest)
    total = max(m.iterations for m in members)
    bars = []  # created at the first iteration, so its rate leaves out building and compiling
    wb = _Wandb(job["wandb"], folder) if job.get("wandb") else None
    first = {}
    budget = job.get("time_budget_s")

    def on_it(it, metrics):
        if not first:
            first["it"] = it - 1
            first["startup_s"] = time.time() - t_job
            bars.append(progress_bar(total, job.get("label", job["group_id"])[:40], position=job.get("position", 0),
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
    for p in out["policies"]:  # the policy files name the corpus they were trained on
        policy_file.set_corpus(p, corpus_digest)
    attempt = {"t": time.time(), "host": socket.gethostname(), "from": first.get("it", out["iteration"]),
               "to": out["iteration"], "finished": bool(out["finished"]), "compile_s": out["compile_s"],
               "wall_s": out["wall_s"], "startup_s": first.get("startup_s"), "gpus_used": len(devices),
               "device": str(devices[0].device_kind),
               "corpus": corpus_digest}
    with open(run_dir / "attempts.jsonl", "a") as f:
        f.write(json.dumps(attempt) + "\n")
    attempts = read_attempts(run_dir)
    params = [_params(group.program, m) for m in members]
    result = {"group_id": job["group_id"], "members_key": job["members_key"], "finished": bool(out["finished"]),
              "iteration": int(out["iteration"]), "status": [int(s) for s in out["status"]],
              "policies": [Path(p).name for p in out["policies"]],
              # what a policy file kept out of git can be checked against later (checkpoint.digest)
              "policy_sha256": [checkpoint.digest(p) for p in out["policies"]], "gpus_used": len(devices),
              "device_note": note, "corpus": corpus_digest, "params": params,
              "compile_s": float(sum(a["compile_s"] for a in attempts)),
              "wall_s": float(sum(a["wall_s"] for a in attempts)), "startup_s": first.get("startup_s"),
              "eval": {}, "eval_note": ""}
    log_event(folder, "group_end" if out["finished"] else "group_stopped", group_id=job["group_id"],
           iteration=out["iteration"], compile_s=out["compile_s"], wall_s=out["wall_s"])
    if wb is not None:
        if out["finished"]:
            for k in range(len(members)):
                wb.summary(k, {"status": int(out["status"][k]), "trainable_pct": params[k]["pct"]})
        wb.finish()
    if out["finished"]:
        files.write_text(run_dir / "result.json", json.dumps(result, indent=1))
    return result


def _eval_job(job: dict, result: dict, run_dir: Path, folder: Path, t_job: float) -> dict:
    ev = job["eval"]
    want = EVAL_METRIC_COLUMNS
    stored = result.get("eval", {})

    def complete(k) -> bool:  # rows written before a column joined the schema, or with other [eval]
        rows = stored.get(str(k))  # settings, are evaluated again
        return bool(rows) and all(c in r for r in rows for c in want) \
            and eval_sets.rows_match_eval(rows, ev) is None

    todo = [k for k in job.get("eval_members", []) if result["status"][k] == 0 and not complete(k)]
    if not todo:
        return result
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
            log_event(folder, "eval_error", group_id=job["group_id"], member=k, error=errors[str(k)])
            continue
        result["eval"][str(k)] = [{c: r.get(c) for c in want} for r in rows]
        log_event(folder, "eval_done", group_id=job["group_id"], member=k, seconds=round(time.time() - t0, 2))
        files.write_text(run_dir / "result.json", json.dumps({**result, "eval_errors": errors}, indent=1))
    result["eval_errors"] = errors
    files.write_text(run_dir / "result.json", json.dumps(result, indent=1))
    return result
