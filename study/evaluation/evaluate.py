"""Deployment evaluation of a trained policy on the held-out sets (the paper's protocol), and videos.

``evaluate_policy`` loads a policy checkpoint (``policy_<k>.eqx`` of ``train.train_group``),
takes the target robot's held-out clips (``corpus.load(robot, split="static" | "lafan")``:
real clips for G1/H1, else the retargeted cache; synthetic clips only for the built-in toy
robots or on request, in sets named ``<set>_synthetic``), leaves out the clips the paper's
rule removes (``study.motions.heldout``: near-ground / crawling, retargeting-corrupted, duplicates;
each listed with its reason) and rolls out the deterministic policy, with domain
randomization, pushes and reset noise off:

- every kept clip whole, from its first frame: ``success_rate`` is the share of clips
  tracked to completion without a failure (the paper's success), and MPJPE (tracked
  bodies, root excluded), base position / orientation errors and smoothness are measured
  up to each clip's failure;
- the same clips cut into windows of ``window_s`` (10 s) starting every ``window_stride_s``
  (2.5 s), each from its own first frame: ``window_success_rate``, ``window_tracked_frac``
  (share of each window tracked before its failure) and ``window_mpjpe_mm``, a second, named
  metric that separates policies that fail somewhere in a long clip. Rows record
  ``window_s``, ``window_stride_s`` and ``n_windows_all`` (the windows before ``max_clips``
  took a subset: ``n_windows`` of ``n_windows_all``).

Each set's row also counts its failed clips and windows by cause (``fail_*``, ``window_fail_*``:
``metrics.failure_causes``, the tests that fired at each failure frame and the body most often off).

Each set's row carries 95 % intervals of success, window success and both MPJPEs (``*_lo``, ``*_hi``:
a bootstrap over its clips, a clip's windows with it, ``study.evaluation.intervals``) and the per-clip
outcomes they come from (``outcomes``, JSON), which the report pools over seeds and pairs between
methods.

A rollout ends at its last frame, or where both the training's failure criterion
(``Env.failure`` = ``metrics.failure`` with the cell's ``Termination``, the paper's by default)
and the released code's (``metrics.RELEASE``) fire: success, and the errors up to the failure,
are measured under the cell's test, and ``success_release`` under the release's, side by side.

Two simulators step the same built model (``Robot.mj_model``) with the same substeps:

- ``backend="mujoco"`` (default): plain MuJoCo ``mj_step`` on the CPU, the paper's
  sim-to-sim check, one ``MjData`` per rollout started at the reference pose
  (``mj_forward`` for its kinematics, then ``Env.start_at``);
- ``backend="mjx"``: batched MJX (``Env.physics``), one jitted chunk of control steps;
  episodes start with ``Env.reset_at(bank, clip, 0, key)``.

With MuJoCo a rollout does not depend on its batch (``num_envs``, the other clips beside it): the
observation, policy, frame and failure tests run row by row (``_rowwise``), each row the same unbatched
program, so ``study video`` (one clip alone) fails at the frame ``study eval`` records. A vmapped policy
rounded differently with the number of rows (G1's ``sub3_largebox_003`` failed at 5.72 s among the five
static clips and never alone). MJX steps its physics batched (vmapped), as training does.

Another implementation of the policy (the ONNX graph of ``study export-onnx`` in onnxruntime) acts
through ``policy_fn`` (``evaluate_policy``, ``evaluate_sets``, ``Evaluator``; MuJoCo backend only): a
callable given each control step's observation terms of the batch's E rollouts (ended and padding
rows included; their outputs are not used), numpy ``{term: (E, steps, size)}`` built by the
environment's own code (``Env.observe``, row by row), that returns numpy ``(action,
joint_pos_target)``, each ``(E, N)``: the action in the robot's action units (the next observation's
``last_action``) and the joint-position targets sent to the actuators (rad). The rollout, records and
metrics are the evaluation's own, and the policy file still gives the cell and environment. Without
it the policy file's JAX policy acts, row by row.

Both build observations with the environment's own code (``Env.advance`` on an ``mjx.Data``
that carries the MuJoCo fields the observation reads: qpos, qvel, xpos, xquat, cvel,
subtree_com, geom_xpos, as they stand after the last substep, exactly as in MJX), so they
differ only in the physics. A diverged MuJoCo simulation (its bad-qpos/qvel/qacc warning)
or a non-finite MJX state ends the rollout as failed ("nonfinite").

Recorded per control step t (frame t + 1 of the clip): the root (body 0 of the tracked
bodies) position and quaternion, the world positions of the tracked bodies, and the
joint-position target sent to the actuators (rad). The first frame is the reference
itself (the robot starts there), so metrics run over frames 1..L-1.

``render_video`` writes a GIF or MP4 of one rollout beside its reference (two tiles, one
camera that follows the reference). CLI: ``study eval`` and ``study video``.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import jax
import jax.numpy as jnp
from mujoco import mjx
import mujoco
import numpy as np

from study import logs
from study.evaluation import intervals
from study.export import onnx as onnx_export
from study.evaluation.sets import SETS, WINDOW_STRIDE_S, EvalSet, heldout_sets, make_set, source_kind  # noqa: F401
from study.policy import peft
from study.rl import checkpoint, metrics, policy_file, ppo, train
from study.rl.cell import TASK_VERSIONS
from study.robots import model as robots_mod
from study.robots.config import DT_CONTROL

log = logs.module_logger("study.evaluation.evaluate", "eval")


BACKENDS = ("mujoco", "mjx")


DEFAULT_BACKEND = "mujoco"  # the paper's sim-to-sim deployment check; MJX is the option


EVAL_COLUMNS = metrics.EVAL_COLUMNS


CHUNK = 50  # control steps per compiled MJX chunk (1 s)


DEFAULT_MAX_ENVS = 1024  # windows rolled out at once when num_envs is not given


_WARN_BAD = tuple(int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                     mujoco.mjtWarning.mjWARN_BADQACC))


_DATA_FIELDS = ("qpos", "qvel", "xpos", "xquat", "cvel", "subtree_com", "geom_xpos")  # what observations read


def cell_for_eval(config: dict, path) -> train.Cell:
    """The training cell of a policy file's config (``path``: the file, named by its errors) with
    randomization, pushes and reset noise off (the failure criterion kept)."""
    cell = policy_file.cell_of(config, path)
    env = dataclasses.replace(cell.env, randomize=False, joint_noise=0.0)
    return dataclasses.replace(cell, env=env)


def _rowwise(f, *args):
    """``f`` over the leading axis of ``args``, one row at a time (``jax.lax.map``).

    Every row runs the same unbatched program whatever the batch size, so its floats do not depend
    on the batch: a vmapped policy is one matrix product whose kernel (matrix-vector for one row,
    blocked matrix-matrix for several) and so whose rounding change with the number of rows
    (G1 LAFAN window success moved from 18.1 % to 16.1 % between the default batch and one env).
    """
    return jax.lax.map(lambda a: f(*a), args)


def _check_policy_fn(policy_fn, backend: str | None = None) -> None:
    """Refuse a ``policy_fn`` that is not callable, or with the MJX backend (its compiled rollout has no host step)."""
    if policy_fn is not None and not callable(policy_fn):
        raise TypeError(f"policy_fn must be callable (observations -> (action, joint_pos_target)), got "
                        f"{type(policy_fn).__name__}")
    if policy_fn is not None and backend == "mjx":
        raise ValueError("policy_fn runs with backend 'mujoco' only: the MJX rollout is one compiled program")


class Evaluator:
    """A policy rebuilt on a bank of evaluation clips, with the compiled rollout functions.

    ``clip_ids`` index ``windows`` (the bank: whole clips or windows). Compiled functions
    are kept, so several rollouts of one Evaluator compile once per backend and batch size.
    ``policy_fn`` (optional; MuJoCo backend only): computes the actions in place of the policy
    file's JAX policy, from numpy observation terms {term: (E, steps, size)} to numpy
    ``(action, joint_pos_target)`` (E, N) each (the module docstring).
    """

    def __init__(self, policy_path, windows, robot: str | None = None, policy_fn=None):
        _check_policy_fn(policy_fn)
        self.policy_fn = policy_fn
        self.path = Path(policy_path)
        config = checkpoint.header(self.path)[0]
        self.cell = cell_for_eval(config, self.path)  # a file without a cell fails here, naming it
        want = TASK_VERSIONS[ppo.phase_of(config.get("method", "scratch"))]
        if config.get("task_version", 1) != want:
            raise ValueError(f"{self.path}: policy trained on task version {config.get('task_version', 1)}; this "
                             f"harness runs version {want} for its method (observation, action units, rewards or "
                             "networks changed), so it cannot be evaluated; train it again")
        trained_for = config.get("robot", config["target"])
        if robot is not None and robot != trained_for:
            raise ValueError(f"{self.path}: the policy was trained for robot {trained_for!r}, not {robot!r}; "
                             f"evaluate it with --robot {trained_for}")
        # the skeleton's shapes do not depend on the evaluation's noise settings
        tree, config, iteration, extra = policy_file.read(self.path, self.cell)
        self.robot_name = trained_for
        self.config, self.iteration, self.extra = config, iteration, extra
        self.windows = tuple(windows)
        net = jax.tree.map(jnp.asarray, tree["net"])
        # the policy file holds every weight act uses: the source network is passed as a value
        self.program = train.make_train(self.cell, motions=list(self.windows),
                                        source_policy={"net": peft.unwrap(net), "log_std": tree["log_std"],
                                                       "norm": tree["norm"]})
        tr, fr = peft.partition(net, self.cell.peft_spec)
        trainable = {"net": tr, "log_std": jnp.asarray(tree["log_std"])}
        self.params = (trainable, fr, jax.tree.map(jnp.asarray, tree["norm"]))
        self.env = self.program.env
        self.robot = self.env.robot
        self.bank = self.program.bank
        self.bank_np = jax.tree.map(np.asarray, self.bank)
        self.chunk = max(1, min(CHUNK, int(self.bank_np.length.max()) - 1))  # steps per compiled MJX chunk
        self._build()

    # ------------------------------------------------------------------ compiled pieces
    def _build(self):
        env, act = self.env, self.program.act

        def policy(params, obs):
            trainable, frozen, norm = params
            a = jnp.clip(act(trainable, frozen, norm, obs, None), -100.0, 100.0)  # as Env.step
            return a, env.ctrl(a)

        def post(bank, state, data, action, target):
            """Env.advance: frame, failure test, observation history (no reward, push or reset)."""
            new, info = env.advance(bank, state, data, action)
            bodies = info["bodies"]
            rec = {"root_pos": bodies["body_pos"][0], "root_quat": bodies["body_quat"][0],
                   "body_pos": bodies["body_pos"], "target": target, "qpos": data.qpos,
                   "failed": info["failed"] & env.failure(info["ref"], bodies, metrics.RELEASE),
                   "nonfinite": info["nonfinite"]}
            return new, rec

        def advance(bank, state, data, action, target, alive, stop_on_failure, rows=False):
            """One batched step's bookkeeping: records are valid where the env was alive before it.
            ``rows``: the frame and failure tests row by row (``_rowwise``), else vmapped."""
            if rows:
                new, rec = _rowwise(lambda s, d, a, t: post(bank, s, d, a, t), state, data, action, target)
            else:
                new, rec = jax.vmap(post, in_axes=(None, 0, 0, 0, 0))(bank, state, data, action, target)
            end = new.frame >= bank.length[new.clip] - 1
            stop = rec["nonfinite"] | (rec["failed"] if stop_on_failure else False)
            keep = lambda n, o: jnp.where(alive.reshape((-1,) + (1,) * (n.ndim - 1)), n, o)  # noqa: E731
            state = jax.tree.map(keep, new, state)
            rec["valid"] = alive
            return state, alive & ~stop & ~end, rec

        def mujoco_init(bank, template, fields, clips):
            """Env.start_at on MuJoCo's kinematics of each start pose (mj_forward).

            ``template``: one mjx.make_data (what reset_at starts from); ``fields`` (E, ...).
            """
            def one(fields, clip):
                data = template.replace(**{k: v.astype(getattr(template, k).dtype) for k, v in fields.items()})
                return env.start_at(bank, clip, 0, data, jax.random.key(0))

            return _rowwise(one, fields, clips)

        def reset(bank, clips):
            keys = jax.random.split(jax.random.key(0), clips.shape[0])
            return jax.vmap(env.reset_at, in_axes=(None, 0, None, 0))(bank, clips, 0, keys)

        def mjx_chunk(params, bank, state, alive, stop_on_failure):
            def one(carry, _):
                state, alive = carry
                a, target = jax.vmap(policy, in_axes=(None, 0))(params, jax.vmap(env.observe)(state))
                data = jax.vmap(env.physics)(state, target)
                state, alive, rec = advance(bank, state, data, a, target, alive, stop_on_failure)
                return (state, alive), rec

            (state, alive), recs = jax.lax.scan(one, (state, alive), None, length=self.chunk)
            return state, alive, recs

        def mujoco_post(bank, state, fields, action, target, alive, stop_on_failure):
            data = jax.vmap(lambda d, f: d.replace(**{k: v.astype(getattr(d, k).dtype) for k, v in f.items()}))(
                state.data, fields)
            return advance(bank, state, data, action, target, alive, stop_on_failure, rows=True)

        self._reset = jax.jit(reset)
        self._mujoco_init = jax.jit(mujoco_init)
        # MuJoCo backend: observation and policy row by row, so that a rollout does not depend on its batch
        if self.policy_fn is None:
            self._policy = jax.jit(lambda params, state: _rowwise(lambda s: policy(params, env.observe(s)), state))
        else:
            observe = jax.jit(lambda state: _rowwise(env.observe, state))
            self._policy = lambda params, state: self._call_policy_fn(observe(state))
        self._mjx_chunk = jax.jit(mjx_chunk, static_argnums=4)
        self._mujoco_post = jax.jit(mujoco_post, static_argnums=6)

    def _call_policy_fn(self, obs):
        """``policy_fn`` on the observations (numpy), its (action, target) checked and as float32 arrays."""
        obs = jax.device_get(obs)
        E, n = jax.tree.leaves(obs)[0].shape[0], self.robot.num_joints
        out = self.policy_fn(obs)
        if not (isinstance(out, (tuple, list)) and len(out) == 2):
            raise ValueError(f"policy_fn returned {type(out).__name__}; expected (action, joint_pos_target)")
        a, q = (np.asarray(x, np.float32) for x in out)
        if a.shape != (E, n) or q.shape != (E, n):
            raise ValueError(f"policy_fn returned action {a.shape} and joint_pos_target {q.shape}; expected ({E}, {n}) "
                             "each")
        return jnp.asarray(a), jnp.asarray(q)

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
        _check_policy_fn(self.policy_fn, backend)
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
            ref = slice(int(self.bank_np.offset[c]) + 1, int(self.bank_np.offset[c]) + k + 1)  # frames 1..k
            tr.update(clip=c, name=self.windows[c].name, steps=k, qpos0=qpos0[e],
                      ref_body_pos=self.bank_np.body_pos[ref], ref_root_pos=self.bank_np.body_pos[ref, 0],
                      ref_root_quat=self.bank_np.body_quat[ref, 0])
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
        first = self.bank_np.offset[clips]  # each window's first frame
        qpos = self.bank_np.qpos[first].copy()
        qpos[:, r.qpos_adr] = np.clip(qpos[:, r.qpos_adr], r.joint_limits[:, 0].astype(np.float32),
                                      r.joint_limits[:, 1].astype(np.float32))
        return qpos, self.bank_np.qvel[first]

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
            action, target = self._policy(self.params, state)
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
            m = {"success": False, "success_release": False, "failure_frame": 0, "failure_reason": "nonfinite",
                 "failure_body": -1, "n_frames": 0, "n_eval_frames": 0, **{key: math.nan for key in metrics.METRIC_KEYS[1:]}}
        else:
            args = (tr["ref_root_pos"][:k], tr["root_pos"][:k], tr["ref_root_quat"][:k], tr["root_quat"][:k],
                    tr["ref_body_pos"][:k], tr["body_pos"][:k], tr["target"][:k])
            m = metrics.rollout_metrics(*args, term=self.cell.env.termination)
            m["success_release"] = metrics.rollout_metrics(*args, term=metrics.RELEASE)["success"]
            if bad.size:
                m.update(success=False, success_release=False, failure_frame=k, failure_reason="nonfinite")
            elif k < expected:
                # stopped by the float32 tests inside the simulation at a frame whose float64 error sits on
                # a threshold: the rollout did end early, so the window failed there under both tests
                if m["success"]:
                    m.update(success=False, failure_frame=k - 1, failure_reason="threshold")
                m["success_release"] = False
        m["n_frames"] = expected
        # failure_frame indexes the recorded steps; the window frame is one more (frame 0 is the start)
        m["failure_s"] = round((m["failure_frame"] + 1) * DT_CONTROL, 6) if m["failure_frame"] >= 0 else math.nan
        return {"name": tr["name"], **m}

    def evaluate_clips(self, ids, backend: str, num_envs: int | None = None) -> list[dict]:
        """Per-clip metrics (window_metrics) of the bank entries ``ids``."""
        return [self.window_metrics(tr) for tr in self.rollout(list(ids), backend, num_envs)]


def _summary(clips: list[dict], prefix: str = "") -> dict:
    agg = metrics.aggregate(clips)
    return {f"{prefix}{k}": v for k, v in agg.items()}


def evaluate_sets(policy_path, sets, backend: str = DEFAULT_BACKEND, num_envs: int | None = None,
                  robot: str | None = None, policy_fn=None) -> list[dict]:
    """Evaluate a policy on EvalSets: each set's whole clips (success = tracked to the end, the paper's
    metric; MPJPE, base errors, smoothness) and its windows (window success, tracked share, MPJPE).
    ``policy_fn``: the actions from another implementation of the policy (MuJoCo backend only; the
    module docstring), the policy file giving the rest.

    One dict per set: the eval.parquet columns (``EVAL_COLUMNS``) plus ``source``, ``robot``,
    ``n_motions``, ``seed``, ``iteration``, ``policy``, ``left_out`` and per-clip / per-window
    metrics (``clips``, ``windows``).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r}; valid: {', '.join(BACKENDS)}")
    _check_policy_fn(policy_fn, backend)
    sets = list(sets)
    whole = Evaluator(policy_path, [c for es in sets for c in es.clips], robot=robot, policy_fn=policy_fn)
    wins = Evaluator(policy_path, [w for es in sets for w in es.windows], robot=robot, policy_fn=policy_fn)
    n_c = num_envs or min(max(len(es.clips) for es in sets), DEFAULT_MAX_ENVS)
    n_w = num_envs or min(max(len(es.windows) for es in sets), DEFAULT_MAX_ENVS)
    results, oc, ow = [], 0, 0
    for es in sets:
        clips = whole.evaluate_clips(range(oc, oc + len(es.clips)), backend, n_c)
        windows = wins.evaluate_clips(range(ow, ow + len(es.windows)), backend, n_w)
        oc, ow = oc + len(es.clips), ow + len(es.windows)
        agg = _summary(clips)
        wagg = _summary(windows, "window_")
        row = {"set": es.name, "n_clips": agg["n_clips"], "n_left_out": len(es.left_out),
               **{k: agg[k] for k in ("success_rate", "success_rate_release", "tracked_frac",
                                      *metrics.METRIC_KEYS[1:])},
               "n_windows": wagg["window_n_clips"], "n_windows_all": es.n_windows_all, "window_s": es.window_s,
               "window_stride_s": es.window_stride_s, "window_success_rate": wagg["window_success_rate"],
               "window_success_rate_release": wagg["window_success_rate_release"],
               "window_tracked_frac": wagg["window_tracked_frac"], "window_mpjpe_mm": wagg["window_mpjpe_mm"],
               "backend": backend, "source": es.source, "robot": whole.robot_name, "n_motions": es.n_motions,
               "seed": whole.config.get("seed"), "iteration": whole.iteration, "policy": str(whole.path),
               "left_out": [dataclasses.asdict(x) for x in es.left_out], "clips": clips, "windows": windows}
        names = whole.robot.tracked_bodies
        row.update(metrics.failure_causes(clips, names))  # why whole clips and windows failed
        row.update({f"window_{k}": v for k, v in metrics.failure_causes(windows, names).items()})
        # the per-clip record the report resamples; the row's intervals come from it as stored (rounded)
        record = intervals.encode(intervals.from_metrics(clips, windows))
        row.update(intervals.row_intervals(intervals.decode(record)), outcomes=record)
        log.info("%s/%s (%s, %s): success %.3f [%.3f, %.3f] over %d clips, window success %.3f [%.3f, %.3f] over "
                 "%d windows, mpjpe %.1f mm", whole.robot_name, es.name, es.source, backend, row["success_rate"],
                 row["success_rate_lo"], row["success_rate_hi"], row["n_clips"], row["window_success_rate"],
                 row["window_success_rate_lo"], row["window_success_rate_hi"], row["n_windows"], row["mpjpe_mm"])
        results.append(row)
    return results


