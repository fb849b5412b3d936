"""Throughput benchmarks: raw batched ``mjx.step`` and the full training step, reported as ratios.

``study bench physics`` times a ``lax.scan`` of vmapped ``mjx.step`` per robot and batch.
``study bench train`` times one PPO iteration (rollout plus update) beside the raw
physics of the same model, settings and batch, the compile time, the speedup of K
cells vmapped in one program over the same K run one after another, and peak GPU
memory. ``study bench train --profile`` splits that iteration into physics, observation,
reference and reward, policy forward and the PPO update (``profile_iteration``). Env-steps
are 50 Hz control steps. Results go to results/bench/*.json with the device, versions and
physics settings beside every number.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from study import files, paths
from study.export import onnx as onnx_export
from study.motions import corpus
from study.report import performance
from study.rl import env as env_mod, ppo, train
from study.robots import model as robots
from study.robots import config as robot_config


def _env_info(robot=None) -> dict:
    info = {"device": str(jax.devices()[0].device_kind), "platform": jax.devices()[0].platform,
            "device_count": jax.device_count(), "jax": jax.__version__, "mujoco": mujoco.__version__,
            "host": platform.node(), "date": time.strftime("%Y-%m-%d %H:%M")}
    if robot is not None:
        info["physics"] = dataclasses.asdict(robot.physics)
    return info


def _peak_gib() -> float | None:
    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # CPU devices have no memory stats
        return None
    v = stats.get("peak_bytes_in_use")
    return None if v is None else v / 2 ** 30


def _physics_scan(robot, batch: int, steps: int):
    """A compiled scan of ``steps`` vmapped mjx.step over ``batch`` copies of the standing pose (PD
    hold), and its input: (compiled, data, compile_s)."""
    model = mjx.put_model(robot.mj_model)
    d0 = mjx.make_data(model).replace(qpos=jnp.asarray(robot.default_qpos, jnp.float32),
                                      ctrl=jnp.asarray(robot.default_joint_pos, jnp.float32))
    data = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), d0)

    @jax.jit
    def run(d):
        def body(d, _):
            return jax.vmap(lambda x: mjx.step(model, x))(d), None

        return jax.lax.scan(body, d, None, length=steps)[0]

    # mjx.step's output can differ in weak types from make_data's, which would make the
    # second call compile again: compile on a stepped state and time a later call.
    data = jax.jit(jax.vmap(lambda x: mjx.step(model, x)))(data)
    t0 = time.time()
    compiled = run.lower(data).compile()
    compile_s = time.time() - t0
    data = compiled(data)
    data.qpos.block_until_ready()
    return compiled, data, compile_s


def _time_scan(compiled, data):
    t0 = time.time()
    out = compiled(data)
    out.qpos.block_until_ready()
    return time.time() - t0, out


def _row(robot, batch, steps, dt, compile_s, out) -> dict:
    sps = batch * steps / dt
    return {"robot": robot.name, "batch": batch, "physics_steps_per_s": sps,
            "control_steps_per_s": sps / robot.physics.substeps, "compile_s": compile_s,
            "finite": bool(np.isfinite(np.asarray(out.qpos)).all())}


def physics_throughput(robot, batch: int, steps: int = 100, reps: int = 3) -> dict:
    """Physics steps per second of a jitted scan of vmapped mjx.step (standing pose, PD hold): the
    fastest of ``reps`` timed scans (other load only ever slows one down)."""
    compiled, data, compile_s = _physics_scan(robot, batch, steps)
    times = []
    for _ in range(reps):
        dt, data = _time_scan(compiled, data)
        times.append(dt)
    return _row(robot, batch, steps, min(times), compile_s, data)


CONTACTS = ("default", "feet", "both")  # bench physics --contacts: the built model, feet only, or both side by side


def bench_physics(robot_names, batches, steps=100, out=None, contacts: str = "default", reps: int = 5) -> dict:
    """Physics steps/s per robot and batch; ``contacts="both"`` also times the feet-only model
    (``Physics(body_contacts=())``) and prints the ratio, to choose the default by it."""
    if contacts not in CONTACTS:
        raise ValueError(f"contacts {contacts!r}; valid: {', '.join(CONTACTS)}")
    variants = {"default": [("body+feet", None)], "feet": [("feet", robot_config.Physics(body_contacts=()))],
                "both": [("body+feet", None), ("feet", robot_config.Physics(body_contacts=()))]}[contacts]
    res = {"env": _env_info(), "rows": []}
    for name in robot_names:
        for b in batches:
            runs = []
            for label, phys in variants:
                r = robots.load(name, physics=phys)
                res.setdefault("physics", dataclasses.asdict(r.physics))
                runs.append([label, r, *_physics_scan(r, b, steps), []])
            for _ in range(reps):  # interleaved, so a slow spell of the machine hits every variant alike
                for run in runs:
                    dt, run[3] = _time_scan(run[2], run[3])
                    run[5].append(dt)
            for label, r, _, final, compile_s, times in runs:
                row = {**_row(r, b, steps, min(times), compile_s, final), "contacts": label,
                       "n_pairs": int(r.mj_model.npair)}
                print(f"{name:6s} {label:9s} ({row['n_pairs']:2d} floor pairs) batch {b:6d}: "
                      f"{row['physics_steps_per_s'] / 1e3:8.1f}k physics steps/s "
                      f"({row['control_steps_per_s'] / 1e3:6.1f}k control steps/s), compile {row['compile_s']:.1f} s",
                      flush=True)
                res["rows"].append(row)
                _write(res, out or paths.RESULTS_DIR / "bench" / "physics.json")
    if contacts == "both":
        for name in robot_names:
            for b in batches:
                sel = {x["contacts"]: x for x in res["rows"] if x["robot"] == name and x["batch"] == b}
                ratio = sel["body+feet"]["physics_steps_per_s"] / sel["feet"]["physics_steps_per_s"]
                res.setdefault("ratios", []).append({"robot": name, "batch": b, "body_over_feet": ratio})
                print(f"{name:6s} batch {b:6d}: body+feet contacts run at {ratio:.2f}x the feet-only speed", flush=True)
        _write(res, out or paths.RESULTS_DIR / "bench" / "physics.json")
    return res


def _time_group(group, iters: int):
    """(seconds per iteration, compile_s, last metrics, state after, compiled step) of a group."""
    state = group.initial_state()
    t0 = time.time()
    compiled = train._compiled_step(group, state)
    compile_s = time.time() - t0
    state, m = compiled(state)
    jax.block_until_ready(m)
    t0 = time.time()
    for _ in range(iters):
        state, m = compiled(state)
    jax.block_until_ready(m)
    return (time.time() - t0) / iters, compile_s, jax.device_get(m), state, compiled


# bench train --profile: the parts of one iteration, each the difference of two compiled programs
PARTS = ("physics", "obs_ref_reward", "policy_forward", "ppo_update")
PROFILE_METHOD = (
    "five compiled programs timed interleaved on the same state each repetition (fastest of the reps "
    "each): the full step; its rollout; that rollout with the policy replaced by a constant action, "
    "each env's last one (env steps alone); the raw MJX physics of the same T x E steps (Env.physics, "
    "randomized models, that action held); its PPO update (GAE, epochs x minibatches) on a stored "
    "rollout. physics = physics program; obs_ref_reward = env steps - physics (observation, reference, "
    "rewards, pushes, auto-reset); policy_forward = rollout - env steps (actor and critic with the "
    "observation mapping, normalization and sampling); ppo_update = update program; rest = step - "
    "rollout - update (normalizer, clip sampling, metrics, less any overlap the whole step gains); "
    "shares are of the full step")


def _profile_programs(group):
    """The jitted programs ``profile_iteration`` times besides the step, each vmapped over the K cells
    as the step is: {name: (jitted, takes)}; takes "state" (state, bank) or "traj" (state, traj,
    last_value, key)."""
    prog = group.program
    env, T = prog.env, prog.cell.ppo.num_steps
    rate_map_of = (lambda maps: maps["phi_action"]) if prog.cell.method != "scratch" else (lambda maps: None)

    def env_steps(state, bank):
        """The rollout's env steps with a constant action in place of the policy's: each env's last
        action, held (data, so nothing of it folds into constants)."""
        probs = train._clip_probs(state.clip_fail, state.clip_weight)
        rate_map = rate_map_of(state.maps)
        action = state.env_state.last_action

        def one(es, _):
            obs = env.observe(es)
            es, reward, done, trunc, info = prog.env_step(bank, es, action, probs, rate_map)
            return es, {"obs": obs, "reward": reward, "done": done, "trunc": trunc, "terms": info["terms"],
                        "clip": info["clip"], "failed": info["failed"], "ep_len": info["episode_length"]}

        return jax.lax.scan(one, state.env_state, None, length=T)

    def physics(state, bank):
        """Env.physics alone for the same T steps, each env's last action held."""
        ctrl = jax.vmap(env.ctrl)(state.env_state.last_action)

        def one(es, _):
            return jax.vmap(lambda s, c: s.replace(data=env.physics(s, c)))(es, ctrl), None

        return jax.lax.scan(one, state.env_state, None, length=T)[0].data

    on_state = lambda f: jax.jit(jax.vmap(f, in_axes=(0, None)))  # noqa: E731
    return {"rollout": (on_state(prog.rollout), "state"), "env_steps": (on_state(env_steps), "state"),
            "physics": (on_state(physics), "state"), "update": (jax.jit(jax.vmap(prog.update)), "traj")}


