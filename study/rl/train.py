"""make_train(cell): the pure, compiled PPO iteration (rollout plus update) for one cell.

All Python-side work happens once in ``make_train``: robots, alignment, environment,
reference bank, networks, PEFT injection and the frozen partition. It returns pure
``init(key, masks) -> TrainState`` and ``step(state) -> (state, metrics)``. What
changes shapes is static (robot pair, backbone, method, max rank, env count);
seeds, scope and rank masks, clip weights (data fraction) and PPO numbers are data,
so ``jax.vmap(step)`` trains many cells in one program (see ``make_group``). The reference
bank (``env.Bank``) is an argument of both, ``init(key, masks, clip_weight, hp, bank)`` and
``step(state, bank)``: a corpus of any size is data to the compiled program, not a constant in it.

The target policy is the frozen source network, aligned: target observations go
through Phi into the source layout, the network (with its trainable modules) acts
in source joint space, and Phi+ brings the action back to the target's joints.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
import dataclasses
import json
import functools
import math
from pathlib import Path
import time
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from study import align as align_mod, files, paths, schema as obs_mod
from study.motions import corpus
from study.policy import nets, peft
from study.rl import checkpoint, env as env_mod, policy_file, ppo, rewards
from study.rl.cell import Cell
from study.rl.env import pytree_dataclass
from study.robots import model as robots_mod
from study.robots import config as robot_config


RESET_CHUNK_DIV = 16  # reset_chunk="auto": ended episodes reset E / 16 at a time (reset_chunk_for)
STATUS = {0: "ok", 1: "non-finite", 2: "diverged: KL", 3: "diverged: value loss"}


@pytree_dataclass
class TrainState:
    trainable: Any  # {"net": trainable half of the network (peft.partition), "log_std": (T,)}
    frozen: Any  # its frozen half: the base network and the PEFT masks (None leaves for scratch / full)
    opt_state: Any  # optax chain state; its injected hyperparameters hold the learning rates (data)
    norm: Any  # observation normalizer over {"prop", "ref", "priv"}
    env_state: Any  # batched EnvState (E, ...)
    clip_fail: jax.Array  # (C,) EMA of the failure rate per clip (adaptive sampling)
    clip_weight: jax.Array  # (C,) data-fraction mask (1 = clip used for training)
    hp: Any  # PPO numbers of the cell's phase (data)
    maps: Any  # the cell's alignment as data (alignment_maps): aligned and unaligned cells share a program
    key: jax.Array
    iteration: jax.Array  # () int32
    env_steps: jax.Array  # () float32 (int32 overflows at 2^31)
    bad_kl: jax.Array  # () int32: consecutive iterations with KL above ppo.diverge_kl
    status: jax.Array  # () int32: STATUS (0 ok; else the cell stopped, its parameters kept)


@dataclass(frozen=True)
class Program:
    """What make_train builds: pure functions plus the static facts a caller needs."""

    cell: Cell
    init: Any  # (key, masks, clip_weight, hp, maps, bank, source) -> TrainState
    step: Any  # (TrainState, bank) -> (TrainState, metrics): rollout, then update, then bookkeeping
    rollout: Any  # (TrainState, bank) -> (env_state, key, traj, last_value): the step's rollout (T x E env steps)
    update: Any  # (TrainState, traj, last_value, key) -> (trainable, opt_state, metrics): its PPO update
    act: Any  # (trainable, frozen, norm, obs, key|None) -> target action (deterministic if key None)
    env: env_mod.Env
    env_step: Any  # (bank, env_state (E, ...), actions (E, N), clip_probs, rate_map) -> Env.step's returns, batched
    bank: env_mod.Bank  # the cell's clips (the argument init and step take)
    source: Any  # the pretrained source's policy tree (init's argument, not a constant of its program); None for scratch
    net_spec: nets.NetSpec
    alignment: Any  # this cell's align.Alignment
    maps: Any  # its alignment_maps (what init takes; act uses them)
    robots: tuple  # (source, target) Robot
    n_clips: int
    clip_names: tuple
    params_count: dict
    hp: Any  # this cell's PPO numbers (ppo.hparams of its phase)


def alignment_maps(al) -> dict:
    """An ``align.Alignment`` as the arrays the program reads, so they are data: ``phi`` (T, N) and
    ``phi_action`` (T, N) map target observations into the source layout (rad; action units),
    ``phi_action_plus`` (N, T) maps the source's action back, ``act_mask`` (T,) marks the source
    dims that act on the target (1) and those that act on nothing (0: out of the policy's loss)."""
    return {"phi": jnp.asarray(al.Phi, jnp.float32), "phi_action": jnp.asarray(al.Phi_action, jnp.float32),
            "phi_action_plus": jnp.asarray(al.Phi_action_plus, jnp.float32),
            "act_mask": jnp.asarray((np.abs(al.Phi_plus).sum(0) > 0).astype(np.float32))}


def clip_weights(n_clips: int, fraction: float, seed: int = 0) -> np.ndarray:
    """Deterministic data-fraction mask: keep ceil(fraction * C) clips chosen by a fixed permutation."""
    keep = max(1, math.ceil(fraction * n_clips - 1e-9))
    order = np.random.default_rng(seed).permutation(n_clips)
    w = np.zeros(n_clips, np.float32)
    w[order[:keep]] = 1.0
    return w


def load_motions(robot, split: str, motions_dir=None):
    """A cell's training clips (``corpus.load``). A real robot whose clips would be synthetic while a
    motion corpus is present (its retargeted clips not built yet) is an error naming the command
    that builds them: training it on the stand-in corpus would change what every number means.
    Without any motion corpus (a fresh machine) the synthetic corpus is the embedded default."""
    clips = corpus.load(robot, split=split, motions_dir=motions_dir)
    real = robot.name in robot_config.real_names()
    if real and paths.motions_dir(motions_dir) is not None and all(m.source.startswith("synthetic:") for m in clips):
        raise ValueError(f"{robot.name}: no real or retargeted '{split}' clips (looked in the motion corpus and "
                         f"{corpus.cache_dir(robot.name, split)}); build them with `study motions retarget "
                         f"--source g1 --target {robot.name}`")
    return clips


def training_clips(cell: Cell) -> tuple[list, str]:
    """The clips a cell trains on, loaded as ``make_train`` loads them (``load_motions``), and their
    corpus digest (``corpus.digest``): hand the clips to ``make_group`` so the digest is of its bank."""
    motions = load_motions(robots_mod.load(cell.target), cell.motions)
    return motions, corpus.digest(motions)


def _labels(trainable):
    """Optimizer group of each trainable leaf: the actor's network and log-std, the critic's network."""
    net = trainable["net"]
    return {"net": nets.ActorCritic(actor=jax.tree.map(lambda _: "actor", net.actor),
                                    critic=jax.tree.map(lambda _: "critic", net.critic)),
            "log_std": "actor"}


def reset_chunk_for(num_envs: int) -> int:
    """How many ended episodes the rollout resets at a time (``Env.reset_done``): E / 16, at least 1."""
    return max(1, num_envs // RESET_CHUNK_DIV)


def make_train(cell: Cell, motions=None, robots_override=None, source_policy=None, reset_chunk=0) -> Program:
    """Build everything for one cell and return its pure init/step functions.

    ``motions``: the target's clips (default: its ``cell.motions`` corpus); ``robots_override``:
    (source, target) Robot objects; ``source_policy``: the source's policy tree (default: read
    from ``cell.source_ckpt``) for transfer cells; ``reset_chunk``: 0 (default): every env builds a
    fresh episode inside its step and keeps it where its episode ended; N > 0 (or "auto":
    ``reset_chunk_for``): ended episodes reset after the batch's step, N per loop pass, only they
    computing one (Env.reset_done; the same resets, a larger program: measured by ``study bench
    train --resets both`` before it becomes the default).
    """
    src = robots_mod.load(cell.source) if robots_override is None else robots_override[0]
    tgt = robots_mod.load(cell.target) if robots_override is None else robots_override[1]
    al = align_mod.make(src, tgt, mode=cell.align, action_units=cell.action_units)
    own_maps = alignment_maps(al)  # this cell's; a group's members pass theirs as data (TrainState.maps)
    # a transfer cell's action-rate penalty is taken in its policy's (the source's) action units:
    # maps["phi_action"] as data in env.step; a scratch cell's in its robot's own (no map)
    transfer = cell.method != "scratch"
    env = env_mod.make_env(tgt, cell.env)
    if motions is None:
        motions = load_motions(tgt, cell.motions)
    bank = env_mod.make_bank(tgt, motions)
    n_clips = len(motions)
    t_dim = src.num_joints
    nc = cell.net
    spec = policy_file.net_spec(cell, src)
    pspec = cell.peft_spec
    E = cell.total_envs
    T = cell.ppo.num_steps
    reset_chunk = reset_chunk_for(E) if reset_chunk == "auto" else int(reset_chunk)
    cfg_ppo = cell.ppo
    hp_cell = ppo.hparams(cfg_ppo, cell.phase)
    # The frozen source stays frozen: a PEFT cell keeps the source's observation normalizer as it
    # is (it belongs to the frozen network); scratch and full fine-tuning update theirs.
    update_norm = not pspec.is_peft

    source_params = None
    if cell.method != "scratch":
        source_params = source_policy if source_policy is not None else \
            policy_file.load_source(cell.source_ckpt, cell, spec)
        source_params = jax.tree.map(jnp.asarray, source_params)

    # --------------------------------------------------------------- observation plumbing
    def to_source(o, maps):
        """Target observation terms -> source-layout {"prop", "ref", "priv"} (any leading axes)."""
        return obs_mod.to_source(o, maps["phi"], maps["phi_action"])

    def forward(trainable, frozen, o):
        model = eqx.combine(trainable["net"], frozen)
        return model.actor({"prop": o["prop"], "ref": o["ref"]}), model.critic({"priv": o["priv"], "ref": o["ref"]})

    def normalize(norm, o):
        return ppo.norm_apply(norm, o)

    def act(trainable, frozen, norm, o, key=None, maps=None):
        """Target action (N,) in the target's action units from its observation terms (``maps``:
        default this cell's alignment)."""
        maps = own_maps if maps is None else maps
        mean, _ = forward(trainable, frozen, normalize(norm, to_source(o, maps)))
        a_src = mean if key is None else ppo.gaussian_sample(key, mean, trainable["log_std"])
        return a_src @ maps["phi_action_plus"].T

    # --------------------------------------------------------------- init
    opt = ppo.make_optimizer(_labels)

    def init(key, masks, clip_weight, hp, maps, bank, source):
        # ``source``: the pretrained policy tree as data (a constant, it was 9.6 MB of an H1 init program)
        k_net, k_peft, k_env, k_next = jax.random.split(key, 4)
        if source is None:
            base = nets.init(k_net, spec)
            log_std = jnp.full((t_dim,), math.log(nc.init_std), jnp.float32)
        else:
            base = source["net"]
            log_std = source["log_std"]
        tr, fr = peft.partition(peft.adapt(k_peft, base, pspec, masks), pspec)
        trainable = {"net": tr, "log_std": log_std}
        probs = _clip_probs(jnp.zeros(n_clips), clip_weight)
        env_state = jax.vmap(lambda k: env.reset(bank, k, probs))(jax.random.split(k_env, E))
        shapes = to_source(jax.tree.map(lambda x: x[0], env.observe(env_state)), maps)
        norm = ppo.norm_init(jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, jnp.float32), shapes))
        if source is not None and "norm" in source:
            norm = source["norm"]
        opt_state = ppo.set_rates(opt.init(trainable), hp["lr"], hp["critic_lr"], hp["max_grad_norm"])
        return TrainState(trainable=trainable, frozen=fr, opt_state=opt_state, norm=norm,
                          env_state=env_state, clip_fail=jnp.zeros(n_clips), clip_weight=clip_weight,
                          hp=hp, maps=maps, key=k_next, iteration=jnp.zeros((), jnp.int32),
                          env_steps=jnp.zeros((), jnp.float32), bad_kl=jnp.zeros((), jnp.int32),
                          status=jnp.zeros((), jnp.int32))

    # --------------------------------------------------------------- rollout
    batched_forward = jax.vmap(forward, in_axes=(None, None, 0))

    def env_batch_step(bank, env_state, actions, probs, rate_map):
        """One step of the E envs (Env.step's returns, batched); ended episodes reset after it,
        ``reset_chunk`` at a time (Env.reset_done), or with 0 inside each env's step."""
        if not reset_chunk:
            return jax.vmap(env.step, in_axes=(None, 0, 0, None, None))(bank, env_state, actions, probs, rate_map)
        env_state, reward, done, trunc, info = jax.vmap(
            functools.partial(env.step, reset=False), in_axes=(None, 0, 0, None, None))(
            bank, env_state, actions, probs, rate_map)
        keys = info.pop("reset_key")
        return env.reset_done(bank, env_state, done, keys, probs, reset_chunk), reward, done, trunc, info

    def rollout(state: TrainState, bank):
        probs = _clip_probs(state.clip_fail, state.clip_weight)
        maps = state.maps
        rate_map = maps["phi_action"] if transfer else None
        obs_to_source = jax.vmap(lambda o: to_source(o, maps))

        def one(carry, _):
            env_state, key = carry
            key, k_act = jax.random.split(key)
            obs_raw = obs_to_source(env.observe(env_state))
            o = normalize(state.norm, obs_raw)
            mean, value = batched_forward(state.trainable, state.frozen, o)
            log_std = state.trainable["log_std"]
            a_src = ppo.gaussian_sample(k_act, mean, log_std)
            a_tgt = a_src @ maps["phi_action_plus"].T
            env_state, reward, done, trunc, info = env_batch_step(bank, env_state, a_tgt, probs, rate_map)
            final = normalize(state.norm, obs_to_source(info["final_obs"]))
            _, final_value = batched_forward(state.trainable, state.frozen, final)
            tr = {"obs": o, "obs_raw": obs_raw, "actions": a_src, "mean": mean,
                  "log_std": jnp.broadcast_to(log_std, mean.shape),
                  "log_prob": ppo.gaussian_log_prob(mean, log_std, a_src, maps["act_mask"]),
                  "value": value, "reward": reward, "done": done.astype(jnp.float32),
                  "trunc": trunc.astype(jnp.float32), "next_value": final_value, "terms": info["terms"],
                  "clip": info["clip"], "failed": info["failed"], "ep_len": info["episode_length"]}
            return (env_state, key), tr

        (env_state, key), traj = jax.lax.scan(one, (state.env_state, state.key), None, length=T)
        obs_last = normalize(state.norm, obs_to_source(env.observe(env_state)))
        _, last_value = batched_forward(state.trainable, state.frozen, obs_last)
        return env_state, key, traj, last_value

    # --------------------------------------------------------------- update
    def loss_fn(trainable, frozen, mb, hp, act_mask):
        mean, value = batched_forward(trainable, frozen, mb["obs"])
        return ppo.ppo_loss(mean, trainable["log_std"], value, mb, hp, act_mask)

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def update(state: TrainState, traj, last_value, key):
        hp = state.hp
        adv, ret = ppo.gae(traj["reward"] * hp["reward_scale"], traj["value"], traj["done"], traj["trunc"],
                           last_value, hp["gamma"], hp["lam"], next_values=traj["next_value"])
        batch = {"obs": traj["obs"], "actions": traj["actions"], "mean": traj["mean"], "log_std": traj["log_std"],
                 "log_prob": traj["log_prob"], "value": traj["value"], "advantages": adv, "returns": ret}
        batch = jax.tree.map(lambda x: x.reshape((T * E,) + x.shape[2:]), batch)

        def upd(carry, mb):
            trainable, opt_state = carry
            (loss, m), grads = grad_fn(trainable, state.frozen, mb, hp, state.maps["act_mask"])
            gnorm = optax.tree.norm(grads)
            lr = ppo.actor_lr(opt_state)
            updates, opt_state = opt.update(grads, opt_state, trainable)
            trainable = optax.apply_updates(trainable, updates)
            # adaptive KL rule on the actor's rate (and the critic's where it follows the actor)
            new_lr = ppo.adapt_lr(lr, m["approx_kl"], hp)
            critic = jnp.where(hp["critic_follows"] > 0, new_lr, ppo.critic_lr(opt_state))
            opt_state = ppo.set_rates(opt_state, new_lr, critic)
            return (trainable, opt_state), dict(m, loss=loss, grad_norm=gnorm, lr_used=lr)

        (trainable, opt_state), metrics = ppo.minibatch_epochs(
            key, batch, cfg_ppo.epochs, cfg_ppo.minibatches, upd, (state.trainable, state.opt_state))
        return trainable, opt_state, metrics

    def step(state: TrainState, bank):
        t0_env = state.env_state
        env_state, key, traj, last_value = rollout(state, bank)
        key, k_upd = jax.random.split(key)
        trainable, opt_state, m = update(state, traj, last_value, k_upd)
        norm = state.norm
        if update_norm:
            norm = ppo.norm_update(state.norm, jax.tree.map(lambda x: x.reshape((T * E,) + x.shape[2:]),
                                                            traj["obs_raw"]))
        # Adaptive clip sampling: EMA of failures per clip over the episodes that ended.
        ends = jax.ops.segment_sum(traj["done"].reshape(-1), traj["clip"].reshape(-1), n_clips)
        fails = jax.ops.segment_sum((traj["failed"] & (traj["done"] > 0)).reshape(-1).astype(jnp.float32),
                                    traj["clip"].reshape(-1), n_clips)
        rate = jnp.where(ends > 0, fails / jnp.maximum(ends, 1.0), state.clip_fail)
        clip_fail = 0.9 * state.clip_fail + 0.1 * rate
        finite = jnp.all(jnp.array([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(trainable)])) \
            & jnp.isfinite(m["loss"]) & jnp.isfinite(m["grad_norm"])
        # Divergence that stays finite: a KL far above its target for several iterations in a row, or
        # a value loss far outside what returns of this scale allow. The cell stops alone, as for NaN.
        bad_kl = jnp.where(m["approx_kl"] > state.hp["diverge_kl"], state.bad_kl + 1, 0)
        code = jnp.where(~finite, 1, jnp.where(bad_kl >= state.hp["diverge_iters"], 2,
                                               jnp.where(m["value_loss"] > state.hp["diverge_value_loss"], 3, 0)))
        code = jnp.where(state.status != 0, state.status, code)
        ok = (code == 0)
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)  # noqa: E731
        new = state.replace(
            trainable=keep(trainable, state.trainable), opt_state=keep(opt_state, state.opt_state),
            norm=keep(norm, state.norm), env_state=keep(env_state, t0_env), clip_fail=keep(clip_fail, state.clip_fail),
            key=key, iteration=state.iteration + 1, env_steps=state.env_steps + jnp.float32(T * E),
            bad_kl=bad_kl, status=code.astype(jnp.int32))
        dn = traj["done"]
        metrics = {
            "reward_total": traj["reward"].mean(),
            **{f"reward_{k}": traj["terms"][k].mean() for k in rewards.TERMS},
            "episode_length": jnp.sum(traj["ep_len"] * dn) / jnp.maximum(dn.sum(), 1.0),
            "done_frac": dn.mean(),
            "fail_frac": jnp.sum(traj["failed"] * dn) / jnp.maximum(dn.sum(), 1.0),
            "value_loss": m["value_loss"], "policy_loss": m["policy_loss"], "entropy": m["entropy"],
            # the adaptive rate moves every minibatch: "lr" is the mean of the rates this iteration's
            # steps were taken at, "lr_last" the one the next iteration starts from
            "kl": m["approx_kl"], "lr": m["lr_used"], "lr_last": ppo.actor_lr(new.opt_state),
            "grad_norm": m["grad_norm"], "action_std": jnp.exp(trainable["log_std"]).mean(), "status": new.status,
        }
        return new, metrics

    counts = peft.count_params(spec, pspec)
    counts["trainable"] += t_dim  # log_std
    counts["total"] += t_dim
    counts["trainable_pct"] = 100.0 * counts["trainable"] / counts["total"]
    return Program(cell=cell, init=init, step=step, rollout=rollout, update=update, act=act, env=env,
                   env_step=env_batch_step, bank=bank,
                   source=source_params, net_spec=spec, alignment=al, maps=own_maps, robots=(src, tgt), n_clips=n_clips,
                   clip_names=tuple(m.name for m in motions), params_count=counts, hp=hp_cell)


