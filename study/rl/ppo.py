"""The math of PPO as pure JAX functions: GAE, Gaussian policy, loss, adaptive-KL
learning rate, observation normalizer and the epoch/minibatch loop.

Nothing here knows about networks or environments: the trainer evaluates its
networks and passes the outputs in. Numeric hyperparameters travel as data
(`hparams(cfg, phase)`, and the optimizer's injected learning rates), so one compiled
program can run a vmapped sweep over them. The update is an optax chain
(`make_optimizer`).

Conventions (rsl_rl's, which the released Any2Any code builds on): the value loss
is the plain mean squared error (no 0.5 factor) weighted by `value_coef`; the KL
that drives the adaptive learning rate is the exact KL(old || new) between the
diagonal Gaussians of the rollout policy and the current one.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "Rates",
    "PPOConfig",
    "PHASES",
    "phase_of",
    "hparams",
    "make_optimizer",
    "set_rates",
    "actor_lr",
    "gae",
    "gaussian_log_prob",
    "gaussian_entropy",
    "gaussian_sample",
    "gaussian_kl",
    "ppo_loss",
    "adapt_lr",
    "norm_init",
    "norm_update",
    "norm_apply",
    "minibatch_epochs",
]

SCHEDULES = ("adaptive", "fixed")
PHASES = ("pretrain", "adapt")
# Fields that change shapes or program structure; everything else is data of the program.
STATIC_FIELDS = ("num_steps", "epochs", "minibatches")
LOG_2PI = math.log(2.0 * math.pi)


# --------------------------------------------------------------------------- config


def _positive(v, name: str) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v) \
            or v <= 0:
        raise ValueError(f"{name} must be a positive number, got {v!r}")


@dataclass(frozen=True)
class Rates:
    """Learning rates and gradient clip of one training phase.

    ``lr`` is the actor's initial rate, adapted between ``lr_min`` and ``lr_max`` by the KL
    rule (``kl_target``) when the schedule is adaptive. ``critic_lr=None``: the critic
    follows the actor's (adapted) rate; a number: the critic keeps that fixed rate.
    """

    lr: float
    lr_min: float
    lr_max: float
    critic_lr: float | None
    max_grad_norm: float
    kl_target: float = 0.01

    def check(self, where: str) -> None:
        for name in ("lr", "lr_min", "lr_max", "max_grad_norm", "kl_target"):
            _positive(getattr(self, name), f"{where}.{name}")
        if self.critic_lr is not None:
            _positive(self.critic_lr, f"{where}.critic_lr")
        if not self.lr_min <= self.lr <= self.lr_max:
            raise ValueError(f"{where}.lr {self.lr} outside its bounds [{where}.lr_min {self.lr_min}, "
                             f"{where}.lr_max {self.lr_max}]")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], base: "Rates", where: str) -> "Rates":
        names = tuple(f.name for f in dataclasses.fields(cls))
        bad = sorted(set(d) - set(names))
        if bad:
            raise ValueError(f"unknown {where} field(s) {bad}; valid: {', '.join(names)}")
        return dataclasses.replace(base, **d)


# rsl_rl-style settings for training from scratch (source policies, scratch baselines)
PRETRAIN_RATES = Rates(lr=1e-3, lr_min=1e-5, lr_max=1e-2, critic_lr=None, max_grad_norm=1.0)
# the released Any2Any code's fine-tuning settings (lora, adapter, prefix, full)
ADAPT_RATES = Rates(lr=5e-5, lr_min=2e-5, lr_max=2e-4, critic_lr=1e-3, max_grad_norm=0.1)


def phase_of(method: str) -> str:
    """Which ``Rates`` a method trains with: scratch pretrains, every other method adapts."""
    return "pretrain" if method == "scratch" else "adapt"


@dataclass(frozen=True)
class PPOConfig:
    """PPO settings (rsl_rl conventions). ``pretrain`` and ``adapt`` hold the learning rates and
    gradient clip of each phase (``phase_of(method)`` picks one); the rest is shared.

    Only ``num_steps``, ``epochs`` and ``minibatches`` shape the program; every other number
    is data (``hparams``), so cells that differ in them train as one vmapped program.
    """

    num_steps: int = 24  # rollout length per iteration (env-steps per env)
    epochs: int = 5
    minibatches: int = 4
    clip: float = 0.2
    value_clip: float = 0.2  # <= 0 disables value clipping
    gamma: float = 0.99
    lam: float = 0.95
    entropy_coef: float = 0.01
    value_coef: float = 1.0
    # The learner sees reward * reward_scale: the control period (s), so returns are per
    # second of motion as in Isaac Lab and mjlab, and values stay O(10) instead of O(100s).
    reward_scale: float = 0.02
    schedule: str = "adaptive"  # adaptive | fixed
    lr_factor: float = 1.5
    normalize_advantages: bool = True  # per minibatch
    # A run that diverges but stays finite ends as diverged: the KL above diverge_kl for
    # diverge_iters iterations in a row, or a value loss above diverge_value_loss (returns are
    # per second of motion, O(10), so a sane value loss is O(1)).
    diverge_kl: float = 1.0
    diverge_iters: int = 5
    diverge_value_loss: float = 1e4
    pretrain: Rates = PRETRAIN_RATES
    adapt: Rates = ADAPT_RATES

    def __post_init__(self):
        if self.schedule not in SCHEDULES:
            raise ValueError(f"unknown schedule {self.schedule!r}; valid: {', '.join(SCHEDULES)}")
        for name in ("num_steps", "epochs", "minibatches"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"ppo.{name} must be a positive int, got {v!r}")
        if not 0.0 < self.gamma <= 1.0 or not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"need 0 < ppo.gamma <= 1 and 0 <= ppo.lam <= 1, got {self.gamma}, {self.lam}")
        _positive(self.diverge_iters, "ppo.diverge_iters")
        if isinstance(self.diverge_iters, bool) or not isinstance(self.diverge_iters, (int, np.integer)):
            raise ValueError(f"ppo.diverge_iters must be a positive int, got {self.diverge_iters!r}")
        for name in ("clip", "reward_scale", "diverge_kl", "diverge_value_loss"):
            _positive(getattr(self, name), f"ppo.{name}")
        for name in ("entropy_coef", "value_coef"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"ppo.{name} must be >= 0, got {v!r}")
        if not self.lr_factor > 1.0:
            raise ValueError(f"ppo.lr_factor must be > 1, got {self.lr_factor!r}")
        for ph in PHASES:
            getattr(self, ph).check(f"ppo.{ph}")

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PPOConfig:
        """Build from a dict (``pretrain`` / ``adapt`` as sub-dicts over the defaults); unknown names
        raise ValueError listing the valid ones."""
        bad = sorted(set(d) - set(cls.names()))
        if bad:
            raise ValueError(f"unknown PPOConfig field(s) {bad}; valid: {', '.join(cls.names())}")
        d = dict(d)
        for ph in PHASES:
            if isinstance(d.get(ph), Mapping):
                d[ph] = Rates.from_dict(d[ph], PRETRAIN_RATES if ph == "pretrain" else ADAPT_RATES, f"ppo.{ph}")
        return cls(**d)

    def replace(self, **kw) -> PPOConfig:
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def rates(self, phase: str) -> Rates:
        if phase not in PHASES:
            raise ValueError(f"phase {phase!r}; valid: {', '.join(PHASES)}")
        return getattr(self, phase)


def hparams(cfg: PPOConfig, phase: str = "pretrain") -> dict[str, jax.Array]:
    """The numeric settings of ``phase`` as float32 scalars (data: vmappable over a sweep)."""
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    r = cfg.rates(phase)
    return {
        "clip": f(cfg.clip),
        "value_clip": f(cfg.value_clip),
        "gamma": f(cfg.gamma),
        "lam": f(cfg.lam),
        "entropy_coef": f(cfg.entropy_coef),
        "value_coef": f(cfg.value_coef),
        "max_grad_norm": f(r.max_grad_norm),
        "lr": f(r.lr),
        "critic_lr": f(r.lr if r.critic_lr is None else r.critic_lr),
        "critic_follows": f(1.0 if r.critic_lr is None else 0.0),
        "kl_target": f(r.kl_target),
        "lr_min": f(r.lr_min),
        "lr_max": f(r.lr_max),
        "lr_factor": f(cfg.lr_factor),
        "adaptive": f(1.0 if cfg.schedule == "adaptive" else 0.0),
        "normalize_advantages": f(1.0 if cfg.normalize_advantages else 0.0),
        "reward_scale": f(cfg.reward_scale),
        "diverge_kl": f(cfg.diverge_kl),
        "diverge_iters": f(cfg.diverge_iters),
        "diverge_value_loss": f(cfg.diverge_value_loss),
    }


# --------------------------------------------------------------------------- optimizer


def _adam():
    import optax

    return optax.inject_hyperparams(optax.adam)(learning_rate=1.0)


def make_optimizer(labels):
    """The update as an optax chain: global-norm clip, then Adam per group ("actor", "critic").

    ``labels``: a pytree (or function of the parameters) naming each trainable leaf's group.
    Learning rates and the clip norm are injected hyperparameters, i.e. arrays in the
    optimizer state: ``set_rates`` writes them (the adaptive-KL rule moves the actor's every
    minibatch), so they stay data of a vmapped program. Frozen parameters are not in the
    trained tree and carry no optimizer state.
    """
    import optax

    return optax.chain(optax.inject_hyperparams(optax.clip_by_global_norm)(max_norm=1.0),
                       optax.multi_transform({"actor": _adam(), "critic": _adam()}, labels))


def _group_state(opt_state, group: str):
    return opt_state[1].inner_states[group].inner_state


def _with_group(opt_state, group: str, **hyper):
    clip, multi = opt_state
    masked = multi.inner_states[group]
    inner = masked.inner_state
    inner = inner._replace(hyperparams={**inner.hyperparams, **hyper})
    states = {**multi.inner_states, group: masked._replace(inner_state=inner)}
    return (clip, multi._replace(inner_states=states))


def set_rates(opt_state, actor_lr=None, critic_lr=None, max_norm=None):
    """The optimizer state with new learning rates / clip norm (None leaves one as it is)."""
    if actor_lr is not None:
        opt_state = _with_group(opt_state, "actor", learning_rate=jnp.asarray(actor_lr, jnp.float32))
    if critic_lr is not None:
        opt_state = _with_group(opt_state, "critic", learning_rate=jnp.asarray(critic_lr, jnp.float32))
    if max_norm is not None:
        clip, multi = opt_state
        clip = clip._replace(hyperparams={**clip.hyperparams, "max_norm": jnp.asarray(max_norm, jnp.float32)})
        opt_state = (clip, multi)
    return opt_state


def actor_lr(opt_state):
    """The actor's current learning rate."""
    return _group_state(opt_state, "actor").hyperparams["learning_rate"]


