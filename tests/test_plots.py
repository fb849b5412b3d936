"""Figures, tables and notebooks from a small synthetic results folder with the contract schema."""

import argparse
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from study.evaluation import intervals
from study.report import canvas, data, figures, plots, progress

ROOT = Path(__file__).resolve().parent.parent
TERMS = data.TERMS
ITERS = 10
SEEDS = (0, 1)
ENVS = 64


def _cell(sweep, i, pair="oli->luna", backbone="transformer", method="lora", align=True, rank=8,
          scope="S7", data_fraction=1.0, gpus=1, status="done"):
    src, tgt = pair.split("->")
    total = 100_000
    trainable = total if method in ("scratch", "full") else 5_000 + 100 * rank + 50 * int(scope[1:] if scope != "-" else 0)
    return {
        "sweep": sweep, "cell_id": f"{sweep}-{i:03d}", "group_id": f"{sweep}-g{i % 2}", "source": src,
        "target": tgt, "pair": pair, "backbone": backbone, "method": method, "align": align, "rank": rank,
        "scope": scope, "data_fraction": data_fraction, "gpus": gpus, "gpus_used": 1, "num_envs": ENVS * gpus,
        "iterations": ITERS, "seeds": ",".join(map(str, SEEDS)), "trainable_params": trainable,
        "total_params": total, "trainable_pct": 100.0 * trainable / total, "status": status,
        "reason": "" if status == "done" else "nan loss", "compile_s": 3.0 + i, "wall_s": 20.0 + i,
        "fps": 1000.0 * (150 + 7 * i), "git_rev": "abc1234", "config_json": json.dumps({"i": i}),
    }


def _curves(cell, k):
    rows = []
    for seed in SEEDS:
        for it in range(ITERS):
            r = {"sweep": cell["sweep"], "cell_id": cell["cell_id"], "seed": seed, "iteration": it,
                 "env_steps": (it + 1) * cell["num_envs"] * 24,
                 "reward_total": 2.0 + 0.3 * k + 0.1 * it + 0.05 * seed,
                 "episode_length": 10.0 + it, "fps": cell["fps"], "collect_s": 0.2 + 0.01 * k + 0.001 * it,
                 "learn_s": 0.1 + 0.02 * k + 0.002 * seed, "kl": 0.01, "lr": 3e-4, "value_loss": 1.0 / (it + 1),
                 "policy_loss": -0.01, "entropy": 1.0}
            for j, t in enumerate(TERMS):
                r[f"reward_{t}"] = 0.01 * (j + 1) + 0.02 * k + 0.003 * it + 0.001 * seed
            rows.append(r)
    return rows


N_CLIPS, N_WINDOWS = 20, 40  # every clip cut into two windows


def _outcomes(r):
    """Per-clip outcomes that give row ``r``'s rates and means: the first clips (windows) in order
    succeed, every clip (window) has the row's tracked share and MPJPE."""
    clips = tuple(f"clip{i:02d}" for i in range(N_CLIPS))
    units = {}
    for kind, n, pre in (("clips", N_CLIPS, ""), ("windows", N_WINDOWS, "window_")):
        won = round(n * r[f"{pre}success_rate"])
        units[kind] = {"name": clips if kind == "clips" else tuple(f"{c}[{a}:{a + 500}]" for c in clips for a in (0, 500)),
                       "clip": np.arange(n) // (n // N_CLIPS), "success": (np.arange(n) < won).astype(float),
                       "success_release": (np.arange(n) < won).astype(float),
                       "tracked": np.full(n, r[f"{pre}tracked_frac"]), "mpjpe_mm": np.full(n, r[f"{pre}mpjpe_mm"])}
    return intervals.Outcomes(clips, units)


