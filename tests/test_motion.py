"""Motions: the shared corpus loads as SOURCES.md lists it; FK, resampling, malformed and hostile
files, the synthetic corpus, windows, stacking, save/load, the corpus rule and the CLI."""

import argparse
import contextlib
import io
import logging
import os
import pickle
import subprocess
import sys
import zlib
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pytest

from study import paths, quat
from study.motions import cli as motions_cli, corpus, io as motion_io, motion, synthetic
from study.robots import model as robots
from study.robots import config as robot_config
from study.motions.errors import MotionFormatError, UnsafePickleError, WrongRobotError

MOTIONS = paths.motions_dir()
needs_motions = pytest.mark.skipif(MOTIONS is None, reason="../shared/motions is absent (no real motion corpus)")
ROOT = Path(__file__).resolve().parent.parent

# Every motion file of ../shared/motions/SOURCES.md (sections 3 and 6), at its place in the train/heldout
# layout: (path, robot, format, fps, frames as stored in the file).
EXPECTED = [
    ("heldout/static/g1_moves_bonus/B_HandsUp.csv", "g1", "unitree_csv", 60.0, 442),
    ("heldout/static/g1_moves_bonus/B_HandsChop.csv", "g1", "unitree_csv", 60.0, 1766),
    ("heldout/static/g1_moves_bonus/B_Fence1.csv", "g1", "unitree_csv", 60.0, 1620),
    ("heldout/static/g1_moves_bonus/B_Fence2.csv", "g1", "unitree_csv", 60.0, 638),
    ("train/g1_moves/dance/B_StretchDance.csv", "g1", "unitree_csv", 60.0, 2586),
    ("train/g1_moves/dance/B_WiggleDance.csv", "g1", "unitree_csv", 60.0, 2237),
    ("train/g1_moves/dance/J_Dance20_DWG.csv", "g1", "unitree_csv", 60.0, 938),
    ("train/g1_moves/dance/J_ShortDance13_SingleLadies.csv", "g1", "unitree_csv", 60.0, 842),
    ("train/g1_moves/dance/J_Dance19_LetsGO.csv", "g1", "unitree_csv", 60.0, 1491),
    ("train/g1_moves/dance/J_Dance12_LushLife.csv", "g1", "unitree_csv", 60.0, 2136),
    ("train/g1_moves/dance/J_ShortDance16_JazzWalk.csv", "g1", "unitree_csv", 60.0, 637),
    ("train/g1_moves/dance/J_Dance17_Shuffle.csv", "g1", "unitree_csv", 60.0, 1922),
    ("train/g1_moves/karate/M_Move19.csv", "g1", "unitree_csv", 60.0, 1012),
    ("train/g1_moves/karate/M_Move18.csv", "g1", "unitree_csv", 60.0, 1003),
    ("train/g1_moves/karate/M_ShortMove12.csv", "g1", "unitree_csv", 60.0, 467),
    ("train/g1_moves/karate/M_ShortMove14.csv", "g1", "unitree_csv", 60.0, 393),
    ("train/g1_moves/karate/B_SpinKarate.csv", "g1", "unitree_csv", 60.0, 1540),
    ("heldout/static/g1_moves_bonus/B_HandsUp.npz", "g1", "mjlab_npz", 60.0, 441),
    ("train/g1_moves/karate/M_ShortMove14.npz", "g1", "mjlab_npz", 60.0, 392),
    ("heldout/lafan/unitree_rl_mjlab/g1/dance1_subject2.csv", "g1", "unitree_csv", 30.0, 3945),
    ("heldout/lafan/lafan1_retargeting_mirror/g1/dance2_subject3.csv", "g1", "unitree_csv", 30.0, 6771),
    ("heldout/lafan/lafan1_retargeting_mirror/g1/walk1_subject1.csv", "g1", "unitree_csv", 30.0, 7840),
    ("heldout/lafan/lafan1_retargeting_mirror/g1/walk4_subject1.csv", "g1", "unitree_csv", 30.0, 4918),
    ("heldout/lafan/lafan1_retargeting_mirror/g1/run1_subject2.csv", "g1", "unitree_csv", 30.0, 7135),
    ("heldout/lafan/lafan1_retargeting_mirror/g1/jumps1_subject1.csv", "g1", "unitree_csv", 30.0, 7334),
    ("heldout/lafan/lafan1_retargeting_mirror/g1/fight1_subject2.csv", "g1", "unitree_csv", 30.0, 7347),
    ("heldout/lafan/lafan1_retargeting_mirror/g1/fallAndGetUp3_subject1.csv", "g1", "unitree_csv", 30.0, 3066),
    ("heldout/lafan/lafan1_retargeting_mirror/h1/walk1_subject1.csv", "h1", "unitree_csv", 30.0, 7840),
    ("heldout/lafan/lafan1_retargeting_mirror/h1/dance1_subject2.csv", "h1", "unitree_csv", 30.0, 3945),
    ("heldout/lafan/lafan1_retargeting_mirror/h1/run1_subject2.csv", "h1", "unitree_csv", 30.0, 7135),
    ("heldout/lafan/lafan1_retargeting_mirror/h1/fight1_subject2.csv", "h1", "unitree_csv", 30.0, 7347),
    ("train/unitree_rl_lab_dances/G1_Take_102.bvh_60hz.csv", "g1", "unitree_csv", 60.0, 1749),
    ("train/unitree_rl_lab_dances/G1_gangnam_style_V01.bvh_60hz.csv", "g1", "unitree_csv", 60.0, 1942),
    ("heldout/static/holosoma/sub3_largebox_003_mj.npz", "g1", "holosoma_npz", 50.0, 325),
    ("train/protomotions_kimodo/output_wave.csv", "g1", "kimodo_csv", 30.0, 150),
    ("train/protomotions_kimodo/output_high5.csv", "g1", "kimodo_csv", 30.0, 150),
    ("train/protomotions_kimodo/output_walk.csv", "g1", "kimodo_csv", 30.0, 150),
    ("train/protomotions_kimodo/output_dance.csv", "g1", "kimodo_csv", 30.0, 150),
    ("train/protomotions_kimodo/output_jumpjack.csv", "g1", "kimodo_csv", 30.0, 120),
    ("train/asap/0-TairanTestbed_TairanTestbed_CR7_video_CR7_level1_filter_amass.pkl", "g1", "asap_pkl", 30.0, 119),
    ("train/asap/0-motions_raw_tairantestbed_smpl_video_squat_level1_filter_amass.pkl", "g1", "asap_pkl", 30.0, 158),
    ("train/asap/0-motions_raw_tairantestbed_smpl_video_single_foot_balance_level1_filter_amass.pkl", "g1",
     "asap_pkl", 30.0, 218),
    ("train/asap/0-motions_raw_tairantestbed_smpl_video_walk_level1_filter_amass.pkl", "g1", "asap_pkl", 30.0, 152),
    ("train/gmt/squat.pkl", "g1", "gmt_pkl", 59.99, 304),
    ("train/gmt/walk_stand.pkl", "g1", "gmt_pkl", 29.93, 222),
    ("train/gmt/airkick_stand.pkl", "g1", "gmt_pkl", 29.89, 200),
    ("train/gmt/dance_waltz.pkl", "g1", "gmt_pkl", 33.25, 269),
    # SOURCES.md section 6: the LAFAN1 train split (27 G1 clips; frames = rows of each file, as listed there).
    ("train/lafan1_retargeting_mirror/g1/dance1_subject1.csv", "g1", "unitree_csv", 30.0, 3945),
    ("train/lafan1_retargeting_mirror/g1/dance1_subject3.csv", "g1", "unitree_csv", 30.0, 3945),
    ("train/lafan1_retargeting_mirror/g1/dance2_subject1.csv", "g1", "unitree_csv", 30.0, 6771),
    ("train/lafan1_retargeting_mirror/g1/dance2_subject2.csv", "g1", "unitree_csv", 30.0, 6771),
    ("train/lafan1_retargeting_mirror/g1/dance2_subject4.csv", "g1", "unitree_csv", 30.0, 6771),
    ("train/lafan1_retargeting_mirror/g1/dance2_subject5.csv", "g1", "unitree_csv", 30.0, 6771),
    ("train/lafan1_retargeting_mirror/g1/fight1_subject3.csv", "g1", "unitree_csv", 30.0, 7347),
    ("train/lafan1_retargeting_mirror/g1/fight1_subject5.csv", "g1", "unitree_csv", 30.0, 7347),
    ("train/lafan1_retargeting_mirror/g1/fightAndSports1_subject1.csv", "g1", "unitree_csv", 30.0, 7355),
    ("train/lafan1_retargeting_mirror/g1/fightAndSports1_subject4.csv", "g1", "unitree_csv", 30.0, 7355),
    ("train/lafan1_retargeting_mirror/g1/jumps1_subject2.csv", "g1", "unitree_csv", 30.0, 7334),
    ("train/lafan1_retargeting_mirror/g1/jumps1_subject5.csv", "g1", "unitree_csv", 30.0, 7334),
    ("train/lafan1_retargeting_mirror/g1/run1_subject5.csv", "g1", "unitree_csv", 30.0, 7135),
    ("train/lafan1_retargeting_mirror/g1/run2_subject1.csv", "g1", "unitree_csv", 30.0, 7345),
    ("train/lafan1_retargeting_mirror/g1/run2_subject4.csv", "g1", "unitree_csv", 30.0, 7345),
    ("train/lafan1_retargeting_mirror/g1/sprint1_subject2.csv", "g1", "unitree_csv", 30.0, 8194),
    ("train/lafan1_retargeting_mirror/g1/sprint1_subject4.csv", "g1", "unitree_csv", 30.0, 8194),
    ("train/lafan1_retargeting_mirror/g1/walk1_subject2.csv", "g1", "unitree_csv", 30.0, 7840),
    ("train/lafan1_retargeting_mirror/g1/walk1_subject5.csv", "g1", "unitree_csv", 30.0, 7840),
    ("train/lafan1_retargeting_mirror/g1/walk2_subject1.csv", "g1", "unitree_csv", 30.0, 7146),
    ("train/lafan1_retargeting_mirror/g1/walk2_subject3.csv", "g1", "unitree_csv", 30.0, 7146),
    ("train/lafan1_retargeting_mirror/g1/walk2_subject4.csv", "g1", "unitree_csv", 30.0, 7146),
    ("train/lafan1_retargeting_mirror/g1/walk3_subject1.csv", "g1", "unitree_csv", 30.0, 7399),
    ("train/lafan1_retargeting_mirror/g1/walk3_subject2.csv", "g1", "unitree_csv", 30.0, 7399),
    ("train/lafan1_retargeting_mirror/g1/walk3_subject3.csv", "g1", "unitree_csv", 30.0, 7399),
    ("train/lafan1_retargeting_mirror/g1/walk3_subject4.csv", "g1", "unitree_csv", 30.0, 7399),
    ("train/lafan1_retargeting_mirror/g1/walk3_subject5.csv", "g1", "unitree_csv", 30.0, 7399),
]
# SOURCES.md section 4: H1 frames beyond Unitree's H1 limits (more than 0.02 rad outside).
H1_FRAMES_BEYOND = {"walk1_subject1": 273, "run1_subject2": 184, "dance1_subject2": 438, "fight1_subject2": 576}