def policy_robot(policy_path) -> str:
    config = checkpoint.header(policy_path)[0]
    if "target" not in config:
        raise ValueError(f"{policy_path}: checkpoint config has no cell (target robot unknown)")
    return config.get("robot", config["target"])


def evaluate_policy(policy_path, robot: str | None = None, sets=SETS, window_s: float = 10.0,
                    max_clips: int | None = None, backend: str = DEFAULT_BACKEND, num_envs: int | None = None,
                    motions_dir=None, motions: dict | None = None, synthetic: bool = False,
                    window_stride_s: float | None = WINDOW_STRIDE_S, policy_fn=None) -> list[dict]:
    """Evaluate a policy checkpoint on the held-out sets of its target robot; one dict per set
    (``evaluate_sets``). ``max_clips`` caps the windows per set; ``synthetic`` allows synthetic
    sets for a real robot that has no held-out clips; ``policy_fn`` computes the actions from the
    observations in place of the checkpoint's JAX policy (MuJoCo backend only; the module docstring)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r}; valid: {', '.join(BACKENDS)}")
    _check_policy_fn(policy_fn, backend)
    if isinstance(sets, str):
        sets = tuple(s for s in sets.split(",") if s)
    name = policy_robot(policy_path)
    if robot is not None and robot != name:
        raise ValueError(f"{policy_path}: the policy was trained for robot {name!r}, not {robot!r}; "
                         f"evaluate it with --robot {name}")
    r = robots_mod.load(name)
    es = heldout_sets(r, sets, window_s, max_clips, motions_dir, motions, synthetic=synthetic,
                      window_stride_s=window_stride_s)
    return evaluate_sets(policy_path, es, backend, num_envs, robot=name, policy_fn=policy_fn)


def _n_of(r: dict) -> str:
    """The windows a row evaluated: "n", or "n of N" where max_clips took a subset of the N."""
    n, n_all = int(r["n_windows"]), int(r.get("n_windows_all", -1))
    return f"{n} of {n_all}" if n_all > n else str(n)


def format_table(results: list[dict]) -> str:
    """A plain-text table of evaluate_policy's result (one row per set; success, window success and the
    MPJPEs with their 95 % intervals over the set's clips)."""
    head = ("set", "source", "clips", "success", "success_rel", "tracked", "mpjpe_mm", "pos_cm", "ori_deg", "smooth",
            "windows", "win_success", "win_success_rel", "win_tracked", "win_mpjpe")
    def ci(r, k):  # the value and its 95 % interval over the set's clips
        lo, hi = r.get(f"{k}_lo", math.nan), r.get(f"{k}_hi", math.nan)
        digits = 1 if k.endswith("_mm") else 3
        return f"{r[k]:.{digits}f}" + ("" if math.isnan(lo) else f" [{lo:.{digits}f}, {hi:.{digits}f}]")

    rows = [(r["set"], r["source"], f"{r['n_clips']} (+{r['n_left_out']} out)", ci(r, "success_rate"),
             f"{r['success_rate_release']:.3f}", f"{r['tracked_frac']:.3f}", ci(r, "mpjpe_mm"),
             f"{r['base_pos_err_cm']:.2f}", f"{r['base_ori_err_deg']:.2f}", f"{r['smoothness_mm_per_frame']:.2f}",
             _n_of(r), ci(r, "window_success_rate"), f"{r['window_success_rate_release']:.3f}",
             f"{r['window_tracked_frac']:.3f}", ci(r, "window_mpjpe_mm"))
            for r in results]
    w = [max(len(x) for x in col) for col in zip(head, *rows)]

    def line(cells):
        return "  ".join(c.ljust(n) if i < 2 else c.rjust(n) for i, (c, n) in enumerate(zip(cells, w)))

    lines = [line(head), line(["-" * n for n in w])] + [line(r) for r in rows]
    for r in results:
        for x in r.get("left_out", ()):
            lines.append(f"left out of {r['set']}: {x['clip']} ({x['reason']}: {x['detail']})")
    for r in results:
        parts = []
        for kind, p in (("clips", ""), ("windows", "window_")):
            if f"{p}fail_tilt" not in r:
                continue
            counts = ", ".join(f"{c} {r[f'{p}fail_{c}']}" for c in metrics.CAUSES.values() if r[f"{p}fail_{c}"])
            body = f" (body most off: {r[f'{p}fail_top_body']})" if r[f"{p}fail_top_body"] else ""
            parts.append(f"{kind}: {counts or 'none'}{body}")
        if parts:
            lines.append(f"failures of {r['set']} by cause: " + "; ".join(parts))
    return "\n".join(lines)


