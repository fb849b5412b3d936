"""The parquet tables' columns and dtypes, pinned to lists written out here (docs/CONTRACTS.md):
study.schema's column tuples, what ResultStore writes, and every shipped results/**/*.parquet
must match them exactly (same columns, same order, same dtypes). A column renamed, dropped,
added or retyped anywhere shows up here first, so the figures, the claims tables and older
results are updated with it."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from study import schema
from study.sweep.store import ResultStore

ROOT = Path(__file__).resolve().parent.parent

S, I, F, B = "str", "Int64", "float64", "bool"

CELLS = [
    ("sweep", S), ("cell_id", S), ("group_id", S), ("source", S), ("target", S), ("pair", S), ("backbone", S),
    ("method", S), ("recipe", S), ("align", B), ("action_units", S), ("rank", I), ("scope", S), ("data_fraction", F), ("gpus", I), ("gpus_used", I),
    ("num_envs", I), ("iterations", I), ("seeds", S), ("trainable_params", I), ("total_params", I),
    ("trainable_pct", F), ("status", S), ("reason", S), ("compile_s", F), ("wall_s", F), ("fps", F),
    ("corpus", S), ("git_rev", S), ("config_json", S),
]
CURVES = [
    ("sweep", S), ("cell_id", S), ("seed", I), ("iteration", I), ("env_steps", F), ("reward_total", F),
    ("reward_anchor_pos", F), ("reward_anchor_ori", F), ("reward_body_pos", F), ("reward_body_ori", F),
    ("reward_body_lin_vel", F), ("reward_body_ang_vel", F), ("reward_joint_pos", F), ("reward_action_rate", F),
    ("reward_joint_limit", F), ("episode_length", F), ("fps", F), ("collect_s", F), ("learn_s", F), ("kl", F),
    ("lr", F), ("value_loss", F), ("policy_loss", F), ("entropy", F),
]
_EVAL_METRICS = [
    ("set", S), ("n_clips", I), ("n_left_out", I), ("success_rate", F), ("success_rate_release", F),
    ("tracked_frac", F), ("mpjpe_mm", F), ("base_pos_err_cm", F), ("base_ori_err_deg", F),
    ("smoothness_mm_per_frame", F), ("n_windows", I), ("n_windows_all", I), ("window_s", F),
    ("window_stride_s", F), ("window_success_rate", F),
    ("window_success_rate_release", F), ("window_tracked_frac", F), ("window_mpjpe_mm", F), ("backend", S),
    ("source", S), ("success_rate_lo", F), ("success_rate_hi", F), ("mpjpe_mm_lo", F), ("mpjpe_mm_hi", F),
    ("window_success_rate_lo", F), ("window_success_rate_hi", F), ("window_mpjpe_mm_lo", F),
    ("window_mpjpe_mm_hi", F), ("outcomes", S),
    ("fail_root_height", I), ("fail_tilt", I), ("fail_body_height", I), ("fail_nonfinite", I), ("fail_top_body", S),
    ("window_fail_root_height", I), ("window_fail_tilt", I), ("window_fail_body_height", I),
    ("window_fail_nonfinite", I), ("window_fail_top_body", S),
]
EVAL = [("sweep", S), ("cell_id", S), ("seed", I), *_EVAL_METRICS]
PROGRESS = [("sweep", S), ("cell_id", S), ("seed", I), ("iteration", I), ("env_steps", F), ("train_s", F),
            ("gpus_used", I), *_EVAL_METRICS]

TABLES = {"cells": CELLS, "curves": CURVES, "eval": EVAL, "progress": PROGRESS}
SCHEMA = {"cells": schema.CELL_COLUMNS, "curves": schema.CURVE_COLUMNS, "eval": schema.EVAL_COLUMNS,
          "progress": schema.PROGRESS_COLUMNS}


def _dtypes(df: pd.DataFrame) -> list[tuple[str, str]]:
    return [(c, str(t)) for c, t in df.dtypes.items()]


@pytest.mark.parametrize("table", sorted(TABLES))
def test_schema_columns_are_the_pinned_list(table):
    assert list(SCHEMA[table]) == [c for c, _ in TABLES[table]]


@pytest.mark.parametrize("table", sorted(TABLES))
def test_schema_types_are_the_pinned_ones(table):
    """Which columns study.schema declares integer and float; the rest are strings, ``align`` a bool."""
    for c, t in TABLES[table]:
        assert (c in schema.INT_COLUMNS) == (t == I), c
        assert (c in schema.FLOAT_COLUMNS) == (t == F), c


def test_store_tables_are_the_schemas():
    assert {t: list(c) for t, c in ResultStore.TABLES.items()} == {t: [c for c, _ in v] for t, v in TABLES.items()}


def _row(cols, i):
    value = {S: f"v{i}", I: i + 1, F: i + 0.5, B: True}
    return {c: value[t] for c, t in cols}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """A ResultStore that wrote two rows of every table, read back from its parquet files."""
    folder = tmp_path_factory.mktemp("store")
    store = ResultStore(folder)
    store.update(cells=[_row(CELLS, 0), _row(CELLS, 1)], curves=[_row(CURVES, 0), _row(CURVES, 1)],
                 evals=[_row(EVAL, 0), _row(EVAL, 1)], replace_ids=["v0", "v1"])
    store.add_progress([_row(PROGRESS, 0), _row(PROGRESS, 1)])
    return {t: pd.read_parquet(folder / f"{t}.parquet") for t in TABLES}


@pytest.mark.parametrize("table", sorted(TABLES))
def test_store_writes_the_pinned_columns_and_dtypes(written, table):
    df = written[table]
    assert _dtypes(df) == TABLES[table]
    assert len(df) == 2
    # the values survive the round trip with their types
    row = df.iloc[0].to_dict()
    for c, t in TABLES[table]:
        assert row[c] == _row(TABLES[table], 0)[c], c


def test_missing_values_keep_the_dtypes(tmp_path):
    """A row without its optional numbers (a cell that failed before training) keeps every dtype:
    integers stay nullable Int64, floats float64 (NaN), strings str (empty)."""
    store = ResultStore(tmp_path)
    row = {c: v for c, v in _row(CELLS, 0).items() if c not in ("rank", "fps", "reason", "trainable_params")}
    store.update(cells=[row])
    df = pd.read_parquet(tmp_path / "cells.parquet")
    assert _dtypes(df) == CELLS
    assert df["rank"].isna().all() and df["fps"].isna().all() and (df["reason"] == "").all()


def _shipped() -> list[str]:
    """The results/**/*.parquet git tracks (outputs of local runs, such as results/smoke/, are not
    shipped); every one on disk where the tree is not a git checkout."""
    import subprocess

    r = subprocess.run(["git", "ls-files", "results"], cwd=ROOT, capture_output=True, text=True)
    if r.returncode == 0 and r.stdout.strip():
        return sorted(f for f in r.stdout.split() if f.endswith(".parquet"))
    return sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "results").rglob("*.parquet"))


SHIPPED = _shipped()


def test_results_ship_parquet_tables():
    assert SHIPPED, "no results/**/*.parquet"
    assert all(Path(p).stem in TABLES for p in SHIPPED), SHIPPED


# columns added after results were shipped: a table written before them lacks them (and only them)
ADDED_LATER = {"eval": ("success_rate_lo", "success_rate_hi", "mpjpe_mm_lo", "mpjpe_mm_hi", "window_success_rate_lo",
                        "window_success_rate_hi", "window_mpjpe_mm_lo", "window_mpjpe_mm_hi", "outcomes",
                        "n_windows_all", "window_s", "window_stride_s", "fail_root_height", "fail_tilt",
                        "fail_body_height", "fail_nonfinite", "fail_top_body", "window_fail_root_height",
                        "window_fail_tilt", "window_fail_body_height", "window_fail_nonfinite",
                        "window_fail_top_body")}
ADDED_LATER["progress"] = ADDED_LATER["eval"]


def test_columns_added_later_are_optional_when_read():
    assert set(ADDED_LATER["eval"]) <= set(schema.EVAL_OPTIONAL)


@pytest.mark.parametrize("path", SHIPPED)
def test_shipped_table_matches_the_pinned_schema(path):
    df = pd.read_parquet(ROOT / path)
    stem = Path(path).stem
    later = [c for c in ADDED_LATER.get(stem, ()) if c not in df.columns]
    assert _dtypes(df) == [(c, t) for c, t in TABLES[stem] if c not in later]
    assert len(df) > 0


ARCHIVED = sorted({Path(p).parent for p in SHIPPED if p.startswith("results/archive/")
                   and (ROOT / Path(p).parent / "eval.parquet").is_file()})  # written before the intervals


@pytest.mark.parametrize("folder", ARCHIVED, ids=str)
def test_older_tables_load_through_the_store_and_the_report(folder):
    """A sweep folder written before the interval columns: the store reads it with them empty, in the
    pinned dtypes, and the report loads it."""
    from study.report import data

    src = ROOT / folder
    store = ResultStore(src)
    for t in ("eval", "progress"):
        if (src / f"{t}.parquet").is_file():
            df = store.frames[t]
            assert _dtypes(df) == TABLES[t]
            assert df["success_rate_lo"].isna().all() and (df["outcomes"] == "").all()
            assert df["fail_tilt"].isna().all() and (df["window_fail_top_body"] == "").all()
    sw = data.load_sweep(src.parent, src.name)
    assert sw.eval is None or len(sw.eval) > 0
