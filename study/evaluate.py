"""Deployment evaluation of a trained policy on the held-out sets, and rollout videos.

``evaluate_policy`` loads a policy checkpoint (``policy_<k>.npz`` of ``train.train_group``),
rebuilds its program with ``train.make_train`` on the target robot's held-out motions
(``motion.corpus(robot, split="static" | "lafan")``: real clips for G1/H1, else the
retargeted cache, else the synthetic held-out corpus), cuts them into fixed windows
(``motion.windows``) and rolls out the deterministic policy from each window's first
frame, one window per environment, with domain randomization, pushes and reset noise
off. An episode ends at the window's last frame or when the paper's failure criterion
(``Env.failure`` = ``metrics.failure``) fires; per window ``metrics.rollout_metrics``,
per set ``metrics.aggregate``.

Two simulators step the same built model (``Robot.mj_model``) with the same substeps:

- ``backend="mjx"``: batched MJX (``Env._physics``), one jitted chunk of control steps;
  episodes start with ``Env.reset_at(bank, clip, 0, key)``;
- ``backend="mujoco"``: plain MuJoCo ``mj_step`` on the CPU (the paper's sim-to-sim check),
  one ``MjData`` per window, started at the same pose (``mj_forward`` for its kinematics).

Both build observations with the environment's own jitted code (``Env._obs_now`` on an
``mjx.Data`` that carries the MuJoCo fields the observation reads: qpos, qvel, xpos,
xquat, cvel, subtree_com, geom_xpos, as they stand after the last substep, exactly as
in MJX), so they differ only in the physics. A control step mirrors ``Env.step`` after
the physics (frame advance, failure test, observation history) without rewards, pushes
or the automatic reset. A diverged MuJoCo simulation (its bad-qpos/qvel/qacc warning)
or a non-finite MJX state ends the window as failed ("nonfinite").

Recorded per control step t (frame t + 1 of the window): the root (body 0 of the tracked
bodies) position and quaternion, the world positions of the tracked bodies, and the
joint-position target sent to the actuators (rad). The window's first frame is the
reference itself (the robot starts there), so metrics run over frames 1..L-1.

``render_video`` writes a GIF or MP4 of one rollout beside its reference (two tiles, one
camera that follows the reference). CLI: ``study eval`` and ``study video``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from study import logs, checkpoint, metrics, motion as motion_mod, paths, peft, train
from study.env import EnvState
from study.robots import DT_CONTROL

SETS = ("static", "lafan")
BACKENDS = ("mjx", "mujoco")
EVAL_COLUMNS = ("set", "n_clips", "success_rate", "tracked_frac", "mpjpe_mm", "base_pos_err_cm", "base_ori_err_deg",
                "smoothness_mm_per_frame")
CHUNK = 50  # control steps per compiled MJX chunk (1 s)
DEFAULT_MAX_ENVS = 1024  # windows rolled out at once when num_envs is not given
_WARN_BAD = tuple(int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                     mujoco.mjtWarning.mjWARN_BADQACC))
_DATA_FIELDS = ("qpos", "qvel", "xpos", "xquat", "cvel", "subtree_com", "geom_xpos")  # what observations read

log = logs.module_logger("study.evaluate", "eval")


# ============================================================================ held-out windows


def source_kind(robot, m: motion_mod.Motion, motions_dir=None) -> str:
    """Where a corpus clip came from: ``real``, ``retargeted`` (cache) or ``synthetic``."""
    if m.source.startswith("synthetic:"):
        return "synthetic"
    root = paths.motions_dir(motions_dir)
    src = Path(m.source)
    if robot.name in motion_mod.REAL_CLIP_ROBOTS and root is not None and src.is_file() \
            and src.resolve().is_relative_to(root.resolve()) and not motion_mod.is_study_npz(src):
        return "real"
    return "retargeted"


@dataclass(frozen=True)
class EvalSet:
    """The windows of one held-out set."""

    name: str
    windows: tuple  # Motion windows (each at least 2 frames)
    source: str  # real | retargeted | synthetic (joined with '+' if mixed)
    n_motions: int  # clips the windows were cut from


def make_set(robot, name: str, motions, window_s: float = 10.0, max_clips: int | None = None,
             motions_dir=None) -> EvalSet:
    """Cut clips into fixed windows of ``window_s`` (motion.windows); keep at most ``max_clips``
    windows, evenly spaced over the set so that they come from as many clips as possible."""
    motions = list(motions)
    if not motions:
        raise ValueError(f"held-out set {name!r} of {robot.name}: no motions")
    wins = [w for m in motions for w in motion_mod.windows(m, window_s) if w.num_frames >= 2]
    if not wins:
        raise ValueError(f"held-out set {name!r} of {robot.name}: every clip is shorter than 2 frames")
    if max_clips is not None:
        if max_clips < 1:
            raise ValueError(f"max_clips must be >= 1, got {max_clips}")
        if len(wins) > max_clips:
            idx = np.unique(np.linspace(0, len(wins) - 1, max_clips).round().astype(int))
            wins = [wins[i] for i in idx]
    kinds = sorted({source_kind(robot, m, motions_dir) for m in motions})
    return EvalSet(name=name, windows=tuple(wins), source="+".join(kinds), n_motions=len(motions))


def heldout_sets(robot, sets=SETS, window_s: float = 10.0, max_clips: int | None = None, motions_dir=None,
                 motions: dict | None = None) -> list[EvalSet]:
    """The evaluation sets of a robot: ``motion.corpus(robot, split=set)`` cut into windows.

    ``motions`` (set name -> list of Motion) replaces the corpus for the sets it names.
    """
    out = []
    for s in sets:
        if motions is not None and s in motions:
            clips = list(motions[s])
        else:
            if s not in motion_mod.SPLITS:
                raise ValueError(f"unknown set {s!r}; valid: {', '.join(motion_mod.SPLITS)}")
            clips = motion_mod.corpus(robot, split=s, motions_dir=motions_dir)
        es = make_set(robot, s, clips, window_s, max_clips, motions_dir)
        log.info("%s/%s: %d %s clip(s) -> %d window(s) of <= %.1f s", robot.name, s, es.n_motions, es.source,
                 len(es.windows), window_s)
        out.append(es)
    return out


# ============================================================================ the policy


def _cell_for_eval(config: dict, tree: dict, tmp: Path) -> train.Cell:
    """The training cell with randomization, pushes and reset noise off.

    A transfer cell's ``make_train`` reads its source checkpoint (for ``init`` only, which
    evaluation never calls); the policy file holds every weight ``act`` uses, so a stand-in
    source checkpoint with the policy's base network is written to ``tmp`` instead: the
    evaluation does not depend on the source file still being there.
    """
    cfg = {k: v for k, v in config.items() if k != "robot"}
    cell = train.Cell.from_dict(cfg)
    env = dataclasses.replace(cell.env, randomize=False, joint_noise=0.0)
    kw: dict[str, Any] = {"env": env}
    if cell.method != "scratch":
        stand_in = tmp / "source_policy.npz"
        checkpoint.save(stand_in, {"net": tree["net"], "log_std": tree["log_std"], "norm": tree["norm"]},
                        {"target": cell.source, "backbone": cell.backbone}, 0)
        kw["source_ckpt"] = str(stand_in)
    return dataclasses.replace(cell, **kw)


class Evaluator:
    """A policy rebuilt on a bank of evaluation windows, with the compiled rollout functions.

    ``clip_ids`` index ``windows`` (the bank). Compiled functions are kept, so several
    rollouts of one Evaluator compile once per backend and batch size.
    """

    def __init__(self, policy_path, windows, robot: str | None = None):
        self.path = Path(policy_path)
        tree, config, iteration, extra = checkpoint.load(self.path)
        for k in ("net", "delta", "masks", "log_std", "norm"):
            if k not in tree:
                raise ValueError(f"{self.path}: not a policy checkpoint (no {k!r}; write it with train.train_group)")
        if "target" not in config:
            raise ValueError(f"{self.path}: checkpoint config has no cell (target robot unknown)")
        trained_for = config.get("robot", config["target"])
        if robot is not None and robot != trained_for:
            raise ValueError(f"{self.path}: the policy was trained for robot {trained_for!r}, not {robot!r}; "
                             f"evaluate it with --robot {trained_for}")
        self.robot_name = trained_for
        self.config, self.iteration, self.extra = config, iteration, extra
        self.windows = tuple(windows)
        with tempfile.TemporaryDirectory(prefix="study-eval-") as tmp:
            self.cell = _cell_for_eval(config, tree, Path(tmp))
            self.program = train.make_train(self.cell, motions=list(self.windows))
        pspec = self.cell.peft_spec
        net, delta = jax.tree.map(jnp.asarray, tree["net"]), jax.tree.map(jnp.asarray, tree["delta"])
        tr, fr = peft.split(pspec, net, delta)
        trainable = {"net": tr, "log_std": jnp.asarray(tree["log_std"])}
        self.params = (trainable, fr, jax.tree.map(jnp.asarray, tree["norm"]), jax.tree.map(jnp.asarray, tree["masks"]))
        self.env = self.program.env
        self.robot = self.env.robot
        self.bank = self.program.bank
        self.bank_np = jax.tree.map(np.asarray, self.bank)
        self.chunk = max(1, min(CHUNK, int(self.bank_np.length.max()) - 1))  # steps per compiled MJX chunk
        self._build()

    # ------------------------------------------------------------------ compiled pieces
    def _build(self):
        env, act, r = self.env, self.program.act, self.robot
        default = jnp.asarray(r.default_joint_pos, jnp.float32)
        scale = jnp.asarray(r.action_scale, jnp.float32)

        def policy(params, hist):
            trainable, frozen, norm, masks = params
            a = jnp.clip(act(trainable, frozen, norm, masks, hist, None), -100.0, 100.0)  # as Env.step
            return a, default + scale * a

        def post(bank, state, data, action, target):
            """Env.step after the physics: frame, failure, observation history (no reward, push, reset)."""
            frame = env._next_frame(bank, state.clip, state.frame)
            ref = env._ref(bank, state.clip, frame)
            bodies = env._bodies(data)
            failed = env.failure(ref, bodies)
            nonfinite = ~jnp.all(jnp.isfinite(data.qpos)) | ~jnp.all(jnp.isfinite(data.qvel))
            next_ref = env._ref(bank, state.clip, env._next_frame(bank, state.clip, frame))
            now = env._obs_now(data, next_ref, action)
            hist = {k: jnp.concatenate([state.hist[k][1:], now[k][None]], 0) for k in now}
            new = state.replace(data=data, frame=frame, t=state.t + 1, last_action=action, hist=hist)
            rec = {"root_pos": bodies["body_pos"][0], "root_quat": bodies["body_quat"][0],
                   "body_pos": bodies["body_pos"], "target": target, "qpos": data.qpos, "failed": failed,
                   "nonfinite": nonfinite}
            return new, rec

        def advance(bank, state, data, action, target, alive, stop_on_failure):
            """One batched step's bookkeeping: records are valid where the env was alive before it."""
            new, rec = jax.vmap(post, in_axes=(None, 0, 0, 0, 0))(bank, state, data, action, target)
            end = new.frame >= bank.length[new.clip] - 1
            stop = rec["nonfinite"] | (rec["failed"] if stop_on_failure else False)
            keep = lambda n, o: jnp.where(alive.reshape((-1,) + (1,) * (n.ndim - 1)), n, o)  # noqa: E731
            state = jax.tree.map(keep, new, state)
            rec["valid"] = alive
            return state, alive & ~stop & ~end, rec

        def mujoco_init(bank, template, fields, clips):
            """The state reset_at builds, from MuJoCo's kinematics of the start pose (mj_forward).

            ``template``: one mjx.make_data (what reset_at starts from); ``fields`` (E, ...).
            """
            def one(fields, clip):
                data = template.replace(**{k: v.astype(getattr(template, k).dtype) for k, v in fields.items()})
                frame = jnp.zeros((), jnp.int32)
                last_action = jnp.zeros((env.n,), jnp.float32)
                now = env._obs_now(data, env._ref(bank, clip, env._next_frame(bank, clip, frame)), last_action)
                hist = {k: jnp.broadcast_to(v, (env.steps,) + v.shape) for k, v in now.items()}
                return EnvState(data=data, clip=clip, frame=frame, t=jnp.zeros((), jnp.int32),
                                last_action=last_action, hist=hist, push_timer=jnp.zeros((), jnp.int32),
                                key=jax.random.key(0), friction=jnp.ones(()),
                                mass_scale=jnp.ones((r.mj_model.nbody,)))

            return jax.vmap(one)(fields, clips)

        def reset(bank, clips):
            keys = jax.random.split(jax.random.key(0), clips.shape[0])
            return jax.vmap(env.reset_at, in_axes=(None, 0, None, 0))(bank, clips, 0, keys)

        def mjx_chunk(params, bank, state, alive, stop_on_failure):
            def one(carry, _):
                state, alive = carry
                a, target = jax.vmap(policy, in_axes=(None, 0))(params, state.hist)
                data = jax.vmap(env._physics)(state, target)
                state, alive, rec = advance(bank, state, data, a, target, alive, stop_on_failure)
                return (state, alive), rec

            (state, alive), recs = jax.lax.scan(one, (state, alive), None, length=self.chunk)
            return state, alive, recs

        def mujoco_post(bank, state, fields, action, target, alive, stop_on_failure):
            data = jax.vmap(lambda d, f: d.replace(**{k: v.astype(getattr(d, k).dtype) for k, v in f.items()}))(
                state.data, fields)
            return advance(bank, state, data, action, target, alive, stop_on_failure)

        self._reset = jax.jit(reset)
        self._mujoco_init = jax.jit(mujoco_init)
        self._policy = jax.jit(jax.vmap(policy, in_axes=(None, 0)))
        self._mjx_chunk = jax.jit(mjx_chunk, static_argnums=4)
        self._mujoco_post = jax.jit(mujoco_post, static_argnums=6)

    # ------------------------------------------------------------------ rollouts
    def rollout(self, clip_ids, backend: str = "mjx", num_envs: int | None = None,
                stop_on_failure: bool = True) -> list[dict]:
        """Roll out the deterministic policy on the given windows; one trajectory dict per window.

        Each dict: ``clip`` (bank index), ``name``, ``steps`` (control steps run), numpy arrays
        over those steps ``root_pos (T,3)``, ``root_quat (T,4)``, ``body_pos (T,B,3)``,
        ``target (T,N)`` (joint-position targets, rad), ``qpos (T,nq)``, ``failed (T,)``,
        ``nonfinite (T,)``, plus ``qpos0`` (the start state) and the reference over the same
        frames: ``ref_root_pos``, ``ref_root_quat``, ``ref_body_pos``.
        """
        if backend not in BACKENDS:
            raise ValueError(f"backend {backend!r}; valid: {', '.join(BACKENDS)}")
        clip_ids = [int(c) for c in clip_ids]
        if not clip_ids:
            return []
        E = int(num_envs) if num_envs else min(len(clip_ids), DEFAULT_MAX_ENVS)
        if E < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        out = []
        for start in range(0, len(clip_ids), E):
            batch = clip_ids[start:start + E]
            out += self._rollout_batch(batch, E, backend, stop_on_failure)
        return out

    def _rollout_batch(self, batch, E, backend, stop_on_failure):
        n = len(batch)
        clips = np.asarray(batch + [batch[-1]] * (E - n), np.int32)  # pad to a fixed batch (one compile)
        lengths = self.bank_np.length[clips]
        alive = np.arange(E) < n
        max_steps = int(lengths[:n].max()) - 1
        if backend == "mjx":
            state = self._reset(self.bank, jnp.asarray(clips))
            qpos0 = np.asarray(state.data.qpos)
            recs = self._run_mjx(state, alive, max_steps, stop_on_failure)
        else:
            qpos0, recs = self._run_mujoco(clips, alive, max_steps, stop_on_failure)
        trajs = []
        for e in range(n):
            k = int(recs["valid"][:, e].sum())
            c = int(clips[e])
            tr = {key: recs[key][:k, e] for key in ("root_pos", "root_quat", "body_pos", "target", "qpos", "failed",
                                                     "nonfinite")}
            tr.update(clip=c, name=self.windows[c].name, steps=k, qpos0=qpos0[e],
                      ref_body_pos=self.bank_np.body_pos[c, 1:k + 1], ref_root_pos=self.bank_np.body_pos[c, 1:k + 1, 0],
                      ref_root_quat=self.bank_np.body_quat[c, 1:k + 1, 0])
            trajs.append(tr)
        return trajs

    def _run_mjx(self, state, alive, max_steps, stop_on_failure):
        alive = jnp.asarray(alive)
        chunks, done_steps = [], 0
        while done_steps < max_steps and bool(alive.any()):
            state, alive, recs = self._mjx_chunk(self.params, self.bank, state, alive, stop_on_failure)
            chunks.append(jax.device_get(recs))
            done_steps += self.chunk
        recs = {k: np.concatenate([c[k] for c in chunks], 0) for k in chunks[0]}
        return recs

    def _start_pose(self, clips):
        """qpos, qvel at each window's first frame, as Env.reset_at sets them (joint noise 0)."""
        r = self.robot
        qpos = self.bank_np.qpos[clips, 0].copy()
        qpos[:, r.qpos_adr] = np.clip(qpos[:, r.qpos_adr], r.joint_limits[:, 0].astype(np.float32),
                                      r.joint_limits[:, 1].astype(np.float32))
        return qpos, self.bank_np.qvel[clips, 0]

    def _run_mujoco(self, clips, alive, max_steps, stop_on_failure):
        model = self.robot.mj_model
        substeps = self.robot.physics.substeps
        E = alive.shape[0]
        q0, v0 = self._start_pose(clips)
        datas = []
        for e in range(E):
            d = mujoco.MjData(model)
            d.qpos[:], d.qvel[:] = q0[e], v0[e]
            mujoco.mj_forward(model, d)
            datas.append(d)
        fields = {k: np.stack([np.array(getattr(d, k), np.float32) for d in datas]) for k in _DATA_FIELDS}
        state = self._mujoco_init(self.bank, mjx.make_data(self.env.model), fields, jnp.asarray(clips))
        alive = np.asarray(alive)
        steps = []
        for _ in range(max_steps):
            if not alive.any():
                break
            action, target = self._policy(self.params, state.hist)
            target_np = np.asarray(target, np.float64)
            bad = np.zeros(E, bool)
            for e in np.flatnonzero(alive):
                d = datas[e]
                before = sum(d.warning[w].number for w in _WARN_BAD)
                d.ctrl[:] = target_np[e]
                for _s in range(substeps):
                    mujoco.mj_step(model, d)
                # MuJoCo resets a diverged simulation to qpos0 with a warning: treat as non-finite.
                bad[e] = sum(d.warning[w].number for w in _WARN_BAD) > before
                for k in _DATA_FIELDS:
                    fields[k][e] = np.nan if bad[e] else getattr(d, k)
            state, new_alive, rec = self._mujoco_post(self.bank, state, fields, action, target, jnp.asarray(alive),
                                                      stop_on_failure)
            rec = jax.device_get(rec)
            rec["nonfinite"] = rec["nonfinite"] | bad
            alive = np.asarray(new_alive) & ~bad
            steps.append(rec)
        return q0, {k: np.stack([s[k] for s in steps], 0) for k in steps[0]}

    # ------------------------------------------------------------------ metrics
    def window_metrics(self, tr: dict) -> dict:
        """metrics.rollout_metrics of one trajectory (up to a non-finite state, which counts as failed)."""
        bad = np.flatnonzero(tr["nonfinite"])
        k = int(bad[0]) if bad.size else tr["steps"]
        expected = int(self.bank_np.length[tr["clip"]]) - 1
        if k == 0:
            m = {"success": False, "failure_frame": 0, "failure_reason": "nonfinite", "n_frames": 0,
                 "n_eval_frames": 0, **{key: math.nan for key in metrics.METRIC_KEYS[1:]}}
        else:
            m = metrics.rollout_metrics(tr["ref_root_pos"][:k], tr["root_pos"][:k], tr["ref_root_quat"][:k],
                                        tr["root_quat"][:k], tr["ref_body_pos"][:k], tr["body_pos"][:k],
                                        tr["target"][:k])
            if bad.size:
                m.update(success=False, failure_frame=k, failure_reason="nonfinite")
            elif m["success"] and k < expected:
                # stopped by the float32 test inside the simulation at a frame whose float64 error sits on
                # the threshold: the rollout did end early, so the window failed there
                m.update(success=False, failure_frame=k - 1, failure_reason="threshold")
        m["n_frames"] = expected
        # failure_frame indexes the recorded steps; the window frame is one more (frame 0 is the start)
        m["failure_s"] = round((m["failure_frame"] + 1) * DT_CONTROL, 6) if m["failure_frame"] >= 0 else math.nan
        return {"name": tr["name"], **m}

    def evaluate(self, sets, backend: str = "mjx", num_envs: int | None = None) -> list[dict]:
        """Per set: the eval.parquet columns, plus source, robot, backend, n_motions and per-window ``clips``."""
        sets = list(sets)
        flat = [w for es in sets for w in es.windows]
        if len(flat) != len(self.windows) or any(a is not b for a, b in zip(flat, self.windows)):
            raise ValueError("Evaluator.evaluate: the sets' windows must be the windows the Evaluator was built on, "
                             "in order")
        # one batch size for every set, so each compiled function is built once
        num_envs = num_envs or min(max(len(es.windows) for es in sets), DEFAULT_MAX_ENVS)
        offset, results = 0, []
        for es in sets:
            ids = list(range(offset, offset + len(es.windows)))
            offset += len(es.windows)
            clips = [self.window_metrics(tr) for tr in self.rollout(ids, backend, num_envs)]
            agg = metrics.aggregate(clips)
            row = {"set": es.name, **agg, "source": es.source, "robot": self.robot_name, "backend": backend,
                   "n_motions": es.n_motions, "seed": self.config.get("seed"), "iteration": self.iteration,
                   "policy": str(self.path), "clips": clips}
            log.info("%s/%s (%s, %s): success %.3f over %d windows, mpjpe %.1f mm", self.robot_name, es.name,
                     es.source, backend, agg["success_rate"], agg["n_clips"], agg["mpjpe_mm"])
            results.append(row)
        return results