@pytest.fixture(scope="module")
def g1():
    return _robot_or_skip("g1")


@pytest.fixture(scope="module")
def toy_a():
    return robots.load("toy_a")


def _robot_or_skip(name):
    """The built robot, or a skip that says why it cannot be built here."""
    if name not in robot_config.names():
        pytest.skip(f"robots/{name}.toml does not exist yet (robot {name} not configured)")
    try:
        return robots.load(name)
    except paths.AssetError as e:
        pytest.skip(f"{name}: upstream robot files not available ({e})")


def _cli(argv):
    """Run `study motions ...` through motions_cli.register_cli alone; (exit code, stdout)."""
    parser = argparse.ArgumentParser(prog="study")
    motions_cli.register_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = args.func(args)
    return rc, out.getvalue()


def _csv_rows(m: motion.Motion, quat="xyzw"):
    q = m.root_quat[:, [1, 2, 3, 0]] if quat == "xyzw" else m.root_quat
    return np.concatenate([m.root_pos, q, m.joint_pos], 1)


def _write_csv(path, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(",".join(f"{v:.9g}" for v in r) for r in rows) + "\n")
    return path


# ----------------------------------------------------------------------------- the shared corpus


@needs_motions
def test_expected_table_covers_the_corpus():
    files, _ = motion.motion_files(MOTIONS)
    found = {str(p.relative_to(MOTIONS)) for p in files}
    assert found == {e[0] for e in EXPECTED}, (found ^ {e[0] for e in EXPECTED})


