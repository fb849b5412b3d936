"""95 % intervals of held-out metrics: a bootstrap over clips (a clip's windows go with it), pooled
over seeds, paired between two methods; and a t-interval over seeds for training rewards.

Held-out sets are small (4-7 clips), so the resampling unit is the clip: each resample draws as
many clips as the set has, with replacement, and takes every unit of each drawn clip (the clip
itself for whole-clip metrics, all its windows for window metrics). A rate or mean over units is
the ratio ``sum of unit values / number of units`` over the drawn clips (NaN units, such as the
MPJPE of a window that diverged at its first step, count in neither), which is how
``metrics.aggregate`` computes it over the whole set. With several seeds of one policy (every seed
evaluated on the same clips), each resample takes the same clips for every seed and averages the
seeds' values: the interval is pooled over seeds, the seeds' standard deviation is reported beside
it. A paired difference between two methods resamples the clips both evaluated, once, for both.

Sets of at most ``EXACT_MAX_CLIPS`` clips are resampled exactly (all ``n ** n`` ordered draws, each
once), larger ones by ``N_BOOT`` draws from ``numpy.random.default_rng(SEED)``, so every interval is
reproducible. The interval's ends are the 2.5 % and 97.5 % quantiles of the resampled statistic
(numpy's "inverted_cdf": values that occur in the resampling, no interpolation).

Per-clip outcomes travel with each eval.parquet row as JSON (column ``outcomes``, ``encode`` /
``decode``): ``{"format": "study.outcomes/1", "clip_names": [...], "clips": {...}, "windows": {...}}``,
where ``clips`` and ``windows`` each hold equal-length lists ``name``, ``clip`` (index into
``clip_names``: the clip a window was cut from), ``success``, ``success_release`` (0/1), ``tracked``
(share tracked before the failure) and ``mpjpe_mm`` (null where not measured).
"""

from __future__ import annotations

from dataclasses import dataclass
import itertools
import json
import math

import numpy as np

from study import schema


LEVEL = 0.95
N_BOOT = 2000  # resamples of a set larger than EXACT_MAX_CLIPS
SEED = 0  # numpy.random.default_rng seed of those resamples
EXACT_MAX_CLIPS = 5  # 5 ** 5 = 3125 ordered draws: every resample of the set, once
FORMAT = "study.outcomes/1"
KINDS = ("clips", "windows")
VALUES = ("success", "success_release", "tracked", "mpjpe_mm")  # per unit (a clip or a window)
# eval.parquet columns -> (unit kind, per-unit value) they are the mean of
METRICS = {
    "success_rate": ("clips", "success"), "success_rate_release": ("clips", "success_release"),
    "tracked_frac": ("clips", "tracked"), "mpjpe_mm": ("clips", "mpjpe_mm"),
    "window_success_rate": ("windows", "success"), "window_success_rate_release": ("windows", "success_release"),
    "window_tracked_frac": ("windows", "tracked"), "window_mpjpe_mm": ("windows", "mpjpe_mm"),
}
INTERVAL_METRICS, INTERVAL_COLUMNS = schema.INTERVAL_METRICS, schema.INTERVAL_COLUMNS  # eval.parquet *_lo, *_hi


# ----------------------------------------------------------------------------- resampling


def draws(n_clips: int, n_boot: int = N_BOOT, seed: int = SEED) -> np.ndarray:
    """How often each clip is drawn in each resample: ``(resamples, n_clips)`` counts, each row
    summing to ``n_clips``; every ordered draw once for ``n_clips <= EXACT_MAX_CLIPS``."""
    if n_clips < 1:
        raise ValueError(f"draws: n_clips must be >= 1, got {n_clips}")
    if n_clips <= EXACT_MAX_CLIPS:
        idx = np.array(list(itertools.product(range(n_clips), repeat=n_clips)), dtype=np.int64)
    else:
        idx = np.random.default_rng(seed).integers(0, n_clips, size=(n_boot, n_clips))
    counts = np.zeros((idx.shape[0], n_clips))
    np.add.at(counts, (np.repeat(np.arange(idx.shape[0]), n_clips), idx.ravel()), 1.0)
    return counts


