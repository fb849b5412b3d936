"""Which held-out clips a benchmark evaluates: the paper's LAFAN filtering as a stated rule.

The paper evaluates on LAFAN "after removing near-ground, crawling, and retargeting-corrupted
clips". Here the rule is applied to the reference of every held-out set (LAFAN and the
static set alike), and every clip it leaves out is listed with its reason; nothing is
dropped silently:

- ``near_ground``: the root (pelvis) stays below ``ground_frac`` (0.5) of the robot's
  standing root height for more than ``ground_s`` (1.0 s) in a row: lying, crawling or
  getting up, which a standing tracker is not asked to do (G1's
  ``fallAndGetUp3_subject1``: 2.9 s below 0.38 m);
- ``corrupted``: a retargeted clip of which more than ``poor_frac`` (10 %) of the frames
  miss their keypoint targets by more than 25 cm (the retarget report's ``poor_frames``,
  ``quality.json`` beside the cached clip): the robot cannot make that motion (H1's
  ``sub3_largebox_003``: 134 of 325 frames);
- ``duplicate``: the same motion already in the set, found by content whatever the clips are
  called: lengths within 2 frames, and on at least 90 % of the frames they share every joint
  within 0.01 rad and the root within 1 cm (``Rule.same``). One motion shipped as both CSV and
  NPZ differs by a frame and by float rounding (G1's ``B_HandsUp``: 368 vs 367 frames, 7e-6 rad),
  its two retargets by IK rounding (1e-3 rad), and a retarget cache may give the copies
  different names, so neither the name nor an exact digest of the frames finds it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from study.motions import corpus


@dataclass(frozen=True)
class Rule:
    """The clip filter of the held-out sets (module docstring)."""

    ground_frac: float = 0.5  # of the standing root height
    ground_s: float = 1.0  # s in a row below it
    poor_frac: float = 0.1  # share of poor frames that marks a retarget as corrupted
    dup_frames: int = 2  # duplicates: lengths at most this many frames apart
    dup_joint: float = 0.01  # rad, every joint of a matching frame
    dup_root: float = 0.01  # m, the root position of a matching frame
    dup_share: float = 0.9  # of the shared frames that must match

    def describe(self) -> str:
        return (f"left out: root below {self.ground_frac:g} x standing height for > {self.ground_s:g} s in a row "
                f"(near_ground); retargets with > {100 * self.poor_frac:g} % of frames missing by > 25 cm "
                f"(corrupted); a motion already in the set, by content, whatever its name (duplicate)")

    def same(self, a, b) -> bool:
        """Whether clips ``a`` and ``b`` are one motion (module docstring), compared by their frames."""
        ja, jb = np.asarray(a.joint_pos), np.asarray(b.joint_pos)
        n = min(len(ja), len(jb))
        if ja.shape[1:] != jb.shape[1:] or abs(len(ja) - len(jb)) > self.dup_frames or n == 0:
            return False
        joint = np.abs(ja[:n] - jb[:n]).max(axis=1, initial=0.0) < self.dup_joint
        root = np.linalg.norm(np.asarray(a.root_pos)[:n] - np.asarray(b.root_pos)[:n], axis=1) < self.dup_root
        return bool(np.mean(joint & root) >= self.dup_share)


RULE = Rule()


@dataclass(frozen=True)
class LeftOut:
    clip: str
    reason: str  # near_ground | corrupted | duplicate
    detail: str


def _longest_run(mask: np.ndarray) -> int:
    best = cur = 0
    for b in mask:
        cur = cur + 1 if b else 0
        best = max(best, cur)
    return best


def _quality(robot_name: str, split: str) -> dict:
    """The retarget report rows of a robot's cached split, by clip name."""
    p = Path(corpus.cache_dir(robot_name, split)) / "quality.json"
    if not p.is_file():
        return {}
    try:
        return {str(r.get("clip")): r for r in json.loads(p.read_text())}
    except (ValueError, TypeError, AttributeError):
        raise ValueError(f"{p}: not a retarget quality report (study motions retarget writes it)") from None


def select(robot, split: str, clips, rule: Rule = RULE, retargeted: bool | None = None):
    """(kept clips, [LeftOut]) of a held-out set's clips under ``rule``.

    ``retargeted``: whether the clips come from the retarget cache (default: robots without
    real clips in the corpus); only those are tested for corruption.
    """
    if retargeted is None:
        retargeted = robot.name not in corpus.REAL_CLIP_ROBOTS
    quality = _quality(robot.name, split) if retargeted else {}
    kept, out = [], []
    h0 = float(robot.root_height)
    for m in clips:
        z = np.asarray(m.root_pos)[:, 2]
        run = _longest_run(z < rule.ground_frac * h0) / m.fps
        if run > rule.ground_s:
            out.append(LeftOut(m.name, "near_ground", f"root below {rule.ground_frac * h0:.2f} m for {run:.1f} s"))
            continue
        q = quality.get(m.name)
        if q is not None:
            frames = max(int(q.get("frames", 0) or 0), 1)
            poor = int(q.get("poor_frames", 0) or 0)
            if poor / frames > rule.poor_frac:
                out.append(LeftOut(m.name, "corrupted", f"{poor} of {frames} frames miss by > 25 cm"))
                continue
        prev = next((k for k in kept if rule.same(k, m)), None)
        if prev is not None:
            out.append(LeftOut(m.name, "duplicate", f"same motion as {prev.name} ({prev.source}); this copy: "
                                                    f"{m.source}"))
            continue
        kept.append(m)
    return kept, out
