"""Retargeting: G1 -> G1 is the identity, G1 -> H1 keeps the feet down and inside the limits,
G1 -> Luna closes its chains, the report, the scaling rule, the cache layout motion.corpus reads,
the held-out guard and the CLI. Clips are 2 s (101 frames at 50 Hz)."""

import argparse
import contextlib
import csv
import io
import json
import math

import mujoco
import numpy as np
import pytest

from study import paths, quat
from study.motions import cli as motions_cli, corpus, keypoints as kp, motion, retarget as rt, retarget_cache as rc, synthetic
from study.robots import model as robots
from study.robots import config as robot_config

MOTIONS = paths.motions_dir()
# A short real G1 clip from the training split: karate (stances with one foot hovering ~1.5 cm,
# slow pivots); and a walk with steps.
G1_CLIP = "train/g1_moves/karate/M_ShortMove14.csv"
G1_WALK = "train/protomotions_kimodo/output_walk.csv"
FRAMES = 101  # 2 s


def _g1_clip(rel: str, kind: str) -> motion.Motion:
    """2 s of a real G1 clip where the corpus exists, else a synthetic G1 clip of ``kind``."""
    if MOTIONS is not None and (MOTIONS / rel).is_file():
        return motion.load(MOTIONS / rel, "g1").frames(0, FRAMES)
    return synthetic.synthesize("g1", kind, 2.0, 0)


@pytest.fixture(scope="module")
def g1():
    return robots.load("g1")


@pytest.fixture(scope="module")
def g1_clip(g1):
    return _g1_clip(G1_CLIP, "step_in_place")


@pytest.fixture(scope="module")
def g1_walk(g1):
    return _g1_clip(G1_WALK, "walk")


@pytest.fixture(scope="module")
def to_h1(g1_walk):
    return rt.retarget(g1_walk, "h1")


@pytest.fixture(scope="module")
def toy_walk():
    return synthetic.synthesize("toy_a", "walk", 2.0, 0)


def _stance_soles(target, out, mask):
    soles = kp.sole_heights(target, out.qpos)
    return soles, soles[mask]


# ----------------------------------------------------------------------------- identity


@pytest.mark.shared
def test_g1_to_g1_returns_the_input(g1, g1_clip):
    # Pure keypoints + IK (no stance lock, heights as given): the input comes back.
    out, rep = rt.retarget(g1_clip, g1, kp.Settings(stance_lock="off", ground=False))
    dk = np.linalg.norm(out.body_pos - g1_clip.body_pos, axis=-1)
    dj = np.abs(out.joint_pos - g1_clip.joint_pos)
    assert rep.scale == pytest.approx(1.0)
    assert dk.mean() < 0.005 and dk.max() < 0.025, (dk.mean(), dk.max())
    assert dj.mean() < 0.02 and np.percentile(dj, 95) < 0.08, (dj.mean(), np.percentile(dj, 95))
    assert np.abs(out.root_pos - g1_clip.root_pos).max() < 0.01
    assert np.all(np.abs(quat.log(quat.mul(out.root_quat, quat.conj(g1_clip.root_quat)))) < 0.03)

    # Default settings: heights from the clip's floor and stance feet put on it; the horizontal
    # paths of the feet are the input's ("follow" lock, scale 1).
    out, rep = rt.retarget(g1_clip, g1)
    mask, _, floor = kp.stance(g1, g1_clip)
    feet = [g1.body_keys.index("left_foot"), g1.body_keys.index("right_foot")]
    dxy = np.linalg.norm(out.body_pos[:, feet, :2] - g1_clip.body_pos[:, feet, :2], axis=-1)
    assert dxy[mask].max() < 0.01, dxy[mask].max()
    ref = g1_clip.body_pos - [0.0, 0.0, floor]
    assert np.linalg.norm(out.body_pos - ref, axis=-1).mean() < 0.02
    assert rep.foot_slide_cm_s == pytest.approx(rep.source_foot_slide_cm_s, abs=0.5)
    assert rep.limit_violations == 0


# ----------------------------------------------------------------------------- G1 -> H1


