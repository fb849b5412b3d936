"""The MJX whole-body tracking environment (one instance; the trainer vmaps it).

Control at 50 Hz over ``Physics.substeps`` MJX steps. The policy's action is a joint
position offset: ctrl = default_pose + action_scale * action. The observation is a dict
of named terms (``study.schema``): proprioception and privileged state over the last
``history`` control steps, and the reference at ``future_frames`` frames of the clip
``future_dt`` apart, starting at the frame the robot should reach next (clamped at the
clip's last frame). The alignment maps each joint term into the source robot's layout
(Level 1 and 2 of the paper).

Termination (``metrics.Termination``, the paper's criterion by default) ends an episode
as failed; the time limit and the clip's end truncate it.

State is an explicit pytree (``EnvState``); ``reset``, ``step`` and the pieces a deployment
evaluation reuses (``reset_at``, ``start_at``, ``ctrl``, ``physics``, ``advance``) are pure.
Domain randomization (pair friction, link masses) lives in a per-environment copy of
the few model fields it changes, vmapped by the trainer; pushes are velocity kicks. Uniform
observation noise (``ObsNoise``) is added to the proprioception in ``step`` (training) only:
evaluation builds its observations with ``advance`` without a noise key.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from study import quat, schema as obs_mod
from study.rl import metrics, rewards
from study.robots.config import DT_CONTROL
from study.robots.model import Robot

ACTION_CLIP = 100.0  # a policy action is clipped to +-ACTION_CLIP before it sets joint targets


def pytree_dataclass(cls):
    """A frozen dataclass registered as a pytree, with ``.replace``."""
    cls = dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])
    cls.replace = lambda self, **kw: dataclasses.replace(self, **kw)
    return cls


def _pos_int(v, name):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"env.{name} must be a positive integer, got {v!r}")


NOISE_TERMS = ("projected_gravity", "base_ang_vel", "joint_pos", "joint_vel")


@dataclass(frozen=True)
class ObsNoise:
    """Uniform noise in +-width on the proprioception the policy observes, in training only (never
    in evaluation): the widths of the authors' released training config; all 0 turns it off."""

    projected_gravity: float = 0.05  # unit gravity in the root frame
    base_ang_vel: float = 0.2  # rad/s
    joint_pos: float = 0.01  # rad
    joint_vel: float = 0.5  # rad/s

    def __post_init__(self):
        for k in NOISE_TERMS:
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ValueError(f"env.obs_noise.{k} must be a number >= 0, got {v!r}")

    @property
    def on(self) -> bool:
        return any(getattr(self, k) > 0 for k in NOISE_TERMS)

    @classmethod
    def from_dict(cls, d: dict) -> "ObsNoise":
        unknown = set(d) - set(NOISE_TERMS)
        if unknown:
            raise ValueError(f"env.obs_noise: unknown field(s) {sorted(unknown)}; valid: {sorted(NOISE_TERMS)}")
        return cls(**d)


