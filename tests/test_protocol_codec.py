"""Protocol without a network: generated code, vectors, round trips, validation, keys, config."""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from idf.errors import IdfError, ValidationError
from protocol import generate, make_vectors
from protocol import idf_pb2 as pb
from protocol.convert import estimate_reply_bytes
from protocol.codec import CODECS, PROTOCOL_VERSION, decode, decode_query, decode_reply, encode, encode_error, encode_reply, parse, to_protobuf
from protocol.errors import ErrorCode, InvalidArgumentError, NonFiniteError, ProtocolError, RequestTimeoutError, TooLargeError, error_for
from protocol.jsonio import json_to_message, message_to_json
from protocol.keys import Keys
from protocol.limits import Limits
from protocol.messages import (
    DistanceQuery,
    EpisodeMetrics,
    Goal,
    JointCommand,
    JointState,
    LoadScenario,
    ObstacleSet,
    QueryMode,
    Reset,
    SimControlRequest,
    Spheres,
)
from protocol.zenoh_config import DEFAULT_RENDEZVOUS, RENDEZVOUS_ENV, ZenohOptions, add_zenoh_args, zenoh_config
from idf.errors import ConfigError

VECTORS = Path(make_vectors.__file__).parent / "vectors"
BY_PB_NAME = {c.pb_class.DESCRIPTOR.full_name: cls for cls, c in CODECS.items()}


# ---------------------------------------------------------------- generated code and vectors


def test_generated_code_is_up_to_date():
    assert generate.stale_outputs() == [], "run `make proto`"


def test_vector_files_are_up_to_date():
    rendered = make_vectors.render()
    on_disk = {str(p.relative_to(VECTORS)) for p in VECTORS.rglob("*") if p.is_file()}
    assert on_disk == set(rendered), "run `python -m protocol.make_vectors`"
    stale = [n for n, b in rendered.items() if (VECTORS / n).read_bytes() != b]
    assert stale == []


def test_every_top_level_message_has_a_vector():
    names = {json.loads(p.read_text())["message"] for p in VECTORS.glob("*.json")}
    assert names == set(BY_PB_NAME)


@pytest.mark.parametrize("name", sorted(p.stem for p in VECTORS.glob("*.json")))
def test_valid_vector_both_ways(name):
    doc = json.loads((VECTORS / f"{name}.json").read_text())
    data = (VECTORS / f"{name}.bin").read_bytes()
    cls = BY_PB_NAME[doc["message"]]
    assert doc["protocol_version"] == list(PROTOCOL_VERSION)
    # decode(bin) == json, through the validating decoder and at the protobuf level
    msg = decode(data, cls)
    assert message_to_json(to_protobuf(msg)) == doc["content"]
    assert message_to_json(parse(data, cls)) == doc["content"]
    # encode(json) == bin, through protobuf and through the dataclass
    pb_msg = json_to_message(doc["content"], CODECS[cls].pb_class())
    assert pb_msg.SerializeToString(deterministic=True) == data
    assert encode(msg) == data
    assert msg == make_vectors.valid_messages()[name][1]


# What each invalid vector's error message must start with (the field at fault, or the message
# type for whole-message errors): a vector rejected for another reason than the one it was built
# for, with the right code, fails here (the code alone is shared by many)
INVALID_BLAME = {
    "cancel_client_zero": "client_id: expected an integer in [1,", "cancel_no_ids": "request_ids: expected 1 to 1024",
    "cancel_too_many_ids": "request_ids: 1025 ids",
    "command_mode_unspecified": "mode:", "command_nan": "values:", "goal_quaternion_not_unit": "quaternion_xyzw:",
    "goal_unknown_frame": "frame:", "query_datatype_unknown": "q: datatype <unknown 99>",
    "query_duplicate_links": "links: expected unique", "query_empty": "DistanceQuery: no version",
    "query_negative_timeout": "timeout_s: expected a value >= 0", "query_nan_timeout": "timeout_s: expected a finite",
    "query_timeout_over_a_day": "timeout_s: expected at most 86400 s",
    "query_fp32_bytes_labelled_fp64": "q: raw_contents has 56 bytes", "query_garbage": "DistanceQuery: payload",
    "query_inf_radius": "radii: expected finite", "query_int_q": "q: datatype INT32",
    "query_link_out_of_range": "links: index 9", "query_mode_unknown": "mode: unknown",
    "query_mode_unspecified": "mode: required", "query_nan": "q: expected finite", "query_negative_radius": "radii: expected values >= 0",
    "query_no_points": "points: required", "query_no_version": "DistanceQuery: no version",
    "query_pairs_mismatch": "mode 'pairs':", "query_points_rank_3": "points: shape [1, 3, 3]",
    "query_radii_count": "radii: expected shape", "query_reply_too_large": "reply: estimated",
    "query_shape_6dof": "q: 6 joints", "query_truncated_before_version": "DistanceQuery: no version",
    "query_truncated_middle": "DistanceQuery: payload", "query_version_0": "DistanceQuery: protocol version 0.",
    "query_version_2": "DistanceQuery: protocol version 2.", "sim_control_no_action": "action: required",
    "sim_control_step_zero": "step.periods:", "state_dof_6": "positions: 6 joints",
    "state_velocity_shape": "velocities: expected shape",
}