@pytest.mark.shared
def test_g1_to_h1_keeps_feet_on_the_ground_and_inside_limits(g1, g1_walk, to_h1):
    h1 = robots.load("h1")
    out, rep = to_h1
    mask, _, _ = kp.stance(g1, g1_walk)
    assert mask.any(0).all(), "both feet have stance phases in a walk"
    soles, stance = _stance_soles(h1, out, mask)
    assert stance.max() < 0.02, f"a stance foot is {100 * stance.max():.1f} cm above the floor"
    assert soles.min() > -0.005, "no sole below the floor"
    assert rep.stance_height_cm == pytest.approx(100 * stance.max(), abs=1e-6)
    # Sliding: the stance feet move no more than the source's, scaled by s (1.3 for H1).
    assert rep.foot_slide_cm_s <= rep.scale * rep.source_foot_slide_cm_s + 1.5, rep
    lo, hi = h1.joint_limits[:, 0], h1.joint_limits[:, 1]
    assert np.all(out.joint_pos >= lo - 1e-6) and np.all(out.joint_pos <= hi + 1e-6)
    assert rep.limit_violations == 0 and not out.clipped
    assert rep.scale == pytest.approx(kp.leg_scale("g1", "h1"))
    assert 1.2 < rep.scale < 1.45  # H1's legs are about a third longer
    assert rep.kp_err_mean_m < 0.03
    # The root path scales with the legs: H1 walks s times as far as G1.
    d_src = np.linalg.norm(g1_walk.root_pos[-1, :2] - g1_walk.root_pos[0, :2])
    d_out = np.linalg.norm(out.root_pos[-1, :2] - out.root_pos[0, :2])
    assert d_out == pytest.approx(rep.scale * d_src, abs=0.05 + 0.1 * d_src)
    # No IK branch jumps: joint speeds stay within a few times the source's.
    assert np.abs(out.joint_vel).max() < 3 * np.abs(g1_walk.joint_vel).max() + 5


# ----------------------------------------------------------------------------- closed chains


@pytest.mark.shared
def test_g1_to_luna_gives_consistent_closed_chains(g1_walk):
    # About 1 s on one core (the IK runs on the 57-dof model with the loop closures as constraints).
    luna = robots.load("luna")
    out, rep = rt.retarget(g1_walk, luna)
    model = luna.mj_model
    d = mujoco.MjData(model)
    worst = 0.0
    for q in out.qpos:
        d.qpos[:] = q
        mujoco.mj_fwdPosition(model, d)
        rows = d.efc_type[:d.nefc] == int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)
        assert rows.sum() == 3 * model.neq  # every connect equality instantiated
        worst = max(worst, float(np.abs(d.efc_pos[:d.nefc][rows]).max()))
    assert worst < 1e-5, worst
    assert rep.chain_residual_m == pytest.approx(worst, rel=1e-3, abs=1e-9)
    # Motors (the policy's joints) and the serial joints are inside their ranges; nothing clipped.
    assert rep.limit_violations == 0 and not out.clipped
    for j in range(model.njnt):
        if model.jnt_limited[j] and int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE):
            v = out.qpos[:, model.jnt_qposadr[j]]
            lo, hi = model.jnt_range[j]
            assert v.min() >= lo - 1e-6 and v.max() <= hi + 1e-6, model.joint(j).name
    # The serial ankle joints moved (the IK acts on them) and the motors followed.
    serial = [model.jnt_qposadr[model.joint(n).id] for n in ("left_ankle_pitch_joint", "left_ankle_roll_joint")]
    assert np.ptp(out.qpos[:, serial], axis=0).max() > 0.05
    motors = [luna.joint_names.index(n) for n in ("left_ankle_motor_a", "left_ankle_motor_b")]
    assert np.ptp(out.joint_pos[:, motors], axis=0).max() > 0.05
    mask, _, _ = kp.stance("g1", g1_walk)
    assert _stance_soles(luna, out, mask)[1].max() < 0.02


# ----------------------------------------------------------------------------- report, scaling


@pytest.mark.shared
def test_report_fields(g1_walk, to_h1):
    out, rep = to_h1
    assert out.robot == "h1" and out.name == g1_walk.name and out.fps == motion.FPS
    assert out.source == f"retarget:g1:{g1_walk.source}"
    assert rep.frames == out.num_frames == g1_walk.num_frames
    assert rep.seconds == pytest.approx(out.duration, abs=1e-3)
    assert (rep.clip, rep.source_robot, rep.target_robot) == (g1_walk.name, "g1", "h1")
    for f in ("kp_err_mean_m", "kp_err_max_m", "foot_slide_cm_s", "source_foot_slide_cm_s", "stance_height_cm",
              "penetration_cm", "ground_shift_cm", "chain_residual_m", "ik_seconds", "ik_fps", "scale"):
        v = getattr(rep, f)
        assert isinstance(v, float) and math.isfinite(v) and v >= 0, (f, v)
    assert 0 < rep.kp_err_mean_m <= rep.kp_err_max_m < 0.3
    assert 0 < rep.stance_fraction <= 1 and rep.ik_fps > 10
    assert rep.chain_residual_m == 0.0 and isinstance(rep.limit_violations, int)
    assert isinstance(rep.ik_restarts, int) and 0 <= rep.ik_restarts < rep.frames
    assert set(rep.kp_err_by_body_m) == set(robot_config.BODY_KEYS)
    # The per-body errors average to the overall mean.
    assert np.mean(list(rep.kp_err_by_body_m.values())) == pytest.approx(rep.kp_err_mean_m, rel=1e-6)
    row = rep.row("x.npz")
    assert tuple(row) == rt.QUALITY_FIELDS and row["file"] == "x.npz"
    assert "fr" in rep.line() and "kp err" in rep.line()


