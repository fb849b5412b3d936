"""The ``study motions`` command: check motion files, preview a clip, write the synthetic corpus,
retarget clips between robots into the cache (``retarget``, ``retarget_cache``)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from study.motions import corpus, io as motion_io, motion as motion_mod, synthetic
from study.motions.errors import MotionFormatError, WrongRobotError
from study.motions.keypoints import STANCE_LOCKS, Settings
from study.motions.motion import is_study_npz, load, load_all, motion_files, save
from study.motions.preview import filmstrip, write_png
from study.motions.retarget_cache import ClipResult, retarget_corpus, retarget_motions
from study.robots import model as robots
from study.robots import config as robot_config


def _check_file(p: Path, args) -> tuple[bool, str]:
    try:
        if is_study_npz(p):
            with np.load(p, allow_pickle=False) as z:
                name = str(z["robot"]) if "robot" in z.files else ""
            raws = None
        else:
            raws = motion_io.parse(p, args.quat_order, args.fps)
            name = args.robot or motion_io.robot_of(raws[0])
        name = args.robot or name
        if not name:
            return False, "the file does not say which robot it is for; pass --robot"
        if name not in robot_config.names():
            if raws is None:
                return False, f"robot {name!r} is not configured (no robots/{name}.toml)"
            r = raws[0]
            return True, (f"{name:5s} {r.format:12s} {sum(x.frames for x in raws)} frames @ {r.fps:.2f} fps "
                          f"({(r.frames - 1) / r.fps:.2f} s); format only: robot {name!r} is not configured "
                          f"(no robots/{name}.toml), joints and limits not checked")
        robot = robots.load(name)
        motions = load_all(p, robot, args.quat_order, args.fps)
        raws = raws or [None]
        parts = []
        for m, r in zip(motions, raws * len(motions) if len(raws) == 1 else raws):
            src = (f"{r.frames} frames @ {r.fps:.2f} fps ({(r.frames - 1) / r.fps:.2f} s) -> "
                   if r is not None else "")
            fmt = r.format if r is not None else "study_npz"
            notes = f" [{'; '.join(r.notes)}]" if r is not None and r.notes else ""
            parts.append(f"{name:5s} {fmt:12s} {src}{m.num_frames} @ 50 Hz; clipped: {m.clipped.summary()}{notes}")
        return True, " | ".join(parts)
    except (MotionFormatError, ValueError, OSError) as e:
        msg = str(e)
        return False, msg.split(f"{p}: ", 1)[-1] if msg.startswith(str(p)) else msg


def _cli_check(args) -> int:
    files, others = [], 0
    missing = []
    for a in args.paths:
        p = Path(a)
        if p.is_dir():
            mine, other = motion_files(p)
            files += mine
            others += len(other)
        elif p.exists():
            files.append(p)
        else:
            missing.append(p)
    ok = failed = 0
    for p in missing:
        print(f"FAILED  {p}: no such file or folder")
        failed += 1
    for p in files:
        good, msg = _check_file(p, args)
        if good:
            ok += 1
            print(f"ok      {p}: {msg}")
        else:
            failed += 1
            print(f"FAILED  {p}: {msg}")
    extra = f" ({others} non-motion files skipped)" if others else ""
    print(f"{ok} ok, {failed} failed{extra}")
    return 1 if failed else 0


def _cli_preview(args) -> int:
    # a bad robot, clip or size and a missing renderer are raised: study.cli prints one line, exit 2
    robot = robots.load(args.robot)
    m = load(args.clip, robot, clip=args.name)
    img = filmstrip(robot, m, args.frames, args.width, args.height)
    write_png(Path(args.out), img)
    print(f"{args.out}: {img.shape[1]}x{img.shape[0]} px, {args.frames} frames of {m.name} ({m.duration:.2f} s)")
    return 0


def _cli_synth(args) -> int:
    robot = robots.load(args.robot)
    out = Path(args.out)
    for m in synthetic.synthetic_corpus(robot, seed=args.seed, seconds=args.seconds):
        p = save(m, out / f"{m.name}.npz")
        print(f"{p}: {m.num_frames} frames ({m.duration:.2f} s), clipped: {m.clipped.summary()}")
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("motions", help="reference motions: check files, preview a clip, write the synthetic corpus")
    ms = p.add_subparsers(dest="motions_command", metavar="ACTION")
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

    c = ms.add_parser("check", help="validate motion files or folders (recursive): one line per file and a summary")
    c.add_argument("paths", nargs="+", help="files or folders")
    c.add_argument("--robot", help="check against this robot (default: the robot each file is for)")
    c.add_argument("--quat-order", choices=("xyzw", "wxyz"), help="CSV root quaternion order (default: by source)")
    c.add_argument("--fps", type=float, help="CSV frame rate (default: by source, SOURCES.md)")
    c.set_defaults(func=_cli_check)

    v = ms.add_parser("preview", help="render a filmstrip PNG of a clip (offscreen; MUJOCO_GL=egl or osmesa)")
    v.add_argument("clip", help="motion file")
    v.add_argument("--robot", required=True)
    v.add_argument("--out", required=True, help="PNG file")
    v.add_argument("--name", help="clip name inside a multi-clip file")
    v.add_argument("--frames", type=int, default=6)
    v.add_argument("--width", type=int, default=320)
    v.add_argument("--height", type=int, default=400)
    v.set_defaults(func=_cli_preview)

    s = ms.add_parser("synth", help="write the synthetic corpus of a robot as NPZ files")
    s.add_argument("--robot", required=True)
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--seconds", type=float, default=6.0, help="mean clip length")
    s.set_defaults(func=_cli_synth)

    _register_retarget(ms)


def _split_of(path: Path) -> str | None:
    parts = path.resolve().as_posix()
    for split, segs in corpus.SPLITS.items():
        if "/" + "/".join(segs) + "/" in parts + "/":
            return split
    return None


def _summary(results: list[ClipResult], t0: float) -> str:
    reps = [r.report for r in results if r.status == "ok"]
    cached = sum(r.status == "cached" for r in results)
    failed = sum(r.status == "failed" for r in results)
    head = f"{len(reps)} retargeted, {cached} cached, {failed} failed"
    poor = [r.clip for r in reps if r.poor]
    if poor:
        head += f" ({len(poor)} poor: {', '.join(poor)})"
    if not reps:
        return f"{head} ({time.perf_counter() - t0:.1f} s)"
    frames = sum(r.frames for r in reps)
    err = sum(r.kp_err_mean_m * r.frames for r in reps) / frames
    slide = sum(r.foot_slide_cm_s * r.frames for r in reps) / frames
    src_slide = sum(r.source_foot_slide_cm_s * r.frames for r in reps) / frames
    return (f"{head}; {frames} frames; kp err mean {100 * err:.2f} cm, max {100 * max(r.kp_err_max_m for r in reps):.2f}"
            f" cm; slide {slide:.2f} cm/s (source {src_slide:.2f}); stance h max "
            f"{max(r.stance_height_cm for r in reps):.2f} cm; limit violations {sum(r.limit_violations for r in reps)}; "
            f"chain residual max {max(r.chain_residual_m for r in reps):.1e} m; IK "
            f"{frames / max(sum(r.ik_seconds for r in reps), 1e-9):.1f} fr/s ({time.perf_counter() - t0:.1f} s)")


def _cli_retarget(args) -> int:
    t0 = time.perf_counter()
    try:
        source, target = robots.load(args.source), robots.load(args.target)
        settings = Settings(stance_lock=args.stance_lock)
        if not args.paths:
            split = args.split or "train"
            out = Path(args.out) if args.out else corpus.cache_dir(target.name, split)
            print(f"retarget {source.name} -> {target.name}, split {split}, into {out}")
            results = retarget_corpus(source, target, split, out, args.force, settings, args.motions, echo=print,
                                      jobs=args.jobs)
        else:
            groups: dict = {}
            for a in args.paths:
                p = Path(a)
                if not p.exists():  # study.cli: one line, exit 2
                    raise FileNotFoundError(f"{p}: no such file or folder")
                files = motion_mod.motion_files(p)[0] if p.is_dir() else [p]
                for fpath in files:
                    split = args.split or _split_of(fpath) or "train"
                    groups.setdefault(split, []).append(fpath)
            results = []
            for split, files in groups.items():
                out = Path(args.out) if args.out else corpus.cache_dir(target.name, split)
                print(f"retarget {source.name} -> {target.name}, split {split}, {len(files)} file(s) into {out}")
                motions = []
                for fpath in files:
                    try:
                        motions.extend(motion_mod.load_all(fpath, source))
                    except WrongRobotError as e:
                        print(f"skipped {fpath}: {e}")
                    except MotionFormatError as e:
                        print(f"FAILED  {fpath}: {e}")
                        results.append(ClipResult(fpath, "failed", error=str(e)))
                results += retarget_motions(motions, source, target, out, split, args.force, settings, echo=print,
                                            jobs=args.jobs)
    except PermissionError as e:  # an output folder it cannot write: one line too
        raise ValueError(str(e)) from e
    print(_summary(results, t0))
    return 1 if any(r.status == "failed" for r in results) else 0


def _register_retarget(ms) -> None:
    """``study motions retarget``: robot-to-robot IK into the cache."""
    r = ms.add_parser("retarget", help="retarget clips to another robot (scaled keypoints + IK) into the cache",
                      description="Retarget clips of --source to --target: scaled keypoints, mink IK per frame, "
                                  "grounded feet. Without paths, the whole --split of the source's corpus. Output "
                                  "goes to the target's cache folder for the split (what corpus.load reads), "
                                  "or --out.")
    r.add_argument("paths", nargs="*", metavar="CLIP_OR_FOLDER", help="motion files or folders (default: the corpus)")
    r.add_argument("--source", required=True, help="robot the clips are for")
    r.add_argument("--target", required=True, help="robot to retarget to")
    r.add_argument("--split", choices=tuple(corpus.SPLITS), help="corpus split (default train; with paths: "
                   "from where they lie, heldout/static -> static, heldout/lafan -> lafan, else train)")
    r.add_argument("--out", help="output folder (default: results/cache/retarget/<target>[/heldout/<split>])")
    r.add_argument("--force", action="store_true", help="redo clips already in the cache")
    r.add_argument("--jobs", type=int, default=1, help="clips retargeted at once, in worker processes (default 1)")
    r.add_argument("--motions", help="motion corpus folder (default: ANY2ANY_MOTIONS, ../shared/motions)")
    r.add_argument("--stance-lock", choices=STANCE_LOCKS, default=Settings.stance_lock,
                   help="stance feet: follow the source's (scaled) displacement, stay fixed, or no lock")
    r.set_defaults(func=_cli_retarget)
