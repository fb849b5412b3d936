"""The README's Results block: claims beside measurements, values worked out by hand from the
synthetic results of test_plots (reward = 2 + 0.3 k + 0.1 it + 0.05 seed, 10 iterations, seeds 0, 1).

Reward differences carry Welch's interval over the two seeds: every cell's two seeds differ by 0.05,
so each side's variance of the mean is 0.05^2 / 2 / 2 = 0.000625, the difference's standard error
sqrt(2 x 0.000625) = 0.0354 with df = 2 (t = 4.303): +/- 0.152. Held-out rows hold per-clip outcomes
(test_plots._outcomes: 20 clips of 2 windows, the first ones in order succeed; tracked share and
MPJPE equal on every clip, so their intervals are points)."""

from study.evaluation import intervals
from study.report import claims
from test_plots import _cell, _outcomes, _write, make_results


def test_claims_values_by_hand(tmp_path):
    md = claims.claims_markdown(make_results(tmp_path / "results"))
    # g1->oli: LoRA is cell k=0, Scratch k=1 (+0.3). Early: first 3 iterations (0, 1, 2) -> 2.1 + 0.025;
    # final: the last iteration (9) -> 2.9 + 0.025. Scratch is higher on both by 0.3 +/- 0.152: disagrees.
    assert "| g1->oli | Scratch | 10 it x 64 envs x 2 seed(s) (15,360 env-steps per run) | 2.125 vs 2.425 " \
           "| disagrees: -0.300 [-0.452, -0.148] | 2.925 vs 3.225 | disagrees: -0.300 [-0.452, -0.148] |" in md
    # held-out static: success 0.5 + 0.05 seed (+0.05 k), window success 0.6 + 0.05 seed (+0.05 k),
    # window tracked 0.7 (+0.05 k), MPJPE 80 + seed (-5 k). Success: LoRA tracks clips 0-9 (seed 0), 0-10
    # (seed 1), Scratch 0-10, 0-11: they differ on clips 10 and 11 by half a clip each, -1/20 in all; a draw
    # differs by -(times clip 10 or 11 is drawn) / 40, Binomial(20, 0.1) / 40: P(0) = 0.12 -> the 97.5 %
    # end is 0; P(<= 4) = 0.957 < 0.975 <= P(<= 5) = 0.989 -> the 2.5 % end is -5/40. Windows: LoRA tracks
    # 24 / 26 of 40, Scratch 26 / 28: they differ on clips 12 and 13 (two windows each), the same sum.
    # Tracked share and MPJPE are the same on every clip: their differences are points, beyond noise.
    assert ("| g1->oli | Scratch | Upper-body moves (static) | 52.5 % [30.0, 75.0] sd 3.5 vs 57.5 % [37.5, 80.0] sd 3.5 "
            "| within noise: -5.0 [-12.5, +0.0] | 62.5 % [42.5, 82.5] sd 3.5 vs 67.5 % [47.5, 87.5] sd 3.5 "
            "| within noise: -5.0 [-12.5, +0.0] | 70.0 % [70.0, 70.0] sd 0.0 vs 75.0 % [75.0, 75.0] sd 0.0 "
            "| disagrees: -5.0 [-5.0, -5.0] | 80.5 [80.5, 80.5] sd 0.7 vs 75.5 [75.5, 75.5] sd 0.7 "
            "| disagrees: +5.0 [+5.0, +5.0] |") in md
    # peft: lora k=0 (6150 of 100000 params trainable), full align k=3, full no-align k=4; every curve
    # has slope 0.1, so every late s.d. is equal: Prefix is not *more* unstable, a tie.
    # columns: trainable, early, final, s.d. over seeds (0.05 / sqrt 2), late s.d.; peft has no eval.parquet
    assert ("| Any2Any (LoRA) | 6.15 % | 2.125 | 2.925 | 0.035 | 0.100 | not evaluated | not evaluated |") in md
    # LoRA minus 95 % of full FT: 2.925 - 0.95 x 3.825 = -0.709; standard error sqrt(0.000625 (1 + 0.95^2)),
    # Welch df 1.99: the interval is -0.709 +/- 0.149
    assert ("(final reward within 5 %: 2.925 vs 3.825) with 6.2 % of the parameters: disagrees: -0.709 "
            "[-0.858, -0.560] (LoRA minus 95 % of full FT)") in md
    assert ("Prefix is the least stable (largest s.d. over its last 25 % of iterations): tie (Prefix minus "
            "Full FT (no align))") in md
    assert ("alignment is necessary (aligned full FT above unaligned, final reward 3.825 vs 4.125): disagrees: "
            "-0.300 [-0.452, -0.148]") in md
    assert "aligned LoRA above unaligned" not in md  # the peft sweep here has no unaligned LoRA
    # scope: within the sweep, oli->luna mlp S1, S5, S7 are k=0, 1, 2, transformer k=3, 4, 5, scratch
    # (mlp) k=6. Final 2.925 + 0.3 k, early 2.125 + 0.3 k; held-out tracked 0.7 + 0.05 k (static).
    # The two seeds' finals differ by 0.05: sample s.d. 0.05 / sqrt(2) = 0.035.
    assert ("| S7 | actor: backbone, prop_in, out; critic: backbone | 6.15 % | 2.725 | 3.525 | 0.035 | 1 "
            "| 80.0 % [80.0, 80.0] sd 0.0 / 70.5 [70.5, 70.5] sd 0.7 |") in md
    assert "| S1 | actor: backbone; critic: none | 5.85 % | 2.125 | 2.925 | 0.035 | 3 |" in md
    assert "| Scratch | all (trained from scratch) | 100.00 % | 3.925 | 4.725 | 0.035 | - |" in md
    assert ("S7 has the highest early reward of the 3 scopes: agrees: +0.300 [+0.148, +0.452] (S7 minus S5; S7 "
            "ranks 1; best is S7 at 2.725)") in md
    assert ("noise: the best final reward is 0.000 above S7's; a scope's final reward varies by 0.035 "
            "over seeds (mean s.d.)") in md
    assert ("S7 has the highest final reward of the 3 scopes: agrees: +0.300 [+0.148, +0.452] (S7 minus S5; S7 "
            "ranks 1; best is S7 at 3.525)") in md
    assert "S7 above Scratch (final reward 3.525 vs 4.725): disagrees: -1.200 [-1.352, -1.048]" in md
    assert "S7 above S9" not in md  # no S9 cell: the check is not made
    # data_fraction: LoRA at 25/50/100 % is k=0, 1, 2, Scratch k=3, 4, 5; success 0.525 + 0.05 k - 0.1 j
    # (static j=0, lafan j=1), tracked 0.7 + 0.05 k - 0.1 j, MPJPE 80.5 - 5 k + j
    assert ("| 25 % | 2.925 vs 3.825 | 52.5 % [30.0, 75.0] sd 3.5 vs 67.5 % [47.5, 87.5] sd 3.5 "
            "| 70.0 % [70.0, 70.0] sd 0.0 vs 85.0 % [85.0, 85.0] sd 0.0 | 80.5 [80.5, 80.5] sd 0.7 vs 65.5 "
            "[65.5, 65.5] sd 0.7 | 42.5 % [22.5, 65.0] sd 3.5 vs 57.5 % [37.5, 80.0] sd 3.5 |") in md
    assert "Any2Any has a lower LAFAN MPJPE than Scratch at every fraction: disagrees (0 of 3)" in md
    assert "Any2Any has a higher final reward than Scratch at every fraction: disagrees (0 of 3)" in md
    # LAFAN success of LoRA at 25 % (k = 0: clips 0-7, 0-8) and 100 % (k = 2: 0-9, 0-10): +10 points, on
    # clips 8-10 (+1/2, +1, +1/2): a draw that takes none of them (P = 0.85^20 = 0.04) differs by 0
    assert ("on LAFAN, Any2Any's success rate rises with data (25 % -> 100 %: 42.5 % -> 52.5 %): within noise: "
            "+10.0 [+0.0, +22.5]") in md
    # sources: no done cell, one running cell evaluated at iterations 100, 200, 300 (test_plots._progress):
    # static success it / 1000, window success it / 500; 4096 envs x 24 steps an iteration; 0.6 s an iteration
    # on one GPU
    running = md.split("### Running: source policies (G1 Sonic/MLP/Transformer, Oli MLP/Transformer) "
                       "(sweep `sources`)")[1].split("###")[0]
    assert "minutes: GPU-minutes of training, compile included" in running
    assert "| g1->g1 mlp Scratch | Upper-body moves (static) | 300 | 29.5M | 3.0 | 30.0 % | 60.0 % |" in running
    assert "| g1->g1 mlp Scratch | LAFAN | 100 | 9.8M | 1.0 | 0.0 % | 10.0 % |" in running
    assert "- g1->g1 mlp Scratch: continue: window success LAFAN 50 %, Upper-body moves (static) 60 % (stop at 80 %" in running
    assert "`results/sources/`" not in md  # neither "not measured" nor anything else
    assert "results/scope/" not in md.split("### Not measured yet")[-1]  # scope has done cells