def test_scaled_keypoints_identity_and_scale(toy_walk):
    # Same robot, no lock, heights as given: the targets are the input keypoints (the knees up
    # to the triangle rule's use of standing segment lengths).
    s = kp.Settings(stance_lock="off", ground=False)
    pos, quat = kp.scaled_keypoints(toy_walk, "toy_a", "toy_a", s)
    knees = [robot_config.BODY_KEYS.index("left_knee"), robot_config.BODY_KEYS.index("right_knee")]
    rest = [i for i in range(len(robot_config.BODY_KEYS)) if i not in knees]
    np.testing.assert_allclose(pos[:, rest], toy_walk.body_pos[:, rest], atol=1e-9)
    assert np.abs(pos[:, knees] - toy_walk.body_pos[:, knees]).max() < 0.01
    dots = np.abs(np.sum(quat * toy_walk.body_quat, -1))
    assert dots.min() > 1 - 1e-9
    # To the taller toy_b the hip-centre path scales by s in every axis about the first ground point.
    sc = kp.leg_scale("toy_a", "toy_b")
    pos_b, _ = kp.scaled_keypoints(toy_walk, "toy_a", "toy_b", s)
    hips = [robot_config.BODY_KEYS.index("left_hip"), robot_config.BODY_KEYS.index("right_hip")]
    c_s, c_t = toy_walk.body_pos[:, hips].mean(1), pos_b[:, hips].mean(1)
    o = np.array([c_s[0, 0], c_s[0, 1], 0.0])
    np.testing.assert_allclose(c_t, o + sc * (c_s - o), atol=2e-3)


def test_toy_retarget_without_shared_files(toy_walk):
    # The built-in robots need no upstream files: the whole pipeline, feet down, within limits.
    out, rep = rt.retarget(toy_walk, "toy_b")
    target = robots.load("toy_b")
    mask, _, _ = kp.stance("toy_a", toy_walk)
    soles, stance = _stance_soles(target, out, mask)
    assert stance.max() < 0.02 and soles.min() > -0.005
    assert rep.limit_violations == 0 and rep.kp_err_mean_m < 0.02
    assert rep.foot_slide_cm_s < 1.5


def test_settings_are_validated():
    with pytest.raises(ValueError, match="follow, fixed, off"):
        kp.Settings(stance_lock="glue")
    with pytest.raises(ValueError, match="daqp"):
        kp.Settings(solver="nope")
    with pytest.raises(ValueError, match="groups"):
        kp.Settings(costs=kp.DEFAULT_COSTS[:-1])
    with pytest.raises(ValueError, match="relative_costs"):
        kp.Settings(relative_costs=(("hand", "hand", 1.0),))


# ----------------------------------------------------------------------------- cache, corpus, CLI


@pytest.fixture
def results_dir(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "RESULTS_DIR", tmp_path / "results")
    return tmp_path / "results"


