"""numpy arrays ↔ ``idf.v1.Tensor`` (KServe v2 style: datatype, shape, raw little-endian bytes).

Decoding checks the datatype against the field's allowed kinds, the rank, and that the byte count
equals prod(shape) × itemsize exactly, so bytes are never reinterpreted under another dtype or
shape. Values come back as native-endian copies (writable, not views into the payload).
"""

from __future__ import annotations

import math

import numpy as np

from protocol import idf_pb2 as pb
from protocol.errors import InvalidArgumentError, NonFiniteError

# wire datatype -> little-endian numpy dtype
WIRE_DTYPES: dict[int, np.dtype] = {
    pb.DATA_TYPE_FP32: np.dtype("<f4"),
    pb.DATA_TYPE_FP64: np.dtype("<f8"),
    pb.DATA_TYPE_INT32: np.dtype("<i4"),
    pb.DATA_TYPE_INT64: np.dtype("<i8"),
}
# numpy dtype of either byte order -> wire datatype
_BY_NUMPY = {d: code for code, dt in WIRE_DTYPES.items() for d in (dt, dt.newbyteorder(">"))}
FLOAT = (pb.DATA_TYPE_FP32, pb.DATA_TYPE_FP64)
INT = (pb.DATA_TYPE_INT32, pb.DATA_TYPE_INT64)


def datatype_name(code: int) -> str:
    """``FP32`` for DATA_TYPE_FP32, ``<unknown 17>`` for a value this schema lacks."""
    try:
        return pb.DataType.Name(code).removeprefix("DATA_TYPE_")
    except ValueError:
        return f"<unknown {code}>"


def _wire(arr: np.ndarray) -> tuple[int, np.ndarray]:
    """(wire datatype, ``arr`` in its little-endian dtype; no copy when it already is)."""
    if type(arr) is not np.ndarray:
        arr = np.asarray(arr)
    code = _BY_NUMPY.get(arr.dtype)
    if code is None:
        raise InvalidArgumentError(
            f"tensor: dtype {arr.dtype} has no wire datatype; expected float32, float64, int32 or int64"
        )
    wire = WIRE_DTYPES[code]
    return code, (arr if arr.dtype == wire else arr.astype(wire))


def to_tensor(arr: np.ndarray, out: pb.Tensor | None = None) -> pb.Tensor:
    """Encode a float32/float64/int32/int64 array (any byte order, any memory layout) as a Tensor."""
    code, arr = _wire(arr)
    t = pb.Tensor() if out is None else out
    t.datatype = code
    t.shape[:] = arr.shape
    t.raw_contents = arr.tobytes()  # tobytes: C order
    return t


def _varint(n: int) -> bytes:
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def tensor_field_parts(field_number: int, arr: np.ndarray) -> list:
    """The wire bytes of ``arr`` as the Tensor-typed field ``field_number`` (< 16) of an enclosing
    message, as parts to join: exactly what protobuf's deterministic serialization writes for
    :func:`to_tensor` (tag, length, datatype, packed shape, raw_contents), but the values are not
    copied through a protobuf arena and a serialized string — the part is a view of ``arr`` (or of
    its little-endian C-order copy), so joining the parts is the only copy of the values."""
    code, a = _wire(arr)
    a = np.ascontiguousarray(a)
    meta = pb.Tensor()
    meta.datatype = code
    meta.shape[:] = a.shape
    head = meta.SerializeToString(deterministic=True)
    n = a.nbytes
    raw_head = (b"\x1a" + _varint(n)) if n else b""  # field 3 (raw_contents), length-delimited
    body = len(head) + len(raw_head) + n
    return [bytes(((field_number << 3) | 2,)) + _varint(body) + head + raw_head, memoryview(a).cast("B") if n else b""]


def from_tensor(
    t: pb.Tensor, name: str, allowed: tuple[int, ...], ndim: int | tuple[int, ...], *, finite: bool = True
) -> np.ndarray:
    """Decode ``t`` for field ``name``; its datatype must be in ``allowed`` and its rank ``ndim`` (or one of).

    Float values must be finite (:class:`NonFiniteError`; ``finite=False`` leaves that check to the
    caller); other mismatches raise :class:`InvalidArgumentError` naming the field, what came and
    what was expected.
    """
    code = t.datatype
    if code not in allowed:
        want = " | ".join(datatype_name(a) for a in allowed)
        raise InvalidArgumentError(f"{name}: datatype {datatype_name(code)}, expected {want}")
    ranks = (ndim,) if isinstance(ndim, int) else ndim
    rank = len(t.shape)  # before copying the dimensions: a 16 MiB payload may hold millions of them
    if rank not in ranks:
        want = " or ".join(map(str, ranks))
        dims = list(t.shape[:8]) + (["..."] if rank > 8 else [])
        raise InvalidArgumentError(f"{name}: shape {dims} has rank {rank}, expected rank {want}")
    shape = tuple(t.shape[:])  # (a slice of a repeated field is a list: cheaper than iterating it)
    dtype = WIRE_DTYPES[code]
    raw = t.raw_contents  # each attribute read copies out of the protobuf arena: read once
    want_bytes = math.prod(shape) * dtype.itemsize
    if len(raw) != want_bytes:
        raise InvalidArgumentError(
            f"{name}: raw_contents has {len(raw)} bytes, expected {want_bytes} "
            f"for shape {list(shape)} {datatype_name(code)}"
        )
    try:  # one copy, into a writable buffer
        arr = np.ndarray(shape, dtype, bytearray(raw))
    except (TypeError, ValueError) as exc:  # e.g. shape (0, 2**63): no bytes, but more dimensions than numpy allows
        raise InvalidArgumentError(f"{name}: shape {list(shape)} is not representable ({exc})") from None
    if not dtype.isnative:  # a big-endian host
        arr = arr.astype(dtype.newbyteorder("="))
    if finite and code in FLOAT:
        check_finite(arr, name)
    return arr


def all_finite(arr: np.ndarray) -> bool:
    """Whether every value of the float array ``arr`` is finite."""
    if arr.size <= 32:  # a query's q, a reply's distances: summing Python floats beats two numpy calls
        if math.isfinite(sum(arr.ravel().tolist())):  # NaN and ±inf propagate; an overflow (float64
            return True                               # values ~1e307) falls through to the exact test
    return bool(np.logical_and.reduce(np.isfinite(arr), None))


def check_finite(arr: np.ndarray, name: str) -> None:
    """Raise :class:`NonFiniteError` naming the first NaN/inf of the float array ``arr``."""
    if not all_finite(arr):
        idx = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise NonFiniteError(f"{name}: expected finite values, got {arr[tuple(idx)]} at index {idx}")