def _clip_probs(clip_fail, clip_weight):
    """Sampling distribution over clips: proportional to failure rate plus a floor, masked by data fraction."""
    p = clip_weight * (clip_fail + 0.2)
    return p / jnp.maximum(p.sum(), 1e-8)


# init's vmap axes: keys, masks, clip weights, PPO numbers and maps per cell; the bank and the source shared
INIT_AXES = (0, 0, 0, 0, 0, None, None)


@dataclass(frozen=True)
class Group:
    """K cells that share one compiled program: state and metrics carry a leading K axis."""

    cells: tuple
    program: Program
    init_fn: Any  # jitted vmapped init: (keys (K,), masks, clip_weight (K, C), hp, maps (K, ...), bank, source) -> TrainState (K, ...)
    step_fn: Any  # jitted vmapped step: (state (K, ...), bank) -> (state, metrics (K,)); the state is donated
    bank: Any  # the clips both take (one for all K cells)
    masks: Any
    clip_weight: Any
    keys: Any
    hp: Any  # (K,) PPO numbers per cell
    maps: Any  # (K, ...) each cell's alignment_maps

    def init(self, keys, masks, clip_weight, hp, maps=None):
        return self.init_fn(keys, masks, clip_weight, hp, self.maps if maps is None else maps, self.bank,
                            self.program.source)

    def step(self, state):
        return self.step_fn(state, self.bank)

    def initial_state(self):
        return self.init(self.keys, self.masks, self.clip_weight, self.hp)


