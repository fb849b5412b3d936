"""Checkpoints: bit-exact round trip into a template, clear errors, atomic writes, run-folder helpers,
and the converter of first-format policy files."""

import json
import os
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from study.rl import checkpoint as ck


class Head(eqx.Module):
    w: jax.Array
    b: jax.Array
    name: str = eqx.field(static=True, default="head")


def _tree():
    key = jax.random.key(42)
    return {
        "params": {"actor": (Head(jnp.arange(6, dtype=jnp.float32).reshape(2, 3) / 7, jnp.zeros(3)),
                             Head(jnp.full((3, 1), -0.1, jnp.bfloat16), jnp.ones(1, jnp.float16))),
                   "log_std": jnp.log(jnp.full((1,), 0.6))},
        "norm": {"mean": np.array([1.5, -2.0], np.float64), "count": jnp.float32(123.0)},
        "key_data": jax.random.key_data(key),  # uint32 (2,)
        "steps": (jnp.int32(7), np.arange(4, dtype=np.int64), np.array([True, False])),
        "empty": {},
        "nothing": None,
    }


def _bits(x):
    a = np.asarray(x)
    return a.dtype, a.shape, a.tobytes()


def test_round_trip_bit_exact(tmp_path):
    tree = _tree()
    cfg = {"lr": 5e-5, "robot": "oli", "dims": [1, 2]}
    p = ck.save(tmp_path / "ckpt_000003.eqx", tree, cfg, 3, extra={"wall_s": np.float32(1.5)})
    assert ck.header(p) == (cfg, 3, {"wall_s": 1.5})
    # a template: numpy leaves come back as numpy arrays (float64 kept), jax ones from their shapes
    like = jax.tree.map(lambda x: np.zeros_like(x) if isinstance(x, np.ndarray) else jax.ShapeDtypeStruct(x.shape, x.dtype),
                        tree)
    got, cfg2, it, extra = ck.load(p, like=like)
    assert cfg2 == cfg and it == 3 and extra == {"wall_s": 1.5}
    assert jax.tree.structure(got) == jax.tree.structure(tree)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(tree)):
        assert _bits(a) == _bits(b)
    assert got["params"]["actor"][1].w.dtype == jnp.bfloat16 and got["params"]["actor"][1].name == "head"


def test_optimizer_state_into_a_fresh_one(tmp_path):
    params = {"w": jnp.ones((2, 2)), "b": jnp.zeros(2)}
    opt = optax.adam(1e-3)
    state = opt.init(params)
    _, state = opt.update(jax.tree.map(jnp.ones_like, params), state, params)
    p = ck.save(tmp_path / "s.eqx", {"opt": state}, {}, 1)
    got, *_ = ck.load(p, like={"opt": opt.init(params)})
    assert jax.tree.structure(got["opt"]) == jax.tree.structure(state)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(state)):
        assert _bits(a) == _bits(b)
    with pytest.raises(ck.CheckpointError, match="has 5 leaves, the template has 3"):
        ck.load(p, like={"opt": opt.init({"w": params["w"]})})
    # a template whose leaves line up in number but not in name or shape is refused by name
    with pytest.raises(ck.CheckpointError, match=r"leaf \['opt'\]\[0\].mu\['b'\] float32\(2,\) does not match"):
        ck.load(p, like={"opt": opt.init({"b": jnp.zeros(3), "w": params["w"]})})


def test_keys_must_be_key_data(tmp_path):
    with pytest.raises(TypeError, match="key_data"):
        ck.save(tmp_path / "k.eqx", {"key": jax.random.key(0)}, {}, 0)
    with pytest.raises(TypeError, match="not a plain array"):
        ck.save(tmp_path / "k.eqx", {"x": 1.5}, {}, 0)


def test_missing_and_corrupt_files_name_the_file(tmp_path):
    like = {"big": jax.ShapeDtypeStruct((4096,), jnp.float32)}
    missing = tmp_path / "ckpt_000001.eqx"
    with pytest.raises(ck.CheckpointError, match="ckpt_000001.eqx does not exist"):
        ck.load(missing, like=like)
    big = np.arange(4096, dtype=np.float32)
    data = ck.save(tmp_path / "ckpt_000002.eqx", {"big": big}, {"a": 1}, 2).read_bytes()
    trunc = tmp_path / "trunc.eqx"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(ck.CheckpointError, match="trunc.eqx is corrupt"):
        ck.load(trunc, like=like)
    # one flipped bit inside the stored array data: the SHA-256 of the leaves catches it
    i = data.index(big[2000:2002].tobytes())
    flipped = bytearray(data)
    flipped[i] ^= 0x01
    bad = tmp_path / "flipped.eqx"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(ck.CheckpointError, match="flipped.eqx is corrupt"):
        ck.load(bad, like=like)
    # digest: the header's SHA-256 of the arrays, the same in both files; check=True reads and verifies them
    assert ck.digest(bad) == ck.digest(tmp_path / "ckpt_000002.eqx", check=True)
    assert len(ck.digest(bad)) == 64
    with pytest.raises(ck.CheckpointError, match="flipped.eqx is corrupt"):
        ck.digest(bad, check=True)
    foreign = tmp_path / "foreign.eqx"
    foreign.write_bytes(b"hello\n")
    with pytest.raises(ck.CheckpointError, match="foreign.eqx is not a study-checkpoint 2 file"):
        ck.header(foreign)
    # a first-format archive names the command that converts it
    old = tmp_path / "policy_0.npz"
    np.savez(old, x=np.zeros(2))
    with pytest.raises(ck.CheckpointError, match="first format .*study convert-policy"):
        ck.header(old)


