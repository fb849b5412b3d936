"""Sweeps: grid files and their validation, the results store, a sweep killed and rerun,
grouped vs one-by-one training, environment sharding over devices, and the smoke grid end to end.

Compiling one training program on the CPU takes minutes cold, so the tests that train share
programs: the smoke sweep runs once (module fixture: killed after its first group, then rerun
to the end through submitit's local executor) and the other training tests reuse its cells,
whose programs are then in the persistent compilation cache (JAX_COMPILATION_CACHE_DIR, the
Makefile's .jax_cache by default).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from study import sweep
from study.sweep import driver, job as sweep_job, spec
from study.policy import peft
from study.rl import devices, train as train_mod
from study.robots import model as robots
from study.robots import config as robot_config

ROOT = Path(__file__).resolve().parent.parent
SWEEPS = ROOT / "sweeps"
CACHE = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(ROOT / ".jax_cache")

# Hand-written: (cells, runs = cells x seeds, groups, pretraining runs) per file and scale.
EXPECTED = {
    "smoke": {"cpu": (4, 8, 2, 1), "gpu": (4, 8, 2, 1)},
    "transfer": {"cpu": (21, 21, 21, 2), "slice": (21, 42, 21, 2), "gpu": (21, 63, 21, 2)},
    "scope": {"cpu": (20, 20, 4, 2), "gpu": (20, 60, 4, 2)},
    "peft": {"cpu": (18, 18, 10, 2), "gpu": (18, 54, 18, 2)},
    "data_fraction": {"cpu": (6, 6, 2, 1), "gpu": (6, 18, 6, 1)},
    "gpu_budget": {"cpu": (6, 6, 6, 1), "gpu": (6, 18, 6, 1)},
    "rank": {"cpu": (10, 10, 2, 2), "gpu": (10, 30, 2, 2)},
    "sources": {"cpu": (5, 5, 5, 0), "slice": (5, 5, 5, 0), "gpu": (5, 5, 5, 0)},
    "transfer_mlp": {"cpu": (6, 6, 6, 1), "cpu_long": (6, 12, 6, 1), "slice": (6, 18, 6, 1), "gpu": (6, 18, 6, 1)},
    "data_fraction_mlp": {"cpu": (6, 6, 2, 1), "cpu_long": (6, 12, 2, 1), "slice": (6, 18, 2, 1),
                          "gpu": (6, 18, 6, 1)},
    "peft_mlp": {"cpu": (7, 7, 5, 1), "cpu_long": (7, 14, 7, 1), "slice": (7, 21, 5, 1), "gpu": (7, 21, 7, 1)},
    "scope_mlp": {"cpu": (10, 10, 2, 1), "cpu_long": (10, 20, 2, 1), "slice": (10, 30, 2, 1), "gpu": (10, 30, 2, 1)},
    "rank_mlp": {"cpu": (6, 6, 2, 1), "cpu_long": (6, 12, 2, 1), "slice": (6, 18, 2, 1), "gpu": (6, 18, 2, 1)},
}
CURVE_METRICS = ("reward_total", *(f"reward_{t}" for t in sweep.TERMS), "episode_length", "kl", "lr",
                 "value_loss", "policy_loss", "entropy")


def _plan(name, scale="cpu", results="/tmp/unused-results", only=()):
    return sweep.expand(sweep.load(SWEEPS / f"{name}.toml"), scale, results, only)


def _keys(plan, *names):
    return sorted(tuple(c.record[n] for n in names) for c in plan.cells)


# ----------------------------------------------------------------------------- grid files


def test_every_sweep_file_is_expected():
    assert sorted(p.stem for p in SWEEPS.glob("*.toml")) == sorted(EXPECTED)


@pytest.mark.parametrize("name,scale", [(n, s) for n in sorted(EXPECTED) for s in EXPECTED[n]])
def test_expansion_counts(name, scale):
    plan = _plan(name, scale)
    groups = sweep.group_cells(plan.cells, plan.max_group)
    n_cells, n_runs, n_groups, n_pre = EXPECTED[name][scale]
    assert len(plan.cells) == n_cells
    assert sum(len(c.seeds) for c in plan.cells) == n_runs
    assert len(groups) == n_groups
    assert len(plan.pretrains) == n_pre
    assert len({c.cell_id for c in plan.cells}) == n_cells
    assert sorted(c.cell_id for g in groups for c in g.cells) == sorted(c.cell_id for c in plan.cells)
    for g in groups:  # one program per group: equal static keys and iterations, within max_group
        assert len({m.static_key() for m in g.members}) == 1
        assert len({m.iterations for m in g.members}) == 1
        assert plan.max_group is None or len(g.members) <= plan.max_group
    for c in plan.cells:  # transfer cells point at their source policy
        if c.cell.method == "scratch":
            assert c.cell.source == c.cell.target and c.cell.source_ckpt == ""
        else:
            assert Path(c.cell.source_ckpt) == plan.pretrains[c.pretrain].ckpt
    # the scale knob: every cell's (environments, iterations) is its file's [scale.<scale>] section,
    # read off the sweep files by hand (gpu_budget: environments per GPU, its cells on 1, 2 and 4 GPUs)
    sizes = {
        "smoke": {"cpu": (8, 6), "gpu": (512, 50)},
        "transfer": {"cpu": (8, 4), "slice": (2048, 200), "gpu": (4096, 3000)},
        "scope": {"cpu": (8, 4), "gpu": (512, 1500)},
        "peft": {"cpu": (8, 4), "gpu": (4096, 1500)},
        "data_fraction": {"cpu": (8, 4), "gpu": (4096, 3000)},
        "gpu_budget": {"cpu": (8, 4), "gpu": (4096, 8000)},
        "rank": {"cpu": (8, 4), "gpu": (1024, 1500)},
        "sources": {"cpu": (8, 4), "slice": (4096, 2000), "gpu": (4096, 10000)},
        "transfer_mlp": {"cpu": (8, 4), "cpu_long": (128, 300), "slice": (2048, 250), "gpu": (4096, 3000)},
        "data_fraction_mlp": {"cpu": (8, 4), "cpu_long": (128, 100), "slice": (1024, 200), "gpu": (4096, 3000)},
        "peft_mlp": {"cpu": (8, 4), "cpu_long": (128, 100), "slice": (1024, 200), "gpu": (4096, 1500)},
        "scope_mlp": {"cpu": (8, 4), "cpu_long": (128, 100), "slice": (512, 200), "gpu": (512, 1500)},
        "rank_mlp": {"cpu": (8, 4), "cpu_long": (128, 100), "slice": (512, 200), "gpu": (1024, 1500)},
    }
    assert sorted(sizes) == sorted(EXPECTED) and all(sorted(sizes[n]) == sorted(EXPECTED[n]) for n in EXPECTED)
    assert {(c.cell.num_envs, c.cell.iterations) for c in plan.cells} == {sizes[name][scale]}
    assert {c.cell.gpus for c in plan.cells} == ({1, 2, 4} if name == "gpu_budget" else {1})


def test_expansion_keys():
    t = _plan("transfer", "gpu")
    pairs = ["g1->oli", "g1->luna", "g1->h1", "g1->t1", "oli->g1", "oli->h1", "oli->luna"]
    assert _keys(t, "pair", "method", "recipe") == sorted(
        (p, m, r) for p in pairs for m, r in (("lora", "paper"), ("scratch", "paper"), ("scratch", "release")))
    assert all(c.cell.net.init_std == 0.7 for c in t.cells if c.record["recipe"] == "release")
    assert {(c.record["pair"].split("->")[0], c.record["backbone"]) for c in t.cells} == {("g1", "sonic"),
                                                                                         ("oli", "transformer")}
    assert all(c.record["scope"] == "S7" and c.record["rank"] == 64 and c.record["align"]
               for c in t.cells if c.record["method"] == "lora")
    assert {c.seeds for c in t.cells} == {(0, 1, 2)}
    assert set(t.pretrains) == {"g1/sonic", "oli/transformer"}
    assert t.pretrains["g1/sonic"].ckpt == Path("/tmp/unused-results/checkpoints/gpu/g1_sonic.eqx")

    s = _plan("scope", "gpu")
    lora = [c for c in s.cells if c.record["method"] == "lora"]
    assert _keys(s, "backbone", "method", "scope") == sorted(
        [(b, "lora", f"S{i}") for b in ("mlp", "transformer") for i in range(1, 10)]
        + [(b, "scratch", "-") for b in ("mlp", "transformer")])
    assert {c.record["pair"] for c in s.cells} == {"oli->luna"}
    assert {c.cell.source for c in lora} == {"oli"}
    groups = sweep.group_cells(s.cells, s.max_group)
    assert sorted(len(g.members) for g in groups) == [3, 3, 27, 27]  # S1..S9 x 3 seeds in one program

    p = _plan("peft", "gpu")
    assert _keys(p, "backbone", "method", "align") == sorted(
        [(b, m, a) for b in ("mlp", "transformer") for m in ("lora", "adapter", "prefix", "full")
         for a in (True, False)] + [(b, "scratch", True) for b in ("mlp", "transformer")])
    assert {c.record["scope"] for c in p.cells if c.record["method"] in peft.PEFT_METHODS} == {"S7"}
    assert {c.record["scope"] for c in p.cells if c.record["method"] in ("full", "scratch")} == {"-"}

    pm = _plan("peft_mlp", "cpu_long")
    assert _keys(pm, "method", "align") == sorted(
        [(m, True) for m in ("lora", "adapter", "prefix", "full", "scratch")] + [("lora", False), ("full", False)])
    assert {c.record["pair"] for c in pm.cells} == {"g1->h1"} and set(pm.pretrains) == {"g1/mlp"}
    assert [len(g.members) for g in sweep.group_cells(pm.cells, pm.max_group)] == [2] * 7  # a cell's 2 seeds
    ps = _plan("peft_mlp", "slice")  # aligned and unaligned LoRA (and full FT) share a program: 6 runs
    assert sorted(len(g.members) for g in sweep.group_cells(ps.cells, ps.max_group)) == [3, 3, 3, 6, 6]

    d = _plan("data_fraction", "gpu")
    assert _keys(d, "pair", "method", "data_fraction") == sorted(
        ("g1->oli", m, f) for m in ("lora", "scratch") for f in (0.25, 0.5, 1.0))

    g = _plan("gpu_budget", "gpu")
    assert _keys(g, "method", "gpus") == sorted((m, n) for m in ("lora", "scratch") for n in (1, 2, 4))
    assert {c.cell.num_envs for c in g.cells} == {4096}  # per GPU, fixed
    assert sorted({c.cell.total_envs for c in g.cells}) == [4096, 8192, 16384]
    assert {c.cell.iterations for c in g.cells} == {8000}

    r = _plan("rank", "gpu")
    assert _keys(r, "backbone", "rank") == sorted((b, k) for b in ("mlp", "transformer") for k in (4, 8, 16, 32, 64))
    assert {c.cell.max_rank for c in r.cells} == {64}

    sm = _plan("smoke", "cpu")
    assert _keys(sm, "method", "scope", "data_fraction") == [("lora", "S1", 1.0), ("lora", "S7", 0.5),
                                                              ("lora", "S7", 1.0), ("scratch", "-", 1.0)]
    assert sm.collapsed == 1  # scratch x {S7, S1} is one cell
    c = sm.cells[0].cell
    assert (c.num_envs, c.iterations, c.ppo.num_steps, c.net.hidden) == (8, 6, 8, (64, 64))
    assert sm.pretrains["toy_a/mlp"].cell.iterations == 6
    assert [g.group_id.split("-")[0] for g in sweep.group_cells(sm.cells)] == ["scratch", "lora"]


def test_cell_ids_are_stable_and_only_filters():
    a, b = _plan("scope"), _plan("scope", results="/elsewhere")
    assert [c.cell_id for c in a.cells] == [c.cell_id for c in b.cells]  # independent of the results folder
    sub = _plan("scope", only=["scope=S1,S7", "backbone=mlp"])
    assert sorted(c.record["scope"] for c in sub.selected) == ["S1", "S7"]
    assert {c.cell_id for c in sub.selected} <= {c.cell_id for c in a.cells}
    assert len(_plan("peft", only=["align=none"]).selected) == 8
    with pytest.raises(sweep.SweepError, match="unknown key.*valid:.*backbone"):
        _plan("scope", only=["colour=red"])
    with pytest.raises(sweep.SweepError, match="selects no cell"):
        _plan("scope", only=["scope=S12"])


BASE = """
name = "t"
seeds = [0]
[defaults]
source = "toy_a"
target = "toy_b"
[grid]
method = "lora"
scope = ["S1", "S7"]
[pretrain]
robot = "toy_a"
backbone = "mlp"
[scale.cpu]
num_envs = 8
iterations = 2
"""


def _write(tmp_path, text):
    p = tmp_path / "t.toml"
    p.write_text(textwrap.dedent(text))
    return p


@pytest.mark.parametrize("edit, match", [
    (("[grid]", "[grid]\nlearning_rate = 1e-3"), r"unknown key 'learning_rate'; valid: .*backbone.*method.*scope"),
    (('method = "lora"', 'method = "qlora"'), r"method = 'qlora' is not valid; valid: scratch, full, lora, adapter, prefix"),
    (('scope = ["S1", "S7"]', 'scope = ["S1", "S10"]'), r"scope = 'S10' is not valid; valid: S1, S2, S3, S4, S5, S6, S7, S8, S9"),
    (('target = "toy_b"', 'target = "atlas"'), r"target = 'atlas' is not valid; valid: " + ", ".join(robot_config.names())),
    (("[grid]", '[grid]\nbackbone = "cnn"'), r"backbone = 'cnn' is not valid; valid: mlp, transformer, sonic"),
    (("[grid]", "[grid]\nppo.learning_rate = 1e-3"), r"unknown key 'ppo.learning_rate'; valid: .*clip.*num_steps"),
    (("[grid]", "[grid]\nseed = 3"), r"'seed' is not a grid key"),
    (("[grid]", "[grid]\nnum_envs = 16"), r"num_envs is also set in \[grid\]"),
    (("[grid]", '[grid]\nrank = "big"'), r'rank = "big": must be an integer >= 1'),
    (("[grid]", "[grid]\ndata_fraction = 1.5"), r"data_fraction = 1.5: must be a number in \(0, 1\]"),
    (('robot = "toy_a"', 'robot = "toy_b"'), r"needs a pretrained toy_a/mlp policy: declare it in \[pretrain\]"),
    (("[scale.cpu]", "[scale.cpu]\nspeed = 2"), r"unknown key 'speed'; valid: "),
    (('name = "t"', 'name = "t"\ncolour = 1'), r"unknown top-level key\(s\) \['colour'\]; valid: name, description"),
    (("[grid]", '[grid]\nnet.hidden = "wide"'), r'net.hidden = "wide": must be a list of at least 2 integers >= 1'),
    (('name = "t"', 'name = "t"\nexport = "c/{robot}.eqx"'), r"unknown field\(s\) \['robot'\]; valid: scale, source"),
    (('name = "t"', 'name = "t"\nexport = "c/{target}.pt"'), r"export must be a .eqx path template"),
    (('name = "t"', 'name = "t"\nexport = "c/{target}.eqx"'), r"sends cells .* to one file"),
])
def test_validation_errors_list_valid_values(tmp_path, edit, match):
    text = textwrap.dedent(BASE).replace(*edit, 1)
    with pytest.raises(sweep.SweepError, match=match):
        sweep.load(_write(tmp_path, text))


_LR = "ppo.adapt.lr" if "ppo.adapt.lr" in spec.LEAVES else "ppo.lr"  # the adaptation phase's learning rate
# (the line of BASE the edit follows, or replaces when it sets the same key; the line; the table the
# message names; the message after "<file> [table]: ")
RANGE_CASES = [
    # negative
    ("iterations = 2", "iterations = -6", "[scale.cpu]", "iterations = -6: must be an integer >= 1"),
    ("[scale.cpu]", "ppo.entropy_coef = -0.01", "[scale.cpu]", "ppo.entropy_coef = -0.01: must be a number >= 0"),
    ("[scale.cpu]", "env.joint_noise = -1", "[scale.cpu]", "env.joint_noise = -1: must be a number >= 0"),
    ("[scale.cpu]", "seeds = [0, -1]", "[scale.cpu]",
     "seeds = [0, -1]: must be a non-empty list of distinct integers >= 0"),
    ("[scale.cpu]", "pretrain.iterations = -1", "[scale.cpu]", "pretrain.iterations = -1: must be an integer >= 1"),
    ("[scale.cpu]", "eval.window_s = -2.0", "[scale.cpu]", "eval.window_s = -2.0: must be a number > 0"),
    ('robot = "toy_a"', "seed = -1", "[pretrain]", "seed = -1: must be an integer >= 0"),
    ("[grid]", "iterations = [4, -1]", "[grid]", "iterations = -1: must be an integer >= 1"),
    # zero where not allowed
    ("iterations = 2", "iterations = 0", "[scale.cpu]", "iterations = 0: must be an integer >= 1"),
    ("[scale.cpu]", "ppo.minibatches = 0", "[scale.cpu]", "ppo.minibatches = 0: must be an integer >= 1"),
    ("[scale.cpu]", "ppo.clip = 0", "[scale.cpu]", "ppo.clip = 0: must be a number > 0"),
    ("[scale.cpu]", f"{_LR} = 0", "[scale.cpu]", f"{_LR} = 0: must be a number > 0"),
    ("[scale.cpu]", "max_group = 0", "[scale.cpu]", "max_group = 0: must be an integer >= 1"),
    ('name = "t"', "ckpt_every = 0", "", "ckpt_every = 0: must be an integer >= 1"),
    ("[scale.cpu]", "eval.max_clips = 0", "[scale.cpu]", "eval.max_clips = 0: must be an integer >= 1"),
    ("[scale.cpu]", "eval.num_envs = 0", "[scale.cpu]", "eval.num_envs = 0: must be an integer >= 1"),
    ("[scale.cpu]", "slurm.timeout_min = 0", "[scale.cpu]", "slurm.timeout_min = 0: must be an integer >= 1"),
    ("[grid]", "gpus = 0", "[grid]", "gpus = 0: must be an integer >= 1"),
    ("[grid]", "rank = 0", "[grid]", "rank = 0: must be an integer >= 1"),
    ("[scale.cpu]", "net.hidden = [64, 0]", "[scale.cpu]",
     "net.hidden = [64, 0]: must be a list of at least 2 integers >= 1"),
    ("[scale.cpu]", "env.rewards.sigma_joint_pos = 0", "[scale.cpu]",
     "env.rewards.sigma_joint_pos = 0: must be a number > 0"),
    ("[scale.cpu]", "ppo.lr_factor = 1", "[scale.cpu]", "ppo.lr_factor = 1: must be a number > 1"),
    # wrong type
    ("[scale.cpu]", "num_envs_x = 1", "[scale.cpu]", "unknown key 'num_envs_x'"),
    ("[scale.cpu]", "ppo.num_steps = 2.5", "[scale.cpu]", "ppo.num_steps = 2.5: must be an integer >= 1"),
    ("[scale.cpu]", 'ppo.epochs = "5"', "[scale.cpu]", 'ppo.epochs = "5": must be an integer >= 1'),
    ("[scale.cpu]", "ppo.clip = true", "[scale.cpu]", "ppo.clip = true: must be a number > 0"),
    ("[scale.cpu]", "ppo.reward_scale = inf", "[scale.cpu]", "ppo.reward_scale = inf: must be a number > 0 (finite)"),
    ("[scale.cpu]", "eval.max_clips = 2.0", "[scale.cpu]", "eval.max_clips = 2.0: must be an integer >= 1"),
    ("[scale.cpu]", "env.push_interval_s = [1.0, 2.0, 3.0]", "[scale.cpu]",
     "env.push_interval_s = [1.0, 2.0, 3.0]: must be a list of 2 numbers > 0 (low <= high)"),
    ('name = "t"', 'max_group = "all"', "", 'max_group = "all": must be an integer >= 1'),
    # a fraction > 1 (and other bounded ranges)
    ("[grid]", "data_fraction = 1.5", "[grid]", "data_fraction = 1.5: must be a number in (0, 1]"),
    ("[scale.cpu]", "ppo.gamma = 1.01", "[scale.cpu]", "ppo.gamma = 1.01: must be a number in (0, 1]"),
    ("[scale.cpu]", "ppo.lam = 2", "[scale.cpu]", "ppo.lam = 2: must be a number in [0, 1]"),
    ("[scale.cpu]", "env.friction_range = [1.2, 0.4]", "[scale.cpu]",
     "env.friction_range = [1.2, 0.4]: must be a list of 2 numbers > 0 (low <= high)"),
]


@pytest.mark.parametrize("anchor, line, table, message", RANGE_CASES, ids=[c[1] for c in RANGE_CASES])
def test_numeric_settings_are_range_checked(tmp_path, anchor, line, table, message):
    """A bad size is refused on load with one line: file, table, field, value and valid range."""
    same_key = anchor.split("=")[0].strip() == line.split("=")[0].strip()
    path = _write(tmp_path, textwrap.dedent(BASE).replace(anchor, line if same_key else f"{anchor}\n{line}", 1))
    with pytest.raises(sweep.SweepError) as e:
        sweep.load(path)
    head = f"{path} {table}: " if table else f"{path}: "
    assert str(e.value).startswith(head + message), str(e.value)
    assert "\n" not in str(e.value)


def test_range_checks_accept_the_edges(tmp_path):
    edges = ("ppo.lam = 0", "ppo.gamma = 1", "ppo.value_clip = -1.0", "env.history = 1",
             "env.push_vel = 0", "env.rewards.weights.action_rate = -0.5", "ppo.entropy_coef = 0",
             "eval.window_s = 2", "seeds = [0]", "max_group = 1", "env.friction_range = [1, 1]")
    text = textwrap.dedent(BASE).replace("[scale.cpu]", "[scale.cpu]\n" + "\n".join(edges), 1)
    text = text.replace("[grid]", "[grid]\ndata_fraction = 1", 1).replace("iterations = 2", "iterations = 1", 1)
    plan = sweep.expand(sweep.load(_write(tmp_path, text)), "cpu", tmp_path)
    c = plan.cells[0].cell
    assert (c.iterations, c.ppo.lam, c.env.history, c.data_fraction) == (1, 0.0, 1, 1.0)
    assert isinstance(c.data_fraction, float) and c.env.friction_range == (1.0, 1.0)
    assert plan.eval["window_s"] == 2.0


def test_every_numeric_setting_has_a_range():
    """A numeric Cell field added later must get its valid range in sweep.RANGES."""
    numeric = [p for p, d in spec.LEAVES.items()
               if d is None or isinstance(d, tuple) or (isinstance(d, (int, float)) and not isinstance(d, bool))]
    assert numeric and [p for p in numeric if p not in sweep.RANGES] == []
    for p, r in sweep.RANGES.items():  # every default is valid
        if p in spec.LEAVES and spec.LEAVES[p] is not None:
            assert r.ok(spec.LEAVES[p]), (p, spec.LEAVES[p])


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_every_sweep_file_loads_and_expands_at_every_scale_it_defines(name):
    sf = sweep.load(SWEEPS / f"{name}.toml")
    assert sorted(sf.scales) == sorted(EXPECTED[name])  # a new scale needs its expected counts above
    for scale in sf.scales:
        plan = sweep.expand(sf, scale, "/tmp/unused-results")
        assert plan.cells and all(c.cell.iterations >= 1 and c.cell.num_envs >= 1 for c in plan.cells)


def test_scale_and_axes(tmp_path):
    sf = sweep.load(_write(tmp_path, BASE + "[scale.gpu]\nnum_envs = 64\niterations = 9\n"))
    with pytest.raises(sweep.SweepError, match="no scale 'tpu'; defined: cpu, gpu"):
        sweep.expand(sf, "tpu")
    plan = sweep.expand(sf, "gpu", tmp_path)
    assert [(c.cell.num_envs, c.cell.iterations) for c in plan.cells] == [(64, 9), (64, 9)]
    # a list for a tuple-valued field is one value; a list of lists is an axis
    one = sweep.load(_write(tmp_path, BASE.replace("[grid]", "[grid]\nenv.push_interval_s = [2.0, 4.0]")))
    assert [c.cell.env.push_interval_s for c in sweep.expand(one, "cpu").cells] == [(2.0, 4.0)] * 2
    two = sweep.load(_write(tmp_path, BASE.replace("[grid]", "[grid]\nenv.push_interval_s = [[2.0, 4.0], [1.0, 2.0]]")))
    assert sorted(c.cell.env.push_interval_s for c in sweep.expand(two, "cpu").cells) == \
        [(1.0, 2.0), (1.0, 2.0), (2.0, 4.0), (2.0, 4.0)]
    # a transfer cell's network must match its source policy's
    with pytest.raises(sweep.SweepError, match="net = .* differs from the pretrained source policy"):
        sweep.load(_write(tmp_path, BASE.replace('backbone = "mlp"', 'backbone = "mlp"\nnet.hidden = [16, 16]')))


def test_devices_for_emulates_missing_gpus():
    import jax

    from study.rl import train

    cpu = jax.devices()[0]
    cell = train.Cell(source="toy_b", target="toy_b", num_envs=8, gpus=4)
    devs, note = devices.devices_for(cell, [cpu])
    assert devs == [cpu] and "asked for 4 GPUs, 1 device(s) present: running 32 environments" in note
    devs, note = devices.devices_for(cell, [cpu] * 8)
    assert len(devs) == 4 and note == ""
    devs, _ = devices.devices_for(dataclasses.replace(cell, num_envs=3, gpus=2, ppo=cell.ppo.replace(minibatches=1)),
                                [cpu] * 4)
    assert len(devs) == 2


def test_result_store_replaces_rows_atomically(tmp_path):
    store = sweep.ResultStore(tmp_path)
    row = {c: None for c in sweep.CELL_COLUMNS}
    row.update(sweep="t", cell_id="a", group_id="g", source="x", target="y", pair="x->y", backbone="mlp",
               method="lora", align=True, rank=8, scope="S7", data_fraction=1.0, gpus=1, num_envs=8, iterations=2,
               seeds="0", status="running", reason="", git_rev="r", config_json="{}")
    curve = {c: 0.0 for c in sweep.CURVE_COLUMNS}
    curve.update(sweep="t", cell_id="a", seed=0)
    store.update([row], [dict(curve, iteration=1)])
    store.update([dict(row, status="done", rank=None)], [dict(curve, iteration=i) for i in (1, 2)])
    (tmp_path / ".cells.parquet.999.tmp").write_bytes(b"half a file")  # what a kill mid-write leaves
    again = sweep.ResultStore(tmp_path)
    cells = again.frames["cells"]
    assert list(cells.columns) == list(sweep.CELL_COLUMNS) and len(cells) == 1
    assert cells["status"].tolist() == ["done"] and pd.isna(cells["rank"].iloc[0])
    assert again.frames["curves"]["iteration"].tolist() == [1, 2]
    assert not list(tmp_path.glob("*.parquet.*.tmp")) or all(p.name.startswith(".cells.parquet.999")
                                                             for p in tmp_path.glob(".*.tmp"))


def test_git_rev_is_the_environments_when_set(monkeypatch):
    """A GPU slice names the revision (ANY2ANY_GIT_REV from build/gpu/REV): the machine's .git may be stale."""
    from study.sweep import store

    monkeypatch.setenv("ANY2ANY_GIT_REV", "abc1234")
    assert store.git_rev() == "abc1234"
    monkeypatch.delenv("ANY2ANY_GIT_REV")
    assert store.git_rev() != "abc1234"