@pytest.mark.parametrize("name", sorted(p.stem for p in (VECTORS / "invalid").glob("*.json")))
def test_invalid_vector_is_rejected_with_its_code(name):
    doc = json.loads((VECTORS / "invalid" / f"{name}.json").read_text())
    data = (VECTORS / "invalid" / f"{name}.bin").read_bytes()
    ctx = doc["context"]
    with pytest.raises(ProtocolError) as info:
        decode(data, BY_PB_NAME[doc["message"]], dof=ctx["dof"], n_links=ctx["n_links"])
    assert info.value.code.wire_name == doc["expected_error"], info.value
    assert info.value.message.startswith(INVALID_BLAME[name]), info.value.message


def test_every_invalid_vector_says_what_it_blames():
    assert set(INVALID_BLAME) == {p.stem for p in (VECTORS / "invalid").glob("*.json")}


def test_version_is_the_last_field_on_the_wire():
    for _, msg in make_vectors.valid_messages().values():
        tail = to_protobuf(msg).version.SerializeToString()
        assert encode(msg).endswith(b"\xfa\x7f" + bytes([len(tail)]) + tail)


def test_minor_version_is_accepted_and_unknown_fields_ignored():
    m = to_protobuf(make_vectors.valid_messages()["joint_state"][1])
    m.version.minor = 7
    data = m.SerializeToString() + b"\xa0\x06\x05"  # field 100 varint 5: a later minor's field
    assert decode(data, JointState).sequence == 42


# ---------------------------------------------------------------- round trips


def _round_trip(msg, **ctx):
    out = decode(encode(msg), type(msg), **ctx)
    assert out == msg
    assert encode(out) == encode(msg)
    return out


floats = st.floats(-10, 10, allow_nan=False, width=32)


@st.composite
def queries(draw):
    mode = draw(st.sampled_from(list(QueryMode)))
    b = draw(st.integers(1, 6))
    p = b if mode is QueryMode.PAIRS else draw(st.integers(1, 6))
    dtype = draw(st.sampled_from([np.float32, np.float64]))
    arr = lambda shape: np.array(draw(st.lists(floats, min_size=int(np.prod(shape)), max_size=int(np.prod(shape)))), dtype).reshape(shape)  # noqa: E731
    radii = np.abs(arr((p,))) if draw(st.booleans()) else None
    links = tuple(draw(st.lists(st.integers(0, 8), unique=True, max_size=9)))
    return DistanceQuery(q=arr((b, 7)), points=arr((p, 3)), mode=mode, radii=radii, gradients=draw(st.booleans()),
                         links=links, request_id=draw(st.integers(0, 2**64 - 1)))


@settings(max_examples=60, deadline=None)
@given(queries())
def test_query_round_trip(query):
    out = _round_trip(query)
    assert out.q.dtype == query.q.dtype and out.mode is query.mode