def _lowered_chars(jitted, *args) -> int:
    """Characters of a program's lowered (StableHLO) text: the size of what XLA compiles."""
    return len(jitted.lower(*args).as_text())


def program_sizes(group, state) -> dict:
    """Lowered-text characters of the group's ``init`` and ``step`` programs."""
    return {"init": _lowered_chars(group.init_fn, group.keys, group.masks, group.clip_weight, group.hp, group.maps,
                                   group.bank, group.program.source),
            "step": _lowered_chars(group.step_fn, state, group.bank)}


def profile_iteration(group, state, step, reps: int = 5) -> dict:
    """Split one training iteration of ``group`` into PARTS by timing compiled programs that differ
    by one piece (PROFILE_METHOD). ``step``: the group's compiled step (it donates its input; the
    state it returns feeds the next repetition, so the other programs see training advance).
    Returns seconds per iteration, each part's seconds and share, the programs' times and sizes."""
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    bank = group.bank
    progs = _profile_programs(group)
    compiled, compile_s, chars = {}, {}, {}
    state = jax.block_until_ready(state)
    roll = None

    def args_of(takes):  # a "traj" program takes the rollout's (traj, last_value, key)
        return (state, roll[2], roll[3], roll[1]) if takes == "traj" else (state, bank)

    for name, (fn, takes) in progs.items():
        args = args_of(takes)
        t0 = time.perf_counter()
        lowered = fn.lower(*args)
        chars[name] = len(lowered.as_text())
        compiled[name] = lowered.compile()
        compile_s[name] = time.perf_counter() - t0
        out = jax.block_until_ready(compiled[name](*args))  # a first call outside the timing
        if name == "rollout":
            roll = out
    times = {k: [] for k in ("step", *progs)}
    for _ in range(reps):  # interleaved: a slow spell of the machine hits every program alike
        for name, (_, takes) in progs.items():
            args = args_of(takes)
            t0 = time.perf_counter()
            out = jax.block_until_ready(compiled[name](*args))
            times[name].append(time.perf_counter() - t0)
            if name == "rollout":
                roll = out
        t0 = time.perf_counter()
        state, m = step(state)  # last: it donates the state the others just read
        jax.block_until_ready((state, m))
        times["step"].append(time.perf_counter() - t0)
    t = {k: min(v) for k, v in times.items()}
    parts = {"physics": t["physics"], "obs_ref_reward": t["env_steps"] - t["physics"],
             "policy_forward": t["rollout"] - t["env_steps"], "ppo_update": t["update"]}
    rest = t["step"] - t["rollout"] - t["update"]
    cell = group.program.cell
    env_steps = cell.total_envs * cell.ppo.num_steps
    return {"method": PROFILE_METHOD, "reps": reps, "iteration_s": t["step"],
            "train_env_steps_per_s": env_steps / t["step"],
            "parts_s": parts, "shares": {k: v / t["step"] for k, v in parts.items()},
            "rest_s": rest, "rest_share": rest / t["step"],
            "physics_share": t["physics"] / t["step"],
            "program_s": t, "program_times_s": times,
            "program_noise_s": {k: max(v) - min(v) for k, v in times.items()},  # spread over the reps
            "compile_s": compile_s, "lowered_chars": chars}