def _eval(cell, k, sets=("static", "lafan", "train")):
    rows = []
    for seed in SEEDS:
        for j, s in enumerate(sets):
            r = {"sweep": cell["sweep"], "cell_id": cell["cell_id"], "seed": seed, "set": s, "n_clips": N_CLIPS,
                 "success_rate": min(1.0, 0.5 + 0.05 * k + 0.05 * seed - 0.1 * j),
                 "tracked_frac": min(1.0, 0.6 + 0.05 * k - 0.1 * j),
                 "mpjpe_mm": 80.0 - 5 * k + seed + j, "base_pos_err_cm": 12.0 - k + 0.5 * seed,
                 "base_ori_err_deg": 8.0 - 0.5 * k, "smoothness_mm_per_frame": 30.0 - k,
                 "n_left_out": 0, "n_windows": N_WINDOWS,
                 "window_success_rate": min(1.0, 0.6 + 0.05 * k + 0.05 * seed - 0.1 * j),
                 "window_tracked_frac": min(1.0, 0.7 + 0.05 * k - 0.1 * j),
                 "window_mpjpe_mm": 70.0 - 5 * k + seed + j}
            o = _outcomes(r)
            rows.append({**r, **intervals.row_intervals(o), "outcomes": intervals.encode(o)})
    return rows


def _write(root, sweep, cells, with_eval=True):
    folder = root / sweep
    folder.mkdir(parents=True)
    curves, ev = [], []
    for k, c in enumerate(cells):
        if c["status"] != "done":
            continue
        curves += _curves(c, k)
        ev += _eval(c, k)
    pd.DataFrame(cells).to_parquet(folder / "cells.parquet")
    pd.DataFrame(curves).to_parquet(folder / "curves.parquet")
    if with_eval:
        pd.DataFrame(ev).to_parquet(folder / "eval.parquet")


def make_results(root: Path) -> Path:
    """Several sweeps covering every figure; the peft sweep has no eval.parquet."""
    root.mkdir(parents=True, exist_ok=True)
    i = iter(range(1000))
    tr = []
    for pair in ("g1->oli", "oli->luna"):
        tr.append(_cell("transfer", next(i), pair=pair))
        tr.append(_cell("transfer", next(i), pair=pair, method="scratch", align=False, rank=0, scope="-"))
    tr.append(_cell("transfer", next(i), pair="g1->oli", method="full", status="failed"))
    _write(root, "transfer", tr)
    pe = [_cell("peft", next(i), method=m, align=a, rank=r, scope=s) for m, a, r, s in (
        ("lora", True, 8, "S7"), ("adapter", True, 8, "S7"), ("prefix", True, 8, "S7"),
        ("full", True, 0, "-"), ("full", False, 0, "-"), ("scratch", False, 0, "-"))]
    _write(root, "peft", pe, with_eval=False)
    sc = [_cell("scope", next(i), backbone=b, scope=s) for b in ("mlp", "transformer") for s in ("S1", "S5", "S7")]
    sc.append(_cell("scope", next(i), backbone="mlp", method="scratch", align=False, rank=0, scope="-"))
    _write(root, "scope", sc)
    df = [_cell("data_fraction", next(i), method=m, align=m == "lora", rank=8 if m == "lora" else 0,
                scope="S7" if m == "lora" else "-", data_fraction=f, pair="g1->oli")
          for m in ("lora", "scratch") for f in (0.25, 0.5, 1.0)]
    _write(root, "data_fraction", df)
    gp = [_cell("gpu_budget", next(i), method=m, align=m == "lora", rank=8 if m == "lora" else 0,
                scope="S7" if m == "lora" else "-", gpus=g, pair="g1->oli")
          for m in ("lora", "scratch") for g in (1, 2)]
    _write(root, "gpu_budget", gp)
    rk = [_cell("rank", next(i), rank=r) for r in (4, 16)]
    _write(root, "rank", rk)
    so = _cell("sources", next(i), pair="g1->g1", backbone="mlp", method="scratch", align=False, rank=0, scope="-",
               status="running")
    (root / "sources").mkdir()
    pd.DataFrame([so]).to_parquet(root / "sources" / "cells.parquet")
    pd.DataFrame(_progress(so)).to_parquet(root / "sources" / "progress.parquet")
    return root


PROGRESS_ITS = (100, 200, 300)