@settings(max_examples=40, deadline=None)
@given(queries(), st.integers(1, 9))
def test_reply_round_trip_matches_query(query, k_model):
    k = len(query.links) or k_model
    shape = query.distances_shape(k)
    rng = np.random.default_rng(query.request_id % 1000)
    d = rng.normal(size=shape).astype(np.float32)
    g = rng.normal(size=(*shape, 7)).astype(np.float32) if query.gradients else None
    a = rng.integers(0, query.n_points, size=shape).astype(np.int32) if query.mode is QueryMode.MIN else None
    data = encode_reply(query, d, g, a, compute_time_s=1e-4, model_id="m", n_links=None if query.links else k)
    reply = decode_reply(data, query)
    np.testing.assert_array_equal(reply.distances, d)
    assert reply.request_id == query.request_id and reply.model_id == "m"
    if g is not None:
        np.testing.assert_array_equal(reply.gradients, g)
    if a is not None:
        np.testing.assert_array_equal(reply.argmin, a)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 64), st.integers(0, 2**63 - 1), st.integers(0, 2**64 - 1), st.sampled_from(["velocity", "acceleration"]))
def test_state_and_command_round_trip(dof, stamp, seq, mode):
    q = np.linspace(-1, 1, dof)
    _round_trip(JointState(positions=q, velocities=-q, stamp_ns=stamp, sequence=seq), dof=dof)
    _round_trip(JointCommand(values=q.astype(np.float32), mode=mode, stamp_ns=stamp, sequence=seq, state_sequence=seq), dof=dof)


def test_every_vector_message_round_trips():
    for _, msg in make_vectors.valid_messages().values():
        _round_trip(msg)


def test_obstacles_goal_metrics_round_trip_edge_cases():
    _round_trip(ObstacleSet())
    _round_trip(ObstacleSet(spheres=Spheres(centers=np.zeros((0, 3)), radii=np.zeros(0))))
    _round_trip(Goal(position=[0.1, 0.2, 0.3], position_only=True))
    _round_trip(EpisodeMetrics(min_clearance_m=0.0, reached=True, time_to_goal_s=0.0))  # present zeros stay present
    _round_trip(EpisodeMetrics(reached=True, time_to_goal_s=0.0, at_goal_since_s=0.0))
    _round_trip(EpisodeMetrics(self_collision_count=3, min_self_clearance_m=0.0))  # 0: meshes in contact
    _round_trip(EpisodeMetrics(min_self_clearance_m=0.125))
    _round_trip(EpisodeMetrics(min_clearance_m=-0.01))
    _round_trip(SimControlRequest(action=LoadScenario(text="")))
    _round_trip(SimControlRequest(action=Reset(positions=np.zeros(7))))


def test_error_reply_round_trip():
    reply = decode_reply(encode_error(ErrorCode.NON_FINITE, "q: NaN at [0, 1]", 99, server_id="s"))
    assert reply.error.code is ErrorCode.NON_FINITE and reply.request_id == 99 and reply.distances is None
    exc = error_for(reply.error.code, reply.error.message, reply.request_id)
    assert isinstance(exc, NonFiniteError) and isinstance(exc, IdfError) and exc.request_id == 99


def test_encoding_is_deterministic_and_canonical():
    q = DistanceQuery(q=np.zeros((2, 7)), points=np.ones((2, 3)), mode="pairs")
    assert encode(q) == encode(DistanceQuery(q=np.zeros((2, 7)), points=np.ones((2, 3)), mode=QueryMode.PAIRS))
    big_endian = DistanceQuery(q=np.zeros((2, 7), ">f8"), points=np.ones((2, 3), ">f8"), mode="pairs")
    assert encode(big_endian) == encode(q)  # always little-endian on the wire


# ---------------------------------------------------------------- validation at construction and decode


