"""numpy arrays ↔ ``idf.v1.Tensor`` (KServe v2 style: datatype, shape, raw little-endian bytes).

Decoding checks the datatype against the field's allowed kinds, the rank, and that the byte count
equals prod(shape) × itemsize exactly, so bytes are never reinterpreted under another dtype or
shape. Values come back as native-endian copies (writable, not views into the payload).
"""

from __future__ import annotations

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
_BY_NUMPY = {dt.newbyteorder("="): code for code, dt in WIRE_DTYPES.items()}
FLOAT = (pb.DATA_TYPE_FP32, pb.DATA_TYPE_FP64)
INT = (pb.DATA_TYPE_INT32, pb.DATA_TYPE_INT64)


def datatype_name(code: int) -> str:
    """``FP32`` for DATA_TYPE_FP32, ``<unknown 17>`` for a value this schema lacks."""
    try:
        return pb.DataType.Name(code).removeprefix("DATA_TYPE_")
    except ValueError:
        return f"<unknown {code}>"


def to_tensor(arr: np.ndarray, out: pb.Tensor | None = None) -> pb.Tensor:
    """Encode a float32/float64/int32/int64 array (any byte order) as a Tensor."""
    arr = np.asarray(arr)
    code = _BY_NUMPY.get(arr.dtype.newbyteorder("="))
    if code is None:
        raise InvalidArgumentError(
            f"tensor: dtype {arr.dtype} has no wire datatype; expected float32, float64, int32 or int64"
        )
    t = pb.Tensor() if out is None else out
    t.datatype = code
    t.shape[:] = list(arr.shape)
    t.raw_contents = np.ascontiguousarray(arr, dtype=WIRE_DTYPES[code]).tobytes()
    return t


def from_tensor(t: pb.Tensor, name: str, allowed: tuple[int, ...], ndim: int | tuple[int, ...]) -> np.ndarray:
    """Decode ``t`` for field ``name``; its datatype must be in ``allowed`` and its rank ``ndim`` (or one of).

    Float values must be finite (:class:`NonFiniteError`); other mismatches raise
    :class:`InvalidArgumentError` naming the field, what came and what was expected.
    """
    if t.datatype not in allowed:
        want = " | ".join(datatype_name(a) for a in allowed)
        raise InvalidArgumentError(f"{name}: datatype {datatype_name(t.datatype)}, expected {want}")
    shape = tuple(int(s) for s in t.shape)
    ranks = (ndim,) if isinstance(ndim, int) else ndim
    if len(shape) not in ranks:
        want = " or ".join(map(str, ranks))
        raise InvalidArgumentError(f"{name}: shape {list(shape)} has rank {len(shape)}, expected rank {want}")
    dtype = WIRE_DTYPES[t.datatype]
    count = 1
    for s in shape:
        count *= s
    want_bytes = count * dtype.itemsize
    raw = t.raw_contents  # each attribute read copies out of the protobuf arena: read once
    if len(raw) != want_bytes:
        raise InvalidArgumentError(
            f"{name}: raw_contents has {len(raw)} bytes, expected {want_bytes} "
            f"for shape {list(shape)} {datatype_name(t.datatype)}"
        )
    arr = np.frombuffer(raw, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="))
    if arr.dtype.kind == "f":
        check_finite(arr, name)
    return arr


def check_finite(arr: np.ndarray, name: str) -> None:
    """Raise :class:`NonFiniteError` naming the first NaN/inf of ``arr``."""
    finite = np.isfinite(arr)
    if not finite.all():
        idx = np.argwhere(~finite)[0].tolist()
        raise NonFiniteError(f"{name}: expected finite values, got {arr[tuple(idx)]} at index {idx}")
