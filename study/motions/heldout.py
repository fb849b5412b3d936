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
- ``duplicate``: the same clip (name and joint trajectory) already in the set, e.g. one
  motion shipped as both CSV and NPZ.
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

    def describe(self) -> str:
        return (f"left out: root below {self.ground_frac:g} x standing height for > {self.ground_s:g} s in a row "
                f"(near_ground); retargets with > {100 * self.poor_frac:g} % of frames missing by > 25 cm "
                f"(corrupted); repeated clips (duplicate)")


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


def _same_motion(a: np.ndarray, b: np.ndarray, frames: int = 2, tol: float = 0.01) -> bool:
    """Two joint trajectories of one motion: lengths within ``frames`` and within ``tol`` rad where they
    overlap (a clip's CSV and NPZ exports differ by a frame; their two retargets by IK rounding, 1e-3 rad)."""
    n = min(len(a), len(b))
    return a.shape[1:] == b.shape[1:] and abs(len(a) - len(b)) <= frames and n > 0 \
        and bool(np.abs(a[:n] - b[:n]).max() < tol)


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
    seen: dict[str, np.ndarray] = {}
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
        prev = seen.get(m.name)
        if prev is not None and _same_motion(prev, np.asarray(m.joint_pos)):
            out.append(LeftOut(m.name, "duplicate", f"same clip as an earlier {m.name} ({m.source})"))
            continue
        seen[m.name] = np.asarray(m.joint_pos)
        kept.append(m)
    return kept, out
