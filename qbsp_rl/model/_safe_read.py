"""The raw readers of forest files: the ``.qbsp`` zip's arrays and the JSON text, each refusing what it cannot
read safely with a ``ValueError`` before allocating for it. What the values must be is
:mod:`qbsp_rl.model._file_checks`'s business.
"""
from __future__ import annotations

import io
import json
import lzma
import math
import zipfile
import zlib
from numbers import Integral, Real

import numpy as np

__all__ = ["read_npz", "parse_json", "check_json_array"]

#: Deflate cannot expand data more than about 1032-fold: a zip member claiming more is lying about its size.
_DEFLATE_RATIO = 1100


def _is_int(v) -> bool:
    return isinstance(v, Integral) and not isinstance(v, bool)


def _is_real(v) -> bool:
    return isinstance(v, Real) and not isinstance(v, bool)


def _fail(where: str, field: str, expected: str, found) -> None:
    raise ValueError(f"{where}: {field} must be {expected}. Got {found} instead.")


_NPZ_DTYPES = {np.dtype(t).newbyteorder(o) for t in ("f8", "f4", "i8", "i4", "i2", "i1", "u8", "u4", "u2", "u1")
               for o in "<>"} | {np.dtype("|b1"), np.dtype("|i1"), np.dtype("|u1")}


def read_npz(raw: bytes, where: str) -> dict:
    """The arrays of an ``.npz`` held in ``raw``, each read only after its declared size has been checked
    against the bytes its zip entry holds (so no header can make the reader allocate more than the file
    inflates to); object arrays are refused (no pickle). Any defect is a ``ValueError``.

    Examples
    --------
    >>> import io, numpy as np
    >>> buf = io.BytesIO()
    >>> np.savez(buf, lo=np.zeros(3))
    >>> read_npz(buf.getvalue(), "f.qbsp")["lo"].tolist()
    [0.0, 0.0, 0.0]
    >>> read_npz(buf.getvalue()[:-30], "f.qbsp")
    Traceback (most recent call last):
    ...
    ValueError: f.qbsp is not a readable qbsp-rl forest file (BadZipFile: File is not a zip file).
    """
    try:
        zf = zipfile.ZipFile(io.BytesIO(raw))
        infos = zf.infolist()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError, NotImplementedError) as exc:
        raise ValueError(f"{where} is not a readable qbsp-rl forest file ({type(exc).__name__}: {exc}).") from None
    total = sum(i.compress_size for i in infos)
    if total > len(raw) or any(i.file_size > _DEFLATE_RATIO * i.compress_size + 4096 for i in infos):
        raise ValueError(f"{where} is not a readable qbsp-rl forest file: its zip directory claims more data "
                         f"than the {len(raw)} bytes it holds can inflate to.")
    out = {}
    for info in infos:
        name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
        if name in out:
            raise ValueError(f"{where} is not a valid qbsp-rl forest file: entry {name!r} appears twice.")
        try:
            with zf.open(info) as fh:
                version = np.lib.format.read_magic(fh)
                if version == (1, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
                elif version in ((2, 0), (3, 0)):
                    shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
                else:
                    raise ValueError(f"unsupported .npy version {version}")
                if dtype.hasobject:
                    raise ValueError("object arrays are refused (they need pickle)")
                if dtype not in _NPZ_DTYPES and dtype.kind != "U":
                    raise ValueError(f"dtype {dtype} is not one a forest file uses")
                nbytes = math.prod(shape) * dtype.itemsize
                room = info.file_size - fh.tell()
                if nbytes != room:
                    raise ValueError(f"its header declares {nbytes} bytes of data; the entry holds {room}")
                data = fh.read(nbytes)
                if len(data) != nbytes:
                    raise ValueError(f"truncated: {len(data)} of {nbytes} bytes")
        except (zipfile.BadZipFile, OSError, EOFError, ValueError, KeyError, SyntaxError, TypeError, zlib.error,
                lzma.LZMAError, RuntimeError, NotImplementedError, OverflowError) as exc:
            # (a damaged deflate stream, an encrypted entry, an unknown compression method: all the file's fault)
            raise ValueError(f"{where} is not a readable qbsp-rl forest file: entry {name!r}: "
                             f"{type(exc).__name__}: {exc}.") from None
        # (a writable copy: the loaded forest owns its arrays, as np.load's would be)
        out[name] = np.frombuffer(bytearray(data), dtype=dtype).reshape(shape, order="F" if fortran else "C")
    return out


_JSON_DTYPES = ("float64", "float32", "int64", "int32", "int16", "int8", "uint64", "uint32", "uint16", "uint8")


def check_json_array(name: str, spec) -> None:
    """Check an array as the JSON format writes it (``{"dtype", "shape", "data"}``) before it is decoded: a
    dtype a forest uses, a shape of ints >= 0 whose product is the number of entries, a flat list of numbers
    (floats may be the strings "nan", "inf", "-inf").

    Examples
    --------
    >>> check_json_array("b", {"dtype": "float64", "shape": [2], "data": [0.5, "inf"]})
    >>> check_json_array("b", {"dtype": "float64", "shape": [3], "data": [0.5, "inf"]})
    Traceback (most recent call last):
    ...
    ValueError: Corrupted FlatForest JSON: array 'b' does not match its shape: [3] holds 3 entries, its data 2.
    """
    where = "Corrupted FlatForest JSON"
    if not isinstance(spec, dict) or set(spec) != {"dtype", "shape", "data"}:
        _fail(where, f"array {name!r}", "an object with exactly dtype, shape and data",
              sorted(spec) if isinstance(spec, dict) else type(spec).__name__)
    dt, shape, data = spec["dtype"], spec["shape"], spec["data"]
    if not (isinstance(dt, str) and dt in _JSON_DTYPES):
        _fail(where, f"array {name!r}'s dtype", f"one of {list(_JSON_DTYPES)}", repr(dt)[:40])
    if not (isinstance(shape, list) and len(shape) <= 3 and all(_is_int(s) and s >= 0 for s in shape)):
        _fail(where, f"array {name!r}'s shape", "a list of at most 3 ints >= 0", repr(shape)[:40])
    if not isinstance(data, list):
        _fail(where, f"array {name!r}'s data", "a list", type(data).__name__)
    if math.prod(shape) != len(data):
        raise ValueError(f"{where}: array {name!r} does not match its shape: {shape} holds {math.prod(shape)} "
                         f"entries, its data {len(data)}.")
    floats = dt.startswith("float")
    lim = None if floats else np.iinfo(np.dtype(dt))
    for v in data:
        ok = (_is_real(v) and (floats or (_is_int(v) and lim.min <= v <= lim.max))) or (
            floats and isinstance(v, str) and v in ("nan", "inf", "-inf"))
        if not ok:
            _fail(where, f"every entry of array {name!r}", f"a number of dtype {dt}", repr(v)[:40])


def parse_json(text: str, where: str):
    """``json.loads`` whose every failure (syntax, nesting too deep, ints too long) is a ``ValueError``.

    Examples
    --------
    >>> parse_json('{"a": 1}', "doc")
    {'a': 1}
    >>> parse_json("[" * 100000, "doc")
    Traceback (most recent call last):
    ...
    ValueError: doc: RecursionError: maximum recursion depth exceeded while decoding a JSON array from a unicode string
    """
    try:
        return json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise ValueError(f"{where}: {type(exc).__name__}: {str(exc)[:200]}") from None
