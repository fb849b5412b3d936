"""The ``study`` command: expected errors are one line on stderr and exit 2 (``--debug`` shows the
traceback), and MJX's notices about the absent Warp backend are not printed."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import pytest

from study import cli

ROOT = Path(__file__).resolve().parent.parent
WARP_NOTICE = "Failed to import warp"


def _study(*args, env=None, timeout=300) -> subprocess.CompletedProcess:
    """``python -m study ARGS`` from the repository root."""
    e = dict(os.environ)
    e.pop("MJX_WARP", None)
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "study", *args], cwd=ROOT, env=e, capture_output=True, text=True,
                          timeout=timeout)


def _lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


# ----------------------------------------------------------------------------- main's error handler


@pytest.fixture
def fake_commands(monkeypatch):
    """A command module whose ``boom`` command raises the exception it is given."""
    mod = types.ModuleType("fake_study_commands")
    mod.to_raise = None

    def run(args):
        raise mod.to_raise

    def register_cli(sub):
        sub.add_parser("boom").set_defaults(func=run)

    mod.register_cli = register_cli
    monkeypatch.setitem(sys.modules, mod.__name__, mod)
    return mod


def test_expected_error_is_one_line(fake_commands, capsys):
    from study import paths, sweep
    from study.motions import errors as motion_errors
    from study.rl import checkpoint
    from study.robots import model as robots
    from study.robots import config as robot_config

    from study.motions import preview

    for exc in (robot_config.ConfigError("robots/x.toml: bad field"), paths.AssetError("robot asset 'x.xml' not found"),
                motion_errors.MotionFormatError("a.csv: bad"), checkpoint.CheckpointError("c.npz: bad"),
                sweep.SweepError("s.toml [grid]: bad"), ValueError("first line\n  second line"),
                preview.RenderError("could not create an offscreen OpenGL context"),
                FileNotFoundError(2, "No such file or directory", "results/x.parquet")):
        fake_commands.to_raise = exc
        assert cli.main(["boom"], modules=(fake_commands.__name__,)) == 2
        out, err = capsys.readouterr()
        assert out == ""
        assert _lines(err) == [f"error: {'; '.join(x.strip() for x in str(exc).splitlines())}"]


def test_debug_shows_the_traceback_and_other_errors_keep_theirs(fake_commands, capsys):
    """--debug prints an expected error's traceback and keeps its exit code; a bug is never one line."""
    fake_commands.to_raise = ValueError("bad value")
    assert cli.main(["--debug", "boom"], modules=(fake_commands.__name__,)) == 2
    err = capsys.readouterr().err
    assert err.startswith("Traceback (most recent call last)") and err.rstrip().endswith("ValueError: bad value")
    fake_commands.to_raise = RuntimeError("a bug")
    with pytest.raises(RuntimeError, match="a bug"):  # not an expected error: never reduced to one line
        cli.main(["boom"], modules=(fake_commands.__name__,))


# ----------------------------------------------------------------------------- the real command


def test_bad_robot_name_is_one_line_and_debug_shows_the_traceback(tmp_path):
    r = _study("motions", "synth", "--robot", "atlas", "--out", str(tmp_path / "synth"))
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = _lines(r.stderr)
    assert len(lines) == 1 and lines[0].startswith("error: unknown robot 'atlas'"), r.stderr
    assert "valid robots: " in lines[0]

    d = _study("--debug", "motions", "synth", "--robot", "atlas", "--out", str(tmp_path / "synth"))
    assert d.returncode != 0
    assert "Traceback (most recent call last)" in d.stderr and "ConfigError: unknown robot 'atlas'" in d.stderr
    assert not (tmp_path / "synth").exists()


def _main(argv, module, capsys) -> tuple[int, str]:
    """``study ARGV`` in-process with one command module; (exit code, stderr)."""
    rc = cli.main(argv, modules=(module,))
    return rc, capsys.readouterr().err


