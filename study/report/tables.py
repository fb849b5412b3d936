"""The cost table (trainable %, FPS, seconds per iteration) and its markdown and LaTeX forms."""

from __future__ import annotations


import pandas as pd

from study.report.data import final_stats, join_cells, ordered_labels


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
