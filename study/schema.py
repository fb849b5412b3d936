"""The schema, defined once: every observation term (its size and group), the reward terms, and
the columns of the parquet tables a sweep writes (docs/CONTRACTS.md).

An observation is a dict of named terms with a leading time axis:

- proprioception (``PROP_TERMS``) and privileged state (``PRIV_TERMS``) over the last
  ``EnvConfig.history`` control steps, oldest first: ``(H, size)``;
- the reference (``REF_TERMS``) at ``EnvConfig.future_frames`` future frames of the clip,
  ``future_dt`` apart, nearest first: ``(F, size)``.

The networks read three groups in the *source* robot's layout (``to_source``): ``prop``
``(H, d_prop)``, ``ref`` ``(F, d_ref)`` for the actor, and ``priv`` ``(H, d_priv)`` (the
proprioception plus the privileged terms) with ``ref`` for the critic. Joint terms are
mapped into the source's joint space by the alignment: positions and velocities through
``Phi`` (radians), the action history through the action map (each robot's action units).
"""

from __future__ import annotations

from dataclasses import dataclass

from study import quat

PROP_TERMS = ("base_ang_vel", "projected_gravity", "joint_pos", "joint_vel", "last_action")
REF_TERMS = ("ref_joint_pos", "ref_joint_vel", "ref_anchor_ori", "ref_anchor_pos")
PRIV_TERMS = ("base_lin_vel", "body_pos", "body_pos_err", "foot_contact")
HIST_TERMS = PROP_TERMS + PRIV_TERMS  # the terms with a history axis
ALL_TERMS = HIST_TERMS + REF_TERMS
JOINT_TERMS = ("joint_pos", "joint_vel", "ref_joint_pos", "ref_joint_vel")  # rad, rad/s: mapped with Phi
ACTION_TERMS = ("last_action",)  # action units: mapped with the action map


def term_sizes(n_joints: int, n_bodies: int) -> dict[str, int]:
    """Per-step (or per-frame) size of every term for a robot with ``n_joints`` actuated joints
    and ``n_bodies`` tracked bodies."""
    n, b = int(n_joints), int(n_bodies)
    return {"base_ang_vel": 3, "projected_gravity": 3, "joint_pos": n, "joint_vel": n, "last_action": n,
            "ref_joint_pos": n, "ref_joint_vel": n, "ref_anchor_ori": 6, "ref_anchor_pos": 3,
            "base_lin_vel": 3, "body_pos": 3 * b, "body_pos_err": 3 * b, "foot_contact": 2}


@dataclass(frozen=True)
class Dims:
    """Per-step widths of the network groups: prop (actor), ref (actor and critic), priv (critic)."""

    prop: int
    ref: int
    priv: int


def dims(n_joints: int, n_bodies: int) -> Dims:
    s = term_sizes(n_joints, n_bodies)
    prop = sum(s[k] for k in PROP_TERMS)
    return Dims(prop=prop, ref=sum(s[k] for k in REF_TERMS), priv=prop + sum(s[k] for k in PRIV_TERMS))


def to_source(obs: dict, phi, phi_action) -> dict:
    """Target observation terms -> the source policy's groups ``{"prop", "ref", "priv"}``.

    ``obs[term]`` is ``(..., steps, size)``; ``phi`` (T, N) maps joint terms, ``phi_action``
    (T, N) the action history. Any leading axes pass through; numpy or jax by input.
    """
    xp = quat.xp_of(phi, *obs.values())
    h = {}
    for k, v in obs.items():
        if k in JOINT_TERMS:
            v = v @ phi.T
        elif k in ACTION_TERMS:
            v = v @ phi_action.T
        h[k] = v
    prop = xp.concatenate([h[k] for k in PROP_TERMS], -1)
    ref = xp.concatenate([h[k] for k in REF_TERMS], -1)
    priv = xp.concatenate([prop] + [h[k] for k in PRIV_TERMS], -1)
    return {"prop": prop, "ref": ref, "priv": priv}


# ----------------------------------------------------------------------------- reward terms

REWARD_TERMS = ("anchor_pos", "anchor_ori", "body_pos", "body_ori", "body_lin_vel", "body_ang_vel", "joint_pos",
                "action_rate", "joint_limit")  # rl.rewards computes them; curves.parquet logs reward_<term>