def test_schema_matches_contract():
    """Every parquet column of study.schema is documented in docs/CONTRACTS.md's bullet for its table,
    and the evaluator's rows are eval.parquet rows without the identity columns."""
    import re

    from study import schema
    from study.evaluation import evaluate

    text = (ROOT / "docs" / "CONTRACTS.md").read_text()
    for table, cols in (("cells", schema.CELL_COLUMNS), ("curves", schema.CURVE_COLUMNS), ("eval", schema.EVAL_COLUMNS),
                        ("progress", schema.PROGRESS_COLUMNS)):
        bullet = re.search(rf"^- `{table}\.parquet`(.*?)(?=^- `|^#|\Z)", text, re.S | re.M)
        assert bullet, f"docs/CONTRACTS.md has no bullet for {table}.parquet"
        words = set(re.findall(r"[a-z_]+", bullet.group(1)))
        if "reward_<term>" in bullet.group(1):
            words |= {f"reward_{t}" for t in words}
        if "the `eval.parquet` metric columns" in bullet.group(1):
            words |= set(schema.EVAL_METRIC_COLUMNS)
        missing = [c for c in cols if c not in words]
        assert not missing, f"docs/CONTRACTS.md {table}.parquet does not name the column(s) {missing}"
    assert schema.EVAL_COLUMNS == ("sweep", "cell_id", "seed", *evaluate.EVAL_COLUMNS)
    assert schema.PROGRESS_COLUMNS[-len(schema.EVAL_METRIC_COLUMNS):] == schema.EVAL_METRIC_COLUMNS


