"""Fuzz the decoders: whatever the bytes, decoding returns a valid message or raises a typed
ProtocolError with a code — never another exception, never a silent reinterpretation."""

from __future__ import annotations

from collections import Counter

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


@st.composite
def good_tensor(draw, shape: tuple[int, ...], nonnegative: bool = False):
    """A well-formed FP32/FP64 Tensor of ``shape`` with finite values (≥ 0 if ``nonnegative``)."""
    t = pb.Tensor()
    t.datatype = draw(st.sampled_from([pb.DATA_TYPE_FP32, pb.DATA_TYPE_FP64]))
    dtype = WIRE_DTYPES[t.datatype]
    n = int(np.prod(shape))
    vals = draw(st.lists(st.floats(min_value=0.0 if nonnegative else None, allow_nan=False, allow_infinity=False,
                                   width=8 * dtype.itemsize), min_size=n, max_size=n))
    t.shape[:] = shape
    t.raw_contents = np.array(vals, dtype).tobytes()
    return t


def _assert_decoded_as_sent(arr: np.ndarray, t: pb.Tensor) -> None:
    """``arr`` holds exactly the values of ``t``'s bytes: shape, dtype and every byte."""
    sent = np.frombuffer(t.raw_contents, WIRE_DTYPES[t.datatype]).reshape(tuple(t.shape))
    sent = sent.astype(sent.dtype.newbyteorder("="))
    assert arr.shape == sent.shape and arr.dtype == sent.dtype
    assert arr.tobytes() == sent.tobytes()


QUERY_TENSORS = ["q", "points", "radii"]
WIRE_MODES = {pb.QUERY_MODE_PAIRS: QueryMode.PAIRS, pb.QUERY_MODE_GRID: QueryMode.GRID,
              pb.QUERY_MODE_MIN: QueryMode.MIN}
ACCEPTED: Counter = Counter()  # decoded messages per fuzz test (a test asserts it saw acceptances)


@st.composite
def query_case(draw):
    """(tensor replacements — None clears the field —, mode, gradients, links, well-formed): half
    the cases are a well-formed query (consistent (B, 7) / (P, 3) / (P,) FP32 or FP64 tensors, a
    valid mode and unique links of the 9), which the decoder must accept; the rest mix bad tensors
    with any mode and links."""
    if draw(st.booleans()):
        b, mode = draw(st.integers(1, 4)), draw(st.sampled_from(list(WIRE_MODES)))
        p = b if mode == pb.QUERY_MODE_PAIRS else draw(st.integers(1, 5))
        replacements = [("q", draw(good_tensor((b, 7)))), ("points", draw(good_tensor((p, 3)))),
                        ("radii", draw(st.none() | good_tensor((p,), nonnegative=True)))]
        return replacements, mode, draw(st.booleans()), draw(st.lists(st.integers(0, 8), unique=True, max_size=4)), True
    return (draw(st.lists(st.tuples(st.sampled_from(QUERY_TENSORS), bad_tensors()), min_size=1, max_size=3)),
            draw(st.sampled_from([0, 1, 2, 3, 7])), draw(st.booleans()), draw(st.lists(st.integers(0, 12), max_size=4)),
            False)


@FUZZ
@given(query_case())
def _fuzz_query_tensors(case):
    replacements, mode, gradients, links, well_formed = case
    m = to_protobuf(make_vectors.valid_messages()["distance_query_min"][1])
    for field, tensor in replacements:
        if tensor is None:
            m.ClearField(field)
        else:
            getattr(m, field).CopyFrom(tensor)
    m.mode, m.gradients = mode, gradients
    m.links[:] = links
    msg = _decode_typed(m.SerializeToString(), DistanceQuery)
    assert msg is not None or not well_formed, "a well-formed query was rejected"
    if msg is not None:  # accepted only if it is exactly what the bytes say
        ACCEPTED["query"] += 1
        _assert_decoded_as_sent(msg.q, m.q)
        _assert_decoded_as_sent(msg.points, m.points)
        if m.HasField("radii"):
            _assert_decoded_as_sent(msg.radii, m.radii)
        else:
            assert msg.radii is None
        assert np.isfinite(msg.q).all() and np.isfinite(msg.points).all()
        assert msg.q.shape[1] == 7 and msg.points.shape[1] == 3
        assert msg.mode is WIRE_MODES[m.mode] and msg.links == tuple(m.links) and msg.gradients is m.gradients
        assert msg.request_id == m.request_id and msg.omit_argmin is m.omit_argmin


def test_query_with_bad_tensors():
    ACCEPTED.clear()
    _fuzz_query_tensors()
    assert ACCEPTED["query"] >= FUZZ.max_examples // 10, ACCEPTED  # ~1/3 of the cases are well-formed


@st.composite
def state_case(draw):
    """(field, tensor, well-formed): half a well-formed (7,) FP32/FP64 tensor, half a bad one."""
    field = draw(st.sampled_from(["positions", "velocities"]))
    if draw(st.booleans()):
        return field, draw(good_tensor((7,))), True
    return field, draw(bad_tensors()), False


@FUZZ
@given(state_case())
def _fuzz_state_tensors(case):
    field, tensor, well_formed = case
    base = make_vectors.valid_messages()["joint_state"][1]
    m = to_protobuf(base)
    getattr(m, field).CopyFrom(tensor)
    msg = _decode_typed(m.SerializeToString(), JointState)
    assert msg is not None or not well_formed, "a well-formed state was rejected"
    if msg is not None:  # the replaced field is exactly its bytes, the other one untouched
        ACCEPTED["state"] += 1
        assert msg.positions.shape == msg.velocities.shape == (7,)
        _assert_decoded_as_sent(getattr(msg, field), tensor)
        other = "velocities" if field == "positions" else "positions"
        _assert_decoded_as_sent(getattr(msg, other), getattr(m, other))
        np.testing.assert_array_equal(getattr(msg, other), getattr(base, other))
        assert (msg.stamp_ns, msg.sequence) == (base.stamp_ns, base.sequence)


def test_state_with_bad_tensors():
    ACCEPTED.clear()
    _fuzz_state_tensors()
    assert ACCEPTED["state"] >= FUZZ.max_examples // 10, ACCEPTED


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
