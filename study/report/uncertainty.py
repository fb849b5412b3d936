"""How sure the report is: each cell's held-out metric pooled over its seeds with a 95 % interval
and the seeds' spread, paired differences between two cells on the clips both evaluated, reward
differences over seeds, and the verdict words and text the tables print.

Held-out intervals come from the per-clip outcomes of the eval rows (``outcomes``, resampled by
``study.evaluation.intervals``: a bootstrap over clips, windows with their clip, pooled over seeds);
rows written before that column have none, and their tables say "no interval". A verdict is
"agrees" or "disagrees" only where the interval of the difference excludes zero, "within noise"
where it holds zero, "tie" where both sides are equal on every clip (or seed).
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
import pandas as pd

from study.evaluation import intervals


@dataclass(frozen=True)
class Estimate:
    """A metric of one cell: mean over seeds, its 95 % interval (NaN: none), the seeds' s.d. (NaN for one)."""

    value: float
    lo: float = math.nan
    hi: float = math.nan
    sd: float = math.nan
    n_seeds: int = 1

    def text(self, scale: float = 100.0, digits: int = 1, unit: str = " %", sd: bool = True) -> str:
        """"52.5 % [40.0, 65.0] sd 3.5": the value, its interval, and the seed s.d. where there are seeds."""
        if math.isnan(self.value):
            return "n/a"
        out = f"{scale * self.value:.{digits}f}{unit}"
        if not math.isnan(self.lo):
            out += f" [{scale * self.lo:.{digits}f}, {scale * self.hi:.{digits}f}]"
        if sd and not math.isnan(self.sd):
            out += f" sd {scale * self.sd:.{digits}f}"
        return out


@dataclass(frozen=True)
class Diff:
    """A difference a - b with its 95 % interval (NaN: none), and ``note``: what the interval is over
    (``n of N`` clips where the two cells evaluated different clips) or why there is none."""

    value: float
    lo: float = math.nan
    hi: float = math.nan
    note: str = ""
    tie: bool = False  # equal on every clip (held-out) or seed (rewards)

    def verdict(self, higher: bool = True) -> str:
        """agrees / disagrees (interval excludes zero, in / against the claim's direction), within noise,
        tie, or "no interval"."""
        if math.isnan(self.value):
            return "n/a"
        if self.tie:
            return "tie"
        if math.isnan(self.lo):
            return "no interval"
        if self.lo > 0 or self.hi < 0:
            return "agrees" if (self.lo > 0) == higher else "disagrees"
        return "within noise"

    def text(self, higher: bool = True, scale: float = 1.0, digits: int = 3) -> str:
        """The verdict, then the difference and its interval: "within noise: -5.0 [-12.5, 0.0]"."""
        v = self.verdict(higher)
        if v in ("n/a", "tie"):
            return v
        d = f"{scale * self.value:+.{digits}f}"
        if not math.isnan(self.lo):
            d += f" [{scale * self.lo:+.{digits}f}, {scale * self.hi:+.{digits}f}]"
        return f"{v}: {d}" + (f" ({self.note})" if self.note else "")


def reward_diff(a, b) -> Diff:
    """a - b of two cells' per-seed values (a training reward over a window): Welch's 95 % t-interval
    over seeds; with one seed on a side, no interval ("one seed: no interval")."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if not (a.size and b.size) or np.isnan(a).all() or np.isnan(b).all():
        return Diff(math.nan)
    d = float(np.nanmean(a) - np.nanmean(b))
    both = np.concatenate([a, b])
    both = both[~np.isnan(both)]
    tie = bool(np.ptp(both) <= 1e-9 * max(1.0, float(np.abs(both).max())))  # every seed of both the same
    w = intervals.welch(a, b)
    if w is None:
        return Diff(d, note="one seed: no interval", tie=tie)
    return Diff(*w, tie=tie)


def seed_estimate(values) -> Estimate:
    """A training value over seeds: mean, a 95 % t-interval of the mean, and the seeds' s.d."""
    v = np.asarray(values, np.float64)
    v = v[~np.isnan(v)]
    if not v.size:
        return Estimate(math.nan)
    if v.size < 2:
        return Estimate(float(v.mean()))
    sd = float(v.std(ddof=1))
    h = intervals.t975(v.size - 1) * sd / math.sqrt(v.size)
    return Estimate(float(v.mean()), float(v.mean() - h), float(v.mean() + h), sd, int(v.size))