# ----------------------------------------------------------------------------- the driver, with a stand-in trainer


def _fake_source(plan):
    """A stand-in for the pretrained toy_a policy: the checkpoint config is all the driver reads."""
    from study.rl import checkpoint, policy_file

    for pre in plan.pretrains.values():
        checkpoint.save(pre.ckpt, {"net": np.zeros(1, np.float32)}, policy_file.config(pre.cell), 6)


def _fake_job(calls, stop_at=None, fail=(), iter_s=0.1):
    """run_group_job's stand-in: writes curves.jsonl like train_group (``iter_s`` seconds an
    iteration) and returns a result."""

    def job(payload):
        calls.append(payload["group_id"])
        if payload["group_id"].split("-")[0] in fail:
            return {"error": "RuntimeError: boom", "finished": False}
        k = len(payload["members"])
        it = payload["members"][0]["iterations"] if stop_at is None else stop_at
        rows = [{"member": m, "seed": payload["members"][m]["seed"], "iteration": i, "env_steps": i * 64,
                 "fps": 100.0, "iter_s": iter_s, **{c: 0.5 for c in CURVE_METRICS}}
                for i in range(1, it + 1) for m in range(k)]
        run_dir = Path(payload["run_dir"])
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "curves.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        if stop_at is not None:
            return {"finished": False, "iteration": it}
        return {"finished": True, "iteration": it, "status": [0] * k, "gpus_used": 1, "compile_s": 1.0,
                "wall_s": 2.0, "policies": [f"policy_{m}.eqx" for m in range(k)], "eval": {}, "eval_note": "",
                "params": [{"trainable": 10, "total": 100, "pct": 10.0}] * k}

    return job