def _progress(cell):
    """A running source evaluated at three iterations (study sweep progress): success rises."""
    rows = []
    for it in PROGRESS_ITS:
        for j, s in enumerate(("static", "lafan")):
            r = {k: v for k, v in _eval(cell, 0, sets=(s,))[0].items()  # as written before per-clip outcomes
                 if k not in (*intervals.INTERVAL_COLUMNS, "outcomes")}
            r.update(iteration=it, env_steps=it * 4096 * 24.0, train_s=0.6 * it, gpus_used=1,
                     success_rate=it / 1000 - 0.1 * j, window_success_rate=it / 500 - 0.1 * j)
            rows.append(r)
    return rows


@pytest.fixture(scope="session")  # built once per worker (a module fixture is rebuilt after another module's tests)
def results(tmp_path_factory):
    return make_results(tmp_path_factory.mktemp("r") / "results")


def _render_keeping_figures(results, out, sweeps=None, kinds=None):
    """``plots.figures`` (or, with ``kinds``, ``figures.render`` of those kinds), keeping each saved
    Figure by (sweep, file stem): what a figure shows is read off its axes."""
    figs = {}
    save = canvas.save

    def keep(fig, folder, stem, tight=False):
        figs[(Path(folder).name, stem)] = fig
        return save(fig, folder, stem, tight)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(canvas, "save", keep)
        if kinds is None:
            out = plots.figures(results, out, sweeps)
        else:
            out = figures.render(data.load_sweeps(results, sweeps), out, kinds)
    return out, figs


@pytest.fixture(scope="module")
def rendered_and_figs(results):
    return _render_keeping_figures(results, results / "figures")


@pytest.fixture(scope="module")
def rendered(rendered_and_figs):
    return rendered_and_figs[0]


@pytest.fixture(scope="module")
def figs(rendered_and_figs):
    return rendered_and_figs[1]


def test_labels_and_loading(results):
    sw = data.load_sweep(results, "transfer")
    assert sw.n_cells == 5 and len(sw.cells) == 4  # the failed cell is left out
    assert set(sw.cells["label"]) == {"Any2Any (LoRA)", "Scratch"}
    assert set(sw.curves["cell_id"]) == set(sw.cells["cell_id"])
    sc = data.load_sweep(results, "scope")
    assert {"Any2Any (LoRA) S1", "Any2Any (LoRA) S5", "Any2Any (LoRA) S7", "Scratch"} == set(sc.cells["label"])
    assert data.find_sweeps(results) == ["data_fraction", "gpu_budget", "peft", "rank", "scope", "sources", "transfer"]
    so = data.load_sweep(results, "sources")
    assert so.cells.empty and so.curves is None and len(so.progress) == 2 * len(PROGRESS_ITS)
    assert set(so.progress["status"]) == {"running"} and set(so.progress["base_label"]) == {"Scratch"}
    with pytest.raises(ValueError):
        data.method_label("lorax", True)


def test_figures_written(results, rendered):
    assert all(p.is_file() and p.stat().st_size > 0 for p in rendered)
    kinds = {a.kind for a in rendered.artifacts}
    assert kinds == set(data.KINDS)
    names = {(a.sweep, a.name) for a in rendered.artifacts}
    for s in ("static", "lafan"):
        for pair in ("g1-oli", "oli-luna"):
            assert ("transfer", f"radar_{pair}_{s}") in names
    assert ("transfer", "curves_g1-oli") in names
    assert {("scope", "scope_oli-luna_mlp"), ("scope", "scope_oli-luna_transformer")} <= names
    assert ("peft", "peft_oli-luna") in names
    assert ("data_fraction", "data_fraction_g1-oli") in names
    assert ("gpu_budget", "gpu_budget_g1-oli") in names
    assert ("rank", "rank_oli-luna") in names
    for a in rendered.artifacts:
        exts = {p.suffix for p in a.paths}
        assert exts == {"cost": {".md", ".tex"}, "progress": {".png", ".pdf", ".md"}}.get(a.kind, {".png", ".pdf"})
    assert ("sources", "progress") in names  # drawn although no cell of that sweep is done
    # Absent data is reported, not drawn; figures a grid does not call for are not listed.
    assert rendered.skipped == ["radar [peft]: no eval.parquet", "sources: no done cells (1 in cells.parquet)"]
    assert not any(a.sweep == "peft" and a.kind == "radar" for a in rendered.artifacts)