@needs_motions
@pytest.mark.parametrize("rel,robot_name,fmt,fps,frames", EXPECTED, ids=[Path(e[0]).name for e in EXPECTED])
def test_every_shared_file_loads(rel, robot_name, fmt, fps, frames):
    robot = _robot_or_skip(robot_name)
    path = MOTIONS / rel
    raws = motion_io.parse(path)
    assert len(raws) == 1
    raw = raws[0]
    assert raw.format == fmt and raw.robot == robot_name and raw.frames == frames
    assert raw.fps == pytest.approx(fps, abs=0.01 if fmt == "gmt_pkl" else 1e-9)
    m = motion.load(path, robot)
    assert m.robot == robot_name and m.fps == 50.0 and m.source == str(path)
    assert m.num_frames == int(np.floor((frames - 1) / raw.fps * 50 + 1e-9)) + 1
    for k in motion.ARRAY_FIELDS:
        assert np.all(np.isfinite(getattr(m, k))), k
    np.testing.assert_allclose(np.linalg.norm(m.root_quat, axis=1), 1.0, atol=1e-9)
    lo, hi = robot.joint_limits.T
    assert np.all(m.joint_pos >= lo - 1e-12) and np.all(m.joint_pos <= hi + 1e-12)
    assert m.body_pos.shape == (m.num_frames, len(robot.tracked_bodies), 3)
    if robot_name == "g1" and "kimodo" not in rel:
        assert not m.clipped, m.clipped.summary()  # SOURCES.md: all G1 files are within the G1 ranges
    if robot_name == "h1":
        assert m.clipped and "hip_pitch" in m.clipped.summary()


@needs_motions
def test_h1_limit_violations_match_sources():
    h1 = _robot_or_skip("h1")
    for clip, n in H1_FRAMES_BEYOND.items():
        raw = motion_io.parse(MOTIONS / f"heldout/lafan/lafan1_retargeting_mirror/h1/{clip}.csv")[0]
        _, report = motion.clip_limits(h1, motion_io.to_qpos(raw, h1), tol=0.02)
        assert report.frames == n, (clip, report.summary())


@needs_motions
def test_fk_of_g1_npz_reproduces_body_pos(g1):
    path = MOTIONS / "train/g1_moves/karate/M_ShortMove14.npz"
    z = np.load(path)
    raw = motion_io.parse(path)[0]
    qpos = motion_io.to_qpos(raw, g1)
    ids = [g1.mj_model.body(n).id for n in motion_io.MJLAB_G1_BODIES]
    pos, quat = motion.forward_kinematics(g1, qpos, ids)
    assert np.abs(pos - z["body_pos_w"]).max() < 1e-4
    dots = np.abs(np.sum(quat * z["body_quat_w"], -1))
    assert dots.min() > 1 - 1e-6
    # Through the whole pipeline: 50 Hz frame 5j is at 60 Hz frame 6j.
    m = motion.load(path, g1)
    cols = [motion_io.MJLAB_G1_BODIES.index(b) for b in g1.tracked_bodies]
    j = np.arange((m.num_frames - 1) // 5 + 1)
    assert np.abs(m.body_pos[5 * j] - z["body_pos_w"][6 * j][:, cols]).max() < 1e-4
    # The CSV of the same clip (xyzw root) gives the NPZ's qpos (wxyz root), frame for frame.
    csv = motion_io.to_qpos(motion_io.parse(MOTIONS / "train/g1_moves/karate/M_ShortMove14.csv")[0], g1)
    np.testing.assert_allclose(csv[:-1], qpos, atol=2e-5)


@needs_motions
def test_holosoma_qpos_layout(g1):
    path = MOTIONS / "heldout/static/holosoma/sub3_largebox_003_mj.npz"
    z = np.load(path)
    qpos = motion_io.to_qpos(motion_io.parse(path)[0], g1)
    names = [str(n) for n in z["body_names"]]
    legs = [n for n in names if n in motion_io.MJLAB_G1_BODIES[:13]]
    pos, _ = motion.forward_kinematics(g1, qpos, [g1.mj_model.body(n).id for n in legs])
    assert np.abs(pos - z["body_pos_w"][:, [names.index(n) for n in legs]]).max() < 1e-3


@needs_motions
def test_asap_23dof_expands_wrists_to_zero(g1):
    path = MOTIONS / EXPECTED[40][0]
    raw = motion_io.parse(path)[0]
    assert raw.order is motion_io.G1_23
    qpos = motion_io.to_qpos(raw, g1)
    wrists = [g1.qpos_adr[i] for i, n in enumerate(g1.joint_names) if "wrist" in n]
    assert len(wrists) == 6 and np.all(qpos[:, wrists] == 0.0)
    np.testing.assert_array_equal(qpos[:, g1.qpos_adr[:19]], raw.joints[:, :19])


@needs_motions
def test_g1_clip_refused_for_another_robot(toy_a):
    with pytest.raises(WrongRobotError, match="toy_a"):
        motion.load(MOTIONS / "train/gmt/squat.pkl", toy_a)


# ----------------------------------------------------------------------------- resampling


def _analytic(robot, fps, seconds=4.0):
    t = np.arange(int(round(seconds * fps)) + 1) / fps
    q = np.tile(robot.default_qpos, (t.size, 1))
    q[:, 0] = 0.3 * np.sin(1.5 * t)
    yaw = 1.2 * t  # turns past pi: the quaternion crosses hemispheres
    q[:, 3:7] = np.stack([np.cos(yaw / 2), 0 * t, 0 * t, np.sin(yaw / 2)], 1)
    q[:, robot.qpos_adr[0]] = -0.2 + 0.3 * np.sin(2.0 * t)
    return t, q


@pytest.mark.parametrize("fps", [30.0, 60.0])
def test_resampling_of_an_analytic_trajectory(toy_a, fps):
    _, q = _analytic(toy_a, fps)
    m = motion.from_qpos(toy_a, q, fps, "analytic", "test")
    t = np.arange(m.num_frames) / 50.0
    assert m.num_frames == 201 and t[-1] == pytest.approx(4.0)
    h2 = (1 / fps) ** 2 / 8  # linear interpolation error bound / max |f''|
    np.testing.assert_allclose(m.root_pos[:, 0], 0.3 * np.sin(1.5 * t), atol=0.3 * 2.25 * h2 + 1e-9)
    np.testing.assert_allclose(m.joint_pos[:, 0], -0.2 + 0.3 * np.sin(2.0 * t), atol=0.3 * 4 * h2 + 1e-9)
    np.testing.assert_allclose(np.linalg.norm(m.root_quat, axis=1), 1.0, atol=1e-12)
    want = np.stack([np.cos(0.6 * t), 0 * t, 0 * t, np.sin(0.6 * t)], 1)
    assert np.abs(np.abs(np.sum(m.root_quat * want, 1)) - 1).max() < 1e-9  # slerp is exact for a constant rate
    np.testing.assert_allclose(np.linalg.norm(m.body_quat, axis=-1), 1.0, atol=1e-9)
    inner = slice(2, -2)
    h = 1 / fps  # a finite difference of the piecewise-linear interpolant errs by up to h |f''| / 2
    np.testing.assert_allclose(m.joint_vel[inner, 0], 0.6 * np.cos(2.0 * t[inner]), atol=0.5 * h * 1.2 + 1e-3)
    pelvis = robot_index(toy_a, "pelvis")
    np.testing.assert_allclose(m.body_ang_vel[inner, pelvis], np.tile([0, 0, 1.2], (m.num_frames - 4, 1)), atol=1e-6)
    np.testing.assert_allclose(m.body_lin_vel[inner, pelvis, 0], 0.45 * np.cos(1.5 * t[inner]),
                               atol=0.5 * h * 0.675 + 1e-3)


def robot_index(robot, key):
    return robot.body_keys.index(key)


def test_slerp_keeps_unit_quaternions():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(500, 4))
    b = rng.normal(size=(500, 4))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    b[:5] = a[:5]  # identical endpoints
    b[5:10] = -a[5:10]  # same rotation, other hemisphere
    for t in (0.0, 0.3, 0.5, 1.0):
        q = quat.slerp(a, b, np.full(500, t))
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat.slerp(a, b, np.zeros(500)), a, atol=1e-12)
    assert np.abs(np.abs(np.sum(quat.slerp(a, b, np.ones(500)) * b, 1)) - 1).max() < 1e-12