def group_data(cells, program: Program) -> dict:
    """The per-cell data of a group, stacked on a leading axis: masks, clip weights, keys, PPO numbers
    and alignment maps (each cell's ``align`` and ``action_units`` on the program's robot pair)."""
    stack = lambda xs: jax.tree.map(lambda *x: jnp.stack(x), *xs)  # noqa: E731
    src, tgt = program.robots
    maps = [program.maps if (c.align, c.action_units) == (program.cell.align, program.cell.action_units)
            else alignment_maps(align_mod.make(src, tgt, mode=c.align, action_units=c.action_units)) for c in cells]
    return {"masks": stack([peft.masks(c.peft_spec) for c in cells]),
            "clip_weight": jnp.asarray(np.stack([clip_weights(program.n_clips, c.data_fraction) for c in cells])),
            "keys": jnp.stack([jax.random.key(c.seed) for c in cells]),
            "hp": stack([ppo.hparams(c.ppo, c.phase) for c in cells]), "maps": stack(maps)}


def make_group(cells, motions=None, source_policy=None, reset_chunk: int = 0) -> Group:
    """One vmapped program for cells that differ only in data (seed, scope, rank, data fraction, PPO
    numbers, alignment mode and action units). ``reset_chunk``: make_train's (0: resets inside each
    env's step)."""
    cells = tuple(cells)
    keys = {c.static_key() for c in cells}
    if len(keys) != 1:
        raise ValueError("make_group: cells differ in static settings (robot pair, backbone, method, sizes); "
                         "group them with study.sweep.group_cells")
    prog = make_train(cells[0], motions=motions, source_policy=source_policy, reset_chunk=reset_chunk)
    init = jax.jit(jax.vmap(prog.init, in_axes=INIT_AXES))
    step = jax.jit(jax.vmap(prog.step, in_axes=(0, None)), donate_argnums=0)
    return Group(cells=cells, program=prog, init_fn=init, step_fn=step, bank=prog.bank, **group_data(cells, prog))


