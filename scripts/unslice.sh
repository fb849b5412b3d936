#!/usr/bin/env bash
# Unpack what scripts/slice.sh packed: scripts/unslice.sh DIR [RESULTS]. Then `study sweep run`
# of the same cells (without --no-eval) adds the held-out evaluation of the done ones here.
set -eu
F=$1; R=${2:-results}
mkdir -p "$R"
tar xzf "$F/meta.tgz" -C "$R"
if ls "$F"/npz.tar.part-* >/dev/null 2>&1; then cat "$F"/npz.tar.part-* | tar xf - -C "$R"; fi
echo "unpacked $F into $R"