def test_driver_time_budget_resume_and_failures(tmp_path, monkeypatch):
    plan = _plan("smoke", results=tmp_path)
    _fake_source(plan)
    calls = []
    monkeypatch.setattr(driver, "run_group_job", _fake_job(calls, stop_at=3))
    assert sweep.run(plan, progress=False, evaluate=False) == sweep.EXIT_INCOMPLETE
    cells = pd.read_parquet(tmp_path / "smoke" / "cells.parquet")
    assert (cells["status"] == "running").all()
    assert cells["reason"].str.contains("stopped at iteration 3/6").all()
    assert len(pd.read_parquet(tmp_path / "smoke" / "curves.parquet")) == 8 * 3  # partial curves, 8 runs
    first = list(calls)
    # the next invocation resumes the same groups (same run folders); one of them fails
    monkeypatch.setattr(driver, "run_group_job", _fake_job(calls, fail=("lora",)))
    assert sweep.run(plan, progress=False, evaluate=False) == sweep.EXIT_FAILED
    assert calls[len(first):] == first
    cells = pd.read_parquet(tmp_path / "smoke" / "cells.parquet").set_index("cell_id")
    assert sorted(cells["status"]) == ["done", "failed", "failed", "failed"]
    assert (cells.loc[cells["status"] == "failed", "reason"] == "RuntimeError: boom").all()
    curves = pd.read_parquet(tmp_path / "smoke" / "curves.parquet")
    assert not curves.duplicated(["cell_id", "seed", "iteration"]).any()
    # failed cells are skipped unless asked for; --retry-failed reruns exactly them
    n = len(calls)
    assert sweep.run(plan, progress=False, evaluate=False) == sweep.EXIT_FAILED and len(calls) == n
    monkeypatch.setattr(driver, "run_group_job", _fake_job(calls))
    assert sweep.run(plan, retry_failed=True, progress=False, evaluate=False) == sweep.EXIT_OK
    assert [g.split("-")[0] for g in calls[n:]] == ["lora"]
    cells = pd.read_parquet(tmp_path / "smoke" / "cells.parquet")
    assert (cells["status"] == "done").all() and len(cells) == 4
    assert (cells["trainable_pct"] == 10.0).all() and (cells["fps"] == 100.0).all()
    curves = pd.read_parquet(tmp_path / "smoke" / "curves.parquet")
    assert len(curves) == 8 * 6 and curves[["collect_s", "learn_s"]].isna().all().all()  # not measured: NaN
    # a budget too small to start anything: nothing runs, exit 3
    plan2 = _plan("smoke", results=tmp_path / "other")
    _fake_source(plan2)
    n = len(calls)
    assert sweep.run(plan2, time_budget=5, progress=False, evaluate=False) == sweep.EXIT_INCOMPLETE
    assert len(calls) == n
    assert any(e["event"] == "budget_stop" for e in sweep.events(tmp_path / "other" / "smoke"))