def _policy_robot(policy_path) -> str:
    _, config, _, _ = checkpoint.load(policy_path)
    if "target" not in config:
        raise ValueError(f"{policy_path}: checkpoint config has no cell (target robot unknown)")
    return config.get("robot", config["target"])


def evaluate_policy(policy_path, robot: str | None = None, sets=SETS, window_s: float = 10.0,
                    max_clips: int | None = None, backend: str = "mjx", num_envs: int | None = None,
                    motions_dir=None, motions: dict | None = None) -> list[dict]:
    """Evaluate a policy checkpoint on the held-out sets of its target robot; one dict per set.

    Keys: ``set, n_clips, success_rate, tracked_frac, mpjpe_mm, base_pos_err_cm, base_ori_err_deg,
    smoothness_mm_per_frame`` (eval.parquet), ``source`` (real | retargeted | synthetic),
    ``robot, backend, n_motions, seed, iteration, policy`` and ``clips`` (per-window
    metrics). ``motions`` (set -> list of Motion) replaces the corpus for the sets it names.
    """
    from study import robots as robots_mod

    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if isinstance(sets, str):
        sets = tuple(s for s in sets.split(",") if s)
    name = _policy_robot(policy_path)
    if robot is not None and robot != name:
        raise ValueError(f"{policy_path}: the policy was trained for robot {name!r}, not {robot!r}; "
                         f"evaluate it with --robot {name}")
    r = robots_mod.load(name)
    es = heldout_sets(r, sets, window_s, max_clips, motions_dir, motions)
    ev = Evaluator(policy_path, [w for s in es for w in s.windows], robot=name)
    return ev.evaluate(es, backend, num_envs)