def _profile_line(label: str, p: dict) -> str:
    names = {"physics": "physics", "obs_ref_reward": "obs/ref/reward", "policy_forward": "policy forward",
             "ppo_update": "PPO update"}
    parts = " + ".join(f"{names[k]} {p['parts_s'][k]:.4f} s ({100 * p['shares'][k]:.0f} %)" for k in PARTS)
    return (f"profile {label}: iteration {p['iteration_s']:.4f} s = {parts} + rest {p['rest_s']:.4f} s "
            f"({100 * p['rest_share']:.0f} %); parts are differences of compiled programs timed interleaved "
            f"(fastest of {p['reps']})")


# bench train --obs: the paper's observation window (EnvConfig defaults: 10 steps of history, 10
# future frames 0.1 s apart), the window of the task before it (5 steps, the next frame), or both
# side by side with their ratio, to state what the longer window costs.
OBS = {"paper": {}, "short": dict(history=5, future_frames=1, future_dt=0.02)}
OBS_CHOICES = ("paper", "short", "both")
RESET_CHOICES = ("step", "chunked", "both")


def bench_train(robot_name="g1", backbone="mlp", batches=(4096, 16384), iters=5, k_cells=3, out=None,
                num_steps=24, obs: str = "paper", vmap_only: bool = False, profile: bool = False,
                reps: int = 5, resets: str = "step") -> dict:
    """Training env-steps/s vs raw physics, compile time, K-vmapped vs sequential speedup, memory.
    ``vmap_only``: only the K-cells comparison (at the first batch size), so its two compilations fit
    one GPU call without the per-batch rows' (the 9-cell run at 512 envs did not, 2026-12-20).
    ``profile``: each row also gets ``profile_iteration``'s split (``reps`` interleaved repetitions)
    and the lowered sizes of the init and step programs. ``resets``: "step" (each env resets inside its
    step, as training does), "chunked" (ended episodes only, ``train.reset_chunk_for`` at a time) or
    "both" (rows of each, and their ratio)."""
    if obs not in OBS_CHOICES:
        raise ValueError(f"obs {obs!r}; valid: {', '.join(OBS_CHOICES)}")
    if resets not in RESET_CHOICES:
        raise ValueError(f"resets {resets!r}; valid: {', '.join(RESET_CHOICES)}")
    labels = [(o, rs) for o in (list(OBS) if obs == "both" else [obs])
              for rs in (("step", "chunked") if resets == "both" else (resets,))]
    r = robots.load(robot_name)
    motions = corpus.load(r, split="train")
    target = out or paths.RESULTS_DIR / "bench" / f"train_{robot_name}_{backbone}.json"
    res = {"env": _env_info(r), "robot": robot_name, "backbone": backbone, "rows": []}
    for E in ([] if vmap_only else batches):
        phys = physics_throughput(r, E)
        fps_of = {}
        for label, rs in labels:
            cell = train.Cell(source=robot_name, target=robot_name, backbone=backbone, num_envs=E,
                              ppo=ppo.PPOConfig(num_steps=num_steps), env=env_mod.EnvConfig(**OBS[label]))
            group = train.make_group([cell], motions=motions, reset_chunk="auto" if rs == "chunked" else 0)
            it_s, compile_s, m, state, step = _time_group(group, iters)
            fps = fps_of[label, rs] = E * num_steps / it_s
            row = {"batch": E, "obs": label, "resets": rs, "history": cell.env.history,
                   "future_frames": cell.env.future_frames,
                   "train_env_steps_per_s": fps, "iteration_s": it_s, "compile_s": compile_s,
                   "physics_control_steps_per_s": phys["control_steps_per_s"],
                   "ratio_train_to_physics": fps / phys["control_steps_per_s"], "peak_gib": _peak_gib(),
                   "reward_total": float(np.asarray(m["reward_total"])[0])}
            tag = f"{robot_name}/{backbone} E={E} obs={label}" + ("" if resets == "step" else f" resets={rs}")
            print(f"train {tag}: {fps / 1e3:.2f}k env-steps/s, physics "
                  f"{phys['control_steps_per_s'] / 1e3:.2f}k, ratio {row['ratio_train_to_physics']:.2f}, "
                  f"compile {compile_s:.1f} s, peak {row['peak_gib']} GiB", flush=True)
            res["rows"].append(row)
            _write(res, target)  # after every row (and before its profile), so a time limit keeps what was measured
            if profile:
                row["lowered_chars"] = program_sizes(group, state)
                row["profile"] = profile_iteration(group, state, step, reps)
                print(_profile_line(tag, row["profile"]), flush=True)
                _write(res, target)
            del state, step  # the next group's state need not share memory with this one's
        rs0 = labels[0][1]
        if ("short", rs0) in fps_of and ("paper", rs0) in fps_of:
            print(f"train {robot_name}/{backbone} E={E}: the paper's observation window runs at "
                  f"{fps_of['paper', rs0] / fps_of['short', rs0]:.2f}x the short window's speed", flush=True)
        if (labels[0][0], "chunked") in fps_of and (labels[0][0], "step") in fps_of:
            print(f"train {robot_name}/{backbone} E={E}: resetting ended episodes only runs at "
                  f"{fps_of[labels[0][0], 'chunked'] / fps_of[labels[0][0], 'step']:.2f}x resets in every step",
                  flush=True)
    if k_cells > 1:
        # K LoRA cells differing only in scope: one vmapped program vs K single-cell programs.
        E = batches[0]
        base = train.Cell(source=robot_name, target=robot_name, backbone=backbone, num_envs=E,
                          ppo=ppo.PPOConfig(num_steps=num_steps))
        src = train.make_group([base], motions=motions)
        st = src.initial_state()
        policy = jax.device_get(train.policy_tree(train._index(st, 0)))
        scopes = ["S1", "S7", "S9", "S2", "S3", "S4", "S5", "S6", "S8"][:k_cells]
        cells = [dataclasses.replace(base, method="lora", scope=s, source_ckpt="(in memory)") for s in scopes]
        t_vmap, c_vmap = _time_group(train.make_group(cells, motions=motions, source_policy=policy), iters)[:2]
        t_one, c_one = _time_group(train.make_group(cells[:1], motions=motions, source_policy=policy), iters)[:2]
        row = {"k_cells": k_cells, "batch": E, "vmapped_iteration_s": t_vmap, "single_iteration_s": t_one,
               "speedup_vs_sequential": k_cells * t_one / t_vmap, "compile_vmapped_s": c_vmap,
               "compile_single_s": c_one, "peak_gib": _peak_gib()}
        print(f"{k_cells} LoRA cells vmapped: {t_vmap:.3f} s/iter vs {t_one:.3f} s single -> "
              f"{row['speedup_vs_sequential']:.2f}x over sequential", flush=True)
        res["vmap"] = row
    _write(res, target)
    return res