# What a learner checkpoint keeps of the state. Not the frozen half (the source's base network and the
# PEFT masks): the group's initial_state rebuilds it from the source, bit for bit, so a LoRA run's
# checkpoint is its wrappers and their optimizer state (6.7 MB a G1 -> H1 run, not ~17: a GPU call's
# checkpoints must come back in 64 MiB). Files written before kept it ("frozen" absent from their
# config): they are read with it.
LEARNER_FIELDS = ("trainable", "opt_state", "norm", "clip_fail", "key", "iteration", "env_steps", "bad_kl",
                  "status")


# What of an environment's mjx.Data the next mjx.step reads (the rest it recomputes): enough for a
# resumed run to continue bit for bit.
DATA_FIELDS = ("qpos", "qvel", "ctrl", "act", "qacc_warmstart", "time")


ENV_STATE_MAX_MB = 16.0  # larger environment states (thousands of environments) are not checkpointed


def _env_tree(env_state) -> dict:
    tree = {f.name: getattr(env_state, f.name) for f in dataclasses.fields(env_state) if f.name != "data"}
    tree["key"] = jax.random.key_data(tree["key"])
    tree["data"] = {k: getattr(env_state.data, k) for k in DATA_FIELDS}
    return tree


def env_state_mb(state: TrainState) -> float:
    """Size of the checkpointed environment state (MB)."""
    return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(_env_tree(state.env_state))) / 1e6