def test_cache_layout_is_what_corpus_reads(results_dir, toy_walk):
    clips = [toy_walk, synthetic.synthesize("toy_a", "squat", 2.0, 0)]
    train = corpus.cache_dir("toy_b", "train")
    assert train == results_dir / "cache" / "retarget" / "toy_b"
    res = rc.retarget_motions(clips, "toy_a", "toy_b", train, "train")
    assert [r.status for r in res] == ["ok", "ok"]
    assert sorted(p.name for p in train.glob("*.npz")) == ["squat_0__toy_a.npz", "walk_0__toy_a.npz"]
    rows = list(csv.DictReader(open(train / "quality.csv")))
    assert [r["file"] for r in rows] == ["squat_0__toy_a.npz", "walk_0__toy_a.npz"]
    js = json.loads((train / "quality.json").read_text())
    assert set(js[0]["kp_err_by_body_m"]) == set(robot_config.BODY_KEYS)
    # motion.corpus serves the cached clips for the target robot.
    got = corpus.load("toy_b", "train")
    assert sorted(m.name for m in got) == ["squat_0", "walk_0"]
    assert all(m.robot == "toy_b" and m.source.startswith("retarget:toy_a:synthetic:") for m in got)
    # A second run finds them cached; force redoes them, and so do other settings (never a stale clip).
    assert [r.status for r in rc.retarget_motions(clips, "toy_a", "toy_b", train, "train")] == ["cached"] * 2
    assert [r.status for r in rc.retarget_motions(clips[:1], "toy_a", "toy_b", train, "train", force=True)] == ["ok"]
    said = []
    other = kp.Settings(stance_lock="fixed")
    assert [r.status for r in rc.retarget_motions(clips[:1], "toy_a", "toy_b", train, "train", settings=other,
                                                  echo=said.append)] == ["ok"]
    assert said[0].startswith("redo    walk_0__toy_a.npz: made with other retarget settings")
    assert [r.status for r in rc.retarget_motions(clips[:1], "toy_a", "toy_b", train, "train",
                                                  settings=other)] == ["cached"]
    # Held-out splits go to their own folders, which the training corpus does not read.
    static = corpus.cache_dir("toy_b", "static")
    assert static == train / "heldout" / "static"
    rc.retarget_motions(clips[:1], "toy_a", "toy_b", static, "static")
    assert len(corpus.load("toy_b", "train")) == 2 and len(corpus.load("toy_b", "static")) == 1


def test_heldout_clips_never_enter_the_training_cache(results_dir, toy_walk):
    from dataclasses import replace

    held = replace(toy_walk, source="/x/motions/heldout/lafan/clip.csv")
    train = corpus.cache_dir("toy_b", "train")
    with pytest.raises(ValueError, match="held-out"):
        rc.retarget_motions([held], "toy_a", "toy_b", train, "train")
    with pytest.raises(ValueError, match="held-out"):  # a held-out split aimed at the training folder
        rc.retarget_motions([held], "toy_a", "toy_b", train, "lafan")
    assert not list(train.glob("*.npz"))
    res = rc.retarget_motions([held], "toy_a", "toy_b", corpus.cache_dir("toy_b", "lafan"), "lafan")
    assert res[0].status == "ok"
    assert "/heldout/" in motion.load_npz(res[0].path).source  # the leak check of motion.corpus still sees it


def _cli(*argv) -> tuple[int, str]:
    parser = argparse.ArgumentParser(prog="study")
    motions_cli.register_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["motions", "retarget", *argv])
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = args.func(args)
    return rc, buf.getvalue()


def test_cli_retarget(tmp_path, results_dir, toy_walk):
    src = motion.save(toy_walk, tmp_path / "clips" / "walk.npz")
    out = tmp_path / "out"
    rc, text = _cli("--source", "toy_a", "--target", "toy_b", str(src.parent), "--out", str(out))
    assert rc == 0, text
    lines = text.strip().splitlines()
    assert lines[1].startswith("ok      walk_0__toy_a.npz:") and "kp err" in lines[1] and "slide" in lines[1]
    assert lines[-1].startswith("1 retargeted, 0 cached, 0 failed;")
    assert motion.load_npz(out / "walk_0__toy_a.npz", "toy_b").num_frames == toy_walk.num_frames
    rc, text = _cli("--source", "toy_a", "--target", "toy_b", str(src), "--out", str(out))
    assert rc == 0 and "cached  walk_0__toy_a.npz" in text
    # Without --out a file goes to the target's cache for its split (train here).
    rc, text = _cli("--source", "toy_a", "--target", "toy_b", str(src), "--stance-lock", "fixed")
    assert rc == 0 and (corpus.cache_dir("toy_b", "train") / "walk_0__toy_a.npz").is_file()
    with pytest.raises(FileNotFoundError, match="missing.csv: no such file or folder"):  # study.cli: exit 2
        _cli("--source", "toy_a", "--target", "toy_b", str(tmp_path / "missing.csv"))
    from study import cli as study_cli

    assert study_cli.main(["motions", "retarget", "--source", "toy_a", "--target", "toy_b",
                           str(tmp_path / "missing.csv")]) == 2


def test_cache_names_keep_same_named_clips_apart(tmp_path, toy_walk):
    from dataclasses import replace

    other = replace(toy_walk, source="/elsewhere/walk_0.csv")  # same clip name, another source
    a = rc.retarget_motions([toy_walk], "toy_a", "toy_b", tmp_path, "static")[0]
    b = rc.retarget_motions([other], "toy_a", "toy_b", tmp_path, "static")[0]  # a later run, alone
    assert a.status == b.status == "ok" and a.path != b.path
    assert b.path.name.startswith("walk_0_") and b.path.name.endswith("__toy_a.npz")
    again = rc.retarget_motions([toy_walk, other], "toy_a", "toy_b", tmp_path, "static")
    assert [r.status for r in again] == ["cached", "cached"] and [r.path for r in again] == [a.path, b.path]


