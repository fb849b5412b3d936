"""The training corpus a cell records: ``corpus.digest`` of its clips, in cells.parquet (``corpus``)
and in its policy file's config; old tables without the column read as "unknown", said so; the
report keeps cells of different corpora apart and says so in one line."""

from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest

from study import schema
from study.motions import corpus, synthetic
from study.report import claims, data, figures
from study.rl import checkpoint, policy_file, train
from study.rl.cell import Cell
from study.robots import model as robots
from study.sweep import driver, job as sweep_job, store as sweep_store

from test_plots import _cell, _write
from test_sweep import _fake_job, _fake_source, _plan


@pytest.fixture(scope="module")
def clips():
    return synthetic.synthetic_corpus(robots.load("toy_a"), seed=0, seconds=3.0)


# ----------------------------------------------------------------------------- the digest


def test_digest_follows_names_and_contents_not_order(clips):
    d = corpus.digest(clips)
    assert len(d) == corpus.DIGEST_HEX and int(d, 16) >= 0
    assert corpus.digest(list(reversed(clips))) == d  # order does not matter
    assert corpus.digest([replace(c) for c in clips]) == d  # equal clips, equal digest
    renamed = [replace(clips[0], name=clips[0].name + "_b"), *clips[1:]]
    assert corpus.digest(renamed) != d
    q = clips[0].qpos.copy()
    q[len(q) // 2, 0] += 1e-9  # one coordinate of one frame
    assert corpus.digest([replace(clips[0], qpos=q), *clips[1:]]) != d
    assert corpus.digest(clips[:-1]) != d  # a clip left out
    assert corpus.digest([*clips, clips[0]]) != d  # a clip twice
    assert corpus.digest([replace(c, qpos=c.qpos.astype(np.float32).astype(np.float64)) for c in clips]) != d
    with pytest.raises(ValueError, match="no clips"):
        corpus.digest([])


def test_unknown_is_one_word_everywhere():
    assert corpus.UNKNOWN == sweep_store.UNKNOWN_CORPUS == policy_file.UNKNOWN_CORPUS == data.UNKNOWN_CORPUS
    assert "corpus" in schema.CELL_COLUMNS and schema.CELL_OPTIONAL == ("corpus", "recipe", "action_units")


# ----------------------------------------------------------------------------- the job: group, policy file, result


def test_the_group_trains_on_the_clips_it_digests(monkeypatch):
    """build_group_corpus loads the target's clips as make_train would and hands those very clips to
    make_group: the digest is of the bank's clips."""
    seen = {}

    def fake_make_group(members, motions=None, source_policy=None):
        seen["motions"] = motions
        return object()

    monkeypatch.setattr(sweep_job, "_GROUP_CACHE", {})
    monkeypatch.setattr(train, "make_group", fake_make_group)
    monkeypatch.setattr(sweep_job, "_regroup", lambda g, members: g)
    cell = Cell(source="toy_a", target="toy_b", method="scratch", num_envs=8, iterations=2)
    g, d = sweep_job.build_group_corpus([cell])
    want = train.load_motions(robots.load("toy_b"), "train")
    assert d == corpus.digest(want) == corpus.digest(seen["motions"])
    assert [m.name for m in seen["motions"]] == [m.name for m in want]
    g2, d2 = sweep_job.build_group_corpus([replace(cell, seed=1)])  # the cached program keeps its digest
    assert d2 == d


def _policy(path: Path, cell: Cell) -> Path:
    tree = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), policy_file.skeleton(cell))
    return policy_file.save(path, tree, cell, 2, extra={"status": 0})


def test_policy_file_records_its_corpus(tmp_path):
    cell = Cell(source="toy_a", target="toy_a", method="scratch")
    p = _policy(tmp_path / "policy_0.eqx", cell)
    sha = checkpoint.digest(p)
    assert policy_file.corpus_of(checkpoint.header(p)[0]) == "unknown"  # a file written before the record
    policy_file.set_corpus(p, "0123456789ab")
    cfg, it, extra = checkpoint.header(p)
    assert cfg["corpus"] == "0123456789ab" and policy_file.corpus_of(cfg) == "0123456789ab"
    assert it == 2 and extra == {"status": 0}
    assert checkpoint.digest(p, check=True) == sha  # the arrays are untouched
    tree, cfg2, _, _ = policy_file.load(p)  # still a policy file of its cell
    assert cfg2["corpus"] == "0123456789ab" and policy_file.cell_of(cfg2, p) == cell
    with pytest.raises(ValueError, match="non-empty"):
        policy_file.set_corpus(p, "")


class _Program:
    pass


class _Group:
    program = _Program()


def _job(run_dir: Path) -> dict:
    return {"group_id": "g", "members_key": "k", "ckpt_every": 2, "time_budget_s": None, "wandb": None,
            "progress": False, "label": "g", "position": 0, "folder": str(run_dir.parent), "run_dir": str(run_dir)}