def format_table(results: list[dict]) -> str:
    """A plain-text table of evaluate_policy's result (one row per set)."""
    head = ("set", "source", "n_clips", "success", "tracked", "mpjpe_mm", "pos_cm", "ori_deg", "smooth")
    rows = [(r["set"], r["source"], str(r["n_clips"]), f"{r['success_rate']:.3f}", f"{r['tracked_frac']:.3f}",
             f"{r['mpjpe_mm']:.1f}",
             f"{r['base_pos_err_cm']:.2f}", f"{r['base_ori_err_deg']:.2f}", f"{r['smoothness_mm_per_frame']:.2f}")
            for r in results]
    w = [max(len(x) for x in col) for col in zip(head, *rows)]

    def line(cells):
        return "  ".join(c.ljust(n) if i < 2 else c.rjust(n) for i, (c, n) in enumerate(zip(cells, w)))

    return "\n".join([line(head), line(["-" * n for n in w])] + [line(r) for r in rows])


# ============================================================================ video


def _renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    gl = os.environ.get("MUJOCO_GL", "")
    if gl == "egl":
        os.environ.setdefault("EGL_PLATFORM", "surfaceless")
    try:
        return mujoco.Renderer(model, height, width)
    except Exception as e:  # the GL backend is chosen when mujoco is imported
        raise motion_mod.RenderError(
            f"could not create an offscreen OpenGL context (MUJOCO_GL={gl or 'unset'}): {type(e).__name__}: {e}. "
            "Set MUJOCO_GL=egl (GPU or Mesa EGL) or MUJOCO_GL=osmesa (libosmesa6) before starting") from None