def test_readme(results, rendered):
    readme = results / "README.md"
    assert readme == rendered[-1] and readme.is_file()
    text = readme.read_text()
    for a in rendered.artifacts:
        if a.kind != "cost":
            rel = f"figures/{a.sweep}/{a.name}.png"
            assert f"]({rel})" in text and (results / rel).is_file()
    assert "4 of 5 cells done" in text and "failed (nan loss)" in text
    assert "## Not rendered" in text and "radar [peft]: no eval.parquet" in text


def test_progress_plots_each_evaluation_against_env_steps_and_gpu_minutes(figs, results):
    fig = figs[("sources", "progress")]
    axes = _axes(fig)  # rows: window success, whole-clip success, window MPJPE; columns: env-steps, minutes
    static = [ln for ln in axes[0].get_lines() if "Upper-body" in (ln.get_label() or "")]
    assert len(static) == 1
    x, y = static[0].get_data()
    np.testing.assert_allclose(x, [it * 4096 * 24 / 1e6 for it in PROGRESS_ITS])
    np.testing.assert_allclose(y, [100 * it / 500 for it in PROGRESS_ITS])
    x_min, _ = axes[1].get_lines()[0].get_data()
    np.testing.assert_allclose(x_min, [0.6 * it / 60 for it in PROGRESS_ITS])  # train_s x 1 GPU, in minutes
    assert axes[1].get_xlabel() == "" and axes[-1].get_xlabel().startswith("GPU-minutes")
    table = (results / "figures" / "sources" / "progress.md").read_text().splitlines()
    assert len(table) == 2 + 2 * len(PROGRESS_ITS)
    assert any(r.startswith("| g1->g1 mlp Scratch | Upper-body moves (static) | 300 | 29.5M | 3.0 | 30.0 % | 60.0 % |")
               for r in table)


def test_device_minutes_label_what_the_minutes_count():
    prog = pd.DataFrame({"train_s": [120.0, 60.0], "gpus_used": [2, 2]})
    m, label = progress.device_minutes(prog)
    np.testing.assert_allclose(m, [4.0, 2.0])  # wall seconds x GPUs / 60
    assert label.startswith("GPU-minutes")
    assert progress.device_minutes(prog.assign(gpus_used=0))[1].startswith("CPU minutes")
    np.testing.assert_allclose(progress.device_minutes(prog.assign(gpus_used=0))[0], [2.0, 1.0])
    assert progress.device_minutes(prog.assign(gpus_used=[0, 1]))[1].startswith("device-minutes")


def _numbers(line):
    return [float(x) for x in re.findall(r"-?\d+\.\d+", line.replace("**", ""))]


def test_cost_table_numbers_match_fixture(results, rendered):
    md = (results / "figures" / "peft" / "cost_oli-luna.md").read_text()
    rows = {l.split("|")[1].strip(): l for l in md.splitlines()[2:]}
    assert list(rows) == ["Any2Any (LoRA)", "Adapter", "Prefix", "Full FT (align)", "Full FT (no align)", "Scratch"]
    cells = pd.read_parquet(results / "peft" / "cells.parquet")
    curves = pd.read_parquet(results / "peft" / "curves.parquet")
    labels = {("lora", True): "Any2Any (LoRA)", ("adapter", True): "Adapter", ("prefix", True): "Prefix",
              ("full", True): "Full FT (align)", ("full", False): "Full FT (no align)", ("scratch", False): "Scratch"}
    for _, c in cells.iterrows():
        cv = curves[curves["cell_id"] == c["cell_id"]]
        last = cv[cv["iteration"] == cv["iteration"].max()]
        want = [c["trainable_pct"], c["fps"] / 1e3, cv["collect_s"].mean(), cv["learn_s"].mean(),
                last["reward_joint_pos"].mean(), last["reward_total"].mean()]
        decimals = (2, 1, 3, 3, 3, 2)  # the table's display precision
        got = _numbers(rows[labels[(c["method"], bool(c["align"]))]])
        assert len(got) == len(want)
        for g, w, d in zip(got, want, decimals):
            assert abs(g - w) <= 0.5 * 10.0**-d + 1e-12, (g, w, d)
    tex = (results / "figures" / "peft" / "cost_oli-luna.tex").read_text()
    assert r"\toprule" in tex and r"\textbf{" in tex and "Any2Any (LoRA)" in tex
    # The README embeds the same table.
    assert md in (results / "README.md").read_text()