def test_export_copies_the_first_seed_policy_of_done_cells(tmp_path, monkeypatch):
    """sources.toml's `export`: done cells publish their seed-0 policy where [pretrain] looks first."""
    plan = _plan("sources", results=tmp_path, only=["backbone=mlp"])
    assert {c.cell_id: c.export for c in plan.selected} == {
        c.cell_id: tmp_path / "checkpoints" / "cpu" / f"{c.record['target']}_mlp.eqx" for c in plan.selected}
    transfer = _plan("transfer", results=tmp_path)
    assert transfer.pretrains["g1/sonic"].ckpt == _plan("sources", results=tmp_path).cells[0].export

    def job(payload):
        k = len(payload["members"])
        stop = payload["group_id"].startswith("scratch-oli")  # this one stops at its time budget
        out = _fake_job([], stop_at=2 if stop else None)(payload)
        for m in range(k):
            (Path(payload["run_dir"]) / f"policy_{m}.eqx").write_bytes(payload["group_id"].encode())
        return out

    monkeypatch.setattr(driver, "run_group_job", job)
    assert sweep.run(plan, progress=False, evaluate=False) == sweep.EXIT_INCOMPLETE
    g1 = tmp_path / "checkpoints" / "cpu" / "g1_mlp.eqx"
    assert g1.read_bytes().startswith(b"scratch-g1-mlp")
    assert not (tmp_path / "checkpoints" / "cpu" / "oli_mlp.eqx").exists()  # not done: nothing published
    assert [e["path"] for e in sweep.events(tmp_path / "sources") if e["event"] == "export"] == [str(g1)]


def test_scale_mismatch_and_prune(tmp_path, monkeypatch):
    gpu = _plan("smoke", "gpu", results=tmp_path)
    _fake_source(gpu)
    monkeypatch.setattr(driver, "run_group_job", _fake_job([]))
    assert sweep.run(gpu, progress=False, evaluate=False) == 0
    cpu = _plan("smoke", "cpu", results=tmp_path)
    _fake_source(cpu)
    with pytest.raises(sweep.SweepError, match=r"holds cells of scale \['gpu'\], this run is scale 'cpu'"):
        sweep.run(cpu, progress=False, evaluate=False)
    assert sweep.run(cpu, progress=False, evaluate=False, prune=True) == 0
    cells = pd.read_parquet(tmp_path / "smoke" / "cells.parquet")
    assert sorted(cells["cell_id"]) == sorted(c.cell_id for c in cpu.cells)
    assert {json.loads(c)["scale"] for c in cells["config_json"]} == {"cpu"}


@pytest.mark.parametrize("edit, message", [
    (lambda c: c.update(task_version=1), "trained on task version 1, this harness runs version"),
    (lambda c: c["net"].update(hidden=[32, 32]), r"trained with net = .*'hidden': \[32, 32\]"),
    (lambda c: c["env"].update(future_frames=3), "trained with env.future_frames = 3, where 10 is asked for"),
    (lambda c: c.pop("backbone"), r"not a policy file of this harness \(no backbone in its config\)"),
])
def test_a_present_source_that_cannot_serve_is_refused_before_anything_runs(tmp_path, monkeypatch, edit, message):
    from study.rl import checkpoint, policy_file

    plan = _plan("smoke", results=tmp_path)
    calls = []
    monkeypatch.setattr(driver, "run_group_job", _fake_job(calls))
    for pre in plan.pretrains.values():
        cfg = policy_file.config(pre.cell)
        edit(cfg)
        checkpoint.save(pre.ckpt, {"net": np.zeros(1, np.float32)}, cfg, 6)
    with pytest.raises(sweep.SweepError, match=message) as e:
        sweep.run(plan, progress=False, evaluate=False)
    assert str(e.value).startswith(str(pre.ckpt)) and "move it away to pretrain again" in str(e.value)
    assert calls == []


# ----------------------------------------------------------------------------- the smoke sweep, killed and rerun


def _cli() -> list[str]:
    """``python -m study sweep`` when every module the study CLI registers imports, else the same
    commands through ``python -m study.sweep``."""
    from study import cli

    if all(importlib.util.find_spec(m) is not None for m in cli.COMMAND_MODULES):
        return [sys.executable, "-m", "study", "sweep"]
    return [sys.executable, "-m", "study.sweep"]


def _env(tmp):
    """Subprocesses inherit XLA_FLAGS (conftest's fast CPU compile flags, as `make smoke` sets them),
    so they compile the same programs as this process and share the persistent cache."""
    return dict(os.environ, JAX_COMPILATION_CACHE_DIR=CACHE, WANDB_MODE="offline", WANDB_DIR=str(tmp),
                WANDB_SILENT="true", PYTHONUNBUFFERED="1")


@pytest.fixture(scope="session")  # session: a module fixture is torn down whenever its worker runs another module
def smoke(tmp_path_factory):
    """The smoke sweep: started, SIGKILLed once its first group is written, then rerun to the end."""
    tmp = tmp_path_factory.mktemp("smoke")
    res = tmp / "results"
    folder = res / "smoke"
    base = _cli() + ["run", str(SWEEPS / "smoke.toml"), "--scale", "cpu", "--results", str(res), "--no-progress"]
    t0 = time.time()
    with open(tmp / "run1.log", "w") as log1:
        p = subprocess.Popen(base, cwd=ROOT, env=_env(tmp), stdout=log1, stderr=subprocess.STDOUT)
        try:
            while True:
                if p.poll() is not None:
                    pytest.fail(f"the sweep ended (rc {p.returncode}) before it was killed:\n"
                                + (tmp / "run1.log").read_text()[-3000:])
                ev = sweep.events(folder)
                if any(e["event"] == "group_written" and e["finished"] for e in ev):
                    break
                if time.time() - t0 > 1500:
                    pytest.fail("no group finished within 1500 s")
                time.sleep(0.2)
            p.send_signal(signal.SIGKILL)
            p.wait(timeout=60)
        finally:
            if p.poll() is None:
                p.kill()
    t_kill = time.time() - t0
    after_kill = {t: pd.read_parquet(folder / f"{t}.parquet") for t in ("cells", "curves")}
    events_kill = sweep.events(folder)
    t1 = time.time()
    run2 = subprocess.run(base + ["--executor", "local", "--wandb"], cwd=ROOT, env=_env(tmp), capture_output=True,
                          text=True, timeout=2400)
    return {"results": res, "folder": folder, "tmp": tmp, "after_kill": after_kill, "events_kill": events_kill,
            "run2": run2, "t_kill": t_kill, "t_rerun": time.time() - t1,
            "log1": (tmp / "run1.log").read_text()}


def test_kill_and_rerun(smoke):
    run2, folder = smoke["run2"], smoke["folder"]
    assert run2.returncode == 0, run2.stdout[-3000:] + run2.stderr[-5000:]
    plan = _plan("smoke", results=smoke["results"])
    groups = sweep.group_cells(plan.cells)
    first = next(e["group_id"] for e in smoke["events_kill"] if e["event"] == "group_written")
    # what the kill left: readable files, the first group done, nothing else done
    cells_k = smoke["after_kill"]["cells"]
    done_k = set(cells_k.loc[cells_k["status"] == "done", "cell_id"])
    assert done_k == {c.cell_id for g in groups if g.group_id == first for c in g.cells}
    assert not cells_k["cell_id"].duplicated().any()
    # after the rerun: every cell done once, no duplicate rows, complete curves
    cells = pd.read_parquet(folder / "cells.parquet")
    curves = pd.read_parquet(folder / "curves.parquet")
    assert sorted(cells["cell_id"]) == sorted(c.cell_id for c in plan.cells)
    assert (cells["status"] == "done").all(), cells[["cell_id", "status", "reason"]]
    assert not curves.duplicated(["cell_id", "seed", "iteration"]).any()
    for c in plan.cells:
        for s in c.seeds:
            its = curves[(curves["cell_id"] == c.cell_id) & (curves["seed"] == s)]["iteration"].tolist()
            assert its == list(range(1, c.cell.iterations + 1))
    # the finished group was not trained again; the pretrained source was reused; the rest went
    # through submitit's local executor
    ev = sweep.events(folder)
    starts = [e["group_id"] for e in ev if e["event"] == "group_start"]
    assert starts.count(first) == 1
    assert sum(1 for e in ev if e["event"] == "pretrain_start") == 1
    rerun = ev[len(smoke["events_kill"]):]
    assert {e["cell_id"] for e in rerun if e["event"] == "skip"} == done_k
    assert any(e["event"] == "pretrain_reuse" for e in rerun)
    assert len((folder / "runs" / first / "attempts.jsonl").read_text().splitlines()) == 1
    assert list((folder / "runs" / "_submitit").rglob("*_log.err"))
    assert "skipping 1 cell(s) already done" in run2.stderr
    # each cell's resolved config, in the parquet and in its run folder
    for r in cells.itertuples():
        cfg = json.loads(r.config_json)
        assert cfg["cell_id"] == r.cell_id and cfg["scale"] == "cpu"
        assert json.loads((folder / "runs" / r.group_id / f"{r.cell_id}.json").read_text()) == cfg
    # wandb: one offline run per cell and seed of the rerun
    n_runs = sum(len(c.seeds) for c in plan.cells if c.cell_id not in done_k)
    assert len(list((smoke["tmp"] / "wandb").glob("offline-run-*"))) == n_runs


