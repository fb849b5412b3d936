#!/usr/bin/env bash
# Unpack what scripts/slice.sh packed: scripts/unslice.sh DIR [RESULTS]. RESULTS defaults to results/gpu,
# the results root GPU slices are written for (make figures renders it as the README's GPU block). Then
# `study sweep run` of the same sweep file with --results RESULTS --eval-only adds the held-out
# evaluation of the done cells there (and trains nothing: not the unfinished runs either).
#
# Refuses (one line on stderr, exit 1, RESULTS untouched) to unpack into the repository's results/ itself,
# whose sweep folders hold the CPU-scale results a slice's folders of the same names would overwrite, or
# into any folder where a sweep folder of the slice already holds cells of another scale. The scale of a
# cell is what `study sweep run` records in its cells.parquet row (config_json "scale"; a sweep run
# refuses to mix scales in one folder the same way); the slice's scale is DIR/SCALE (written by
# slice.sh), else the scale of the cells it holds.
#
# Environment: PY (default: the repository's .venv/bin/python, else python3; needs pandas and pyarrow),
# CACHE_TO (default build/gpu: where DIR/jaxcache.tar, the job's compilation cache, is copied).
set -eu
die() { echo "unslice: $*" >&2; exit 1; }
[ $# -ge 1 ] && [ $# -le 2 ] || die "usage: scripts/unslice.sh DIR [RESULTS]"
F=$1; R=${2:-results/gpu}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
if [ -z "${PY:-}" ]; then
  if [ -x "$ROOT/.venv/bin/python" ]; then PY=$ROOT/.venv/bin/python; else PY=python3; fi
fi
[ -f "$F/meta.tgz" ] || die "$F/meta.tgz: no such file (DIR is the OUTDIR of scripts/slice.sh)"
if [ "$(realpath -m "$R")" = "$(realpath -m "$ROOT/results")" ]; then
  die "refusing to unpack into $R: it holds the CPU-scale sweeps' results, which the slice's folders would overwrite; use results/gpu (the default) or another folder"
fi
SCALE_FILE=""
[ -f "$F/SCALE" ] && SCALE_FILE=$(tr -d '[:space:]' <"$F/SCALE")

STAGE=$(mktemp -d "${TMPDIR:-/tmp}/unslice.XXXXXX")
trap 'rm -rf "$STAGE"' EXIT
tar xzf "$F/meta.tgz" -C "$STAGE" || die "$F/meta.tgz: not a readable tar.gz"

# the slice's sweep folders (all but checkpoints/ and bench/) against what RESULTS holds
"$PY" - "$STAGE" "$R" "$SCALE_FILE" <<'EOF' || exit 1
import json
import sys
from pathlib import Path

stage, target, declared = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]


def fail(msg):
    print(f"unslice: {msg}", file=sys.stderr)
    sys.exit(1)


def scales(folder: Path) -> set:
    """The scales of the cells in folder/cells.parquet (as study.sweep records them)."""
    f = folder / "cells.parquet"
    if not f.is_file():
        return set()
    try:
        import pandas as pd

        rows = pd.read_parquet(f, columns=["config_json"])["config_json"]
        return {json.loads(s).get("scale") for s in rows if s} - {None}
    except Exception as e:  # an unreadable file is not a folder to write into blindly
        fail(f"{f}: cannot read the scale of its cells ({type(e).__name__}: {e})")


sweeps = sorted(d.name for d in stage.iterdir() if d.is_dir() and d.name not in ("checkpoints", "bench"))
mine = {declared} if declared else set().union(set(), *(scales(stage / s) for s in sweeps))
for s in sweeps:
    there = scales(target / s)
    if not there:
        continue
    if not mine:
        fail(f"{target / s} holds cells of scale {', '.join(sorted(there))} and this slice does not say its "
             f"scale (no SCALE file, no cells): unpack it into an empty folder")
    other = sorted(there - mine)
    if other:
        fail(f"refusing to unpack into {target}: {target / s} holds cells of scale {', '.join(other)}, this "
             f"slice is scale {', '.join(sorted(mine))}; use results/gpu (the default) or another folder")
EOF

mkdir -p "$R"
tar xzf "$F/meta.tgz" -C "$R"
if ls "$F"/ckpt.tar.part-* >/dev/null 2>&1; then cat "$F"/ckpt.tar.part-* | tar xf - -C "$R"; fi
# the cache entries the job added join the archive beside scripts/pack_gpu.sh's (CACHE_TO), for the next
# job; the archive keeps the newest entries within CACHE_MAX_MB (default 12: it travels with the tree)
if ls "$F"/jaxcache.new.part-* >/dev/null 2>&1 || [ -f "$F/jaxcache.tar" ]; then
  C=${CACHE_TO:-build/gpu}; M=$(mktemp -d "${TMPDIR:-/tmp}/jaxcache.XXXXXX"); mkdir -p "$C"
  [ -f "$C/jaxcache.tar" ] && tar xf "$C/jaxcache.tar" -C "$M"
  if [ -f "$F/jaxcache.tar" ]; then tar xf "$F/jaxcache.tar" -C "$M"; fi  # a whole cache (older slice.sh)
  if ls "$F"/jaxcache.new.part-* >/dev/null 2>&1; then cat "$F"/jaxcache.new.part-* | tar xf - -C "$M"; fi
  cap=$(( ${CACHE_MAX_MB:-12} * 1048576 )); total=0; : >"$M.keep"
  while read -r _ size path; do  # newest first
    total=$(( total + size )); [ "$total" -le "$cap" ] && echo "$path" >>"$M.keep"
  done < <(cd "$M" && find . -type f -printf '%T@ %s %p\n' | sort -rn)
  dropped=$(( $(cd "$M" && find . -type f | wc -l) - $(wc -l <"$M.keep") ))
  rm -f "$C/jaxcache.tar"; (cd "$M" && tar cf - -T "$M.keep") >"$C/jaxcache.tar"
  echo "compilation cache -> $C/jaxcache.tar ($(wc -l <"$M.keep") entries, $(( $(wc -c <"$C/jaxcache.tar") / 1024 )) kB;" \
    "$dropped older entries over ${CACHE_MAX_MB:-12} MB dropped)"
  rm -rf "$M" "$M.keep"
fi
echo "unpacked $F into $R${SCALE_FILE:+ (scale $SCALE_FILE)}"