def test_readme_block_is_replaced_only_between_markers(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# T\n\nbefore\n{claims.BEGIN}\nold numbers\n{claims.END}\nafter\n")
    assert claims.update_readme(readme, "new\n")
    assert readme.read_text() == f"# T\n\nbefore\n{claims.BEGIN}\nnew\n{claims.END}\nafter\n"
    plain = tmp_path / "plain.md"
    plain.write_text("no markers\n")
    assert not claims.update_readme(plain, "x\n") and plain.read_text() == "no markers\n"
    md = claims.claims_markdown(tmp_path / "empty")
    assert md.startswith("### Not measured yet") and md.count("/`") == 12  # the sweeps/ files but smoke
    assert md.count("not measured (no done cells") == len({sf.claim for sf in claims.claim_sweeps()})  # one a claim
    # `study figures --readme` with no results at all still fills the block (everything not measured)
    import argparse

    from study.report import plots

    parser = argparse.ArgumentParser()
    plots.register_cli(parser.add_subparsers())
    args = parser.parse_args(["figures", "--results", str(tmp_path / "empty"), "--readme", str(readme)])
    assert args.func(args) == 0 and "### Not measured yet" in readme.read_text()
    args = parser.parse_args(["figures", "--results", str(tmp_path / "empty"), "--readme", str(plain)])
    assert args.func(args) == 2
    # a second results root fills its own block and names its own folder; the first block stays
    b, e = claims.markers("gpu")
    assert (b, e) == ("<!-- results:gpu:begin -->", "<!-- results:gpu:end -->")
    readme.write_text(readme.read_text() + f"{b}\n{e}\n")
    before = readme.read_text().split(b)[0]
    (tmp_path / "gpu").mkdir()
    args = parser.parse_args(["figures", "--results", str(tmp_path / "gpu"), "--readme", str(readme), "--block", "gpu"])
    assert args.func(args) == 0
    text = readme.read_text()
    assert text.split(b)[0] == before and "(no done cells in `gpu/transfer/`" in text.split(b)[1]
    args = parser.parse_args(["figures", "--results", str(tmp_path / "gpu"), "--readme", str(plain), "--block", "gpu"])
    assert args.func(args) == 2


def test_peft_table_checks_lora_alignment_and_held_out(tmp_path):
    """peft_mlp (same table as peft): an unaligned LoRA cell adds its alignment check; held-out columns
    come from eval.parquet. Cells k = 0 (LoRA no align), 1 (LoRA), 2 (scratch)."""
    cells = [_cell("peft_mlp", 0, method="lora", align=False), _cell("peft_mlp", 1, method="lora"),
             _cell("peft_mlp", 2, method="scratch", align=False, rank=0, scope="-")]
    _write(tmp_path, "peft_mlp", cells)
    md, missing = claims.claims_markdown(tmp_path).split("### Not measured yet")
    # LoRA k=1: final 2.9 + 0.3 + 0.025; static tracked 0.75, MPJPE 80 - 5 + 0.5; lafan (j=1) 0.65, 76.5
    assert ("| Any2Any (LoRA) | 6.15 % | 2.425 | 3.225 | 0.035 | 0.100 | 75.0 % [75.0, 75.0] sd 0.0 / 75.5 "
            "[75.5, 75.5] sd 0.7 | 65.0 % [65.0, 65.0] sd 0.0 / 76.5 [76.5, 76.5] sd 0.7 |") in md
    assert ("| LoRA (no align) | 6.15 % | 2.125 | 2.925 | 0.035 | 0.100 | 70.0 % [70.0, 70.0] sd 0.0 / 80.5 "
            "[80.5, 80.5] sd 0.7 |") in md
    assert ("alignment is necessary (aligned LoRA above unaligned, final reward 3.225 vs 2.925): agrees: +0.300 "
            "[+0.148, +0.452]") in md
    assert "aligned full FT" not in md and "Prefix is the least stable (" not in md  # no such cells
    assert "noise: a method's final reward varies by 0.035 over seeds (mean s.d.)" in md
    assert "results/peft_mlp/" not in missing and "results/peft/" in missing


def test_data_table_ties_when_no_method_succeeds(tmp_path):
    """data_fraction_mlp (the data table): all success rates 0 -> a tie, not a win; k = 0, 1 LoRA at
    50 / 100 %, k = 2, 3 Scratch."""
    import pandas as pd

    cells = [_cell("data_fraction_mlp", k, method=m, align=m == "lora", rank=8 if m == "lora" else 0,
                   scope="S7" if m == "lora" else "-", data_fraction=f)
             for k, (m, f) in enumerate((("lora", 0.5), ("lora", 1.0), ("scratch", 0.5), ("scratch", 1.0)))]
    _write(tmp_path, "data_fraction_mlp", cells)
    ev = pd.read_parquet(tmp_path / "data_fraction_mlp" / "eval.parquet").assign(success_rate=0.0)
    # the per-clip outcomes say the same as the column (the report checks they agree)
    ev["outcomes"] = [intervals.encode(_outcomes(r)) for r in ev.to_dict("records")]
    ev.to_parquet(tmp_path / "data_fraction_mlp" / "eval.parquet")
    md = claims.claims_markdown(tmp_path)
    assert "Any2Any has a higher LAFAN success rate than Scratch at every fraction: tie (0 of 2)" in md
    assert "on LAFAN, Any2Any's success rate rises with data (50 % -> 100 %: 0.0 % -> 0.0 %): tie" in md
    # tracked (lafan) 0.6 + 0.05 k: LoRA 60 -> 65 %, below Scratch's 70 / 75 %; the same on every clip
    assert ("| 50 % | 2.925 vs 3.525 | 0.0 % [0.0, 0.0] sd 0.0 vs 0.0 % [0.0, 0.0] sd 0.0 | 70.0 % [70.0, 70.0] sd 0.0 "
            "vs 80.0 % "
            "[80.0, 80.0] sd 0.0 | 80.5 [80.5, 80.5] sd 0.7 vs 70.5 [70.5, 70.5] sd 0.7 |") in md
    assert ("on LAFAN, Any2Any's window tracked share rises with data (50 % -> 100 %: 60.0 % -> 65.0 %): agrees: "
            "+5.0 [+5.0, +5.0]") in md


def test_claims_come_from_the_sweep_files(tmp_path):
    """A sweep file's `claim` key puts it in the Results block, in claim order; a file without one
    (smoke) is not a claim; an unknown claim is a one-line error naming the file and the valid ones."""
    import pytest

    from study import paths, schema

    real = claims.claim_sweeps()
    assert [f.name for f in real][:3] == ["sources", "transfer", "transfer_mlp"] and "smoke" not in {f.name for f in real}
    kinds = [f.claim for f in real]
    assert kinds == sorted(kinds, key=schema.CLAIMS.index)
    folder = tmp_path / "sweeps"
    folder.mkdir()
    text = (paths.SWEEPS_DIR / "rank.toml").read_text()
    (folder / "mine.toml").write_text(text.replace('name = "rank"', 'name = "mine"'))
    (folder / "smoke.toml").write_text((paths.SWEEPS_DIR / "smoke.toml").read_text())
    md = claims.claims_markdown(tmp_path / "empty", sweeps_dir=folder)
    assert md.count("not measured") == 1 and "- LoRA rank: not measured" in md and "`results/mine/`" in md
    (folder / "bad.toml").write_text(text.replace('claim = "rank"', 'claim = "speed"'))
    with pytest.raises(ValueError, match=r"bad.toml: claim = 'speed' is not a claim of the paper; valid: sources, "):
        claims.claim_sweeps(folder)


def test_one_sided_transfer_and_a_done_sources_progress(tmp_path):
    """A transfer sweep with Any2Any done and Scratch not yet: its done cell's numbers, the claim
    unchecked. A done source evaluated at several iterations keeps its progress table."""
    import pandas as pd
    from test_plots import _progress

    _write(tmp_path, "transfer_mlp", [_cell("transfer_mlp", 0),
                                      _cell("transfer_mlp", 1, method="scratch", align=False, rank=0, scope="-",
                                            status="running")])
    so = _cell("sources", 0, pair="g1->g1", backbone="mlp", method="scratch", align=False, rank=0, scope="-")
    _write(tmp_path, "sources", [so])
    pd.DataFrame(_progress(so)).to_parquet(tmp_path / "sources" / "progress.parquet")
    md = claims.claims_markdown(tmp_path)
    block = md.split("### Any2Any vs Scratch (sweep `transfer_mlp`)")[1].split("###")[0]
    assert "No pair has both methods done; the claim is not checked. Done so far:" in block
    # k = 0: reward at iteration 1 is 2.1 + 0.025, final (iteration 9) 2.9 + 0.025, episodes 10 + 9;
    # static success 0.5 + 0.025, window 0.6 + 0.025, MPJPE 80.5; LAFAN 0.1 lower, MPJPE 81.5
    assert ("| oli->luna | Any2Any (LoRA) | 10 it x 64 envs x 2 seed(s) (15,360 env-steps per run) | 2.125 | 2.925 "
            "| 19 | 52.5 % [30.0, 75.0] sd 3.5 / 62.5 % [42.5, 82.5] sd 3.5 / 80 [80, 80] sd 1 mm "
            "| 42.5 % [22.5, 65.0] sd 3.5 / 52.5 % [30.0, 75.0] sd 3.5 / 82 [82, 82] sd 1 mm |") in block
    assert "Scratch" not in block.split("Done so far:")[1]  # the running cell is not listed
    src = md.split("### Source policies (sweep `sources`)")[1].split("###")[0]
    assert "Held-out metrics at the iterations evaluated" in src and "### Running" not in md
    assert "| g1->g1 mlp Scratch | Upper-body moves (static) | 300 | 29.5M | 3.0 | 30.0 % | 60.0 % |" in src


def test_claims_against_both_scratches(tmp_path):
    """A transfer sweep with the released code's Scratch beside the paper's gets a row against each
    (cells k = 0 LoRA, 1 Scratch, 2 Scratch (release): final rewards 2.925, 3.225, 3.525)."""
    import pandas as pd

    from study.report import data

    root = tmp_path / "results"
    root.mkdir()
    cells = [_cell("transfer", 0, pair="g1->oli"),
             _cell("transfer", 1, pair="g1->oli", method="scratch", align=False, rank=0, scope="-"),
             _cell("transfer", 2, pair="g1->oli", method="scratch", align=False, rank=0, scope="-")]
    cells[1]["recipe"], cells[2]["recipe"] = "paper", "release"
    _write(root, "transfer", cells)
    sw = data.load_sweep(root, "transfer")
    assert list(sw.cells["base_label"]) == [data.ANY2ANY, data.SCRATCH, data.SCRATCH_RELEASE]
    md = "\n".join(claims.transfer_section(sw))
    assert "| g1->oli | Scratch | 10 it x 64 envs x 2 seed(s) (15,360 env-steps per run) | 2.125 vs 2.425 |" in md
    assert "| g1->oli | Scratch (release) | 10 it x 64 envs x 2 seed(s) (15,360 env-steps per run) | 2.125 vs 2.725 |" in md
    # a table written before the recipe column: every Scratch is the paper's
    pd.read_parquet(root / "transfer" / "cells.parquet").drop(columns=["recipe"]).to_parquet(
        root / "transfer" / "cells.parquet")
    assert set(data.load_sweep(root, "transfer").cells["base_label"]) == {data.ANY2ANY, data.SCRATCH}


def _ten_windows(row, won: int, n_won: int):
    """Row ``row`` with 5 clips of 2 windows: the first ``n_won`` clips and the first ``won`` windows tracked."""
    import numpy as np

    clips = tuple(f"c{i}" for i in range(5))
    units = {"clips": {"name": clips, "clip": np.arange(5), "success": (np.arange(5) < n_won).astype(float)},
             "windows": {"name": tuple(f"{c}[{a}:{a + 500}]" for c in clips for a in (0, 500)),
                         "clip": np.repeat(np.arange(5), 2), "success": (np.arange(10) < won).astype(float)}}
    for kind, n, pre in (("clips", 5, ""), ("windows", 10, "window_")):
        units[kind].update(success_release=units[kind]["success"], tracked=np.full(n, row[f"{pre}tracked_frac"]),
                           mpjpe_mm=np.full(n, row[f"{pre}mpjpe_mm"]))
    o = intervals.Outcomes(clips, units)
    return {**row, "n_clips": 5, "n_windows": 10, "success_rate": n_won / 5, "window_success_rate": won / 10,
            **intervals.row_intervals(o), "outcomes": intervals.encode(o)}


def test_one_window_of_ten_reads_within_noise(tmp_path):
    """Any2Any tracks 5 of 10 windows on every seed, Scratch 6 (one window of clip 2 more): -10 points,
    paired over the 5 clips [-30, 0] (test_intervals.test_one_window_of_ten_is_within_noise): within noise.
    Whole clips: Any2Any 1 of 5, Scratch 4 of 5: a draw differs by -(times clips 1-3 are drawn) / 5, which
    is below zero unless no draw takes them (P = 0.4^5 = 0.01 < 0.025): disagrees. Rows written before
    per-clip outcomes say so, and outcomes that do not give the column's value are an error naming the file."""
    import pandas as pd
    import pytest

    cells = [_cell("transfer", 0, pair="g1->oli"),
             _cell("transfer", 1, pair="g1->oli", method="scratch", align=False, rank=0, scope="-")]
    _write(tmp_path, "transfer", cells)
    path = tmp_path / "transfer" / "eval.parquet"
    ev = pd.read_parquet(path)
    ev = ev[ev["set"] == "static"]
    a2a = ev["cell_id"] == "transfer-000"
    rows = [_ten_windows(r, 5, 1) if is_a else _ten_windows(r, 6, 4) for r, is_a in zip(ev.to_dict("records"), a2a)]
    pd.DataFrame(rows).to_parquet(path)
    md = claims.claims_markdown(tmp_path)
    # Any2Any's windows per clip 2, 2, 1, 0, 0: a draw of none but clips 3 and 4 has P = 0.4^5 = 0.010, one
    # with a single window more 5 x 0.2 x 0.4^4 = 0.026: the 2.5 % end is 1 of 10
    assert "| 50.0 % [10.0, 90.0] sd 0.0 vs 60.0 % [20.0, 100.0] sd 0.0 | within noise: -10.0 [-30.0, +0.0] |" in md
    assert "| 20.0 % [0.0, 60.0] sd 0.0 vs 80.0 % [40.0, 100.0] sd 0.0 | disagrees: -60.0 [-100.0, -20.0] |" in md
    pd.DataFrame(rows).drop(columns=["outcomes"]).to_parquet(path)  # a table written before the column
    md = claims.claims_markdown(tmp_path)
    assert "| 50.0 % sd 0.0 vs 60.0 % sd 0.0 | no interval: -10.0 (no per-clip outcomes) |" in md
    bad = [{**r, "success_rate": 0.9} for r in rows]
    pd.DataFrame(bad).to_parquet(path)
    with pytest.raises(ValueError, match=r"transfer/eval.parquet: cell transfer-000 set static: field outcomes gives "
                                         r"success_rate 0.2, the column 0.9"):
        claims.claims_markdown(tmp_path)


def test_window_text_names_how_the_windows_were_cut():
    import pandas as pd

    assert claims.window_text(pd.DataFrame({"window_s": [10.0, 10.0], "window_stride_s": [2.5, 2.5]})) == \
        "windows of 10 s every 2.5 s"
    mixed = claims.window_text(pd.DataFrame({"window_s": [10.0, 10.0], "window_stride_s": [2.5, float("nan")]}))
    assert "windows of 10 s every 2.5 s" in mixed and "back to back" in mixed and "rows differ" in mixed
    assert claims.window_text(pd.DataFrame({"window_s": [10.0]})) == "windows back to back (stride not recorded)"


def test_subset_note_says_n_of_n():
    import pandas as pd

    rows = pd.DataFrame({"n_windows": [32, 32], "n_windows_all": [90, 90]})
    assert claims.subset_note(rows) == " (32 of 90 windows)"
    assert claims.subset_note(pd.DataFrame({"n_windows": [90], "n_windows_all": [90]})) == ""
    assert claims.subset_note(pd.DataFrame({"n_windows": [10]})) == ""  # written before the column
    assert claims.subset_note(pd.DataFrame({"n_windows": [10], "n_windows_all": [pd.NA]})) == ""
