"""scripts/unslice.sh: a GPU slice unpacks into results/gpu, never over the CPU sweeps' folders;
scripts/slice.sh records the scale it ran at."""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import textwrap
from pathlib import Path

import numpy as np
import pytest

from study import sweep
from study.sweep import store

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = ROOT / "scripts"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None or shutil.which("tar") is None,
                                reason="needs bash and tar")


def _cells(folder: Path, scale: str, n: int = 2) -> Path:
    """A cells.parquet as study.sweep writes it, for cells of one scale."""
    rows = []
    for i in range(n):
        cid = f"g1-h1-mlp-lora-S7-r16-{scale}{i}"
        cfg = {"sweep": folder.name, "file": f"sweeps/{folder.name}.toml", "scale": scale, "cell_id": cid}
        rows.append({"sweep": folder.name, "cell_id": cid, "group_id": f"lora-h1-mlp-k2-{i}", "source": "g1",
                     "target": "h1", "pair": "g1->h1", "backbone": "mlp", "method": "lora", "align": True,
                     "rank": 16, "scope": "S7", "data_fraction": 1.0, "gpus": 1, "num_envs": 8, "iterations": 4,
                     "seeds": "0,1", "status": "done", "reason": "", "config_json": json.dumps(cfg)})
    folder.mkdir(parents=True, exist_ok=True)
    store._frame(rows, sweep.CELL_COLUMNS).to_parquet(folder / "cells.parquet", index=False)
    return folder / "cells.parquet"


def _fake_slice(tmp: Path, scale: str | None = "slice", with_scale_file: bool = True) -> Path:
    """What slice.sh leaves in its OUTDIR: meta.tgz (a sweep folder, bench), checkpoint parts, SCALE."""
    src = tmp / "device_results"
    run = src / "transfer_mlp" / "runs" / "lora-h1-mlp-k2-0"
    run.mkdir(parents=True)
    (run / "result.json").write_text('{"finished": true}')
    (src / "bench").mkdir()
    (src / "bench" / "train.json").write_text("{}")
    if scale is not None:
        _cells(src / "transfer_mlp", scale)
    out = tmp / "slice_out"
    out.mkdir()
    with tarfile.open(out / "meta.tgz", "w:gz") as t:
        for name in ("transfer_mlp", "bench"):
            t.add(src / name, arcname=name)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as t:
        data = b"fake eqx"
        info = tarfile.TarInfo("transfer_mlp/runs/lora-h1-mlp-k2-0/ckpt_4.eqx")
        info.size = len(data)
        t.addfile(info, io.BytesIO(data))
    raw = buf.getvalue()
    (out / "ckpt.tar.part-aa").write_bytes(raw[:1000])
    (out / "ckpt.tar.part-ab").write_bytes(raw[1000:])
    if with_scale_file and scale is not None:
        (out / "SCALE").write_text(scale + "\n")
    return out


def _repo(tmp: Path) -> Path:
    """A stand-in repository root with the scripts (so `results` is its own, not this repo's)."""
    repo = tmp / "repo"
    (repo / "scripts").mkdir(parents=True)
    for s in ("slice.sh", "unslice.sh", "corpus_pack.py"):
        shutil.copy2(SCRIPTS / s, repo / "scripts" / s)
    (repo / "sweeps").mkdir()
    return repo