def test_missing_header_field(tmp_path):
    p = ck.save(tmp_path / "c.eqx", {"x": jnp.zeros(2)}, {}, 5)
    magic, head, body = p.read_bytes().split(b"\n", 2)
    h = json.loads(head)
    del h["iteration"]
    p.write_bytes(magic + b"\n" + json.dumps(h).encode() + b"\n" + body)
    with pytest.raises(ck.CheckpointError, match="'iteration' is missing"):
        ck.header(p)


def test_atomic_write_leaves_no_partial_file(tmp_path, monkeypatch):
    p = ck.save(tmp_path / "ckpt_000001.eqx", {"x": jnp.ones(3)}, {"v": 1}, 1)
    before = p.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        ck.save(p, {"x": jnp.zeros(3)}, {"v": 2}, 2)
    monkeypatch.undo()
    assert sorted(os.listdir(tmp_path)) == ["ckpt_000001.eqx"]  # no temp file left
    assert p.read_bytes() == before  # the old checkpoint is intact
    with pytest.raises(TypeError, match="JSON"):
        ck.save(tmp_path / "ckpt_000009.eqx", {"x": jnp.ones(1)}, {"bad": object()}, 9)
    assert sorted(os.listdir(tmp_path)) == ["ckpt_000001.eqx"]


def test_latest_and_prune(tmp_path):
    assert ck.latest(tmp_path / "nope") is None
    assert ck.latest(tmp_path) is None
    for it in (1, 20, 3, 100):
        ck.save(ck.ckpt_path(tmp_path, it), {"i": jnp.int32(it)}, {}, it)
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / ".ckpt_000500.eqx.abc.tmp").write_bytes(b"partial")
    assert ck.latest(tmp_path) == tmp_path / "ckpt_000100.eqx"
    assert ck.iteration_of(ck.latest(tmp_path)) == 100
    removed = ck.prune(tmp_path, keep=2)
    assert sorted(x.name for x in removed) == ["ckpt_000001.eqx", "ckpt_000003.eqx"]
    left = sorted(x.name for x in Path(tmp_path).glob("ckpt_*.eqx"))
    assert left == ["ckpt_000020.eqx", "ckpt_000100.eqx"]
    assert (tmp_path / "notes.txt").exists()
    tree, _, it, _ = ck.load(ck.latest(tmp_path), like={"i": jnp.int32(0)})
    assert it == 100 and int(tree["i"]) == 100
    # a run folder of first-format learner checkpoints only is not silently started over
    old = tmp_path / "old"
    old.mkdir()
    (old / "ckpt_000010.npz").write_bytes(b"PK")
    with pytest.raises(ck.CheckpointError, match="old: its learner checkpoints are of the harness's first format"):
        ck.latest(old)


def test_source_mismatch_names_the_first_field_that_differs():
    from study.rl import policy_file
    from study.rl.cell import TASK_VERSION

    want = {"target": "g1", "backbone": "mlp", "net": {"hidden": [512, 256], "d_model": 128},
            "env": {"history": 10, "future_frames": 10}}
    cfg = {**json.loads(json.dumps(want)), "task_version": TASK_VERSION}
    fields = ("target", "backbone", "net.hidden", "env.history", "env.future_frames")
    assert policy_file.source_mismatch(cfg, want, fields) is None
    assert policy_file.source_mismatch(cfg, {**want, "net": {"hidden": (512, 256)}}, fields) is None  # tuple == list
    assert policy_file.source_mismatch({**cfg, "target": "h1"}, want, fields) == \
        "trained with target = 'h1', where 'g1' is asked for"
    assert policy_file.source_mismatch({**cfg, "env": {"history": 5, "future_frames": 1}}, want, fields) == \
        "trained with env.history = 5, where 10 is asked for"  # the first of the fields, in their order
    assert policy_file.source_mismatch({k: v for k, v in cfg.items() if k != "task_version"}, want, fields) \
        .startswith("trained on task version 1,")
    assert policy_file.source_mismatch({**cfg, "net": [1]}, want, fields) == \
        "not a policy file of this harness (no net.hidden in its config)"