@pytest.mark.parametrize(
    "kwargs, code, words",
    [
        (dict(q=np.zeros((2, 7)), points=np.zeros((3, 3)), mode="pairs"), ErrorCode.INVALID_ARGUMENT, "equal counts"),
        (dict(q=np.zeros((2, 7)), points=np.zeros((3, 3)), mode="nearest"), ErrorCode.INVALID_ARGUMENT, "'pairs', 'grid', 'min'"),
        (dict(q=np.zeros((2, 7)), points=np.zeros((3, 2))), ErrorCode.INVALID_ARGUMENT, "points: expected shape"),
        (dict(q=np.zeros((0, 7)), points=np.zeros((3, 3))), ErrorCode.INVALID_ARGUMENT, "B >= 1"),
        (dict(q=np.full((1, 7), np.nan), points=np.zeros((3, 3))), ErrorCode.NON_FINITE, "q: expected finite"),
        (dict(q=np.zeros((1, 7)), points=np.zeros((3, 3)), radii=[0.1, -1, 0]), ErrorCode.INVALID_ARGUMENT, "radii: expected values >= 0"),
        (dict(q=np.zeros((1, 7), bool), points=np.zeros((3, 3))), ErrorCode.INVALID_ARGUMENT, "numeric"),
        (dict(q=np.zeros((1, 7)), points=np.zeros((3, 3)), gradients=1), ErrorCode.INVALID_ARGUMENT, "gradients: expected a bool"),
        (dict(q=np.zeros((1, 7)), points=np.zeros((3, 3)), links=(1, 1)), ErrorCode.INVALID_ARGUMENT, "unique"),
        (dict(q=np.zeros((1, 7)), points=np.zeros((3, 3)), request_id=-1), ErrorCode.INVALID_ARGUMENT, "request_id"),
        (dict(q=np.zeros((3, 7)), points=np.zeros((3, 3)), mode="pairs", omit_argmin=True), ErrorCode.INVALID_ARGUMENT,
         "omit_argmin: only in mode 'min'"),
    ],
)
def test_query_construction_errors_name_the_argument(kwargs, code, words):
    with pytest.raises(InvalidArgumentError) as info:
        DistanceQuery(**kwargs)
    assert info.value.code is code and words in str(info.value)
    assert isinstance(info.value, ValidationError)


def test_limits_are_enforced_at_decode():
    tight = Limits(max_configs=4, max_points=4, max_evaluations=8, max_payload_bytes=10_000)
    ok = DistanceQuery(q=np.zeros((2, 7)), points=np.zeros((4, 3)))
    assert decode_query(encode(ok), limits=tight).evaluations == 8
    for q, p, words in [((5, 7), (1, 3), "5 configurations"), ((1, 7), (5, 3), "5 points"), ((3, 7), (3, 3), "9 evaluations")]:
        with pytest.raises(TooLargeError, match=words):
            decode_query(encode(DistanceQuery(q=np.zeros(q), points=np.zeros(p))), limits=tight)
    with pytest.raises(TooLargeError, match="payload of"):
        decode_query(b"\x00" * 10_001, limits=tight)
    # clouds per ObstacleSet are bounded like spheres, before each is converted
    from protocol import ObstacleSet, PointCloud

    few = ObstacleSet(clouds=tuple(PointCloud(np.zeros((1, 3))) for _ in range(3)))
    assert len(decode(encode(few), ObstacleSet, limits=Limits(max_spheres=3)).clouds) == 3
    with pytest.raises(TooLargeError, match="4 clouds, limit 3"):
        decode(encode(ObstacleSet(clouds=few.clouds + few.clouds[:1])), ObstacleSet, limits=Limits(max_spheres=3))


def test_reply_shape_checks_against_query():
    q = DistanceQuery(q=np.zeros((2, 7)), points=np.zeros((3, 3)), mode="min", gradients=True, links=(0, 4))
    d, g, a = np.zeros((2, 2)), np.zeros((2, 2, 7)), np.zeros((2, 2), np.int32)
    decode_reply(encode_reply(q, d, g, a), q)
    for bad, words in [((np.zeros((2, 3)), g, a), "shape"), ((d, None, a), "gradients: missing"),
                       ((d, g, None), "argmin: missing"), ((d, g, a + 3), "out of range")]:
        with pytest.raises(InvalidArgumentError, match=words):
            encode_reply(q, *bad)
    lean = dataclasses.replace(q, omit_argmin=True)  # the reply must then leave argmin out
    back = decode_query(encode(lean))
    assert back.omit_argmin and not back.wants_argmin and q.wants_argmin
    assert decode_reply(encode_reply(lean, d, g, None), lean).argmin is None
    sent = encode_reply(lean, d, g, a)  # a handler that computed it anyway: left out of the reply
    assert decode_reply(sent, lean).argmin is None
    with pytest.raises(InvalidArgumentError, match="argmin: missing"):
        decode_reply(sent, q)
    old_server = encode_reply(q, d, g, a)  # a 1.0 server ignores omit_argmin: the client drops argmin
    assert decode_reply(old_server, lean).argmin is None
    assert estimate_reply_bytes(lean, 9) < estimate_reply_bytes(q, 9)