def test_smoke_end_to_end(smoke):
    """`make smoke`: every stage on the CPU, the parquet files exactly as the contract says, figures."""
    from study.report import data, plots

    assert smoke["run2"].returncode == 0
    folder = smoke["folder"]
    for t, cols in {"cells": sweep.CELL_COLUMNS, "curves": sweep.CURVE_COLUMNS, "eval": sweep.EVAL_COLUMNS}.items():
        if t == "eval" and not (folder / "eval.parquet").exists():
            continue
        df = pd.read_parquet(folder / f"{t}.parquet")
        assert tuple(df.columns) == cols
    cells = pd.read_parquet(folder / "cells.parquet")
    assert set(cells["pair"]) == {"toy_a->toy_b"} and set(cells["method"]) == {"lora", "scratch"}
    lora = cells[cells["method"] == "lora"]
    assert (lora["trainable_pct"] < 100).all() and (cells.loc[cells["method"] == "scratch", "trainable_pct"] == 100).all()
    assert (cells["gpus_used"] == 1).all() and (cells["fps"] > 0).all() and (cells["compile_s"] > 0).all()
    assert len(set(lora["trainable_params"])) == 2  # S1 and S7 train different sites
    curves = pd.read_parquet(folder / "curves.parquet")
    assert np.isfinite(curves[list(CURVE_METRICS)].to_numpy()).all()
    assert (curves["env_steps"] == curves["iteration"] * 8 * 8).all()
    # every finished group's result.json names its policies with the SHA-256 of their arrays
    from study.rl import checkpoint

    for gid in set(cells["group_id"]):
        res = json.loads((folder / "runs" / gid / "result.json").read_text())
        assert len(res["policy_sha256"]) == len(res["policies"]) > 0
        for name, sha in zip(res["policies"], res["policy_sha256"]):
            assert checkpoint.digest(folder / "runs" / gid / name, check=True) == sha
    ev = pd.read_parquet(folder / "eval.parquet")
    assert len(ev) == len(cells) * 2  # seed 0 of every cell on static and lafan
    assert set(ev["set"]) == {"static_synthetic", "lafan_synthetic"} and not ev.duplicated(["cell_id", "seed", "set"]).any()
    assert ev["success_rate"].between(0, 1).all()
    out = plots.figures(smoke["results"], sweeps=["smoke"])
    kinds = {a.kind for a in out.artifacts}
    assert {"curves", "scope", "radar", "data_fraction", "cost"} <= kinds, out.skipped
    print(f"\nsmoke sweep: first run killed after {smoke['t_kill']:.0f} s, rerun {smoke['t_rerun']:.0f} s")


def test_progress_evaluates_running_runs_and_copies_done_ones(smoke, tmp_path):
    """`study sweep progress` on the smoke results: a done run's rows are its eval rows; a run marked
    running is evaluated from its policy file, which gives the same numbers (the same policy), at that
    file's iteration, with the env-steps and training time of its curves and attempts; a second call
    adds nothing."""
    import shutil

    from study import schema
    from study.rl import checkpoint
    from study.sweep import progress

    res = tmp_path / "results"
    shutil.copytree(smoke["results"], res, ignore=shutil.ignore_patterns("ckpt_*", "_submitit", "wandb"))
    folder = res / "smoke"
    cells = pd.read_parquet(folder / "cells.parquet")
    running = cells["cell_id"].iloc[0]
    cells.loc[cells["cell_id"] == running, "status"] = "running"
    cells.to_parquet(folder / "cells.parquet")
    plan = _plan("smoke", results=res)
    said = []
    assert progress.record(plan, log=said.append) == 2 * len(cells)  # seed 0 (eval.seeds) on two sets per cell
    assert sum("evaluated" in x for x in said) == 1 and sum("copied" in x for x in said) == len(cells) - 1
    prog = pd.read_parquet(folder / "progress.parquet")
    assert tuple(prog.columns) == schema.PROGRESS_COLUMNS
    ev = pd.read_parquet(folder / "eval.parquet")
    metrics = ["success_rate", "tracked_frac", "mpjpe_mm", "window_success_rate", "window_mpjpe_mm", "n_windows"]
    key = ["cell_id", "seed", "set"]
    both = prog.merge(ev, on=key, suffixes=("", "_eval"))
    assert len(both) == len(prog)
    for m in metrics:
        np.testing.assert_allclose(both[m].astype(float), both[f"{m}_eval"].astype(float), rtol=1e-6, err_msg=m)
    row = cells.set_index("cell_id").loc[running]
    mine = prog[prog["cell_id"] == running]
    run_dir = folder / "runs" / row["group_id"]
    meta = json.loads((run_dir / "group.json").read_text())
    k = dict(zip(meta["cells"], meta["member_index"]))[running][0]  # seed 0's member
    assert set(mine["iteration"]) == {checkpoint.header(run_dir / f"policy_{k}.eqx")[1]} == {6}
    assert set(mine["env_steps"]) == {6 * 8 * 8}  # 6 iterations x 8 envs x 8 steps
    wall = sum(json.loads(x)["wall_s"] for x in (run_dir / "attempts.jsonl").read_text().splitlines())
    np.testing.assert_allclose(mine["train_s"], wall)
    assert progress.record(plan, log=said.append) == 0


def test_train_seconds_count_the_attempts_up_to_an_iteration():
    from study.sweep.progress import train_seconds

    attempts = [{"to": 100, "wall_s": 30.0, "gpus_used": 1}, {"to": 250, "wall_s": 45.0, "gpus_used": 2},
                {"to": 400, "wall_s": 60.0, "gpus_used": 1}]
    assert train_seconds(attempts, 250) == (75.0, 2)
    assert train_seconds(attempts, 400) == (135.0, 2)
    assert train_seconds(attempts, 99) == (0.0, 0)


# ----------------------------------------------------------------------------- grouped == one by one


TIGHT_ITERATIONS = 1  # iterations compared at 1e-4; see test_group_matches_cells_run_alone