def test_eval_and_video_errors_are_one_line_naming_the_file_or_flag(tmp_path, capsys):
    """`study eval` / `video` refuse a missing or foreign checkpoint and bad flags with exit 2 and one
    line naming the file or flag (they used to print their own line and exit 1); --debug shows the
    traceback with the same exit code."""
    missing, foreign = tmp_path / "missing.eqx", tmp_path / "notes.eqx"
    foreign.write_text("not a checkpoint")
    cases = [
        (["eval", str(missing)], f"error: checkpoint {missing} does not exist"),
        (["eval", str(foreign)], f"error: checkpoint {foreign} is not a study-checkpoint"),
        (["eval", str(missing), "--sets", "static,heldout"], "error: --sets static,heldout: unknown set 'heldout'"),
        (["eval", str(missing), "--sets", ","], "error: --sets ',': no set named"),
        (["eval", str(missing), "--max-clips", "0"], "error: --max-clips 0: must be >= 1"),
        (["eval", str(missing), "--window-s", "nan"], "error: --window-s nan: must be a positive number"),
        (["video", str(missing), "--clip", "walk"], f"error: checkpoint {missing} does not exist"),
        (["video", str(missing), "--clip", "walk", "--out", "a.avi"], "error: --out a.avi: write .gif or .mp4"),
        (["video", str(missing), "--clip", "walk", "--width", "8"], "error: --width 8: must be >= 16"),
    ]
    for argv, want in cases:
        rc, err = _main(argv, "study.evaluation.cli", capsys)
        assert rc == 2 and len(_lines(err)) == 1 and err.startswith(want), (argv, rc, err)
    rc, err = _main(["--debug", "eval", str(missing)], "study.evaluation.cli", capsys)
    assert rc == 2 and err.startswith("Traceback (most recent call last)"), err
    assert f"CheckpointError: checkpoint {missing} does not exist" in err


def test_preview_error_is_one_line(tmp_path, capsys):
    clip = tmp_path / "missing.npz"
    rc, err = _main(["motions", "preview", str(clip), "--robot", "toy_a", "--out", str(tmp_path / "p.png")],
                    "study.motions.cli", capsys)
    assert rc == 2 and _lines(err) == [f"error: {clip}: no such file"], err
    assert not (tmp_path / "p.png").exists()


def test_bad_sweep_file_is_one_line(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(textwrap.dedent("""
        name = "bad"
        [grid]
        method = "scratch"
        target = "toy_b"
        [scale.cpu]
        num_envs = 8
        iterations = -6
    """))
    r = _study("sweep", "run", str(f), "--scale", "cpu", "--results", str(tmp_path / "results"))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert _lines(r.stderr) == [f"error: {f} [scale.cpu]: iterations = -6: must be an integer >= 1"]
    assert not (tmp_path / "results").exists()  # refused on load: nothing ran, nothing was marked done


def test_no_warp_notice(tmp_path):
    r = _study("--help")
    assert r.returncode == 0 and "COMMAND" in r.stdout
    assert WARP_NOTICE not in r.stdout + r.stderr
    # a library import is as quiet, and whatever else the import prints still comes through
    code = "import study.rl.env, mujoco.mjx; print('imported')"
    lib = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={k: v for k, v in os.environ.items() if k != "MJX_WARP"})
    assert lib.returncode == 0 and lib.stdout.strip() == "imported", lib.stderr
    assert WARP_NOTICE not in lib.stdout + lib.stderr
    if importlib.util.find_spec("warp") is None:  # MJX_WARP=1 leaves MJX's messages alone
        loud = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                              env={**os.environ, "MJX_WARP": "1"})
        assert loud.returncode == 0 and WARP_NOTICE in loud.stdout


def test_quiet_filter_keeps_other_output(capsys):
    from study import _quiet

    with _quiet.warp_notices_dropped():
        print("Failed to import warp: No module named 'warp'")
        print("something else")
        print("Failed to import mujoco_warp: No module named 'warp'")
    assert capsys.readouterr().out == "something else\n"


def test_pretrain_of_an_unknown_robot_is_one_line_and_writes_nothing(tmp_path, monkeypatch, capsys):
    """study pretrain / adapt check the robot before making their run folder: one line, exit 2."""
    from study import cli as study_cli, paths

    monkeypatch.setattr(paths, "RESULTS_DIR", tmp_path / "results")
    assert study_cli.main(["pretrain", "--robot", "nobot", "--iterations", "1", "--num-envs", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: unknown robot 'nobot'")
    assert not (tmp_path / "results").exists()
