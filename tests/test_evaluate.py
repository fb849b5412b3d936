"""Held-out evaluation: a tiny toy_a policy on short windows, MJX vs MuJoCo, failure, CLI and video.

Compiling on CPU dominates the runtime, so one Evaluator (one bank, one batch size) serves the
backend-agreement and failure tests, and the CLI test runs the cheap MuJoCo backend.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from study import cli, paths
from study.evaluation import evaluate, intervals, video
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


def write_toy_policy(path, toy, clip):
    """Write at ``path`` a policy checkpoint as train_group writes it: a fresh toy_a MLP (hidden 32, 32),
    its output layer scaled up so that the actions move the joints (about 0.1 rad) instead of holding
    the pose; ``clip`` (a Motion of ``toy``) builds the training program its shapes come from. Also
    used by test_eval_batch."""
    cell = train.Cell(source="toy_a", target="toy_a", backbone="mlp", num_envs=4, iterations=1,
                      ppo=ppo.PPOConfig(num_steps=4, minibatches=2), net=NetConfig(hidden=(32, 32)))
    prog = train.make_train(cell, motions=[clip])
    masks = peft.masks(cell.peft_spec)
    shapes = jax.eval_shape(prog.init, jax.random.key(0), masks, jnp.ones(prog.n_clips), prog.hp, prog.maps, prog.bank, prog.source)  # traced only
    net = nets.init(jax.random.key(1), prog.net_spec)
    net = eqx.tree_at(lambda n: n.actor.out.w, net, net.actor.out.w * 100.0)
    tree = {"net": net, "log_std": jnp.full((toy.num_joints,), math.log(0.6), jnp.float32),
            "norm": ppo.norm_init(shapes.norm["mean"])}
    checkpoint.save(path, jax.device_get(tree), policy_file.config(cell), 1, extra={"status": 0})
    return path


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory, toy, clips):
    """A fresh toy_a MLP policy file (``write_toy_policy``)."""
    return write_toy_policy(tmp_path_factory.mktemp("policy") / "policy_0.eqx", toy, clips["stand"])


@pytest.fixture(scope="module")
def ev(toy, clips, policy_path):
    wins = [w for k in ("stand", "walk") for w in motion.windows(clips[k], WINDOW_S)]
    return evaluate.Evaluator(policy_path, wins + [clips["lift"], clips["lift_small"]], robot="toy_a")


def _ids(ev, prefix):
    return [i for i, w in enumerate(ev.windows) if w.name.startswith(prefix)]


# ----------------------------------------------------------------------------- evaluate_policy via the CLI


def _first_failure(tr: dict, root_tilt: float) -> int:
    """The first recorded step of a trajectory that breaks the paper's failure test, computed here
    from its definition (root height error > 0.25 m, squared geodesic root angle > ``root_tilt``,
    any tracked body's height error > 0.3 m), or -1."""
    dz = np.abs(tr["root_pos"][:, 2] - tr["ref_root_pos"][:, 2])
    angle = 2.0 * np.arccos(np.clip(np.abs(np.sum(tr["root_quat"] * tr["ref_root_quat"], -1)), 0.0, 1.0))
    body = np.abs(tr["body_pos"][..., 2] - tr["ref_body_pos"][..., 2]).max(-1)
    bad = (dz > 0.25) | (angle ** 2 > root_tilt) | (body > 0.3)
    return int(np.argmax(bad)) if bad.any() else -1


def test_eval_cli_on_synthetic_heldout_sets(policy_path, toy, tmp_path, capsys):
    """`study eval` on toy_a's held-out sets (synthetic: a built-in robot), MuJoCo backend by default:
    whole clips (success) and windows (window success), the criterion and the selection rule printed.

    The rates are checked against an independent computation: the same clips and windows rolled out
    again (one Evaluator), each trajectory's failure frame found from the test's definition here,
    and the shares taken by hand. The toy policy falls within 2 s, so every whole clip fails and
    every 0.2 s window succeeds: a rate reported as 1 - x, or the two swapped, fails."""
    out = tmp_path / "eval.json"
    rc = cli.main(["eval", str(policy_path), "--robot", "toy_a", "--sets", "static,lafan",
                   "--window-s", str(WINDOW_S), "--max-clips", "3", "--out", str(out)], modules=("study.evaluation.cli",))
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "success" in text and "static_synthetic" in text and "lafan_synthetic" in text
    assert ("root height error > 0.25 m, root orientation error (geodesic_sq) > 0.8, any tracked body height "
            "error > 0.3 m; *_rel columns: the released code's test (orientation error (geodesic_sq) > 1)") in text
    assert "near_ground" in text
    rows = json.loads(out.read_text())
    assert [r["set"] for r in rows] == ["static_synthetic", "lafan_synthetic"]

    sets = evaluate.heldout_sets(toy, ("static", "lafan"), WINDOW_S, max_clips=3)
    bank = [m for es in sets for m in (*es.clips, *es.windows)]
    ev2 = evaluate.Evaluator(policy_path, bank, robot="toy_a")
    trajs = iter(ev2.rollout(range(len(bank)), "mujoco"))
    lines = [re.split(r"\s{2,}", ln.strip()) for ln in text.splitlines()]
    head = next(c for c in lines if c[0] == "set")
    table = {c[0]: dict(zip(head, c)) for c in lines if c[0] in ("static_synthetic", "lafan_synthetic")}
    for r, es in zip(rows, sets):
        assert set(evaluate.EVAL_COLUMNS) <= set(r)
        assert r["n_windows"] == 3 and len(r["windows"]) == 3 and r["source"] == "synthetic"
        assert r["n_clips"] == len(r["clips"]) == len(es.clips) >= 3 and r["n_left_out"] == 0
        assert r["robot"] == "toy_a" and r["backend"] == "mujoco"
        # the per-clip record gives the row's own rates and its intervals (a bootstrap over its clips)
        o = intervals.decode(r["outcomes"])
        assert o.n("clips") == r["n_clips"] and o.n("windows") == r["n_windows"]
        assert np.mean(o.units["clips"]["success"]) == r["success_rate"]
        assert np.mean(o.units["windows"]["success"]) == pytest.approx(r["window_success_rate"])
        assert {k: r[k] for k in intervals.INTERVAL_COLUMNS} == intervals.row_intervals(o)
        for m in intervals.INTERVAL_METRICS:
            assert r[f"{m}_lo"] <= r[m] + 0.05 and r[m] <= r[f"{m}_hi"] + 0.05, m  # MPJPE stored to 0.1 mm
        for k in metrics.METRIC_KEYS[1:] + ("window_mpjpe_mm", "window_tracked_frac"):
            assert math.isfinite(r[k]), (k, r[k])
        for kind, motions, prefix in (("clips", es.clips, ""), ("windows", es.windows, "window_")):
            ok, ok_rel, tracked = [], [], []
            for m, rec in zip(motions, r[kind]):
                tr = next(trajs)
                n = m.num_frames - 1  # control steps of a whole run
                f, f_rel = _first_failure(tr, 0.8), _first_failure(tr, 1.0)
                assert rec["name"] == tr["name"] == m.name and rec["failure_frame"] == f, (rec, f)
                ok.append(f < 0 and tr["steps"] == n)
                ok_rel.append(f_rel < 0 and tr["steps"] == n)
                tracked.append(1.0 if f < 0 else (f + 1) / n)
            assert r[f"{prefix}success_rate"] == pytest.approx(np.mean(ok)), (r["set"], kind)
            assert r[f"{prefix}success_rate_release"] == pytest.approx(np.mean(ok_rel)), (r["set"], kind)
            assert r[f"{prefix}tracked_frac"] == pytest.approx(np.mean(tracked), abs=1e-9), (r["set"], kind)
            assert np.mean(ok) == (1.0 if kind == "windows" else 0.0)  # the case the docstring describes
        row = table[r["set"]]  # the printed table shows the same rates
        for col, k in (("success", "success_rate"), ("win_success", "window_success_rate")):  # with their intervals
            assert row[col] == f"{r[k]:.3f} [{r[k + '_lo']:.3f}, {r[k + '_hi']:.3f}]", (col, row[col])


def test_wrong_robot_and_window_selection(policy_path, toy, clips):
    with pytest.raises(ValueError, match="trained for robot 'toy_a'"):
        evaluate.evaluate_policy(policy_path, robot="toy_b")
    es = evaluate.make_set(toy, "static", [clips["stand"], clips["walk"]], WINDOW_S, max_clips=3)
    assert len(es.windows) == 3 and es.source == "synthetic" and es.n_motions == 2 and len(es.clips) == 2
    assert es.name == "static_synthetic"  # synthetic clips say so in the set's name
    assert {w.name.split("[")[0] for w in es.windows} == {clips["stand"].name, clips["walk"].name}
    assert all(w.num_frames == 10 for w in es.windows)


# ----------------------------------------------------------------------------- backends agree


def _contact_sets(model, tr) -> list[frozenset]:
    """The geom pairs in contact at the start state and after every control step (MuJoCo's
    collision on the recorded qpos): a window whose set never changes has no touchdown."""
    d = mujoco.MjData(model)
    out = []
    for q in [tr["qpos0"], *tr["qpos"]]:
        d.qpos[:] = q
        mujoco.mj_forward(model, d)
        out.append(frozenset(map(tuple, np.asarray(d.contact.geom[:d.ncon]).tolist())))
    return out


def test_mjx_and_mujoco_agree(ev):
    """Same model, substeps and observation code; the physics differ in precision (float32 MJX,
    float64 MuJoCo) and in the constraint solver's implementation (3 iterations here).

    Where the contacts persist through a window (three of the four: both feet on the floor from
    the first frame) the two agree to float32 precision: seen 2.4e-7 m on the bodies, 1.5e-7 on
    the root quaternion, 2.4e-6 rad on the joint targets, against a signal (how far each moves
    over the 9 steps) of 4.1e-2 m, 1.1e-2 and 4.4e-2 rad; the tolerances, 40x what was seen, are
    1/400 of the signal or less (the test checks that each signal is 100x its tolerance).
    Where a foot touches down inside a step (``stand[10:20]`` starts in the air) the unconverged
    solvers differ by about 0.4 mm per impact, which the closed loop carries on (seen: 0.63 mm,
    1.1e-4 on the quaternion, 6e-3 rad on the targets); there the bodies and root are held to
    1.5 mm and 3e-4 (3 % of the signal, checked to be under 5 %), the first targets (one start
    state) to float32, and the metrics to 0.1 mm (seen 0.02 mm of 6.5 mm MPJPE).
    """
    ids = _ids(ev, "stand") + _ids(ev, "walk")
    assert len(ids) == E
    a = ev.rollout(ids, "mjx", num_envs=E)
    b = ev.rollout(ids, "mujoco", num_envs=E)
    steady = 0
    for ta, tb in zip(a, b):
        assert ta["steps"] == tb["steps"] == 9
        np.testing.assert_allclose(ta["qpos0"], tb["qpos0"], atol=1e-6)  # both start at the reference frame
        np.testing.assert_allclose(ta["qpos0"], ev.bank_np.qpos[ev.bank_np.offset[ta["clip"]]], atol=1e-6)
        np.testing.assert_allclose(ta["target"][0], tb["target"][0], atol=1e-4)  # the same first observation
        ma, mb = ev.window_metrics(ta), ev.window_metrics(tb)
        assert ma["success"] == mb["success"]
        contacts = _contact_sets(ev.robot.mj_model, tb)
        if len(set(contacts)) == 1 and contacts[0]:
            steady += 1
            tol, metric_tol, margin = {"body_pos": 1e-5, "root_quat": 1e-5, "target": 1e-4}, 1e-3, 100  # mm, cm
        else:
            tol, metric_tol, margin = {"body_pos": 1.5e-3, "root_quat": 3e-4}, 0.1, 20
        for k, t in tol.items():
            signal = np.abs(tb[k] - tb[k][:1]).max()  # how far it moves over the window
            assert signal > margin * t, (ta["name"], k, signal, t)
            np.testing.assert_allclose(ta[k], tb[k], atol=t, err_msg=f"{ta['name']} {k}")
        assert abs(ma["mpjpe_mm"] - mb["mpjpe_mm"]) < metric_tol, (ta["name"], ma["mpjpe_mm"], mb["mpjpe_mm"])
        assert abs(ma["base_pos_err_cm"] - mb["base_pos_err_cm"]) < metric_tol
    assert steady >= 3, "the windows with persistent contacts are the precise check"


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


def test_windows_every_stride_and_n_of_n(toy):
    """A set's windows start every window_stride_s (overlapping), back to back with None; the set
    records both and how many windows there were before max_clips took a subset, and the table
    says "n of N" then."""
    clip = synthetic.synthesize(toy, "walk", 12.0, 0)
    clip = clip.frames(0, round(12.0 * clip.fps))  # exactly 12 s
    back = evaluate.make_set(toy, "static", [clip], window_s=4.0, window_stride_s=None)
    assert [w.num_frames for w in back.windows] == [round(4.0 * clip.fps)] * 3  # 0-4, 4-8, 8-12
    every = evaluate.make_set(toy, "static", [clip], window_s=4.0, window_stride_s=2.0)
    n = round(4.0 * clip.fps)
    starts = [int(w.name.split("[")[1].split(":")[0]) for w in every.windows]
    assert starts == list(range(0, clip.num_frames - n + 1, round(2.0 * clip.fps)))  # 0, 2, 4, 6, 8 s
    assert (every.window_s, every.window_stride_s, every.n_windows_all) == (4.0, 2.0, 5)
    assert back.window_stride_s == 4.0  # back to back: the stride is the window
    sub = evaluate.make_set(toy, "static", [clip], window_s=4.0, window_stride_s=2.0, max_clips=2)
    assert len(sub.windows) == 2 and sub.n_windows_all == 5
    assert evaluate._n_of({"n_windows": 2, "n_windows_all": 5}) == "2 of 5"
    assert evaluate._n_of({"n_windows": 5, "n_windows_all": 5}) == "5"
    with pytest.raises(ValueError, match="window_stride_s 0"):
        evaluate.make_set(toy, "static", [clip], window_s=4.0, window_stride_s=0)


def test_rows_made_with_reads_the_settings_each_row_records():
    """Whether stored evaluation rows were made with a sweep's [eval] settings, by hand: sets, window
    length, stride (not recorded: back to back) and the windows max_clips leaves of n_windows_all."""
    from study.evaluation.sets import rows_made_with

    row = {"set": "static", "window_s": 10.0, "window_stride_s": 2.5, "n_windows": 32, "n_windows_all": 340}
    lafan = {**row, "set": "lafan"}
    assert rows_made_with([row, lafan], ("static", "lafan"), max_clips=32) is None
    assert rows_made_with([lafan, row], ["lafan", "static"], max_clips=32, backend="mjx") is None
    assert "340" in rows_made_with([row, lafan], ("static", "lafan"))  # all windows wanted: 340, not 32
    assert rows_made_with([{**row, "n_windows": 340}], ("static",)) is None
    assert rows_made_with([{**row, "n_windows": 20, "n_windows_all": 20}], ("static",), max_clips=32) is None
    assert "sets" in rows_made_with([row], ("static", "lafan"), max_clips=32)
    assert "window_s" in rows_made_with([row], ("static",), window_s=5.0, max_clips=32)
    assert "window_stride_s" in rows_made_with([row], ("static",), max_clips=32, window_stride_s=None)
    legacy = {**row, "window_stride_s": float("nan"), "n_windows_all": -1}  # back to back, count unknown
    assert rows_made_with([legacy], ("static",), window_stride_s=None) is None
    assert "window_stride_s" in rows_made_with([legacy], ("static",))
    assert rows_made_with([{**row, "set": "static_synthetic"}], ("static",), max_clips=32) is None