def test_group_matches_cells_run_alone(smoke, tmp_path):
    """The smoke scratch cell's two seeds trained as one vmapped group (by the sweep) and each alone.

    The K=2 and K=1 programs compute the same thing but XLA tiles the batch differently, so they
    round differently (measured: 1e-7 to 3e-6 relative in the first iteration's metrics). Adam's
    first step turns those last-bit differences of near-zero gradients into parameter differences
    of up to 4e-4 relative (measured, with the tests' XLA flags), and contact events and
    terminations amplify them chaotically in the rollouts after it: the second iteration's
    body angular-velocity reward differed by 2e-3 in one of two measured code versions and by 5e-7
    in the other. So only the first TIGHT_ITERATIONS iterations are compared (within 1e-4 relative
    or 1e-5 absolute): a rollout and a full PPO update, whose loss, KL and gradient norm are its
    metrics. The later iterations must be finite."""
    from study.rl import train

    plan = _plan("smoke", results=smoke["results"])
    cell = next(c for c in plan.cells if c.record["method"] == "scratch")
    grouped = pd.read_parquet(smoke["folder"] / "curves.parquet")
    grouped = grouped[grouped["cell_id"] == cell.cell_id]
    compile_s = []
    for m in cell.members:
        g = sweep.build_group([m])
        out = train.train_group(g, tmp_path / f"seed{m.seed}", ckpt_every=100)
        compile_s.append(out["compile_s"])
        alone = pd.DataFrame(out["curves"]).sort_values("iteration")
        mine = grouped[grouped["seed"] == m.seed].sort_values("iteration")
        assert alone["iteration"].tolist() == mine["iteration"].tolist() == list(range(1, m.iterations + 1))
        for col in CURVE_METRICS:
            a, b = alone[col].to_numpy(), mine[col].to_numpy()
            rel = np.abs(a - b) / np.maximum(np.abs(b), 1e-6)
            msg = f"seed {m.seed}: {col}: relative differences per iteration {np.round(rel, 7).tolist()}"
            np.testing.assert_allclose(a[:TIGHT_ITERATIONS], b[:TIGHT_ITERATIONS], rtol=1e-4, atol=1e-5, err_msg=msg)
            assert np.isfinite(a).all(), msg
    assert compile_s[1] < compile_s[0]  # the second cell reused the first one's compiled program


# ----------------------------------------------------------------------------- sharding over devices

SHARD_SCRIPT = r"""
import json, sys
import jax
import numpy as np
from study.rl import devices as devices_mod, train

def host(x):
    return np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)

assert jax.device_count() == 4, jax.devices()
members = [train.Cell.from_dict(d) for d in json.loads(sys.argv[1])]
devices = jax.devices()
group = train.make_group(members)
state = group.initial_state()
placed = devices_mod.shard_state(state, devices)
leaf = placed.env_state.data.qpos
out = {"qpos_devices": len(leaf.sharding.device_set),
       "qpos_shards": sorted({str(tuple((x.start, x.stop) for x in s.index)) for s in leaf.addressable_shards}),
       "same_values": all(bool(np.array_equal(host(a), host(b)))
                          for a, b in zip(jax.tree.leaves(placed), jax.tree.leaves(state)))}
# one iteration (rollout and PPO update) unsharded and sharded, in this same 4-device process
u = train.train_group(group, sys.argv[2] + "/u", iterations=1)
sharded = devices_mod.shard_group(group, devices)
s1 = train.train_group(sharded, sys.argv[2] + "/s", iterations=1)
pairs = list(zip(jax.tree.leaves((u["state"].trainable, u["state"].norm)),
                 jax.tree.leaves((s1["state"].trainable, s1["state"].norm))))
out["param_max_abs_diff"] = max(float(np.max(np.abs(host(a) - host(b)), initial=0.0)) for a, b in pairs)
out["param_max_abs"] = max(float(np.max(np.abs(host(a)), initial=0.0)) for a, _ in pairs)
out["unsharded"], out["sharded"] = u["curves"], s1["curves"]
# resume the sharded run from its checkpoint for two more iterations: the state stays sharded
s3 = train.train_group(sharded, sys.argv[2] + "/s", iterations=3)
st = s3["state"]
out["resumed_iterations"] = sorted({r["iteration"] for r in s3["curves"]})
out["resumed_finite"] = bool(np.all(np.isfinite([r["reward_total"] for r in s3["curves"]])))
out["env_devices"] = len(st.env_state.data.qpos.sharding.device_set)
out["params_replicated"] = all(x.sharding.is_fully_replicated for x in jax.tree.leaves(st.trainable))
print("RESULT " + json.dumps(out))
"""


