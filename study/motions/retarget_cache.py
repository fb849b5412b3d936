"""The retarget cache: a robot's clips retargeted to another into ``corpus.cache_dir(target, split)``
(``<clip>__<source robot>.npz``, with ``quality.csv`` / ``quality.json`` of one row per clip), which
``study.motions.corpus`` reads. A cached clip is kept unless asked to redo it; a clip from a
held-out source is refused for the train cache.
"""

from __future__ import annotations

import csv
import hashlib
import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import mink
import numpy as np

from study.motions import corpus, motion as motion_mod
from study.motions.keypoints import Settings
from study.motions.motion import Motion, as_robot
from study.motions.retarget import QUALITY_FIELDS, Report, retarget

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def _cached_source(path: Path) -> str | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            return str(z["source"])
    except Exception:
        return None


def cache_file(out_dir: Path, m: Motion, source_robot: str, used: set) -> Path:
    """``<clip>__<source robot>.npz``, or ``<clip>_<hash of its source>__<source robot>.npz`` when
    another clip of that name came first in this run or already sits in the folder."""
    stem = _SAFE.sub("_", m.name).strip("_") or "clip"
    path = Path(out_dir) / f"{stem}__{source_robot}.npz"
    want = f"retarget:{source_robot}:{m.source or m.name}"
    if stem in used or (path.is_file() and _cached_source(path) != want):
        stem = f"{stem}_{hashlib.sha1((m.source or m.name).encode()).hexdigest()[:8]}"
        path = Path(out_dir) / f"{stem}__{source_robot}.npz"
    used.add(stem)
    return path


def settings_digest(settings: Settings | None) -> str:
    """A short hash of the retarget settings a clip was made with (``quality.json``'s ``settings``)."""
    d = asdict(settings if settings is not None else Settings())
    return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _is_heldout(src: str) -> bool:
    return "/heldout/" in src.replace("\\", "/")


def _read_quality(out_dir: Path) -> dict:
    p = Path(out_dir) / "quality.json"
    if not p.is_file():
        return {}
    try:
        return {r["file"]: r for r in json.loads(p.read_text())}
    except (ValueError, KeyError, TypeError):
        return {}


def _write_quality(out_dir: Path, rows: dict) -> None:
    out_dir = Path(out_dir)
    ordered = [rows[k] for k in sorted(rows)]
    (out_dir / "quality.json").write_text(json.dumps(ordered, indent=1))
    with open(out_dir / "quality.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=QUALITY_FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows(ordered)


@dataclass(frozen=True)
class ClipResult:
    """What happened to one clip in a corpus run: status ``ok``, ``cached`` or ``failed``."""

    path: Path
    status: str
    report: Report | None = None
    error: str = ""


def _retarget_one(m, target, settings, source):
    """One clip in a worker process: (motion, report) or the error's text (what a failed clip reports)."""
    try:
        return retarget(m, target, settings, source)
    except (ValueError, RuntimeError, mink.MinkError) as e:
        return f"{type(e).__name__}: {e}"


def retarget_motions(motions, source_robot, target_robot, out_dir, split: str = "train", force: bool = False,
                     settings: Settings | None = None, echo=None, jobs: int = 1) -> list[ClipResult]:
    """Retarget clips into ``out_dir`` (one NPZ each; a clip already there is kept unless ``force``,
    or unless it was made with other settings than ``settings``: then it is made again, and says so).

    A clip whose source lies under ``heldout/`` is refused for the ``train`` split (nothing
    held out may enter a training corpus). A clip that fails is reported and the run goes on.
    ``quality.csv`` / ``quality.json`` in ``out_dir`` are updated after every clip. ``jobs`` > 1
    retargets that many clips at once in worker processes (each clip's IK is the same code on the
    same inputs, so the files are those of one process); files and reports are written here, in
    the clips' order.
    """
    if not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"retarget: jobs = {jobs!r}; expected a whole number >= 1")
    if split not in corpus.SPLITS:
        raise ValueError(f"unknown split {split!r}; valid: {', '.join(corpus.SPLITS)}")
    source, target = as_robot(source_robot), as_robot(target_robot)
    motions = list(motions)
    out_dir = Path(out_dir)
    train_cache = corpus.cache_dir(target.name, "train").resolve()
    if split == "train" or out_dir.resolve() == train_cache:
        leaked = [m.source for m in motions if _is_heldout(m.source)]
        if leaked:
            raise ValueError(f"retarget: {len(leaked)} clip(s) come from held-out sources (e.g. {leaked[0]}); they "
                             f"cannot go into the training cache {out_dir}")
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = _read_quality(out_dir)
    digest = settings_digest(settings)
    used: set = set()
    todo = []  # (motion, path) of the clips to retarget, in order
    results: dict[int, ClipResult] = {}
    for i, m in enumerate(motions):
        path = cache_file(out_dir, m, source.name, used)
        if path.is_file() and not force:
            made_with = rows.get(path.name, {}).get("settings")
            if made_with == digest:
                results[i] = ClipResult(path, "cached")
                if echo:
                    echo(f"cached  {path.name}")
                continue
            if echo:
                echo(f"redo    {path.name}: made with " + (f"other retarget settings ({made_with} != {digest})"
                                                            if made_with else "unrecorded retarget settings"))
        todo.append((i, m, path))

    def done(i, path, got) -> None:
        if isinstance(got, str):
            results[i] = ClipResult(path, "failed", error=got)
            if echo:
                echo(f"FAILED  {path.name}: {got}")
            return
        out, rep = got
        motion_mod.save(out, path, target, derived=False)  # qpos only: load_npz rebuilds the rest
        rows[path.name] = dict(rep.row(path.name), kp_err_by_body_m=rep.kp_err_by_body_m, settings=digest)
        _write_quality(out_dir, rows)
        results[i] = ClipResult(path, "ok", rep)
        if echo:
            echo(f"{'poor' if rep.poor else 'ok':8s}{path.name}: {rep.line()}")

    if jobs == 1 or len(todo) <= 1:
        for i, m, path in todo:
            done(i, path, _retarget_one(m, target, settings, source))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # spawn: a forked copy of a process that has started JAX's or MuJoCo's threads is not safe
        with ProcessPoolExecutor(min(jobs, len(todo)), mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_retarget_one, m, target, settings, source) for _, m, _ in todo]
            for (i, _, path), fut in zip(todo, futures):
                done(i, path, fut.result())
    return [results[i] for i in sorted(results)]


def retarget_corpus(source_robot, target_robot, split: str = "train", out_dir=None, force: bool = False,
                    settings: Settings | None = None, motions_dir=None, echo=None, jobs: int = 1) -> list[ClipResult]:
    """Retarget every clip of ``corpus.load(source_robot, split)`` into the target's cache.

    ``out_dir`` defaults to ``corpus.cache_dir(target, split)``, the folder ``corpus.load``
    reads for the target robot.
    """
    if split not in corpus.SPLITS:
        raise ValueError(f"unknown split {split!r}; valid: {', '.join(corpus.SPLITS)}")
    target = as_robot(target_robot)
    out_dir = Path(out_dir) if out_dir is not None else corpus.cache_dir(target.name, split)
    motions = corpus.load(source_robot, split, motions_dir)
    return retarget_motions(motions, source_robot, target, out_dir, split, force, settings, echo, jobs)
