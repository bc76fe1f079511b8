"""Fuzz the decoders: whatever the bytes, decoding returns a valid message or raises a typed
ProtocolError with a code — never another exception, never a silent reinterpretation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from protocol import idf_pb2 as pb
from protocol import make_vectors
from protocol.codec import CODECS, decode, encode, to_protobuf
from protocol.errors import ErrorCode, ProtocolError
from protocol.messages import DistanceQuery, JointState, QueryMode
from protocol.tensors import WIRE_DTYPES

TYPES = list(CODECS)
VALID = [encode(m) for _, m in make_vectors.valid_messages().values()]
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _decode_typed(data: bytes, cls: type):
    """Decode; only a ProtocolError with a real code may escape."""
    try:
        return decode(data, cls)
    except ProtocolError as exc:
        assert exc.code in ErrorCode and exc.code is not ErrorCode.OK
        assert exc.message
        return None


@FUZZ
@given(st.binary(max_size=512), st.sampled_from(TYPES))
def test_random_bytes(data, cls):
    _decode_typed(data, cls)


@st.composite
def mutated(draw):
    data = bytearray(draw(st.sampled_from(VALID)))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "truncate", "insert", "delete", "splice"]))
        i = draw(st.integers(0, max(0, len(data) - 1)))
        if op == "flip" and data:
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "truncate":
            data = data[:i]
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete" and data:
            del data[i : i + draw(st.integers(1, 8))]
        elif op == "splice":
            other = draw(st.sampled_from(VALID))
            j = draw(st.integers(0, len(other)))
            data = data[:i] + other[j:]
    return bytes(data)


@FUZZ
@given(mutated(), st.sampled_from(TYPES))
def test_mutated_valid_payloads(data, cls):
    msg = _decode_typed(data, cls)
    if msg is not None:  # whatever survived is a valid message that re-encodes and decodes equal
        assert decode(encode(msg), cls) == msg


@FUZZ
@given(st.sampled_from(VALID), st.integers(0, 10_000))
def test_every_truncation_is_rejected(data, cut):
    assume(cut < len(data))
    for cls in TYPES:
        with pytest.raises(ProtocolError):
            decode(data[:cut], cls)


@st.composite
def bad_tensors(draw):
    """A Tensor with a random datatype value, shape and byte count, possibly holding NaN/inf."""
    t = pb.Tensor()
    t.datatype = draw(st.sampled_from([0, 1, 2, 3, 4, 5, 99]))
    t.shape[:] = draw(st.lists(st.integers(0, 9), max_size=4))
    n = int(np.prod(t.shape)) if t.shape else 1
    itemsize = WIRE_DTYPES[t.datatype].itemsize if t.datatype in WIRE_DTYPES else 4
    nbytes = n * itemsize + draw(st.sampled_from([0, 0, 0, -1, 1, itemsize, -itemsize]))
    if t.datatype in (pb.DATA_TYPE_FP32, pb.DATA_TYPE_FP64) and nbytes == n * itemsize and n:
        vals = draw(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=8 * itemsize), min_size=n, max_size=n))
        t.raw_contents = np.array(vals, WIRE_DTYPES[t.datatype]).tobytes()
    else:
        t.raw_contents = draw(st.binary(min_size=max(0, nbytes), max_size=max(0, nbytes)))
    return t


QUERY_TENSORS = ["q", "points", "radii"]


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(QUERY_TENSORS), bad_tensors()), min_size=1, max_size=3),
       st.sampled_from([0, 1, 2, 3, 7]), st.booleans(), st.lists(st.integers(0, 12), max_size=4))
def test_query_with_bad_tensors(replacements, mode, gradients, links):
    m = to_protobuf(make_vectors.valid_messages()["distance_query_min"][1])
    for field, tensor in replacements:
        getattr(m, field).CopyFrom(tensor)
    m.mode, m.gradients = mode, gradients
    m.links[:] = links
    msg = _decode_typed(m.SerializeToString(), DistanceQuery)
    if msg is not None:  # accepted only if it is exactly what the bytes say
        assert msg.q.shape == tuple(m.q.shape) and msg.q.dtype == WIRE_DTYPES[m.q.datatype].newbyteorder("=")
        assert np.array_equal(msg.q.tobytes(), np.frombuffer(m.q.raw_contents, WIRE_DTYPES[m.q.datatype]).tobytes())
        assert np.isfinite(msg.q).all() and np.isfinite(msg.points).all()
        assert msg.mode in QueryMode and msg.q.shape[1] == 7 and msg.points.shape[1] == 3


@FUZZ
@given(st.sampled_from(["positions", "velocities"]), bad_tensors())
def test_state_with_bad_tensors(field, tensor):
    m = to_protobuf(make_vectors.valid_messages()["joint_state"][1])
    getattr(m, field).CopyFrom(tensor)
    msg = _decode_typed(m.SerializeToString(), JointState)
    if msg is not None:
        assert msg.positions.shape == msg.velocities.shape == (7,)


@FUZZ
@given(st.sampled_from(VALID), st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1))
def test_any_version(data, major, minor):
    for cls in TYPES:
        p = CODECS[cls].pb_class()
        try:
            p.ParseFromString(data)
        except Exception:  # noqa: BLE001 - another message type's bytes
            continue
        p.version.major, p.version.minor = major, minor
        try:
            decode(p.SerializeToString(), cls)
        except ProtocolError as exc:
            if major != 1:
                assert exc.code is ErrorCode.UNSUPPORTED_VERSION
        else:
            assert major == 1
