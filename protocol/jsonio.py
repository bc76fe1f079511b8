"""Protobuf messages ↔ the JSON "decoded content" of the test vectors (SPEC.md, "Test vectors").

The form is language neutral: keys are the .proto field names; only fields present on the wire
appear (proto3 scalars at their default are absent); enums are their full .proto value names;
64-bit integers are JSON numbers; a Tensor is ``{"datatype": "DATA_TYPE_FP32", "shape": [...],
"values": [...]}`` with the values flattened in row-major order (floats written with enough digits
to round-trip exactly).
"""

from __future__ import annotations

import base64
from typing import Any

import numpy as np
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import Message as PbMessage

from protocol import idf_pb2 as pb
from protocol.errors import InvalidArgumentError
from protocol.tensors import WIRE_DTYPES

TENSOR = pb.Tensor.DESCRIPTOR.full_name


def _is_repeated(fd: FieldDescriptor) -> bool:
    return bool(fd.is_repeated)


def message_to_json(m: PbMessage) -> dict[str, Any]:
    """The vector JSON of a protobuf message (fields in field-number order)."""
    if m.DESCRIPTOR.full_name == TENSOR:
        return _tensor_to_json(m)  # type: ignore[arg-type]
    out: dict[str, Any] = {}
    for fd, value in m.ListFields():
        out[fd.name] = [_to_json(fd, v) for v in value] if _is_repeated(fd) else _to_json(fd, value)
    return out


def _to_json(fd: FieldDescriptor, v: Any) -> Any:
    if fd.type == FieldDescriptor.TYPE_MESSAGE:
        return message_to_json(v)
    if fd.type == FieldDescriptor.TYPE_ENUM:
        ev = fd.enum_type.values_by_number.get(v)
        return ev.name if ev is not None else int(v)
    if fd.type == FieldDescriptor.TYPE_BYTES:
        return base64.b64encode(v).decode("ascii")
    if fd.type in (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT):
        return float(v)
    return v


def _tensor_to_json(t: pb.Tensor) -> dict[str, Any]:
    dtype = WIRE_DTYPES[t.datatype]
    values = np.frombuffer(t.raw_contents, dtype=dtype).tolist()
    return {"datatype": pb.DataType.Name(t.datatype), "shape": [int(s) for s in t.shape], "values": values}


def json_to_message(d: dict[str, Any], m: PbMessage) -> PbMessage:
    """Fill ``m`` from vector JSON (the inverse of :func:`message_to_json`); returns ``m``."""
    if m.DESCRIPTOR.full_name == TENSOR:
        t: pb.Tensor = m  # type: ignore[assignment]
        t.datatype = pb.DataType.Value(d["datatype"])
        t.shape[:] = d["shape"]
        t.raw_contents = np.asarray(d["values"], dtype=WIRE_DTYPES[t.datatype]).tobytes()
        return m
    fields = m.DESCRIPTOR.fields_by_name
    for name, value in d.items():
        fd = fields.get(name)
        if fd is None:
            raise InvalidArgumentError(f"{m.DESCRIPTOR.full_name}: unknown field {name!r}; expected one of {', '.join(fields)}")
        if fd.type == FieldDescriptor.TYPE_MESSAGE:
            if _is_repeated(fd):
                for v in value:
                    json_to_message(v, getattr(m, name).add())
            else:
                sub = getattr(m, name)
                sub.SetInParent()
                json_to_message(value, sub)
        elif _is_repeated(fd):
            getattr(m, name).extend(_from_json(fd, v) for v in value)
        else:
            setattr(m, name, _from_json(fd, value))
    return m


def _from_json(fd: FieldDescriptor, v: Any) -> Any:
    if fd.type == FieldDescriptor.TYPE_ENUM:
        return fd.enum_type.values_by_name[v].number if isinstance(v, str) else int(v)
    if fd.type == FieldDescriptor.TYPE_BYTES:
        return base64.b64decode(v)
    return v
