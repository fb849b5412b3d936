"""Intervals worked on paper: the bootstrap over clips (windows with their clip, seeds pooled, two
methods paired), Welch's t over seeds, the per-clip record, and the verdicts they give."""

import math

import numpy as np
import pytest

from study.evaluation import intervals
from study.report.uncertainty import Diff, Estimate, reward_diff


def _sums(values, clip_of, n):
    return intervals.per_clip(values, clip_of, n)


def test_three_of_four_clips():
    """3 of 4 clips succeed. Exact resampling: the successes in a draw of 4 are Binomial(4, 3/4):
    P(0) = 1/256, P(1) = 12/256, P(2) = 54/256, P(3) = 108/256, P(4) = 81/256. The 2.5 % quantile
    is the first rate whose CDF reaches 0.025: 1/256 < 0.025 <= 13/256, so 1/4; the 97.5 % one:
    175/256 = 0.68 < 0.975, so 4/4."""
    s, n = _sums([1, 1, 1, 0], [0, 1, 2, 3], 4)
    assert intervals.draws(4).shape == (256, 4)
    assert intervals.pooled(s[None], n[None]) == (0.75, 0.25, 1.0)


def test_windows_stay_with_their_clip():
    """Clip 0 has three windows that succeed, clip 1 one that fails: the four draws (0,0), (0,1), (1,0),
    (1,1) give 6/6, 3/4, 3/4 and 0/2 of the windows, so [0, 1] around 3/4; the four windows resampled on
    their own would give [0.25, 1] (test_three_of_four_clips), narrower than the clips allow."""
    s, n = _sums([1, 1, 1, 0], [0, 0, 0, 1], 2)
    np.testing.assert_array_equal(s, [3, 0])
    np.testing.assert_array_equal(n, [3, 1])
    assert intervals.pooled(s[None], n[None]) == (0.75, 0.0, 1.0)


def test_pooled_over_seeds():
    """Seed 0 tracks clip 0 and fails clip 1, seed 1 tracks both. A draw takes the same clips for both
    seeds: (0,0) -> (1 + 1)/2 = 1, (0,1) and (1,0) -> (1/2 + 1)/2 = 3/4, (1,1) -> (0 + 1)/2 = 1/2."""
    a, na = _sums([1, 0], [0, 1], 2)
    b, nb = _sums([1, 1], [0, 1], 2)
    assert intervals.pooled(np.stack([a, b]), np.stack([na, nb])) == (0.75, 0.5, 1.0)


def test_one_window_of_ten_is_within_noise():
    """5 clips of 2 windows; method a tracks 6 windows, b 5: they differ on one window of clip 2.
    A draw's difference is (times clip 2 is drawn) / 10, Binomial(5, 1/5) / 10: P(0) = 0.328, so the
    2.5 % quantile is 0; P(<= 2) = 0.942 < 0.975 <= P(<= 3) = 0.993, so the 97.5 % one is 0.3."""
    clip_of = np.repeat(np.arange(5), 2)
    a = _sums([1, 1, 1, 1, 1, 0, 0, 0, 0, 0], clip_of, 5)
    b = _sums([1, 1, 1, 1, 0, 0, 0, 0, 0, 0], clip_of, 5)
    d, lo, hi = intervals.paired(a[0][None], a[1][None], b[0][None], b[1][None])
    assert (round(d, 12), lo, round(hi, 12)) == (0.1, 0.0, 0.3)
    assert Diff(d, lo, hi).verdict() == "within noise"
    assert Diff(d, lo, hi).text(scale=100, digits=1) == "within noise: +10.0 [+0.0, +30.0]"
    # all five clips tracked by a and none by b: every draw differs by 1
    one, none = _sums(np.ones(10), clip_of, 5), _sums(np.zeros(10), clip_of, 5)
    assert intervals.paired(one[0], one[1], none[0], none[1]) == (1.0, 1.0, 1.0)
    assert Diff(1.0, 1.0, 1.0).verdict() == "agrees" and Diff(1.0, 1.0, 1.0).verdict(higher=False) == "disagrees"
    with pytest.raises(ValueError, match="pair the same clips"):
        intervals.paired(one[0], one[1], none[0][:4], none[1][:4])