def test_train_job_writes_the_corpus_into_policy_result_and_attempts(tmp_path, monkeypatch):
    """_train_job stamps the policy files, the attempt and the result with the group's digest, and
    refuses to resume a run on other clips than its earlier attempts trained on."""
    cell = Cell(source="toy_a", target="toy_a", method="scratch", iterations=2)
    run_dir = tmp_path / "runs" / "g"
    run_dir.mkdir(parents=True)
    digest = {"now": "aaaaaaaaaaaa"}

    def fake_train_group(group, rd, iterations=None, **kw):
        p = _policy(Path(rd) / "policy_0.eqx", cell)
        return {"iteration": iterations, "finished": True, "status": [0], "policies": [str(p)], "compile_s": 1.0,
                "wall_s": 2.0, "curves": [], "state": None}

    monkeypatch.setattr(sweep_job, "build_group_corpus", lambda members, devices=None: (_Group(), digest["now"]))
    monkeypatch.setattr(train, "train_group", fake_train_group)
    monkeypatch.setattr(sweep_job, "_params", lambda program, m: {"trainable": 1, "total": 1, "pct": 100.0})
    res = sweep_job._train_job(_job(run_dir), [cell], run_dir, tmp_path, 0.0)
    assert res["corpus"] == "aaaaaaaaaaaa"
    assert json.loads((run_dir / "result.json").read_text())["corpus"] == "aaaaaaaaaaaa"
    assert checkpoint.header(run_dir / "policy_0.eqx")[0]["corpus"] == "aaaaaaaaaaaa"
    assert [a["corpus"] for a in sweep_store.read_attempts(run_dir)] == ["aaaaaaaaaaaa"]
    digest["now"] = "bbbbbbbbbbbb"  # clips added or rebuilt since: a resume would mix corpora
    with pytest.raises(RuntimeError, match="earlier attempts trained on corpus aaaaaaaaaaaa, the clips now are "
                                           "corpus bbbbbbbbbbbb"):
        sweep_job._train_job(_job(run_dir), [cell], run_dir, tmp_path, 0.0)


# ----------------------------------------------------------------------------- cells.parquet


def _with_corpus(job, digest):
    def wrapped(payload):
        out = job(payload)
        return {**out, "corpus": digest} if digest is not None else out
    return wrapped


def test_cells_parquet_records_the_corpus(tmp_path, monkeypatch):
    plan = _plan("smoke", results=tmp_path)
    _fake_source(plan)
    monkeypatch.setattr(driver, "run_group_job", _with_corpus(_fake_job([]), "c0ffee000001"))
    assert driver.run(plan, progress=False, evaluate=False) == 0
    cells = pd.read_parquet(tmp_path / "smoke" / "cells.parquet")
    assert list(cells.columns) == list(schema.CELL_COLUMNS)
    assert (cells["status"] == "done").all() and set(cells["corpus"]) == {"c0ffee000001"}
    # a finished result that predates the record (result.json of an older harness): "unknown"
    plan2 = _plan("smoke", results=tmp_path / "old")
    _fake_source(plan2)
    monkeypatch.setattr(driver, "run_group_job", _fake_job([]))
    assert driver.run(plan2, progress=False, evaluate=False) == 0
    assert set(pd.read_parquet(tmp_path / "old" / "smoke" / "cells.parquet")["corpus"]) == {"unknown"}
    # a run stopped by its budget has not reported yet unless its result says: ""
    plan3 = _plan("smoke", results=tmp_path / "stopped")
    _fake_source(plan3)
    monkeypatch.setattr(driver, "run_group_job", _fake_job([], stop_at=1))
    driver.run(plan3, progress=False, evaluate=False)
    assert set(pd.read_parquet(tmp_path / "stopped" / "smoke" / "cells.parquet")["corpus"]) == {""}


def test_old_cells_parquet_without_the_column_loads_and_says_so(tmp_path, monkeypatch, caplog):
    plan = _plan("smoke", results=tmp_path)
    _fake_source(plan)
    monkeypatch.setattr(driver, "run_group_job", _with_corpus(_fake_job([]), "c0ffee000001"))
    driver.run(plan, progress=False, evaluate=False)
    f = tmp_path / "smoke" / "cells.parquet"
    pd.read_parquet(f).drop(columns=["corpus"]).to_parquet(f, index=False)  # as written before the column
    log = logging.getLogger("study.sweep")
    monkeypatch.setattr(log, "propagate", True)
    with caplog.at_level(logging.WARNING, logger="study.sweep"):
        st = sweep_store.ResultStore(tmp_path / "smoke")
    assert "predates the corpus column" in caplog.text and "'unknown'" in caplog.text
    assert list(st.frames["cells"].columns) == list(schema.CELL_COLUMNS)
    assert set(st.frames["cells"]["corpus"]) == {"unknown"}
    sw = data.load_sweep(tmp_path, "smoke")  # the report reads it too, and says so
    assert set(sw.cells["corpus"]) == {"unknown"}
    assert "training corpus of these cells is not recorded" in data.corpus_note(sw.cells)


# ----------------------------------------------------------------------------- the report


