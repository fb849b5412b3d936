"""Throughput benchmarks: raw batched ``mjx.step`` and the full training step, reported as ratios.

``study bench physics`` times a ``lax.scan`` of vmapped ``mjx.step`` per robot and batch.
``study bench train`` times one PPO iteration (rollout plus update) beside the raw
physics of the same model, settings and batch, the compile time, the speedup of K
cells vmapped in one program over the same K run one after another, and peak GPU
memory. Env-steps are 50 Hz control steps. Results go to results/bench/*.json with
the device, versions and physics settings beside every number.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from study import paths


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


def physics_throughput(robot, batch: int, steps: int = 100) -> dict:
    """Physics steps per second of a jitted scan of vmapped mjx.step (standing pose, PD hold)."""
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
    out = compiled(data)
    out.qpos.block_until_ready()
    t0 = time.time()
    out = compiled(out)
    out.qpos.block_until_ready()
    dt = time.time() - t0
    sps = batch * steps / dt
    return {"robot": robot.name, "batch": batch, "physics_steps_per_s": sps,
            "control_steps_per_s": sps / robot.physics.substeps, "compile_s": compile_s,
            "finite": bool(np.isfinite(np.asarray(out.qpos)).all())}


def bench_physics(robot_names, batches, steps=100, out=None) -> dict:
    from study import robots

    res = {"env": _env_info(), "rows": []}
    for name in robot_names:
        r = robots.load(name)
        res.setdefault("physics", dataclasses.asdict(r.physics))
        for b in batches:
            row = physics_throughput(r, b, steps)
            print(f"{name:6s} batch {b:6d}: {row['physics_steps_per_s'] / 1e3:8.1f}k physics steps/s "
                  f"({row['control_steps_per_s'] / 1e3:6.1f}k control steps/s), compile {row['compile_s']:.1f} s",
                  flush=True)
            res["rows"].append(row)
            _write(res, out or paths.RESULTS_DIR / "bench" / "physics.json")
    return res


def _time_group(group, iters: int):
    state = group.init(group.keys, group.masks, group.clip_weight)
    t0 = time.time()
    compiled = group.step.lower(state).compile()
    compile_s = time.time() - t0
    state, m = compiled(state)
    jax.block_until_ready(m)
    t0 = time.time()
    for _ in range(iters):
        state, m = compiled(state)
    jax.block_until_ready(m)
    return (time.time() - t0) / iters, compile_s, jax.device_get(m)


def bench_train(robot_name="g1", backbone="mlp", batches=(4096, 16384), iters=5, k_cells=3, out=None,
                num_steps=24) -> dict:
    """Training env-steps/s vs raw physics, compile time, K-vmapped vs sequential speedup, memory."""
    from study import checkpoint, motion, ppo, robots, train

    r = robots.load(robot_name)
    motions = motion.corpus(r, split="train")
    target = out or paths.RESULTS_DIR / "bench" / f"train_{robot_name}_{backbone}.json"
    res = {"env": _env_info(r), "robot": robot_name, "backbone": backbone, "rows": []}
    for E in batches:
        cell = train.Cell(source=robot_name, target=robot_name, backbone=backbone, num_envs=E,
                          ppo=ppo.PPOConfig(num_steps=num_steps))
        group = train.make_group([cell], motions=motions)
        it_s, compile_s, m = _time_group(group, iters)
        fps = E * num_steps / it_s
        phys = physics_throughput(r, E)
        row = {"batch": E, "train_env_steps_per_s": fps, "iteration_s": it_s, "compile_s": compile_s,
               "physics_control_steps_per_s": phys["control_steps_per_s"],
               "ratio_train_to_physics": fps / phys["control_steps_per_s"], "peak_gib": _peak_gib(),
               "reward_total": float(np.asarray(m["reward_total"])[0])}
        print(f"train {robot_name}/{backbone} E={E}: {fps / 1e3:.1f}k env-steps/s, physics "
              f"{phys['control_steps_per_s'] / 1e3:.1f}k, ratio {row['ratio_train_to_physics']:.2f}, "
              f"compile {compile_s:.1f} s, peak {row['peak_gib']} GiB", flush=True)
        res["rows"].append(row)
        _write(res, target)  # after every row, so a time limit keeps what was measured
    if k_cells > 1:
        # K LoRA cells differing only in scope: one vmapped program vs K single-cell programs.
        E = batches[0]
        base = train.Cell(source=robot_name, target=robot_name, backbone=backbone, num_envs=E,
                          ppo=ppo.PPOConfig(num_steps=num_steps))
        prog = train.make_train(base, motions=motions)
        from study import peft

        st = jax.jit(prog.init)(jax.random.key(0), peft.masks(base.peft_spec), jnp.ones(prog.n_clips))
        ck = paths.RESULTS_DIR / "bench" / f"_source_{robot_name}_{backbone}.npz"
        checkpoint.save(ck, jax.device_get(train.policy_tree(prog, st)), train.policy_config(base), 0)
        scopes = ["S1", "S7", "S9", "S2", "S3", "S4", "S5", "S6", "S8"][:k_cells]
        cells = [dataclasses.replace(base, method="lora", scope=s, source_ckpt=str(ck)) for s in scopes]
        t_vmap, c_vmap, _ = _time_group(train.make_group(cells, motions=motions), iters)
        t_one, c_one, _ = _time_group(train.make_group(cells[:1], motions=motions), iters)
        row = {"k_cells": k_cells, "batch": E, "vmapped_iteration_s": t_vmap, "single_iteration_s": t_one,
               "speedup_vs_sequential": k_cells * t_one / t_vmap, "compile_vmapped_s": c_vmap,
               "compile_single_s": c_one, "peak_gib": _peak_gib()}
        print(f"{k_cells} LoRA cells vmapped: {t_vmap:.3f} s/iter vs {t_one:.3f} s single -> "
              f"{row['speedup_vs_sequential']:.2f}x over sequential", flush=True)
        res["vmap"] = row
        ck.unlink(missing_ok=True)
    _write(res, target)
    return res


def _write(res: dict, path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(res, indent=1))
    tmp.replace(path)
    print(f"wrote {path}")


def _cli(args) -> int:
    batches = [int(b) for b in args.batches.split(",")]
    if args.what == "physics":
        from study import robots

        names = args.robots.split(",") if args.robots else list(robots.real_names())
        bench_physics(names, batches, args.steps, args.out)
    else:
        bench_train(args.robot, args.backbone, batches, args.iters, args.k_cells, args.out, args.num_steps)
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("bench", help="throughput: raw mjx.step (physics) or the full training step (train)")
    p.add_argument("what", choices=("physics", "train"))
    p.add_argument("--robots", help="physics: comma list (default: every real robot)")
    p.add_argument("--robot", default="g1")
    p.add_argument("--backbone", default="mlp")
    p.add_argument("--batches", default="4096,16384,32768")
    p.add_argument("--steps", type=int, default=100, help="physics steps per timed scan")
    p.add_argument("--iters", type=int, default=5, help="timed training iterations")
    p.add_argument("--num-steps", type=int, default=24, help="rollout length per iteration")
    p.add_argument("--k-cells", type=int, default=3, help="cells vmapped together for the speedup figure")
    p.add_argument("--out", help="JSON path (default results/bench/...)")
    p.set_defaults(func=_cli)