@dataclass(frozen=True)
class EnvConfig:
    """The tracking task. Defaults are the paper's released settings (10 steps of history,
    10 future reference frames 0.1 s apart, the paper's termination)."""

    history: int = 10  # control steps of proprioception the policy sees, the current one included
    future_frames: int = 10  # reference frames the policy sees, the next one first
    future_dt: float = 0.1  # s between them (a multiple of the 20 ms control period)
    episode_s: float = 10.0  # time limit (truncation)
    joint_noise: float = 0.05  # rad, reset noise on joint positions
    push_interval_s: tuple = (1.0, 3.0)
    push_vel: float = 0.5  # m/s, max horizontal kick
    friction_range: tuple = (0.4, 1.2)
    mass_scale_range: tuple = (0.9, 1.1)
    randomize: bool = True
    obs_noise: ObsNoise = field(default_factory=ObsNoise)  # training steps only (Env.step)
    rewards: rewards.RewardConfig = field(default_factory=rewards.RewardConfig)
    termination: metrics.Termination = field(default_factory=metrics.Termination)

    def __post_init__(self):
        _pos_int(self.history, "history")
        _pos_int(self.future_frames, "future_frames")
        if isinstance(self.future_dt, bool) or not isinstance(self.future_dt, (int, float)) or self.future_dt <= 0:
            raise ValueError(f"env.future_dt must be a positive number of seconds, got {self.future_dt!r}")
        k = self.future_dt / DT_CONTROL
        if abs(k - round(k)) > 1e-6:
            raise ValueError(f"env.future_dt = {self.future_dt} s is not a multiple of the control period "
                             f"{DT_CONTROL} s")
        if not self.episode_s > 0:
            raise ValueError(f"env.episode_s must be > 0, got {self.episode_s!r}")

    @property
    def future_stride(self) -> int:
        """Control steps between two future reference frames."""
        return int(round(self.future_dt / DT_CONTROL))

    @classmethod
    def from_dict(cls, d: dict) -> "EnvConfig":
        valid = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - valid
        if unknown:
            raise ValueError(f"env: unknown field(s) {sorted(unknown)}; valid: {sorted(valid)}")
        d = dict(d)
        if "rewards" in d and isinstance(d["rewards"], dict):
            d["rewards"] = rewards.RewardConfig.from_dict(d["rewards"])
        if "termination" in d and isinstance(d["termination"], (dict, str)):
            d["termination"] = metrics.Termination.from_dict(d["termination"])
        if "obs_noise" in d and isinstance(d["obs_noise"], dict):
            d["obs_noise"] = ObsNoise.from_dict(d["obs_noise"])
        for k in ("push_interval_s", "friction_range", "mass_scale_range"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


BANK_FIELDS = ("qpos", "qvel", "joint_pos", "joint_vel", "body_pos", "body_quat", "body_lin_vel", "body_ang_vel")


@pytree_dataclass
class Bank:
    """Reference clips for one robot, stored back to back: frame ``f`` of clip ``c`` is row
    ``offset[c] + f`` of every (R, ...) array (R = the clips' frames summed; no padding).

    Only what training reads: the start state of a reset (qpos, qvel) and the reference the
    rewards, the failure test and the observation compare with. Programs take the bank as an
    argument (data, not a constant folded into the compiled program), so their size and compile
    time do not grow with the corpus."""

    qpos: jax.Array  # (R, nq)
    qvel: jax.Array  # (R, nv)
    joint_pos: jax.Array  # (R, N) rad
    joint_vel: jax.Array  # (R, N) rad/s
    body_pos: jax.Array  # (R, B, 3) world, m
    body_quat: jax.Array  # (R, B, 4) world, wxyz
    body_lin_vel: jax.Array  # (R, B, 3) m/s
    body_ang_vel: jax.Array  # (R, B, 3) rad/s
    offset: jax.Array  # (C,) int32, first row of each clip
    length: jax.Array  # (C,) int32, frames of each clip

    def row(self, clip, frame):
        """The row of ``frame`` of ``clip`` (array-valued arguments broadcast)."""
        return self.offset[clip] + frame

    def clip_rows(self, clip) -> slice:
        """The rows of one clip (host-side: a Python slice of a numpy bank)."""
        o = int(self.offset[clip])
        return slice(o, o + int(self.length[clip]))

    @property
    def n_clips(self) -> int:
        return self.length.shape[0]


def make_bank(robot: Robot, motions) -> Bank:
    """Motion clips (study.motions.motion.Motion) back to back in a Bank; qvel rebuilt for resets."""
    if not motions:
        raise ValueError(f"{robot.name}: no reference motions to build the bank from")
    model = robot.mj_model
    cols = {k: [] for k in BANK_FIELDS}
    for m in motions:
        if m.robot != robot.name:
            raise ValueError(f"motion {m.name!r} is for robot {m.robot!r}, not {robot.name!r}")
        qpos = getattr(m, "qpos", None)
        if qpos is None:
            qpos = np.tile(robot.default_qpos, (m.joint_pos.shape[0], 1))
            qpos[:, :3] = m.root_pos
            qpos[:, 3:7] = m.root_quat
            qpos[:, robot.qpos_adr] = m.joint_pos
        qvel = np.zeros((qpos.shape[0], model.nv))
        for t in range(qpos.shape[0] - 1):
            mujoco.mj_differentiatePos(model, qvel[t], DT_CONTROL, qpos[t], qpos[t + 1])
        qvel[-1] = qvel[-2] if qpos.shape[0] > 1 else 0
        for k, v in (("qpos", qpos), ("qvel", qvel), ("joint_pos", m.joint_pos), ("joint_vel", m.joint_vel),
                     ("body_pos", m.body_pos), ("body_quat", m.body_quat), ("body_lin_vel", m.body_lin_vel),
                     ("body_ang_vel", m.body_ang_vel)):
            cols[k].append(np.asarray(v, np.float32))
    length = np.asarray([m.joint_pos.shape[0] for m in motions], np.int64)
    offset = np.concatenate([[0], np.cumsum(length)[:-1]])
    if length.sum() >= 2**31:
        raise ValueError(f"{robot.name}: {int(length.sum())} reference frames do not fit int32 row indices")
    arrays = {k: jnp.asarray(np.concatenate(v, 0), jnp.float32) for k, v in cols.items()}
    return Bank(**arrays, offset=jnp.asarray(offset, jnp.int32), length=jnp.asarray(length, jnp.int32))


@pytree_dataclass
class EnvState:
    data: Any  # mjx.Data
    clip: jax.Array  # () int32
    frame: jax.Array  # () int32, index of the reference frame the robot should match now
    t: jax.Array  # () int32, control steps since reset
    last_action: jax.Array  # (N,)
    hist: dict  # history term -> (H, size), oldest first
    ref: dict  # reference term -> (F, size), the next frame first
    push_timer: jax.Array  # () int32
    key: jax.Array
    friction: jax.Array  # () pair friction scale
    mass_scale: jax.Array  # (nbody,)


@dataclass(frozen=True)
class Env:
    """Static description of the task for one robot; its methods are pure and jit-able."""

    robot: Robot
    cfg: EnvConfig
    model: Any  # mjx.Model
    # (P, N) map from this robot's action units to the units of the policy's own output (a transfer
    # cell's source, through the alignment: align.Alignment.Phi_action); the action-rate penalty is
    # taken there, so an adapted policy pays for the changes it pretrained under. None: the identity.
    rate_map: Any = None

    # ------------------------------------------------------------------ sizes
    @property
    def n(self) -> int:
        return self.robot.num_joints

    @property
    def n_bodies(self) -> int:
        return len(self.robot.tracked_bodies)

    def term_sizes(self) -> dict:
        return obs_mod.term_sizes(self.n, self.n_bodies)

    @property
    def steps(self) -> int:
        """History length H (control steps of proprioception and privileged state)."""
        return self.cfg.history

    @property
    def future(self) -> int:
        """Reference frames F in each observation."""
        return self.cfg.future_frames

    @property
    def max_episode_steps(self) -> int:
        return int(round(self.cfg.episode_s / DT_CONTROL))

    # ------------------------------------------------------------------ physics
    def _model_for(self, state: EnvState):
        m = self.model
        return m.replace(pair_friction=m.pair_friction.at[:, :2].multiply(state.friction),
                         body_mass=m.body_mass * state.mass_scale,
                         body_inertia=m.body_inertia * state.mass_scale[:, None])

    def ctrl(self, action):
        """Joint-position targets (rad) of a policy action (N,) in the robot's action units."""
        r = self.robot
        action = jnp.clip(action, -ACTION_CLIP, ACTION_CLIP)
        return jnp.asarray(r.default_joint_pos, jnp.float32) + jnp.asarray(r.action_scale, jnp.float32) * action

    def physics(self, state: EnvState, ctrl):
        """One control period: ``substeps`` MJX steps with ``ctrl`` held (randomized model if enabled)."""
        model = self._model_for(state) if self.cfg.randomize else self.model
        data = state.data.replace(ctrl=ctrl)

        def sub(d, _):
            return mjx.step(model, d), None

        data, _ = jax.lax.scan(sub, data, None, length=self.robot.physics.substeps)
        return data

    # ------------------------------------------------------------------ observations
    def bodies(self, data):
        """World pose and velocity of the tracked bodies: body_pos (B, 3), body_quat (B, 4), body_lin_vel,
        body_ang_vel (B, 3)."""
        ids = jnp.asarray(self.robot.tracked_body_ids)
        # cvel is (rot, lin) at the subtree com, in world orientation; convert to body-origin velocity.
        cvel = data.cvel[ids]
        offset = data.xpos[ids] - data.subtree_com[jnp.asarray(self.robot.mj_model.body_rootid)[ids]]
        ang = cvel[:, :3]
        lin = cvel[:, 3:] + jnp.cross(ang, offset)
        return {"body_pos": data.xpos[ids], "body_quat": data.xquat[ids], "body_lin_vel": lin, "body_ang_vel": ang}

    def ref_at(self, bank: Bank, clip, frame):
        """The reference at one frame (for rewards and the failure test)."""
        i = bank.row(clip, frame)
        return {k: getattr(bank, k)[i] for k in
                ("joint_pos", "joint_vel", "body_pos", "body_quat", "body_lin_vel", "body_ang_vel", "qpos")}

    def future_frames(self, bank: Bank, clip, frame):
        """(F,) frames the observation shows at ``frame``: frame + 1 + k * stride, clamped at the clip's end."""
        k = jnp.arange(self.future, dtype=jnp.int32)
        return jnp.minimum(frame + 1 + k * self.cfg.future_stride, bank.length[clip] - 1)

    def _foot_contact(self, data):
        r = self.robot.physics.sphere_radius
        z = data.geom_xpos[jnp.asarray(self._sphere_ids), 2].reshape(2, 4)
        return (z.min(-1) < r + 0.005).astype(jnp.float32)

    @property
    def _sphere_ids(self):
        m = self.robot.mj_model
        return [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{s}_foot_contact{i}")
                for s in ("left", "right") for i in range(4)]

    def observe_now(self, data, bank: Bank, clip, frame, last_action, noise_key=None):
        """The current step's history terms {term: (size,)} and reference terms {term: (F, size)};
        with ``noise_key``, ``cfg.obs_noise`` is added to the proprioception (training)."""
        r = self.robot
        q_root = data.qpos[3:7]
        a = r.anchor_index
        bodies = self.bodies(data)
        anchor_p, anchor_q = bodies["body_pos"][a], bodies["body_quat"][a]
        idx = self.future_frames(bank, clip, frame)  # (F,)
        default = jnp.asarray(r.default_joint_pos, jnp.float32)
        rows = bank.row(clip, idx)  # (F,)
        ref_anchor_p, ref_anchor_q = bank.body_pos[rows, a], bank.body_quat[rows, a]  # (F, 3), (F, 4)
        rel_q = quat.mul(jnp.broadcast_to(quat.conj(anchor_q), ref_anchor_q.shape), ref_anchor_q)
        nxt = rows[0]
        body_rel = quat.rotate_inv(anchor_q[None], bodies["body_pos"] - anchor_p)
        ref_rel, _ = rewards.relative_ref_bodies(bank.body_pos[nxt], bank.body_quat[nxt],
                                                 bank.body_pos[nxt, a], bank.body_quat[nxt, a],
                                                 anchor_p, anchor_q)
        err = quat.rotate_inv(anchor_q[None], ref_rel - bodies["body_pos"])
        hist = {
            "base_ang_vel": data.qvel[3:6],
            "projected_gravity": quat.projected_gravity(q_root),
            "joint_pos": data.qpos[jnp.asarray(r.qpos_adr)] - default,
            "joint_vel": data.qvel[jnp.asarray(r.qvel_adr)],
            "last_action": last_action,
            "base_lin_vel": quat.rotate_inv(q_root, data.qvel[0:3]),
            "body_pos": body_rel.reshape(-1),
            "body_pos_err": err.reshape(-1),
            "foot_contact": self._foot_contact(data),
        }
        noise = self.cfg.obs_noise
        if noise_key is not None and noise.on:
            for k_term, term in zip(jax.random.split(noise_key, len(NOISE_TERMS)), NOISE_TERMS):
                w = getattr(noise, term)
                hist[term] = hist[term] + jax.random.uniform(k_term, hist[term].shape, minval=-w, maxval=w)
        ref = {
            "ref_joint_pos": bank.joint_pos[rows] - default,
            "ref_joint_vel": bank.joint_vel[rows],
            "ref_anchor_ori": quat.tan_norm(rel_q),
            "ref_anchor_pos": quat.rotate_inv(jnp.broadcast_to(anchor_q, ref_anchor_q.shape), ref_anchor_p - anchor_p),
        }
        return hist, ref

    def observe(self, state: EnvState) -> dict:
        """The policy's observation: {term: (H, size)} history terms and {term: (F, size)} reference terms."""
        return {**state.hist, **state.ref}

    def _next_frame(self, bank, clip, frame):
        return jnp.minimum(frame + 1, bank.length[clip] - 1)

    # ------------------------------------------------------------------ API
    def reset(self, bank: Bank, key, clip_probs) -> EnvState:
        """A fresh episode at a random clip (drawn from clip_probs) and phase."""
        k_clip, k_frame, k_rest = jax.random.split(key, 3)
        clip = jax.random.choice(k_clip, clip_probs.shape[0], p=clip_probs)
        frame = jax.random.randint(k_frame, (), 0, jnp.maximum(bank.length[clip] - 1, 1))
        return self.reset_at(bank, clip, frame, k_rest)

    def reset_at(self, bank: Bank, clip, frame, key) -> EnvState:
        """A fresh episode at a given clip and frame (evaluation starts every clip at its first frame).

        The state ``reset`` builds when it draws this clip and phase: the same joint noise
        (``cfg.joint_noise``; 0 starts exactly at the reference frame), push timer and
        friction / mass draws from ``key``.
        """
        k_noise, k_rest = jax.random.split(key)
        r = self.robot
        clip = jnp.asarray(clip, jnp.int32)
        frame = jnp.clip(jnp.asarray(frame, jnp.int32), 0, bank.length[clip] - 1)
        qpos = bank.qpos[bank.row(clip, frame)]
        qpos = qpos.at[jnp.asarray(r.qpos_adr)].add(
            jax.random.uniform(k_noise, (self.n,), minval=-self.cfg.joint_noise, maxval=self.cfg.joint_noise))
        lo, hi = jnp.asarray(r.joint_limits[:, 0]), jnp.asarray(r.joint_limits[:, 1])
        qpos = qpos.at[jnp.asarray(r.qpos_adr)].set(jnp.clip(qpos[jnp.asarray(r.qpos_adr)], lo, hi))
        data = mjx.make_data(self.model).replace(qpos=qpos, qvel=bank.qvel[bank.row(clip, frame)])
        # Kinematics and com velocities are all the observation needs; the next mjx.step
        # runs the full forward pass (collision, constraints) itself.
        data = mjx.com_vel(self.model, mjx.com_pos(self.model, mjx.kinematics(self.model, data)))
        return self.start_at(bank, clip, frame, data, k_rest)

    def start_at(self, bank: Bank, clip, frame, data, key) -> EnvState:
        """An episode that starts from ``data`` (kinematics done) at ``frame`` of ``clip``: zero last
        action, the history filled with the first observation, push timer and randomization from ``key``."""
        k_push, k_fric, k_mass, k_next = jax.random.split(key, 4)
        clip = jnp.asarray(clip, jnp.int32)
        frame = jnp.asarray(frame, jnp.int32)
        last_action = jnp.zeros((self.n,), jnp.float32)
        now, ref = self.observe_now(data, bank, clip, frame, last_action)
        hist = {k: jnp.broadcast_to(v, (self.steps,) + v.shape) for k, v in now.items()}
        nb = self.robot.mj_model.nbody
        lo_m, hi_m = self.cfg.mass_scale_range
        lo_f, hi_f = self.cfg.friction_range
        return EnvState(
            data=data, clip=clip, frame=frame, t=jnp.zeros((), jnp.int32), last_action=last_action, hist=hist,
            ref=ref, push_timer=self._push_time(k_push), key=k_next,
            friction=jax.random.uniform(k_fric, (), minval=lo_f, maxval=hi_f),
            mass_scale=jax.random.uniform(k_mass, (nb,), minval=lo_m, maxval=hi_m).at[0].set(1.0),
        )

    def _push_time(self, key):
        lo, hi = self.cfg.push_interval_s
        return jax.random.randint(key, (), int(lo / DT_CONTROL), int(hi / DT_CONTROL) + 1)

    def advance(self, bank: Bank, state: EnvState, data, action, noise_key=None):
        """Everything of a step after the physics but rewards, pushes and the reset: the frame
        advances, the failure test runs on the reference of the new frame, and the observation
        history moves on (with observation noise where ``noise_key`` is given: training). Returns
        (state, info) with info's ref, bodies, failed, nonfinite, clip_end."""
        frame = self._next_frame(bank, state.clip, state.frame)
        ref = self.ref_at(bank, state.clip, frame)
        bodies = self.bodies(data)
        failed = self.failure(ref, bodies)
        nonfinite = ~jnp.all(jnp.isfinite(data.qpos)) | ~jnp.all(jnp.isfinite(data.qvel))
        now, ref_obs = self.observe_now(data, bank, state.clip, frame, action, noise_key)
        hist = {k: jnp.concatenate([state.hist[k][1:], now[k][None]], 0) for k in now}
        new = state.replace(data=data, frame=frame, t=state.t + 1, last_action=action, hist=hist, ref=ref_obs)
        info = {"ref": ref, "bodies": bodies, "failed": failed, "nonfinite": nonfinite,
                "clip_end": frame >= bank.length[state.clip] - 1}
        return new, info

    def step(self, bank: Bank, state: EnvState, action, clip_probs, rate_map=None, reset: bool = True):
        """One 50 Hz step. action (N,) in the robot's own joint order and action units.

        ``rate_map`` (P, N): the action-rate penalty's map as data (a transfer group's members may
        differ in it); None: ``self.rate_map``. Returns (state, reward, done, truncated, info); an
        ended episode is reset in place (its final observation is in info['final_obs'] for
        bootstrapping). ``reset=False`` leaves that to the caller: the state comes back as stepped and
        info['reset_key'] is the key the reset takes (``reset_done`` resets a batch's ended episodes
        with it, to the same numbers, computing fresh episodes for those envs only).
        """
        r = self.robot
        key, k_push, k_reset, k_noise = jax.random.split(state.key, 4)
        action = jnp.clip(action, -ACTION_CLIP, ACTION_CLIP)
        # Push: a random horizontal velocity kick when the timer runs out.
        push = state.push_timer <= 0
        kick = jax.random.uniform(k_push, (2,), minval=-self.cfg.push_vel, maxval=self.cfg.push_vel)
        qvel = state.data.qvel.at[0:2].add(jnp.where(push & self.cfg.randomize, kick, 0.0))
        data = self.physics(state.replace(data=state.data.replace(qvel=qvel)), self.ctrl(action))
        stepped, info = self.advance(bank, state, data, action, k_noise)
        joint_abs = data.qpos[jnp.asarray(r.qpos_adr)]
        terms = rewards.compute(self.cfg.rewards, ref=info["ref"], robot_bodies=info["bodies"],
                                anchor_index=r.anchor_index, joint_pos=joint_abs,
                                ref_joint_pos=info["ref"]["joint_pos"], action=self.policy_units(action, rate_map),
                                last_action=self.policy_units(state.last_action, rate_map), joint_pos_abs=joint_abs,
                                limits=jnp.asarray(r.joint_limits, jnp.float32))
        reward = rewards.total(self.cfg.rewards, terms)
        timeout = (stepped.t >= self.max_episode_steps) | info["clip_end"]
        terminated = info["failed"] | info["nonfinite"]
        done = terminated | timeout
        truncated = timeout & ~terminated
        reward = jnp.where(info["nonfinite"], 0.0, reward)
        stepped = stepped.replace(key=key, push_timer=jnp.where(push, self._push_time(k_push), state.push_timer - 1))
        out = {"terms": terms, "final_obs": self.observe(stepped), "clip": state.clip, "failed": terminated,
               "episode_length": stepped.t}
        if not reset:
            return stepped, reward, done, truncated, {**out, "reset_key": k_reset}
        fresh = self.reset(bank, k_reset, clip_probs)
        new_state = jax.tree.map(lambda f, s: jnp.where(done, f, s), fresh, stepped)
        return new_state, reward, done, truncated, out

    def reset_done(self, bank: Bank, state: EnvState, done, keys, clip_probs, chunk: int) -> EnvState:
        """Reset a batch's ended episodes in place: ``state`` (E, ...) as ``step(reset=False)`` left it,
        ``done`` (E,), ``keys`` (E,) its info['reset_key']. Each ended env gets ``reset(bank, key)``, the
        episode ``step``'s in-place reset draws, but only ended envs compute one: ``chunk`` of them at a
        time (static), in a loop that runs ceil(ended / chunk) times (once in most steps: a few of 4096
        episodes end in a step), where ``step`` builds E fresh episodes every step and keeps the ended."""
        E = done.shape[0]
        rank = jnp.cumsum(done.astype(jnp.int32)) - 1  # (E,) the order of each ended env among them
        n_done = rank[-1] + 1
        fresh_of = jax.vmap(lambda k: self.reset(bank, k, clip_probs))

        def body(carry):
            st, c = carry
            mine = done & (rank >= c * chunk) & (rank < (c + 1) * chunk)
            idx = jnp.nonzero(mine, size=chunk, fill_value=E)[0]  # (chunk,), E past the last: dropped
            fresh = fresh_of(keys[jnp.minimum(idx, E - 1)])
            st = jax.tree.map(lambda s, f: s.at[idx].set(f, mode="drop"), st, fresh)
            return st, c + 1

        state, _ = jax.lax.while_loop(lambda carry: carry[1] * chunk < n_done, body, (state, jnp.zeros((), jnp.int32)))
        return state

    def policy_units(self, action, rate_map=None):
        """An action (N,) in this robot's units -> the policy's output units (the action-rate penalty's);
        ``rate_map`` overrides ``self.rate_map``."""
        m = self.rate_map if rate_map is None else rate_map
        return action if m is None else m @ action

    def failure(self, ref, bodies, term: metrics.Termination | None = None):
        """The termination criterion (``term``, default ``cfg.termination``; study.rl.metrics; strict '>')."""
        root = 0  # BODY_KEYS[0] is the pelvis / floating base
        return metrics.failure(ref["body_pos"][root], bodies["body_pos"][root], ref["body_quat"][root],
                               bodies["body_quat"][root], ref["body_pos"][:, 2], bodies["body_pos"][:, 2],
                               self.cfg.termination if term is None else term)


def make_env(robot: Robot, cfg: EnvConfig | None = None, rate_map=None) -> Env:
    """The task on ``robot``; ``rate_map`` (P, N): see ``Env.rate_map``."""
    cfg = cfg or EnvConfig()
    rate_map = None if rate_map is None else jnp.asarray(rate_map, jnp.float32)
    return Env(robot=robot, cfg=cfg, model=mjx.put_model(robot.mj_model), rate_map=rate_map)
