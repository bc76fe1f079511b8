"""Write the test vectors under protocol/vectors/ (``python -m protocol.make_vectors [--check]``).

Valid vectors: ``<name>.bin`` (the encoded message) and ``<name>.json``
(``{"message", "description", "protocol_version", "content"}``, content in the form of
:mod:`protocol.jsonio`). Invalid vectors: ``invalid/<name>.bin`` and ``invalid/<name>.json``
(``{"message", "description", "context", "expected_error"}``): decoding the bytes as ``message``
with ``context`` (dof, n_links, default limits) must fail with ``expected_error``.
Values are literals or simple arithmetic, so the output is identical on every machine.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Callable

import numpy as np

from protocol import idf_pb2 as pb
from protocol.codec import CODECS, PROTOCOL_VERSION, encode, to_protobuf
from protocol.errors import ErrorCode
from protocol.jsonio import message_to_json
from protocol.messages import (
    CancelQuery,
    DistanceQuery,
    DistanceReply,
    EpisodeMetrics,
    ErrorInfo,
    Goal,
    JointCommand,
    JointState,
    LatencyStats,
    LoadScenario,
    Message,
    ObstacleSet,
    PointCloud,
    ReadMetrics,
    Reset,
    ServerStatus,
    SetSeed,
    SimControlReply,
    SimControlRequest,
    Spheres,
    Step,
)

VECTORS_DIR = Path(__file__).resolve().parent / "vectors"
CONTEXT = {"dof": 7, "n_links": 9, "limits": "default"}
LINKS = tuple(f"link{i}" for i in range(8)) + ("hand",)
JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))

Q_HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


def _q(b: int, dtype=np.float32) -> np.ndarray:
    return (Q_HOME[None, :] + 0.125 * np.arange(b)[:, None]).astype(dtype)


def _points(p: int, dtype=np.float32) -> np.ndarray:
    base = np.array([[0.5, 0.0, 0.5], [0.25, -0.25, 0.75], [0.0, 0.5, 0.25], [0.4, 0.4, 0.1]])
    return base[:p].astype(dtype)


def valid_messages() -> dict[str, tuple[str, Message]]:
    """name -> (description, message) for every valid vector."""
    k = len(LINKS)
    d_min = (np.arange(2 * k, dtype=np.float32).reshape(2, k) * 0.015625 - 0.0625)
    g_min = (np.arange(2 * k * 7, dtype=np.float32).reshape(2, k, 7) * 0.0078125 - 0.5)
    arg_min = (np.arange(2 * k, dtype=np.int32).reshape(2, k) % 3)
    state = JointState(positions=Q_HOME, velocities=np.linspace(-0.3, 0.3, 7), stamp_ns=1_700_000_000_123_456_789, sequence=42,
                       obstacles_sequence=40, goal_sequence=3)
    metrics = EpisodeMetrics(scenario="two_spheres", seed=7, sim_time_s=3.5, steps=700, min_clearance_m=0.0425,
                             collision_count=0, reached=True, time_to_goal_s=2.75, stamp_ns=3_500_000_000,
                             at_goal_since_s=3.25, self_collision_count=1, min_self_clearance_m=-0.0015)
    return {
        "distance_query_min": ("MIN mode, 2 configurations (FP32) x 3 spheres, gradients on, request 7, "
                               "the client waits 0.25 s (timeout_s)",
                               DistanceQuery(q=_q(2), points=_points(3), mode="min", radii=np.array([0.05, 0.1, 0.0], np.float32),
                                             gradients=True, request_id=7, timeout_s=0.25)),
        "distance_query_pairs": ("PAIRS mode, FP64, B = P = 2, links 0 and 8 only, no gradients",
                                 DistanceQuery(q=_q(2, np.float64), points=_points(2, np.float64), mode="pairs",
                                               links=(0, 8), request_id=8)),
        "distance_query_grid": ("GRID mode, 2 configurations x 2 points, all links, no radii",
                                DistanceQuery(q=_q(2), points=_points(2), mode="grid", request_id=9)),
        "distance_query_min_omit_argmin": ("MIN mode, 2 configurations x 3 points, distances only (omit_argmin), request 12",
                                           DistanceQuery(q=_q(2), points=_points(3), mode="min", omit_argmin=True,
                                                         request_id=12)),
        "distance_query_min_cancellable": ("MIN mode, 1 configuration x 2 points, request 13 of client 0x0123456789abcdef "
                                           "(client_id, 1.4: the query can be cancelled), the client waits 0.5 s",
                                           DistanceQuery(q=_q(1), points=_points(2), mode="min", request_id=13,
                                                         timeout_s=0.5, client_id=0x0123456789ABCDEF)),
        "cancel_query": ("client 0x0123456789abcdef cancels its requests 13 and 14 (1.4, put on <ns>/<robot>/cancel)",
                         CancelQuery(client_id=0x0123456789ABCDEF, request_ids=(13, 14))),
        "distance_reply_min": ("answer to distance_query_min: distances (2, 9), gradients (2, 9, 7), argmin (2, 9)",
                               DistanceReply(distances=d_min, gradients=g_min, argmin=arg_min, compute_time_s=0.00025,
                                             model_id="idf-mlp-0123456789ab", server_id="gpu0", request_id=7)),
        "distance_reply_grid": ("answer to distance_query_grid: distances (2, 2, 9)",
                                DistanceReply(distances=np.arange(36, dtype=np.float32).reshape(2, 2, 9) * 0.03125,
                                              compute_time_s=0.0001, model_id="idf-mlp-0123456789ab", server_id="gpu0",
                                              request_id=9)),
        "distance_reply_error": ("an error reply: TOO_LARGE for request 11",
                                 DistanceReply(error=ErrorInfo(ErrorCode.TOO_LARGE, "mode 'grid': 16777217 evaluations, limit 16777216"),
                                               server_id="gpu0", request_id=11)),
        "joint_state": ("Panda joint state, FP64 positions rad and velocities rad/s", state),
        "joint_command_velocity": ("velocity command rad/s answering state 42",
                                   JointCommand(values=np.linspace(-0.5, 0.5, 7), mode="velocity",
                                                stamp_ns=1_700_000_000_125_000_000, sequence=43, state_sequence=42)),
        "joint_command_acceleration": ("acceleration command rad/s^2, FP32",
                                       JointCommand(values=np.full(7, 0.25, np.float32), mode="acceleration", sequence=1)),
        "obstacle_set": ("two moving spheres and one point cloud in the base frame",
                         ObstacleSet(spheres=Spheres(centers=_points(2, np.float64), radii=np.array([0.05, 0.08]),
                                                     velocities=np.array([[0.0, 0.0, 0.1], [0.0, 0.0, -0.1]])),
                                     clouds=(PointCloud(points=_points(4), name="table"),), stamp_ns=1_000, sequence=3)),
        "goal": ("end-effector pose goal: position m and quaternion (x, y, z, w)",
                 Goal(position=np.array([0.5, 0.0, 0.4]), quaternion_xyzw=np.array([1.0, 0.0, 0.0, 0.0]),
                      position_tolerance_m=0.01, orientation_tolerance_rad=0.05, stamp_ns=5, sequence=1)),
        "server_status": ("status of one ready CUDA server (3 failed requests: 1 expired, TIMEOUT; 1 cancelled by its "
                          "client, CANCELLED)",
                          ServerStatus(server_id="gpu0", robot="panda", model_id="idf-mlp-0123456789ab", device="cuda:0",
                                       software_version="idf 0.1.0", ready=True, uptime_s=12.5, requests_ok=1000,
                                       requests_invalid=3, requests_failed=3, requests_expired=1,
                                       requests_cancelled=1,
                                       compute_latency=LatencyStats(1000, 0.0003, 0.00025, 0.0005, 0.001, 0.002),
                                       dof=7, joint_names=JOINTS, link_names=LINKS, stamp_ns=1_700_000_000_000_000_000)),
        "sim_control_reset": ("reset to a configuration with zero velocity",
                              SimControlRequest(action=Reset(positions=Q_HOME, velocities=np.zeros(7)), request_id=1)),
        "sim_control_reset_default": ("reset to the scenario's start", SimControlRequest(action=Reset(), request_id=2)),
        "sim_control_load_name": ("load a scenario by name", SimControlRequest(action=LoadScenario(name="two_spheres"), request_id=3)),
        "sim_control_load_text": ("load a scenario from its text",
                                  SimControlRequest(action=LoadScenario(text='name = "inline"\n[[spheres]]\ncenter = [0.5, 0.0, 0.5]\nradius = 0.05\n'),
                                                    request_id=4)),
        "sim_control_set_seed": ("set the episode seed", SimControlRequest(action=SetSeed(123456789), request_id=5)),
        "sim_control_step": ("step 10 control periods in lockstep", SimControlRequest(action=Step(10), request_id=6)),
        "sim_control_read_metrics": ("read the episode metrics", SimControlRequest(action=ReadMetrics(), request_id=7)),
        "sim_control_reply": ("reply with state and metrics after a step",
                              SimControlReply(request_id=6, state=state, metrics=metrics)),
        "sim_control_reply_error": ("error reply: unknown scenario",
                                    SimControlReply(request_id=3, error=ErrorInfo(ErrorCode.INVALID_ARGUMENT, "scenario 'nope' unknown"))),
        "episode_metrics": ("metrics of an episode that reached its goal", metrics),
        "episode_metrics_start": ("metrics right after reset: no clearance yet, not reached", EpisodeMetrics(scenario="empty")),
    }


def _query_pb() -> pb.DistanceQuery:
    return to_protobuf(valid_messages()["distance_query_min"][1])  # type: ignore[return-value]


def _mutated(fn: Callable[[pb.DistanceQuery], None], base: Callable[[], object] = _query_pb) -> bytes:
    m = base()
    fn(m)  # type: ignore[arg-type]
    return m.SerializeToString(deterministic=True)  # type: ignore[attr-defined]


def _set_tensor(t: pb.Tensor, arr: np.ndarray, datatype: int | None = None) -> None:
    from protocol.tensors import to_tensor

    to_tensor(arr, t)
    if datatype is not None:
        t.datatype = datatype


def invalid_vectors() -> dict[str, tuple[str, str, bytes, ErrorCode]]:
    """name -> (description, message type name, bytes, expected code)."""
    good = encode(valid_messages()["distance_query_min"][1])
    version_tail = 2 + 1 + len(to_protobuf(valid_messages()["goal"][1]).version.SerializeToString())  # tag, len, body
    q_nan = _q(2)
    q_nan[1, 3] = np.nan
    grid_big = DistanceQuery(q=np.zeros((1024, 7), np.float32), points=np.zeros((1024, 3), np.float32), mode="grid")
    state = lambda: to_protobuf(valid_messages()["joint_state"][1])  # noqa: E731
    goal = lambda: to_protobuf(valid_messages()["goal"][1])  # noqa: E731
    cmd = lambda: to_protobuf(valid_messages()["joint_command_velocity"][1])  # noqa: E731
    sim = lambda: to_protobuf(valid_messages()["sim_control_step"][1])  # noqa: E731
    cancel = lambda: to_protobuf(valid_messages()["cancel_query"][1])  # noqa: E731

    def big_grid(m: pb.DistanceQuery) -> None:
        m.CopyFrom(to_protobuf(grid_big))
        m.gradients = True

    Q = "DistanceQuery"
    E = ErrorCode
    return {
        "query_version_2": ("major version 2", Q, _mutated(lambda m: setattr(m.version, "major", 2)), E.UNSUPPORTED_VERSION),
        "query_version_0": ("version present with major 0", Q, _mutated(lambda m: setattr(m.version, "major", 0)), E.UNSUPPORTED_VERSION),
        "query_no_version": ("version field absent", Q, _mutated(lambda m: m.ClearField("version")), E.MALFORMED),
        "query_truncated_middle": ("valid query cut in the middle of a tensor", Q, good[: len(good) // 2], E.MALFORMED),
        "query_truncated_before_version": ("valid query cut exactly before its version field", Q, good[:-version_tail], E.MALFORMED),
        "query_garbage": ("bytes that are not a protobuf message", Q, b"\xff\xff\xff\xff\x0f\x00garbage", E.MALFORMED),
        "query_empty": ("empty payload", Q, b"", E.MALFORMED),
        "query_nan": ("NaN in q", Q, _mutated(lambda m: _set_tensor(m.q, q_nan)), E.NON_FINITE),
        "query_inf_radius": ("+inf radius", Q, _mutated(lambda m: _set_tensor(m.radii, np.array([0.1, np.inf, 0.0], np.float32))), E.NON_FINITE),
        "query_fp32_bytes_labelled_fp64": ("FP32 bytes with datatype FP64 (byte count mismatch)", Q,
                                           _mutated(lambda m: setattr(m.q, "datatype", pb.DATA_TYPE_FP64)), E.INVALID_ARGUMENT),
        "query_int_q": ("q as INT32", Q, _mutated(lambda m: _set_tensor(m.q, np.zeros((2, 7), np.int32))), E.INVALID_ARGUMENT),
        "query_datatype_unknown": ("datatype value 99", Q, _mutated(lambda m: setattr(m.q, "datatype", 99)), E.INVALID_ARGUMENT),
        "query_shape_6dof": ("q of shape (2, 6) for a 7-dof robot", Q, _mutated(lambda m: _set_tensor(m.q, np.zeros((2, 6), np.float32))), E.INVALID_ARGUMENT),
        "query_points_rank_3": ("points of rank 3", Q, _mutated(lambda m: _set_tensor(m.points, np.zeros((1, 3, 3), np.float32))), E.INVALID_ARGUMENT),
        "query_radii_count": ("2 radii for 3 points", Q, _mutated(lambda m: _set_tensor(m.radii, np.zeros(2, np.float32))), E.INVALID_ARGUMENT),
        "query_negative_radius": ("negative radius", Q, _mutated(lambda m: _set_tensor(m.radii, np.array([0.1, -0.1, 0.0], np.float32))), E.INVALID_ARGUMENT),
        "query_no_points": ("points tensor absent", Q, _mutated(lambda m: m.ClearField("points")), E.INVALID_ARGUMENT),
        "query_mode_unspecified": ("mode absent", Q, _mutated(lambda m: setattr(m, "mode", 0)), E.INVALID_ARGUMENT),
        "query_mode_unknown": ("mode value 9 (a future mode)", Q, _mutated(lambda m: setattr(m, "mode", 9)), E.UNIMPLEMENTED),
        "query_pairs_mismatch": ("PAIRS with B = 2, P = 3", Q, _mutated(lambda m: setattr(m, "mode", pb.QUERY_MODE_PAIRS)), E.INVALID_ARGUMENT),
        "query_link_out_of_range": ("link index 9 of 9 links", Q, _mutated(lambda m: m.links.extend([9])), E.INVALID_ARGUMENT),
        "query_duplicate_links": ("link 2 twice", Q, _mutated(lambda m: m.links.extend([2, 2])), E.INVALID_ARGUMENT),
        "query_reply_too_large": ("GRID 1024 x 1024 with gradients: estimated reply above 64 MiB", Q, _mutated(big_grid), E.TOO_LARGE),
        "query_negative_timeout": ("timeout_s -1 s (1.3)", Q, _mutated(lambda m: setattr(m, "timeout_s", -1.0)), E.INVALID_ARGUMENT),
        "query_timeout_over_a_day": ("timeout_s 86 401 s, over a day (1.3)", Q,
                                     _mutated(lambda m: setattr(m, "timeout_s", 86_401.0)), E.INVALID_ARGUMENT),
        "query_nan_timeout": ("timeout_s NaN (1.3)", Q, _mutated(lambda m: setattr(m, "timeout_s", float("nan"))), E.NON_FINITE),
        "cancel_client_zero": ("CancelQuery with client_id 0 (1.4: queries of client 0 cannot be cancelled)", "CancelQuery",
                               _mutated(lambda m: setattr(m, "client_id", 0), cancel), E.INVALID_ARGUMENT),
        "cancel_no_ids": ("CancelQuery naming no request (1.4)", "CancelQuery",
                          _mutated(lambda m: m.ClearField("request_ids"), cancel), E.INVALID_ARGUMENT),
        "cancel_too_many_ids": ("CancelQuery naming 1025 requests, above the 1024 of one message (1.4)", "CancelQuery",
                                _mutated(lambda m: m.request_ids.extend(range(100, 1123)), cancel), E.TOO_LARGE),
        "state_velocity_shape": ("6 velocities for 7 positions", "JointState",
                                 _mutated(lambda m: _set_tensor(m.velocities, np.zeros(6)), state), E.INVALID_ARGUMENT),
        "state_dof_6": ("6 joints for a 7-dof robot", "JointState",
                        _mutated(lambda m: (_set_tensor(m.positions, np.zeros(6)), _set_tensor(m.velocities, np.zeros(6))), state),
                        E.INVALID_ARGUMENT),
        "command_mode_unspecified": ("command without a mode", "JointCommand", _mutated(lambda m: setattr(m, "mode", 0), cmd), E.INVALID_ARGUMENT),
        "command_nan": ("NaN velocity", "JointCommand",
                        _mutated(lambda m: _set_tensor(m.values, np.array([0, 0, 0, np.nan, 0, 0, 0.0])), cmd), E.NON_FINITE),
        "goal_quaternion_not_unit": ("quaternion of norm 2", "Goal",
                                     _mutated(lambda m: _set_tensor(m.quaternion_xyzw, np.array([2.0, 0, 0, 0])), goal), E.INVALID_ARGUMENT),
        "goal_unknown_frame": ("frame 'world'", "Goal", _mutated(lambda m: setattr(m, "frame", "world"), goal), E.INVALID_ARGUMENT),
        "sim_control_no_action": ("request without an action", "SimControlRequest",
                                  _mutated(lambda m: m.ClearField("step"), sim), E.INVALID_ARGUMENT),
        "sim_control_step_zero": ("step 0 periods", "SimControlRequest",
                                  _mutated(lambda m: setattr(m.step, "periods", 0), sim), E.INVALID_ARGUMENT),
    }


_NUMBER_LIST = re.compile(r"\[\s*([-+0-9.eE]+(?:,\s*[-+0-9.eE]+)*)\s*\]")


def _dumps(doc: dict) -> bytes:
    """Indented JSON with lists of numbers on one line (deterministic)."""
    text = json.dumps(doc, indent=1)
    return (_NUMBER_LIST.sub(lambda m: "[" + ", ".join(v.strip() for v in m.group(1).split(",")) + "]", text) + "\n").encode()


def render() -> dict[str, bytes]:
    """Relative path -> file bytes of every vector file."""
    files: dict[str, bytes] = {}
    for name, (desc, msg) in valid_messages().items():
        p = to_protobuf(msg)
        doc = {"message": p.DESCRIPTOR.full_name, "description": desc,
               "protocol_version": list(PROTOCOL_VERSION), "content": message_to_json(p)}
        files[f"{name}.bin"] = encode(msg)
        files[f"{name}.json"] = _dumps(doc)
    type_names = {c.__name__: codec.pb_class.DESCRIPTOR.full_name for c, codec in CODECS.items()}
    for name, (desc, type_name, data, code) in invalid_vectors().items():
        doc = {"message": type_names[type_name], "description": desc, "context": CONTEXT,
               "expected_error": code.wire_name}
        files[f"invalid/{name}.bin"] = data
        files[f"invalid/{name}.json"] = _dumps(doc)
    return files


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="write or check protocol/vectors/")
    parser.add_argument("--check", action="store_true", help="exit 1 if the committed vectors differ")
    parser.add_argument("--out", type=Path, default=VECTORS_DIR)
    args = parser.parse_args(argv)
    files = render()
    if args.check:
        stale = [n for n, b in files.items() if not (args.out / n).is_file() or (args.out / n).read_bytes() != b]
        if stale:
            print(f"stale vectors: {', '.join(stale)}; run `python -m protocol.make_vectors`", file=sys.stderr)
            return 1
        print(f"{len(files)} vector files up to date")
        return 0
    for name, data in files.items():
        path = args.out / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    print(f"wrote {len(files)} files to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
