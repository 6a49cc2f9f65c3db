"""The wire's codec (SPEC §10; docs/protocol.md §3): msgpack maps, numpy arrays as extension 1.

A payload is one msgpack map with str keys. A numpy array travels as msgpack extension type
:data:`ND_EXT`: its dtype (3 ASCII bytes, one of :data:`DTYPES`), its number of dimensions d
(1 byte, ≤ 4), d dimensions (little-endian uint32) and its elements in C order. :func:`decode`
never raises anything but :class:`WireError`, so a receiver can drop garbage with one ``except``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

__all__ = ["WireError", "DTYPES", "ND_EXT", "MAX_PAYLOAD", "encode", "decode"]


class WireError(ValueError):
    """A payload or key that does not follow the protocol; the message is one line.

    ``reason`` is a short category for drop counting: ``decode``, ``version``, ``kind``, ``run``,
    ``field``, ``dtype``, ``shape``, ``range``, ``nonfinite``, ``key``, ``oversize`` (above
    :func:`camsel.schema.max_payload`), or ``internal`` (a validator bug caught by the safety
    net; never expected).
    """

    def __init__(self, message: str, reason: str = "field") -> None:
        super().__init__(message)
        self.reason = reason


#: Array dtypes allowed on the wire, as numpy's canonical ``dtype.str`` (little-endian, or
#: byte-order free for one-byte types, which numpy spells with "|"). Decode accepts "<u1" too.
DTYPES = ("<f8", "<f4", "<i8", "<i4", "|u1", "|b1")
_DTYPE_ALIASES = {"<u1": "|u1", "<b1": "|b1"}
_MAX_NDIM = 4
#: Decoder refuses payloads above this size (a garbage length field must not allocate GBs).
MAX_PAYLOAD = 64 * 1024 * 1024
#: msgpack extension type code of a numpy array (see :func:`encode`).
ND_EXT = 1

_DT = {d: np.dtype(d) for d in DTYPES}
_DT_BYTES = {d.encode(): d for d in DTYPES} | {k.encode(): v for k, v in _DTYPE_ALIASES.items()}
_DT_HEAD = {d: d.encode() for d in DTYPES}
# An array header's d (1 byte) and its d dimensions (little-endian uint32), per d ≤ _MAX_NDIM.
_SHAPE = [struct.Struct(f"<B{d}I") for d in range(_MAX_NDIM + 1)]
_DIMS = [struct.Struct(f"<{d}I") for d in range(_MAX_NDIM + 1)]
_U4_MAX = 2**32 - 1
_STR_TYPE = frozenset((str,))


def _default(obj: Any) -> Any:
    """msgpack hook for the types msgpack does not know: numpy arrays and numpy scalars."""
    if isinstance(obj, np.ndarray):
        dt = obj.dtype.newbyteorder("<") if obj.dtype.byteorder == ">" else obj.dtype
        if dt.str not in DTYPES:
            raise WireError(f"dtype {obj.dtype.str} not allowed on the wire", "dtype")
        if obj.ndim > _MAX_NDIM:
            raise WireError(f"array with {obj.ndim} dimensions not allowed on the wire", "shape")
        arr = np.asarray(obj, dtype=dt, order="C")  # not ascontiguousarray: it makes 0-d 1-d
        if max(arr.shape, default=0) > _U4_MAX:
            raise WireError(f"array dimension {max(arr.shape)} too large for the wire", "shape")
        head = _DT_HEAD[dt.str] + _SHAPE[arr.ndim].pack(arr.ndim, *arr.shape)
        return msgpack.ExtType(ND_EXT, head + arr.tobytes())
    if isinstance(obj, np.generic):
        return obj.item()  # numpy scalar → Python scalar (msgpack int/float/bool)
    raise WireError(f"cannot encode {type(obj).__name__}", "field")


def encode(msg: Mapping[str, Any]) -> bytes:
    """msgpack bytes of ``msg``; numpy arrays become extension type :data:`ND_EXT`, numpy
    scalars plain scalars.

    An array's extension data is: its dtype as 3 ASCII bytes (``<f8``, ``<i8``, ``|u1``, …, one
    of :data:`DTYPES`), the number of dimensions d (1 byte, ≤ 4), d dimensions as little-endian
    uint32, then the elements in C order. Raises WireError for a dtype outside :data:`DTYPES` or
    a type msgpack cannot carry.
    """
    try:
        return msgpack.packb(msg, default=_default, use_bin_type=True)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError(f"cannot encode message: {exc}", "field") from None


def _ext_hook(code: int, data: bytes) -> Any:
    """msgpack extension hook: extension :data:`ND_EXT` → a (writable, owned) numpy array."""
    if code != ND_EXT:
        raise WireError(f"unknown msgpack extension type {code}", "decode")
    dtype = _DT_BYTES.get(data[:3])
    if dtype is None:
        raise WireError(f"array dtype {data[:3]!r} not allowed", "dtype")
    if len(data) < 4 or data[3] > _MAX_NDIM or len(data) < 4 + 4 * data[3]:
        raise WireError("malformed array header", "decode")
    nd = data[3]
    shape = _DIMS[nd].unpack_from(data, 4)
    dt = _DT[dtype]
    body = len(data) - 4 - 4 * nd
    if math.prod(shape) * dt.itemsize != body:
        raise WireError(f"array data has {body} bytes, shape {list(shape)} of {dtype} needs "
                        f"{math.prod(shape) * dt.itemsize}", "decode")
    # copy: writable and owning its memory, not a view on the payload
    arr = np.frombuffer(data, dt, offset=4 + 4 * nd).reshape(shape).copy()
    if dtype == "|b1" and arr.size and arr.view(np.uint8).max() > 1:
        raise WireError("bool array holds bytes other than 0/1", "decode")
    return arr


def decode(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """The message map of ``payload``; arrays come back as numpy arrays.

    ``payload`` may also be a ``zenoh.ZBytes`` (``sample.payload``: it has ``len`` and ``bytes``).

    Never raises anything but WireError (reason ``decode``, ``dtype``): not msgpack, trailing
    bytes, a top level that is not a map with str keys, a bad array extension, too large.
    """
    try:
        if len(payload) > MAX_PAYLOAD:
            raise WireError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}", "decode")
        msg = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True,
                              ext_hook=_ext_hook, use_list=True)
    except WireError:
        raise
    except Exception as exc:  # noqa: BLE001 — garbage must never escape as anything else
        raise WireError(f"not a msgpack payload: {type(exc).__name__}: "
                        f"{str(exc).splitlines()[0][:100] if str(exc) else ''}", "decode") from None
    if not isinstance(msg, dict) or not _STR_TYPE.issuperset(map(type, msg)):
        raise WireError(f"top level is {type(msg).__name__}, not a map with str keys", "decode")
    return msg