def test_radar_scores_outward_is_better():
    # axes: success, window success (higher is better), MPJPE, base pos, base ori, smoothness (lower)
    raw = np.array([[0.9, 0.8, 50.0, 8.0, 5.0, 20.0], [0.6, 0.4, 100.0, 10.0, 5.0, 40.0]])
    s = figures._radar_scores(raw)
    np.testing.assert_allclose(s[0], [1, 1, 1, 1, 1, 1])
    np.testing.assert_allclose(s[1], [2 / 3, 0.5, 0.5, 0.8, 1.0, 0.5])


def test_empty_results_and_cli(tmp_path, capsys):
    out = plots.figures(tmp_path / "none", tmp_path / "none" / "figures")
    assert out.skipped and "no sweep found" in out.skipped[0]
    assert (tmp_path / "none" / "README.md").is_file()
    parser = argparse.ArgumentParser()
    plots.register_cli(parser.add_subparsers())
    res = make_results(tmp_path / "results")
    args = parser.parse_args(["figures", "--results", str(res), "--out", str(tmp_path / "figs"),
                              "--sweep", "rank", "--sweep", "peft"])
    assert args.func(args) == 0
    assert (tmp_path / "figs" / "rank" / "rank_oli-luna.png").is_file()
    assert (tmp_path / "figs" / "README.md").is_file()  # out is outside results: README beside the figures
    assert not (tmp_path / "figs" / "transfer").exists()
    args = parser.parse_args(["figures", "--results", str(res), "--sweep", "nope"])
    assert args.func(args) == 2


def test_notebooks_execute(results, tmp_path):
    nbs = sorted((ROOT / "analysis").glob("*.ipynb"))
    assert {p.name for p in nbs} >= {"transfer.ipynb", "ablations.ipynb", "efficiency.ipynb"}
    for p in nbs:
        import nbformat

        nb = nbformat.read(p, as_version=4)
        assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code")
    done = plots.run_notebooks(nbs, results_dir=results, out_dir=tmp_path / "nbfig", timeout=120)
    assert done == nbs
    assert (tmp_path / "nbfig" / "transfer" / "radar_g1-oli_lafan.png").is_file()
    assert (tmp_path / "nbfig" / "data_fraction" / "data_fraction_g1-oli.png").is_file()
    assert (tmp_path / "nbfig" / "peft" / "cost_oli-luna.md").is_file()
    # With no parquet at all they still run, and say what is missing.
    plots.run_notebooks(nbs, results_dir=tmp_path / "empty", out_dir=tmp_path / "nbfig2", timeout=120)
    assert not (tmp_path / "nbfig2").exists()


def test_saved_figures_are_byte_identical_across_runs(tmp_path):
    """No creation date in the PDFs: rendering the same data twice writes the same bytes."""
    import time

    import matplotlib.pyplot as plt

    digests = []
    for run in range(2):
        fig, ax = plt.subplots()
        ax.plot([1.0, 2.0, 4.0])
        digests.append([p.read_bytes() for p in canvas.save(fig, tmp_path / str(run), "curve")])
        plt.close(fig)
        time.sleep(1.1)  # a date with one-second resolution would differ
    assert digests[0] == digests[1]


# ----------------------------------------------------------------------------- what the figures show


def _axes(fig):
    return [ax for ax in fig.axes if ax.get_visible()]