def test_joint_limit_violations_are_clipped_and_reported(toy_a):
    q = np.tile(toy_a.default_qpos, (20, 1))
    knee = toy_a.joint_names.index("left_knee")
    hi = toy_a.joint_limits[knee, 1]
    q[5:8, toy_a.qpos_adr[knee]] = hi + 0.3
    m = motion.from_qpos(toy_a, q, 50.0, "over", "test")
    assert m.joint_pos[:, knee].max() == pytest.approx(hi)
    (c,) = m.clipped.joints
    assert c.joint == "left_knee" and c.frames == 3 and c.max_excess == pytest.approx(0.3)
    assert "left_knee" in m.clipped.summary()


# ----------------------------------------------------------------------------- malformed and hostile files


@pytest.fixture(scope="module")
def g1_rows():
    """120 rows of a G1 29-DoF Unitree CSV (xyzw root): a slow turn with small joint waves."""
    t = np.arange(120) / 60.0
    yaw = 0.4 * t
    root = np.stack([0.1 * t, 0 * t, 0.75 + 0.01 * np.sin(t)], 1)
    quat = np.stack([0 * t, 0 * t, np.sin(yaw / 2), np.cos(yaw / 2)], 1)
    joints = 0.05 * np.sin(t[:, None] + np.arange(29)[None])  # inside every G1 range
    return np.concatenate([root, quat, joints], 1)