def critic_lr(opt_state):
    return _group_state(opt_state, "critic").hyperparams["learning_rate"]


# --------------------------------------------------------------------------- GAE


def gae(rewards, values, dones, truncations, last_value, gamma, lam, next_values=None):
    """Generalized advantage estimation, time-major.

    rewards, values, dones, truncations: (T, B). `dones[t]` is 1 when the episode
    ended after step t for any reason; `truncations[t]` is 1 when it ended by time
    limit or clip end *without* failing (a truncation implies done). Terminations
    (done and not truncated) cut the bootstrap; truncations bootstrap with the value
    of the state the step reached, `next_values[t]` (T, B): the critic on the final
    observation before the auto-reset (only read where truncated). Without
    `next_values` the truncated step bootstraps with `values[t]` (rsl_rl's
    approximation). `last_value` (B,) is the value of the state after the last step.
    Returns (advantages, returns), both (T, B).
    """
    rewards = jnp.asarray(rewards, jnp.float32)
    values = jnp.asarray(values, jnp.float32)
    trunc = jnp.asarray(truncations, jnp.float32)
    done = jnp.maximum(jnp.asarray(dones, jnp.float32), trunc)
    term = done * (1.0 - trunc)
    # value of the next state in the rollout arrays: (T, B)
    v_next = jnp.concatenate([values[1:], jnp.asarray(last_value, jnp.float32)[None]], axis=0)
    v_trunc = values if next_values is None else jnp.asarray(next_values, jnp.float32)
    v_next = jnp.where(trunc > 0, v_trunc, v_next)
    deltas = rewards + gamma * (1.0 - term) * v_next - values  # (T, B)
    chain = gamma * lam * (1.0 - done)  # (T, B): 0 where the next step is a new episode

    def step(adv_next, x):
        delta, c = x
        adv = delta + c * adv_next
        return adv, adv

    _, adv = jax.lax.scan(step, jnp.zeros_like(values[0]), (deltas, chain), reverse=True)
    return adv, adv + values