def _onnx_policy_fn(onnx_path, layout):
    """``evaluate``'s ``policy_fn`` of the ONNX policy at ``onnx_path``: onnxruntime on one thread, fed the
    observation terms the environment's own code builds (flattened in the graph's ``layout``)."""
    sess = onnx_export.session(onnx_path, 1)
    return lambda obs: onnx_export.run(sess, onnx_export.flatten_obs(obs, layout))


def evaluate_onnx(onnx_path, policy_path=None, backend: str = "mujoco", **kw) -> list[dict]:
    """``evaluate_policy`` with the ONNX policy (``study export-onnx``) at ``onnx_path`` acting: the held-out sets,
    clips, windows and metrics of its policy file (``policy_path``; default: the one its metadata
    names, relative to the current directory if it was given so to ``export``). Only the MuJoCo backend
    (onnxruntime runs outside the compiled MJX rollout); the ONNX policy acts through
    ``evaluate_policy``'s ``policy_fn``."""
    meta = onnx_export.metadata(onnx_path)
    if backend != "mujoco":
        raise ValueError(f"{onnx_path}: an ONNX policy is evaluated with --backend mujoco, not {backend!r}")
    policy_path = Path(policy_path or meta["policy_file"])
    if not policy_path.is_file():
        raise FileNotFoundError(f"{onnx_path}: its policy file {policy_path} does not exist (a relative path is read "
                                "from the current directory): give it as the eval's policy argument")
    cell = policy_file.cell_of(checkpoint.header(policy_path)[0], policy_path)
    target = robots_mod.load(cell.target)
    layout = onnx_export.layout_of(meta)
    if meta["robot"] != target.name or layout != onnx_export.layout_for(cell, target):
        raise ValueError(f"{onnx_path}: its robot {meta['robot']!r} and observation layout are not those of the "
                         f"policy file {policy_path} ({target.name!r}); export that file again")
    rows = evaluate_policy(policy_path, backend=backend, policy_fn=_onnx_policy_fn(onnx_path, layout), **kw)
    for r in rows:
        r["onnx"] = str(onnx_path)
    return rows
