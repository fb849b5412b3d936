"""Held-out clip selection: a duplicate is the same motion by content, whatever the clips are called.

A new robot's retarget cache may give the two copies of one motion (G1's ``B_HandsUp`` ships as
CSV and NPZ) different names; both used to be evaluated, since copies were looked up by name.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from study import paths
from study.motions import heldout, motion, synthetic
from study.robots import model as robots


@pytest.fixture(scope="module")
def toy():
    return robots.load("toy_a")


def _variant(robot, m: motion.Motion, name: str, frames: int | None = None, joint_offset=None) -> motion.Motion:
    """``m`` under another name, cut to ``frames``, with ``joint_offset`` (frames, joints) rad added."""
    qpos = np.array(m.qpos[:frames], np.float64)
    if joint_offset is not None:
        qpos[:, robot.qpos_adr] += joint_offset
    return motion.from_qpos(robot, qpos, m.fps, name, f"test:{name}")


def test_duplicates_are_found_by_content_not_by_name(toy):
    walk = synthetic.synthesize(toy, "walk", 3.0, seed=1)
    F, J = walk.num_frames - 1, toy.num_joints
    # a retarget of the other export under another name: a frame shorter, IK rounding (1e-4 rad) on
    # every frame and 5 % of the frames off by 0.05 rad (where IK settled elsewhere)
    noise = np.full((F, J), 1e-4)
    noise[::20, 0] = 0.05
    copy = _variant(toy, walk, "walk_1a2b3c4d", F, noise)
    # another walk (seed 2: 0.31 rad apart at most, on 43 % of the frames by > 0.01 rad) under the same name
    other = dataclasses.replace(synthetic.synthesize(toy, "walk", 3.0, seed=2), name=walk.name)
    shifted = _variant(toy, walk, "walk_shifted", joint_offset=np.full((F + 1, J), 0.02))  # a pose 0.02 rad away
    assert other.num_frames == walk.num_frames and np.abs(other.joint_pos - walk.joint_pos).max() > 0.3

    kept, out = heldout.select(toy, "static", [walk, copy, other, shifted], retargeted=False)
    assert [m.name for m in kept] == [walk.name, walk.name, "walk_shifted"] and kept[1] is other
    assert [(x.clip, x.reason) for x in out] == [("walk_1a2b3c4d", "duplicate")]
    assert out[0].detail == f"same motion as {walk.name} ({walk.source}); this copy: test:walk_1a2b3c4d"

    # the bounds of Rule.same: a length 3 frames off, or 11 % of the frames off, is another motion
    assert not heldout.RULE.same(walk, walk.frames(0, walk.num_frames - 3))
    many = np.zeros((F + 1, J))
    many[: int(0.11 * (F + 1)) + 1, 0] = 0.05
    assert heldout.RULE.same(walk, _variant(toy, walk, "x", joint_offset=np.where(many > 0, 0.009, 0.0)))
    assert not heldout.RULE.same(walk, _variant(toy, walk, "x", joint_offset=many))
    lifted = dataclasses.replace(walk, root_pos=walk.root_pos + np.array([0.0, 0.0, 0.011]))
    assert not heldout.RULE.same(walk, lifted) and heldout.RULE.same(walk, dataclasses.replace(
        walk, root_pos=walk.root_pos + np.array([0.0, 0.0, 0.009])))


@pytest.mark.shared
@pytest.mark.skipif(paths.motions_dir() is None, reason="../shared/motions is absent (no real motion corpus)")
def test_g1_hands_up_exports_are_one_motion_under_any_name():
    """G1's B_HandsUp as CSV (368 frames at 50 Hz) and NPZ (367), the NPZ renamed as a retarget cache
    would: the second is a duplicate of the first."""
    g1 = robots.load("g1")
    d = paths.motions_dir() / "heldout" / "static" / "g1_moves_bonus"
    csv, npz = motion.load(d / "B_HandsUp.csv", g1), motion.load(d / "B_HandsUp.npz", g1)
    renamed = dataclasses.replace(npz, name="B_HandsUp_9f1c2e4a")
    kept, out = heldout.select(g1, "static", [csv, renamed], retargeted=False)
    assert kept == [csv] and [(x.clip, x.reason) for x in out] == [("B_HandsUp_9f1c2e4a", "duplicate")]


# ----------------------------------------------------------------------------- results/README.md's list


RESULTS_README = paths.PROJECT_ROOT / "results" / "README.md"


@pytest.mark.shared
def test_results_readme_lists_the_heldout_sets_the_code_builds():
    """results/README.md's held-out section is what ``sets.set_listing`` builds from ../shared (and
    the retarget cache where a set comes from it): every set built here appears there word for word,
    its rule and label line with it. A set not built here (no cache) is checked where it is built."""
    from study.evaluation import sets
    from study.report import data

    text = RESULTS_README.read_text()
    blocks = sets.set_listing()
    built = {k: v for k, v in blocks.items() if not v.startswith("not built here")}
    assert ("g1", "static") in built and ("g1", "lafan") in built, blocks
    head = sets.listing_markdown({})
    assert head.strip() in text, "results/README.md: the held-out section's introduction is out of date"
    assert f'"{data.SET_NAMES["static"]}"' in head
    for (robot, s), block in built.items():
        assert f"### {robot} {s}\n\n{block}\n" in text, f"results/README.md: the {robot} {s} list is out of date"


def test_listing_names_every_clip_and_why_it_was_left_out(toy):
    """The listing of a toy set: the kept 1 s clip (50 frames) evaluated, a lying copy left out as
    near ground (its root at 0.3 x standing height for the whole second)."""
    from study.evaluation import sets

    stand = synthetic.synthesize(toy, "stand", 1.0, seed=1)
    low = np.array(stand.qpos, np.float64)
    low[:, 2] = 0.3 * toy.root_height
    lying = motion.from_qpos(toy, low, stand.fps, "lying", "synthetic:lying")
    got = sets.set_listing(("toy_a",), ("static",), motions={"static": [stand, lying]})
    z, secs = 0.5 * toy.root_height, stand.num_frames / stand.fps
    assert got == {("toy_a", "static"): "\n".join([
        "toy_a `static` (synthetic clips): 1 evaluated, 1 left out", "",
        "| Clip | File | Length (s) | Evaluated |", "| --- | --- | ---: | --- |",
        f"| {stand.name} | synthetic:stand | {secs:.1f} | yes |",
        f"| lying | | | no: near_ground (root below {z:.2f} m for {secs:.1f} s) |"])}