class Held:
    """The held-out rows of a sweep by (cell, set), their estimates and paired differences.

    ``ev``: eval rows (synthetic sets already left out); ``where`` names the file in errors."""

    def __init__(self, ev: pd.DataFrame | None, where: str = "eval.parquet"):
        self.where = where
        self.rows = {} if ev is None else {k: g for k, g in ev.groupby(["cell_id", "set"], sort=False)}
        self._runs: dict = {}

    def has(self, cid: str, st: str) -> bool:
        return (cid, st) in self.rows

    def runs(self, cid: str, st: str) -> list | None:
        """Per seed row, its decoded outcomes; None where a row has none (written before the column)."""
        if (cid, st) not in self._runs:
            g = self.rows[(cid, st)]
            raw = g["outcomes"] if "outcomes" in g.columns else [None] * len(g)
            out = [intervals.decode(t, f"{self.where}: cell {cid} seed {s} set {st}: field outcomes")
                   for t, s in zip(raw, g["seed"])]
            self._runs[(cid, st)] = None if any(o is None for o in out) else out
        return self._runs[(cid, st)]

    def estimate(self, cid: str, st: str, metric: str) -> Estimate:
        """``metric`` of a cell on a set: mean over seeds, interval pooled over seeds, seed s.d."""
        if not self.has(cid, st):
            return Estimate(math.nan)
        g = self.rows[(cid, st)]
        vals = g[metric].to_numpy(np.float64)
        mean = float(np.nanmean(vals)) if (~np.isnan(vals)).any() else math.nan
        sd = float(np.nanstd(vals, ddof=1)) if (~np.isnan(vals)).sum() > 1 else math.nan
        lo = hi = math.nan
        runs = self.runs(cid, st)
        if runs is not None and metric in intervals.METRICS:
            clips, units = intervals.shared(runs, metric)
            if units:
                pooled, lo, hi = intervals.pooled(*intervals.aligned(runs, metric, clips, units))
                kind = intervals.METRICS[metric][0]
                # every seed evaluated the same units: the outcomes' mean must be the column's
                if all(o.n(kind) == len(units) for o in runs) and not math.isclose(
                        pooled, mean, rel_tol=1e-3, abs_tol=0.1 if metric.endswith("_mm") else 1e-3):
                    raise ValueError(f"{self.where}: cell {cid} set {st}: field outcomes gives {metric} "
                                     f"{pooled:.4g}, the column {mean:.4g}; the row's per-clip outcomes are not its own")
                mean = pooled
        return Estimate(mean, lo, hi, sd, len(g))

    def diff(self, a: str, b: str, st: str, metric: str) -> Diff:
        """``metric`` of cell a minus cell b on set ``st``, paired on the clips (windows) both evaluated."""
        if not (self.has(a, st) and self.has(b, st)):
            return Diff(math.nan)
        ra, rb = self.runs(a, st), self.runs(b, st)
        point = self.estimate(a, st, metric).value - self.estimate(b, st, metric).value
        if ra is None or rb is None:
            both = np.concatenate([self.rows[(a, st)][metric].to_numpy(np.float64),
                                   self.rows[(b, st)][metric].to_numpy(np.float64)])
            # a rate of 0 (or 1) on every seed of both: every clip failed (succeeded) under both
            tie = not metric.endswith("_mm") and (bool((both == 0).all()) or bool((both == 1).all()))
            return Diff(point, note="no per-clip outcomes", tie=tie)
        clips, units = intervals.shared(ra + rb, metric)
        if not units:
            return Diff(point, note="no clip evaluated by both")
        kind = intervals.METRICS[metric][0]
        n_all = len(set(ra[0].units[kind]["name"]) | set(rb[0].units[kind]["name"]))
        sa, na = intervals.aligned(ra, metric, clips, units)
        sb, nb = intervals.aligned(rb, metric, clips, units)
        d, lo, hi = intervals.paired(sa, na, sb, nb)
        tie = bool(np.array_equal(sa.mean(0), sb.mean(0)) and np.array_equal(na.mean(0), nb.mean(0)))
        return Diff(d, lo, hi, "" if len(units) == n_all else f"{len(units)} of {n_all} {kind} paired", tie)
