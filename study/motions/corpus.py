"""A robot's corpus of reference motions for a split (train, held-out static, held-out LaFAN).

G1 and H1 use the real clips under ``<motions>/train``, ``heldout/static`` or ``heldout/lafan``.
Every other robot uses retargeted clips from ``results/cache/retarget/<robot>/*.npz`` (train) or
``results/cache/retarget/<robot>/heldout/<static|lafan>/*.npz`` (written with ``motion.save``),
and falls back to the synthetic corpus (seed 0 for train, 1 static, 2 lafan). A retargeted
training clip whose source lies under ``heldout/`` is refused.
"""

from __future__ import annotations

import os
from pathlib import Path

from study import logs, paths
from study.motions import io as motion_io, synthetic
from study.motions.errors import WrongRobotError
from study.motions.motion import Motion, as_robot, load_all, load_npz, motion_files

SPLITS = {"train": ("train",), "static": ("heldout", "static"), "lafan": ("heldout", "lafan")}
SYNTH_SEED = {"train": 0, "static": 1, "lafan": 2}
REAL_CLIP_ROBOTS = ("g1", "h1")  # robots the shared corpus has clips for

log = logs.module_logger("study.motions.corpus", "motion")


def cache_dir(robot_name: str, split: str = "train") -> Path:
    """Where retargeted clips of a robot are cached for a split."""
    base = paths.RESULTS_DIR / "cache" / "retarget" / robot_name
    return base if split == "train" else base / "heldout" / split


def load(robot, split: str = "train", motions_dir=None) -> list[Motion]:
    """The motions of ``robot`` for a split: real clips, else retargeted cache, else synthetic."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; valid: {', '.join(SPLITS)}")
    robot = as_robot(robot)
    root = paths.motions_dir(motions_dir)
    if robot.name in REAL_CLIP_ROBOTS and root is not None:
        folder = root.joinpath(*SPLITS[split])
        files, _ = motion_files(folder) if folder.is_dir() else ([], [])
        out, other = [], {}
        for p in files:
            try:
                out.extend(load_all(p, robot))
            except WrongRobotError:
                raw = motion_io.parse(p)
                key = motion_io.robot_of(raw[0]) or "unknown"
                other[key] = other.get(key, 0) + 1
        skipped = ", ".join(f"{n} for {k}" for k, n in sorted(other.items())) or "none"
        if out:
            log.info("corpus %s/%s: %d real clips from %s (files for other robots skipped: %s)",
                     robot.name, split, len(out), folder, skipped)
            return out
        log.info("corpus %s/%s: no real clips for %s in %s (files for other robots: %s)",
                 robot.name, split, robot.name, folder, skipped)
    cache = cache_dir(robot.name, split)
    files = sorted(cache.glob("*.npz")) if cache.is_dir() else []
    if files:
        out = [load_npz(p, robot) for p in files]
        if split == "train":
            leaked = [m.source for m in out if "/heldout/" in m.source.replace(os.sep, "/")]
            if leaked:
                raise ValueError(f"{cache}: retargeted training clip(s) come from held-out sources: {leaked[:3]}")
        log.info("corpus %s/%s: %d retargeted clips from %s", robot.name, split, len(out), cache)
        return out
    out = synthetic.synthetic_corpus(robot, seed=SYNTH_SEED[split])
    why = "no motion corpus (../shared/motions)" if root is None else "no real or retargeted clips"
    log.info("corpus %s/%s: %d synthetic clips (seed %d; %s, no %s)", robot.name, split, len(out),
             SYNTH_SEED[split], why, cache)
    return out
