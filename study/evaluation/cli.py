"""``study eval`` (held-out metrics of a policy) and ``study video`` (a rollout beside its reference).

Bad arguments, a missing or unreadable checkpoint or clip and a missing renderer are raised, not
printed: ``study.cli`` reports them as one line with exit code 2 (``--debug``: the traceback).
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path
import shutil

from study.evaluation.evaluate import (BACKENDS, DEFAULT_BACKEND, SETS, cell_for_eval, evaluate_onnx, evaluate_policy,
                                      format_table, WINDOW_STRIDE_S)
from study.evaluation.video import render_video
from study.motions import corpus, heldout
from study.rl import checkpoint, metrics


def _criterion(results) -> str:
    """The failure criterion the policies of ``results`` were evaluated with."""
    config = checkpoint.header(results[0]["policy"])[0]
    t = cell_for_eval(config, results[0]["policy"]).env.termination
    r = metrics.RELEASE
    return (f"root height error > {t.root_height:g} m, root orientation error ({t.tilt}) > {t.root_tilt:g}, "
            f"any tracked body height error > {t.body_height:g} m; *_rel columns: the released code's test "
            f"(orientation error ({r.tilt}) > {r.root_tilt:g})")


def _positive(flag: str, value, minimum=None) -> None:
    """Refuse a numeric flag that is not finite and positive (or below ``minimum``), naming it."""
    if value is None:
        return
    if minimum is not None and value < minimum:
        raise ValueError(f"{flag} {value}: must be >= {minimum}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{flag} {value}: must be a positive number")


def _sets(text: str) -> tuple[str, ...]:
    """The --sets list, each name one of the corpus splits."""
    sets = tuple(s.strip() for s in text.split(",") if s.strip())
    if not sets:
        raise ValueError(f"--sets {text!r}: no set named; valid: {', '.join(corpus.SPLITS)}")
    bad = [s for s in sets if s not in corpus.SPLITS]
    if bad:
        raise ValueError(f"--sets {text}: unknown set {bad[0]!r}; valid: {', '.join(corpus.SPLITS)}")
    return sets


def _cli_eval(args) -> int:
    sets = _sets(args.sets)
    _positive("--window-s", args.window_s)
    _positive("--max-clips", args.max_clips, 1)
    _positive("--num-envs", args.num_envs, 1)
    _positive("--window-stride-s", args.window_stride_s)
    kw = dict(robot=args.robot, sets=sets, window_s=args.window_s, max_clips=args.max_clips, backend=args.backend,
              num_envs=args.num_envs, motions_dir=args.motions, synthetic=args.synthetic,
              window_stride_s=args.window_stride_s)
    if args.onnx:  # the ONNX policy acts in onnxruntime; the sets, rollout and metrics are the same
        results = evaluate_onnx(args.onnx, args.ckpt, **kw)
    elif args.ckpt is None:
        raise ValueError("study eval: name a policy file (or an ONNX policy with --onnx FILE)")
    else:
        results = evaluate_policy(args.ckpt, **kw)
    r0 = results[0]
    print(f"{args.ckpt or r0['policy']}: robot {r0['robot']}, backend {args.backend}"
          + (f", policy run by onnxruntime from {args.onnx}" if args.onnx else "")
          + "; success = a whole clip tracked to its end, "
          f"window success over windows of {args.window_s:g} s starting every {args.window_stride_s:g} s")
    print(f"failure: {_criterion(results)}")
    print(f"clip selection: {heldout.RULE.describe()}")
    print(format_table(results))
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=1, default=float))
        print(f"wrote {out}")
    return 0


def _check_video_out(out: str) -> None:
    """Refuse an --out the writer cannot make before the rollout runs (``video.write_frames``)."""
    ext = Path(out).suffix.lower()
    if ext not in (".gif", ".mp4"):
        raise ValueError(f"--out {out}: write .gif or .mp4")
    if ext == ".mp4" and importlib.util.find_spec("imageio") is None and shutil.which("ffmpeg") is None:
        raise ValueError(f"--out {out}: MP4 needs imageio[ffmpeg] or an ffmpeg binary; neither is installed "
                         "(write a .gif instead)")


def _cli_video(args) -> int:
    _positive("--seconds", args.seconds)
    _positive("--fps", args.fps)
    _positive("--width", args.width, 16)
    _positive("--height", args.height, 16)
    _check_video_out(args.out)
    info = render_video(args.ckpt, args.clip, args.out, robot=args.robot, seconds=args.seconds,
                        backend=args.backend, width=args.width, height=args.height, fps=args.fps,
                        motions_dir=args.motions)
    fail = (f"failed at frame {info['failure_frame'] + 1} ({info['failure_reason']})" if info["failure_frame"] >= 0
            else "tracked to the end")
    print(f"{info['out']}: {info['frames']} frames of {info['clip']}; {fail}")
    return 0


def register_cli(sub) -> None:
    e = sub.add_parser("eval", help="evaluate a policy checkpoint on the held-out sets (paper metrics)")
    e.add_argument("ckpt", nargs="?", help="policy checkpoint (policy_<k>.eqx; with --onnx: default the one the "
                                           "ONNX file names)")
    e.add_argument("--onnx", help="act with this ONNX policy (study export-onnx) in onnxruntime; MuJoCo backend")
    e.add_argument("--robot", help="target robot (default: the one the policy was trained for)")
    e.add_argument("--sets", default=",".join(SETS), help="comma list of static, lafan, train (default: %(default)s)")
    e.add_argument("--backend", choices=BACKENDS, default=DEFAULT_BACKEND,
                   help="simulator: mujoco (the C engine, sim-to-sim) or mjx (default: %(default)s)")
    e.add_argument("--max-clips", type=int, help="evaluate at most N windows per set (evenly spaced; whole clips: all)")
    e.add_argument("--synthetic", action="store_true",
                   help="allow synthetic held-out clips for a real robot without retargeted ones (sets named *_synthetic)")
    e.add_argument("--window-s", type=float, default=10.0, help="window length in seconds (default: %(default)s)")
    e.add_argument("--window-stride-s", type=float, default=WINDOW_STRIDE_S,
                   help="seconds between window starts (default: %(default)s; the window length: back to back)")
    e.add_argument("--num-envs", type=int, help="windows rolled out at once (default: all, at most 1024)")
    e.add_argument("--motions", help="motion corpus folder (default: ANY2ANY_MOTIONS or ../shared/motions)")
    e.add_argument("--out", help="write the results (with per-window metrics) as JSON")
    e.set_defaults(func=_cli_eval)

    v = sub.add_parser("video", help="render a policy rollout beside its reference (GIF or MP4; offscreen GL)")
    v.add_argument("ckpt", help="policy checkpoint (policy_<k>.eqx)")
    v.add_argument("--robot", help="target robot (default: the one the policy was trained for)")
    v.add_argument("--clip", required=True, help="motion file, or a clip name of the robot's corpus")
    v.add_argument("--out", default="rollout.gif", help=".gif or .mp4 (default: %(default)s)")
    v.add_argument("--seconds", type=float, help="render only the first S seconds")
    v.add_argument("--backend", choices=BACKENDS, default="mujoco", help="simulator (default: %(default)s)")
    v.add_argument("--width", type=int, default=320)
    v.add_argument("--height", type=int, default=400)
    v.add_argument("--fps", type=float, default=25.0)
    v.add_argument("--motions", help="motion corpus folder")
    v.set_defaults(func=_cli_video)
