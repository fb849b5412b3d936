"""The README's Performance block, written from measurements only: the benchmark JSON files of
``study bench train`` / ``study bench physics`` (``results/bench``, ``results/gpu/bench``) and the
training attempts of the study's own runs (``<results>/<sweep>/runs/<group>/attempts.jsonl``: every
job that trained a group, with its compile time and time to the first iteration).

``performance_markdown(bench_dirs, results_roots, tables)`` is the block; ``study bench table --readme
FILE [--tables ...]`` (``make figures``: the README's training-step and jobs tables, every table in
``results/gpu/README.md``) writes it between ``<!-- performance:begin -->`` and ``<!-- performance:end -->``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from study.report import claims

MARKERS = ("<!-- performance:begin -->", "<!-- performance:end -->")


class BenchFileError(ValueError):
    """A benchmark or attempts file that cannot be read: the message names the file and the field."""


def _read_json(path: Path) -> dict:
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise BenchFileError(f"{path}: not a readable JSON file ({e})") from None
    if not isinstance(d, dict):
        raise BenchFileError(f"{path}: expected a JSON object, got {type(d).__name__}")
    return d


def _field(d: dict, key: str, path: Path, where: str = ""):
    if key not in d:
        raise BenchFileError(f"{path}: {where}missing field '{key}'")
    return d[key]


def _num(v) -> float | None:
    return None if v is None or not math.isfinite(float(v)) else float(v)


def _k(v) -> str:
    v = _num(v)
    return "-" if v is None else f"{v / 1e3:.1f}k"


def _s(v, fmt="{:.1f}") -> str:
    v = _num(v)
    return "-" if v is None else fmt.format(v)


def bench_rows(bench_dirs) -> tuple[list[dict], list[dict]]:
    """(training rows, physics rows) of every ``*.json`` benchmark file in ``bench_dirs``, each row
    with the file's device, date and name. A file of neither kind (no ``rows``) is an error."""
    train, physics = [], []
    for d in bench_dirs:
        for path in sorted(Path(d).glob("*.json")):
            doc = _read_json(path)
            env = _field(doc, "env", path)
            rows = _field(doc, "rows", path)
            if not isinstance(rows, list):
                raise BenchFileError(f"{path}: field 'rows' is not a list")
            base = {"device": _field(env, "device", path, "env: "), "date": _field(env, "date", path, "env: "),
                    "file": path.as_posix()}
            for i, r in enumerate(rows):
                if "train_env_steps_per_s" in r:
                    for key in ("batch", "physics_control_steps_per_s", "ratio_train_to_physics", "compile_s"):
                        _field(r, key, path, f"rows[{i}]: ")
                    train.append({**base, "robot": doc.get("robot", "-"), "backbone": doc.get("backbone", "-"), **r})
                elif "control_steps_per_s" in r:
                    for key in ("robot", "batch", "compile_s"):
                        _field(r, key, path, f"rows[{i}]: ")
                    physics.append({**base, **r})
                else:
                    raise BenchFileError(f"{path}: rows[{i}] has neither 'train_env_steps_per_s' (study bench train) "
                                         f"nor 'control_steps_per_s' (study bench physics)")
    return train, physics


def attempt_rows(results_roots) -> list[dict]:
    """One row per training attempt of every sweep run under ``results_roots``: the sweep, group,
    device (attempts written before it was recorded: "-"), environments, iterations, env-steps/s
    after the first iteration, compile seconds and seconds to the first iteration."""
    out = []
    for root in results_roots:
        for att in sorted(Path(root).glob("*/runs/*/attempts.jsonl")):
            run, gj = att.parent, att.parent / "group.json"
            if not gj.is_file():
                raise BenchFileError(f"{att}: its run folder has no group.json (the group's members and sizes)")
            members = _field(_read_json(gj), "members", gj)
            per = [int(_field(m, "num_envs", gj, "members: ")) for m in members]  # envs of each member
            envs = sum(per)
            steps = sum(e * int(_field(m.get("ppo", {}), "num_steps", gj, "members: ppo: "))
                        for e, m in zip(per, members))  # env-steps of one iteration
            for n, line in enumerate(att.read_text().splitlines(), 1):
                if not line.strip():
                    continue
                try:
                    a = json.loads(line)
                except json.JSONDecodeError as e:
                    raise BenchFileError(f"{att}: line {n} is not JSON ({e})") from None
                for key in ("from", "to", "wall_s", "compile_s"):
                    _field(a, key, att, f"line {n}: ")
                startup = _num(a.get("startup_s"))
                train_s = float(a["wall_s"]) - (startup or 0.0)
                its = int(a["to"]) - int(a["from"])
                # the first iteration is inside startup_s, so the rate counts the iterations after it
                rate = (its - 1) * steps / train_s if startup is not None and its > 1 and train_s > 0 else None
                out.append({"sweep": att.parents[2].name, "group": run.name, "device": a.get("device", "-"),
                            "envs": envs, "members": len(members), "from": int(a["from"]), "to": int(a["to"]),
                            "env_steps_per_s": rate, "compile_s": _num(a["compile_s"]), "startup_s": startup,
                            "wall_s": float(a["wall_s"]), "root": Path(root).as_posix()})
    return out