# --------------------------------------------------------------------------- Gaussian policy


def _masked_sum(x, mask):
    """Sum over the last axis; ``mask`` (A,) keeps only the action dims that act (1) or not (0)."""
    return jnp.sum(x if mask is None else x * mask, axis=-1)


def gaussian_log_prob(mean, log_std, x, mask=None):
    """log N(x; mean, exp(log_std)^2), summed over the (masked) last action axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return _masked_sum(-0.5 * z * z - log_std - 0.5 * LOG_2PI, mask)


def gaussian_entropy(log_std, mask=None):
    """Entropy of a diagonal Gaussian, summed over the (masked) last axis."""
    return _masked_sum(log_std + 0.5 * (1.0 + LOG_2PI), mask)


def gaussian_sample(key, mean, log_std):
    """One sample per row of `mean`; `log_std` broadcasts against it."""
    return mean + jnp.exp(log_std) * jax.random.normal(key, jnp.shape(mean), jnp.result_type(mean))


def gaussian_kl(mean_p, log_std_p, mean_q, log_std_q, mask=None):
    """KL(p || q) between diagonal Gaussians, summed over the (masked) last axis."""
    var_p = jnp.exp(2.0 * log_std_p)
    var_q = jnp.exp(2.0 * log_std_q)
    kl = log_std_q - log_std_p + (var_p + (mean_p - mean_q) ** 2) / (2.0 * var_q) - 0.5
    return _masked_sum(kl, mask)


# --------------------------------------------------------------------------- loss

BATCH_KEYS = ("actions", "log_prob", "value", "advantages", "returns")


def ppo_loss(new_mean, new_log_std, new_value, batch, hp, action_mask=None):
    """Clipped-surrogate PPO loss on one minibatch of N samples.

    new_mean (N, A), new_log_std (N, A) or (A,), new_value (N,): outputs of the
    current networks. batch: actions (N, A), log_prob (N,), value (N,),
    advantages (N,), returns (N,) from the rollout; optionally mean and log_std
    of the rollout policy, in which case approx_kl is the exact mean KL(old || new),
    else the k3 estimator. hp: `hparams(cfg)`. action_mask (A,): only these action
    dims enter log-probs, entropy and KL (a source policy's dims without a target
    joint act on nothing). Returns (loss, metrics).
    """
    missing = [k for k in BATCH_KEYS if k not in batch]
    if missing:
        raise ValueError(f"ppo_loss batch lacks {missing}; needs {list(BATCH_KEYS)} (+ optional mean, log_std)")
    old_value = batch["value"]
    if jnp.shape(new_value) != jnp.shape(old_value):
        if jnp.size(new_value) != jnp.size(old_value):
            raise ValueError(f"new_value shape {jnp.shape(new_value)} does not match batch value {jnp.shape(old_value)}")
        new_value = jnp.reshape(new_value, jnp.shape(old_value))
    new_log_std = jnp.broadcast_to(new_log_std, jnp.shape(new_mean))

    log_ratio = gaussian_log_prob(new_mean, new_log_std, batch["actions"], action_mask) - batch["log_prob"]  # (N,)
    ratio = jnp.exp(log_ratio)
    adv = batch["advantages"]
    adv_n = (adv - adv.mean()) / (adv.std() + 1e-8)
    adv = jnp.where(hp["normalize_advantages"] > 0, adv_n, adv)
    clip = hp["clip"]
    surr = jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * adv)
    policy_loss = -jnp.mean(surr)

    ret = batch["returns"]
    vc = hp["value_clip"]
    v_clipped = old_value + jnp.clip(new_value - old_value, -vc, vc)
    err = (new_value - ret) ** 2
    err = jnp.where(vc > 0, jnp.maximum(err, (v_clipped - ret) ** 2), err)
    value_loss = jnp.mean(err)

    entropy = jnp.mean(gaussian_entropy(new_log_std, action_mask))
    loss = policy_loss + hp["value_coef"] * value_loss - hp["entropy_coef"] * entropy

    sg = jax.lax.stop_gradient
    if "mean" in batch and "log_std" in batch:
        old_log_std = jnp.broadcast_to(batch["log_std"], jnp.shape(new_mean))
        approx_kl = jnp.mean(gaussian_kl(batch["mean"], old_log_std, sg(new_mean), sg(new_log_std), action_mask))
    else:
        approx_kl = jnp.mean((ratio - 1.0) - log_ratio)
    metrics = {
        "policy_loss": policy_loss,
        "value_loss": value_loss,
        "entropy": entropy,
        "approx_kl": approx_kl,
        "clip_frac": jnp.mean((jnp.abs(ratio - 1.0) > clip).astype(jnp.float32)),
    }
    return loss, jax.tree.map(sg, metrics)


def adapt_lr(lr, kl, hp):
    """rsl_rl adaptive-KL step: kl > 2 target -> lr / factor, kl < target / 2 -> lr * factor,
    clipped to [lr_min, lr_max]; unchanged when the schedule is fixed (hp["adaptive"] == 0)."""
    t, f = hp["kl_target"], hp["lr_factor"]
    new = jnp.where(kl > 2.0 * t, lr / f, jnp.where(kl < 0.5 * t, lr * f, lr))
    new = jnp.clip(new, hp["lr_min"], hp["lr_max"])
    return jnp.where(hp["adaptive"] > 0, new, lr)


# --------------------------------------------------------------------------- observation normalizer


def _is_shape(x) -> bool:
    return isinstance(x, tuple) and all(isinstance(d, (int, np.integer)) for d in x)


def norm_init(shape_tree) -> dict:
    """Normalizer state for a pytree whose leaves are per-sample shapes (tuples of ints)
    or arrays / ShapeDtypeStructs (their `.shape` is used, no batch axis).
    State: {"mean": tree, "var": tree (ones), "count": float32 scalar}."""
    shapes = jax.tree.map(lambda s: tuple(s) if _is_shape(s) else tuple(s.shape), shape_tree, is_leaf=_is_shape)
    return {
        "mean": jax.tree.map(lambda s: jnp.zeros(s, jnp.float32), shapes, is_leaf=_is_shape),
        "var": jax.tree.map(lambda s: jnp.ones(s, jnp.float32), shapes, is_leaf=_is_shape),
        "count": jnp.zeros((), jnp.float32),
    }


def norm_update(state, batch, mask=None):
    """Merge a batch into the running statistics (Chan et al. parallel update).

    Each batch leaf has the state's shape behind any number of leading sample axes,
    e.g. (N, *shape) or (T, B, *shape); `mask` (the leading axes, 0/1 or weights)
    selects the samples counted. Population variance."""
    lead = jax.tree.leaves(batch)[0].ndim - jax.tree.leaves(state["mean"])[0].ndim
    first = jax.tree.leaves(batch)[0]
    w = jnp.ones(first.shape[:lead], jnp.float32) if mask is None else jnp.asarray(mask, jnp.float32)
    n = jnp.sum(w)
    count = state["count"]
    tot = count + n
    has = n > 0

    def merge(mean, var, x):
        axes = tuple(range(x.ndim - mean.ndim))
        if len(axes) != w.ndim:
            raise ValueError(f"batch leaf {x.shape} has other leading axes than the mask {w.shape} "
                             f"for statistics of shape {mean.shape}")
        x = x.astype(jnp.float32)
        wx = jnp.reshape(w, w.shape + (1,) * mean.ndim)
        b_mean = jnp.sum(wx * x, axis=axes) / jnp.maximum(n, 1.0)
        b_var = jnp.sum(wx * (x - b_mean) ** 2, axis=axes) / jnp.maximum(n, 1.0)
        delta = b_mean - mean
        frac = n / jnp.maximum(tot, 1.0)
        new_mean = mean + delta * frac
        m2 = var * count + b_var * n + delta**2 * count * frac
        new_var = m2 / jnp.maximum(tot, 1.0)
        return jnp.where(has, new_mean, mean), jnp.where(has, new_var, var)

    pairs = jax.tree.map(merge, state["mean"], state["var"], batch)
    outer = jax.tree.structure(state["mean"])
    mean, var = jax.tree.transpose(outer, jax.tree.structure((0, 0)), pairs)
    return {"mean": mean, "var": var, "count": tot}


NORM_CLIP = 10.0  # norm_apply's default clip of a normalized observation
NORM_EPS = 1e-2  # norm_apply's default eps added to the std (rsl_rl's)


def norm_apply(state, x, clip=NORM_CLIP, eps=NORM_EPS):
    """(x - mean) / (std + eps), clipped to [-clip, clip] (rsl_rl's eps); any leading axes."""
    return jax.tree.map(
        lambda m, v, a: jnp.clip((a - m) / (jnp.sqrt(v) + eps), -clip, clip).astype(a.dtype),
        state["mean"], state["var"], x,
    )


# --------------------------------------------------------------------------- epochs x minibatches


def minibatch_epochs(key, batch, n_epochs: int, n_minibatches: int,
                     update_fn: Callable[[Any, Any], tuple[Any, Any]], carry):
    """Run `update_fn(carry, minibatch) -> (carry, metrics)` over n_epochs shuffled
    passes of n_minibatches each (`lax.scan`). batch: pytree with leading axis N,
    N divisible by n_minibatches. Returns (carry, metrics averaged over all updates)."""
    leaves = jax.tree.leaves(batch)
    if not leaves:
        raise ValueError("minibatch_epochs got an empty batch")
    sizes = {x.shape[0] for x in leaves}
    if len(sizes) != 1:
        raise ValueError(f"batch leaves disagree on the leading (sample) axis: {sorted(sizes)}")
    (n,) = sizes
    if n_epochs < 1 or n_minibatches < 1:
        raise ValueError(f"need n_epochs >= 1 and n_minibatches >= 1, got {n_epochs}, {n_minibatches}")
    if n % n_minibatches:
        raise ValueError(f"batch size {n} is not divisible by n_minibatches={n_minibatches}")
    mb = n // n_minibatches

    def epoch(c, k):
        perm = jax.random.permutation(k, n)
        # each leaf: (n_minibatches, mb, ...)
        shuffled = jax.tree.map(lambda x: jnp.take(x, perm, axis=0).reshape((n_minibatches, mb) + x.shape[1:]), batch)
        return jax.lax.scan(update_fn, c, shuffled)

    carry, metrics = jax.lax.scan(epoch, carry, jax.random.split(key, n_epochs))
    # metrics leaves: (n_epochs, n_minibatches, ...)
    return carry, jax.tree.map(lambda m: jnp.mean(m, axis=(0, 1)), metrics)