def test_misc_message_validation():
    with pytest.raises(InvalidArgumentError, match="velocities"):
        JointState(positions=np.zeros(7), velocities=np.zeros(6))
    with pytest.raises(InvalidArgumentError, match="norm"):
        Goal(position=np.zeros(3), quaternion_xyzw=[0, 0, 0, 0.5])
    with pytest.raises(InvalidArgumentError, match="'base'"):
        ObstacleSet(frame="world")
    with pytest.raises(InvalidArgumentError, match="iff reached"):
        EpisodeMetrics(reached=True)
    ok = dict(reached=True, time_to_goal_s=1.0, sim_time_s=2.0)
    assert EpisodeMetrics(**ok, at_goal_since_s=1.5).at_goal_since_s == 1.5
    for bad in ({"at_goal_since_s": 0.5}, {"at_goal_since_s": 2.5}, {"at_goal_since_s": float("nan")},
                {"reached": False, "time_to_goal_s": None, "at_goal_since_s": 1.5}):
        with pytest.raises(InvalidArgumentError, match="at_goal_since_s"):
            EpisodeMetrics(**(ok | bad))  # before the first entry, after now, NaN, never reached
    assert EpisodeMetrics(self_collision_count=2, min_self_clearance_m=-0.001).min_self_clearance_m == -0.001
    for bad, field in (({"self_collision_count": -1}, "self_collision_count"),
                       ({"self_collision_count": 2**32}, "self_collision_count"),
                       ({"min_self_clearance_m": float("nan")}, "min_self_clearance_m"),
                       ({"min_self_clearance_m": float("inf")}, "min_self_clearance_m")):
        with pytest.raises(InvalidArgumentError, match=field):
            EpisodeMetrics(**bad)
    with pytest.raises(InvalidArgumentError, match="exactly one"):
        LoadScenario(name="a", text="b")
    with pytest.raises(InvalidArgumentError, match="not a top-level message"):
        encode(Spheres(centers=np.zeros((1, 3)), radii=np.zeros(1)))


def test_error_classes_carry_codes_and_timeout_is_a_timeout():
    for code in ErrorCode:
        if code is ErrorCode.OK:
            continue
        exc = error_for(code, "m", 5)
        assert exc.code is code and isinstance(exc, ProtocolError) and isinstance(exc, IdfError)
    assert isinstance(error_for(ErrorCode.TIMEOUT, "t"), TimeoutError)
    assert isinstance(error_for(ErrorCode.TIMEOUT, "t"), RequestTimeoutError)
    assert error_for(1234, "x").code is ErrorCode.INTERNAL
    assert {c.wire_name for c in ErrorCode} == set(pb.ErrorCode.keys())
    assert all(pb.ErrorCode.Value(c.wire_name) == c.value for c in ErrorCode)


# ---------------------------------------------------------------- keys and zenoh config


def test_key_layout():
    k = Keys("panda", "lab1/idf")
    assert k.distance == "lab1/idf/panda/distance"
    assert k.status("gpu0") == "lab1/idf/panda/status/gpu0" and k.status_all == "lab1/idf/panda/status/*"
    assert k.alive("server", "gpu0") == "lab1/idf/panda/alive/server/gpu0"
    assert k.parse_alive("lab1/idf/panda/alive/sim/s1") == ("sim", "s1")
    assert [k.state, k.command, k.obstacles, k.goal, k.sim_control, k.sim_metrics] == [
        f"lab1/idf/panda/{s}" for s in ("state", "command", "obstacles", "goal", "sim/control", "sim/metrics")]
    for bad in ("pa*nda", "", "a/b", "$x", ".."):
        with pytest.raises(InvalidArgumentError, match="robot"):
            Keys(robot=bad)
    with pytest.raises(InvalidArgumentError, match="namespace"):
        Keys(namespace="idf//x")
    with pytest.raises(InvalidArgumentError, match="role"):
        k.alive("robot", "x")


