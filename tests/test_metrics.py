"""Deployment metrics on hand-made trajectories."""

import math

import numpy as np
import pytest

from study import quat as qm
from study.rl import metrics


def axis_angle(axis, angle):
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def reference(T=40, B=4, seed=0):
    rng = np.random.default_rng(seed)
    root = np.zeros((T, 3))
    root[:, 0] = np.linspace(0.0, 1.0, T)
    root[:, 2] = 0.75
    quat = np.stack([axis_angle([0, 0, 1], 0.02 * t) for t in range(T)])
    offsets = rng.normal(scale=0.2, size=(B, 3))
    offsets[0] = 0.0  # body 0 is the root, as in the harness's tracked bodies
    bodies = root[:, None, :] + offsets[None]
    return root, quat, bodies


def run(ref_root, root, ref_quat, quat, ref_bodies, bodies, actions, **kw):
    return metrics.rollout_metrics(ref_root, root, ref_quat, quat, ref_bodies, bodies, actions, **kw)


def test_perfect_tracker():
    root, quat, bodies = reference()
    actions = np.full((len(root), 5), 0.3)
    m = run(root, root.copy(), quat, -quat, bodies, bodies.copy(), actions)  # -q is the same rotation
    assert m["success"] is True and m["failure_frame"] == -1 and m["failure_reason"] == ""
    assert m["n_eval_frames"] == m["n_frames"] == len(root)
    for k in ("mpjpe_mm", "base_pos_err_cm", "base_ori_err_deg", "smoothness_mm_per_frame"):
        assert m[k] == pytest.approx(0.0, abs=1e-9), k
    assert not metrics.failure(root, root, quat, quat, bodies[..., 2], bodies[..., 2]).any()


def test_constant_offset_exact_values():
    T, B = 30, 4
    ref_root, ref_quat, ref_bodies = reference(T, B)
    shift = np.array([0.03, 0.04, 0.0])  # 5 cm in the plane
    root = ref_root + shift
    bodies = ref_bodies + shift
    bodies[:, 1, 2] += 0.02  # one body 20 mm high: MPJPE = 20 / 3 non-root bodies
    quat = np.stack([qm.mul(q, axis_angle([0, 0, 1], math.radians(10.0))) for q in ref_quat])
    actions = np.arange(T)[:, None] * np.array([0.003, 0.004])[None]  # 5 mrad per frame
    m = run(ref_root, root, ref_quat, quat, ref_bodies, bodies, actions)
    assert m["success"]
    assert m["mpjpe_mm"] == pytest.approx(20.0 / 3.0, abs=1e-9)
    assert m["base_pos_err_cm"] == pytest.approx(5.0, abs=1e-9)
    assert m["base_ori_err_deg"] == pytest.approx(10.0, abs=1e-9)
    assert m["smoothness_mm_per_frame"] == pytest.approx(5.0, abs=1e-9)
    # Relative to body 1 instead of the root: the other three bodies are 20 mm off (body 1 left out).
    m1 = run(ref_root, root, ref_quat, quat, ref_bodies, bodies, actions, anchor=1)
    assert m1["mpjpe_mm"] == pytest.approx(20.0, abs=1e-9)


def test_fall_root_height_exact_frame():
    T = 12
    ref_root, ref_quat, ref_bodies = reference(T)
    ref_root[:, 2] = 0.75
    root = ref_root.copy()
    root[:, 2] = 0.75 - 0.0625 * np.arange(T)  # error 0.25 exactly at t=4, 0.3125 at t=5
    bodies = ref_bodies.copy()  # bodies stay: only the root criterion fires
    fail = metrics.failure(ref_root, root, ref_quat, ref_quat, ref_bodies[..., 2], bodies[..., 2])
    assert not fail[:5].any() and fail[5:].all()
    m = run(ref_root, root, ref_quat, ref_quat, ref_bodies, bodies, np.zeros((T, 3)))
    assert m["success"] is False and m["failure_frame"] == 5 and m["failure_reason"] == "root_height"
    assert m["n_eval_frames"] == 6
    # Frames 0..5 only: mean of 0.0625 * t = 0.15625 m.
    assert m["base_pos_err_cm"] == pytest.approx(15.625, abs=1e-9)


