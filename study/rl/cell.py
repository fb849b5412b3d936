"""A training cell: one grid point of the study (robot pair, backbone, method, PEFT, alignment, sizes,
PPO numbers), a frozen dataclass checked on construction; ``static_key`` is what changes shapes."""

from __future__ import annotations

from dataclasses import dataclass, field
import dataclasses
import json

import numpy as np

from study import align as align_mod
from study.policy import peft
from study.rl import env as env_mod, ppo


BACKBONES = ("mlp", "transformer", "sonic")


ALIGN_MODES = ("aligned", "none")


# How a scratch cell trains: "paper" (the paper: adaptation PPO "identical to source pretraining",
# so Scratch uses the pretraining rates) or "release" (the authors' released Scratch,
# sonic_oli_native: the adaptation rates, actor 5e-5 adaptive in 2e-5..2e-4, critic 1e-3, gradient
# clip 0.1, and initial action std 0.7, which the cell must state as net.init_std).
RECIPES = ("paper", "release")
RELEASE_SCRATCH_INIT_STD = 0.7


@dataclass(frozen=True)
class NetConfig:
    """Network widths by backbone (static)."""

    hidden: tuple = (512, 256, 128)
    d_model: int = 128
    n_layers: int = 2
    n_heads: int = 4
    enc_hidden: tuple = (512, 256)
    init_std: float = 0.6

    @classmethod
    def from_dict(cls, d):
        return _from_dict(cls, d, "net")


def _from_dict(cls, d: dict, what: str):
    valid = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - valid
    if unknown:
        raise ValueError(f"{what}: unknown field(s) {sorted(unknown)}; valid: {sorted(valid)}")
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
    return cls(**kw)


_PEFT_DEFAULTS = {f.name: f.default for f in dataclasses.fields(peft.PeftSpec) if f.name != "method"}


# The task's version per phase, bumped whenever the task changes what a policy sees, does or is
# rewarded for: a checkpoint of another version cannot be transferred or evaluated, and says so.
# pretrain 2: the paper's task (observation, failure test, actions in radians). adapt 3: as
# pretrain 2, with the action-rate penalty taken in the policy's own output units (the source's,
# through the alignment) instead of the target's action units, which inflated it by about
# (scale_source / scale_target)^2 and taught transfers to end episodes early.
# 4 (both phases): the paper's failure test (squared geodesic root-orientation error > 0.8, as the
# release computes it; before: BeyondMimic's |g_ref,z - g_z| > 0.8), the paper's action map on
# normalized actions (before: radian-preserving), uniform observation noise in training, Oli's
# torque limits of the release, and the 56-clip corpus.
TASK_VERSIONS = {"pretrain": 4, "adapt": 4}
TASK_VERSION = TASK_VERSIONS["pretrain"]  # what a source policy (and a scratch cell) is trained on


def _check_int(v, name: str, lo: int = 1) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"cell.{name} must be an integer >= {lo}, got {v!r}")