def _transfer_results(root: Path, lora_corpus, scratch_corpus) -> Path:
    cells = [_cell("transfer", 0, pair="g1->oli"),
             _cell("transfer", 1, pair="g1->oli", method="scratch", align=False, rank=0, scope="-")]
    for c, k in zip(cells, (lora_corpus, scratch_corpus)):
        if k is not None:
            c["corpus"] = k
    _write(root, "transfer", cells)
    sweeps = root.parent / "sweeps"
    sweeps.mkdir(exist_ok=True)
    (sweeps / "transfer.toml").write_text('name = "transfer"\nclaim = "transfer"\ndescription = "a transfer"\n')
    return sweeps


def test_one_corpus_compares_and_says_nothing(tmp_path):
    sweeps = _transfer_results(tmp_path / "results", "aaaaaaaaaaaa", "aaaaaaaaaaaa")
    sw = data.load_sweep(tmp_path / "results", "transfer")
    assert data.corpus_note(sw.cells) is None and len(data.contexts(sw.cells)) == 1
    md = claims.claims_markdown(tmp_path / "results", sweeps_dir=sweeps)
    assert "| g1->oli | Scratch | 10 it x 64 envs" in md and "corpus" not in md.lower()


def test_mixed_corpora_are_not_compared_and_the_report_says_so(tmp_path):
    sweeps = _transfer_results(tmp_path / "results", "aaaaaaaaaaaa", "bbbbbbbbbbbb")
    sw = data.load_sweep(tmp_path / "results", "transfer")
    note = data.corpus_note(sw.cells)
    assert note == ("Note: these cells trained on 2 corpora: aaaaaaaaaaaa (1 cell), bbbbbbbbbbbb (1 cell); "
                    "cells are compared only within one corpus.")
    ctxs = data.contexts(sw.cells)
    assert [c["corpus"] for c, _ in ctxs] == ["aaaaaaaaaaaa", "bbbbbbbbbbbb"]
    assert data.context_title(ctxs[0][0], sw.cells) == "g1->oli, corpus aaaaaaaaaaaa"
    md = claims.claims_markdown(tmp_path / "results", sweeps_dir=sweeps)
    head = md.split("### Any2Any vs Scratch (sweep `transfer`)")[1]
    assert head.lstrip("\n").startswith(note)  # the line under the section's heading
    assert "No pair has both methods done" in head  # LoRA and Scratch of two corpora: not compared
    assert "| g1->oli, corpus aaaaaaaaaaaa | Any2Any (LoRA) |" in head
    assert "| g1->oli, corpus bbbbbbbbbbbb | Scratch |" in head
    out = figures.render({"transfer": sw}, tmp_path / "fig", ("cost",))
    assert out.notes == [f"transfer: {note}"] and "note          transfer: Note:" in out.summary()
    assert not out.artifacts  # the cost table would set the two methods side by side


def test_unknown_beside_a_digest_is_two_corpora(tmp_path):
    _transfer_results(tmp_path / "results", "aaaaaaaaaaaa", "")  # "": a row that never reported one
    sw = data.load_sweep(tmp_path / "results", "transfer")
    assert data.corpora(sw.cells) == {"aaaaaaaaaaaa": 1, "unknown": 1}
    assert "2 corpora: aaaaaaaaaaaa (1 cell), unknown (1 cell) (unknown: results written before" in \
        data.corpus_note(sw.cells)


def test_single_run_commands_stamp_their_policy(tmp_path, monkeypatch, capsys):
    """`study pretrain|adapt` train on the clips they digest and record the digest in the policy file."""
    import argparse

    from study.rl import cli as rl_cli

    cell = Cell(source="toy_a", target="toy_a", method="scratch", iterations=2, num_envs=8)
    seen = {}

    class Prog:
        params_count = {"trainable": 1, "total": 1, "trainable_pct": 100.0}

    class Grp:
        program = Prog()

    def fake_make_group(cells, motions=None):
        seen["motions"] = motions
        return Grp()

    def fake_train_group(group, run_dir, iterations=None, **kw):
        p = _policy(Path(run_dir) / "policy_0.eqx", cell)
        return {"iteration": iterations, "finished": True, "status": [0], "policies": [str(p)], "compile_s": 1.0,
                "wall_s": 2.0, "curves": [], "state": None}

    monkeypatch.setattr(rl_cli, "make_group", fake_make_group)
    monkeypatch.setattr(rl_cli, "train_group", fake_train_group)
    args = argparse.Namespace(fresh=False, no_progress=True, log_every=1, ckpt_every=2, time_budget=None)
    out = tmp_path / "toy_a_mlp.eqx"
    assert rl_cli._single_run(cell, tmp_path / "run", out, args, "pretrain toy_a") == 0
    d = corpus.digest(seen["motions"])
    assert d == corpus.digest(train.load_motions(robots.load("toy_a"), "train"))
    assert checkpoint.header(out)[0]["corpus"] == d
    assert f"training corpus {d}: {len(seen['motions'])} 'train' clips of toy_a" in capsys.readouterr().out