def learner_tree(state: TrainState, with_env: bool = True, with_frozen: bool = False) -> dict:
    """The part of the state a checkpoint keeps; ``with_env`` adds the environments (what the next
    physics step reads, the observation history and the keys), so a resume continues bit for bit;
    ``with_frozen`` the frozen half (files of the layout before: LEARNER_FIELDS)."""
    tree = {k: getattr(state, k) for k in LEARNER_FIELDS}
    if with_frozen:
        tree["frozen"] = state.frozen
    tree["key"] = jax.random.key_data(tree["key"])
    if with_env:
        tree["env"] = _env_tree(state.env_state)
    return tree


def restore_learner(state: TrainState, tree: dict) -> TrainState:
    """Put a checkpoint's learner tree (loaded with ``like=learner_tree(state, with_env)``) back into state;
    without an ``env`` entry the environments keep their fresh reset (as rsl_rl resumes)."""
    tree = _placed_like(learner_tree(state, "env" in tree, "frozen" in tree), tree)
    tree["key"] = jax.random.wrap_key_data(tree["key"])
    new = state.replace(**{k: tree[k] for k in (*LEARNER_FIELDS, "frozen") if k in tree})
    if "env" in tree:
        env = dict(tree["env"])
        env["key"] = jax.random.wrap_key_data(env["key"])
        data = state.env_state.data.replace(**env.pop("data"))
        new = new.replace(env_state=state.env_state.replace(data=data, **env))
    return new


