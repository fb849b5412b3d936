"""The paper's claims beside what this harness measured, as markdown from the parquet files.

``claims_markdown(results_dir)`` reads the sweeps under ``results_dir`` (done cells only, as
``study.report.plots`` does) and writes one table per claim: each row a comparison the claim is about
(a transfer pair, a PEFT method), the measured values, the budget they used (iterations,
environments, seeds, environment steps per run) and whether the measurement agrees with the
claim. A claim whose sweep has no done cells is listed as not measured, with the sweep that
would measure it. ``study figures --readme README.md`` puts the result between the README's
``<!-- results:begin -->`` and ``<!-- results:end -->`` markers, so no number there is typed.

Conventions: "final" is each seed's mean over its last 10 % of iterations, then the mean over
seeds (the 10 % window smooths the iteration-to-iteration noise of a single PPO curve);
"early" is the same over the first 25 % of iterations (the convergence-speed claim); held-out
metrics are means over seeds per set, each with its 95 % interval (a bootstrap over clips, pooled
over seeds) and the seeds' s.d.; stability is the reward's standard deviation over each seed's last
25 % of iterations (a curve that collapses or oscillates has a large one).

Verdicts know the noise (``report.uncertainty``): a claim "agrees" or "disagrees" only where the 95 %
interval of the difference excludes zero, and says "within noise" where it does not, printing the
difference and its interval either way. Held-out differences are paired: the same clips (windows)
under both methods, resampled together; training-reward differences use the seeds' spread (Welch's
t-interval over seeds; a side with one seed has no interval and says so).
Cells of different training corpora are never compared (``data.contexts`` keeps them apart, a row
names its corpus then), and a section whose cells span several, or predate the record, says so in
one line under its heading (``data.corpus_note``).
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from study import paths
from study.report import data, progress, tables
from study.report.uncertainty import Diff, Held, reward_diff
from study.schema import CLAIMS, SCOPES, check_claim


def markers(block: str | None = None) -> tuple[str, str]:
    """The README markers around a Results block: ``results:begin``/``end`` for ``results/``, or
    ``results:<block>:begin``/``end`` for another results root (``gpu`` for ``results/gpu``)."""
    tag = f"results:{block}" if block else "results"
    return f"<!-- {tag}:begin -->", f"<!-- {tag}:end -->"


BEGIN, END = markers()
FINAL_FRAC, EARLY_FRAC = data.FINAL_FRAC, 0.25  # the figures' final window is the tables'


# ----------------------------------------------------------------------------- measurements


def _per_seed(curves: pd.DataFrame, col: str, frac: float, last: bool, stat: str = "mean",
              min_rows: int = 1, across: str = "mean") -> pd.Series:
    """Per cell: ``across`` seeds (mean, or std: their sample s.d., NaN for one seed) of ``stat`` of
    ``col`` over each seed's first (or last) ``frac`` of logged iterations (at least ``min_rows``)."""
    by_cell = data.run_windows(curves, col, frac, last, stat, min_rows).groupby(level="cell_id")
    return by_cell.mean() if across == "mean" else by_cell.std(ddof=1)