def test_every_plot_has_a_y_label(figs):
    kinds = {stem.split("_")[0] for _, stem in figs}
    assert kinds >= {"radar", "curves", "data", "gpu", "scope", "peft", "rank"}
    for key, fig in figs.items():
        for ax in _axes(fig):
            assert ax.get_ylabel().strip(), f"{key}: an axes titled {ax.get_title()!r} has no y label"


def test_penalties_are_negative_contributions(figs, results):
    fig = figs[("transfer", "curves_g1-oli")]
    by_title = {ax.get_title(): ax for ax in _axes(fig)}
    from study.rl.rewards import RewardConfig

    w = RewardConfig().weights
    penalties = [t for t in data.TERMS if w[t] < 0]
    assert set(penalties) == {"action_rate", "joint_limit"}
    cells = pd.read_parquet(results / "transfer" / "cells.parquet")
    curves = pd.read_parquet(results / "transfer" / "curves.parquet")
    cid = cells[(cells["pair"] == "g1->oli") & (cells["method"] == "lora")]["cell_id"].iloc[0]
    for t in data.TERMS:
        name = t.replace("_", " ")
        ax = next(a for title, a in by_title.items() if title.startswith(name + " "))
        title = ax.get_title()
        line = next(l for l in ax.get_lines() if l.get_label() == "Any2Any (LoRA)")
        raw = curves[curves["cell_id"] == cid].groupby("iteration")[f"reward_{t}"].mean().to_numpy()
        y = np.asarray(line.get_ydata(), dtype=float)
        if t in penalties:
            assert "penalty" in title and ax.get_ylabel().startswith("weight x term"), title
            np.testing.assert_allclose(y, w[t] * raw, rtol=1e-9)
            assert np.all(y <= 0) and ax.get_ylim()[1] >= 0  # drawn below zero, zero in view
        else:
            assert "penalty" not in title, title
            np.testing.assert_allclose(y, raw, rtol=1e-9)
            assert np.all(y >= 0)


def test_reward_weights_read_per_cell():
    cells = pd.DataFrame({"cell_id": ["a", "b"], "config_json": [
        json.dumps({"cell": {"env": {"rewards": {"weights": {"action_rate": -0.5}}}}}), json.dumps({"i": 1})]})
    w = data.reward_weights(cells)
    assert w.loc["a", "action_rate"] == -0.5 and w.loc["a", "joint_limit"] == -10.0
    assert w.loc["b", "action_rate"] == -0.1 and w.loc["b", "joint_pos"] == 1.0


def test_bars_start_at_zero(figs):
    bar_axes = [(key, ax) for key, fig in figs.items() for ax in _axes(fig) if ax.containers and any(
        type(c).__name__ == "BarContainer" for c in ax.containers)]
    assert {key for key, _ in bar_axes} >= {("scope", "scope_oli-luna_mlp"), ("scope", "scope_oli-luna_transformer")}
    for key, ax in bar_axes:
        lo, hi = ax.get_ylim()
        heights = [r.get_height() for c in ax.containers if type(c).__name__ == "BarContainer" for r in c]
        assert all(r.get_y() == 0 for c in ax.containers if type(c).__name__ == "BarContainer" for r in c)
        assert lo <= 0 <= hi, (key, lo, hi)
        if min(heights) >= 0:
            assert lo == 0, (key, ax.get_title(), lo)
        # each bar's value is printed on it
        texts = {t.get_text() for t in ax.texts}
        assert all(f"{h:.3f}" in texts for h in heights), (key, texts)


def _heldout_results(root, pair, source=None):
    i = iter(range(1000))
    cells = [_cell("transfer", next(i), pair=pair, data_fraction=f) for f in (0.5, 1.0)]
    cells += [_cell("transfer", next(i), pair=pair, method="scratch", align=False, rank=0, scope="-",
                    data_fraction=f) for f in (0.5, 1.0)]
    _write(root, "transfer", cells)
    if source is not None:
        ev = pd.read_parquet(root / "transfer" / "eval.parquet")
        ev["source"] = source
        ev.to_parquet(root / "transfer" / "eval.parquet")
    return root