def quantiles(stat: np.ndarray, level: float = LEVEL) -> tuple[float, float]:
    """The central ``level`` interval of resampled values (NaN resamples left out)."""
    s = np.asarray(stat, np.float64)
    s = s[~np.isnan(s)]
    if not s.size:
        return math.nan, math.nan
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(s, [a, 1.0 - a], method="inverted_cdf")
    return float(lo), float(hi)


def per_clip(values, clip_of, n_clips: int) -> tuple[np.ndarray, np.ndarray]:
    """(sum of the non-NaN unit values, their count) per clip; ``clip_of`` gives each unit's clip."""
    v = np.asarray(values, np.float64)
    c = np.asarray(clip_of, np.int64)
    ok = ~np.isnan(v)
    return (np.bincount(c[ok], weights=v[ok], minlength=n_clips).astype(np.float64),
            np.bincount(c[ok], minlength=n_clips).astype(np.float64))


def _ratio(counts: np.ndarray, sums: np.ndarray, ns: np.ndarray) -> np.ndarray:
    """Per resample and seed: the mean over the drawn clips' units. sums, ns: (seeds, clips)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return (counts @ sums.T) / (counts @ ns.T)  # (resamples, seeds)


def _point(sums: np.ndarray, ns: np.ndarray) -> float:
    with np.errstate(invalid="ignore", divide="ignore"):
        per_seed = sums.sum(1) / ns.sum(1)
    return float(np.nanmean(per_seed)) if (~np.isnan(per_seed)).any() else math.nan


def pooled(sums, ns, n_boot: int = N_BOOT, seed: int = SEED) -> tuple[float, float, float]:
    """(mean over seeds, lo, hi) of a metric from its per-clip ``sums`` and ``ns`` ``(seeds, clips)``
    (``per_clip`` of each seed, the same clips in the same order)."""
    sums, ns = np.atleast_2d(np.asarray(sums, np.float64)), np.atleast_2d(np.asarray(ns, np.float64))
    stat = _ratio(draws(sums.shape[1], n_boot, seed), sums, ns)
    with np.errstate(invalid="ignore"):
        return (_point(sums, ns), *quantiles(_nanmean_rows(stat)))


def paired(a_sums, a_ns, b_sums, b_ns, n_boot: int = N_BOOT, seed: int = SEED) -> tuple[float, float, float]:
    """(difference a - b, lo, hi) of a metric of two methods on the same clips: each resample draws
    the clips once for both (``pooled``'s arrays of each, the clips in the same order)."""
    a_sums, a_ns = np.atleast_2d(np.asarray(a_sums, np.float64)), np.atleast_2d(np.asarray(a_ns, np.float64))
    b_sums, b_ns = np.atleast_2d(np.asarray(b_sums, np.float64)), np.atleast_2d(np.asarray(b_ns, np.float64))
    if a_sums.shape[1] != b_sums.shape[1]:
        raise ValueError(f"paired: {a_sums.shape[1]} vs {b_sums.shape[1]} clips; pair the same clips")
    counts = draws(a_sums.shape[1], n_boot, seed)
    diff = _nanmean_rows(_ratio(counts, a_sums, a_ns)) - _nanmean_rows(_ratio(counts, b_sums, b_ns))
    return (_point(a_sums, a_ns) - _point(b_sums, b_ns), *quantiles(diff))


def _nanmean_rows(x: np.ndarray) -> np.ndarray:
    ok = ~np.isnan(x)
    with np.errstate(invalid="ignore"):
        return np.where(ok, x, 0.0).sum(1) / ok.sum(1)


# ----------------------------------------------------------------------------- over seeds

# two-sided 95 % quantiles of Student's t by degrees of freedom; between them, log t linear in 1/df
_T975 = ((1, 12.706), (1.25, 8.028), (1.5, 6.017), (1.75, 4.949), (2, 4.303), (2.5, 3.575), (3, 3.182),
         (3.5, 2.940), (4, 2.776), (5, 2.571), (6, 2.447), (7, 2.365), (8, 2.306),
         (9, 2.262), (10, 2.228), (12, 2.179), (15, 2.131), (20, 2.086), (30, 2.042), (60, 2.000),
         (120, 1.980), (math.inf, 1.960))


def t975(df: float) -> float:
    """The 97.5 % quantile of Student's t with ``df`` degrees of freedom (Welch's df need not be an
    integer): the table's values at its df, log t linear in 1/df between them (within 0.4 % of
    the exact quantile); df below 1 is read as 1."""
    df = max(1.0, float(df))
    xs = np.array([1.0 / d for d, _ in _T975])[::-1]
    ys = np.log([t for _, t in _T975])[::-1]
    return float(np.exp(np.interp(1.0 / df, xs, ys)))


def welch(a, b) -> tuple[float, float, float] | None:
    """(mean(a) - mean(b), lo, hi): Welch's 95 % t-interval of the difference of two methods' means
    over their seeds (``a``, ``b``: one value per seed); None where a side has one seed."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    a, b = a[~np.isnan(a)], b[~np.isnan(b)]
    if a.size < 2 or b.size < 2:
        return None
    d = float(a.mean() - b.mean())
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    se2 = va + vb
    if se2 == 0.0:
        return d, d, d
    df = se2 ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
    h = t975(df) * math.sqrt(se2)
    return d, d - h, d + h


# ----------------------------------------------------------------------------- per-clip outcomes


@dataclass(frozen=True)
class Outcomes:
    """One evaluation's per-unit outcomes: ``clips`` (names), and per kind (``clips``, ``windows``)
    a dict of arrays: ``name``, ``clip`` (index into ``clips``) and each of ``VALUES``."""

    clips: tuple
    units: dict

    def n(self, kind: str) -> int:
        return len(self.units[kind]["name"])


def _parent(name: str) -> str:
    """The clip a window was cut from: its name without the trailing ``[start:stop]``."""
    return name.rsplit("[", 1)[0] if name.endswith("]") and "[" in name else name


def from_metrics(clips: list[dict], windows: list[dict]) -> Outcomes:
    """Outcomes of an evaluation's per-clip and per-window metrics (``Evaluator.window_metrics``)."""
    names = tuple(str(c["name"]) for c in clips)
    index = {n: i for i, n in enumerate(names)}
    units = {}
    for kind, rows in (("clips", clips), ("windows", windows)):
        u = {"name": [str(r["name"]) for r in rows]}
        if kind == "clips":
            u["clip"] = list(range(len(rows)))
        else:
            missing = [r["name"] for r in rows if _parent(str(r["name"])) not in index]
            if missing:
                raise ValueError(f"windows {missing[:3]} come from no evaluated clip")
            u["clip"] = [index[_parent(str(r["name"]))] for r in rows]
        u["success"] = [float(bool(r["success"])) for r in rows]
        u["success_release"] = [float(bool(r["success_release"])) if "success_release" in r else math.nan
                                for r in rows]
        u["tracked"] = [r["n_eval_frames"] / max(r["n_frames"], 1) for r in rows]
        u["mpjpe_mm"] = [float(r["mpjpe_mm"]) for r in rows]
        units[kind] = {k: np.asarray(v) if k != "name" else tuple(v) for k, v in u.items()}
    return Outcomes(names, units)


def encode(o: Outcomes) -> str:
    """The JSON of eval.parquet's ``outcomes`` column (NaN as null, values rounded to 0.1 mm / 1e-4)."""
    def num(v, digits):
        return None if math.isnan(v) else round(float(v), digits)

    body = {"format": FORMAT, "clip_names": list(o.clips)}
    for kind in KINDS:
        u = o.units[kind]
        body[kind] = {"name": list(u["name"]), "clip": [int(c) for c in u["clip"]],
                      **{k: [num(v, 1 if k == "mpjpe_mm" else 4) for v in u[k]] for k in VALUES}}
    return json.dumps(body, separators=(",", ":"))


def decode(text, where: str = "outcomes") -> Outcomes | None:
    """``encode``'s JSON back; None for an empty value (rows written before the column). Bad JSON or
    a malformed record is a one-line error naming ``where`` (the file and the field)."""
    if text is None or (isinstance(text, float) and math.isnan(text)) or text == "":
        return None
    try:
        body = json.loads(text)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: not JSON ({e})") from None
    if not isinstance(body, dict) or body.get("format") != FORMAT:
        raise ValueError(f"{where}: not a per-clip outcomes record (format {FORMAT!r} expected)")
    try:
        clips = tuple(str(n) for n in body["clip_names"])
        units = {}
        for kind in KINDS:
            u = body[kind]
            n = len(u["name"])
            arr = {k: np.asarray([math.nan if v is None else v for v in u[k]], np.float64) for k in VALUES}
            clip = np.asarray(u["clip"], np.int64)
            if any(len(a) != n for a in (*arr.values(), clip)) or (n and (clip.min() < 0 or clip.max() >= len(clips))):
                raise ValueError(f"{kind}: lengths or clip indices disagree")
            units[kind] = {"name": tuple(str(x) for x in u["name"]), "clip": clip, **arr}
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{where}: malformed per-clip outcomes ({type(e).__name__}: {e})") from None
    return Outcomes(clips, units)


def row_intervals(o: Outcomes) -> dict:
    """The ``INTERVAL_COLUMNS`` of one eval row (one seed): each metric's interval over its clips."""
    out = {}
    for m in INTERVAL_METRICS:
        kind, value = METRICS[m]
        u = o.units[kind]
        if not len(u["name"]):
            out[f"{m}_lo"] = out[f"{m}_hi"] = math.nan
            continue
        s, n = per_clip(u[value], u["clip"], len(o.clips))
        _, out[f"{m}_lo"], out[f"{m}_hi"] = pooled(s[None], n[None])
    return out


def aligned(seeds: list[Outcomes], metric: str, clips: tuple | None = None,
            units: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-clip ``(sums, ns)`` ``(seeds, clips)`` of ``metric`` over the given clip names and unit
    names (default: the first seed's), each seed's units matched by name: the arrays ``pooled`` and
    ``paired`` take. A unit a seed lacks is an error."""
    kind, value = METRICS[metric]
    clips = clips if clips is not None else seeds[0].clips
    units = units if units is not None else seeds[0].units[kind]["name"]
    cidx = {c: i for i, c in enumerate(clips)}
    sums, ns = [], []
    for o in seeds:
        u = o.units[kind]
        pos = {n: i for i, n in enumerate(u["name"])}
        missing = [n for n in units if n not in pos]
        if missing:
            raise ValueError(f"{metric}: unit(s) {missing[:3]} not evaluated in every run")
        take = np.array([pos[n] for n in units], np.int64)
        clip_of = np.array([cidx[o.clips[int(u["clip"][i])]] for i in take], np.int64)
        s, n = per_clip(u[value][take], clip_of, len(clips))
        sums.append(s)
        ns.append(n)
    return np.array(sums), np.array(ns)


def shared(runs: list[Outcomes], metric: str) -> tuple[tuple, tuple]:
    """(clip names, unit names) of ``metric``'s kind that every run evaluated, in the first run's order."""
    kind = METRICS[metric][0]
    units = [n for n in runs[0].units[kind]["name"] if all(n in set(o.units[kind]["name"]) for o in runs[1:])]
    first = runs[0]
    pos = {n: i for i, n in enumerate(first.units[kind]["name"])}
    used = {first.clips[int(first.units[kind]["clip"][pos[n]])] for n in units}
    return tuple(c for c in first.clips if c in used), tuple(units)