def _fmt(v, digits: int | None = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if abs(v) >= 1e6:
        return f"{v / 1e6:.1f}M"
    if digits is None:
        return f"{v:,.0f}"
    return f"{v:.{digits}f}"


def _table(head: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows]


def _runs(curves: pd.DataFrame, frac: float, last: bool, stat: str = "mean", min_rows: int = 1,
          col: str = "reward_total") -> dict[str, np.ndarray]:
    """Per cell: each seed's ``stat`` of ``col`` over its first (last) ``frac`` of iterations, one value a seed."""
    w = data.run_windows(curves, col, frac, last, stat, min_rows)
    return {cid: g.to_numpy(np.float64) for cid, g in w.groupby(level="cell_id")}


def _budgets(cells: pd.DataFrame, curves: pd.DataFrame) -> dict[str, str]:
    """cell_id -> "iterations x envs x seeds (env-steps per run)", from cells and curves."""
    seeds = curves.groupby("cell_id")["seed"].nunique()
    steps = curves.groupby(["cell_id", "seed"])["env_steps"].max().groupby("cell_id").mean()
    return {c["cell_id"]: f"{int(c['iterations'])} it x {int(c['num_envs'])} envs x "
                          f"{int(seeds.get(c['cell_id'], 0))} seed(s) "
                          f"({_fmt(float(steps.get(c['cell_id'], float('nan'))), None)} env-steps per run)"
            for _, c in cells.iterrows()}


def _held_rows(sw: data.Sweep) -> Held:
    """The sweep's held-out rows by (cell, set); sets built from synthetic clips are no benchmark and are
    left out."""
    ev = sw.eval
    if ev is not None and "source" in ev.columns:
        ev = ev[ev["source"].fillna("") != "synthetic"]
    return Held(ev if ev is not None and len(ev) else None, str(sw.path / "eval.parquet"))


def _held(held: Held, cid: str, fmt) -> list[str]:
    """Per held-out set: ``fmt(held, cid, set)`` ("(n of N windows)" after it where the sweep's
    eval.max_clips took a subset), or "not evaluated"."""
    return [fmt(held, cid, st) + subset_note(held.rows[(cid, st)]) if held.has(cid, st) else "not evaluated"
            for st in data.HELDOUT]


def subset_note(rows: pd.DataFrame) -> str:
    """" (n of N windows)" where the rows evaluated an evenly spaced subset of a set's windows, else ""."""
    if "n_windows_all" not in rows.columns:
        return ""
    n, n_all = rows["n_windows"].astype("Int64"), rows["n_windows_all"].astype("Int64")
    sub = [(int(a), int(b)) for a, b in zip(n, n_all) if not (pd.isna(a) or pd.isna(b)) and b > a]
    return "" if not sub else " (" + ", ".join(sorted({f"{a} of {b} windows" for a, b in sub})) + ")"


def _rate(held: Held, cid: str, st: str, col: str) -> str:
    return held.estimate(cid, st, col).text()


def _mm(held: Held, cid: str, st: str, col: str = "mpjpe_mm", digits: int = 1) -> str:
    return held.estimate(cid, st, col).text(1.0, digits, "")


def _tracked_mpjpe(held: Held, cid: str, st: str) -> str:
    """A held-out cell of the PEFT and scope tables: "window tracked % [lo, hi] / MPJPE [lo, hi]"."""
    return f"{_rate(held, cid, st, 'window_tracked_frac')} / {_mm(held, cid, st)}"


def _held_diff(held: Held, a: str, b: str, st: str, col: str, higher: bool = True) -> str:
    """The verdict of "a better than b" on a held-out metric, with the paired difference and its interval."""
    rate = not col.endswith("_mm")
    return held.diff(a, b, st, col).text(higher, 100.0 if rate else 1.0, 1)


def _every(diffs: list[Diff], higher: bool) -> str:
    """One verdict of "better at every point" from per-point differences: agrees where every one agrees,
    disagrees where one disagrees, tie where all tie, else within noise; "(k of n)" counts the agreeing."""
    vs = [d.verdict(higher) for d in diffs]
    if any(v == "n/a" for v in vs):
        return "n/a (not evaluated)"
    k = sum(v == "agrees" for v in vs)
    word = ("agrees" if k == len(vs) else "disagrees" if "disagrees" in vs else "tie" if all(v == "tie" for v in vs)
            else "no interval" if "no interval" in vs else "within noise")
    return f"{word} ({k} of {len(vs)})"


def _seed_noise(final_sd: pd.Series, cids) -> float | None:
    """Mean over ``cids`` of the final reward's s.d. over seeds (cells with one seed left out)."""
    sds = [final_sd[c] for c in cids if not math.isnan(final_sd[c])]
    return float(np.mean(sds)) if sds else None


# ----------------------------------------------------------------------------- sections


SUMMARY_HEAD = ("budget", "reward it 1", "reward final", "episode len (steps)")
HELD_HEAD = tuple(f"{data.SET_NAMES[s]} success / window success / MPJPE" for s in data.HELDOUT)


def _cell_summaries(sw: data.Sweep) -> dict[str, tuple[list[str], list[str]]]:
    """Per done cell: (its SUMMARY_HEAD columns, its HELD_HEAD columns) for the sources table and the
    done cells of a one-sided comparison."""
    cells, curves = sw.cells, sw.curves
    final = _per_seed(curves, "reward_total", FINAL_FRAC, last=True)
    ep = _per_seed(curves, "episode_length", FINAL_FRAC, last=True)
    first = curves[curves["iteration"] == 1].groupby("cell_id")["reward_total"].mean()
    budget, held = _budgets(cells, curves), _held_rows(sw)
    return {cid: ([budget[cid], _fmt(first.get(cid)), _fmt(final.get(cid)), _fmt(ep.get(cid), 0)],
                  _held(held, cid, lambda h, c, st: f"{_rate(h, c, st, 'success_rate')} / "
                                                    f"{_rate(h, c, st, 'window_success_rate')} / "
                                                    f"{_mm(h, c, st, digits=0)} mm"))
            for cid in cells["cell_id"]}


def sources_section(sw: data.Sweep) -> list[str]:
    """Source policies: budget, final reward and episode length, held-out metrics."""
    summary = _cell_summaries(sw)
    rows = [[_with_corpus(str(c["target"]), c.get("corpus"), sw.cells), c["backbone"], *summary[c["cell_id"]][0],
             f"{c['wall_s']:.0f} s", *summary[c["cell_id"]][1]] for _, c in sw.cells.iterrows()]
    head = ["robot", "backbone", *SUMMARY_HEAD, "wall", *HELD_HEAD]
    return ["### Source policies (sweep `sources`)", "",
            "Trained from scratch on the robot's train clips; reward is the weighted per-step tracking "
            "reward (`reward_total`); episodes end at the paper's termination thresholds.", "",
            *_table(head, rows), ""]


def _corpus_varies(cells: pd.DataFrame) -> bool:
    return "corpus" in cells.columns and cells["corpus"].astype(str).nunique() > 1


def _with_corpus(text: str, corpus, cells: pd.DataFrame) -> str:
    """``text`` with ", corpus <digest>" where the sweep's cells trained on more than one corpus
    (data.contexts keeps corpora apart; this names which one a row is)."""
    return f"{text}, corpus {corpus}" if _corpus_varies(cells) else text


def _ctx_head(ctx: dict, cells: pd.DataFrame) -> str:
    return _with_corpus(f"{ctx['pair']}, {ctx['backbone']}", ctx.get("corpus"), cells)


def _pairs(cells: pd.DataFrame, a: str, b: str) -> list[tuple[str, str, str]]:
    """(pair, cell_id of label a, cell_id of label b) for pairs that have both (main context; the
    pair names its corpus where the cells span several)."""
    out = []
    for ctx, g in data.contexts(cells):
        la = g[g["base_label"] == a]
        lb = g[g["base_label"] == b]
        if len(la) and len(lb):
            out.append((_with_corpus(str(ctx["pair"]), ctx.get("corpus"), cells), la["cell_id"].iloc[0],
                        lb["cell_id"].iloc[0]))
    return out


def _done_cells_table(sw: data.Sweep) -> list[str]:
    """The done cells of a sweep whose comparison lacks a side: budget, rewards, held-out metrics."""
    summary = _cell_summaries(sw)
    rows = [[_with_corpus(str(c["pair"]), c.get("corpus"), sw.cells), c["label"], *summary[c["cell_id"]][0],
             *summary[c["cell_id"]][1]] for _, c in sw.cells.iterrows()]
    return _table(["pair", "method", *SUMMARY_HEAD, *HELD_HEAD], rows)


def transfer_section(sw: data.Sweep) -> list[str]:
    """Claims Q1: Any2Any vs Scratch at equal budgets, in training and on held-out clips, against
    each Scratch the sweep ran (the paper's; the released code's recipe where present)."""
    cells, curves = sw.cells, sw.curves
    pairs = [(pair, a, s, lab) for lab in data.SCRATCHES for pair, a, s in _pairs(cells, data.ANY2ANY, lab)]
    if not pairs:
        return [f"### Any2Any vs Scratch (sweep `{sw.name}`)", "",
                "No pair has both methods done; the claim is not checked. Done so far:", "",
                *_done_cells_table(sw), ""]
    early = _per_seed(curves, "reward_total", EARLY_FRAC, last=False)
    final = _per_seed(curves, "reward_total", FINAL_FRAC, last=True)
    early_runs, final_runs = _runs(curves, EARLY_FRAC, last=False), _runs(curves, FINAL_FRAC, last=True)
    budget = _budgets(cells, curves)
    rows = []
    for pair, a, s, lab in pairs:
        rows.append([pair, lab, budget[a],
                     f"{_fmt(early[a])} vs {_fmt(early[s])}", reward_diff(early_runs[a], early_runs[s]).text(),
                     f"{_fmt(final[a])} vs {_fmt(final[s])}", reward_diff(final_runs[a], final_runs[s]).text()])
    out = [f"### Any2Any vs Scratch (sweep `{sw.name}`)", "",
           "Paper: Any2Any's reward rises faster and converges higher than Scratch on every transfer, "
           "and its held-out success is higher with lower MPJPE. Here: Any2Any vs Scratch at the same "
           "iterations, environments and seeds; the column against names the Scratch (the paper's recipe, or the "
           "released code's: adaptation learning rates and initial std 0.7). A verdict is agrees or disagrees only "
           "where the 95 % interval of the difference (Any2Any minus Scratch, after the colon) excludes zero: over "
           "seeds for rewards (Welch's t), over clips for held-out metrics (a bootstrap of the same clips under "
           "both methods, pooled over seeds).", "",
           *_table(["pair", "against", "budget (each method)", "early reward (first 25 %)", "faster", "final reward",
                    "higher"], rows), ""]
    held = _held_rows(sw)
    if not held.rows:
        return out + ["Held-out evaluation: not run for these cells.", ""]
    rows = []
    for pair, a, s, lab in pairs:
        for st in data.HELDOUT:
            if not (held.has(a, st) and held.has(s, st)):
                continue
            row = [pair, lab, data.SET_NAMES[st]]
            for col in ("success_rate", "window_success_rate", "window_tracked_frac"):
                row += [f"{_rate(held, a, st, col)} vs {_rate(held, s, st, col)}", _held_diff(held, a, s, st, col)]
            row += [f"{_mm(held, a, st)} vs {_mm(held, s, st)}", _held_diff(held, a, s, st, "mpjpe_mm", higher=False)]
            rows.append(row)
    return out + _table(["pair", "against", "held-out set", "success: whole clips (Any2Any vs Scratch)", "higher",
                         "window success (10 s)", "higher", "window tracked before failure", "longer",
                         "MPJPE mm (Any2Any vs Scratch)", "lower"], rows) + [
        "", "Success is the paper's: a whole held-out clip tracked to its end. Window success is the "
        "share of 10 s windows, each started from the reference, tracked to their end. MPJPE covers each "
        "clip up to its failure, so where both fail early it compares different spans: the tracked share "
        "says which policy stays up longer. Values: mean over seeds [95 % interval over clips] sd (over seeds); "
        "differences in percentage points (mm for MPJPE).", ""]


def peft_section(sw: data.Sweep) -> list[str]:
    """Claims Q2/Q3: LoRA vs aligned full FT, Prefix stability, alignment necessary."""
    cells, curves = sw.cells, sw.curves
    early = _per_seed(curves, "reward_total", EARLY_FRAC, last=False)
    final = _per_seed(curves, "reward_total", FINAL_FRAC, last=True)
    final_sd = _per_seed(curves, "reward_total", FINAL_FRAC, last=True, across="std")
    # instability: s.d. of the reward over each seed's last 25 % of iterations (two rows at least)
    per_seed_sd = _per_seed(curves, "reward_total", EARLY_FRAC, last=True, stat="std", min_rows=2)
    final_runs = _runs(curves, FINAL_FRAC, last=True)
    late_runs = _runs(curves, EARLY_FRAC, last=True, stat="std", min_rows=2)
    budget = _budgets(cells, curves)
    held = _held_rows(sw)
    out = [f"### PEFT, alignment (sweep `{sw.name}`)", "",
           "Paper: LoRA matches aligned full fine-tuning with about 5 % of the parameters, Prefix is the "
           "least stable mechanism, and transfer without the joint-space alignment falls behind.", ""]
    for ctx, g in data.contexts(cells):
        by = {r["base_label"]: r for _, r in g.iterrows()}
        rows = []
        for lab, r in sorted(by.items(), key=lambda kv: data.METHOD_ORDER.index(kv[0])
                             if kv[0] in data.METHOD_ORDER else 99):
            cid = r["cell_id"]
            rows.append([lab, f"{r['trainable_pct']:.2f} %", _fmt(early[cid]), _fmt(final[cid]), _fmt(final_sd[cid]),
                         _fmt(per_seed_sd[cid]),
                         *_held(held, cid, _tracked_mpjpe)])
        out += [f"{_ctx_head(ctx, cells)}: {budget[g['cell_id'].iloc[0]]}", "",
                *_table(["method", "trainable", "early reward (first 25 %)", "final reward", "s.d. over seeds",
                         "late s.d. (last 25 %)",
                         *(f"{data.SET_NAMES[st]} window tracked / MPJPE mm" for st in data.HELDOUT)], rows), ""]
        checks = []
        lora, full = by.get(data.ANY2ANY), by.get("Full FT (align)")
        if lora is not None and full is not None:
            a, b = final[lora["cell_id"]], final[full["cell_id"]]
            d = reward_diff(final_runs[lora["cell_id"]], 0.95 * final_runs[full["cell_id"]])
            checks.append(f"LoRA matches aligned full FT (final reward within 5 %: {_fmt(a)} vs {_fmt(b)}) with "
                          f"{lora['trainable_pct']:.1f} % of the parameters: {d.text()} (LoRA minus 95 % of full FT)")
        pre = by.get("Prefix")
        others = [r for lab, r in by.items() if lab not in ("Prefix", data.SCRATCH)]
        if pre is not None and others:
            worst = max(others, key=lambda r: per_seed_sd[r["cell_id"]])  # the least stable of the others
            d = reward_diff(late_runs[pre["cell_id"]], late_runs[worst["cell_id"]])
            checks.append(f"Prefix is the least stable (largest s.d. over its last 25 % of iterations): "
                          f"{d.text()} (Prefix minus {worst['base_label']})")
        for what, lab_a, lab_n in (("full FT", "Full FT (align)", "Full FT (no align)"),
                                   ("LoRA", data.ANY2ANY, "LoRA (no align)")):
            ra, rn = by.get(lab_a), by.get(lab_n)
            if ra is not None and rn is not None:
                a, n = final[ra["cell_id"]], final[rn["cell_id"]]
                checks.append(f"alignment is necessary (aligned {what} above unaligned, final reward "
                              f"{_fmt(a)} vs {_fmt(n)}): {reward_diff(final_runs[ra['cell_id']], final_runs[rn['cell_id']]).text()}")
        noise = _seed_noise(final_sd, [r["cell_id"] for r in by.values()])
        if noise is not None:
            checks.append(f"noise: a method's final reward varies by {_fmt(noise)} over seeds (mean s.d.)")
        out += [f"- {c}" for c in checks] + [""]
    return out


def data_section(sw: data.Sweep) -> list[str]:
    """Claim Q2 (data efficiency): Any2Any above Scratch at every data fraction, on held-out
    success and MPJPE; on LAFAN (dynamic motions) Any2Any improves as data is added."""
    cells, curves = sw.cells, sw.curves
    final = _per_seed(curves, "reward_total", FINAL_FRAC, last=True)
    final_runs = _runs(curves, FINAL_FRAC, last=True)
    budget = _budgets(cells, curves)
    held = _held_rows(sw)
    out = [f"### Data efficiency (sweep `{sw.name}`)", "",
           "Paper: at 25, 50 and 100 % of the adaptation data (same iterations), Any2Any has a higher "
           "held-out success rate and lower MPJPE than Scratch at every data scale, and on LAFAN it "
           "improves as data is added. Here: both methods at each fraction of the target's train clips; a fraction "
           "counts for a claim where the 95 % interval of its difference excludes zero.", ""]
    for ctx, g in data.contexts(cells, vary=("data_fraction",)):
        fr = {}  # data fraction -> {label: cell_id}
        for _, r in g.iterrows():
            fr.setdefault(float(r["data_fraction"]), {})[r["base_label"]] = r["cell_id"]
        fr = {f: m for f, m in sorted(fr.items()) if data.ANY2ANY in m and data.SCRATCH in m}
        if not fr:
            continue
        rows = []
        for f, m in fr.items():
            a, s = m[data.ANY2ANY], m[data.SCRATCH]
            row = [f"{100 * f:.0f} %", f"{_fmt(final[a])} vs {_fmt(final[s])}"]
            for st in data.HELDOUT:
                row += [f"{_rate(held, a, st, 'success_rate')} vs {_rate(held, s, st, 'success_rate')}",
                        f"{_rate(held, a, st, 'window_tracked_frac')} vs {_rate(held, s, st, 'window_tracked_frac')}",
                        f"{_mm(held, a, st)} vs {_mm(held, s, st)}"]
            rows.append(row)
        head = ["data", "final reward (Any2Any vs Scratch)"]
        for st in data.HELDOUT:
            head += [f"{data.SET_NAMES[st]} success", "window tracked", "MPJPE mm"]
        first = next(iter(fr.values()))[data.ANY2ANY]
        out += [f"{_ctx_head(ctx, cells)}: {budget[first]} at each fraction", "", *_table(head, rows), ""]
        pairs = [(m[data.ANY2ANY], m[data.SCRATCH]) for m in fr.values()]
        checks = [f"Any2Any has a higher final reward than Scratch at every fraction: "
                  f"{_every([reward_diff(final_runs[a], final_runs[s]) for a, s in pairs], True)}"]
        for st in data.HELDOUT:
            name = data.SET_NAMES[st]
            for what, col, higher in ((f"has a higher {name} success rate", "success_rate", True),
                                      (f"tracks a longer share of the {name} windows", "window_tracked_frac", True),
                                      (f"has a lower {name} MPJPE", "mpjpe_mm", False)):
                checks.append(f"Any2Any {what} than Scratch at every fraction: "
                              f"{_every([held.diff(a, s, st, col) for a, s in pairs], higher)}")
        lo, hi = min(fr), max(fr)
        if lo < hi:
            a_lo, a_hi = fr[lo][data.ANY2ANY], fr[hi][data.ANY2ANY]
            for col, what in (("success_rate", "success rate"), ("window_tracked_frac", "window tracked share")):
                x, y = held.estimate(a_lo, "lafan", col).value, held.estimate(a_hi, "lafan", col).value
                if not (math.isnan(x) or math.isnan(y)):
                    checks.append(f"on LAFAN, Any2Any's {what} rises with data ({100 * lo:.0f} % -> {100 * hi:.0f} %: "
                                  f"{100 * x:.1f} % -> {100 * y:.1f} %): {_held_diff(held, a_hi, a_lo, 'lafan', col)}")
        out += [f"- {c}" for c in checks] + [""]
    return out


def _sites(scope: str) -> str:
    """"actor: backbone, prop_in, out; critic: backbone" for an injection scope S1..S9."""
    sites = SCOPES.get(scope)
    if sites is None:
        return "-"
    return "; ".join(f"{net}: {', '.join(s) if s else 'none'}" for net, s in sites.items())


def scope_section(sw: data.Sweep) -> list[str]:
    """Claim of the scope ablation: S7 (actor backbone, proprioception input, action output and
    critic backbone) is the best injection scope, better than adapting the whole policy (S9)."""
    cells, curves = sw.cells, sw.curves
    early = _per_seed(curves, "reward_total", EARLY_FRAC, last=False)
    final = _per_seed(curves, "reward_total", FINAL_FRAC, last=True)
    final_sd = _per_seed(curves, "reward_total", FINAL_FRAC, last=True, across="std")
    runs = {"early": _runs(curves, EARLY_FRAC, last=False), "final": _runs(curves, FINAL_FRAC, last=True)}
    budget = _budgets(cells, curves)
    ho = _held_rows(sw)

    def held(cid: str) -> list[str]:  # per held-out set: "tracked % / MPJPE"
        return _held(ho, cid, _tracked_mpjpe)

    out = [f"### LoRA injection scope (sweep `{sw.name}`)", "",
           "Paper: S7 (LoRA on the actor backbone, proprioception input, action output and critic "
           "backbone) performs best; the best scope is on the dynamics-sensitive modules rather than "
           "the entire policy (S9). Here: every scope at the same budget, Scratch as the reference line.", ""]
    for ctx, g in data.contexts(cells):
        sc = g[g["scope"].astype(str).str.fullmatch(r"S\d+") & (g["method"] == "lora")]
        if sc["scope"].nunique() < 2:
            continue
        sc = sc.assign(_n=sc["scope"].map(data.scope_number)).sort_values("_n")
        ranked = sorted(sc["cell_id"], key=lambda c: -final[c])
        rows = []
        for _, r in sc.iterrows():
            cid = r["cell_id"]
            rows.append([r["scope"], _sites(r["scope"]), f"{r['trainable_pct']:.2f} %", _fmt(early[cid]),
                         _fmt(final[cid]), _fmt(final_sd[cid]), str(ranked.index(cid) + 1), *held(cid)])
        scratch = g[g["base_label"] == data.SCRATCH]
        if len(scratch):
            cid = scratch["cell_id"].iloc[0]
            rows.append([data.SCRATCH, "all (trained from scratch)", f"{scratch['trainable_pct'].iloc[0]:.2f} %",
                         _fmt(early[cid]), _fmt(final[cid]), _fmt(final_sd[cid]), "-", *held(cid)])
        out += [f"{_ctx_head(ctx, cells)}: {budget[sc['cell_id'].iloc[0]]}", "",
                *_table(["scope", "LoRA sites", "trainable", "early reward (first 25 %)", "final reward",
                         "s.d. over seeds", "rank (final)", *(f"{data.SET_NAMES[st]} window tracked / MPJPE mm" for st in data.HELDOUT)],
                        rows), ""]
        by = dict(zip(sc["scope"], sc["cell_id"]))
        checks = []
        if "S7" in by:
            for name, m, order in (("final", final, ranked),
                                   ("early", early, sorted(sc["cell_id"], key=lambda c: -early[c]))):
                best_scope = sc.loc[sc["cell_id"] == order[0], "scope"].iloc[0]
                # S7 against the best other scope: agrees only where S7 is above it beyond the seeds' noise
                rival = next(c for c in order if c != by["S7"])
                rival_scope = sc.loc[sc["cell_id"] == rival, "scope"].iloc[0]
                d = reward_diff(runs[name][by["S7"]], runs[name][rival])
                checks.append(f"S7 has the highest {name} reward of the {len(order)} scopes: "
                              f"{d.text()} (S7 minus {rival_scope}; S7 ranks {order.index(by['S7']) + 1}; "
                              f"best is {best_scope} at {_fmt(m[order[0]])})")
            noise = _seed_noise(final_sd, sc["cell_id"])
            if noise is not None:
                checks.append(f"noise: the best final reward is {_fmt(final[ranked[0]] - final[by['S7']])} above "
                              f"S7's; a scope's final reward varies by {_fmt(noise)} over seeds "
                              f"(mean s.d.)")
            if "S9" in by:
                checks.append(f"S7 above S9, the whole policy (final reward {_fmt(final[by['S7']])} vs "
                              f"{_fmt(final[by['S9']])}): {reward_diff(runs['final'][by['S7']], runs['final'][by['S9']]).text()}")
            if len(scratch):
                cid = scratch["cell_id"].iloc[0]
                checks.append(f"S7 above Scratch (final reward {_fmt(final[by['S7']])} vs {_fmt(final[cid])}): "
                              f"{reward_diff(runs['final'][by['S7']], runs['final'][cid]).text()}")
        out += [f"- {c}" for c in checks] + [""]
    return out


def failures_section(sw: data.Sweep) -> list[str]:
    """Why the held-out rollouts of the done cells failed (eval.parquet fail_*, window_fail_*): failed
    whole clips and windows per method and set, with the top cause; nothing for tables without them."""
    ev = sw.eval
    if ev is None or ev.empty or "fail_body_height" not in ev.columns or ev["fail_body_height"].isna().all():
        return []
    return ["Why held-out rollouts failed (summed over seeds; the test that fired at the first failing frame, "
            "and for the body-height test the body most often furthest off):", "",
            tables.failure_markdown(tables.failure_table(ev, sw.cells)).rstrip("\n"), ""]


# The claim blocks, per claim kind (sweep file key `claim`, study.schema.CLAIMS); a kind without
# one here (rank, gpu_budget) gets a line naming its done cells and figures.
SECTIONS = {"sources": sources_section, "transfer": transfer_section, "peft": peft_section, "scope": scope_section,
            "data_fraction": data_section}
CLAIM_TEXT = {  # what the paper claims, per kind: the "not measured" line names it beside the sweep's description
    "sources": "source policies (G1 Sonic/MLP/Transformer, Oli MLP/Transformer)",
    "transfer": "Any2Any vs Scratch: faster convergence, higher reward, held-out success and MPJPE",
    "peft": "LoRA vs aligned full FT at ~5 % of the parameters; Prefix least stable; alignment necessary",
    "scope": "injection scope S1-S9 (best scope on the dynamics-sensitive modules)",
    "rank": "LoRA rank",
    "data_fraction": "data efficiency (25-100 % of the clips)",
    "gpu_budget": "compute budget on 1/2/4 GPUs",
}


@dataclass(frozen=True)
class ClaimSweep:
    """What the Results block needs of a sweep file: its results folder, description and claim."""

    path: Path
    name: str
    description: str
    claim: str


def claim_sweeps(sweeps_dir: str | Path | None = None) -> list[ClaimSweep]:
    """The sweep files that measure a claim of the paper (a `claim` key), in claim order, then by name.

    Only the three top-level keys are read (``study sweep run`` checks the rest), so a report
    does not load the training stack."""
    folder = Path(sweeps_dir) if sweeps_dir is not None else paths.SWEEPS_DIR
    out = []
    for p in sorted(folder.glob("*.toml")):
        try:
            raw = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{p}: not valid TOML: {e}") from None
        claim, name, desc = check_claim(raw.get("claim", ""), str(p)), raw.get("name"), raw.get("description", "")
        if claim and not (isinstance(name, str) and name):
            raise ValueError(f"{p}: name = {name!r}; valid: the sweep's results folder, a non-empty word")
        if claim:
            out.append(ClaimSweep(path=p, name=name, description=str(desc), claim=claim))
    return sorted(out, key=lambda f: (CLAIMS.index(f.claim), f.name))


def claims_markdown(results_dir: str | Path, shown: str = "results", sweeps_dir: str | Path | None = None) -> str:
    """The Results section body: one block per measured claim, then what was not measured, for the
    sweep files of ``sweeps_dir`` (default ``sweeps/``) that name a claim. ``shown`` is how the text
    names ``results_dir`` (its path from the README)."""
    loaded = data.load_sweeps(results_dir)
    out, missing = [], {}  # claim -> the results folders of its sweeps without done cells
    for sf in claim_sweeps(sweeps_dir):
        sw = loaded.get(sf.name)
        if sw is not None and sw.cells.empty and sw.progress is not None:
            out += running_section(sf, sw, shown)
            continue
        if sw is None or sw.cells.empty or sw.curves is None:
            missing.setdefault(sf.claim, []).append(f"`{shown}/{sf.name}/`")
            continue
        if sf.claim in SECTIONS:
            sec = SECTIONS[sf.claim](sw) + failures_section(sw)
            if sf.claim == "sources" and sw.progress is not None and not sw.progress.empty:
                sec += progress_section(sf, sw, shown)
        else:
            sec = [f"### {sf.name}", "", f"{len(sw.cells)} done cell(s); figures in `{shown}/figures/{sf.name}/`.", ""]
        note = data.corpus_note(sw.cells)  # under the heading: what the section's cells trained on
        out += sec[:2] + [note, ""] + sec[2:] if note else sec
    if missing:  # one line a claim (each sweep file's description: sweeps/<name>.toml)
        out += ["### Not measured yet", "", *(f"- {CLAIM_TEXT[c]}: not measured (no done cells in {', '.join(f)})"
                                             for c, f in missing.items()), ""]
    return "\n".join(out).rstrip() + "\n"


def progress_section(sf: ClaimSweep, sw: data.Sweep, shown: str,
                     lead: str = "Held-out metrics at the iterations evaluated") -> list[str]:
    """Held-out metrics of a sweep's runs at every iteration evaluated (``report.progress``), done runs too."""
    md, tlabel = progress.table(sw)
    return [f"{lead} (`study sweep progress`; minutes: {tlabel}; {window_text(sw.progress)}; figure "
            f"`{shown}/figures/{sf.name}/progress.png`):", "", md.rstrip("\n"), ""]


def window_text(df) -> str:
    """How the rows' windows were cut ("windows of 10 s every 2.5 s"), each kind named where they differ;
    rows written before the stride was recorded: "windows back to back (stride not recorded)"."""
    if df is None or "window_stride_s" not in df.columns:
        return "windows back to back (stride not recorded)"
    kinds = []
    for w, st in df[["window_s", "window_stride_s"]].drop_duplicates().itertuples(index=False):
        kinds.append("windows back to back (stride not recorded)" if pd.isna(st) else f"windows of {w:g} s every {st:g} s")
    return "; ".join(sorted(set(kinds))) + (" (rows differ: compare within one)" if len(set(kinds)) > 1 else "")


def running_section(sf: ClaimSweep, sw: data.Sweep, shown: str) -> list[str]:
    """A claim whose sweep has no done cell yet but running ones evaluated between calls: their
    held-out metrics so far (``report.progress``)."""
    rule = [f"- {name}: {progress.stop_rule(run)}" for name, run in progress.runs_by_name(sw.progress)]
    return [f"### Running: {CLAIM_TEXT[sf.claim]} (sweep `{sf.name}`)", "",
            *progress_section(sf, sw, shown, "No cell is done yet. Held-out metrics of the running cells at the "
                                             "iterations evaluated so far"),
            *(rule if sf.claim == "sources" else []), ""]


def update_readme(readme: str | Path, body: str, block: str | None = None) -> bool:
    """Replace the text between the README's markers of ``block`` (``markers``) with ``body``;
    False when the markers are absent."""
    return replace_between(readme, *markers(block), body)


def replace_between(readme: str | Path, begin: str, end: str, body: str) -> bool:
    """Replace the text between the first ``begin`` and the ``end`` after it with ``body``; False when
    the markers are absent."""
    readme = Path(readme)
    text = readme.read_text()
    pat = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if not pat.search(text):
        return False
    readme.write_text(pat.sub(lambda _: f"{begin}\n{body}{end}", text, count=1))
    return True