# The default weight of each term (rl.rewards.RewardConfig; a sweep's rewards.weights overrides them):
# tracking terms in [0, 1] weigh +, penalties (raw costs) weigh -.
REWARD_WEIGHTS = {"anchor_pos": 0.5, "anchor_ori": 0.5, "body_pos": 1.0, "body_ori": 1.0, "body_lin_vel": 1.0,
                  "body_ang_vel": 1.0, "joint_pos": 1.0, "action_rate": -0.1, "joint_limit": -10.0}

# ----------------------------------------------------------------------------- the study's vocabulary

# The paper's claims a sweep file can measure (its `claim` key), in the README's order.
CLAIMS = ("sources", "transfer", "peft", "scope", "rank", "data_fraction", "gpu_budget")


def check_claim(claim, where: str, error: type[ValueError] = ValueError) -> str:
    """A sweep file's `claim` key: one of ``CLAIMS`` or "" (no claim), else ``error`` naming ``where``."""
    if claim not in ("", *CLAIMS):
        raise error(f"{where}: claim = {claim!r} is not a claim of the paper; valid: {', '.join(CLAIMS)}")
    return claim

# The paper's injection-scope table (S1-S9): the PEFT sites of actor and critic; S7 is the Any2Any default.
SCOPES: dict[str, dict[str, tuple[str, ...]]] = {
    "S1": {"actor": ("backbone",), "critic": ()},
    "S2": {"actor": ("backbone",), "critic": ("backbone",)},
    "S3": {"actor": ("backbone", "ref_in"), "critic": ("backbone",)},
    "S4": {"actor": ("backbone", "prop_in"), "critic": ("backbone",)},
    "S5": {"actor": ("backbone", "out"), "critic": ("backbone",)},
    "S6": {"actor": ("backbone",), "critic": ("backbone", "in")},
    "S7": {"actor": ("backbone", "prop_in", "out"), "critic": ("backbone",)},
    "S8": {"actor": ("backbone", "ref_in", "prop_in", "out"), "critic": ()},
    "S9": {"actor": ("backbone", "ref_in", "prop_in", "out"), "critic": ("backbone", "in", "out")},
}


# ----------------------------------------------------------------------------- parquet columns

CELL_COLUMNS = (  # cells.parquet: one row per cell
    "sweep", "cell_id", "group_id", "source", "target", "pair", "backbone", "method", "recipe", "align",
    "action_units", "rank", "scope",
    "data_fraction", "gpus", "gpus_used", "num_envs", "iterations", "seeds", "trainable_params", "total_params",
    "trainable_pct", "status", "reason", "compile_s", "wall_s", "fps", "corpus", "git_rev", "config_json",
)
# cells.parquet's ``corpus``: the digest of the clips the cell trained on (``study.motions.corpus.digest``;
# "" until its training reported one). Tables written before the column are read with UNKNOWN_CORPUS there.
# ``recipe`` and ``action_units`` came with task version 4: older tables are read with what their cells
# were (every Scratch the paper's recipe, every action map radian-preserving), see fill_cell_defaults.
UNKNOWN_CORPUS = "unknown"  # the corpus of results and policy files written before they recorded theirs
CELL_DEFAULTS = {"corpus": UNKNOWN_CORPUS, "recipe": "paper", "action_units": "radians"}
CELL_OPTIONAL = tuple(CELL_DEFAULTS)


def fill_cell_defaults(df):
    """``df`` (a cells table) with the columns of ``CELL_DEFAULTS`` it lacks, filled with what cells
    written before those columns were."""
    missing = {k: v for k, v in CELL_DEFAULTS.items() if k not in df.columns}
    return df.assign(**missing) if missing else df