def test_larger_sets_resample_with_a_fixed_seed():
    """More than EXACT_MAX_CLIPS clips: N_BOOT draws of seed SEED, the same every call; each draw takes n clips."""
    c = intervals.draws(7)
    assert c.shape == (intervals.N_BOOT, 7) and (c.sum(1) == 7).all()
    np.testing.assert_array_equal(c, intervals.draws(7))
    s, n = _sums(np.arange(7) % 2, np.arange(7), 7)
    first = intervals.pooled(s[None], n[None])
    assert first == intervals.pooled(s[None], n[None]) and first[1] < 3 / 7 < first[2]


def test_nan_units_count_in_neither_sum():
    """An MPJPE of a window that diverged at once is NaN: left out of its clip's sum and count."""
    s, n = _sums([10.0, math.nan, 30.0], [0, 0, 1], 2)
    np.testing.assert_array_equal(s, [10.0, 30.0])
    np.testing.assert_array_equal(n, [1, 1])
    assert intervals.pooled(s[None], n[None]) == (20.0, 10.0, 30.0)


def test_welch_t_interval_over_seeds():
    """a = [1, 3], b = [0, 0]: difference 2, standard error sqrt(var(a) / 2) = 1, Welch df = 1, t = 12.706."""
    d, lo, hi = intervals.welch([1.0, 3.0], [0.0, 0.0])
    assert d == 2.0 and lo == pytest.approx(2 - 12.706) and hi == pytest.approx(2 + 12.706)
    assert intervals.welch([1.0], [0.0, 1.0]) is None
    assert [intervals.t975(d) for d in (1, 2, 10)] == [12.706, 4.303, 2.228]
    assert intervals.t975(1e12) == pytest.approx(1.96)
    assert reward_diff([1.0], [0.0, 1.0]).text() == "no interval: +0.500 (one seed: no interval)"
    assert reward_diff([1.0, 1.0], [1.0, 1.0]).text() == "tie"


def _metrics(name, success, mpjpe=50.0, n=10, tracked=10):
    return {"name": name, "success": success, "success_release": success, "n_frames": n, "n_eval_frames": tracked,
            "mpjpe_mm": mpjpe}


def test_outcomes_record_round_trip_and_errors():
    clips = [_metrics("walk", True), _metrics("jump", False, math.nan, tracked=5)]
    windows = [_metrics("walk[0:5]", True), _metrics("walk[5:10]", True), _metrics("jump[0:5]", False, 70.0, 5, 2)]
    o = intervals.from_metrics(clips, windows)
    back = intervals.decode(intervals.encode(o), "x")
    assert back.clips == ("walk", "jump")
    np.testing.assert_array_equal(back.units["windows"]["clip"], [0, 0, 1])
    np.testing.assert_allclose(back.units["windows"]["tracked"], [1.0, 1.0, 0.4])
    assert math.isnan(back.units["clips"]["mpjpe_mm"][1])
    row = intervals.row_intervals(back)
    assert (row["success_rate_lo"], row["success_rate_hi"]) == (0.0, 1.0)
    assert (row["window_mpjpe_mm_lo"], row["window_mpjpe_mm_hi"]) == (50.0, 70.0)
    assert intervals.decode(None) is None and intervals.decode("") is None and intervals.decode(math.nan) is None
    with pytest.raises(ValueError, match=r"^results/t/eval.parquet: field outcomes: not JSON"):
        intervals.decode("{", "results/t/eval.parquet: field outcomes")
    with pytest.raises(ValueError, match=r"^f: field outcomes: malformed per-clip outcomes"):
        intervals.decode(intervals.encode(o).replace('"clip":[0,0,1]', '"clip":[0,0,7]'), "f: field outcomes")
    with pytest.raises(ValueError, match="come from no evaluated clip"):
        intervals.from_metrics(clips, [_metrics("run[0:5]", True)])


def test_estimate_text():
    assert Estimate(0.525, 0.3, 0.75, 0.035, 2).text() == "52.5 % [30.0, 75.0] sd 3.5"
    assert Estimate(80.5, 78.0, 83.0).text(1.0, 1, "") == "80.5 [78.0, 83.0]"
    assert Estimate(math.nan).text() == "n/a"
