"""Held-out metrics of a sweep's runs at the iterations their policy files were written: the
progress table (``<sweep>/progress.parquet``, ``study.schema.PROGRESS_COLUMNS``), success against
env-steps and training time for runs that stop at a time budget and resume in a later call.

``study sweep progress FILE --scale S`` evaluates, with the sweep's ``[eval]`` settings, each
selected run whose policy file holds an iteration the table lacks, and adds its rows. A done run's
eval rows (``eval.parquet``, the same policy) are copied instead of evaluated again."""

from __future__ import annotations

from collections.abc import Callable

from study.evaluation import evaluate
from study.rl import checkpoint
from study.sweep.plan import Plan
from study.sweep.spec import SweepError
from study.sweep.store import ResultStore, read_attempts, read_curves, read_json


def train_seconds(attempts: list[dict], iteration: int) -> tuple[float, int]:
    """(wall seconds of the attempts that ended at or before ``iteration``, devices they used: the
    largest count, 0 for the CPU). Each attempt's wall time includes its compile."""
    done = [a for a in attempts if int(a["to"]) <= iteration]
    return float(sum(a["wall_s"] for a in done)), max((int(a.get("gpus_used") or 0) for a in done), default=0)


def _env_steps(curves: list[dict], member: int, iteration: int) -> float:
    for r in curves:
        if r["member"] == member and int(r["iteration"]) == iteration:
            return float(r["env_steps"])
    raise SweepError(f"curves.jsonl has no row for member {member} at iteration {iteration}")


def record(plan: Plan, log: Callable[[str], None] = print) -> int:
    """Evaluate the selected runs' policy files at iterations not in the progress table yet and add
    their rows; returns the number of rows added."""
    store = ResultStore(plan.folder)
    status = store.status()
    have = store.progress_keys()
    ev = store.frames["eval"]
    kwargs = {k: v for k, v in plan.eval.items() if k not in ("sets", "seeds", "enabled")}
    sets = tuple(plan.eval.get("sets", evaluate.SETS))
    eval_seeds = plan.eval.get("seeds")
    added = 0
    for c in plan.selected:
        row = status.get(c.cell_id)
        if row is None or row["status"] not in ("running", "done"):
            log(f"{c.cell_id}: {row['status'] if row is not None else 'not started'}, nothing to evaluate")
            continue
        run_dir = plan.folder / "runs" / row["group_id"]
        meta = read_json(run_dir / "group.json")
        if meta is None:
            raise SweepError(f"{run_dir / 'group.json'}: missing (cell {c.cell_id} is {row['status']})")
        index = dict(zip(meta["cells"], meta["member_index"]))[c.cell_id]
        attempts, curves = read_attempts(run_dir), read_curves(run_dir)
        for seed, k in zip(c.seeds, index):
            if eval_seeds is not None and seed not in eval_seeds:
                continue
            policy = run_dir / f"policy_{k}{checkpoint.SUFFIX}"
            if not policy.exists():
                log(f"{c.cell_id} seed {seed}: no {policy.name} in {run_dir}")
                continue
            iteration = checkpoint.header(policy)[1]
            if (c.cell_id, seed, iteration) in have:
                continue
            train_s, gpus = train_seconds(attempts, iteration)
            base = {"sweep": plan.name, "cell_id": c.cell_id, "seed": seed, "iteration": iteration,
                    "env_steps": _env_steps(curves, k, iteration), "train_s": train_s, "gpus_used": gpus}
            done = ev[(ev["cell_id"] == c.cell_id) & (ev["seed"] == seed)]
            if row["status"] == "done" and len(done) and iteration == int(row["iterations"]):
                rows = done.to_dict("records")
                how = "copied from eval.parquet"
            else:
                rows = evaluate.evaluate_policy(str(policy), sets=sets, **kwargs)
                how = "evaluated"
            store.add_progress([{**r, **base} for r in rows])
            added += len(rows)
            log(f"{c.cell_id} seed {seed} at iteration {iteration} ({base['env_steps'] / 1e6:.1f}M env-steps, "
                f"{train_s / 60:.1f} min of training): {how}; "
                + ", ".join(f"{r['set']} window success {100 * r['window_success_rate']:.0f} %" for r in rows))
    return added
