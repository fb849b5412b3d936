"""The held-out evaluation sets: which clips of a robot's held-out split are evaluated, cut into which
windows, and what the paper's selection rule left out and why (``study.motions.heldout``).

``heldout_sets`` builds a robot's sets (real clips for G1/H1, else the retargeted cache; synthetic
clips only for the built-in toy robots or on request, in sets named ``<set>_synthetic``);
``set_listing`` / ``listing_markdown`` write the per-robot list of every set's clips that
results/README.md shows (a test keeps the two equal).
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from pathlib import Path

import numpy as np

from study import logs, paths
from study.motions import corpus, heldout, motion as motion_mod
from study.robots import model as robots_mod
from study.robots import config as robot_config

log = logs.module_logger("study.evaluation.evaluate", "eval")

SETS = ("static", "lafan")

# Windows start every WINDOW_STRIDE_S seconds (overlapping: 10 s windows every 2.5 s are four times as
# many from the same clips); a clip's windows stay together in the intervals' resampling. None: back
# to back (results written before the stride was recorded: window_stride_s empty).
WINDOW_STRIDE_S = 2.5


def source_kind(robot, m: motion_mod.Motion, motions_dir=None) -> str:
    """Where a corpus clip came from: ``real``, ``retargeted`` (cache) or ``synthetic``."""
    if m.source.startswith("synthetic:"):
        return "synthetic"
    root = paths.motions_dir(motions_dir)
    src = Path(m.source)
    if robot.name in corpus.REAL_CLIP_ROBOTS and root is not None and src.is_file() \
            and src.resolve().is_relative_to(root.resolve()) and not motion_mod.is_study_npz(src):
        return "real"
    return "retargeted"


@dataclass(frozen=True)
class EvalSet:
    """One held-out set: its whole clips (success), their fixed windows (window success), and the
    clips the selection rule left out (``study.motions.heldout``)."""

    name: str  # the set ("static", "lafan"); "<set>_synthetic" when built from synthetic clips
    clips: tuple  # Motion clips evaluated whole (each at least 2 frames)
    windows: tuple  # Motion windows of window_s cut from those clips, every window_stride_s
    source: str  # real | retargeted | synthetic (joined with '+' if mixed)
    left_out: tuple = ()  # heldout.LeftOut
    window_s: float = math.nan  # s
    window_stride_s: float = math.nan  # s between window starts (window_s: back to back)
    n_windows_all: int = -1  # windows before max_clips took an evenly spaced subset (-1: not recorded)

    @property
    def n_motions(self) -> int:
        return len(self.clips)


def _is_builtin(robot) -> bool:
    return robot.name not in robot_config.real_names()


def make_set(robot, name: str, motions, window_s: float = 10.0, max_clips: int | None = None,
             motions_dir=None, rule: heldout.Rule = heldout.RULE, split: str | None = None,
             window_stride_s: float | None = WINDOW_STRIDE_S) -> EvalSet:
    """A held-out set from clips: the selection rule (``study.motions.heldout``), then windows of
    ``window_s`` starting every ``window_stride_s`` (None: back to back); at most ``max_clips``
    windows, evenly spaced over the set so that they come from as many clips as possible."""
    if window_stride_s is not None and not (window_stride_s > 0 and math.isfinite(window_stride_s)):
        raise ValueError(f"window_stride_s {window_stride_s}: expected a positive number of seconds (or None)")
    motions = list(motions)
    if not motions:
        raise ValueError(f"held-out set {name!r} of {robot.name}: no motions")
    kinds = sorted({source_kind(robot, m, motions_dir) for m in motions})
    kept, left = heldout.select(robot, split or name, motions, rule, retargeted=kinds == ["retargeted"])
    kept = [m for m in kept if m.num_frames >= 2]
    if not kept:
        raise ValueError(f"held-out set {name!r} of {robot.name}: no clip of at least 2 frames is left "
                         f"({len(left)} left out: " + ", ".join(f"{x.clip} {x.reason}" for x in left) + ")")
    wins = [w for m in kept for w in motion_mod.windows(m, window_s, window_stride_s) if w.num_frames >= 2]
    n_all = len(wins)
    if max_clips is not None:
        if max_clips < 1:
            raise ValueError(f"max_clips must be >= 1, got {max_clips}")
        if len(wins) > max_clips:
            idx = np.unique(np.linspace(0, len(wins) - 1, max_clips).round().astype(int))
            wins = [wins[i] for i in idx]
    label = f"{name}_synthetic" if kinds == ["synthetic"] else name
    return EvalSet(name=label, clips=tuple(kept), windows=tuple(wins), source="+".join(kinds), left_out=tuple(left),
                   window_s=float(window_s), n_windows_all=n_all,
                   window_stride_s=float(window_s if window_stride_s is None else window_stride_s))


def heldout_sets(robot, sets=SETS, window_s: float = 10.0, max_clips: int | None = None, motions_dir=None,
                 motions: dict | None = None, synthetic: bool = False,
                 window_stride_s: float | None = WINDOW_STRIDE_S) -> list[EvalSet]:
    """The evaluation sets of a robot: ``corpus.load(robot, split=set)``, filtered and cut into windows.

    ``motions`` (set name -> list of Motion) replaces the corpus for the sets it names. A real
    robot's set that would come from synthetic clips (no real or retargeted held-out clips) is
    an error naming the command that builds it, unless ``synthetic`` asks for them; the built-in
    toy robots always use synthetic sets. Synthetic sets are named ``<set>_synthetic``.
    """
    out = []
    for s in sets:
        if motions is not None and s in motions:
            clips = list(motions[s])
        else:
            if s not in corpus.SPLITS:
                raise ValueError(f"unknown set {s!r}; valid: {', '.join(corpus.SPLITS)}")
            clips = corpus.load(robot, split=s, motions_dir=motions_dir)
            if clips and all(m.source.startswith("synthetic:") for m in clips) and not synthetic \
                    and not _is_builtin(robot):
                raise ValueError(
                    f"{robot.name}: no real or retargeted held-out '{s}' clips (looked in the motion corpus and "
                    f"{corpus.cache_dir(robot.name, s)}); build them with `study motions retarget --source g1 "
                    f"--target {robot.name} --split {s}`, or evaluate on synthetic clips with --synthetic")
        es = make_set(robot, s, clips, window_s, max_clips, motions_dir, split=s, window_stride_s=window_stride_s)
        log.info("%s/%s: %d %s clip(s) evaluated whole, %d of %d window(s) of <= %.1f s every %.1f s; %d left out%s",
                 robot.name, es.name, len(es.clips), es.source, len(es.windows), es.n_windows_all, window_s,
                 es.window_stride_s, len(es.left_out),
                 "".join(f"\n  left out {x.clip}: {x.reason} ({x.detail})" for x in es.left_out))
        out.append(es)
    return out


def _relative(text: str, robot_name: str, split: str, motions_dir=None) -> str:
    """``text`` with the motion corpus and retarget cache folders written relative (README listings)."""
    root = paths.motions_dir(motions_dir)
    for folder, name in ((corpus.cache_dir(robot_name, split), "<cache>"), (root, None)):
        if folder is not None:
            text = text.replace(str(Path(folder).resolve()) + "/", "" if name is None else name + "/")
            text = text.replace(str(folder) + "/", "" if name is None else name + "/")
    return text


def set_listing(robot_names=("g1", "h1"), sets=SETS, motions_dir=None, motions: dict | None = None) -> dict:
    """Every held-out set's clips per robot as ``heldout_sets`` builds them: {(robot, set): markdown table}
    of each clip's file (relative to the motion corpus; a retargeted clip's names its source), length and
    whether it is evaluated, or which rule left it out and why. A set that cannot be built here (no
    held-out clips for the robot) maps to the one-line reason instead (``<cache>``: the robot's retarget
    cache for the set). ``motions`` (set name -> clips) replaces the corpus as in ``heldout_sets``."""
    out = {}
    for name in robot_names:
        r = robots_mod.load(name)
        for s in sets:
            try:
                es = heldout_sets(r, (s,), motions_dir=motions_dir, motions=motions)[0]
            except ValueError as e:
                out[(name, s)] = f"not built here: {_relative(str(e), name, s, motions_dir)}"
                continue
            lines = [f"{name} `{s}` ({es.source} clips): {len(es.clips)} evaluated, {len(es.left_out)} left out",
                     "", "| Clip | File | Length (s) | Evaluated |", "| --- | --- | ---: | --- |"]
            for m in es.clips:
                lines.append(f"| {m.name} | {_relative(m.source, name, s, motions_dir)} | "
                             f"{m.num_frames / m.fps:.1f} | yes |")
            for x in es.left_out:
                lines.append(f"| {x.clip} | | | no: {x.reason} ({_relative(x.detail, name, s, motions_dir)}) |")
            out[(name, s)] = "\n".join(lines)
    return out


def listing_markdown(blocks: dict) -> str:
    """results/README.md's held-out section from ``set_listing``'s blocks (robot by robot, set by set)."""
    lines = ["## Held-out sets", "",
             "The clips of every held-out set per robot, as `study eval` builds them "
             "(`study.evaluation.sets.set_listing`; tests/test_heldout.py checks this list against the code "
             "where ../shared is present). The set `static` (its key in eval.parquet and the sweep files) is "
             "shown as \"Upper-body moves (static)\": g1-moves' bonus clips (hands up, hands chop, two fence "
             "moves with steps) and, for G1 only, one OMOMO box carry (holosoma `sub3_largebox_003`), which "
             "H1's retarget cannot make. H1's `static` clips are G1's, retargeted "
             "(`study motions retarget --source g1 --target h1 --split static`, into "
             "results/cache/retarget/h1/heldout/static). The rule (`study.motions.heldout`): "
             + heldout.RULE.describe() + ".", ""]
    for (name, s), text in blocks.items():
        lines += [f"### {name} {s}", "", text, ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def rows_made_with(rows, sets=SETS, window_s: float = 10.0, max_clips: int | None = None,
                   window_stride_s: float | None = WINDOW_STRIDE_S, **_ignored) -> str | None:
    """Why evaluation rows (one dict per set, as ``evaluate_sets`` writes them) were not made with these
    settings, or None when they were: the same sets, window length and stride, and as many windows as
    ``max_clips`` leaves of the set's (``n_windows_all``; rows that did not record it pass that test).
    A sweep whose [eval] settings changed evaluates its done runs again instead of keeping numbers that
    mean something else. Other keywords (backend, num_envs) are accepted and not compared."""
    rows = list(rows)
    base = lambda r: str(r.get("set", "")).removesuffix("_synthetic")  # noqa: E731
    got, want = sorted(base(r) for r in rows), sorted(sets)
    if got != want:
        return f"sets {got} != {want}"
    stride = window_s if window_stride_s is None else window_stride_s
    num = lambda v: None if v is None or not math.isfinite(float(v)) else float(v)  # noqa: E731
    for r in rows:
        have_s = num(r.get("window_s"))
        have_stride = num(r.get("window_stride_s"))  # not recorded: back to back (WINDOW_STRIDE_S)
        for key, have, value in (("window_s", have_s, window_s),
                                 ("window_stride_s", have_s if have_stride is None else have_stride, stride)):
            if have is None or not math.isclose(have, float(value)):
                return f"{r['set']}: {key} {have} != {value}"
        n_all = r.get("n_windows_all")
        if n_all is None or not math.isfinite(float(n_all)) or int(n_all) < 0:
            continue
        expect = int(n_all) if max_clips is None else min(int(max_clips), int(n_all))
        if int(r.get("n_windows", -1)) != expect:
            return f"{r['set']}: {r.get('n_windows')} windows, max_clips {max_clips} gives {expect} of {int(n_all)}"
    return None


def rows_match_eval(rows, ev: dict) -> str | None:
    """``rows_made_with`` against a sweep's [eval] table ``ev`` (its ``seeds`` and ``enabled`` are not
    settings of the rows; ``sets`` defaults to SETS)."""
    kw = {k: v for k, v in ev.items() if k not in ("sets", "seeds", "enabled")}
    return rows_made_with(rows, tuple(ev.get("sets", SETS)), **kw)