def test_range_bound_names_the_joints_at_their_limits():
    """Joints within RANGE_TOL of a range end in more than half of the frames, most often first."""
    toy = robots.load("toy_b")
    mj = toy.mj_model
    jid = {n: mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, n) for n in
           ("left_hip_pitch_joint", "left_knee_joint", "right_knee_joint")}
    adr = {n: mj.jnt_qposadr[j] for n, j in jid.items()}
    rng = {n: mj.jnt_range[j] for n, j in jid.items()}
    q = np.tile(np.asarray(toy.default_qpos, dtype=float), (4, 1))
    q[:, adr["left_hip_pitch_joint"]] = rng["left_hip_pitch_joint"][0]           # 4 of 4 frames, lower end
    q[:3, adr["right_knee_joint"]] = rng["right_knee_joint"][1] - rt.RANGE_TOL / 2  # 3 of 4, within the tolerance
    q[:2, adr["left_knee_joint"]] = rng["left_knee_joint"][1]                     # 2 of 4: not more than half
    assert rt.range_bound(toy, q) == ["left_hip_pitch_joint", "right_knee_joint"]
    assert rt.range_bound(toy, q[:0]) == []


def test_report_line_flags_poor_clips():
    base = dict(clip="c", source_robot="g1", target_robot="h1", source="s", frames=10, seconds=0.2, scale=1.0,
                kp_err_mean_m=0.01, kp_err_max_m=0.3, kp_err_by_body_m={}, foot_slide_cm_s=0.0,
                source_foot_slide_cm_s=0.0, stance_height_cm=0.0, penetration_cm=0.0, stance_fraction=1.0,
                ground_shift_cm=0.0, limit_violations=0, chain_residual_m=0.0, ik_restarts=0, ik_seconds=0.1,
                ik_fps=100.0)
    assert not rt.Report(**base).poor and "POOR" not in rt.Report(**base).line()
    rep = rt.Report(**base, poor_frames=3, range_bound="left_hip_pitch,right_hip_pitch")
    assert rep.poor and "POOR: 3 frame(s) miss by > 25 cm, at the range limit of left_hip_pitch" in rep.line()
    assert rep.row()["poor_frames"] == 3 and rep.row()["range_bound"] == "left_hip_pitch,right_hip_pitch"


@pytest.mark.shared
def test_h1_cannot_reach_the_deep_box_lift():
    """The held-out G1 box lift bends the hips past 2 rad with the waist pitched to its limit: H1's
    hips stop at 1.57 rad and it has no waist pitch, so the clip is poor and the report says why."""
    path = MOTIONS / "heldout/static/holosoma/sub3_largebox_003_mj.npz"
    if not path.is_file():
        pytest.skip(f"{path} not present")
    m = motion.load(path, "g1")
    _, rep = rt.retarget(m.frames(0, 60), "h1")
    assert rep.poor and rep.poor_frames > 5
    assert {"left_hip_pitch", "right_hip_pitch"} <= set(rep.range_bound.split(","))


def test_parallel_retarget_writes_the_files_of_one_process(tmp_path, toy_walk):
    """jobs=2 retargets the clips in worker processes: the same NPZ arrays and quality rows (but the
    IK timings) as one process, results in the clips' order; a bad jobs value is refused."""
    clips = [toy_walk, synthetic.synthesize("toy_a", "squat", 2.0, 0), synthetic.synthesize("toy_a", "stand", 1.0, 0)]
    one, two = tmp_path / "one", tmp_path / "two"
    r1 = rc.retarget_motions(clips, "toy_a", "toy_b", one, "static")
    r2 = rc.retarget_motions(clips, "toy_a", "toy_b", two, "static", jobs=2)
    assert [r.path.name for r in r1] == [r.path.name for r in r2] and [r.status for r in r2] == ["ok"] * 3
    for r in r1:
        a, b = np.load(r.path), np.load(two / r.path.name)
        assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)
    strip = lambda rows: [{k: v for k, v in row.items() if k not in ("ik_seconds", "ik_fps")} for row in rows]  # noqa: E731, timings
    assert strip(json.loads((one / "quality.json").read_text())) == strip(json.loads((two / "quality.json").read_text()))
    with pytest.raises(ValueError, match="jobs = 0"):
        rc.retarget_motions(clips, "toy_a", "toy_b", two, "static", jobs=0)