CURVE_COLUMNS = (  # curves.parquet: one row per cell, seed and logged iteration
    "sweep", "cell_id", "seed", "iteration", "env_steps", "reward_total", *(f"reward_{t}" for t in REWARD_TERMS),
    "episode_length", "fps", "collect_s", "learn_s", "kl", "lr", "value_loss", "policy_loss", "entropy",
)
# 95 % intervals (bootstrap over the row's clips, a clip's windows with it: study.evaluation.intervals) of these
# metrics, as <metric>_lo and <metric>_hi; ``outcomes`` is the JSON of the row's per-clip and per-window results
# they are computed from (the report pools them over seeds and pairs two methods on the same clips).
INTERVAL_METRICS = ("success_rate", "mpjpe_mm", "window_success_rate", "window_mpjpe_mm")
INTERVAL_COLUMNS = tuple(f"{m}_{e}" for m in INTERVAL_METRICS for e in ("lo", "hi"))
# An eval row's metrics (after sweep, cell_id, seed): evaluation.evaluate writes them. "n_clips", "success_rate",
# "tracked_frac" and the error metrics are over whole held-out clips; the window_* columns over the fixed
# windows cut from them: n_windows of n_windows_all (max_clips takes an evenly spaced subset), window_s long,
# starting every window_stride_s (s; window_s: back to back). success_rate is under the cell's failure test (the paper's by default),
# success_rate_release and window_success_rate_release under the released code's (metrics.RELEASE).
# Why rollouts failed (rl.metrics.failure_causes): failed whole clips (fail_*) and windows (window_fail_*) counted
# by the test that fired at their first failing frame (a clip can count under several), and the tracked body most
# often furthest off where the body-height test ended one ("" if never).
FAIL_CAUSES = ("root_height", "tilt", "body_height", "nonfinite")
FAIL_COLUMNS = (*(f"fail_{c}" for c in FAIL_CAUSES), "fail_top_body")
WINDOW_FAIL_COLUMNS = tuple(f"window_{c}" for c in FAIL_COLUMNS)
FAIL_COUNT_COLUMNS = tuple(f"{p}fail_{c}" for p in ("", "window_") for c in FAIL_CAUSES)
EVAL_METRIC_COLUMNS = ("set", "n_clips", "n_left_out", "success_rate", "success_rate_release", "tracked_frac",
                       "mpjpe_mm", "base_pos_err_cm", "base_ori_err_deg", "smoothness_mm_per_frame", "n_windows",
                       "n_windows_all", "window_s", "window_stride_s", "window_success_rate", "window_success_rate_release", "window_tracked_frac",
                       "window_mpjpe_mm", "backend", "source", *INTERVAL_COLUMNS, "outcomes", *FAIL_COLUMNS,
                       *WINDOW_FAIL_COLUMNS)
EVAL_COLUMNS = ("sweep", "cell_id", "seed", *EVAL_METRIC_COLUMNS)  # eval.parquet: per cell, seed and set
# progress.parquet: held-out metrics of a run at an iteration its policy file was written (runs that stop and
# resume across calls are evaluated between calls: `study sweep progress`). train_s is the wall time of the
# training attempts up to that iteration (compile included), on gpus_used devices (0: the CPU).
PROGRESS_COLUMNS = ("sweep", "cell_id", "seed", "iteration", "env_steps", "train_s", "gpus_used", *EVAL_METRIC_COLUMNS)
# read where present: results written before these columns lack them
EVAL_OPTIONAL = ("backend", "source", "success_rate_release", "window_success_rate_release", *INTERVAL_COLUMNS,
                 "outcomes", "n_windows_all", "window_s", "window_stride_s", *FAIL_COLUMNS, *WINDOW_FAIL_COLUMNS)
INT_COLUMNS = frozenset({"rank", "gpus", "gpus_used", "num_envs", "iterations", "trainable_params", "total_params",
                         "seed", "iteration", "n_clips", "n_left_out", "n_windows", "n_windows_all",
                         *FAIL_COUNT_COLUMNS})
FLOAT_COLUMNS = frozenset({
    "data_fraction", "trainable_pct", "compile_s", "wall_s", "fps", "env_steps", "reward_total", "episode_length",
    "collect_s", "learn_s", "kl", "lr", "value_loss", "policy_loss", "entropy", "success_rate", "success_rate_release",
    "window_success_rate_release", "tracked_frac",
    "mpjpe_mm", "base_pos_err_cm", "base_ori_err_deg", "smoothness_mm_per_frame", "window_success_rate",
    "window_tracked_frac", "window_mpjpe_mm", "window_s", "window_stride_s", "train_s", *(f"reward_{t}" for t in REWARD_TERMS), *INTERVAL_COLUMNS,
})