def test_fall_body_height_exact_threshold():
    T, B = 8, 3
    ref_root, ref_quat, ref_bodies = reference(T, B)
    ref_bz = np.zeros((T, B))
    bz = np.zeros((T, B))
    bz[3:, 2] = 0.3  # exactly the threshold: not a failure
    bz[6:, 2] = 0.3 + 1e-9
    fail = metrics.failure(ref_root, ref_root, ref_quat, ref_quat, ref_bz, bz)
    assert np.flatnonzero(fail).tolist() == [6, 7]
    bodies = ref_bodies.copy()
    bodies[6:, 2, 2] -= 0.31
    m = run(ref_root, ref_root, ref_quat, ref_quat, ref_bodies, bodies, np.zeros((T, 2)))
    assert m["failure_frame"] == 6 and m["failure_reason"] == "body_height"


def test_fall_orientation_exact_frame():
    # Tilt about x by a: the squared geodesic error a^2 crosses 0.8 at a = sqrt(0.8) (51.2 deg); the
    # reference's yaw does not matter, the error is taken relative to it.
    T = 10
    ref_root, ref_quat, ref_bodies = reference(T)
    a_star = math.sqrt(0.8)
    angles = np.array([0.0, 0.2, 0.4, 0.6, a_star - 1e-7, a_star + 1e-7, 1.0, 1.1, 1.2, 1.3])
    quat = np.stack([qm.mul(q, axis_angle([1, 0, 0], a)) for q, a in zip(ref_quat, angles)])
    np.testing.assert_allclose(metrics.tilt_error(ref_quat, quat), angles ** 2, atol=1e-9)
    np.testing.assert_allclose(metrics.tilt_error(ref_quat, quat, "gravity_z"), 1.0 - np.cos(angles), atol=1e-12)
    m = run(ref_root, ref_root, ref_quat, quat, ref_bodies, ref_bodies, np.zeros((T, 2)))
    assert m["failure_frame"] == 5 and m["failure_reason"] == "root_ori"
    assert m["base_ori_err_deg"] == pytest.approx(np.degrees(angles[:6]).mean(), abs=1e-6)


def _ori_fails(q_ref, q, term=metrics.PAPER):
    z = np.zeros((1, 3))
    return bool(metrics.failure_terms(z, z, np.asarray(q_ref)[None], np.asarray(q)[None], np.zeros((1, 1)),
                                      np.zeros((1, 1)), term)["root_ori"][0])


def test_tilt_criterion_hand_computed():
    up = np.array([1.0, 0.0, 0.0, 0.0])
    yaw90 = axis_angle([0, 0, 1], math.radians(90.0))
    pitch50 = axis_angle([0, 1, 0], math.radians(50.0))
    pitch55 = axis_angle([0, 1, 0], math.radians(55.0))
    yaw55 = axis_angle([0, 0, 1], math.radians(55.0))
    pitch80 = axis_angle([0, 1, 0], math.radians(80.0))
    # the default (the paper's formula as the release computes it): squared geodesic error > 0.8,
    # yaw included: 50 deg = 0.873 rad -> 0.762 passes, 55 deg = 0.960 rad -> 0.921 fails
    assert metrics.PAPER.tilt == "geodesic_sq" and metrics.PAPER.root_tilt == 0.8
    assert metrics.tilt_error(up, pitch50) == pytest.approx(math.radians(50.0) ** 2, abs=1e-9)
    assert not _ori_fails(up, pitch50) and _ori_fails(up, pitch55) and _ori_fails(up, yaw55)
    # the release's threshold, 1.0 (57.3 deg): 55 deg passes it
    assert not _ori_fails(up, pitch55, metrics.RELEASE) and _ori_fails(up, pitch80, metrics.RELEASE)
    assert metrics.Termination.from_dict("release") == metrics.RELEASE
    # gravity_z (BeyondMimic): yaw is free, 50 deg gives 1 - cos 50 = 0.357; fails past 78.5 deg
    bm = metrics.PRESETS["beyondmimic"]
    assert metrics.tilt_error(up, yaw90, "gravity_z") == pytest.approx(0.0, abs=1e-12)
    assert metrics.tilt_error(up, pitch50, "gravity_z") == pytest.approx(1.0 - math.cos(math.radians(50.0)), abs=1e-12)
    assert not _ori_fails(up, yaw90, bm) and not _ori_fails(up, pitch55, bm) and _ori_fails(up, pitch80, bm)
    # angle: the angle between the gravity directions, 0.8 rad = 45.8 deg (the paper's "about 46 deg")
    angle = metrics.PRESETS["tilt_angle"]
    assert angle == metrics.Termination(tilt="angle")
    assert metrics.tilt_error(up, pitch50, "angle") == pytest.approx(math.radians(50.0), abs=1e-9)
    assert not _ori_fails(up, yaw90, angle) and _ori_fails(up, pitch50, angle)
    assert not _ori_fails(up, axis_angle([1, 0, 0], math.radians(45.5)), angle)
    assert _ori_fails(up, axis_angle([1, 0, 0], math.radians(46.0)), angle)
    # a reference pitched 30 deg against a robot rolled 30 deg: equal g_z (cos 30), and the gravity
    # directions (sin 30, 0, -cos 30) and (0, -sin 30, -cos 30) are acos(cos^2 30) = 41.4 deg apart
    p30, r30 = axis_angle([0, 1, 0], math.radians(30.0)), axis_angle([1, 0, 0], math.radians(30.0))
    assert metrics.tilt_error(p30, r30, "gravity_z") == pytest.approx(0.0, abs=1e-12)
    assert metrics.tilt_error(p30, r30, "angle") == pytest.approx(math.acos(0.75), abs=1e-9)
    np.testing.assert_allclose(qm.gravity_in_frame(p30), [0.5, 0.0, -math.cos(math.radians(30.0))], atol=1e-12)
    # geodesic (unsquared, rad): a heading drift of 90 deg fails an upright robot
    geo = metrics.Termination(tilt="geodesic")
    assert _ori_fails(up, yaw90, geo) and metrics.tilt_error(up, yaw90, "geodesic") == pytest.approx(math.pi / 2)


