"""Tracking rewards: named terms times a weight table, each logged.

Tracking terms are exp(-err / sigma^2) in [0, 1]; penalties are raw non-negative
costs with negative weights. The total reward of a step is sum_k w_k * term_k,
which is what PPO sees (scaled by the control period, as rsl_rl does not; we keep
rewards per step so numbers read the same as the paper's).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import jax.numpy as jnp

from study import quat, schema

TERMS = schema.REWARD_TERMS


@dataclass(frozen=True)
class RewardConfig:
    """Weights (per term) and the sigmas of the exponential kernels (m, rad, m/s, rad/s)."""

    weights: dict = field(default_factory=lambda: dict(schema.REWARD_WEIGHTS))
    sigma_anchor_pos: float = 0.3
    sigma_anchor_ori: float = 0.4
    sigma_body_pos: float = 0.3
    sigma_body_ori: float = 0.4
    sigma_body_lin_vel: float = 1.0
    sigma_body_ang_vel: float = 3.14
    sigma_joint_pos: float = 0.5

    def __post_init__(self):
        unknown = set(self.weights) - set(TERMS)
        if unknown:
            raise ValueError(f"reward weights: unknown term(s) {sorted(unknown)}; valid: {', '.join(TERMS)}")
        missing = set(TERMS) - set(self.weights)
        if missing:
            raise ValueError(f"reward weights: missing term(s) {sorted(missing)}")

    @classmethod
    def from_dict(cls, d: dict) -> "RewardConfig":
        valid = {f.name for f in fields(cls)}
        unknown = set(d) - valid
        if unknown:
            raise ValueError(f"rewards: unknown field(s) {sorted(unknown)}; valid: {sorted(valid)}")
        w = dict(cls().weights)
        w.update(d.get("weights", {}))
        return cls(**{**d, "weights": w})


def relative_ref_bodies(ref_body_pos, ref_body_quat, ref_anchor_pos, ref_anchor_quat, anchor_pos, anchor_quat):
    """Move the reference bodies so its anchor sits at the robot anchor (xy and yaw), keeping heights.

    This is the "relative body" frame of whole-body trackers: it scores body
    configuration independently of global drift, which the anchor terms score.
    """
    dyaw = quat.yaw(anchor_quat) - quat.yaw(ref_anchor_quat)
    qz = quat.from_yaw(dyaw)
    origin = jnp.concatenate([anchor_pos[:2], ref_anchor_pos[2:]])
    pos = origin + quat.rotate(qz[None], ref_body_pos - ref_anchor_pos)
    rot = quat.mul(jnp.broadcast_to(qz, ref_body_quat.shape), ref_body_quat)
    return pos, rot


def compute(cfg: RewardConfig, *, ref, robot_bodies, anchor_index, joint_pos, ref_joint_pos, action, last_action,
            joint_pos_abs, limits):
    """All terms for one environment step.

    ref / robot_bodies: dicts with body_pos (B, 3), body_quat (B, 4), body_lin_vel (B, 3),
    body_ang_vel (B, 3) in world frame. action / last_action: in the policy's output units
    (``Env.policy_units``: a transfer's source units, else the robot's). Returns {term: scalar}.
    """
    rp, rq = ref["body_pos"], ref["body_quat"]
    bp, bq = robot_bodies["body_pos"], robot_bodies["body_quat"]
    a = anchor_index
    terms = {}
    terms["anchor_pos"] = jnp.exp(-jnp.sum((rp[a] - bp[a]) ** 2) / cfg.sigma_anchor_pos ** 2)
    terms["anchor_ori"] = jnp.exp(-quat.error_angle(rq[a], bq[a]) ** 2 / cfg.sigma_anchor_ori ** 2)
    rel_p, rel_q = relative_ref_bodies(rp, rq, rp[a], rq[a], bp[a], bq[a])
    terms["body_pos"] = jnp.exp(-jnp.mean(jnp.sum((rel_p - bp) ** 2, -1)) / cfg.sigma_body_pos ** 2)
    terms["body_ori"] = jnp.exp(-jnp.mean(quat.error_angle(rel_q, bq) ** 2) / cfg.sigma_body_ori ** 2)
    terms["body_lin_vel"] = jnp.exp(
        -jnp.mean(jnp.sum((ref["body_lin_vel"] - robot_bodies["body_lin_vel"]) ** 2, -1)) / cfg.sigma_body_lin_vel ** 2)
    terms["body_ang_vel"] = jnp.exp(
        -jnp.mean(jnp.sum((ref["body_ang_vel"] - robot_bodies["body_ang_vel"]) ** 2, -1)) / cfg.sigma_body_ang_vel ** 2)
    terms["joint_pos"] = jnp.exp(-jnp.mean((joint_pos - ref_joint_pos) ** 2) / cfg.sigma_joint_pos ** 2)
    terms["action_rate"] = jnp.sum((action - last_action) ** 2)
    lo, hi = limits[:, 0], limits[:, 1]
    terms["joint_limit"] = jnp.sum(jnp.maximum(lo - joint_pos_abs, 0.0) + jnp.maximum(joint_pos_abs - hi, 0.0))
    return terms


def total(cfg: RewardConfig, terms: dict):
    return sum(cfg.weights[k] * terms[k] for k in TERMS)