def _legends(fig):
    """Every legend of a figure: its axes' and the figure's own."""
    return [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None] + list(fig.legends)


def _texts(fig):
    out = [t.get_text() for t in fig.texts] + [ax.get_title() for ax in fig.axes]
    for leg in _legends(fig):
        out += [leg.get_title().get_text()] + [t.get_text() for t in leg.get_texts()]
    return out


@pytest.mark.parametrize("pair, source, expect", [
    ("toy_a->toy_b", None, "synthetic"),  # no source column: a built-in robot's sets are synthetic
    ("g1->oli", "synthetic", "synthetic"),
    ("g1->oli", "real+synthetic", "partly synthetic"),
    ("g1->oli", "retargeted", None),
    ("g1->oli", None, None),  # unknown: named as usual
])
def test_synthetic_heldout_sets_are_named(tmp_path, pair, source, expect):
    res = _heldout_results(tmp_path / "results", pair, source)
    out, figs = _render_keeping_figures(res, tmp_path / "figs", kinds=("radar", "data_fraction"))
    radars = {k: f for k, f in figs.items() if k[1].startswith("radar_")}
    assert len(radars) == 2 and ("transfer", f"data_fraction_{pair.replace('->', '-')}") in figs
    checked = {**radars, "df": figs[("transfer", f"data_fraction_{pair.replace('->', '-')}")]}
    for key, fig in checked.items():
        texts = " | ".join(_texts(fig))
        titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
        legends = [leg.get_title().get_text() for leg in _legends(fig)]
        if expect is None:
            assert "synthetic" not in texts, (key, texts)
            assert "Upper-body moves (static)" in texts or "LAFAN" in texts
        else:
            assert any(expect in t for t in titles), (key, titles)
            assert any(expect in t for t in legends), (key, legends)
            if expect == "synthetic":
                assert "Upper-body" not in texts and "LAFAN" not in texts, (key, texts)
    caps = " ".join(a.caption for a in out.artifacts if a.kind in ("radar", "data_fraction"))
    assert ("synthetic" in caps) == (expect is not None)


def test_rendered_pdfs_are_byte_identical(results, rendered, tmp_path):
    """The real figures (text, bars, bands, polar axes) render the same PDF bytes again."""
    again = figures.render(data.load_sweeps(results, ["scope"]), tmp_path, ("radar", "curves", "scope"))
    pdfs = [p for p in again.paths() if p.suffix == ".pdf"]
    assert len(pdfs) >= 5
    first = {(p.parent.name, p.name): p for p in rendered if p.suffix == ".pdf"}
    for p in pdfs:
        assert p.read_bytes() == first[(p.parent.name, p.name)].read_bytes(), p.name


@pytest.mark.parametrize("static, lafan, verdict", [
    ([0.5, 0.8, 0.9], [0.4, 0.7, 0.8], "stop: window success LAFAN 80 %, Upper-body moves (static) 90 %, at least 80 %"),
    ([0.5, 0.8, 0.9], [0.4, 0.7, 0.79], "continue: window success LAFAN 79 %, Upper-body moves (static) 90 %"),
    # LAFAN's best before the last two evaluations is 0.6; they reach 0.6 and 0.5: no rise there, but
    # static rises (0.7 -> 0.75): continue
    ([0.5, 0.7, 0.7, 0.75], [0.3, 0.6, 0.6, 0.5], "continue:"),
    ([0.5, 0.7, 0.7, 0.7], [0.3, 0.6, 0.6, 0.5], "stop: window success LAFAN 50 %, Upper-body moves (static) 70 %, no rise"),
    ([0.5, 0.7], [0.3, 0.3], "continue:"),  # two evaluations: nothing before them to compare with
])
def test_stop_rule_of_the_source_step(static, lafan, verdict):
    rows = [{"set": s, "iteration": 100 * (i + 1), "window_success_rate": v}
            for s, vals in (("static", static), ("lafan", lafan)) for i, v in enumerate(vals)]
    assert progress.stop_rule(pd.DataFrame(rows)).startswith(verdict)