def test_shard_state_over_four_cpu_devices(tmp_path):
    """The smoke scratch group (2 runs x 8 envs) with its environments sharded over 4 host devices.

    One full iteration (rollout and PPO update) matches the unsharded program of the same process
    within float tolerance, parameters included. Later iterations are not compared: the update's
    reductions sum in another order across devices, and the next rollouts' discrete events
    (terminations, resets) amplify that rounding, as they do between any two XLA builds."""
    plan = _plan("smoke", results=tmp_path / "results")  # a scratch cell: no source to train
    cell = next(c for c in plan.cells if c.record["method"] == "scratch")
    members = json.dumps([m.to_dict() for m in cell.members])
    env = _env(tmp_path)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    r = subprocess.run([sys.executable, "-c", SHARD_SCRIPT, members, str(tmp_path)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stderr[-5000:]
    got = json.loads(next(x for x in r.stdout.splitlines() if x.startswith("RESULT "))[7:])
    assert got["qpos_devices"] == 4 and got["same_values"]
    assert len(got["qpos_shards"]) == 4  # four slices of the env axis (2 envs each)
    assert got["param_max_abs_diff"] <= 1e-5 * max(1.0, got["param_max_abs"])
    a, b = pd.DataFrame(got["sharded"]), pd.DataFrame(got["unsharded"])
    assert a["seed"].tolist() == b["seed"].tolist() == [m.seed for m in cell.members]
    for col in CURVE_METRICS:
        np.testing.assert_allclose(a[col].to_numpy(), b[col].to_numpy(), rtol=1e-4, atol=1e-6, err_msg=col)
    assert got["resumed_iterations"] == [1, 2, 3] and got["resumed_finite"]
    assert got["env_devices"] == 4 and got["params_replicated"]


def test_eval_job_reevaluates_rows_missing_a_column(tmp_path, monkeypatch):
    """Stored evaluation rows written before a column joined the schema, or made with other [eval]
    settings (here max_clips), are evaluated again; complete rows are kept."""
    from study.evaluation import evaluate

    calls = []

    def fake(policy, sets, **kw):
        calls.append(Path(policy).name)
        return [{**{c: 0.5 for c in sweep.EVAL_COLUMNS}, "set": s} for s in sets]

    monkeypatch.setattr(evaluate, "evaluate_policy", fake)
    want = [c for c in sweep.EVAL_COLUMNS if c not in ("sweep", "cell_id", "seed")]
    full = {**{c: 1.0 for c in want}, "set": "static", "window_s": 10.0, "window_stride_s": 2.5, "n_windows": 8,
            "n_windows_all": 40}
    old = {c: v for c, v in full.items() if c != "tracked_frac"}
    other = {**full, "n_windows": 40}  # all 40 windows: made without the job's max_clips = 8
    result = {"status": [0, 0, 1, 0], "policies": ["policy_0.eqx", "policy_1.eqx", "policy_2.eqx", "policy_3.eqx"],
              "eval": {"0": [old], "1": [full], "3": [other]}}
    job = {"eval": {"sets": ["static"], "max_clips": 8}, "eval_members": [0, 1, 2, 3], "group_id": "g"}
    out = sweep_job._eval_job(job, result, tmp_path, tmp_path, time.time())
    assert calls == ["policy_0.eqx", "policy_3.eqx"]  # member 1 is complete, member 2 failed in training
    assert out["eval"]["0"] == [{**{c: 0.5 for c in want}, "set": "static"}]
    assert out["eval"]["1"] == [full]
    assert json.loads((tmp_path / "result.json").read_text())["eval"]["0"] == out["eval"]["0"]


def test_eval_only_evaluates_done_cells_and_trains_nothing(tmp_path, monkeypatch):
    """--eval-only (a GPU's results evaluated on a CPU): the done group is evaluated, the unfinished
    one is not resumed and no source is trained; the run says how many cells it left (exit 3)."""
    plan = _plan("smoke", results=tmp_path)
    _fake_source(plan)
    calls, modes = [], []
    done, stopped = _fake_job(calls), _fake_job(calls, stop_at=2)

    def job(payload):
        modes.append(payload["mode"])
        out = (stopped if payload["group_id"].startswith("lora") else done)(payload)
        if out["finished"]:  # what the evaluation of a done group reads
            (Path(payload["run_dir"]) / "result.json").write_text(json.dumps(out))
        return out

    monkeypatch.setattr(driver, "run_group_job", job)
    assert sweep.run(plan, progress=False, evaluate=False) == sweep.EXIT_INCOMPLETE
    assert modes == ["train", "train"]
    for pre in plan.pretrains.values():  # a missing source is not pretrained either
        pre.ckpt.unlink()
    assert sweep.run(plan, progress=False, train_cells=False) == sweep.EXIT_INCOMPLETE
    assert modes == ["train", "train", "eval"] and calls[-1].startswith("scratch")
    ev = [e for e in sweep.events(tmp_path / "smoke") if e["event"] == "eval_only"]
    lora = [c for c in plan.cells if c.record["method"] == "lora"]
    assert len(ev) == 1 and ev[0]["untrained"] == len(lora)
    cells = pd.read_parquet(tmp_path / "smoke" / "cells.parquet")
    assert sorted(cells["status"]) == sorted(["done"] * (len(plan.cells) - len(lora)) + ["running"] * len(lora))


def test_no_pretrain_stops_before_anything_runs_when_a_source_is_missing(tmp_path, monkeypatch):
    """--no-pretrain (every slice.sh step): a missing source ends the step in one line, writing nothing;
    a present one runs as usual."""
    plan = _plan("smoke", results=tmp_path)
    calls = []
    monkeypatch.setattr(driver, "run_group_job", _fake_job(calls))
    with pytest.raises(sweep.SweepError, match=r"smoke.toml: source\(s\) not present and pretraining is off "
                                               r"\(--no-pretrain\): toy_a/mlp at .*toy_a_mlp.eqx"):
        sweep.run(plan, progress=False, evaluate=False, pretrain=False)
    assert calls == [] and not (tmp_path / "smoke").exists()
    _fake_source(plan)
    assert sweep.run(plan, progress=False, evaluate=False, pretrain=False) == sweep.EXIT_OK and len(calls) == 2
    for pre in plan.pretrains.values():  # done cells need no source: a rerun without it is fine
        pre.ckpt.unlink()
    assert sweep.run(plan, progress=False, evaluate=False, pretrain=False) == sweep.EXIT_OK and len(calls) == 2


def test_a_group_whose_checkpoint_cannot_come_back_starts_only_if_it_can_finish(tmp_path, monkeypatch):
    """--max-unfinished-mb: after the first group (a rate seen: 2 runs x 8 envs x 8 steps in 10 s an
    iteration = 12.8 env-steps/s), the LoRA group (6 runs, 6 iterations: 6 x 6 x 64 / 12.8 = 180 s,
    plus 60 s of startup) is not started with 100 s left, and is with 1000 s."""
    plan = _plan("smoke", results=tmp_path)
    _fake_source(plan)
    calls = []
    monkeypatch.setattr(driver, "run_group_job", _fake_job(calls, iter_s=10.0))
    assert driver._ckpt_mb(sweep.group_cells(plan.cells, plan.max_group)[0]) > train_mod.ENV_STATE_MAX_MB
    assert sweep.run(plan, progress=False, evaluate=False, time_budget=100, max_unfinished_mb=1.0) == \
        sweep.EXIT_INCOMPLETE
    assert len(calls) == 1
    stop = [e for e in sweep.events(tmp_path / "smoke") if e["event"] == "budget_stop"]
    assert len(stop) == 1 and "need about 240 s at 13 env-steps/s" in stop[0]["reason"]
    assert sweep.run(plan, progress=False, evaluate=False, time_budget=1000, max_unfinished_mb=1.0) == sweep.EXIT_OK
    assert len(calls) == 2


def test_the_rate_file_carries_program_rates_to_the_next_sweep_of_a_call(tmp_path, monkeypatch):
    """--rate-file (slice.sh: one per call): each group's rate (12.8 env-steps/s, as above) is appended
    to it, and a later sweep reading it holds back even its first group when that cannot finish, or
    start any group when the startups it lists are longer than the time left; a malformed line is an error naming the file, the line and the field."""
    plan = _plan("smoke", results=tmp_path / "a")
    _fake_source(plan)
    calls = []
    monkeypatch.setattr(driver, "run_group_job", _fake_job(calls, iter_s=10.0))
    rates = tmp_path / "rates.jsonl"
    assert sweep.run(plan, progress=False, evaluate=False, time_budget=1000, max_unfinished_mb=1.0,
                     rate_file=rates) == sweep.EXIT_OK
    lines = [json.loads(x) for x in rates.read_text().splitlines()]
    assert len(lines) == 2 and lines[0]["sweep"] == "smoke" and lines[0]["env_steps_per_s"] == pytest.approx(12.8)
    other = _plan("smoke", results=tmp_path / "b")
    _fake_source(other)
    calls.clear()
    assert sweep.run(other, progress=False, evaluate=False, time_budget=70, max_unfinished_mb=1.0,
                     rate_file=rates) == sweep.EXIT_INCOMPLETE
    assert calls == []  # 60 s of startup + 2 runs x 8 envs x 8 steps x its iterations / 12.8 > 70 s
    assert sweep.run(other, progress=False, evaluate=False, time_budget=70, max_unfinished_mb=1.0) == \
        sweep.EXIT_INCOMPLETE and len(calls) == 1  # without the file its first group starts
    calls.clear()  # a slow startup seen earlier in the call: nothing starts with less time than that
    rates.write_text(json.dumps({"env_steps_per_s": None, "startup_s": 200.0}) + "\n")
    assert sweep.run(_plan("smoke", results=tmp_path / "c"), progress=False, evaluate=False, time_budget=100,
                     rate_file=rates) == sweep.EXIT_INCOMPLETE and calls == []
    rates.write_text('{"env_steps_per_s": "fast"}\n')
    with pytest.raises(sweep.SweepError, match=r"rates.jsonl: line 1: field env_steps_per_s"):
        sweep.run(other, progress=False, evaluate=False, time_budget=100, max_unfinished_mb=1.0, rate_file=rates)
    rates.write_text("\n{not json\n")
    with pytest.raises(sweep.SweepError, match=r"rates.jsonl: line 2: not JSON"):
        sweep.run(other, progress=False, evaluate=False, time_budget=100, max_unfinished_mb=1.0, rate_file=rates)


def test_every_slice_transfer_reads_a_source_the_sources_sweep_exports():
    """A GPU call's steps never pretrain: every [pretrain] source of a sweep at scale slice is a
    policy sources.toml exports at scale slice (GPU queue steps 2 and 8)."""
    res = Path("/tmp/unused-results")
    exports = {c.export for c in _plan("sources", "slice", res).cells}
    for name in sorted(EXPECTED):
        if "slice" not in EXPECTED[name] or name == "sources":
            continue
        for key, pre in _plan(name, "slice", res).pretrains.items():
            assert pre.ckpt in exports, f"{name}.toml [scale.slice] {key}: {pre.ckpt} is not a sources export"


def test_scale_pretrain_ckpt_points_at_another_scales_source(tmp_path):
    """transfer_mlp at scale slice transfers from the GPU source sources.toml exports at scale slice
    (checkpoints/slice/), not from its own scale's pretraining."""
    res = tmp_path / "results"
    sl, cl = _plan("transfer_mlp", "slice", res), _plan("transfer_mlp", "cpu_long", res)
    want = res / "checkpoints" / "slice" / "g1_mlp.eqx"
    assert sl.pretrains["g1/mlp"].ckpt == want
    assert cl.pretrains["g1/mlp"].ckpt == res / "checkpoints" / "cpu_long" / "g1_mlp.eqx"
    src = _plan("sources", "slice", res)
    g1 = [c for c in src.cells if c.record["target"] == "g1" and c.record["backbone"] == "mlp"]
    assert [c.export for c in g1] == [want]  # what the sources sweep exports at scale slice
    lora = [c for c in sl.cells if c.record["method"] == "lora"]
    assert [c.cell.source_ckpt for c in lora] == [str(want)] * 2  # g1->h1 and g1->oli
    assert _plan("transfer_mlp", "cpu", res).pretrains["g1/mlp"].ckpt == res / "checkpoints" / "cpu" / "g1_mlp.eqx"
    bad = (SWEEPS / "transfer_mlp.toml").read_text().replace(
        'pretrain.ckpt = "checkpoints/slice/{robot}_{backbone}.eqx"', "pretrain.ckpt = 3")
    (tmp_path / "bad.toml").write_text(bad)
    with pytest.raises(sweep.SweepError, match=r"scale.slice.*pretrain.ckpt must be a .eqx path"):
        sweep.load(tmp_path / "bad.toml")
    # two sources may not share one checkpoint path (the scale's template must name the backbone)
    two = (SWEEPS / "scope.toml").read_text().replace(
        "pretrain.iterations = 10000", 'pretrain.iterations = 10000\npretrain.ckpt = "checkpoints/oli.eqx"', 1)
    (tmp_path / "two.toml").write_text(two)
    with pytest.raises(sweep.SweepError, match=r"\[pretrain\] oli/transformer: its checkpoint .*oli.eqx is also "
                                               r"oli/mlp's"):
        sweep.load(tmp_path / "two.toml")