def _placed_like(template, tree):
    """``tree``'s values with ``template``'s dtypes and placement (a sharded state stays sharded), so
    the restored state is the same program input as a fresh one: no retrace, no recompile."""
    return jax.tree.map(lambda t, x: jax.device_put(jnp.asarray(x, t.dtype), t.sharding), template, tree)


def policy_tree(state: TrainState) -> dict:
    """What a deployed or transferred policy needs: the (adapted) networks, the std, the normalizer."""
    return {"net": eqx.combine(state.trainable["net"], state.frozen), "log_std": state.trainable["log_std"],
            "norm": state.norm}


def _index(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def train_group(group: Group, run_dir, iterations: int | None = None, ckpt_every: int = 50,
                on_iteration=None, resume: bool = True, time_budget_s: float | None = None,
                log=print) -> dict:
    """Run a group for its iterations (resuming from run_dir's checkpoint), saving checkpoints and policies.

    Returns {"curves": list of per-(cell, iteration) metric dicts, "compile_s", "wall_s" (this
    call's), "status": per-cell list, "policies": paths, "finished": bool, "resumed_from"}.
    ``on_iteration(it, metrics)`` is called on the host after each iteration (progress bars, wandb);
    ``log`` gets one line when the run resumes.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    cells = group.cells
    K = len(cells)
    total = iterations or max(c.iterations for c in cells)
    t_start = time.time()
    state = group.initial_state()
    with_env = env_state_mb(state) <= ENV_STATE_MAX_MB
    start_it = 0
    ck = checkpoint.latest(run_dir) if resume else None
    if ck is not None:
        saved = checkpoint.header(ck)[0]
        if saved.get("task_version", 1) != group.cells[0].task_version:
            raise ValueError(f"{ck}: a run of task version {saved.get('task_version', 1)}, this cell trains "
                             f"version {group.cells[0].task_version}; delete {run_dir} to start it again")
        saved_env = bool(saved.get("env_state", False))
        saved_frozen = saved.get("frozen") != "rebuilt"
        tree, _, start_it, _ = checkpoint.load(ck, like=jax.device_get(learner_tree(state, saved_env, saved_frozen)))
        state = restore_learner(state, tree)
        if log is not None:
            log(f"{run_dir.name}: resuming from iteration {start_it} ({ck.name}"
                + ("" if saved_env else "; environments start from a fresh reset: the checkpoint holds no "
                   "environment state") + ")")
    curves_path = run_dir / "curves.jsonl"
    rows = []
    if curves_path.exists() and ck is not None:
        rows = [r for r in map(json.loads, curves_path.read_text().splitlines()) if r["iteration"] <= start_it]
    t0 = time.time()
    compiled = _compiled_step(group, state)
    compile_s = time.time() - t0
    it = start_it
    while it < total:
        t_it = time.time()
        state, metrics = compiled(state)
        metrics = jax.device_get(metrics)
        dt = time.time() - t_it
        it += 1
        env_steps = cells[0].total_envs * cells[0].ppo.num_steps
        for k in range(K):
            row = {"member": k, "seed": cells[k].seed, "iteration": it, "env_steps": it * env_steps,
                   "fps": env_steps / dt, "iter_s": dt, **{m: float(v[k]) for m, v in metrics.items()}}
            rows.append(row)
        if on_iteration is not None:
            on_iteration(it, metrics)
        if it % ckpt_every == 0 or it == total:
            _save_run(run_dir, group, state, it, rows, with_env)
        if bool(np.all(metrics["status"] != 0)):
            _save_run(run_dir, group, state, it, rows, with_env)
            break
        # Stop before the budget runs out: the next iteration must fit, with a margin for the save.
        if time_budget_s is not None and time.time() - t_start + 1.5 * dt > time_budget_s:
            _save_run(run_dir, group, state, it, rows, with_env)
            break
    finished = it >= total or bool(np.all(np.asarray(jax.device_get(state.status)) != 0))
    status = np.asarray(jax.device_get(state.status)).tolist()
    policies = []
    # A run stopped by its time budget still leaves usable policies (as of iteration `it`, which
    # their checkpoint records); the same call again resumes and overwrites them at the end.
    if finished or it > start_it:
        for k, c in enumerate(cells):
            p = run_dir / f"policy_{k}{checkpoint.SUFFIX}"
            policy_file.save(p, jax.device_get(policy_tree(_index(state, k))), c, it,
                             extra={"status": int(status[k]), "status_reason": STATUS.get(int(status[k]), "?")})
            policies.append(str(p))
    return {"curves": rows, "compile_s": compile_s, "wall_s": time.time() - t_start, "status": status,
            "policies": policies, "finished": finished, "iteration": it, "state": state,
            "resumed_from": start_it if ck is not None else None}


# (the group's jitted step, the state's abstract values) -> its compiled executable, so train_group
# called again on the same group in this process (a resume, the next seed of a regrouped program)
# neither lowers nor compiles again. The key holds the step function, so its id is never reused;
# the oldest entries go first.
_COMPILED: "collections.OrderedDict[tuple, Any]" = collections.OrderedDict()


_COMPILED_MAX = 8


def _compiled_step(group: Group, state):
    """``state -> (state, metrics)``: the group's step compiled for this state, its bank bound."""
    args = (state, group.bank)
    key = (group.step_fn, jax.tree.structure(args), tuple(map(jax.typeof, jax.tree.leaves(args))))
    if key not in _COMPILED:
        _COMPILED[key] = group.step_fn.lower(*args).compile()
        while len(_COMPILED) > _COMPILED_MAX:
            _COMPILED.popitem(last=False)
    _COMPILED.move_to_end(key)
    exe, bank = _COMPILED[key], group.bank
    return lambda s: exe(s, bank)


def _save_run(run_dir: Path, group: Group, state, it: int, rows, with_env: bool) -> None:
    checkpoint.save(checkpoint.ckpt_path(run_dir, it), jax.device_get(learner_tree(state, with_env)),
                    {"cells": [c.to_dict() for c in group.cells], "env_state": with_env, "frozen": "rebuilt",
                     "task_version": group.cells[0].task_version}, it)
    checkpoint.prune(run_dir, keep=2)
    files.write_text(run_dir / "curves.jsonl", "".join(json.dumps(r) + "\n" for r in rows))