def find_clip(robot, clip: str, motions_dir=None, splits=("static", "lafan", "train")) -> motion_mod.Motion:
    """A motion file, or a clip of the robot's corpus by name (held-out sets first)."""
    p = Path(clip)
    if p.is_file():
        return motion_mod.load(p, robot)
    seen = []
    for s in splits:
        for m in motion_mod.corpus(robot, split=s, motions_dir=motions_dir):
            if m.name == clip:
                return m
            seen.append(f"{s}:{m.name}")
    raise ValueError(f"no clip {clip!r} for {robot.name} (not a file, not in its corpus); clips: "
                     + ", ".join(seen[:30]) + (" ..." if len(seen) > 30 else ""))


def _label(img: np.ndarray, lines) -> np.ndarray:
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    for i, (text, color) in enumerate(lines):
        draw.text((6, 4 + 12 * i), text, fill=color)
    return np.asarray(im)


def write_frames(frames: list[np.ndarray], out, fps: float) -> Path:
    """GIF (Pillow) or MP4 (imageio, else an ffmpeg binary)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ext = out.suffix.lower()
    if ext == ".gif":
        from PIL import Image

        ims = [Image.fromarray(f) for f in frames]
        ims[0].save(out, save_all=True, append_images=ims[1:], duration=int(round(1000.0 / fps)), loop=0)
        return out
    if ext != ".mp4":
        raise ValueError(f"video: {out}: write .gif or .mp4")
    try:
        import imageio.v2 as imageio  # type: ignore

        imageio.mimwrite(out, frames, fps=fps)
        return out
    except ImportError:
        pass
    ff = shutil.which("ffmpeg")
    if ff is None:
        raise RuntimeError(f"video: {out}: MP4 needs imageio[ffmpeg] or an ffmpeg binary; neither is installed "
                           "(write a .gif instead)")
    h, w, _ = frames[0].shape
    cmd = [ff, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", f"{fps:g}",
           "-i", "-", "-pix_fmt", "yuv420p", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", str(out)]
    subprocess.run(cmd, input=b"".join(np.ascontiguousarray(f).tobytes() for f in frames), check=True)
    return out


def render_video(policy_path, clip: str, out, robot: str | None = None, seconds: float | None = None,
                 backend: str = "mujoco", width: int = 320, height: int = 400, fps: float = 25.0,
                 motions_dir=None, motion: motion_mod.Motion | None = None) -> dict:
    """Render the policy's rollout (right) beside its reference (left) to a GIF or MP4.

    The rollout starts at the clip's first frame and runs to its end (``seconds`` cuts it),
    past a failure, which the label marks. Returns {"out", "frames", "failure_frame",
    "failure_reason", "clip"}. Raises motion.RenderError when no GL context can be made.
    """
    from study import robots as robots_mod

    name = robot or _policy_robot(policy_path)
    r = robots_mod.load(name)
    model = copy.copy(r.mj_model)
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
    renderer = _renderer(model, width, height)  # fail before the rollout when there is no GL
    try:
        m = motion if motion is not None else find_clip(r, clip, motions_dir)
        if seconds is not None:
            m = m.frames(0, max(2, min(m.num_frames, int(round(seconds / DT_CONTROL)) + 1)))
        if m.num_frames < 2:
            raise ValueError(f"clip {m.name!r} has {m.num_frames} frame(s); a rollout needs 2")
        ev = Evaluator(policy_path, [m], robot=name)
        tr = ev.rollout([0], backend=backend, num_envs=1, stop_on_failure=False)[0]
        met = ev.window_metrics(_until_failure(tr))
        ref_q = ev.bank_np.qpos[0, :tr["steps"] + 1]
        sim_q = np.concatenate([tr["qpos0"][None], tr["qpos"]], 0)
        every = max(1, int(round(1.0 / (fps * DT_CONTROL))))
        d = mujoco.MjData(model)
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.distance = 1.6 * r.height + 0.5
        cam.azimuth, cam.elevation = 135.0, -12.0
        frames = []
        for f in range(0, sim_q.shape[0], every):
            cam.lookat[:] = [ref_q[f, 0], ref_q[f, 1], 0.55 * r.height]
            tiles = []
            for q, title in ((ref_q[f], "reference"), (sim_q[f], f"policy ({backend})")):
                d.qpos[:] = np.nan_to_num(q)
                mujoco.mj_forward(model, d)
                renderer.update_scene(d, cam)
                lines = [(title, (255, 255, 255)), (f"t = {f * DT_CONTROL:.2f} s", (255, 255, 255))]
                if title != "reference" and met["failure_frame"] >= 0 and f >= met["failure_frame"] + 1:
                    lines.append((f"failed at {(met['failure_frame'] + 1) * DT_CONTROL:.2f} s "
                                  f"({met['failure_reason']})", (255, 80, 80)))
                tiles.append(_label(renderer.render().copy(), lines))
            frames.append(np.concatenate([tiles[0], np.full((height, 4, 3), 255, np.uint8), tiles[1]], 1))
    finally:
        renderer.close()
    path = write_frames(frames, out, 1.0 / (every * DT_CONTROL))
    return {"out": str(path), "frames": len(frames), "failure_frame": met["failure_frame"],
            "failure_reason": met["failure_reason"], "clip": m.name, "mpjpe_mm": met["mpjpe_mm"]}


def _until_failure(tr: dict) -> dict:
    """The trajectory cut at its first failing step (what an evaluation would have recorded)."""
    f = np.flatnonzero(tr["failed"] | tr["nonfinite"])
    if not f.size:
        return tr
    k = int(f[0]) + 1
    out = dict(tr, steps=k)
    for key in ("root_pos", "root_quat", "body_pos", "target", "qpos", "failed", "nonfinite", "ref_body_pos",
                "ref_root_pos", "ref_root_quat"):
        out[key] = tr[key][:k]
    return out


# ============================================================================ CLI


def _cli_eval(args) -> int:
    sets = tuple(s.strip() for s in args.sets.split(",") if s.strip())
    try:
        results = evaluate_policy(args.ckpt, robot=args.robot, sets=sets, window_s=args.window_s,
                                  max_clips=args.max_clips, backend=args.backend, num_envs=args.num_envs,
                                  motions_dir=args.motions)
    except (ValueError, checkpoint.CheckpointError, paths.AssetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    r0 = results[0]
    print(f"{args.ckpt}: robot {r0['robot']}, backend {args.backend}, windows of {args.window_s:g} s")
    print(format_table(results))
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=1, default=float))
        print(f"wrote {out}")
    return 0


def _cli_video(args) -> int:
    try:
        info = render_video(args.ckpt, args.clip, args.out, robot=args.robot, seconds=args.seconds,
                            backend=args.backend, width=args.width, height=args.height, fps=args.fps,
                            motions_dir=args.motions)
    except motion_mod.RenderError as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    except (ValueError, RuntimeError, checkpoint.CheckpointError, motion_mod.MotionFormatError,
            paths.AssetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    fail = (f"failed at frame {info['failure_frame'] + 1} ({info['failure_reason']})" if info["failure_frame"] >= 0
            else "tracked to the end")
    print(f"{info['out']}: {info['frames']} frames of {info['clip']}; {fail}")
    return 0


def register_cli(sub) -> None:
    e = sub.add_parser("eval", help="evaluate a policy checkpoint on the held-out sets (paper metrics)")
    e.add_argument("ckpt", help="policy checkpoint (policy_<k>.npz)")
    e.add_argument("--robot", help="target robot (default: the one the policy was trained for)")
    e.add_argument("--sets", default=",".join(SETS), help="comma list of static, lafan, train (default: %(default)s)")
    e.add_argument("--backend", choices=BACKENDS, default="mjx", help="simulator (default: %(default)s)")
    e.add_argument("--max-clips", type=int, help="evaluate at most N windows per set (evenly spaced)")
    e.add_argument("--window-s", type=float, default=10.0, help="window length in seconds (default: %(default)s)")
    e.add_argument("--num-envs", type=int, help="windows rolled out at once (default: all, at most 1024)")
    e.add_argument("--motions", help="motion corpus folder (default: ANY2ANY_MOTIONS or ../shared/motions)")
    e.add_argument("--out", help="write the results (with per-window metrics) as JSON")
    e.set_defaults(func=_cli_eval)

    v = sub.add_parser("video", help="render a policy rollout beside its reference (GIF or MP4; offscreen GL)")
    v.add_argument("ckpt", help="policy checkpoint (policy_<k>.npz)")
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


def main(argv: list[str] | None = None) -> int:
    """``python -m study.evaluate eval|video ...`` (the same commands as ``study eval|video``)."""
    from study import cli

    return cli.main(argv, modules=("study.evaluate",))


if __name__ == "__main__":
    sys.exit(main())