def _unslice(repo: Path, *args, cwd=None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PY": sys.executable}
    return subprocess.run(["bash", str(repo / "scripts" / "unslice.sh"), *map(str, args)], cwd=cwd or repo,
                          env=env, capture_output=True, text=True, timeout=120)


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*"))}


def test_unslice_into_results_gpu(tmp_path):
    repo = _repo(tmp_path)
    out = _fake_slice(tmp_path)
    r = _unslice(repo, out)  # the default: results/gpu
    assert r.returncode == 0, r.stderr
    gpu = repo / "results" / "gpu"
    assert (gpu / "transfer_mlp" / "cells.parquet").is_file()
    assert (gpu / "transfer_mlp" / "runs" / "lora-h1-mlp-k2-0" / "result.json").is_file()
    assert (gpu / "transfer_mlp" / "runs" / "lora-h1-mlp-k2-0" / "ckpt_4.eqx").read_bytes() == b"fake eqx"
    assert (gpu / "bench" / "train.json").is_file()
    assert not (gpu / "SCALE").exists()
    assert "into results/gpu (scale slice)" in r.stdout
    again = _unslice(repo, out, "results/gpu")  # a later slice of the same scale: fine
    assert again.returncode == 0, again.stderr


def test_unslice_refuses_a_folder_with_cpu_cells(tmp_path):
    repo = _repo(tmp_path)
    out = _fake_slice(tmp_path)
    cpu = tmp_path / "cpu_results"
    _cells(cpu / "transfer_mlp", "cpu_long")
    (cpu / "transfer_mlp" / "curves.parquet").write_bytes(b"keep me")
    before = _snapshot(cpu)
    r = _unslice(repo, out, cpu)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("unslice: refusing to unpack into"), r.stderr
    assert "holds cells of scale cpu_long, this slice is scale slice" in lines[0]
    assert _snapshot(cpu) == before  # untouched

    # without a SCALE file the slice's own cells tell its scale
    out2 = _fake_slice(tmp_path / "b", with_scale_file=False)
    r2 = _unslice(repo, out2, cpu)
    assert r2.returncode == 1 and "this slice is scale slice" in r2.stderr
    assert _snapshot(cpu) == before


def test_unslice_refuses_the_repository_results_folder(tmp_path):
    repo = _repo(tmp_path)
    out = _fake_slice(tmp_path)
    results = repo / "results"
    (results / "smoke").mkdir(parents=True)  # even without cells of another scale there yet
    before = _snapshot(results)
    for target in ("results", "results/", str(results), "./results/../results"):
        r = _unslice(repo, out, target)
        assert r.returncode == 1, (target, r.stdout)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"unslice: refusing to unpack into {target}")
    sub = _unslice(repo, out, "../results", cwd=repo / "scripts")  # by any path
    assert sub.returncode == 1
    assert _snapshot(results) == before


def test_unslice_without_a_known_scale(tmp_path):
    repo = _repo(tmp_path)
    out = _fake_slice(tmp_path, scale=None)  # e.g. a step stopped before it wrote any cell
    assert _unslice(repo, out, tmp_path / "empty").returncode == 0  # nothing to mix up with
    cpu = tmp_path / "cpu_results"
    _cells(cpu / "transfer_mlp", "cpu_long")
    r = _unslice(repo, out, cpu)
    assert r.returncode == 1 and "does not say its scale" in r.stderr
    bad = _unslice(repo, tmp_path / "nowhere")
    assert bad.returncode == 1 and "meta.tgz: no such file" in bad.stderr