def test_termination_fields_are_checked():
    for bad in ({"root_tilt": 0.0}, {"root_height": -0.1}, {"body_height": float("nan")}):
        with pytest.raises(ValueError, match=f"env.termination.{next(iter(bad))}"):
            metrics.Termination(**bad)
    with pytest.raises(ValueError, match="valid: geodesic_sq, gravity_z, angle, geodesic"):
        metrics.Termination(tilt="yaw")
    with pytest.raises(ValueError, match="valid presets: paper, release, beyondmimic, tilt_angle"):
        metrics.Termination.from_dict("isaac")
    with pytest.raises(ValueError, match="unknown field"):
        metrics.Termination.from_dict({"root_tlt": 0.8})


def test_one_frame_clip_and_aggregate():
    ref_root, ref_quat, ref_bodies = reference(3)
    root = ref_root.copy()
    root[0, 2] += 0.5  # fails at frame 0
    m0 = run(ref_root, root, ref_quat, ref_quat, ref_bodies, ref_bodies, np.zeros((3, 2)))
    assert m0["failure_frame"] == 0 and m0["n_eval_frames"] == 1
    assert math.isnan(m0["smoothness_mm_per_frame"])
    m1 = run(ref_root, ref_root, ref_quat, ref_quat, ref_bodies, ref_bodies, np.arange(6.0).reshape(3, 2) * 1e-3)
    agg = metrics.aggregate([m0, m1])
    assert agg["n_clips"] == 2 and agg["success_rate"] == 0.5
    assert agg["tracked_frac"] == pytest.approx((1 / 3 + 1) / 2)  # 1 of 3 frames, then all 3
    assert agg["base_pos_err_cm"] == pytest.approx(25.0)  # (50 + 0) / 2
    assert agg["smoothness_mm_per_frame"] == pytest.approx(m1["smoothness_mm_per_frame"])
    assert set(metrics.METRIC_KEYS) <= set(agg)
    with pytest.raises(ValueError):
        metrics.aggregate([])
    with pytest.raises(ValueError, match="body_pos"):
        run(ref_root, ref_root, ref_quat, ref_quat, ref_bodies, ref_bodies[:, :, :2], np.zeros((3, 2)))


def test_failure_with_jax_arrays():
    jax = pytest.importorskip("jax")
    jnp = jax.numpy
    T = 10
    ref_root, ref_quat, ref_bodies = reference(T)
    root = ref_root.copy()
    root[:, 2] -= 0.045 * np.arange(T)
    quat = np.stack([qm.mul(q, axis_angle([0, 1, 0], 0.12 * t)) for t, q in enumerate(ref_quat)])
    args = (ref_root, root, ref_quat, quat, ref_bodies[..., 2], ref_bodies[..., 2] + 0.04 * np.arange(T)[:, None])
    expected = metrics.failure(*args)
    got = jax.jit(metrics.failure)(*[jnp.asarray(a, dtype=jnp.float32) for a in args])
    assert isinstance(got, jax.Array)
    np.testing.assert_array_equal(np.asarray(got), expected)
