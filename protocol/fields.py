"""Field checks shared by the message dataclasses: each returns the normalized value or raises
:class:`~protocol.errors.InvalidArgumentError` / :class:`~protocol.errors.NonFiniteError` naming
the field, the value and what was expected."""

from __future__ import annotations

import math
from enum import Enum

import numpy as np

from idf import validate
from idf.errors import ValidationError
from protocol.errors import InvalidArgumentError, NonFiniteError
from protocol.tensors import all_finite, check_finite

FRAMES = ("base",)
UINT64_MAX = (1 << 64) - 1
INT64_MAX = (1 << 63) - 1
UINT32_MAX = (1 << 32) - 1
QUAT_NORM_TOL = 1e-3

# Each check first takes a fast path for what decoders and most callers pass (a query crosses the
# checks on both sides, and each Python or numpy call on a small array costs about a
# microsecond): an ndarray already of an accepted dtype, C-contiguous and of the right shape, or a
# plain int/float in range, is returned as is once its values pass; anything else goes to the
# general check, which converts or raises the error naming the field.
_FLOAT_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))
_INDEX_DTYPES = (np.dtype(np.int32), np.dtype(np.int64))


def _as_is(value: object, dtypes: tuple[np.dtype, ...], shape: tuple[int | None, ...]) -> bool:
    """Whether ``value`` is an ndarray that needs no conversion: dtype in ``dtypes``, C order, ``shape``."""
    if type(value) is not np.ndarray or value.dtype not in dtypes or not value.flags.c_contiguous:
        return False
    have = value.shape
    if have == shape:  # an exact pattern (argmin, radii)
        return True
    if len(have) != len(shape):
        return False
    for want, n in zip(shape, have):  # (a loop: a generator in all() costs more than the check)
        if want is not None and want != n:
            return False
    return True


def set_field(obj: object, name: str, value: object) -> None:
    object.__setattr__(obj, name, value)


def enum_value(value: object, cls: type[Enum], name: str) -> Enum:
    try:
        return cls(value)
    except ValueError:
        choices = ", ".join(repr(m.value) for m in cls)
        raise InvalidArgumentError(f"{name}: got {value!r}, expected one of {choices}") from None


def float_array(value: object, name: str, shape: tuple[int | None, ...], nonnegative: bool = False) -> np.ndarray:
    """A finite float32/float64 array of ``shape`` (None = any size); other numbers → float64."""
    if (
        _as_is(value, _FLOAT_DTYPES, shape)
        and all_finite(value)  # type: ignore[arg-type]
        and not (nonnegative and value.size and np.minimum.reduce(value, None) < 0)  # type: ignore[union-attr]
    ):
        return value  # type: ignore[return-value]
    arr = np.asarray(value) if isinstance(value, np.ndarray) else value
    dtype = arr.dtype if isinstance(arr, np.ndarray) and arr.dtype in (np.float32, np.float64) else np.float64
    try:
        out = validate.array(arr, name, shape, dtype, finite=False)
    except ValidationError as exc:
        raise InvalidArgumentError(str(exc)) from None
    check_finite(out, name)
    if nonnegative and (out < 0).any():
        idx = np.argwhere(out < 0)[0].tolist()
        raise InvalidArgumentError(f"{name}: expected values >= 0, got {out[tuple(idx)]} at index {idx}")
    return out


def index_array(value: object, name: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """A non-negative int32/int64 array of ``shape``; other integers → int64."""
    if _as_is(value, _INDEX_DTYPES, shape) and (value.size == 0 or np.minimum.reduce(value, None) >= 0):  # type: ignore[union-attr]
        return value  # type: ignore[return-value]
    arr = np.asarray(value) if isinstance(value, np.ndarray) else value
    if isinstance(arr, np.ndarray) and arr.dtype.kind == "f":
        raise InvalidArgumentError(f"{name}: expected an integer array, got dtype {arr.dtype}")
    dtype = arr.dtype if isinstance(arr, np.ndarray) and arr.dtype in (np.int32, np.int64) else np.int64
    try:
        out = validate.array(arr, name, shape, dtype)
    except (ValidationError, OverflowError) as exc:
        raise InvalidArgumentError(str(exc)) from None
    if (out < 0).any():
        idx = np.argwhere(out < 0)[0].tolist()
        raise InvalidArgumentError(f"{name}: expected indices >= 0, got {out[tuple(idx)]} at index {idx}")
    return out


def check_int(value: object, name: str, lo: int, hi: int) -> int:
    if type(value) is int and lo <= value <= hi:
        return value
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise InvalidArgumentError(f"{name}: expected an integer in [{lo}, {hi}], got {value!r}")
    v = int(value)
    if not lo <= v <= hi:
        raise InvalidArgumentError(f"{name}: expected an integer in [{lo}, {hi}], got {v}")
    return v


def check_float(value: object, name: str, nonnegative: bool = False) -> float:
    if type(value) is float and math.isfinite(value) and not (nonnegative and value < 0):
        return value
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InvalidArgumentError(f"{name}: expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise NonFiniteError(f"{name}: expected a finite number, got {v}")
    if nonnegative and v < 0:
        raise InvalidArgumentError(f"{name}: expected a value >= 0, got {v}")
    return v


def check_bool(value: object, name: str) -> bool:
    if type(value) is bool:
        return value
    if not isinstance(value, (bool, np.bool_)):
        raise InvalidArgumentError(f"{name}: expected a bool, got {value!r}")
    return bool(value)


def check_str(value: object, name: str) -> str:
    if not isinstance(value, str):
        raise InvalidArgumentError(f"{name}: expected a string, got {value!r}")
    return value


def check_frame(value: object, name: str) -> str:
    if value not in FRAMES:
        raise InvalidArgumentError(f"{name}: got {value!r}, expected one of {', '.join(map(repr, FRAMES))}")
    return str(value)


def check_stamp(value: object, name: str) -> int:
    return check_int(value, name, 0, INT64_MAX)


def same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
            and a.shape == b.shape and bool(np.array_equal(a, b))
        )
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return a == b


def as_tuple(value: object, name: str) -> tuple:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise InvalidArgumentError(f"{name}: expected a sequence, got {value!r}")
    return tuple(value)  # type: ignore[arg-type]
