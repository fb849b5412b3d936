"""A sweep's results folder: parquet tables rewritten atomically (``ResultStore``), the event log,
the run folders' attempt and curve logs, and the git revision rows carry."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence
import json
import math
import os
import subprocess
import time

from study import files, logs, paths, schema
from study.schema import CELL_COLUMNS, CELL_OPTIONAL, CURVE_COLUMNS, EVAL_COLUMNS, PROGRESS_COLUMNS
from study.sweep.spec import SweepError

log = logs.module_logger("study.sweep", "sweep")
UNKNOWN_CORPUS = schema.UNKNOWN_CORPUS


def read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None


def log_event(folder: Path, event: str, **kw) -> None:
    """Append one line to <sweep>/events.jsonl (append-only; O_APPEND keeps lines whole across processes)."""
    files.append_line(folder / "events.jsonl",
                      json.dumps({"t": round(time.time(), 3), "pid": os.getpid(), "event": event, **kw}, default=str))


def events(folder) -> list[dict]:
    """The events of a sweep folder (see ``log_event``)."""
    p = Path(folder) / "events.jsonl"
    if not p.exists():
        return []
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()]


def _frame(rows: list[dict], columns: Sequence[str]):
    import pandas as pd

    df = pd.DataFrame(rows, columns=list(columns))
    for c in columns:
        if c in schema.INT_COLUMNS:
            df[c] = pd.array([None if (v is None or (isinstance(v, float) and math.isnan(v))) else int(v)
                              for v in df[c]], dtype="Int64")
        elif c in schema.FLOAT_COLUMNS:
            df[c] = pd.to_numeric(df[c], errors="coerce").astype("float64")
        elif c == "align":
            df[c] = df[c].astype(bool)
        else:
            df[c] = df[c].astype(object).where(df[c].notna(), "")
            df[c] = df[c].astype(str)
    return df


class ResultStore:
    """The parquet files of a sweep, replaced by cell_id (progress: by cell, seed, iteration and set) and
    rewritten atomically."""

    TABLES = {"cells": CELL_COLUMNS, "curves": CURVE_COLUMNS, "eval": EVAL_COLUMNS, "progress": PROGRESS_COLUMNS}

    def __init__(self, folder: Path):
        import pandas as pd

        self.folder = Path(folder)
        self.frames = {}
        for t, cols in self.TABLES.items():
            f = self.folder / f"{t}.parquet"
            if f.exists():
                try:
                    df = pd.read_parquet(f)
                except Exception as e:
                    raise SweepError(f"{f} is unreadable ({type(e).__name__}: {e}); move it away to start over") from e
                optional = CELL_OPTIONAL if t == "cells" else schema.EVAL_OPTIONAL if t in ("eval", "progress") else ()
                missing = [c for c in cols if c not in df.columns and c not in optional]
                if missing:
                    raise SweepError(f"{f}: missing columns {missing} (schema: docs/CONTRACTS.md)")
                lacks = {k: v for k, v in schema.CELL_DEFAULTS.items() if k not in df.columns} if t == "cells" else {}
                if lacks:
                    log.warning("%s predates the %s column%s: its %d cell(s) are read with %s", f, ", ".join(lacks),
                                "s" if len(lacks) > 1 else "", len(df), ", ".join(f"{k}={v!r}" for k, v in lacks.items()))
                    df = schema.fill_cell_defaults(df)
                absent = [c for c in cols if c not in df.columns]  # eval columns added after the table was written
                if absent:
                    df = pd.concat([df, _frame([{}] * len(df), absent).set_axis(df.index)], axis=1)
                self.frames[t] = df[list(cols)]
            else:
                self.frames[t] = _frame([], cols)

    def status(self) -> dict[str, dict]:
        df = self.frames["cells"]
        return {r["cell_id"]: r for r in df.to_dict("records")}

    def eval_rows(self) -> dict[tuple[str, int], list[dict]]:
        """(cell_id, seed) -> its evaluation rows (one per set)."""
        out: dict[tuple[str, int], list[dict]] = {}
        for r in self.frames["eval"].to_dict("records"):
            out.setdefault((r["cell_id"], int(r["seed"])), []).append(r)
        return out

    def progress_keys(self) -> set[tuple[str, int, int]]:
        """(cell_id, seed, iteration) triples that have progress rows."""
        df = self.frames["progress"]
        return {(c, int(s), int(i)) for c, s, i in zip(df["cell_id"], df["seed"], df["iteration"])}

    def add_progress(self, rows: list[dict]) -> None:
        """Add progress rows, replacing those of the same cell, seed, iteration and set."""
        import pandas as pd

        if not rows:
            return
        key = ["cell_id", "seed", "iteration", "set"]
        new = _frame(rows, PROGRESS_COLUMNS)
        old = self.frames["progress"]
        old = old[~old.set_index(key).index.isin(new.set_index(key).index)]
        df = pd.concat([old, new], ignore_index=True) if len(old) else new
        self.frames["progress"] = df.sort_values(key, kind="stable").reset_index(drop=True)
        self._write("progress")

    def update(self, cells: list[dict] | None = None, curves: list[dict] | None = None,
               evals: list[dict] | None = None, replace_ids: Sequence[str] | None = None) -> None:
        """Replace the rows of ``replace_ids`` (default: the ids in ``cells``) in each table given (None:
        untouched) and write curves, then eval, then cells, each atomically."""
        import pandas as pd

        ids = set(replace_ids) if replace_ids is not None else {r["cell_id"] for r in cells or []}
        for t, rows in (("curves", curves), ("eval", evals), ("cells", cells)):
            if rows is None:
                continue
            old = self.frames[t]
            old = old[~old["cell_id"].isin(ids)]
            new = _frame(rows, self.TABLES[t])
            df = pd.concat([old, new], ignore_index=True) if len(old) else new
            if t == "curves":
                df = df.sort_values(["cell_id", "seed", "iteration"], kind="stable").reset_index(drop=True)
            self.frames[t] = df
            self._write(t)

    def drop(self, ids: Sequence[str]) -> None:
        ids = set(ids)
        for t in ("curves", "eval", "progress", "cells"):
            if t == "progress" and not (self.folder / "progress.parquet").exists():
                continue  # only `study sweep progress` starts that table
            self.frames[t] = self.frames[t][~self.frames[t]["cell_id"].isin(ids)].reset_index(drop=True)
            self._write(t)

    def _write(self, t: str) -> None:
        with files.atomic(self.folder / f"{t}.parquet") as f:
            self.frames[t].to_parquet(f, index=False)


def git_rev() -> str:
    """The code's revision for cells.parquet: ``ANY2ANY_GIT_REV`` when set (scripts/slice.sh sets it:
    a GPU machine's copy of the tree may carry another checkout's .git), else ``git rev-parse``."""
    if os.environ.get("ANY2ANY_GIT_REV"):
        return os.environ["ANY2ANY_GIT_REV"]
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=paths.PROJECT_ROOT, capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=paths.PROJECT_ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return (rev + ("-dirty" if dirty else "")) if rev else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def read_attempts(run_dir: Path) -> list[dict]:
    p = Path(run_dir) / "attempts.jsonl"
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()] if p.exists() else []


def read_curves(run_dir: Path) -> list[dict]:
    p = run_dir / "curves.jsonl"
    if not p.exists():
        return []
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()]
