"""``study pretrain`` and ``study adapt``: one cell trained from the command line (``--set KEY=VAL``)."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np

from study import paths
from study.policy import peft as peft_mod
from study.rl import checkpoint, devices as devices_mod, policy_file
from study.rl.cell import ALIGN_MODES, BACKBONES, Cell, TASK_VERSION
from study.rl.train import STATUS, make_group, train_group, training_clips
from study.robots import model as robots_mod


def _cli_value(s: str):
    """A --set value: JSON when it parses (numbers, true/false, [64, 64]), else the string."""
    try:
        return json.loads(s)
    except json.JSONDecodeError:
        return s


def _apply_sets(d: dict, sets) -> dict:
    """Apply ``--set KEY=VALUE`` overrides (dotted keys: ppo.lr, net.hidden, env.history) to a cell dict."""
    for item in sets or ():
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE (e.g. ppo.lr=3e-4)")
        key, val = item.split("=", 1)
        parts = key.strip().split(".")
        node = d
        for i, p in enumerate(parts[:-1]):
            if not isinstance(node.get(p), dict):
                raise ValueError(f"--set {key}: {'.'.join(parts[:i + 1])!r} is not a settings table; "
                                 f"valid here: {', '.join(sorted(node))}")
            node = node[p]
        if parts[-1] not in node:
            raise ValueError(f"--set {key}: unknown setting; valid here: {', '.join(sorted(node))}")
        node[parts[-1]] = _cli_value(val)
    return d


def _int_list(s: str) -> list:
    return [int(x) for x in s.split(",") if x.strip()]


def _single_run(cell: Cell, run_dir: Path, out: Path, args, label: str) -> int:
    """Train one cell with make_group/train_group: progress bar, per-iteration metrics, resumable."""
    import os
    import shutil
    import sys

    from tqdm import tqdm

    run_dir = Path(run_dir)
    if args.fresh and run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "cell.json").write_text(json.dumps(cell.to_dict(), indent=1))
    print(f"{label}: {cell.pair} {cell.backbone} {cell.method}"
          + (f" rank {cell.rank} scope {cell.scope}" if cell.method == "lora" else "")
          + f", {cell.iterations} iterations x {cell.total_envs} envs x {cell.ppo.num_steps} steps; run folder {run_dir}",
          flush=True)
    motions, corpus_digest = training_clips(cell)  # the clips make_train would load
    print(f"training corpus {corpus_digest}: {len(motions)} '{cell.motions}' clips of {cell.target}", flush=True)
    group = make_group([cell], motions=motions)
    n_dev = jax.device_count()
    if cell.gpus > 1 and n_dev > 1:
        devices, note = devices_mod.devices_for(cell)
        group = devices_mod.shard_group(group, devices)
        print(f"sharding {cell.total_envs} environments over {len(devices)} devices", flush=True)
    elif cell.gpus > n_dev:
        print(f"asked for {cell.gpus} GPUs, {n_dev} device(s) present: {cell.total_envs} environments on "
              f"{n_dev} device(s)", flush=True)
    counts = group.program.params_count
    print(f"trainable parameters {counts['trainable']:,} of {counts['total']:,} ({counts['trainable_pct']:.2f} %)",
          flush=True)
    bar = tqdm(total=cell.iterations, desc=label, dynamic_ncols=True, disable=args.no_progress)
    every = max(1, args.log_every)

    def on_it(it, m):
        bar.update(it - bar.n)
        vals = {k: float(np.asarray(v)[0]) for k, v in m.items()}
        bar.set_postfix(reward=f"{vals['reward_total']:.3f}", joint=f"{vals['reward_joint_pos']:.3f}",
                        kl=f"{vals['kl']:.4f}", refresh=False)
        if it % every == 0 or it == cell.iterations:
            bar.write(f"it {it:5d}  reward {vals['reward_total']:.4f}  joint_pos {vals['reward_joint_pos']:.4f}  "
                      f"body_pos {vals['reward_body_pos']:.4f}  ep_len {vals['episode_length']:.1f}  "
                      f"value_loss {vals['value_loss']:.4f}  kl {vals['kl']:.5f}  lr {vals['lr']:.2e}")

    try:
        res = train_group(group, run_dir, iterations=cell.iterations, ckpt_every=args.ckpt_every, on_iteration=on_it,
                          resume=True, time_budget_s=args.time_budget)
    finally:
        bar.close()
    for p in res["policies"]:
        policy_file.set_corpus(p, corpus_digest)
    rows = [r for r in res["curves"] if r["iteration"] > 1] or res["curves"]
    fps = float(np.median([r["fps"] for r in rows])) if rows else float("nan")
    print(f"compile {res['compile_s']:.1f} s, wall {res['wall_s']:.1f} s, {fps:,.0f} env-steps/s", flush=True)
    if not res["finished"]:
        print(f"stopped at iteration {res['iteration']}/{cell.iterations} (time budget); run the same command "
              f"again to resume from {run_dir}", flush=True)
        if res["policies"]:
            print(f"policy as of iteration {res['iteration']}: {res['policies'][0]}", flush=True)
        return 3
    if res["status"][0] != 0:
        print(f"training stopped: {STATUS.get(int(res['status'][0]), 'failed')} (checkpoints in {run_dir})",
              file=sys.stderr)
        return 1
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    shutil.copyfile(res["policies"][0], tmp)
    os.replace(tmp, out)
    print(f"policy -> {out}", flush=True)
    return 0


def _run_dir_for(kind: str, name: str, cell: Cell, run_dir) -> Path:
    import hashlib

    if run_dir:
        return Path(run_dir)
    h = hashlib.sha1(json.dumps(cell.to_dict(), sort_keys=True).encode()).hexdigest()[:8]
    return paths.RESULTS_DIR / "runs" / f"{kind}-{name}-{h}"


def _cmd_pretrain(args) -> int:
    # a bad setting raises ValueError: study.cli prints it as one line (exit 2), --debug its traceback
    try:
        robots_mod.load(args.robot)  # an unknown robot fails here, before its run folder is made
        d = Cell(source=args.robot, target=args.robot, backbone=args.backbone, method="scratch").to_dict()
        d.update(num_envs=args.num_envs, iterations=args.iterations, seed=args.seed, gpus=args.gpus)
        if args.num_steps is not None:
            d["ppo"]["num_steps"] = args.num_steps
        if args.hidden is not None:
            d["net"]["hidden"] = _int_list(args.hidden)
        cell = Cell.from_dict(_apply_sets(d, args.set))
    except TypeError as e:
        raise ValueError(str(e)) from e
    out = args.out or paths.RESULTS_DIR / "checkpoints" / f"{args.robot}_{args.backbone}{checkpoint.SUFFIX}"
    run_dir = _run_dir_for("pretrain", f"{args.robot}_{args.backbone}", cell, args.run_dir)
    return _single_run(cell, run_dir, out, args, f"pretrain {args.robot}")


def _cmd_adapt(args) -> int:
    try:
        cfg = checkpoint.header(args.source)[0]
        for k in ("target", "backbone", "net", "env"):
            if k not in cfg:
                raise ValueError(f"{args.source}: not a policy checkpoint of this harness (no {k!r} in its config)")
        if cfg.get("task_version", 1) != TASK_VERSION:
            raise ValueError(f"{args.source}: policy trained on task version {cfg.get('task_version', 1)}, this "
                             f"harness runs version {TASK_VERSION}; train the source again")
        d = Cell().to_dict()
        d.update(source=cfg["target"], target=args.target, backbone=cfg["backbone"], method=args.method,
                 align=args.align, rank=args.rank, max_rank=max(args.max_rank, args.rank, args.critic_rank),
                 alpha=args.alpha, critic_rank=args.critic_rank, critic_alpha=args.critic_alpha,
                 scope=args.scope, data_fraction=args.data_fraction, num_envs=args.num_envs,
                 iterations=args.iterations, seed=args.seed, gpus=args.gpus, source_ckpt=str(args.source))
        d["net"] = cfg["net"]  # the network the source policy has
        for k in ("history", "future_frames", "future_dt"):  # what the source network reads
            d["env"][k] = cfg["env"][k]
        if args.num_steps is not None:
            d["ppo"]["num_steps"] = args.num_steps
        cell = Cell.from_dict(_apply_sets(d, args.set))
        cell.static_key()  # validates method, scope and ranks
        robots_mod.load(cell.target)  # an unknown robot fails here, before its run folder is made
    except TypeError as e:
        raise ValueError(str(e)) from e
    out = args.out or paths.RESULTS_DIR / "checkpoints" / f"{cell.source}2{cell.target}_{cell.method}{checkpoint.SUFFIX}"
    run_dir = _run_dir_for("adapt", f"{cell.source}2{cell.target}_{cell.method}", cell, args.run_dir)
    return _single_run(cell, run_dir, out, args, f"adapt {cell.pair}")


def _common_run_args(p) -> None:
    p.add_argument("--iterations", type=int, default=1000)
    p.add_argument("--num-envs", type=int, default=4096, help="environments per GPU")
    p.add_argument("--num-steps", type=int, default=None, help="rollout length per iteration (ppo.num_steps)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gpus", type=int, default=1, help="GPUs (total envs = num_envs x gpus, sharded over devices)")
    p.add_argument("--out", default=None, help="where the trained policy goes")
    p.add_argument("--run-dir", default=None, help="checkpoints and curves (default: results/runs/<kind>-<name>-<hash>)")
    p.add_argument("--ckpt-every", type=int, default=50)
    p.add_argument("--time-budget", type=float, default=None, metavar="SECONDS",
                   help="stop cleanly after this long (exit code 3); the same command resumes")
    p.add_argument("--fresh", action="store_true", help="delete the run folder and start over")
    p.add_argument("--log-every", type=int, default=1, help="print a metrics line every N iterations")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="any Cell setting, dotted for nested ones (ppo.lr=3e-4, net.hidden=[256,128]); repeatable")


def register_cli(subparsers) -> None:
    """``study pretrain`` (scratch on one robot) and ``study adapt`` (transfer a policy to a target)."""
    p = subparsers.add_parser("pretrain", help="train a source policy from scratch on one robot")
    p.add_argument("--robot", required=True)
    p.add_argument("--backbone", default="mlp", choices=BACKBONES)
    p.add_argument("--hidden", default=None, help="MLP widths, e.g. 512,256,128 (net.hidden)")
    _common_run_args(p)
    p.set_defaults(func=_cmd_pretrain)

    a = subparsers.add_parser("adapt", help="transfer a pretrained policy to a target robot (LoRA, adapter, ...)")
    a.add_argument("--source", required=True, metavar="CKPT", help="policy checkpoint (study pretrain --out)")
    a.add_argument("--target", required=True)
    a.add_argument("--method", default="lora", choices=[m for m in peft_mod.METHODS if m != "scratch"])
    a.add_argument("--align", default="aligned", choices=ALIGN_MODES)
    a.add_argument("--rank", type=int, default=peft_mod.PeftSpec.rank, help="actor LoRA rank (default: %(default)s)")
    a.add_argument("--alpha", type=float, default=peft_mod.PeftSpec.alpha, help="actor LoRA alpha (default: %(default)s)")
    a.add_argument("--critic-rank", type=int, default=peft_mod.PeftSpec.critic_rank,
                   help="critic LoRA rank (default: %(default)s)")
    a.add_argument("--critic-alpha", type=float, default=peft_mod.PeftSpec.critic_alpha,
                   help="critic LoRA alpha (default: %(default)s)")
    a.add_argument("--max-rank", type=int, default=peft_mod.PeftSpec.max_rank)
    a.add_argument("--scope", default="S7", help=f"one of {', '.join(peft_mod.SCOPES)}")
    a.add_argument("--data-fraction", type=float, default=1.0)
    _common_run_args(a)
    a.set_defaults(func=_cmd_adapt)
