#!/usr/bin/env bash
# Pack what a GPU call carries into xz archives, so a call fits its 64 MiB beside the tracked tree
# (which holds the resumable checkpoint of an unfinished GPU run, about 29 MB):
#
#   scripts/pack_gpu.sh [OUT]        (OUT defaults to build/gpu)
#
# OUT/site.tar.xz     the wheels of WHEELS (default build/whl) unpacked into one folder of Python
#                     packages, without what training never imports: MuJoCo's studio and viewer
#                     (mujoco/experimental), its C headers and MJX's test data (34 MB of wheels ->
#                     about 7.5 MB)
# OUT/robots.tar.xz   build/robots (study robots export), if present
# OUT/motions.pack.xz build/motions (the train clips of the motion corpus), if present, packed by
#                     scripts/corpus_pack.py (the CSV text, losslessly, as int32 frame differences:
#                     a quarter smaller than tar + xz)
# OUT/stage.tar.xz    build/stage (retargeted train clips, <robot>/ folders), if present
#
# scripts/slice.sh with PACK=OUT unpacks them on the GPU machine and points PYTHONPATH,
# ANY2ANY_BUILT, ANY2ANY_MOTIONS and STAGE at them.
set -eu
OUT=${1:-build/gpu}; WHEELS=${WHEELS:-build/whl}; PY=${PY:-python3}
ls "$WHEELS"/*.whl >/dev/null 2>&1 || { echo "pack_gpu: no wheels in $WHEELS (README: the GPU queue)" >&2; exit 1; }
mkdir -p "$OUT"
TMP=$(mktemp -d); trap 'rm -rf "$TMP"' EXIT
# a wheel is a zip of its packages: unpacking it is installing it without pip's records (the GPU
# image's Python, 3.12, may not be this machine's, so pip could not install these wheels here)
$PY - "$TMP/site" "$WHEELS"/*.whl <<'EOF'
import sys, zipfile
for wheel in sys.argv[2:]:
    zipfile.ZipFile(wheel).extractall(sys.argv[1])
EOF
rm -rf "$TMP/site/mujoco/experimental" "$TMP/site/mujoco/include" "$TMP/site/mujoco/mjx/test_data"
tar cJf "$OUT/site.tar.xz" -C "$TMP" site
for d in robots stage; do
  if [ -d "build/$d" ]; then tar cJf "$OUT/$d.tar.xz" -C build "$d"; else rm -f "$OUT/$d.tar.xz"; fi
done
rm -f "$OUT/motions.tar.xz" "$OUT/motions.pack.xz"
if [ -d build/motions ]; then $PY scripts/corpus_pack.py pack build/motions "$OUT/motions.pack.xz"; fi
du -h "$OUT"/*.xz
