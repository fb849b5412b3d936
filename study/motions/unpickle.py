"""Pickles read without running them: ``restricted_load`` unpickles with ``RestrictedUnpickler``,
which resolves only numpy's array/dtype/scalar reconstruction functions, a few inert builtins and
joblib's ``NumpyArrayWrapper`` (whose raw array bytes it reads itself); any other global, a
persistent id or a BUILD on anything but an array raises ``UnsafePickleError`` before any of the
file's code could run. Compressed joblib pickles (zlib, gzip, bz2, xz) are expanded first, up
to 1 GiB.
"""

from __future__ import annotations

import builtins
import bz2
import collections
import io
import lzma
import pickle
import zlib
from pathlib import Path

import numpy as np

from study.motions.errors import MotionFormatError, UnsafePickleError, format_error

def _numpy_core():
    core = getattr(np, "_core", None)
    if core is None:  # numpy < 2
        core = np.core
    return core


def _allowed_globals() -> dict:
    core = _numpy_core()
    ma, nu = core.multiarray, core.numeric
    table = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for mod in ("numpy.core", "numpy._core"):
        table[(f"{mod}.multiarray", "_reconstruct")] = ma._reconstruct
        table[(f"{mod}.multiarray", "scalar")] = ma.scalar
        table[(f"{mod}.numeric", "_frombuffer")] = nu._frombuffer
    for name in ("set", "frozenset", "complex", "slice", "bytearray"):
        table[("builtins", name)] = table[("__builtin__", name)] = getattr(builtins, name)

    table[("collections", "OrderedDict")] = collections.OrderedDict
    table[("joblib.numpy_pickle", "NumpyArrayWrapper")] = _JoblibArrayWrapper
    return table


class _JoblibArrayWrapper:
    """Stand-in for joblib's NumpyArrayWrapper: the array bytes follow it in the stream."""

    def read(self, unpickler: "RestrictedUnpickler") -> np.ndarray:
        st = self.__dict__
        path = unpickler.path
        sub, shape, order, dtype = st.get("subclass"), st.get("shape"), st.get("order", "C"), st.get("dtype")
        if sub is not np.ndarray:
            raise UnsafePickleError(f"{path}: joblib array of class {sub!r}; only numpy.ndarray is allowed")
        if not isinstance(dtype, np.dtype) or order not in ("C", "F") or not isinstance(shape, tuple) or not all(
                isinstance(s, int) and s >= 0 for s in shape):
            raise format_error(path, f"malformed joblib array header {st!r}")
        if dtype.hasobject:
            return RestrictedUnpickler(unpickler.fh, path).load()
        if st.get("numpy_array_alignment_bytes") is not None:
            pad = unpickler.fh.read(1)
            if len(pad) != 1:
                raise format_error(path, "truncated joblib array (padding)")
            unpickler.fh.read(pad[0])
        count = int(np.prod(shape, dtype=np.int64)) if shape else 1
        nbytes = count * dtype.itemsize
        data = unpickler.fh.read(nbytes)
        if len(data) != nbytes:
            raise format_error(path, f"truncated joblib array: expected {nbytes} bytes, got {len(data)}")
        a = np.frombuffer(data, dtype=dtype, count=count).copy()
        if order == "F":
            return a.reshape(shape[::-1]).transpose()
        return a.reshape(shape)


class RestrictedUnpickler(pickle._Unpickler):
    """Unpickle numpy arrays (plain or joblib) and plain containers; refuse everything else.

    Uses the pure-Python unpickler so the BUILD and REDUCE opcodes can be checked: REDUCE
    may only call an allowed global and BUILD may only set the state of an array, a dtype
    or a joblib array wrapper. Nothing from the file is ever imported.
    """

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, fh, path):
        super().__init__(fh)
        self.fh, self.path = fh, str(path)
        self._allowed = _allowed_globals()
        self._callables = {id(v) for v in self._allowed.values()}

    def find_class(self, module, name):
        obj = self._allowed.get((module, name))
        if obj is None:
            raise UnsafePickleError(f"{self.path}: refusing pickle global {module}.{name}: only numpy array "
                                    "reconstruction (and joblib's array wrapper) is allowed; nothing was executed")
        return obj

    def persistent_load(self, pid):
        raise UnsafePickleError(f"{self.path}: refusing pickle persistent id {pid!r}")

    def _load_reduce(self):
        stack = self.stack
        args = stack.pop()
        func = stack[-1]
        if id(func) not in self._callables:
            raise UnsafePickleError(f"{self.path}: refusing to call {func!r} while unpickling")
        stack[-1] = func(*args)

    def _load_build(self):
        stack = self.stack
        state = stack.pop()
        inst = stack[-1]
        if isinstance(inst, _JoblibArrayWrapper):
            if not isinstance(state, dict):
                raise format_error(self.path, "malformed joblib array wrapper state")
            inst.__dict__.update(state)
            stack[-1] = inst.read(self)
        elif isinstance(inst, (np.ndarray, np.dtype)) and not isinstance(inst, type):
            inst.__setstate__(state)
        else:
            raise UnsafePickleError(f"{self.path}: refusing to set the state of a {type(inst).__name__} object")

    dispatch[pickle.REDUCE[0]] = _load_reduce
    dispatch[pickle.BUILD[0]] = _load_build


