"""The cost table (trainable %, FPS, seconds per iteration) and its markdown and LaTeX forms, and the
failure-cause table (why held-out rollouts failed, per method and set)."""

from __future__ import annotations


import pandas as pd

from study import schema
from study.report.data import final_stats, join_cells, ordered_labels, set_name


COST_COLUMNS = (  # column, header, format, lower is better
    ("trainable_pct", "Trainable params (%)", "{:.2f}", True),
    ("fps_k", "FPS (k)", "{:.1f}", False),
    ("collect_s", "Collection cost (s/iter)", "{:.3f}", True),
    ("learn_s", "Learning cost (s/iter)", "{:.3f}", True),
    ("reward_joint_pos", "Joint reward", "{:.3f}", False),
    ("reward_total", "Total reward", "{:.2f}", False),
)


def cost_table(cells: pd.DataFrame, curves: pd.DataFrame) -> pd.DataFrame:
    """Per-method cost table (one row per label) from done cells and their curves."""
    cv = join_cells(curves, cells)
    rows = []
    for l in ordered_labels(cells):
        c = cells[cells["label"] == l]
        d = cv[cv["label"] == l]
        if d.empty:
            continue
        fps = c["fps"].astype(float)
        fps_v = fps.mean() if fps.notna().any() else d["fps"].mean()
        rows.append({
            "method": l,
            "trainable_pct": float(c["trainable_pct"].mean()),
            "fps_k": float(fps_v) / 1e3,
            "collect_s": float(d["collect_s"].mean()),
            "learn_s": float(d["learn_s"].mean()),
            "reward_joint_pos": final_stats(d, "reward_joint_pos")[0],
            "reward_total": final_stats(d, "reward_total")[0],
        })
    return pd.DataFrame(rows)


def _best(table: pd.DataFrame) -> dict[str, int]:
    out = {}
    for c, _, _, lower in COST_COLUMNS:
        v = table[c]
        if v.notna().any() and len(v) > 1:
            out[c] = int(v.idxmin() if lower else v.idxmax())
    return out


def table_markdown(table: pd.DataFrame) -> str:
    """Markdown of ``cost_table`` (best value per column in bold)."""
    best = _best(table)
    head = "| Method | " + " | ".join(h for _, h, _, _ in COST_COLUMNS) + " |"
    sep = "| --- |" + " ---: |" * len(COST_COLUMNS)
    lines = [head, sep]
    for i, r in table.iterrows():
        cells_ = []
        for c, _, f, _ in COST_COLUMNS:
            s = "n/a" if pd.isna(r[c]) else f.format(r[c])
            cells_.append(f"**{s}**" if best.get(c) == i else s)
        lines.append(f"| {r['method']} | " + " | ".join(cells_) + " |")
    return "\n".join(lines) + "\n"


def _tex(s: str) -> str:
    return s.replace("\\", r"\textbackslash{}").replace("%", r"\%").replace("&", r"\&").replace("_", r"\_").replace("->", r"$\to$")


def table_latex(table: pd.DataFrame) -> str:
    """LaTeX (booktabs) of ``cost_table`` (best value per column in bold)."""
    best = _best(table)
    lines = [r"\begin{tabular}{l" + "c" * len(COST_COLUMNS) + "}", r"\toprule",
             "Method & " + " & ".join(_tex(h) for _, h, _, _ in COST_COLUMNS) + r" \\", r"\midrule"]
    for i, r in table.iterrows():
        vals = []
        for c, _, f, _ in COST_COLUMNS:
            s = "n/a" if pd.isna(r[c]) else f.format(r[c])
            vals.append(rf"\textbf{{{s}}}" if best.get(c) == i else s)
        lines.append(_tex(str(r["method"])) + " & " + " & ".join(vals) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


CAUSE_NAMES = {"root_height": "root height", "tilt": "tilt", "body_height": "body height",
               "nonfinite": "diverged"}  # schema.FAIL_CAUSES as the table names them


def _top_cause(rows: pd.DataFrame, prefix: str) -> str:
    """The cause with most failures summed over ``rows`` ("n/a" where the rows predate the columns, "-"
    where nothing failed), with the body most often furthest off when it is body height."""
    cols = [f"{prefix}fail_{c}" for c in schema.FAIL_CAUSES]
    if any(c not in rows.columns for c in cols) or pd.isna(rows[cols].to_numpy()).all():
        return "n/a"
    sums = {c: int(pd.to_numeric(rows[col], errors="coerce").fillna(0).sum())
            for c, col in zip(schema.FAIL_CAUSES, cols)}
    if not any(sums.values()):
        return "-"
    top = max(schema.FAIL_CAUSES, key=lambda c: sums[c])  # ties: the first in FAIL_CAUSES
    out = f"{CAUSE_NAMES[top]} ({sums[top]})"
    body = rows.get(f"{prefix}fail_top_body")
    if top == "body_height" and body is not None:
        weight = pd.to_numeric(rows[f"{prefix}fail_body_height"], errors="coerce").fillna(0)
        by = weight[body.fillna("") != ""].groupby(body).sum()
        if len(by):
            out += f": {by.sort_values(ascending=False, kind='stable').index[0]}"
    return out


def failure_table(evals: pd.DataFrame, cells: pd.DataFrame) -> pd.DataFrame:
    """Why held-out rollouts failed, one row per method and set: failed whole clips and windows (summed
    over seeds, of all evaluated) and the top cause of each (``_top_cause``: eval.parquet fail_* and
    window_fail_*)."""
    ev = join_cells(evals, cells)
    rows = []
    for l in ordered_labels(cells):
        d = ev[ev["label"] == l]
        for st, g in d.groupby("set", sort=False):
            n = int(g["n_clips"].sum())
            nw = int(g["n_windows"].sum())
            rows.append({
                "method": l, "set": set_name(str(st), g["source"].iloc[0] if "source" in g else None),
                "failed_clips": f"{round(n - (g['success_rate'] * g['n_clips']).sum())} of {n}",
                "clip_cause": _top_cause(g, ""),
                "failed_windows": f"{round(nw - (g['window_success_rate'] * g['n_windows']).sum())} of {nw}",
                "window_cause": _top_cause(g, "window_"),
            })
    return pd.DataFrame(rows, columns=["method", "set", "failed_clips", "clip_cause", "failed_windows",
                                       "window_cause"])


def failure_markdown(table: pd.DataFrame) -> str:
    """Markdown of ``failure_table``."""
    lines = ["| Method | Set | Failed clips | Top cause (clips) | Failed windows | Top cause (windows) |",
             "| --- | --- | ---: | --- | ---: | --- |"]
    lines += [f"| {r.method} | {r.set} | {r.failed_clips} | {r.clip_cause} | {r.failed_windows} | {r.window_cause} |"
              for r in table.itertuples()]
    return "\n".join(lines) + "\n"
