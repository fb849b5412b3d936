#!/usr/bin/env bash
# Run sweep steps on a GPU machine inside one time slice, then pack what they wrote for the trip back.
#
#   scripts/slice.sh OUTDIR DEADLINE_S "STEP" ["STEP" ...]
#
# STEP is "SWEEP KEY=VAL ..." (study sweep run sweeps/SWEEP.toml --scale $SCALE --only KEY=VAL ...,
# with --time-budget set to what is left of DEADLINE_S, training only, and --no-pretrain: a step whose
# sources are not present ends at once, so an unfinished source step is never followed by a second
# source trained inside a transfer step; PRETRAIN=1 lets a step pretrain them; and --max-unfinished-mb
# RETURN_MIB - 8: a group whose checkpoint could not come back starts only if it can finish, at the
# fastest program rate any step of this call has seen (--rate-file)), "retarget ARGS" (study motions
# retarget ARGS --jobs $(nproc): a transfer target's clips, into RESULTS's retarget cache), "retarget-bg ARGS"
# (the same in the background on all cores but two, while the GPU steps after it train; a later "retarget
# ARGS" of the same ARGS waits for it, then finds its clips cached; one still running at the call's end is
# stopped, and the clips it finished stay in the cache for the next call on a machine that stays warm), "bench ARGS" (study
# bench train ARGS) or "bench-physics ARGS" (study bench physics ARGS); a bench writes its JSON
# under RESULTS/bench unless ARGS give --out. Every sweep checkpoints and resumes, so a step cut short continues the next
# time. After every step OUTDIR gets meta.tgz (parquet, logs, configs: everything but checkpoints),
# ckpt.tar.part-* (the .eqx checkpoints and policies scripts/slice_select.py keeps: the newest learner
# checkpoint of each unfinished run, none of a finished one, within what a call returns; a file left
# behind is named in log.txt), split into 15 MiB parts, and SCALE (the scale the steps ran at). Unpack with scripts/unslice.sh,
# into results/gpu by default: it checks SCALE against the cells already there.
#
# Environment: SCALE (default slice), PRETRAIN (default 0), RETURN_MIB (default 64: what a call returns), RESULTS (default results), PY (default python3),
# WHEELS (a folder of wheels to install into /tmp/site first, for a machine without mujoco: mujoco,
# mujoco-mjx, absl-py, etils, trimesh, mink and qpsolvers (the study command imports the retarget modules)
# suffice; the viewer's glfw, pyopengl and websockets are not imported),
# STAGE (default build/stage: <robot>/ folders of retargeted clips copied into the cache),
# CARRY (default build/carry: folders copied into RESULTS before the steps, e.g. a run to resume),
# PACK (a folder of scripts/pack_gpu.sh archives, jaxcache.tar (the compilation cache jobs returned: this
# call returns only the entries its steps add, as jaxcache.new.part-*, which unslice.sh merges) and REV, the revision the cells record (git describe
# --always --dirty > PACK/REV before the call), unpacked into PACK_DIR, default /tmp/pack: sets PYTHONPATH,
# ANY2ANY_BUILT, ANY2ANY_MOTIONS and STAGE; use it instead of WHEELS when the tree is large).
set -u
OUTDIR=$1; DEADLINE=$2; shift 2
T0=$(date +%s); ROOT=$PWD  # the repository root (sweeps/ lives here)
SCALE=${SCALE:-slice}; R=${RESULTS:-results}; PY=${PY:-python3}
NOPRE=--no-pretrain; [ "${PRETRAIN:-0}" = 1 ] && NOPRE=
STAGE=${STAGE:-build/stage}; CARRY=${CARRY:-build/carry}
mkdir -p "$OUTDIR" "$R/cache/retarget"
echo "$SCALE" >"$OUTDIR/SCALE"  # what unslice.sh checks the cells of the folder it unpacks into against
export ANY2ANY_RESULTS; ANY2ANY_RESULTS=$(cd "$R" && pwd)  # the retarget cache lives under the results folder
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jaxcache}
if [ -n "${PACK:-}" ]; then  # scripts/pack_gpu.sh's archives: Python packages, robots, motions (corpus_pack), stage
  P=${PACK_DIR:-/tmp/pack}; mkdir -p "$P"
  for a in "$PACK"/*.tar.xz; do
    tar xJf "$a" -C "$P" || { echo "slice: could not unpack $a" >&2; exit 1; }
  done
  if [ -f "$PACK/motions.pack.xz" ]; then
    $PY "$ROOT/scripts/corpus_pack.py" unpack "$PACK/motions.pack.xz" "$P/motions" \
      || { echo "slice: could not unpack $PACK/motions.pack.xz" >&2; exit 1; }
  fi
  export PYTHONPATH=$P/site:$PWD${PYTHONPATH:+:$PYTHONPATH}
  if [ -d "$P/robots" ]; then export ANY2ANY_BUILT=$P/robots; fi
  if [ -d "$P/motions" ]; then export ANY2ANY_MOTIONS=$P/motions; fi
  if [ -d "$P/stage" ]; then STAGE=$P/stage; fi
  # the compilation cache an earlier job returned (entries are keyed by GPU model and library
  # versions, so entries of another model are only unused)
  if [ -f "$PACK/jaxcache.tar" ]; then
    mkdir -p "$JAX_COMPILATION_CACHE_DIR" && tar xf "$PACK/jaxcache.tar" -C "$JAX_COMPILATION_CACHE_DIR" \
      && echo "slice: compilation cache from $PACK/jaxcache.tar ($(find "$JAX_COMPILATION_CACHE_DIR" -type f | wc -l) files)"
  fi
fi
# the cache entries there before the steps: only the ones the steps add go back
CACHED=$(mktemp); [ -d "$JAX_COMPILATION_CACHE_DIR" ] && (cd "$JAX_COMPILATION_CACHE_DIR" && find . -type f | sort) >"$CACHED"
if [ -n "${WHEELS:-}" ]; then
  $PY -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "$WHEELS"/*.whl \
    || { echo "slice: could not install the wheels in $WHEELS" >&2; exit 1; }
  export PYTHONPATH=/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}
fi
export PYTHONUNBUFFERED=1
# the revision the cells record: the copy of the tree a GPU machine gets may hold another checkout's
# .git, so it is the REV file written beside the checkout before the call, else "unknown"
export ANY2ANY_GIT_REV; ANY2ANY_GIT_REV=$(cat "${PACK:-build/gpu}/REV" 2>/dev/null || echo "unknown (no ${PACK:-build/gpu}/REV)")
echo "slice: the cells record revision $ANY2ANY_GIT_REV"
for d in "$STAGE"/*/; do [ -d "$d" ] && mkdir -p "$R/cache/retarget/$(basename "$d")" && cp -r "$d". "$R/cache/retarget/$(basename "$d")/"; done
for d in "$CARRY"/*; do [ -e "$d" ] && cp -r "$d" "$R/"; done
pack() {  # what the steps so far wrote -> OUTDIR (after every step, so a killed call still returns them)
  local dirs cap
  # every sweep's results folder (its name = "..." in sweeps/*.toml), the exported policies, the benchmarks
  # shellcheck disable=SC2046
  dirs=$(cd "$R" && ls -d $(sed -n 's/^name *= *"\(.*\)"/\1/p' "$ROOT"/sweeps/*.toml) checkpoints bench 2>/dev/null)
  [ -n "$dirs" ] || return 0
  rm -f "$OUTDIR"/meta.tgz "$OUTDIR"/ckpt.tar.part-*
  # shellcheck disable=SC2086
  tar czf "$OUTDIR/meta.tgz" --exclude='*.eqx' --exclude=cache -C "$R" $dirs
  # what comes back of a call: RETURN_MIB (default 64) in all; the checkpoints get what the other files
  # leave, less 2 MiB for the log still to come (scripts/slice_select.py: which files, in which order)
  cap=$(( ${RETURN_MIB:-64} * 1048576 - $(cat "$OUTDIR"/meta.tgz "$OUTDIR"/log.txt "$OUTDIR"/SCALE 2>/dev/null | wc -c) - 2097152 ))
  # shellcheck disable=SC2086
  if ! $PY "$ROOT/scripts/slice_select.py" --unchanged "$BEFORE" "$R" "$cap" $dirs >"$OUTDIR/.keep" \
      2> >(tee -a "$OUTDIR/log.txt" >&2); then
    echo "slice: scripts/slice_select.py failed; packing every checkpoint" | tee -a "$OUTDIR/log.txt"
    # shellcheck disable=SC2086
    (cd "$R" && find $dirs -name '*.eqx' -not -path '*/cache/*') >"$OUTDIR/.keep"
  fi
  [ -s "$OUTDIR/.keep" ] && (cd "$R" && tar cf - -T "$OUTDIR/.keep") | split -b 15M - "$OUTDIR/ckpt.tar.part-"
  rm -f "$OUTDIR/.keep"
}

# the checkpoints there before the steps (the checkout's): those left unchanged are not packed again
BEFORE=$(mktemp); $PY "$ROOT/scripts/slice_select.py" --stamps "$R" >"$BEFORE" 2>/dev/null || : >"$BEFORE"
# the program rates (env-steps/s) this call's sweeps have seen: --max-unfinished-mb's estimate in later steps
RATES=$(mktemp)
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
NOCLIPS=""
declare -A BG  # "retarget-bg" ARGS -> the pid of its timeout, while it runs
BGLOG=$(mktemp -d)
bg_collect() {  # $1: ARGS of a background retarget; $2: wait up to this many seconds (0: stop it now)
  local pid=${BG[$1]} n=0
  while kill -0 "$pid" 2>/dev/null && [ "$n" -lt "$2" ]; do sleep 1; n=$((n + 1)); done
  if kill -0 "$pid" 2>/dev/null; then
    kill "$pid" 2>/dev/null; wait "$pid" 2>/dev/null
    echo "== $(date +%T) 'retarget-bg $1' stopped: the clips it finished stay in $R/cache/retarget" | tee -a "$OUTDIR/log.txt"
  else
    wait "$pid"; echo "== $(date +%T) 'retarget-bg $1' exit $?" | tee -a "$OUTDIR/log.txt"
  fi
  cat "$BGLOG/${pid}.log" 2>/dev/null | tail -n 3 | tee -a "$OUTDIR/log.txt"
  unset "BG[$1]"
}
for step in "$@"; do
  LEFT=$(( DEADLINE - ($(date +%s) - T0) - 25 ))  # 25 s for packing
  if [ $LEFT -lt 60 ]; then echo "== skip '$step' ($LEFT s left)"; continue; fi
  if [ -n "$NOCLIPS" ]; then echo "== skip '$step' (the step '$NOCLIPS' failed: the clips after it are missing)" \
    | tee -a "$OUTDIR/log.txt"; continue; fi
  read -r what args <<<"$step"
  echo "== $(date +%T) '$step' with $LEFT s"
  if [ "$what" = retarget-bg ]; then  # the GPU steps need one core to drive them (and one for this script)
    jobs=$(( $(nproc) > 3 ? $(nproc) - 2 : 1 ))
    # shellcheck disable=SC2086
    timeout "$LEFT" $PY -m study motions retarget $args --jobs "$jobs" >"$BGLOG/pending.log" 2>&1 &
    BG[$args]=$!; mv "$BGLOG/pending.log" "$BGLOG/$!.log"
    echo "== '$step' runs in the background on $jobs cores" | tee -a "$OUTDIR/log.txt"
    continue
  fi
  if [ "$what" = retarget ] && [ -n "${BG[$args]:-}" ]; then bg_collect "$args" "$LEFT"; fi
  LEFT=$(( DEADLINE - ($(date +%s) - T0) - 25 )); [ "$LEFT" -lt 1 ] && LEFT=1
  if [ "$what" = retarget ]; then  # a target's clips, made here on every core (the G1 clips travel; H1's do not fit)
    # shellcheck disable=SC2086
    timeout "$LEFT" $PY -m study motions retarget $args --jobs "$(nproc)" 2>&1 | tail -n 3 | tee -a "$OUTDIR/log.txt"
  elif [ "$what" = bench ] || [ "$what" = bench-physics ]; then
    kind=train; [ "$what" = bench-physics ] && kind=physics
    # shellcheck disable=SC2086
    timeout "$LEFT" $PY -m study bench $kind $args 2>&1 | tee -a "$OUTDIR/log.txt"
  else
    only=(); for kv in $args; do only+=(--only "$kv"); done
    # shellcheck disable=SC2086
    $PY -m study sweep run "sweeps/$what.toml" --scale "$SCALE" --results "$R" "${only[@]}" \
      --time-budget "$LEFT" --max-unfinished-mb "$(( ${RETURN_MIB:-64} - 8 ))" \
      --rate-file "$RATES" --no-eval --no-progress $NOPRE 2>&1 | tee -a "$OUTDIR/log.txt"
  fi
  rc=${PIPESTATUS[0]}
  echo "== $(date +%T) '$step' exit $rc"
  [ "$what" = retarget ] && [ "$rc" != 0 ] && NOCLIPS=$step  # the steps after it would train on no clips
  pack
done
for a in "${!BG[@]}"; do bg_collect "$a" 0; done
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=memory.used --format=csv,noheader
# the persistent compilation cache the steps left: its size says whether it could travel with a job
if [ -d "$JAX_COMPILATION_CACHE_DIR" ]; then
  { echo "compilation cache $JAX_COMPILATION_CACHE_DIR: $(du -sk "$JAX_COMPILATION_CACHE_DIR" | cut -f1) kB in" \
      "$(find "$JAX_COMPILATION_CACHE_DIR" -type f | wc -l) files; largest:"
    find "$JAX_COMPILATION_CACHE_DIR" -type f -printf '%s %f\n' | sort -rn | head -5; } | tee -a "$OUTDIR/log.txt"
  # the entries the steps added come back (OUTDIR/jaxcache.new.part-*, 15 MiB parts: a returned file is
  # at most 16 MiB; unslice.sh merges them into the archive pack_gpu.sh's sit beside) where they fit
  # beside what the steps packed, in bytes and in files (a call returns at most 8)
  NEW=$(mktemp); (cd "$JAX_COMPILATION_CACHE_DIR" && find . -type f | sort | comm -23 - "$CACHED") >"$NEW"
  if [ -s "$NEW" ]; then
    (cd "$JAX_COMPILATION_CACHE_DIR" && tar cf - -T "$NEW") >"$NEW.tar"
    size=$(wc -c <"$NEW.tar"); parts=$(( (size + 15728639) / 15728640 ))
    left=$(( ${RETURN_MIB:-64} * 1048576 - $(cat "$OUTDIR"/* 2>/dev/null | wc -c) - 1048576 ))
    files=$(( $(find "$OUTDIR" -maxdepth 1 -type f | wc -l) + parts ))
    if [ "$size" -lt "$left" ] && [ "$files" -le "${RETURN_FILES:-8}" ]; then
      split -b 15M "$NEW.tar" "$OUTDIR/jaxcache.new.part-"
      echo "slice: $(wc -l <"$NEW") new cache entries ($size bytes) packed in $parts part(s)" | tee -a "$OUTDIR/log.txt"
    else
      echo "slice: the $(wc -l <"$NEW") new cache entries ($size bytes, $parts part(s)) do not fit what the job returns; not packed" \
        | tee -a "$OUTDIR/log.txt"
    fi
    rm -f "$NEW.tar"
  fi
fi
ls -la "$OUTDIR"
