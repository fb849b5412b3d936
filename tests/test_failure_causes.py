"""Why held-out rollouts failed: the body a rollout fails on (metrics.rollout_metrics), the counts by
cause of a set's rollouts (metrics.failure_causes, eval.parquet fail_* columns) and the report's table
of the top cause per method and set (report.tables.failure_table), on hand-made cases."""

from __future__ import annotations

import numpy as np
import pandas as pd

from study.report import tables
from study.rl import metrics

BODIES = ("pelvis", "hand", "foot")


def _rollout(dz_root: float, dz_bodies) -> dict:
    """Three frames standing at the reference, the last one off by ``dz_root`` (root) and ``dz_bodies`` (m)."""
    ref_body = np.zeros((3, 3, 3))
    ref_body[:, :, 2] = [0.8, 1.0, 0.05]  # pelvis, hand, foot heights (m)
    body = ref_body.copy()
    body[2, :, 2] -= dz_bodies
    body[2, 0, 2] -= dz_root
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    return metrics.rollout_metrics(ref_body[:, 0], body[:, 0], quat, quat, ref_body, body, np.zeros((3, 2)))


def test_rollout_names_the_body_furthest_off():
    """Hand 0.35 m low and foot 0.4 m low at frame 2: the body test fires there, on the foot (index 2);
    a root 0.3 m low alone fires the root-height and body-height tests on the pelvis."""
    m = _rollout(0.0, [0.0, 0.35, 0.4])
    assert (m["failure_frame"], m["failure_reason"], m["failure_body"]) == (2, "body_height", 2)
    m = _rollout(0.31, [0.0, 0.0, 0.0])
    assert (m["failure_reason"], m["failure_body"]) == ("root_height+body_height", 0)
    m = _rollout(0.0, [0.0, 0.2, 0.0])  # under every threshold
    assert (m["success"], m["failure_reason"], m["failure_body"]) == (True, "", -1)


def _clip(success: bool, reason: str = "", body: int = -1) -> dict:
    return {"success": success, "failure_reason": reason, "failure_body": body}


def test_failure_causes_count_each_test_that_fired():
    clips = [_clip(True), _clip(False, "root_ori"), _clip(False, "root_height+body_height", 0),
             _clip(False, "body_height", 2), _clip(False, "body_height", 2), _clip(False, "nonfinite", 1),
             _clip(False, "threshold")]
    got = metrics.failure_causes(clips, BODIES)
    # the diverged clip's body (1) is not a body-height failure: not counted for the top body
    assert got == {"fail_root_height": 1, "fail_tilt": 1, "fail_body_height": 3, "fail_nonfinite": 1,
                   "fail_top_body": "foot"}
    assert tuple(got) == metrics.CAUSE_COLUMNS
    assert metrics.failure_causes([_clip(True)], BODIES)["fail_top_body"] == ""
    tie = metrics.failure_causes([_clip(False, "body_height", 2), _clip(False, "body_height", 1)], BODIES)
    assert tie["fail_top_body"] == "hand"  # a tie goes to the first in body order


def _cells() -> pd.DataFrame:
    return pd.DataFrame([{"cell_id": "c1", "label": "Scratch", "base_label": "Scratch", "method": "scratch",
                          "align": True, "rank": 0, "scope": "", "trainable_pct": 100.0, "gpus_used": 1,
                          "target": "g1", "pair": "g1->g1"}])


def _eval_row(seed: int, s: str, **fail) -> dict:
    return {"cell_id": "c1", "seed": seed, "set": s, "source": "real", "n_clips": 4, "success_rate": 0.5,
            "n_windows": 10, "window_success_rate": 0.9, **fail}


def test_failure_table_shows_the_top_cause_per_set():
    """Two seeds of one method on LAFAN: 2 + 2 failed clips, tilt 1 + 2 against body height 2 + 0 (hand
    in seed 0): tilt (3); their windows fail on body height (1 + 2), the foot weighing 2 against the
    hand's 1. A set evaluated before the columns says n/a; one with no failure says '-'."""
    causes = {"fail_root_height": 0, "fail_nonfinite": 0, "window_fail_root_height": 0, "window_fail_tilt": 0,
              "window_fail_nonfinite": 0}
    ev = pd.DataFrame([
        _eval_row(0, "lafan", **causes, fail_tilt=1, fail_body_height=2, fail_top_body="hand",
                  window_fail_body_height=1, window_fail_top_body="hand"),
        _eval_row(1, "lafan", **causes, fail_tilt=2, fail_body_height=0, fail_top_body="",
                  window_fail_body_height=2, window_fail_top_body="foot"),
        _eval_row(0, "static", **{k: np.nan for k in causes}, fail_tilt=np.nan, fail_body_height=np.nan,
                  window_fail_body_height=np.nan),  # read from a table written before the columns
    ])
    t = tables.failure_table(ev, _cells())
    lafan = t[t["set"] == "LAFAN"].iloc[0]
    assert (lafan["failed_clips"], lafan["clip_cause"]) == ("4 of 8", "tilt (3)")
    assert (lafan["failed_windows"], lafan["window_cause"]) == ("2 of 20", "body height (3): foot")
    static = t[t["set"] != "LAFAN"].iloc[0]
    assert (static["clip_cause"], static["window_cause"]) == ("n/a", "n/a")
    md = tables.failure_markdown(t)
    assert "| Scratch | LAFAN | 4 of 8 | tilt (3) | 2 of 20 | body height (3): foot |" in md
    quiet = pd.DataFrame([_eval_row(0, "lafan", **{f"{p}fail_{c}": 0 for p in ("", "window_")
                                                    for c in ("root_height", "tilt", "body_height", "nonfinite")})])
    assert tables.failure_table(quiet, _cells())["clip_cause"].iloc[0] == "-"


def test_claims_sections_carry_the_failure_table():
    """The README's claim sections end with the table where eval.parquet has the cause columns, and
    say nothing of causes for a table written before them."""
    from types import SimpleNamespace

    from study.report import claims

    zero = {f"{p}fail_{c}": 0 for p in ("", "window_") for c in ("root_height", "tilt", "nonfinite")}
    ev = pd.DataFrame([_eval_row(0, "lafan", **zero, fail_body_height=2, fail_top_body="foot",
                                 window_fail_body_height=1, window_fail_top_body="hand")])
    lines = claims.failures_section(SimpleNamespace(eval=ev, cells=_cells()))
    assert "| Scratch | LAFAN | 2 of 4 | body height (2): foot | 1 of 10 | body height (1): hand |" in "\n".join(lines)
    old = pd.DataFrame([_eval_row(0, "lafan")])
    assert claims.failures_section(SimpleNamespace(eval=old, cells=_cells())) == []
