"""Checkpoints: bit-exact round trip, clear errors, atomic writes, run-folder helpers."""

import os
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from study.rl import checkpoint as ck


def _tree():
    key = jax.random.key(42)
    return {
        "params": {
            "actor": {"layers": [{"w": jnp.arange(6, dtype=jnp.float32).reshape(2, 3) / 7, "b": jnp.zeros(3)},
                                 {"w": jnp.full((3, 1), -0.1, jnp.bfloat16)}],
                      "log_std": jnp.log(jnp.full((1,), 0.6))},
            "odd/name%": jnp.ones(2, jnp.float16),
        },
        "norm": {"mean": np.array([1.5, -2.0], np.float64), "count": jnp.float32(123.0)},
        "key_data": jax.random.key_data(key),  # uint32 (2,)
        "key": jax.random.split(key, 3),  # typed key array
        "steps": (jnp.int32(7), np.arange(4, dtype=np.int64), np.array([True, False])),
        "empty": {},
        "nothing": None,
    }


def _bits(x):
    if jnp.issubdtype(jnp.asarray(x).dtype, jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    a = np.asarray(x)
    return a.dtype, a.shape, a.tobytes()


def test_round_trip_bit_exact(tmp_path):
    tree = _tree()
    cfg = {"lr": 5e-5, "robot": "oli", "dims": [1, 2]}
    p = ck.save(tmp_path / "ckpt_000003.npz", tree, cfg, 3, extra={"wall_s": np.float32(1.5)})
    got, cfg2, it, extra = ck.load(p)
    assert cfg2 == cfg and it == 3 and extra == {"wall_s": 1.5}
    assert jax.tree.structure(got) == jax.tree.structure(tree)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(tree)):
        assert _bits(a) == _bits(b)
    assert got["params"]["actor"]["layers"][1]["w"].dtype == jnp.bfloat16
    assert got["key_data"].dtype == np.uint32
    # the typed key draws the same numbers after the round trip
    np.testing.assert_array_equal(jax.random.normal(got["key"][1], (3,)), jax.random.normal(tree["key"][1], (3,)))
    assert isinstance(got["steps"], tuple) and isinstance(got["params"]["actor"]["layers"], list)
    with np.load(p, allow_pickle=False) as z:  # readable by plain numpy, keyed by path
        assert "params/actor/layers/0/w" in z.files and "params/odd%2Fname%25" in z.files


def test_optimizer_state_with_template(tmp_path):
    params = {"w": jnp.ones((2, 2)), "b": jnp.zeros(2)}
    opt = optax.adam(1e-3)
    state = opt.init(params)
    _, state = opt.update(jax.tree.map(jnp.ones_like, params), state, params)
    p = ck.save(tmp_path / "s.npz", {"opt": state}, {}, 1)
    raw, *_ = ck.load(p)
    assert isinstance(raw["opt"][0], dict) and "mu" in raw["opt"][0]  # nodes come back as dicts
    got, *_ = ck.load(p, like={"opt": opt.init(params)})
    assert jax.tree.structure(got["opt"]) == jax.tree.structure(state)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(state)):
        assert _bits(a) == _bits(b)
    with pytest.raises(ck.CheckpointError, match="leaves"):
        ck.load(p, like={"opt": opt.init({"w": params["w"]})})


def test_single_array_tree(tmp_path):
    p = ck.save(tmp_path / "a.npz", jnp.arange(3), {"x": 1}, 0)
    got, *_ = ck.load(p)
    np.testing.assert_array_equal(got, np.arange(3))


def test_missing_and_corrupt_files_name_the_file(tmp_path):
    missing = tmp_path / "ckpt_000001.npz"
    with pytest.raises(ck.CheckpointError, match="ckpt_000001.npz does not exist"):
        ck.load(missing)
    p = ck.save(tmp_path / "ckpt_000002.npz", _tree(), {"a": 1}, 2)
    data = p.read_bytes()
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(ck.CheckpointError, match="trunc.npz is corrupt"):
        ck.load(trunc)
    # flip bytes inside the stored array data: the zip CRC catches it
    big = np.arange(4096, dtype=np.float32)
    data = ck.save(tmp_path / "ckpt_000003.npz", {"big": big}, {}, 3).read_bytes()
    i = data.index(big[2000:2002].tobytes())
    flipped = bytearray(data)
    flipped[i] ^= 0x01
    bad = tmp_path / "flipped.npz"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(ck.CheckpointError, match="flipped.npz"):
        ck.load(bad)
    # a valid npz that is not a checkpoint
    plain = tmp_path / "plain.npz"
    np.savez(plain, x=np.zeros(2))
    with pytest.raises(ck.CheckpointError, match="plain.npz has no __meta__"):
        ck.load(plain)


def test_missing_meta_field(tmp_path):
    import json

    p = ck.save(tmp_path / "c.npz", {"x": jnp.zeros(2)}, {}, 5)
    with np.load(p, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays["__meta__"].tobytes())
    del meta["iteration"]
    arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(p, **arrays)
    with pytest.raises(ck.CheckpointError, match="'iteration' is missing"):
        ck.load(p)


def test_atomic_write_leaves_no_partial_file(tmp_path, monkeypatch):
    p = ck.save(tmp_path / "ckpt_000001.npz", {"x": jnp.ones(3)}, {"v": 1}, 1)
    before = p.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(ck.os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        ck.save(p, {"x": jnp.zeros(3)}, {"v": 2}, 2)
    monkeypatch.undo()
    assert sorted(os.listdir(tmp_path)) == ["ckpt_000001.npz"]  # no temp file left
    assert p.read_bytes() == before  # the old checkpoint is intact
    with pytest.raises(TypeError, match="JSON"):
        ck.save(tmp_path / "ckpt_000009.npz", {"x": jnp.ones(1)}, {"bad": object()}, 9)
    assert sorted(os.listdir(tmp_path)) == ["ckpt_000001.npz"]


def test_latest_and_prune(tmp_path):
    assert ck.latest(tmp_path / "nope") is None
    assert ck.latest(tmp_path) is None
    for it in (1, 20, 3, 100):
        ck.save(ck.ckpt_path(tmp_path, it), {"i": jnp.int32(it)}, {}, it)
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / ".ckpt_000500.npz.abc.tmp").write_bytes(b"partial")
    assert ck.latest(tmp_path) == tmp_path / "ckpt_000100.npz"
    assert ck.iteration_of(ck.latest(tmp_path)) == 100
    removed = ck.prune(tmp_path, keep=2)
    assert sorted(x.name for x in removed) == ["ckpt_000001.npz", "ckpt_000003.npz"]
    left = sorted(x.name for x in Path(tmp_path).glob("ckpt_*.npz"))
    assert left == ["ckpt_000020.npz", "ckpt_000100.npz"]
    assert (tmp_path / "notes.txt").exists()
    tree, _, it, _ = ck.load(ck.latest(tmp_path))
    assert it == 100 and int(tree["i"]) == 100


def test_zip_is_uncompressed_npz(tmp_path):
    p = ck.save(tmp_path / "z.npz", {"x": jnp.ones(4)}, {}, 0)
    with zipfile.ZipFile(p) as z:
        assert all(i.compress_type == zipfile.ZIP_STORED for i in z.infolist())