@dataclass(frozen=True)
class Cell:
    """One grid point of the study. ``source == target`` and method scratch is pretraining."""

    source: str = "g1"
    target: str = "g1"
    backbone: str = "mlp"
    method: str = "scratch"  # scratch | full | lora | adapter | prefix
    align: str = "aligned"  # aligned | none
    # the action map: "normalized" (the paper's a_r = Phi_r+ a~ on normalized actions) | "radians"
    # (diag(1/s_r) Phi_r+ diag(s_s): the same joint offset in radians; an ablation beyond the paper)
    action_units: str = "normalized"
    recipe: str = "paper"  # RECIPES: which Scratch a scratch cell is
    # PEFT settings, flattened into the cell; their defaults are peft.PeftSpec's (one source)
    rank: int = _PEFT_DEFAULTS["rank"]
    max_rank: int = _PEFT_DEFAULTS["max_rank"]
    alpha: float = _PEFT_DEFAULTS["alpha"]
    critic_rank: int = _PEFT_DEFAULTS["critic_rank"]
    critic_alpha: float = _PEFT_DEFAULTS["critic_alpha"]
    rslora: bool = _PEFT_DEFAULTS["rslora"]
    adapter_dim: int = _PEFT_DEFAULTS["adapter_dim"]
    prefix_len: int = _PEFT_DEFAULTS["prefix_len"]
    scope: str = _PEFT_DEFAULTS["scope"]
    data_fraction: float = 1.0
    num_envs: int = 4096  # environments per GPU (the gpu_budget sweep keeps this fixed)
    iterations: int = 100
    seed: int = 0
    gpus: int = 1
    source_ckpt: str = ""  # checkpoint of the pretrained source policy (transfer cells)
    motions: str = "train"  # corpus split for training
    ppo: ppo.PPOConfig = field(default_factory=ppo.PPOConfig)
    env: env_mod.EnvConfig = field(default_factory=env_mod.EnvConfig)
    net: NetConfig = field(default_factory=NetConfig)

    def __post_init__(self):
        if self.backbone not in BACKBONES:
            raise ValueError(f"cell.backbone {self.backbone!r}; valid: {', '.join(BACKBONES)}")
        if self.align not in ALIGN_MODES:
            raise ValueError(f"cell.align {self.align!r}; valid: {', '.join(ALIGN_MODES)}")
        if self.action_units not in align_mod.ACTION_UNITS:
            raise ValueError(f"cell.action_units {self.action_units!r}; valid: {', '.join(align_mod.ACTION_UNITS)}")
        if self.method not in peft.METHODS:
            raise ValueError(f"cell.method {self.method!r}; valid: {', '.join(peft.METHODS)}")
        if self.recipe not in RECIPES:
            raise ValueError(f"cell.recipe {self.recipe!r}; valid: {', '.join(RECIPES)}")
        if self.recipe == "release":
            if self.method != "scratch":
                raise ValueError(f"cell.recipe 'release' is a Scratch variant; method {self.method!r} takes "
                                 "recipe 'paper' (transfer cells train with the release's adaptation rates already)")
            if self.net.init_std != RELEASE_SCRATCH_INIT_STD:
                raise ValueError(f"cell.recipe 'release' (the released Scratch) starts at action std "
                                 f"{RELEASE_SCRATCH_INIT_STD}: set net.init_std = {RELEASE_SCRATCH_INIT_STD} "
                                 f"(got {self.net.init_std})")
        if isinstance(self.data_fraction, bool) or not isinstance(self.data_fraction, (int, float)) \
                or not 0.0 < self.data_fraction <= 1.0:
            raise ValueError(f"cell.data_fraction must be in (0, 1], got {self.data_fraction!r}")
        for name in ("num_envs", "iterations", "gpus"):
            _check_int(getattr(self, name), name)
        _check_int(self.seed, "seed", lo=0)
        if self.method != "scratch" and not self.source_ckpt:
            raise ValueError(f"cell.method {self.method!r} needs source_ckpt (a pretrained source policy)")
        if (self.num_envs * self.gpus * self.ppo.num_steps) % self.ppo.minibatches:
            raise ValueError("cell.num_envs x gpus x ppo.num_steps must be divisible by ppo.minibatches")

    @property
    def peft_spec(self) -> peft.PeftSpec:
        kw = {k: getattr(self, k) for k in _PEFT_DEFAULTS}  # the flattened PeftSpec fields
        kw["scope"] = self.scope if self.method in peft.PEFT_METHODS else peft.NO_SCOPE
        return peft.PeftSpec(method=self.method, **kw)

    @property
    def phase(self) -> str:
        """``pretrain`` (scratch) or ``adapt`` (every transfer method, and the release's Scratch): which
        PPO rates apply."""
        return "adapt" if self.recipe == "release" else ppo.phase_of(self.method)

    @property
    def task_version(self) -> int:
        """The version of the task this cell trains (``TASK_VERSIONS`` of its phase)."""
        return TASK_VERSIONS[self.phase]

    @property
    def total_envs(self) -> int:
        return self.num_envs * self.gpus

    @property
    def pair(self) -> str:
        return f"{self.source}->{self.target}"

    def static_key(self) -> tuple:
        """Cells with equal keys share one compiled program: scope, ranks, alphas, seed, data fraction,
        iterations, the alignment mode and action units, and every PPO number but the rollout length
        and minibatch counts are data."""
        d = dataclasses.asdict(self)
        for k in ("rank", "alpha", "critic_rank", "critic_alpha", "scope", "seed", "data_fraction", "iterations",
                  "align", "action_units"):  # the alignment is data too (train.alignment_maps)
            d.pop(k)
        d["ppo"] = {k: d["ppo"][k] for k in ppo.STATIC_FIELDS}
        d["peft_static"] = dataclasses.asdict(self.peft_spec.static())
        return tuple(sorted((k, json.dumps(v, sort_keys=True, default=str)) for k, v in d.items()))

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self), default=list))

    @classmethod
    def from_dict(cls, d: dict) -> "Cell":
        d = dict(d)
        valid = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - valid
        if unknown:
            raise ValueError(f"cell: unknown field(s) {sorted(unknown)}; valid: {sorted(valid)}")
        if "ppo" in d and isinstance(d["ppo"], dict):
            d["ppo"] = ppo.PPOConfig.from_dict(d["ppo"])
        if "env" in d and isinstance(d["env"], dict):
            d["env"] = env_mod.EnvConfig.from_dict(d["env"])
        if "net" in d and isinstance(d["net"], dict):
            d["net"] = NetConfig.from_dict(d["net"])
        return cls(**d)