def _write(res: dict, path) -> None:
    path = files.write_text(path, json.dumps(res, indent=1))
    print(f"wrote {path}")


def _cli_table(args) -> int:
    """``study bench table``: the Performance block (study.report.performance) printed, or written into
    ``--readme``'s performance markers."""
    body = performance.performance_markdown(args.bench_dirs.split(","), args.runs.split(","), args.tables.split(","))
    if not args.readme:
        print(body)
        return 0
    if not performance.update_readme(args.readme, body):
        begin, end = performance.MARKERS
        print(f"{args.readme}: no {begin} ... {end} markers to fill", file=sys.stderr)
        return 2
    print(f"performance   {args.readme} (from {args.bench_dirs} and the attempts under {args.runs})")
    return 0


def _cli(args) -> int:
    if args.what == "onnx":
        return _cli_onnx(args)
    if args.what == "table":
        return _cli_table(args)
    if args.file:
        raise ValueError(f"study bench {args.what}: takes no file (got {args.file}); files are for bench onnx")
    batches = [int(b) for b in args.batches.split(",")]
    if args.what == "physics":
        names = args.robots.split(",") if args.robots else list(robot_config.real_names())
        bench_physics(names, batches, args.steps, args.out, args.contacts)
    else:
        if args.vmap_only and args.k_cells < 2:
            raise ValueError(f"--vmap-only needs --k-cells 2 or more, got {args.k_cells}")
        if args.profile and args.vmap_only:
            raise ValueError("--profile splits the per-batch rows, which --vmap-only leaves out")
        bench_train(args.robot, args.backbone, batches, args.iters, args.k_cells, args.out, args.num_steps, args.obs,
                    args.vmap_only, args.profile, args.reps, args.resets)
    return 0


