"""Held-out evaluation does not depend on its batch: the same toy_a policy and clips give bit-identical
metrics at any ``num_envs``, and ``study video``'s rollout fails at the frame ``study eval`` records.

A vmapped policy is one matrix product whose rounding changes with the number of rows (one row takes a
matrix-vector kernel, several a blocked matrix-matrix one), which moved G1 LAFAN window success by two
points between batch sizes; the evaluator runs observation and policy row by row instead.
"""

from __future__ import annotations

import math

import pytest

from study.evaluation import evaluate, video
from study.motions import synthetic
from study.robots import model as robots
from test_evaluate import write_toy_policy


@pytest.fixture(scope="module")
def toy():
    return robots.load("toy_a")


@pytest.fixture(scope="module")
def clips(toy):
    """Three 2 s clips (99 control steps): the toy policy falls in each, after 1.7 to 2 s."""
    kinds = ("walk", "stand", "walk")
    return [synthetic.synthesize(toy, k, 2.0, seed=i) for i, k in enumerate(kinds)]


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory, toy, clips):
    """A fresh toy_a MLP policy file whose scaled-up output layer moves the joints (test_evaluate's)."""
    return write_toy_policy(tmp_path_factory.mktemp("policy") / "policy_0.eqx", toy, clips[0])


def _same(a, b) -> bool:
    """Exact equality of two metric values (NaN equals NaN)."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def test_metrics_do_not_depend_on_the_batch(policy_path, clips):
    """Every per-clip metric is exactly equal at 1, 2 and 3 rollouts at once (the old vmapped policy
    differed in the 7th digit of its targets between one row and several, and so in every MPJPE)."""
    ev = evaluate.Evaluator(policy_path, clips, robot="toy_a")
    ids = range(len(clips))
    by_batch = {e: ev.evaluate_clips(ids, "mujoco", e) for e in (1, 2, 3)}
    ref = by_batch[1]
    assert any(not m["success"] for m in ref), "no clip fails: the failure frames are not tested"
    for e, got in by_batch.items():
        for a, b in zip(ref, got):
            assert a.keys() == b.keys()
            diff = [k for k in a if not _same(a[k], b[k])]
            assert not diff, f"num_envs {e}, clip {a['name']}: {diff} differ from num_envs 1"


def test_video_fails_where_eval_does(policy_path, clips):
    """``study video``'s rollout of one clip (alone, run past its failure) fails at the frame, for the
    reason and with the MPJPE that the evaluation of the clip among the others records."""
    ev = evaluate.Evaluator(policy_path, clips, robot="toy_a")
    evald = ev.evaluate_clips(range(len(clips)), "mujoco", len(clips))
    i = next(k for k, m in enumerate(evald) if not m["success"])
    _, tr, met = video.video_rollout(policy_path, clips[i], "toy_a")
    assert tr["steps"] == clips[i].num_frames - 1  # the video runs past the failure
    for k in ("failure_frame", "failure_reason", "failure_s", "mpjpe_mm", "success"):
        assert _same(met[k], evald[i][k]), (k, met[k], evald[i][k])