_MAX_DECOMPRESSED = 1 << 30


def _is_zlib(head: bytes) -> bool:
    """A zlib stream header (joblib's compression): deflate method, header checksum valid."""
    return len(head) >= 2 and head[0] == 0x78 and ((head[0] << 8) | head[1]) % 31 == 0


def _compression(head: bytes) -> str:
    """The compression a file's first bytes announce ('' for none)."""
    if _is_zlib(head):
        return "zlib"
    if head[:2] == b"\x1f\x8b":
        return "gzip"
    if head[:3] == b"BZh":
        return "bz2"
    if head[:6] == b"\xfd7zXZ\x00":
        return "xz"
    if head[:2] == b"\x5d\x00":
        return "lzma"
    if head[:4] == b"\x04\x22\x4d\x18":
        return "lz4"
    return ""


def _decompress(path, data: bytes) -> bytes:
    kind = _compression(data[:6])
    try:
        if kind in ("zlib", "gzip"):  # joblib zlib / gzip
            d = zlib.decompressobj(zlib.MAX_WBITS | 32)
            out = d.decompress(data, _MAX_DECOMPRESSED)
        elif kind == "bz2":
            out = bz2.BZ2Decompressor().decompress(data, _MAX_DECOMPRESSED)
        elif kind in ("xz", "lzma"):
            out = lzma.LZMADecompressor().decompress(data, _MAX_DECOMPRESSED)
        elif kind == "lz4":
            raise format_error(path, "lz4-compressed joblib pickle; decompress it first (lz4 is not a dependency)")
        else:
            return data
    except (zlib.error, OSError, lzma.LZMAError, EOFError) as e:
        raise format_error(path, f"corrupt {kind}-compressed pickle ({e})") from None
    if len(out) >= _MAX_DECOMPRESSED:
        raise format_error(path, "compressed pickle expands beyond 1 GiB; refusing")
    return out


# What a file that is not a pickle often is instead: leading bytes -> what to call it.
_OTHER_FORMATS = (
    (b"PK\x03\x04", "a zip archive, perhaps an .npz"), (b"PK\x05\x06", "an empty zip archive"),
    (b"\x93NUMPY", "a NumPy .npy array"), (b"\x89HDF\r\n\x1a\n", "an HDF5 file"),
    (b"\x89PNG", "a PNG image"), (b"%PDF", "a PDF document"),
)


def _looks_like(data: bytes) -> str:
    """A short description of bytes that are not a pickle: a known format, text, or binary data."""
    for magic, what in _OTHER_FORMATS:
        if data.startswith(magic):
            return what
    head = data[:200]
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        text = None
    if text is not None and all(ch.isprintable() or ch in "\t\r\n" for ch in text):
        first = text.strip().splitlines()[0] if text.strip() else ""
        return f"text: {first[:40]!r}{'...' if len(first) > 40 else ''}"
    return f"binary data starting {data[:8]!r}"


def restricted_load(path, data: bytes | None = None):
    """Unpickle a (joblib or plain, optionally compressed) pickle file with ``RestrictedUnpickler``.

    A file that is plainly no pickle (a known other format, or bytes without the protocol 2+
    header that do not unpickle either) is reported as ``<file>: not a pickle file (<what it
    looks like>)``; a pickle that breaks off or is damaged as ``not a readable pickle``."""
    path = Path(path)
    if data is None:
        data = path.read_bytes()
    if not data:
        raise format_error(path, "empty file")
    kind = _compression(data[:6])
    data = _decompress(path, data)
    packed = f"{kind}-compressed " if kind else ""
    for magic, what in _OTHER_FORMATS:
        if data.startswith(magic):
            raise format_error(path, f"not a pickle file ({packed}{what})")
    fh = io.BytesIO(data)
    try:
        obj = RestrictedUnpickler(fh, path).load()
    except MotionFormatError:
        raise
    except RecursionError:
        raise format_error(path, "pickle nests too deeply") from None
    except Exception as e:  # truncated streams, bad opcodes, bad numpy state
        if data[:1] != pickle.PROTO:  # no protocol 2+ header and no protocol 0/1 pickle either
            raise format_error(path, f"not a pickle file ({packed}{_looks_like(data)})") from None
        raise format_error(path, f"not a readable pickle: truncated or damaged ({type(e).__name__}: {e})") from None
    return obj