def _conf(argv, monkeypatch=None):
    parser = add_zenoh_args(argparse.ArgumentParser())
    c = zenoh_config(parser.parse_args(argv))
    return {k: json.loads(c.get_json(k)) for k in ("mode", "listen/endpoints", "connect/endpoints", "scouting/multicast/enabled")}


def test_default_config_is_loopback_only(monkeypatch):
    monkeypatch.delenv(RENDEZVOUS_ENV, raising=False)
    c = _conf([])
    assert c["mode"] == "peer" and c["scouting/multicast/enabled"] is False
    assert c["listen/endpoints"] == [f"{DEFAULT_RENDEZVOUS}#exit_on_failure=false", "tcp/127.0.0.1:0"]
    assert c["connect/endpoints"] == [DEFAULT_RENDEZVOUS]
    assert all("127.0.0.1" in e for e in c["listen/endpoints"])


def test_config_flags(monkeypatch, tmp_path):
    monkeypatch.setenv(RENDEZVOUS_ENV, "tcp/127.0.0.1:17999")
    c = _conf(["--listen", "tcp/0.0.0.0:7448", "--connect", "tcp/10.0.0.2:7447"])
    assert c["listen/endpoints"] == ["tcp/127.0.0.1:17999#exit_on_failure=false", "tcp/0.0.0.0:7448"]
    assert c["connect/endpoints"] == ["tcp/10.0.0.2:7447", "tcp/127.0.0.1:17999"]
    c = _conf(["--mode", "client", "--no-rendezvous", "--connect", "tcp/10.0.0.2:7447"])
    assert c["mode"] == "client" and c["connect/endpoints"] == ["tcp/10.0.0.2:7447"]
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:17998"] } }')
    c = _conf(["--config", str(f)])
    assert c["listen/endpoints"] == ["tcp/127.0.0.1:17998"] and c["connect/endpoints"] == []
    with pytest.raises(ConfigError, match="--config"):
        zenoh_config(ZenohOptions(config_file=str(tmp_path / "missing.json5")))
    with pytest.raises(ConfigError, match="client does not listen"):
        zenoh_config(ZenohOptions(mode="client", listen=("tcp/127.0.0.1:1",)))
    with pytest.raises(ConfigError, match="--mode"):
        ZenohOptions(mode="broker")
    # an IP endpoint needs a host and a port (zenoh takes "tcp/127.0.0.1:abc" for --connect and
    # then silently never reaches it)
    for bad in ("tcp/127.0.0.1:abc", "tcp/127.0.0.1", "tcp/:7447", "udp/10.0.0.1:70000", "nothing"):
        for flag in ("connect", "listen"):
            with pytest.raises(ConfigError, match=f"--{flag}: got '{re.escape(bad)}', expected an endpoint"):
                ZenohOptions(**{flag: (bad,)})
    for good in ("tcp/[::1]:7447", "tcp/0.0.0.0:7448#iface=lo", "tcp/localhost:0", "unixsock-stream//tmp/z.sock"):
        assert ZenohOptions(connect=(good,)).connect == (good,)


def test_fast_answer_encoding_is_byte_identical_to_protobuf():
    """encode_reply writes the tensors' bytes without the protobuf copies; the result must be the
    deterministic protobuf encoding byte for byte: every tensor combination, dtype, empty and
    non-contiguous arrays, large request ids."""
    from protocol.codec import _encode_answer
    from protocol.messages import DistanceReply

    rng = np.random.default_rng(0)
    n = 0
    for B, K, dof in [(0, 9, 7), (1, 9, 7), (1500, 9, 7), (3, 2, 6)]:
        for grads in (False, True):
            for arg in (None, np.int32, np.int64):
                for dt in (np.float32, np.float64):
                    d = np.asfortranarray(rng.normal(size=(B, K)).astype(dt))
                    g = rng.normal(size=(B, K, dof)).astype(dt)[:, :, ::-1] if grads else None
                    a = rng.integers(0, 5, (B, K)).astype(arg) if arg else None
                    r = DistanceReply(distances=d, gradients=g, argmin=a, compute_time_s=1.5e-4, model_id="m-1",
                                      server_id="srv", request_id=2**40 + 7)  # fmt: skip
                    assert _encode_answer(r) == encode(r), (B, K, grads, arg, dt)
                    n += 1
    r = DistanceReply(distances=np.zeros((2, 9), np.float32))  # every scalar field at its default
    assert _encode_answer(r) == encode(r) and n == 48