TABLES = ("train", "physics", "jobs")


def performance_markdown(bench_dirs, results_roots, tables=TABLES) -> str:
    """The Performance block: of ``tables``, the training-step benchmarks (with their profile shares),
    the raw-physics benchmarks, then the study's training jobs."""
    bad = [t for t in tables if t not in TABLES]
    if bad:
        raise ValueError(f"unknown table(s) {bad}; valid: {', '.join(TABLES)}")
    train, physics = bench_rows(bench_dirs)
    train, physics = (train if "train" in tables else []), (physics if "physics" in tables else [])
    attempts = attempt_rows(results_roots) if "jobs" in tables else []
    lines = ["Written by `study bench table` (`make figures`) from the files named; nothing here is typed by hand.",
             ""]
    if train:
        lines += ["Training step (`study bench train`: the whole PPO iteration against raw MJX physics of the same "
                  "robot and batch, measured in one run):", "",
                  "| device | date | robot | envs | window | resets | env-steps/s | raw physics | ratio | compile (s) "
                  "| peak GiB | file |", "|---|---|---|---:|---|---|---:|---:|---:|---:|---:|---|"]
        for r in train:
            lines.append(f"| {r['device']} | {r['date']} | {r['robot']} {r['backbone']} | {r['batch']} | "
                         f"{r.get('obs', 'paper')} | {r.get('resets', 'step')} | {_k(r['train_env_steps_per_s'])} | "
                         f"{_k(r['physics_control_steps_per_s'])} | {_s(r['ratio_train_to_physics'], '{:.2f}')} | "
                         f"{_s(r['compile_s'])} | {_s(r.get('peak_gib'))} | `{r['file']}` |")
        prof = [r for r in train if isinstance(r.get("profile"), dict)]
        if prof:
            lines += ["", "Where an iteration's time goes (`--profile`: differences of compiled programs):", "",
                      "| device | robot | envs | physics | obs, reference, reward | policy forward | PPO update | rest |",
                      "|---|---|---:|---:|---:|---:|---:|---:|"]
            for r in prof:
                sh = r["profile"].get("shares", {})
                pct = lambda v: _s(None if v is None else 100 * v, "{:.0f} %")  # noqa: E731
                lines.append(f"| {r['device']} | {r['robot']} | {r['batch']} | {pct(sh.get('physics'))} | "
                             f"{pct(sh.get('obs_ref_reward'))} | {pct(sh.get('policy_forward'))} | "
                             f"{pct(sh.get('ppo_update'))} | {pct(r['profile'].get('rest_share'))} |")
        lines.append("")
    if physics:
        lines += ["Raw physics (`study bench physics`: `mjx.step` at the control rate, 4 substeps a step):", "",
                  "| device | date | robot | envs | contacts | control steps/s | compile (s) | file |",
                  "|---|---|---|---:|---|---:|---:|---|"]
        for r in physics:
            lines.append(f"| {r['device']} | {r['date']} | {r['robot']} | {r['batch']} | {r.get('contacts', '-')} | "
                         f"{_k(r['control_steps_per_s'])} | {_s(r['compile_s'])} | `{r['file']}` |")
        lines.append("")
    if attempts:
        lines += ["The study's training jobs (each attempt of a group, from its `attempts.jsonl`; env-steps/s after "
                  "the first iteration; a compile of a few seconds is one the compilation cache a previous job "
                  "returned served):", "",
                  "| results | sweep | group | device | envs | iterations | env-steps/s | compile (s) | "
                  "first iteration at (s) |", "|---|---|---|---|---:|---|---:|---:|---:|"]
        for a in attempts:
            lines.append(f"| `{a['root']}` | {a['sweep']} | {a['group']} | {a['device']} | {a['envs']} | "
                         f"{a['from']} -> {a['to']} | {_k(a['env_steps_per_s'])} | {_s(a['compile_s'])} | "
                         f"{_s(a['startup_s'])} |")
        lines.append("")
    if not (train or physics or attempts):
        lines += ["No benchmark file or training attempt found yet.", ""]
    return "\n".join(lines)


def update_readme(readme, body: str) -> bool:
    """Replace the text between the README's performance markers with ``body``; False when absent."""
    return claims.replace_between(readme, *MARKERS, body)
