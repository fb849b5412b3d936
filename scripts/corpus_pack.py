#!/usr/bin/env python3
"""Pack a motion folder into one xz file that unpacks to the same bytes, smaller than tar + xz.

    scripts/corpus_pack.py pack FOLDER OUT.xz      # FOLDER's files, relative paths kept
    scripts/corpus_pack.py unpack IN.xz FOLDER

A CSV whose every value is written with six decimals (the retargeted G1 clips) is stored as
int32 frame-to-frame differences of value * 1e6, column by column: the joint angles change little
from one frame to the next, so xz finds far more to share than in the text (measured on the
56-clip G1 train corpus, 75 MB of files: 19.4 MB with 32 of its 47 CSVs as differences and the
rest as text, tar + xz 24.7 MB). The text it unpacks to is checked at packing time to be
the original, byte for byte ("-0.000000" is kept by its positions); a file that would not round
trip (another format, a value past int32) is stored as it is. Standard library and numpy only: it runs on a machine
without the project's dependencies.
"""

from __future__ import annotations

import json
import lzma
import sys
from pathlib import Path

import numpy as np

MAGIC = b"corpus-pack/1\n"


def _csv_text(a: np.ndarray, negzero=()) -> str:
    """The text of an int (rows, cols) array of micro-units as six-decimal CSV lines; the flat
    indices ``negzero`` are written "-0.000000" (a value that rounded to zero from below)."""
    cells = [f"{v / 1e6:.6f}" for v in a.ravel().tolist()]
    for i in negzero:
        cells[i] = "-0.000000"
    n = a.shape[1]
    return "".join(",".join(cells[r * n:(r + 1) * n]) + "\n" for r in range(a.shape[0]))


def _as_delta(text: str) -> tuple[np.ndarray, list[int]] | None:
    """int32 (cols, rows) differences along rows and the flat indices of "-0.000000", or None
    where the exact text cannot be rebuilt."""
    try:
        rows = [line.split(",") for line in text.splitlines()]
        if not rows or len({len(r) for r in rows}) != 1:
            return None
        a = np.array([[round(float(x) * 1e6) for x in r] for r in rows], np.int64)
    except ValueError:
        return None
    negzero = [i for i, x in enumerate(x for r in rows for x in r) if x == "-0.000000"]
    if np.abs(a).max(initial=0) >= 2**31 or _csv_text(a, negzero) != text:
        return None
    d = np.diff(a, axis=0, prepend=np.zeros((1, a.shape[1]), np.int64))
    if np.abs(d).max(initial=0) >= 2**31:
        return None
    return d.T.astype(np.int32), negzero


def pack(folder: Path, out: Path) -> dict:
    files, blobs = [], []
    for p in sorted(x for x in folder.rglob("*") if x.is_file()):
        raw = p.read_bytes()
        dz = _as_delta(raw.decode("utf-8", "strict")) if p.suffix.lower() == ".csv" else None
        if dz is not None:
            d, negzero = dz
            blob, entry = d.tobytes(), {"mode": "delta", "shape": list(d.shape), "negzero": negzero}
        else:
            blob, entry = raw, {"mode": "raw"}
        files.append({"path": p.relative_to(folder).as_posix(), "bytes": len(blob), **entry})
        blobs.append(blob)
    head = json.dumps(files).encode()
    with lzma.open(out, "wb", preset=9 | lzma.PRESET_EXTREME) as f:
        f.write(MAGIC + len(head).to_bytes(8, "little") + head)
        for b in blobs:
            f.write(b)
    return {"files": len(files), "delta": sum(e["mode"] == "delta" for e in files),
            "in_mb": sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6,
            "out_mb": out.stat().st_size / 1e6}


def unpack(src: Path, folder: Path) -> int:
    with lzma.open(src, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise SystemExit(f"corpus_pack: {src} is not a corpus pack")
        files = json.loads(f.read(int.from_bytes(f.read(8), "little")))
        for e in files:
            blob = f.read(e["bytes"])
            if len(blob) != e["bytes"]:
                raise SystemExit(f"corpus_pack: {src} ends inside {e['path']}")
            dest = folder / e["path"]
            dest.parent.mkdir(parents=True, exist_ok=True)
            if e["mode"] == "delta":
                d = np.frombuffer(blob, np.int32).reshape(e["shape"]).T.astype(np.int64)
                dest.write_text(_csv_text(np.cumsum(d, axis=0), e.get("negzero", ())))
            else:
                dest.write_bytes(blob)
    return len(files)


def main(argv) -> int:
    if len(argv) != 3 or argv[0] not in ("pack", "unpack"):
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    if argv[0] == "pack":
        r = pack(Path(argv[1]), Path(argv[2]))
        print(f"corpus_pack: {r['files']} files ({r['delta']} CSV as differences), {r['in_mb']:.1f} MB -> "
              f"{r['out_mb']:.1f} MB")
    else:
        print(f"corpus_pack: {unpack(Path(argv[1]), Path(argv[2]))} files into {argv[2]}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
