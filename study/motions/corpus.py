"""A robot's corpus of reference motions for a split (train, held-out static, held-out LaFAN).

G1 and H1 use the real clips under ``<motions>/train``, ``heldout/static`` or ``heldout/lafan``.
Every other robot uses retargeted clips from ``results/cache/retarget/<robot>/*.npz`` (train) or
``results/cache/retarget/<robot>/heldout/<static|lafan>/*.npz`` (written with ``motion.save``),
and falls back to the synthetic corpus (seed 0 for train, 1 static, 2 lafan). A retargeted
training clip whose source lies under ``heldout/`` is refused.

``digest(motions)`` names a corpus by its clips' names and contents: every training cell records
the digest of the clips it trained on (``cells.parquet`` column ``corpus``, the policy file's
config key ``corpus``), so results of different corpora are never compared unawares.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from study import logs, paths, schema
from study.motions import io as motion_io, synthetic
from study.motions.errors import WrongRobotError
from study.motions.motion import Motion, as_robot, load_all, load_npz, motion_files

SPLITS = {"train": ("train",), "static": ("heldout", "static"), "lafan": ("heldout", "lafan")}
SYNTH_SEED = {"train": 0, "static": 1, "lafan": 2}
REAL_CLIP_ROBOTS = ("g1", "h1")  # robots the shared corpus has clips for
DIGEST_HEX = 12  # hex digits of a corpus digest
UNKNOWN = schema.UNKNOWN_CORPUS  # the corpus of results written before cells recorded theirs

log = logs.module_logger("study.motions.corpus", "motion")


def cache_dir(robot_name: str, split: str = "train") -> Path:
    """Where retargeted clips of a robot are cached for a split."""
    base = paths.RESULTS_DIR / "cache" / "retarget" / robot_name
    return base if split == "train" else base / "heldout" / split


def _clip_digest(m: Motion) -> bytes:
    """SHA-256 of one clip: its name and its frames (the qpos the environment resets from; the root
    and joint arrays for a clip without one), as float64 with their shape."""
    h = hashlib.sha256()
    h.update(m.name.encode("utf-8") + b"\0")
    arrays = (m.qpos,) if m.qpos is not None else (m.root_pos, m.root_quat, m.joint_pos)
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
        h.update(repr(a.shape).encode() + b"\0")
        h.update(a.tobytes())
    return h.digest()


def digest(motions) -> str:
    """The digest of a corpus: the first ``DIGEST_HEX`` hex digits of SHA-256 over its clips'
    digests (name and frames each), sorted, so it changes with any clip's name or content and
    with the clips in it, not with their order."""
    motions = list(motions)
    if not motions:
        raise ValueError("corpus.digest: no clips")
    h = hashlib.sha256(f"corpus {len(motions)}\n".encode())
    for d in sorted(_clip_digest(m) for m in motions):
        h.update(d)
    return h.hexdigest()[:DIGEST_HEX]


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
