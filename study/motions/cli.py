"""The ``study motions`` command: check motion files, preview a clip, write the synthetic corpus,
retarget clips between robots (``retarget``'s subcommands)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from study.motions import io as motion_io, retarget, synthetic
from study.motions.io import MotionFormatError
from study.motions.motion import is_study_npz, load, load_all, motion_files, save
from study.motions.preview import RenderError, filmstrip, write_png
from study.motions import synthetic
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
    try:
        robot = robots.load(args.robot)
        m = load(args.clip, robot, clip=args.name)
        img = filmstrip(robot, m, args.frames, args.width, args.height)
    except (MotionFormatError, ValueError, RenderError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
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

    retarget.register_motions_cli(ms)  # `study motions retarget ...`: robot-to-robot IK
