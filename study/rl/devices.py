"""Device placement of a training group: which devices a cell runs on, and its state and
compiled step sharded over them (environments split on their axis, everything else replicated).

Duck-typed on ``train.Cell`` (``gpus``, ``total_envs``, ``num_envs``) and ``train.Group``
(``program``, ``keys``, ``masks``, ``clip_weight``, ``hp``, ``maps``) so that ``train`` can import it.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from study.rl import train


def devices_for(cell, devices=None) -> tuple[list, str]:
    """The devices a ``train.Cell``'s group runs on: up to ``cell.gpus`` of those present, dividing the env count.

    Returns (devices, note); the note says when fewer devices than asked are used (emulation:
    the cell still runs ``cell.total_envs`` environments, on what there is)."""
    avail = list(devices) if devices is not None else jax.devices()
    n = min(cell.gpus, len(avail))
    while n > 1 and cell.total_envs % n:
        n -= 1
    note = ""
    if n < cell.gpus:
        note = (f"asked for {cell.gpus} GPUs, {len(avail)} device(s) present: running {cell.total_envs} environments "
                f"({cell.num_envs} per GPU x {cell.gpus}) on {n} {avail[0].platform} device(s)")
    return avail[:n], note


def state_shardings(state, devices):
    """Shardings for a (K, ...) TrainState: env_state leaves split on their env axis (axis 1) over a
    1-D mesh of ``devices``, everything else (parameters, optimizer, normalizer, keys) replicated."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    mesh = Mesh(np.asarray(list(devices)), ("env",))
    rep = NamedSharding(mesh, P())
    split = NamedSharding(mesh, P(None, "env"))
    n = len(devices)

    def env_leaf(x):
        if len(x.shape) < 2 or x.shape[1] % n:
            raise ValueError(f"shard_state: env_state leaf of shape {x.shape} has no env axis divisible by {n} devices")
        return split

    out = jax.tree.map(lambda x: rep, state)
    return out.replace(env_state=jax.tree.map(env_leaf, state.env_state))


def shard_state(state, devices):
    """Place a group's TrainState on ``devices``: environments sharded on axis 1, the rest replicated."""
    return jax.device_put(state, state_shardings(state, devices))


def shard_group(group, devices):
    """The same ``train.Group`` with init/step compiled for ``devices`` (explicit in/out shardings, so the
    state stays sharded across iterations and a restored checkpoint is placed the same way)."""
    devices = list(devices)
    if len(devices) <= 1:
        return group
    vinit = jax.vmap(group.program.init, in_axes=train.INIT_AXES)
    abstract = jax.eval_shape(vinit, group.keys, group.masks, group.clip_weight, group.hp, group.maps, group.bank,
                              group.program.source)
    sh = state_shardings(abstract, devices)
    rep = NamedSharding(Mesh(np.asarray(devices), ("env",)), P())
    bank = jax.device_put(group.bank, rep)  # every device reads every clip
    init = jax.jit(vinit, out_shardings=sh)
    step = jax.jit(jax.vmap(group.program.step, in_axes=(0, None)), in_shardings=(sh, rep), out_shardings=(sh, rep),
                   donate_argnums=0)
    return dataclasses.replace(group, init_fn=init, step_fn=step, bank=bank)
