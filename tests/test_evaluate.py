"""Held-out evaluation: a tiny toy_a policy on short windows, MJX vs MuJoCo, failure, CLI and video.

Compiling on CPU dominates the runtime, so one Evaluator (one bank, one batch size) serves the
backend-agreement and failure tests, and the CLI test runs the cheap MuJoCo backend.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from study import cli, paths
from study.evaluation import evaluate, video
from study.motions import corpus, heldout, motion, preview, synthetic
from study.policy import nets, peft
from study.rl import checkpoint, metrics, policy_file, ppo, train
from study.robots import model as robots
from study.rl.cell import NetConfig

WINDOW_S = 0.2  # 10 frames: 9 control steps per window
E = 4  # one batch size for every rollout of the shared Evaluator


@pytest.fixture(scope="module")
def toy():
    return robots.load("toy_a")


def _lifted(robot, rise_per_frame: float, cap: float, frames: int = 12) -> motion.Motion:
    """The standing pose, still for a frame (the robot starts at rest), then the reference root
    rises while the robot, which cannot follow it up, stays below."""
    qpos = np.tile(robot.default_qpos, (frames, 1))
    qpos[:, 2] += np.clip(rise_per_frame * (np.arange(frames) - 1), 0.0, cap)
    return motion.from_qpos(robot, qpos, motion.FPS, f"lift_{cap:g}", "synthetic:lift")


@pytest.fixture(scope="module")
def clips(toy):
    return {"stand": synthetic.synthesize(toy, "stand", 1.0, seed=1).frames(0, 20),  # two 0.2 s windows
            "walk": synthetic.synthesize(toy, "walk", 1.0, seed=2).frames(0, 20),
            "lift": _lifted(toy, 0.07, 0.6),  # 0.21 m at frame 4, 0.28 m at frame 5
            "lift_small": _lifted(toy, 0.07, 0.2)}  # stays below every threshold


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory, toy, clips):
    """A policy checkpoint as train_group writes it: a fresh toy_a MLP (hidden 32, 32), its output
    layer scaled up so that the actions move the joints (about 0.1 rad) instead of holding the pose."""
    cell = train.Cell(source="toy_a", target="toy_a", backbone="mlp", num_envs=4, iterations=1,
                      ppo=ppo.PPOConfig(num_steps=4, minibatches=2), net=NetConfig(hidden=(32, 32)))
    prog = train.make_train(cell, motions=[clips["stand"]])
    masks = peft.masks(cell.peft_spec)
    shapes = jax.eval_shape(prog.init, jax.random.key(0), masks, jnp.ones(prog.n_clips), prog.hp, prog.bank)  # traced only
    net = nets.init(jax.random.key(1), prog.net_spec)
    net = eqx.tree_at(lambda n: n.actor.out.w, net, net.actor.out.w * 100.0)
    tree = {"net": net, "log_std": jnp.full((toy.num_joints,), math.log(0.6), jnp.float32),
            "norm": ppo.norm_init(shapes.norm["mean"])}
    path = tmp_path_factory.mktemp("policy") / "policy_0.eqx"
    checkpoint.save(path, jax.device_get(tree), policy_file.config(cell), 1, extra={"status": 0})
    return path


@pytest.fixture(scope="module")
def ev(toy, clips, policy_path):
    wins = [w for k in ("stand", "walk") for w in motion.windows(clips[k], WINDOW_S)]
    return evaluate.Evaluator(policy_path, wins + [clips["lift"], clips["lift_small"]], robot="toy_a")


def _ids(ev, prefix):
    return [i for i, w in enumerate(ev.windows) if w.name.startswith(prefix)]


# ----------------------------------------------------------------------------- evaluate_policy via the CLI


def test_eval_cli_on_synthetic_heldout_sets(policy_path, tmp_path, capsys):
    """`study eval` on toy_a's held-out sets (synthetic: a built-in robot), MuJoCo backend by default:
    whole clips (success) and windows (window success), the criterion and the selection rule printed."""
    out = tmp_path / "eval.json"
    rc = cli.main(["eval", str(policy_path), "--robot", "toy_a", "--sets", "static,lafan",
                   "--window-s", str(WINDOW_S), "--max-clips", "3", "--out", str(out)], modules=("study.evaluation.cli",))
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "success" in text and "static_synthetic" in text and "lafan_synthetic" in text
    assert "root orientation error (geodesic_sq) > 0.8" in text and "near_ground" in text
    rows = json.loads(out.read_text())
    assert [r["set"] for r in rows] == ["static_synthetic", "lafan_synthetic"]
    for r in rows:
        assert set(evaluate.EVAL_COLUMNS) <= set(r)
        assert r["n_windows"] == 3 and len(r["windows"]) == 3 and r["source"] == "synthetic"
        assert r["n_clips"] == len(r["clips"]) >= 3 and r["n_left_out"] == 0
        assert 0.0 <= r["success_rate"] <= 1.0 and 0.0 <= r["window_success_rate"] <= 1.0
        for k in metrics.METRIC_KEYS[1:] + ("window_mpjpe_mm", "window_tracked_frac"):
            assert math.isfinite(r[k]), (k, r[k])
        assert r["robot"] == "toy_a" and r["backend"] == "mujoco"


def test_wrong_robot_and_window_selection(policy_path, toy, clips):
    with pytest.raises(ValueError, match="trained for robot 'toy_a'"):
        evaluate.evaluate_policy(policy_path, robot="toy_b")
    es = evaluate.make_set(toy, "static", [clips["stand"], clips["walk"]], WINDOW_S, max_clips=3)
    assert len(es.windows) == 3 and es.source == "synthetic" and es.n_motions == 2 and len(es.clips) == 2
    assert es.name == "static_synthetic"  # synthetic clips say so in the set's name
    assert {w.name.split("[")[0] for w in es.windows} == {clips["stand"].name, clips["walk"].name}
    assert all(w.num_frames == 10 for w in es.windows)


# ----------------------------------------------------------------------------- backends agree


def test_mjx_and_mujoco_agree(ev):
    ids = _ids(ev, "stand") + _ids(ev, "walk")
    assert len(ids) == E
    a = ev.rollout(ids, "mjx", num_envs=E)
    b = ev.rollout(ids, "mujoco", num_envs=E)
    for ta, tb in zip(a, b):
        assert ta["steps"] == tb["steps"] == 9
        np.testing.assert_allclose(ta["qpos0"], tb["qpos0"], atol=1e-6)  # both start at the reference frame
        np.testing.assert_allclose(ta["qpos0"], ev.bank_np.qpos[ev.bank_np.offset[ta["clip"]]], atol=1e-6)
        # Same model, substeps and observation code; the physics differ in precision (float32 MJX,
        # float64 MuJoCo) and in the constraint solver's implementation. While contacts persist the
        # two agree to ~1e-7 m; a foot touching down inside a step (the solver stops after 3
        # iterations) gives ~0.4 mm per impact, which the closed loop carries into the actions
        # (seen: 1.2 mm, 7e-4 quaternion, 0.016 rad over these 9 steps). Tolerances: about 3x.
        np.testing.assert_allclose(ta["body_pos"], tb["body_pos"], atol=3e-3)
        np.testing.assert_allclose(ta["root_quat"], tb["root_quat"], atol=3e-3)
        np.testing.assert_allclose(ta["target"], tb["target"], atol=5e-2)
        ma, mb = ev.window_metrics(ta), ev.window_metrics(tb)
        assert ma["success"] == mb["success"]
        assert abs(ma["mpjpe_mm"] - mb["mpjpe_mm"]) < 1.0 and abs(ma["base_pos_err_cm"] - mb["base_pos_err_cm"]) < 0.2


# ----------------------------------------------------------------------------- failure


@pytest.mark.parametrize("backend", ["mujoco", "mjx"])
def test_failure_at_the_root_height_threshold(ev, backend):
    lift, small = _ids(ev, "lift_0.6")[0], _ids(ev, "lift_0.2")[0]
    tr, ok = ev.rollout([lift, small], backend, num_envs=E)
    m = ev.window_metrics(tr)
    assert not m["success"] and "root_height" in m["failure_reason"]
    f = m["failure_frame"]
    dz = np.abs(tr["root_pos"][:, 2] - tr["ref_root_pos"][:, 2])
    assert dz[f] > metrics.PAPER.root_height >= dz[:f].max()  # the first crossing, strict '>'
    assert tr["steps"] == f + 1 < ev.bank_np.length[lift] - 1  # the episode ended there
    assert bool(tr["failed"][-1]) and not tr["failed"][:-1].any()  # Env.failure agrees on the frame
    m_ok = ev.window_metrics(ok)
    assert m_ok["success"] and ok["steps"] == ev.bank_np.length[small] - 1


# ----------------------------------------------------------------------------- video


def _gl_backend():
    """A MUJOCO_GL value under which a subprocess can create an offscreen context, else None."""
    probe = ("import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); "
             "r = mujoco.Renderer(m, 16, 16); r.close()")
    cands = [os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else []
    for gl in cands + ["egl", "osmesa"]:
        env = dict(os.environ, MUJOCO_GL=gl, EGL_PLATFORM=os.environ.get("EGL_PLATFORM", "surfaceless"))
        try:
            r = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, timeout=60)
        except subprocess.TimeoutExpired:
            continue
        if r.returncode == 0:
            return gl
    return None


def test_video_gif(policy_path, clips, tmp_path):
    gl = _gl_backend()
    if gl is None:
        pytest.skip("no offscreen OpenGL (MUJOCO_GL=egl and osmesa both fail)")
    clip = motion.save(clips["stand"], tmp_path / "stand.npz")
    out = tmp_path / "rollout.gif"
    env = dict(os.environ, MUJOCO_GL=gl)
    r = subprocess.run([sys.executable, "-m", "study", "video", str(policy_path), "--robot", "toy_a",
                        "--clip", str(clip), "--out", str(out), "--seconds", "0.12", "--width", "96", "--height",
                        "112"], env=env, capture_output=True, text=True, timeout=300,
                       cwd=str(paths.PROJECT_ROOT))
    assert r.returncode == 0, r.stdout + r.stderr
    from PIL import Image

    with Image.open(out) as im:
        assert im.size == (2 * 96 + 4, 112) and im.n_frames >= 3


def test_video_without_gl_says_how_to_fix(toy):
    try:
        mujoco_renderer = video._renderer(toy.mj_model, 32, 32)
    except preview.RenderError as e:
        assert "MUJOCO_GL=egl" in str(e) and "osmesa" in str(e)
    else:
        mujoco_renderer.close()
        pytest.skip("this process has an OpenGL context")


# ----------------------------------------------------------------------------- which clips are evaluated


def _clip_from_root_z(robot, name, z):
    qpos = np.tile(robot.default_qpos, (len(z), 1))
    qpos[:, 2] = z
    return motion.from_qpos(robot, qpos, motion.FPS, name, "synthetic:test")


def test_selection_rule_near_ground_duplicate_and_corrupted(toy, tmp_path, monkeypatch):
    h0 = toy.root_height
    up = np.full(200, h0)
    down_long = up.copy()
    down_long[50:111] = 0.4 * h0  # 61 frames = 1.22 s below half the standing height
    down_short = up.copy()
    down_short[50:95] = 0.4 * h0  # 0.9 s: kept
    clips = [_clip_from_root_z(toy, "crawl", down_long), _clip_from_root_z(toy, "squat", down_short),
             _clip_from_root_z(toy, "stand", up), _clip_from_root_z(toy, "stand", up)]
    kept, out = heldout.select(toy, "lafan", clips, retargeted=False)
    assert [m.name for m in kept] == ["squat", "stand"]
    assert [(x.clip, x.reason) for x in out] == [("crawl", "near_ground"), ("stand", "duplicate")]
    assert "1.2 s" in out[0].detail
    # a retarget whose report has more than 10 % poor frames is corrupted
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "quality.json").write_text(json.dumps([{"clip": "squat", "frames": 200, "poor_frames": 21},
                                                    {"clip": "stand", "frames": 200, "poor_frames": 20}]))
    monkeypatch.setattr(corpus, "cache_dir", lambda robot, split="train": cache)
    kept, out = heldout.select(toy, "static", clips[1:3], retargeted=True)
    assert [m.name for m in kept] == ["stand"] and out[0].reason == "corrupted" and "21 of 200" in out[0].detail


@pytest.mark.shared
def test_real_robot_without_heldout_clips_is_an_error(monkeypatch, tmp_path):
    h1 = robots.load("h1")
    monkeypatch.setattr(corpus, "cache_dir", lambda robot, split="train": tmp_path / "no_cache")
    with pytest.raises(ValueError, match="study motions retarget --source g1 --target h1 --split static"):
        evaluate.heldout_sets(h1, ("static",))
    es = evaluate.heldout_sets(h1, ("static",), synthetic=True)[0]
    assert es.name == "static_synthetic" and es.source == "synthetic"


@pytest.mark.shared
def test_g1_lafan_and_static_selection():
    g1 = robots.load("g1")
    sets = {es.name: es for es in evaluate.heldout_sets(g1, ("static", "lafan"))}
    lafan_out = {x.clip: x.reason for x in sets["lafan"].left_out}
    assert lafan_out == {"fallAndGetUp3_subject1": "near_ground"}
    static_out = {x.clip: x.reason for x in sets["static"].left_out}
    assert static_out == {"B_HandsUp": "duplicate"}  # shipped as both CSV and NPZ