def test_index_between_markers_keeps_the_hand_written_rest(tmp_path):
    """A README with the figure-index markers keeps what is outside them; the index goes between
    them with its headings one level down, and a second render replaces it."""
    readme = tmp_path / "README.md"
    readme.write_text("# GPU runs\n\nThe queue.\n\n<!-- figures:begin -->\nold index\n<!-- figures:end -->\n\nRecord.\n")
    plots._place(readme, ["# Results", "", "## sweep_a", "", "![x](figures/x.png)"])
    plots._place(readme, ["# Results", "", "## sweep_b", ""])
    assert readme.read_text() == ("# GPU runs\n\nThe queue.\n\n<!-- figures:begin -->\n## Results\n\n### sweep_b\n"
                                  "<!-- figures:end -->\n\nRecord.\n")
    plain = tmp_path / "plain.md"
    plots._place(plain, ["# Results", "", "## s"])
    assert plain.read_text() == "# Results\n\n## s"


def test_radar_captions_and_axes_match_the_parquet(results, rendered, figs):
    """Every number of a radar's caption is the parquet's: each method's mean over seeds of success, window
    success and MPJPE, and the 95 % interval pooled over seeds from the rows' per-clip outcomes; the axis
    labels show both rates in % (the raw value as eval.parquet has it, times 100)."""
    ev = pd.read_parquet(results / "transfer" / "eval.parquet")
    cells = pd.read_parquet(results / "transfer" / "cells.parquet")
    num = r"(-?\d+\.\d)"
    pat = re.compile(rf"success {num} % \[{num}, {num}\] vs {num} % \[{num}, {num}\], window success {num} % "
                     rf"\[{num}, {num}\] vs {num} % \[{num}, {num}\], MPJPE {num} \[{num}, {num}\] vs {num} "
                     rf"\[{num}, {num}\] mm\.$")
    radars = [a for a in rendered.artifacts if a.kind == "radar" and a.sweep == "transfer"]
    assert len(radars) == 4
    for a in radars:
        pair = next(p for p in ("g1->oli", "oli->luna") if a.name.startswith(f"radar_{p.replace('->', '-')}_"))
        s = a.name.rsplit("_", 1)[1]
        got = [float(x) for x in pat.search(a.caption).groups()]
        want = []
        for col, scale in (("success_rate", 100.0), ("window_success_rate", 100.0), ("mpjpe_mm", 1.0)):
            for method in ("lora", "scratch"):
                cid = cells.loc[(cells["pair"] == pair) & (cells["method"] == method), "cell_id"].iloc[0]
                rows = ev[(ev["cell_id"] == cid) & (ev["set"] == s)]
                runs = [intervals.decode(t) for t in rows["outcomes"]]
                _, lo, hi = intervals.pooled(*intervals.aligned(runs, col))
                want += [scale * rows[col].mean(), scale * lo, scale * hi]
        np.testing.assert_allclose(got, want, atol=0.05 + 1e-9)
        ticks = [t.get_text() for t in figs[("transfer", a.name)].axes[0].get_xticklabels()]
        rates = {t.split("\n")[0]: [float(v) for v in t.split("\n")[1].split(" | ")] for t in ticks}
        assert rates["Success rate (%)"] == [round(got[0], 1), round(got[3], 1)]
        assert rates["Window success (%)"] == [round(got[6], 1), round(got[9], 1)]
        assert rates["MPJPE (mm)"] == [round(got[12], 1), round(got[15], 1)]


def test_radar_legend_clears_the_title_and_labels(figs):
    """The legend sits below the polar axes, apart from the title and every axis label."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = figs[("transfer", "radar_g1-oli_static")]
    FigureCanvasAgg(fig).draw()
    r = fig.canvas.get_renderer()
    leg = fig.legends[0].get_window_extent(r)
    ax = fig.axes[0]
    others = [ax.title.get_window_extent(r), ax.yaxis.label.get_window_extent(r),
              *(t.get_window_extent(r) for t in ax.get_xticklabels())]
    assert not any(leg.overlaps(o) for o in others)
