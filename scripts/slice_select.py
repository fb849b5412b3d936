"""Which checkpoint files of a GPU slice go back, within what one call can return.

    python3 scripts/slice_select.py [--unchanged LIST] RESULTS CAP_BYTES DIR [DIR ...]
        -> the .eqx paths to pack (relative to RESULTS, one a line, in packing order)

LIST ("path<TAB>size<TAB>mtime" lines, as slice.sh writes them before its steps): files the call
found and did not change are not packed (the checkout they came from has them: the source policy a
transfer reads, say).

scripts/slice.sh calls it after every step. It first thins what is there:

- a run folder with result.json (finished) never resumes: its learner checkpoints (ckpt_*.eqx) are deleted;
- an unfinished run keeps only its newest learner checkpoint;
- an exported policy (under checkpoints/, outside checkpoints/runs/) that is byte for byte a run's
  policy file becomes a hard link to it, so the tar stores it once.

Then it lists the files in the order they matter, counting each inode once, and stops at CAP_BYTES:
exported policies, the policies of finished runs, the learner checkpoints of unfinished runs (what the
next call resumes from), the policies of unfinished runs (held-out progress). A file that does not fit
is left behind and named on stderr, one line each, so a call never loses it without saying so.
It reads run folders with study.rl.checkpoint (the repository root is put on the path), so it needs
the study package's imports (jax, equinox); slice.sh packs every checkpoint if it fails.
"""

from __future__ import annotations

import filecmp
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from study.rl import checkpoint  # noqa: E402


def thin(results: Path, dirs: list[str]) -> None:
    """Delete learner checkpoints no call needs; hard-link exports to the policy they copy."""
    for d in dirs:
        for folder in sorted({p.parent for p in (results / d).rglob("ckpt_*.eqx") if "cache" not in p.parts}):
            checkpoint.prune(folder, keep=0 if (folder / "result.json").is_file() else 1)
    policies = [p for d in dirs for p in (results / d).rglob("policy_*.eqx") if "cache" not in p.parts]
    exports = [p for p in (results / "checkpoints").rglob("*.eqx")
               if "runs" not in p.relative_to(results / "checkpoints").parts] if "checkpoints" in dirs else []
    for e in exports:
        for p in policies:
            if p.stat().st_size == e.stat().st_size and not os.path.samefile(p, e) and filecmp.cmp(p, e, shallow=False):
                tmp = e.with_name(e.name + ".link")
                os.link(p, tmp)
                os.replace(tmp, e)
                break


def rank(results: Path, path: Path) -> int:
    """Packing order: exports, finished runs' policies, learner checkpoints, other policies."""
    rel = path.relative_to(results)
    finished = (path.parent / "result.json").is_file()
    if rel.parts[0] == "checkpoints" and "runs" not in rel.parts:
        return 0
    if checkpoint.iteration_of(path) is not None:
        return 2
    return 1 if finished else 3


def _stamp(results: Path, p: Path) -> str:
    st = p.stat()
    return f"{p.relative_to(results)}\t{st.st_size}\t{st.st_mtime:.6f}"


def select(results: Path, cap: int, dirs: list[str], skip: set[str] = frozenset()
           ) -> tuple[list[str], list[tuple[str, int]]]:
    files = sorted((p for d in dirs for p in (results / d).rglob("*.eqx")
                    if "cache" not in p.parts and str(p.relative_to(results)) not in skip),
                   key=lambda p: (rank(results, p), str(p)))
    kept, left, seen, total = [], [], set(), 0
    for p in files:
        st = p.stat()
        size = 0 if (st.st_dev, st.st_ino) in seen else st.st_size
        if total + size > cap:
            left.append((str(p.relative_to(results)), size))
            continue
        seen.add((st.st_dev, st.st_ino))
        total += size
        kept.append(str(p.relative_to(results)))
    return kept, left


def stamps(results: Path) -> list[str]:
    """The "path<TAB>size<TAB>mtime" lines of the .eqx files under results (slice.sh, before its steps)."""
    return [_stamp(results, p) for p in sorted(results.rglob("*.eqx")) if "cache" not in p.parts]


def main(argv: list[str]) -> int:
    unchanged: set[str] = set()
    if argv[:1] == ["--stamps"] and len(argv) == 2:
        print("\n".join(stamps(Path(argv[1]))))
        return 0
    if argv[:1] == ["--unchanged"] and len(argv) > 1:
        unchanged = set(Path(argv[1]).read_text().splitlines())
        argv = argv[2:]
    if len(argv) < 3:
        print("usage: slice_select.py [--unchanged LIST] RESULTS CAP_BYTES DIR [DIR ...] | --stamps RESULTS",
              file=sys.stderr)
        return 2
    results, cap, dirs = Path(argv[0]), int(argv[1]), argv[2:]
    skip = {line.split("\t")[0] for line in stamps(results) if line in unchanged}  # before thin() relinks
    thin(results, dirs)
    kept, left = select(results, cap, dirs, skip)
    for rel, size in left:
        print(f"slice: left behind (over the {cap / 2**20:.1f} MiB of checkpoints a call returns): {rel} "
              f"({size / 2**20:.1f} MiB)", file=sys.stderr)
    print("\n".join(kept))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