def _cli_onnx(args) -> int:
    """``study bench onnx FILE``: one ONNX policy step on one CPU thread (``study.export.onnx.bench_step``)."""

    if not args.file:
        raise ValueError("study bench onnx: name the ONNX policy file (study bench onnx FILE.onnx)")
    res = onnx_export.bench_step(args.file, calls=args.calls, threads=args.threads)
    print(onnx_export.format_bench(res))
    if args.out:
        _write(res, args.out)
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("bench", help="throughput: raw mjx.step (physics), the full training step (train), "
                                     "the time of one ONNX policy step on one CPU thread (onnx FILE), or the "
                                     "README's Performance block from the measurements (table)")
    p.add_argument("what", choices=("physics", "train", "onnx", "table"))
    p.add_argument("file", nargs="?", help="onnx: the ONNX policy file (study export-onnx)")
    p.add_argument("--calls", type=int, default=2000, help="onnx: timed policy steps")
    p.add_argument("--threads", type=int, default=1, help="onnx: onnxruntime CPU threads")
    p.add_argument("--robots", help="physics: comma list (default: every real robot)")
    p.add_argument("--robot", default="g1")
    p.add_argument("--backbone", default="mlp")
    p.add_argument("--batches", default="4096,16384,32768")
    p.add_argument("--steps", type=int, default=100, help="physics steps per timed scan")
    p.add_argument("--contacts", choices=CONTACTS, default="default",
                   help="physics: the built model (feet and body floor contacts), feet only, or both with their ratio")
    p.add_argument("--obs", choices=OBS_CHOICES, default="paper",
                   help="train: the paper's observation window, the short one of the task before, or both with their ratio")
    p.add_argument("--resets", choices=RESET_CHOICES, default="step",
                   help="train: resets inside every env's step (as training), of ended episodes only, or both")
    p.add_argument("--iters", type=int, default=5, help="timed training iterations")
    p.add_argument("--num-steps", type=int, default=24, help="rollout length per iteration")
    p.add_argument("--k-cells", type=int, default=3, help="cells vmapped together for the speedup figure")
    p.add_argument("--vmap-only", action="store_true",
                   help="train: only the K-cells comparison, at the first of --batches (no per-batch rows)")
    p.add_argument("--profile", action="store_true",
                   help="train: split each row's iteration into physics, observation/reference/reward, policy "
                        "forward and PPO update (differences of compiled programs timed interleaved)")
    p.add_argument("--reps", type=int, default=5, help="train --profile: interleaved repetitions of each program")
    p.add_argument("--out", help="JSON path (default results/bench/...)")
    p.add_argument("--bench-dirs", default="results/bench,results/gpu/bench",
                   help="table: comma list of folders of benchmark JSON files")
    p.add_argument("--runs", default="results/gpu",
                   help="table: comma list of results folders whose runs' training attempts are listed")
    p.add_argument("--tables", default=",".join(performance.TABLES),
                   help="table: comma list of " + ", ".join(performance.TABLES) + " (default: all)")
    p.add_argument("--readme", help="table: write the block between this file's performance markers")
    p.set_defaults(func=_cli)
