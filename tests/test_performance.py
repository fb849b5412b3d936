"""The README's Performance block (study.report.performance) comes from measurement files only:
benchmark JSON rows and the training attempts of sweep runs, by hand."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from study import cli
from study.report import performance

ROOT = Path(__file__).resolve().parent.parent


def _bench(folder: Path) -> None:
    folder.mkdir(parents=True)
    env = {"device": "NVIDIA H200", "date": "2026-12-25 10:00"}
    (folder / "train_g1_mlp.json").write_text(json.dumps({"env": env, "robot": "g1", "backbone": "mlp", "rows": [
        {"batch": 4096, "obs": "paper", "resets": "step", "train_env_steps_per_s": 193200.0,
         "physics_control_steps_per_s": 287800.0, "ratio_train_to_physics": 0.6713, "compile_s": 61.4,
         "peak_gib": 5.25, "profile": {"shares": {"physics": 0.66, "obs_ref_reward": 0.14, "policy_forward": 0.0,
                                                  "ppo_update": 0.21}, "rest_share": -0.01}}]}))
    (folder / "physics.json").write_text(json.dumps({"env": env, "rows": [
        {"robot": "h1", "batch": 4096, "control_steps_per_s": 416231.0, "compile_s": 12.7, "contacts": "body+feet"}]}))


def _run(results: Path, attempts: list[dict]) -> None:
    run = results / "transfer_mlp" / "runs" / "lora-h1"
    run.mkdir(parents=True)
    members = [{"num_envs": 2048, "ppo": {"num_steps": 24}}] * 3
    (run / "group.json").write_text(json.dumps({"members": members}))
    (run / "attempts.jsonl").write_text("".join(json.dumps(a) + "\n" for a in attempts))


def test_performance_block_from_bench_files_and_attempts(tmp_path):
    _bench(tmp_path / "bench")
    # 250 iterations of 3 x 2048 envs x 24 steps; the first inside startup_s: 249 x 147456 / (197.4 - 99.2) s
    _run(tmp_path / "gpu", [{"from": 0, "to": 250, "wall_s": 197.4, "compile_s": 66.5, "startup_s": 99.2,
                             "device": "NVIDIA H200"},
                            {"from": 250, "to": 260, "wall_s": 30.0, "compile_s": 16.8}])  # no startup, no device
    md = performance.performance_markdown([tmp_path / "bench"], [tmp_path / "gpu"])
    lines = md.splitlines()
    train = next(l for l in lines if l.startswith("| NVIDIA H200 | 2026-12-25 10:00 | g1 mlp | 4096"))
    assert "| 193.2k | 287.8k | 0.67 | 61.4 | 5.2 |" in train
    assert "| NVIDIA H200 | g1 | 4096 | 66 % | 14 % | 0 % | 21 % | -1 % |" in lines
    assert any(l.startswith("| NVIDIA H200 | 2026-12-25 10:00 | h1 | 4096 | body+feet | 416.2k | 12.7 |") for l in lines)
    rate = 249 * 3 * 2048 * 24 / (197.4 - 99.2)
    att = [l for l in lines if "| transfer_mlp | lora-h1 |" in l]
    assert att[0].endswith(f"| NVIDIA H200 | 6144 | 0 -> 250 | {rate / 1e3:.1f}k | 66.5 | 99.2 |")
    assert att[1].endswith("| - | 6144 | 250 -> 260 | - | 16.8 | - |")


def test_performance_errors_name_the_file_and_field(tmp_path):
    b = tmp_path / "bench"
    b.mkdir()
    (b / "x.json").write_text(json.dumps({"env": {"device": "cpu", "date": "d"}, "rows": [{"batch": 8}]}))
    with pytest.raises(performance.BenchFileError, match=r"x\.json: rows\[0\] has neither 'train_env_steps_per_s'"):
        performance.bench_rows([b])
    (b / "x.json").write_text(json.dumps({"env": {"device": "cpu"}, "rows": []}))
    with pytest.raises(performance.BenchFileError, match=r"x\.json: env: missing field 'date'"):
        performance.bench_rows([b])
    (b / "x.json").write_text("{not json")
    with pytest.raises(performance.BenchFileError, match=r"x\.json: not a readable JSON file"):
        performance.bench_rows([b])
    _run(tmp_path / "gpu", [{"from": 0, "to": 5, "compile_s": 1.0}])
    with pytest.raises(performance.BenchFileError, match=r"attempts\.jsonl: line 1: missing field 'wall_s'"):
        performance.attempt_rows([tmp_path / "gpu"])


def test_bench_table_fills_the_readme_markers(tmp_path, capsys):
    _bench(tmp_path / "bench")
    readme = tmp_path / "README.md"
    readme.write_text("# x\n\n<!-- performance:begin -->\nold\n<!-- performance:end -->\n\ntail\n")
    args = ["bench", "table", "--bench-dirs", str(tmp_path / "bench"), "--runs", str(tmp_path / "none")]
    assert cli.main([*args, "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert "old" not in text and text.endswith("<!-- performance:end -->\n\ntail\n") and "| 193.2k |" in text
    (tmp_path / "plain.md").write_text("no markers\n")
    assert cli.main([*args, "--readme", str(tmp_path / "plain.md")]) == 2
    assert "no <!-- performance:begin --> ... <!-- performance:end --> markers" in capsys.readouterr().err


@pytest.mark.parametrize("readme, tables", [("README.md", ("train", "jobs")),
                                            ("results/gpu/README.md", performance.TABLES)])
def test_committed_performance_blocks_are_current(readme, tables):
    """The committed blocks are what `make figures` writes from the committed files (README.md: the
    training step and the jobs; results/gpu/README.md: every table)."""
    text = (ROOT / readme).read_text()
    begin, end = performance.MARKERS
    block = text[text.index(begin) + len(begin) + 1:text.index(end)]
    want = performance.performance_markdown([ROOT / "results" / "bench", ROOT / "results" / "gpu" / "bench"],
                                            [ROOT / "results" / "gpu"], tables)
    assert block == want.replace(str(ROOT) + "/", ""), "run make figures"


def test_tables_are_chosen_by_name(tmp_path):
    _bench(tmp_path / "bench")
    md = performance.performance_markdown([tmp_path / "bench"], [], ("physics",))
    assert "416.2k" in md and "193.2k" not in md
    with pytest.raises(ValueError, match=r"unknown table\(s\) \['speed'\]; valid: train, physics, jobs"):
        performance.performance_markdown([tmp_path / "bench"], [], ("speed",))