def test_slice_records_its_scale(tmp_path):
    repo = _repo(tmp_path)
    env = {**os.environ, "SCALE": "slice", "RESULTS": str(tmp_path / "r"), "PY": sys.executable,
           "PATH": os.environ.get("PATH", "")}
    r = subprocess.run(["bash", "scripts/slice.sh", str(tmp_path / "out"), "100"], cwd=repo, env=env,
                       capture_output=True, text=True, timeout=120)  # no steps: nothing runs or packs
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "SCALE").read_text().strip() == "slice"
    # the revision the cells record: PACK/REV, written before the call; "unknown" without it (the
    # machine's copy of the tree may hold another checkout's .git)
    assert "slice: the cells record revision unknown (no build/gpu/REV)" in r.stdout
    (repo / "pk").mkdir()
    (repo / "pk" / "REV").write_text("abc1234-dirty\n")
    with tarfile.open(repo / "pk" / "robots.tar.xz", "w:xz") as t:
        t.add(repo / "sweeps", arcname="robots")  # an empty folder: PACK needs an archive
    r = subprocess.run(["bash", "scripts/slice.sh", str(tmp_path / "out"), "100"], cwd=repo,
                       env={**env, "PACK": "pk", "PACK_DIR": str(tmp_path / "pack")}, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and "slice: the cells record revision abc1234-dirty" in r.stdout, r.stderr


def test_pack_gpu_archives_what_a_call_carries_and_slice_unpacks_it(tmp_path):
    """pack_gpu.sh: wheels unpacked into one site folder without MuJoCo's studio, headers and MJX's test
    data, plus the build folders present; slice.sh with PACK unpacks them and points the paths at them."""
    import zipfile

    repo = _repo(tmp_path)
    shutil.copy(SCRIPTS / "pack_gpu.sh", repo / "scripts")
    (repo / "build" / "whl").mkdir(parents=True)
    with zipfile.ZipFile(repo / "build" / "whl" / "mujoco-0-py3-none-any.whl", "w") as z:
        for name in ("mujoco/__init__.py", "mujoco/experimental/studio.py", "mujoco/include/mujoco.h",
                     "mujoco/mjx/__init__.py", "mujoco/mjx/test_data/humanoid.xml"):
            z.writestr(name, "# " + name)
    (repo / "build" / "motions" / "train").mkdir(parents=True)
    (repo / "build" / "motions" / "train" / "walk.npz").write_bytes(b"clip")
    csv = "0.100000,-1.250000,3.000000\n0.100001,-1.249000,3.000000\n"
    (repo / "build" / "motions" / "train" / "g1").mkdir()
    (repo / "build" / "motions" / "train" / "g1" / "walk.csv").write_text(csv)
    env = {**os.environ, "PY": sys.executable}
    r = subprocess.run(["bash", "scripts/pack_gpu.sh"], cwd=repo, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (repo / "build" / "gpu").iterdir()) == ["motions.pack.xz", "site.tar.xz"]
    with tarfile.open(repo / "build" / "gpu" / "site.tar.xz") as t:
        names = {n for n in t.getnames() if n.endswith((".py", ".h", ".xml"))}
    assert names == {"site/mujoco/__init__.py", "site/mujoco/mjx/__init__.py"}
    # slice.sh unpacks them (no steps: nothing else runs)
    env = {**env, "SCALE": "slice", "RESULTS": str(tmp_path / "r"), "PACK": "build/gpu",
           "PACK_DIR": str(tmp_path / "pack")}
    r = subprocess.run(["bash", "scripts/slice.sh", str(tmp_path / "out"), "100"], cwd=repo, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "pack" / "site" / "mujoco" / "mjx" / "__init__.py").is_file()
    assert (tmp_path / "pack" / "motions" / "train" / "walk.npz").read_bytes() == b"clip"
    assert (tmp_path / "pack" / "motions" / "train" / "g1" / "walk.csv").read_text() == csv
    bad = subprocess.run(["bash", str(repo / "scripts" / "pack_gpu.sh"), "x"], cwd=tmp_path, env=env,
                         capture_output=True, text=True)
    assert bad.returncode == 1 and "no wheels in build/whl" in bad.stderr


def test_slice_packs_what_a_call_can_return(tmp_path):
    """slice.sh's pack (scripts/slice_select.py): a finished run's learner checkpoints stay behind, an
    unfinished run keeps its newest, an export is stored once beside the policy it copies, a file the
    call found and left unchanged is not sent back, and what does not fit the return limit is named
    in log.txt; unslice.sh unpacks the rest."""
    repo = _repo(tmp_path)
    shutil.copy2(SCRIPTS / "slice_select.py", repo / "scripts")
    for name in ("sources", "transfer_mlp"):
        (repo / "sweeps" / f"{name}.toml").write_text(f'name = "{name}"\n')
    r_dir = tmp_path / "r"
    mib = 2 ** 20
    old = r_dir / "checkpoints" / "slice" / "oli_mlp.eqx"  # there before the call, left as it is
    old.parent.mkdir(parents=True)
    old.write_bytes(os.urandom(mib))
    # what the steps write: the call's "python -m study ..." is this script (PY below)
    (tmp_path / "steps.py").write_text(textwrap.dedent(f"""
        import os, shutil
        from pathlib import Path
        r = Path({str(r_dir)!r})
        mib = 2 ** 20
        def put(rel, n):
            p = r / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(os.urandom(n))
            return p
        src = put("sources/runs/S/policy_0.eqx", 3 * mib // 2)
        put("sources/runs/S/ckpt_000020.eqx", 3 * mib)
        (r / "sources/runs/S/result.json").write_text("{{}}")
        shutil.copy(src, r / "checkpoints/slice/g1_mlp.eqx")  # the export: a copy of the policy
        put("transfer_mlp/runs/A/policy_0.eqx", mib)
        put("transfer_mlp/runs/A/ckpt_000010.eqx", 3 * mib)
        (r / "transfer_mlp/runs/A/result.json").write_text("{{}}")
        put("transfer_mlp/runs/B/ckpt_000005.eqx", 2 * mib)
        put("transfer_mlp/runs/B/ckpt_000010.eqx", 2 * mib)
        put("transfer_mlp/runs/B/policy_0.eqx", mib)
        """))
    py = tmp_path / "py"
    py.write_text(f'#!/usr/bin/env bash\nif [ "$1" = -m ]; then exec {sys.executable} {tmp_path / "steps.py"}; fi\n'
                  f'exec {sys.executable} "$@"\n')
    py.chmod(0o755)
    env = {**os.environ, "SCALE": "slice", "RESULTS": str(r_dir), "PY": str(py), "RETURN_MIB": "7",
           "PYTHONPATH": str(ROOT)}  # slice_select.py reads run folders with study.rl.checkpoint
    out = tmp_path / "out"
    r = subprocess.run(["bash", "scripts/slice.sh", str(out), "300", "transfer_mlp"], cwd=repo, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    log = (out / "log.txt").read_text()
    left = [ln for ln in log.splitlines() if ln.startswith("slice: left behind")]
    assert len(left) == 1 and "transfer_mlp/runs/B/policy_0.eqx (1.0 MiB)" in left[0], log
    parts = sorted(out.glob("ckpt.tar.part-*"))
    assert sum(p.stat().st_size for p in parts) < 5 * mib  # 1.5 + 1 + 2 MiB of data, the export once
    back = tmp_path / "back"
    u = _unslice(repo, out, back)
    assert u.returncode == 0, u.stderr
    got = sorted(str(p.relative_to(back)) for p in back.rglob("*.eqx"))
    assert got == ["checkpoints/slice/g1_mlp.eqx", "sources/runs/S/policy_0.eqx", "transfer_mlp/runs/A/policy_0.eqx",
                   "transfer_mlp/runs/B/ckpt_000010.eqx"]
    assert (back / "checkpoints/slice/g1_mlp.eqx").read_bytes() == (r_dir / "sources/runs/S/policy_0.eqx").read_bytes()
    assert (back / "transfer_mlp/runs/B/ckpt_000010.eqx").read_bytes() == \
        (r_dir / "transfer_mlp/runs/B/ckpt_000010.eqx").read_bytes()


def _corpus_pack():
    import importlib.util

    spec = importlib.util.spec_from_file_location("corpus_pack", SCRIPTS / "corpus_pack.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_corpus_pack_round_trips_byte_for_byte(tmp_path):
    """corpus_pack.py: six-decimal CSVs go in as int32 frame differences, a "-0.000000" by its position,
    everything else (a ragged file, other decimals, a non-CSV) as it is; each unpacks to its bytes."""
    cp = _corpus_pack()
    src = tmp_path / "src"
    (src / "g1").mkdir(parents=True)
    rng = np.random.default_rng(0)
    q = np.cumsum(rng.normal(0, 0.01, (50, 7)), axis=0)  # a slowly changing clip, like joint angles
    files = {
        "g1/walk.csv": "".join(",".join(f"{v:.6f}" for v in row) + "\n" for row in q),
        "g1/negzero.csv": "0.000000,-0.000000\n0.100000,0.200000\n",  # kept by its position
        "g1/ragged.csv": "0.100000,0.200000\n0.300000\n",
        "g1/short.csv": "0.1,0.2\n",  # not six decimals
        "notes.txt": "not a clip\n",
    }
    for name, text in files.items():
        (src / name).write_text(text)
    (src / "bin.npz").write_bytes(bytes(range(256)))
    r = cp.pack(src, tmp_path / "c.xz")
    assert (r["files"], r["delta"]) == (6, 2)  # walk.csv and negzero.csv as differences
    assert cp.unpack(tmp_path / "c.xz", tmp_path / "out") == 6
    for p in src.rglob("*"):
        if p.is_file():
            assert (tmp_path / "out" / p.relative_to(src)).read_bytes() == p.read_bytes(), p
    # the differences: the first row, then frame-to-frame steps, in micro-units, column by column
    d, negzero = cp._as_delta(files["g1/walk.csv"])
    assert negzero == [] and cp._as_delta(files["g1/negzero.csv"])[1] == [1]
    a = np.round(np.array([[float(f"{v:.6f}") for v in row] for row in q]) * 1e6).astype(np.int64)
    assert d.shape == (7, 50) and np.array_equal(d[:, 0], a[0]) and np.array_equal(d[:, 1:], np.diff(a, axis=0).T)
    (tmp_path / "bad.xz").write_bytes(__import__("lzma").compress(b"something else"))
    with pytest.raises(SystemExit, match="not a corpus pack"):
        cp.unpack(tmp_path / "bad.xz", tmp_path / "o2")


def test_compilation_cache_travels_with_jobs(tmp_path):
    """slice.sh unpacks PACK/jaxcache.tar into the compilation cache folder and returns only the entries
    its steps added (OUTDIR/jaxcache.new.part-*, where they fit what a job returns, else said in the
    log); unslice.sh merges them into CACHE_TO/jaxcache.tar for the next job, newest first within
    CACHE_MAX_MB."""
    repo = _repo(tmp_path)
    (repo / "pk").mkdir()
    src = tmp_path / "old_cache"
    src.mkdir()
    (src / "jit_step-old-cache").write_bytes(b"o" * 1_500_000)
    os.utime(src / "jit_step-old-cache", (1_000_000_000, 1_000_000_000))  # an old entry
    with tarfile.open(repo / "pk" / "jaxcache.tar", "w") as t:
        t.add(src / "jit_step-old-cache", arcname="./jit_step-old-cache")
    with tarfile.open(repo / "pk" / "robots.tar.xz", "w:xz") as t:
        t.add(repo / "sweeps", arcname="robots")
    # a step that compiles: the study command of this stand-in Python writes a cache entry of NEWSIZE bytes
    fake = tmp_path / "python"
    fake.write_text(f"""#!/usr/bin/env bash
if [ "$1" = -m ] && [ "$2" = study ]; then head -c "$NEWSIZE" /dev/urandom >"$JAX_COMPILATION_CACHE_DIR/jit_new-cache"; exit 0; fi
exec {sys.executable} "$@"
""")
    fake.chmod(0o755)
    cache = tmp_path / "cache"
    env = {**os.environ, "SCALE": "slice", "RESULTS": str(tmp_path / "r"), "PY": str(fake), "PACK": "pk",
           "PACK_DIR": str(tmp_path / "pack"), "JAX_COMPILATION_CACHE_DIR": str(cache), "NEWSIZE": "600000"}
    r = subprocess.run(["bash", "scripts/slice.sh", str(tmp_path / "out"), "100", "retarget --source a --target b"],
                       cwd=repo, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (cache / "jit_step-old-cache").read_bytes() == b"o" * 1_500_000
    assert "compilation cache from pk/jaxcache.tar (1 files)" in r.stdout
    parts = sorted((tmp_path / "out").glob("jaxcache.new.part-*"))
    assert [p.name for p in parts] == ["jaxcache.new.part-aa"]
    with tarfile.open(parts[0]) as t:
        assert t.getnames() == ["./jit_new-cache"]  # what the steps added, not what came with the job
    assert "1 new cache entries (" in (tmp_path / "out" / "log.txt").read_text()
    # back here: merged into the archive the job came with (a job whose steps wrote no results: empty meta)
    with tarfile.open(tmp_path / "out" / "meta.tgz", "w:gz"):
        pass
    nxt = tmp_path / "next"
    nxt.mkdir()
    (nxt / "jaxcache.tar").write_bytes((repo / "pk" / "jaxcache.tar").read_bytes())

    def unslice(cap_mb):
        (nxt / "jaxcache.tar").write_bytes((repo / "pk" / "jaxcache.tar").read_bytes())
        r2 = subprocess.run(["bash", "scripts/unslice.sh", str(tmp_path / "out"), str(tmp_path / "res")], cwd=repo,
                            env={**env, "PY": sys.executable, "CACHE_TO": str(nxt), "CACHE_MAX_MB": cap_mb},
                            capture_output=True, text=True, timeout=120)
        assert r2.returncode == 0, r2.stderr
        with tarfile.open(nxt / "jaxcache.tar") as t:
            return sorted(t.getnames()), r2.stdout

    names, _ = unslice("12")
    assert names == ["./jit_new-cache", "./jit_step-old-cache"]
    names, out = unslice("1")  # 1 MB: the newest entry (0.6 MB) stays, the old 1.5 MB one goes
    assert names == ["./jit_new-cache"] and "1 older entries over 1 MB dropped" in out
    # new entries too large for what a job returns: not packed, and the log says so
    r3 = subprocess.run(["bash", "scripts/slice.sh", str(tmp_path / "out2"), "100", "retarget --source a --target b"],
                        cwd=repo, env={**env, "RETURN_MIB": "2", "NEWSIZE": str(2 * 1048576),
                                       "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "cache2")},
                        capture_output=True, text=True, timeout=120)
    assert r3.returncode == 0, r3.stderr
    assert not list((tmp_path / "out2").glob("jaxcache*"))
    assert "do not fit what the job returns" in (tmp_path / "out2" / "log.txt").read_text()


def test_slice_retarget_step_fills_the_results_cache(tmp_path):
    """A "retarget ARGS" step runs study motions retarget on every core, into RESULTS's retarget cache
    (where the transfer steps after it read their target's clips)."""
    repo = _repo(tmp_path)
    env = {**os.environ, "SCALE": "slice", "RESULTS": str(tmp_path / "r"), "PY": sys.executable,
           "PYTHONPATH": str(ROOT), "ANY2ANY_MOTIONS": str(tmp_path / "no_motions")}
    r = subprocess.run(["bash", "scripts/slice.sh", str(tmp_path / "out"), "300",
                        "retarget --source toy_a --target toy_b --split static"], cwd=repo, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    got = sorted(p.name for p in (tmp_path / "r" / "cache" / "retarget" / "toy_b" / "heldout" / "static").glob("*.npz"))
    assert got and "retargeted, 0 cached, 0 failed" in (tmp_path / "out" / "log.txt").read_text(), r.stdout[-2000:]


def test_slice_skips_the_steps_after_a_failed_retarget(tmp_path):
    """A retarget step that fails (here: an unknown robot) ends the call's training: the steps after it
    would train on no clips, so each is skipped with a line that names the failed step."""
    repo = _repo(tmp_path)
    env = {**os.environ, "SCALE": "slice", "RESULTS": str(tmp_path / "r"), "PY": sys.executable,
           "PYTHONPATH": str(ROOT), "ANY2ANY_MOTIONS": str(tmp_path / "no_motions")}
    r = subprocess.run(["bash", "scripts/slice.sh", str(tmp_path / "out"), "300",
                        "retarget --source toy_a --target no_such_robot", "transfer_mlp"], cwd=repo, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    log = (tmp_path / "out" / "log.txt").read_text()
    assert "== skip 'transfer_mlp' (the step 'retarget --source toy_a --target no_such_robot' failed" in log, r.stdout
    assert "[sweep]" not in r.stdout


def test_slice_background_retarget_is_waited_for_and_stopped_at_the_end(tmp_path):
    """A "retarget-bg ARGS" step runs while the steps after it do; a later "retarget ARGS" of the same ARGS
    starts only after it ended. One still running when the steps end is stopped, and the log says so.
    The retarget is a stand-in (a Python whose ``motions retarget`` sleeps, then says it ran)."""
    repo = _repo(tmp_path)
    fake = tmp_path / "py"
    fake.write_text(f'#!/bin/sh\ncase "$*" in *"motions retarget"*) sleep "${{NAP:-2}}"; echo "stand-in retarget";'
                    f' exit 0;; esac\nexec {sys.executable} "$@"\n')
    fake.chmod(0o755)
    env = {**os.environ, "SCALE": "slice", "RESULTS": str(tmp_path / "r"), "PY": str(fake), "PYTHONPATH": str(ROOT)}
    args = "--source toy_a --target toy_b --split static"
    r = subprocess.run(["bash", "scripts/slice.sh", str(tmp_path / "out"), "300", f"retarget-bg {args}",
                        f"retarget {args}"], cwd=repo, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    log = (tmp_path / "out" / "log.txt").read_text()
    assert f"'retarget-bg {args}' runs in the background on" in log, log
    # the foreground retarget (2 s) ran after the background one (2 s) ended: 4 s or more from start to end
    clock = {w: re.search(rf"== (\d\d):(\d\d):(\d\d) '{w}", r.stdout) for w in ("retarget-bg", f"retarget {args}' exit")}
    secs = {w: int(m[1]) * 3600 + int(m[2]) * 60 + int(m[3]) for w, m in clock.items()}
    assert (secs[f"retarget {args}' exit"] - secs["retarget-bg"]) % 86400 >= 4, r.stdout
    assert r.stdout.index(f"'retarget-bg {args}' exit 0") < r.stdout.index(f"'retarget {args}' exit 0"), r.stdout
    assert log.count("stand-in retarget") == 2, log
    r2 = subprocess.run(["bash", "scripts/slice.sh", str(tmp_path / "out2"), "300", f"retarget-bg {args}"],
                        cwd=repo, env={**env, "NAP": "600"}, capture_output=True, text=True, timeout=120)
    assert r2.returncode == 0, r2.stderr
    assert f"'retarget-bg {args}' stopped: the clips it finished stay in" in (tmp_path / "out2" / "log.txt").read_text()