def test_good_csv_roundtrip(tmp_path, g1, g1_rows):
    """The 120 rows at 60 fps (g1_moves) come back at 50 fps: floor(119 / 60 * 50) + 1 = 100 frames,
    frame k at t = k / 50 s, i.e. at source row 1.2 k. Positions and joint angles interpolate
    linearly between rows: x = 0.1 t is exact, z and the joints are the rows' linear interpolation;
    the root turns about z only (yaw 0.4 t, xyzw in the file), which slerp keeps exact: wxyz
    (cos(0.2 t), 0, 0, sin(0.2 t)). The CSV's joint columns are in G1's joint order."""
    p = _write_csv(tmp_path / "g1_moves" / "ok.csv", g1_rows)
    m = motion.load(p, g1)
    assert m.num_frames == 100 and m.fps == 50.0
    t = np.arange(100) / 50.0
    row = 1.2 * np.arange(100)  # source row of each output frame
    lerp = lambda col: np.interp(row, np.arange(len(g1_rows)), g1_rows[:, col])  # noqa: E731
    np.testing.assert_allclose(m.root_pos[:, 0], 0.1 * t, atol=1e-8)
    np.testing.assert_allclose(m.root_pos[:, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(m.root_pos[:, 2], lerp(2), atol=1e-8)
    np.testing.assert_allclose(m.root_quat, np.stack([np.cos(0.2 * t), 0 * t, 0 * t, np.sin(0.2 * t)], 1), atol=1e-8)
    want = np.stack([lerp(7 + j) for j in range(29)], 1)
    np.testing.assert_allclose(m.joint_pos, want, atol=1e-8)
    np.testing.assert_allclose(m.joint_vel[1:-1], (want[2:] - want[:-2]) / (2 * 0.02), atol=1e-5)  # central
    np.testing.assert_allclose(m.body_pos[:, 0], m.root_pos, atol=1e-9)  # body 0 is the pelvis, the root


@pytest.mark.parametrize("case,match", [
    ("columns", "wrong column count: 35 columns"),
    ("ragged", "row 4 has 35 columns"),
    ("nan", "NaN/inf"),
    ("quat", "non-unit root quaternion: norm 1.5"),
    ("text", "non-numeric value"),
    ("empty", "empty file"),
])
def test_malformed_csv(tmp_path, g1_rows, case, match):
    rows = [list(r) for r in g1_rows]
    if case == "columns":
        rows = [r[:-1] for r in rows]
    elif case == "ragged":
        rows[3] = rows[3][:-1]
    elif case == "nan":
        rows[7][12] = float("nan")
    elif case == "quat":
        for r in rows:
            r[3:7] = [1.5 * v for v in r[3:7]]
    p = tmp_path / "lafan" / f"{case}.csv"
    if case == "text":
        _write_csv(p, rows)
        p.write_text("x,y,z,qx,qy,qz,qw," + ",".join(f"j{i}" for i in range(29)) + "\n" + p.read_text())
    elif case == "empty":
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("\n")
    else:
        _write_csv(p, rows)
    with pytest.raises(MotionFormatError, match=match) as e:
        motion_io.parse(p)
    assert str(e.value).startswith(str(p))


def test_unknown_extension_and_missing_file(tmp_path, toy_a):
    p = tmp_path / "clip.bvh"
    p.write_text("HIERARCHY\n")
    with pytest.raises(MotionFormatError, match=r"clip.bvh: unknown motion format '\.bvh'"):
        motion.load(p, toy_a)
    with pytest.raises(MotionFormatError, match="no such file"):
        motion.load(tmp_path / "absent.csv", toy_a)


def test_g1_csv_for_a_toy_robot(tmp_path, toy_a, g1_rows):
    p = _write_csv(tmp_path / "g1_moves" / "ok.csv", g1_rows)
    with pytest.raises(WrongRobotError, match="do not match robot toy_a: its MJCF has no joint"):
        motion.load(p, toy_a)


def test_csv_quaternion_order_rule(tmp_path, g1):
    m = synthetic.synthesize(g1, "torso_twist", 2.0, seed=1)
    rows = _csv_rows(m, "wxyz")  # G1: 36 columns
    p = _write_csv(tmp_path / "protomotions_kimodo" / "wave.csv", rows)  # kimodo: wxyz, 30 fps
    raw = motion_io.parse(p)[0]
    assert raw.format == "kimodo_csv" and raw.fps == 30.0
    np.testing.assert_allclose(raw.root_quat, m.root_quat, atol=1e-8)
    # wxyz data where the rule expects xyzw: read as xyzw the robot is upside down, as wxyz
    # upright, so the file is refused with the way out in the message.
    tilted = rows.copy()
    tilted[:, 3:7] = [1.0, 0.0, 0.0, 0.0]
    p2 = _write_csv(tmp_path / "g1_moves" / "lying.csv", tilted)
    with pytest.raises(MotionFormatError, match="pass quat_order='wxyz'"):
        motion_io.parse(p2)
    assert motion_io.parse(p2, quat_order="wxyz")[0].format == "kimodo_csv"


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_refused_without_running(tmp_path, toy_a):
    marker = tmp_path / "pwned"
    payloads = {
        "reduce.pkl": pickle.dumps({"fps": 30.0, "root_pos": _Evil(marker)}),
        "nested_asap.pkl": pickle.dumps({"clip": {"dof": _Evil(marker)}}, protocol=2),
        "eval.pkl": b"cbuiltins\neval\n(S'__import__(\"os\").system(\"touch " + str(marker).encode() + b"\")'\ntR.",
        "zlib.pkl": zlib.compress(pickle.dumps([_Evil(marker)])),
    }
    for name, data in payloads.items():
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(UnsafePickleError, match="refusing pickle global") as e:
            motion.load(p, toy_a)
        assert str(e.value).startswith(str(p))
    npy = tmp_path / "evil.npy"
    np.save(npy, np.array([_Evil(marker)], dtype=object), allow_pickle=True)
    with pytest.raises(UnsafePickleError):
        motion.load(npy, toy_a)
    assert not marker.exists()


def test_truncated_and_odd_pickles(tmp_path, g1):
    m = synthetic.synthesize(g1, "stand", 2.0)
    gmt = {"fps": 50.0, "root_pos": m.root_pos.astype(np.float32),
           "root_rot": m.root_quat[:, [1, 2, 3, 0]].astype(np.float32),
           "dof_pos": m.joint_pos[:, list(range(19)) + list(range(22, 26))].astype(np.float32)}
    good = pickle.dumps(gmt)
    (tmp_path / "cut.pkl").write_bytes(good[: len(good) // 2])
    with pytest.raises(MotionFormatError, match="not a readable pickle"):
        motion.load(tmp_path / "cut.pkl", g1)
    (tmp_path / "list.pkl").write_bytes(pickle.dumps([1, 2]))
    with pytest.raises(MotionFormatError, match="expected a motion dict"):
        motion.load(tmp_path / "list.pkl", g1)
    (tmp_path / "gz.pkl").write_bytes(zlib.compress(good))  # joblib's zlib compression
    out = motion.load(tmp_path / "gz.pkl", g1)
    np.testing.assert_allclose(out.joint_pos[:, :19], m.joint_pos[:, :19], atol=1e-5)
    bad = dict(gmt, dof_pos=gmt["dof_pos"][:, :20])
    (tmp_path / "dof20.pkl").write_bytes(pickle.dumps(bad))
    with pytest.raises(MotionFormatError, match="20 joint columns: no documented joint order"):
        motion.load(tmp_path / "dof20.pkl", g1)


# A NaN is reported by the joint its column holds, in the file's documented joint order.
def _h1_rows(n=40):
    t = np.arange(n) / 30.0
    root = np.stack([0.1 * t, 0 * t, 1.0 + 0 * t], 1)
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))  # xyzw
    return np.concatenate([root, quat, 0.02 * np.sin(t[:, None] + np.arange(19)[None])], 1)


@pytest.mark.parametrize("robot, column, where", [
    ("g1", 7 + 3, "joint left_knee_joint (column 10)"),  # G1 29-DoF: joint 3 is the left knee
    ("g1", 7 + 28, "joint right_wrist_yaw_joint (column 35)"),
    ("h1", 7 + 2, "joint left_hip_pitch (column 9)"),  # H1 19-DoF: yaw, roll, pitch at the hip
    ("h1", 7 + 10, "joint torso (column 17)"),
    ("g1", 4, "root qy (column 4)"),  # the xyzw root quaternion
])
def test_csv_nan_names_its_joint(tmp_path, g1_rows, robot, column, where):
    rows = np.array(g1_rows if robot == "g1" else _h1_rows())
    rows[7, column] = np.nan
    p = _write_csv(tmp_path / "lafan" / f"{robot}.csv", rows)
    with pytest.raises(MotionFormatError) as e:
        motion_io.parse(p)
    assert str(e.value) == f"{p}: 1 NaN/inf value(s) in the CSV values: first at frame 7 in {where}"


def test_nan_in_several_joints_and_other_formats(tmp_path, g1_rows):
    rows = np.array(g1_rows)
    rows[9, 7 + 12] = np.inf
    rows[4, 7 + 0] = np.nan
    rows[5, 7 + 0] = np.nan
    p = _write_csv(tmp_path / "g1_moves" / "two.csv", rows)
    msg = (r"3 NaN/inf value\(s\) in the CSV values: first at frame 4 in joint left_hip_pitch_joint \(column 7\); "
           r"also in joint waist_yaw_joint$")
    with pytest.raises(MotionFormatError, match=msg):
        motion_io.parse(p)
    # kimodo CSVs put qw first
    k = rows[:, [0, 1, 2, 6, 3, 4, 5] + list(range(7, 36))].copy()
    k[~np.isfinite(k)] = 0.0
    k[2, 3] = np.nan
    pk = _write_csv(tmp_path / "protomotions_kimodo" / "k.csv", k)
    with pytest.raises(MotionFormatError, match=r"first at frame 2 in root qw \(column 3\)$"):
        motion_io.parse(pk)
    # a GMT pickle's 23 joints (G1 without wrists), an ASAP clip, an mjlab NPZ
    gmt = {"fps": 30.0, "root_pos": np.zeros((10, 3)), "root_rot": np.tile([0, 0, 0, 1.0], (10, 1)),
           "dof_pos": np.zeros((10, 23))}
    gmt["dof_pos"][6, 19] = np.nan
    (tmp_path / "gmt.pkl").write_bytes(pickle.dumps(gmt))
    with pytest.raises(MotionFormatError, match=r"gmt.pkl: 1 NaN/inf value\(s\) in dof_pos: first at frame 6 in "
                                                r"joint right_shoulder_pitch_joint \(column 19\)$"):
        motion_io.parse(tmp_path / "gmt.pkl")
    asap = {"clip": {"fps": 30, "root_trans_offset": np.zeros((10, 3)), "root_rot": np.tile([0, 0, 0, 1.0], (10, 1)),
                     "dof": np.zeros((10, 23))}}
    asap["clip"]["root_rot"][1, 2] = np.nan
    (tmp_path / "asap.pkl").write_bytes(pickle.dumps(asap))
    with pytest.raises(MotionFormatError, match=r"in root_rot: first at frame 1 in root qz \(column 2\)$"):
        motion_io.parse(tmp_path / "asap.pkl")
    jp = np.zeros((10, 29))
    jp[3, 25] = np.nan
    bq = np.tile([1.0, 0, 0, 0], (10, 30, 1))
    np.savez(tmp_path / "mj.npz", fps=np.array([50.0]), joint_pos=jp, body_pos_w=np.zeros((10, 30, 3)), body_quat_w=bq)
    with pytest.raises(MotionFormatError, match=r"joint_pos: first at frame 3 in joint right_elbow_joint \(column 25\)"):
        motion_io.parse(tmp_path / "mj.npz")


def test_study_npz_and_qpos_nan_name_the_joint(tmp_path, toy_a, stand):
    p = motion.save(stand, tmp_path / "stand.npz")
    d = dict(np.load(p, allow_pickle=False))
    j = 2
    d["joint_pos"] = d["joint_pos"].copy()
    d["joint_pos"][5, j] = np.nan
    np.savez(tmp_path / "nan.npz", **d)
    name = toy_a.joint_names[j]
    with pytest.raises(MotionFormatError, match=rf"nan.npz: 1 NaN/inf value\(s\) in joint_pos: first at frame 5 in "
                                                rf"joint {name} \(column {j}\)$"):
        motion.load_npz(tmp_path / "nan.npz")
    rc, out = _cli(["motions", "check", str(tmp_path / "nan.npz")])
    assert rc == 1 and f"FAILED  {tmp_path / 'nan.npz'}: 1 NaN/inf value(s) in joint_pos: first at frame 5 in " \
                       f"joint {name} (column {j})" in out
    # a qpos given to from_qpos: the column by the model's joint names
    model = toy_a.mj_model
    q = np.tile(toy_a.default_qpos, (4, 1))
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, model.joint(model.njnt - 1).name)
    adr = int(model.jnt_qposadr[jid])
    q[1, adr] = np.nan
    with pytest.raises(ValueError, match=rf"first at frame 1 in joint {model.joint(jid).name} \(column {adr}\)$"):
        motion.from_qpos(toy_a, q, 50.0, "x", "test")
    assert motion.qpos_labels(model)[:7] == motion_io.ROOT_WXYZ


@pytest.mark.parametrize("name, data, looks", [
    ("text.pkl", b"hello, this is not a pickle\n", "text: 'hello, this is not a pickle'"),
    ("x.pkl", b"x,y,z\n1,2,3\n", "text: 'x,y,z'"),  # starts like zlib, is not
    ("zip.pkl", b"PK\x03\x04" + b"\0" * 40, "a zip archive, perhaps an .npz"),
    ("npy.pkl", b"\x93NUMPY\x01\x00" + b"\0" * 40, "a NumPy .npy array"),
    ("bin.pkl", bytes(range(7, 40)), "binary data starting b'\\x07\\x08\\t\\n\\x0b\\x0c\\r\\x0e'"),
    ("gz.pkl", zlib.compress(b"just some text"), "zlib-compressed text: 'just some text'"),
])
def test_a_pkl_that_is_not_a_pickle_says_so(tmp_path, name, data, looks):
    p = tmp_path / name
    p.write_bytes(data)
    with pytest.raises(MotionFormatError) as e:
        motion_io.parse(p)
    assert str(e.value) == f"{p}: not a pickle file ({looks})"
    rc, out = _cli(["motions", "check", str(p)])
    assert rc == 1 and out.splitlines()[0] == f"FAILED  {p}: not a pickle file ({looks})"


def test_multi_clip_asap_pickle(tmp_path, g1):
    m = synthetic.synthesize(g1, "squat", 2.0)
    clip = {"root_trans_offset": m.root_pos, "root_rot": m.root_quat[:, [1, 2, 3, 0]], "fps": 50,
            "dof": m.joint_pos[:, list(range(19)) + list(range(22, 26))]}
    p = tmp_path / "two.pkl"
    p.write_bytes(pickle.dumps({"a": clip, "b": clip}))
    with pytest.raises(MotionFormatError, match="holds 2 clips"):
        motion.load(p, g1)
    assert [x.name for x in motion.load_all(p, g1)] == ["a", "b"]
    b = motion.load(p, g1, clip="b")
    keep = [i for i, n in enumerate(g1.joint_names) if "wrist" not in n]
    np.testing.assert_allclose(b.joint_pos[:, keep], m.joint_pos[:, keep], atol=1e-9)
    assert np.all(b.joint_pos[:, [i for i in range(29) if i not in keep]] == 0)


def test_bad_npz_layouts(tmp_path, g1):
    p = tmp_path / "x.npz"
    np.savez(p, foo=np.zeros(3))
    with pytest.raises(MotionFormatError, match="unknown NPZ layout"):
        motion.load(p, g1)
    np.savez(p, fps=np.array([50.0]), joint_pos=np.zeros((10, 29)), body_pos_w=np.zeros((10, 30, 3)),
             body_quat_w=np.zeros((10, 30, 4)))
    with pytest.raises(MotionFormatError, match="non-unit root quaternion: norm 0"):
        motion.load(p, g1)
    np.savez(p, fps=np.array([50.0]), joint_pos=np.array([[0.0] * 7 + ["a"] * 29], dtype=object))
    with pytest.raises(MotionFormatError, match="pickled object arrays"):
        motion.load(p, g1)


def test_any2any_npy_quaternion_order_by_fk(tmp_path, g1):
    m = synthetic.synthesize(g1, "walk", 2.5, seed=2)
    order = np.random.default_rng(0).permutation(29)
    names = [g1.mjcf_joint_names[i] for i in order]
    ids = list(range(1, g1.mj_model.nbody))
    pos, quat = motion.forward_kinematics(g1, m.qpos, ids)
    for qo in ("xyzw", "wxyz"):
        q = quat[..., [1, 2, 3, 0]] if qo == "xyzw" else quat
        states = np.concatenate([pos, q, np.zeros(pos.shape[:2] + (6,))], -1)
        dpv = np.stack([m.joint_pos[:, order], m.joint_vel[:, order]], -1)
        d = {"dof_pos_vel": dpv, "body_states": states, "dof_names": names,
             "body_names": [g1.mj_model.body(i).name for i in ids], "fps": None}
        p = tmp_path / f"clip_{qo}.npy"
        np.save(p, d, allow_pickle=True)
        out = motion.load(p, g1)
        np.testing.assert_allclose(out.joint_pos, m.joint_pos, atol=1e-9)
        np.testing.assert_allclose(out.body_pos, m.body_pos, atol=1e-9)


# ----------------------------------------------------------------------------- synthetic corpus


def _stance_drift(m, robot):
    """Max horizontal travel of each foot within its stance segments (foot within 2 mm of its lowest)."""
    worst, segs = 0.0, 0
    for key in ("left_foot", "right_foot"):
        p = m.body_pos[:, robot.body_keys.index(key)]
        low = p[:, 2] < p[:, 2].min() + 2e-3
        edges = np.flatnonzero(np.diff(np.concatenate([[0], low.astype(int), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a >= 3:
                segs += 1
                worst = max(worst, float(np.ptp(p[a:b, :2], axis=0).max()))
    return worst, segs


def _sole_min(m, robot):
    model = robot.mj_model
    d = mujoco.MjData(model)
    g = [i for i in range(model.ngeom) if "_foot_contact" in model.geom(i).name]
    out = []
    for q in m.qpos:
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        out.append(d.geom_xpos[g, 2].min() - robot.physics.sphere_radius)
    return np.array(out)


@pytest.mark.parametrize("name", ["g1", "toy_a", "toy_b"])
def test_synthetic_corpus(name):
    robot = _robot_or_skip(name)
    clips = synthetic.synthetic_corpus(robot, seed=0, seconds=5.0)
    assert [c.source.split(":")[1].split()[0] for c in clips] == list(synthetic.KINDS)
    lo, hi = robot.joint_limits.T
    for c in clips:
        assert 3.0 <= c.duration <= 6.6 and c.robot == name and c.fps == 50.0
        for k in motion.ARRAY_FIELDS:
            assert np.all(np.isfinite(getattr(c, k))), (c.name, k)
        assert np.all(c.joint_pos >= lo) and np.all(c.joint_pos <= hi), c.name
        assert not c.clipped, c.clipped.summary()
        drift, segs = _stance_drift(c, robot)
        assert drift < 0.01, (c.name, drift)
        assert np.abs(_sole_min(c, robot)).max() < 1e-3, c.name  # lowest foot on the ground
        if c.source.startswith("synthetic:walk"):
            assert segs >= 6 and c.root_pos[-1, 0] - c.root_pos[0, 0] > 0.5 * synthetic._kin_cached(robot).leg_len
        if c.source.startswith("synthetic:step_in_place"):
            assert segs >= 6 and abs(c.root_pos[-1, 0] - c.root_pos[0, 0]) < 1e-6
    for kind, c in (("squat", clips[1]), ("walk", clips[-1])):  # deterministic: the same call, the same clip
        again = synthetic.synthesize(robot, kind, c.duration, seed=0)
        for k in motion.ARRAY_FIELDS:
            np.testing.assert_array_equal(getattr(again, k), getattr(c, k))
    other = synthetic.synthesize(robot, "walk", clips[-1].duration, seed=1)
    assert not np.array_equal(other.joint_pos, clips[-1].joint_pos)


def test_synthetic_closed_chain_robot():
    luna = _robot_or_skip("luna")
    if not luna.closed_chains:
        pytest.skip("robots/luna.toml declares no closed chain")
    m = synthetic.synthesize(luna, "walk", 3.0)
    drift, _ = _stance_drift(m, luna)
    assert drift < 0.01
    model, d = luna.mj_model, mujoco.MjData(luna.mj_model)
    for f in range(0, m.num_frames, 20):  # the loops are closed: the equality residuals vanish
        d.qpos[:] = m.qpos[f]
        mujoco.mj_forward(model, d)
        assert np.abs(d.efc_pos[: d.ne]).max() < 1e-5
    motor = luna.joint_names.index(luna.closed_chains[0].motors[0])
    assert np.ptp(m.joint_pos[:, motor]) > 0.05  # motors move with the serial ankle


def test_unknown_kind(toy_a):
    with pytest.raises(ValueError, match="valid: stand, squat"):
        synthetic.synthesize(toy_a, "cartwheel")


# ----------------------------------------------------------------------------- windows, stack, files, corpus


@pytest.fixture(scope="module")
def stand(toy_a):
    return motion.from_qpos(toy_a, np.tile(toy_a.default_qpos, (260, 1)), 50.0, "still", "test")


def test_windows(stand):
    short = stand.frames(0, 250)
    w = motion.windows(short, 1.0)
    assert [(x.root_pos.shape[0], x.name) for x in w] == [(50, f"still[{a}:{a + 50}]") for a in range(0, 250, 50)]
    w = motion.windows(short, 1.0, stride_s=0.5)
    assert len(w) == 9 and w[-1].name == "still[200:250]"
    w = motion.windows(stand, 1.0)  # 260 frames: 5 windows + one ending at the last frame
    assert [x.name for x in w][-2:] == ["still[200:250]", "still[210:260]"] and len(w) == 6
    assert all(x.num_frames == 50 for x in w)
    np.testing.assert_array_equal(w[-1].joint_pos, stand.joint_pos[210:260])
    assert [x.name for x in motion.windows(stand.frames(0, 30), 1.0)] == ["still[0:30]"]
    assert [x.name for x in motion.windows(stand, 1.0)] == [x.name for x in motion.windows(stand, 1.0)]
    with pytest.raises(ValueError):
        motion.windows(stand, 0.0)


def test_save_load_roundtrip(tmp_path, toy_a, stand):
    q = np.tile(toy_a.default_qpos, (40, 1))
    q[10:12, toy_a.qpos_adr[3]] = 9.0
    m = motion.from_qpos(toy_a, q, 50.0, "clipped", "test:x")
    p = motion.save(m, tmp_path / "c.npz")
    back = motion.load(p, toy_a)
    assert (back.name, back.source, back.robot, back.fps) == ("clipped", "test:x", "toy_a", 50.0)
    assert back.clipped == m.clipped and back.clipped.joints[0].frames == 2
    for k in motion.ARRAY_FIELDS + ("qpos",):
        np.testing.assert_allclose(getattr(back, k), getattr(m, k), atol=1e-6)
    with pytest.raises(WrongRobotError, match="not 'toy_b'"):
        motion.load(p, robots.load("toy_b"))


def test_qpos_only_npz_rebuilds_the_derived_arrays(tmp_path, toy_a):
    """save(derived=False) keeps qpos alone; load_npz rebuilds every array and keeps the limit report."""
    q = synthetic.synthesize(toy_a, "walk", 2.0, 0).qpos.copy()
    q[10:12, toy_a.qpos_adr[3]] = 9.0
    m = motion.from_qpos(toy_a, q, 50.0, "walk", "test:w")
    full, small = motion.save(m, tmp_path / "full.npz"), motion.save(m, tmp_path / "small.npz", derived=False)
    assert small.stat().st_size < 0.5 * full.stat().st_size
    with np.load(small) as z:
        assert "body_pos" not in z.files and "qpos" in z.files
    back = motion.load_npz(small, toy_a)
    assert back.clipped == m.clipped and back.clipped.joints[0].frames == 2
    for k in motion.ARRAY_FIELDS + ("qpos",):
        np.testing.assert_allclose(getattr(back, k), getattr(m, k), atol=1e-6, err_msg=k)
    assert motion.load_npz(small).robot == "toy_a"  # the robot comes from the file when not given
    with pytest.raises(ValueError, match="50 fps"):
        motion.save(replace(m, fps=30.0), tmp_path / "x.npz", derived=False)
    with np.load(full) as z:
        d = {k: z[k] for k in z.files if k != "body_quat"}
    np.savez(tmp_path / "partial.npz", **d)
    with pytest.raises(MotionFormatError, match="body_quat"):
        motion.load_npz(tmp_path / "partial.npz")


@pytest.fixture
def motion_log(monkeypatch, caplog):
    """caplog for study.motions.motion, whose records do not propagate to the root logger by default."""
    monkeypatch.setattr(corpus.log, "propagate", True)
    return caplog


def test_corpus_rule(tmp_path, monkeypatch, motion_log, toy_a, stand):
    caplog = motion_log
    monkeypatch.setattr(paths, "RESULTS_DIR", tmp_path / "results")
    with pytest.raises(ValueError, match="valid: train, static, lafan"):
        corpus.load(toy_a, "test")
    with caplog.at_level(logging.INFO, logger="study.motions.corpus"):
        clips = synth = corpus.load(toy_a, "train")
    assert len(clips) == len(synthetic.KINDS) and all(c.source.startswith("synthetic:") for c in clips)
    assert "synthetic clips" in caplog.text
    cache = corpus.cache_dir("toy_a")
    motion.save(stand.frames(0, 100, "r1"), cache / "r1.npz")
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="study.motions.corpus"):
        clips = corpus.load(toy_a, "train")
    assert [c.name for c in clips] == ["r1"] and "retargeted clips" in caplog.text
    from dataclasses import replace
    motion.save(replace(stand, name="leak", source="/x/motions/heldout/lafan/a.csv"), cache / "leak.npz")
    with pytest.raises(ValueError, match="held-out sources"):
        corpus.load(toy_a, "train")
    held = corpus.load(toy_a, "lafan")  # no heldout cache: synthetic, another seed
    assert held[0].source.startswith("synthetic:") and held[0].num_frames != synth[0].num_frames


@needs_motions
def test_corpus_real_clips(g1, motion_log):
    caplog = motion_log
    with caplog.at_level(logging.INFO, logger="study.motions.corpus"):
        clips = corpus.load(g1, "static")
    assert sorted(c.name for c in clips) == sorted(["B_Fence1", "B_Fence2", "B_HandsChop", "B_HandsUp", "B_HandsUp",
                                                    "sub3_largebox_003_mj"])
    assert "6 real clips" in caplog.text
    assert all("/heldout/static/" in c.source for c in clips)


# ----------------------------------------------------------------------------- CLI


def test_cli_check_summary(tmp_path, g1, g1_rows):
    d = tmp_path / "g1_moves"
    _write_csv(d / "good.csv", g1_rows)
    _write_csv(d / "sub" / "bad.csv", [r[:-1] for r in g1_rows])
    (d / "README.md").write_text("notes")
    rc, out = _cli(["motions", "check", str(d), str(tmp_path / "missing.csv")])
    lines = out.strip().splitlines()
    assert rc == 1 and lines[-1] == "1 ok, 2 failed (1 non-motion files skipped)"
    assert any(ln.startswith("ok      ") and "good.csv" in ln and "clipped: none" in ln for ln in lines)
    assert any(ln.startswith("FAILED  ") and "bad.csv: wrong column count" in ln for ln in lines)
    rc, out = _cli(["motions", "check", str(d / "good.csv")])
    assert rc == 0 and out.strip().endswith("1 ok, 0 failed")


@needs_motions
def test_cli_check_shared_folder():
    rc, out = _cli(["motions", "check", str(MOTIONS / "train/gmt"), str(MOTIONS / "train/asap")])
    assert rc == 0 and out.strip().splitlines()[-1] == "8 ok, 0 failed (2 non-motion files skipped)"


def test_cli_synth(tmp_path):
    rc, out = _cli(["motions", "synth", "--robot", "toy_b", "--out", str(tmp_path), "--seconds", "3"])
    files = sorted(tmp_path.glob("*.npz"))
    assert rc == 0 and len(files) == len(synthetic.KINDS)
    assert motion.load(files[0], robots.load("toy_b")).robot == "toy_b"


_PREVIEW = ("import argparse, sys; from study.motions import cli as motions_cli; p = argparse.ArgumentParser(); "
            "motions_cli.register_cli(p.add_subparsers()); a = p.parse_args(sys.argv[1:]); sys.exit(a.func(a))")


def test_cli_preview(tmp_path):
    """Skipped only where no offscreen OpenGL context can be made at all (a bare mujoco.Renderer in a
    subprocess, per backend); where one can, `motions preview` must work under that backend, and
    anything else it does (a crash, an error exit) fails the test."""
    probe = ("import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); "
             "r = mujoco.Renderer(m, 16, 16); r.close()")
    gl, reasons = None, []
    for cand in ("egl", "osmesa"):
        env = dict(os.environ, MUJOCO_GL=cand, EGL_PLATFORM=os.environ.get("EGL_PLATFORM", "surfaceless"))
        p = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, timeout=120)
        if p.returncode == 0:
            gl = cand
            break
        reasons.append(f"MUJOCO_GL={cand}: {(p.stderr.strip().splitlines() or ['?'])[-1][:200]}")
    if gl is None:
        pytest.skip("no offscreen OpenGL context here: " + " | ".join(reasons))
    clip = motion.save(synthetic.synthesize(robots.load("toy_a"), "walk", 3.0), tmp_path / "walk.npz")
    out = tmp_path / "strip.png"
    env = dict(os.environ, MUJOCO_GL=gl, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-c", _PREVIEW, "motions", "preview", str(clip), "--robot", "toy_a",
                        "--out", str(out), "--width", "160", "--height", "200"],
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert r.returncode == 0, f"MUJOCO_GL={gl} makes a context, yet the preview failed:\n{r.stdout}{r.stderr}"
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert (w, h) == (6 * 160 + 5 * 3, 200)