def test_allocator_tuning_the_protocol_helpers_apply_is_idempotent_on_glibc():
    import platform

    from idf.alloc import tune_allocator

    assert tune_allocator() is tune_allocator()
    if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        assert tune_allocator() is True


# ---------------------------------------------------------------- review: boundary cases


def test_huge_repeated_fields_are_rejected_cheaply_with_short_messages():
    """A 16 MiB payload may hold millions of link indices or tensor dimensions: rejected at once,
    with an error message (and error reply) far below the 1 MiB text limit that receivers apply:
    the count and the rank are checked before any element is looked at (the message says so;
    no timing here: tests assert no speed)."""
    base = to_protobuf(DistanceQuery(q=np.zeros((1, 7), np.float32), points=np.zeros((1, 3), np.float32)))
    many_links, high_rank = pb.DistanceQuery(), pb.DistanceQuery()
    many_links.CopyFrom(base)
    many_links.links[:] = [0] * 2_000_000
    high_rank.CopyFrom(base)
    high_rank.q.shape[:] = [1] * 2_000_000
    for m, blame in ((many_links, "links: 2000000 indices, expected at most the model's 9"),
                     (high_rank, "q: shape [1, 1, 1, 1, 1, 1, 1, 1, '...'] has rank 2000000")):
        with pytest.raises(InvalidArgumentError) as info:
            decode_query(m.SerializeToString())
        assert info.value.message.startswith(blame) and len(info.value.message) < 1000, info.value.message[:200]
    reply = decode_reply(encode_error(ErrorCode.INVALID_ARGUMENT, "x" * (2 << 20), 5))  # any message: sent within the limit
    assert reply.error.code is ErrorCode.INVALID_ARGUMENT and len(reply.error.message.encode()) <= Limits().max_text_bytes


def test_an_admitted_query_has_a_reply_its_client_accepts():
    """max_reply_bytes bounds the whole reply payload: a query is admitted only if its reply,
    envelope included (ids of 256 bytes), decodes under that limit on the client."""
    from protocol.convert import check_query, Context

    lim = Limits(max_reply_bytes=40_000)
    y = np.zeros((1000, 3), np.float32)
    with pytest.raises(TooLargeError, match="reply"):  # 4 B × 10 × 1000 × 1 = the limit exactly: no room for the envelope
        check_query(DistanceQuery(q=np.zeros((10, 7), np.float32), points=y, mode="grid", links=(0,)), Context(limits=lim))
    q = DistanceQuery(q=np.zeros((8, 7), np.float32), points=y, mode="grid", links=(0,), request_id=2**64 - 1)
    check_query(q, Context(limits=lim))
    data = encode_reply(q, np.zeros((8, 1000, 1), np.float32), compute_time_s=1.0, model_id="m" * 256, server_id="s" * 256)
    assert decode_reply(data, q, limits=lim).distances.shape == (8, 1000, 1)


def test_status_limits_left_at_zero_are_the_defaults():
    """proto3: a Limits field at 0 is absent on the wire; a server that sets only some limits is
    still a valid server (its status must not be dropped)."""
    from protocol.messages import ServerStatus

    m = to_protobuf(ServerStatus(server_id="rs", ready=True, dof=7))
    m.ClearField("limits")
    m.limits.max_configs = 100
    st = decode(m.SerializeToString(), ServerStatus)
    assert st.limits == dataclasses.replace(Limits(), max_configs=100)


def test_a_reply_without_links_does_not_answer():
    from protocol.messages import DistanceReply

    q = DistanceQuery(q=np.zeros((2, 7)), points=np.zeros((3, 3)))
    empty = encode(DistanceReply(distances=np.zeros((2, 0), np.float32), argmin=np.zeros((2, 0), np.int32)))
    with pytest.raises(InvalidArgumentError, match="K = 0"):
        decode_reply(empty, q)
