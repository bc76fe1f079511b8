"""Per-message conversion between the dataclasses and the generated protobuf classes.

``CODECS`` maps every top-level dataclass to its protobuf class and two converters:
``to_pb(msg, out)`` fills a protobuf message, ``from_pb(p, ctx)`` builds the dataclass (which
checks its own structure) and applies the receiver's :class:`Context` (dof, links, limits).
:mod:`protocol.codec` is the public face (bytes in, bytes out).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

from google.protobuf.message import Message as PbMessage

from protocol import idf_pb2 as pb
from protocol.errors import ErrorCode, InvalidArgumentError, TooLargeError, UnimplementedError
from protocol.limits import DEFAULT_LIMITS, Limits
from protocol.messages import (
    CancelQuery,
    CommandMode,
    DistanceQuery,
    DistanceReply,
    EpisodeMetrics,
    ErrorInfo,
    Goal,
    JointCommand,
    JointState,
    LatencyStats,
    LoadScenario,
    ObstacleSet,
    PointCloud,
    QueryMode,
    ReadMetrics,
    Reset,
    ServerStatus,
    SetSeed,
    SimControlReply,
    SimControlRequest,
    Spheres,
    Step,
)
from protocol.tensors import FLOAT, INT, from_tensor, to_tensor

PROTOCOL_VERSION = (1, 6)  # (major, minor); SPEC.md "Versioning" (1.1: DistanceQuery.omit_argmin,
# 1.2: EpisodeMetrics.at_goal_since_s, 1.3: DistanceQuery.timeout_s, 1.4: CancelQuery, client_id,
# 1.5: EpisodeMetrics.self_collision_count, min_self_clearance_m, 1.6: JointState.obstacles_sequence,
# goal_sequence)
DEFAULT_DOF = 7            # the Panda arm
DEFAULT_LINKS = 9          # link0..link7, hand
REPLY_ENVELOPE_BYTES = 4096  # a reply's bytes besides its arrays: ids (<= 256 B each), tensor headers, version

_MODES = {QueryMode.PAIRS: pb.QUERY_MODE_PAIRS, QueryMode.GRID: pb.QUERY_MODE_GRID, QueryMode.MIN: pb.QUERY_MODE_MIN}
_COMMAND_MODES = {CommandMode.VELOCITY: pb.COMMAND_MODE_VELOCITY, CommandMode.ACCELERATION: pb.COMMAND_MODE_ACCELERATION}


class Context(NamedTuple):  # (a tuple: built once per decoded message, cheaply)
    """What the receiver knows: robot dof (None = any), model links K (None = any), limits."""

    dof: int | None = DEFAULT_DOF
    n_links: int | None = DEFAULT_LINKS
    limits: Limits = DEFAULT_LIMITS


# ---------------------------------------------------------------- helpers


def _enum_from_pb(value: int, table: dict, name: str, enum_name: str):
    for py, wire in table.items():
        if wire == value:
            return py
    if value == 0:
        raise InvalidArgumentError(f"{name}: required, got {enum_name}_UNSPECIFIED")
    known = ", ".join(py.value for py in table)
    raise UnimplementedError(f"{name}: unknown {enum_name} value {value}; this receiver implements {known}")


def _tensor(p: PbMessage, field: str, allowed: tuple[int, ...], ndim: int | tuple[int, ...], prefix: str = "",
            required: bool = True, finite: bool = True):
    """The decoded tensor ``field`` of ``p`` (None if absent and not required). ``finite=False``:
    the message dataclass checks the values under the same name (once is enough on the hot path)."""
    name = prefix + field
    if not p.HasField(field):
        if required:
            raise InvalidArgumentError(f"{name}: required tensor is absent")
        return None
    return from_tensor(getattr(p, field), name, allowed, ndim, finite=finite)


def _string(value: str, name: str, max_bytes: int) -> str:
    if 4 * len(value) <= max_bytes:  # UTF-8 takes at most 4 bytes per code point
        return value
    n = len(value.encode("utf-8", "surrogatepass"))
    if n > max_bytes:
        raise TooLargeError(f"{name}: {n} bytes, limit {max_bytes}")
    return value


def _check_dof(n: int, name: str, ctx: Context) -> None:
    if ctx.dof is not None and n != ctx.dof:
        raise InvalidArgumentError(f"{name}: {n} joints, expected dof {ctx.dof}")
    if n > ctx.limits.max_dof:
        raise TooLargeError(f"{name}: {n} joints, limit {ctx.limits.max_dof}")


_VERSION = pb.ProtocolVersion(major=PROTOCOL_VERSION[0], minor=PROTOCOL_VERSION[1])


def set_version(out: PbMessage) -> None:
    out.version.CopyFrom(_VERSION)


# ---------------------------------------------------------------- dataclass -> protobuf


def _error_to_pb(e: ErrorInfo, out: pb.Error) -> None:
    out.code = int(e.code)
    out.message = e.message


def _query_to_pb(m: DistanceQuery, out: pb.DistanceQuery) -> None:
    out.request_id = m.request_id
    out.mode = _MODES[m.mode]
    to_tensor(m.q, out.q)
    to_tensor(m.points, out.points)
    if m.radii is not None:
        to_tensor(m.radii, out.radii)
    out.gradients = m.gradients
    out.links[:] = list(m.links)
    out.omit_argmin = m.omit_argmin
    out.timeout_s = m.timeout_s
    out.client_id = m.client_id


def _reply_to_pb(m: DistanceReply, out: pb.DistanceReply) -> None:
    out.request_id = m.request_id
    if m.error is not None:
        _error_to_pb(m.error, out.error)
    for name in ("distances", "gradients", "argmin"):
        arr = getattr(m, name)
        if arr is not None:
            to_tensor(arr, getattr(out, name))
    out.compute_time_s = m.compute_time_s
    out.model_id = m.model_id
    out.server_id = m.server_id


def _state_to_pb(m: JointState, out: pb.JointState) -> None:
    out.stamp_ns, out.sequence = m.stamp_ns, m.sequence
    to_tensor(m.positions, out.positions)
    to_tensor(m.velocities, out.velocities)
    out.obstacles_sequence, out.goal_sequence = m.obstacles_sequence, m.goal_sequence


def _command_to_pb(m: JointCommand, out: pb.JointCommand) -> None:
    out.stamp_ns, out.sequence, out.state_sequence = m.stamp_ns, m.sequence, m.state_sequence
    out.mode = _COMMAND_MODES[m.mode]
    to_tensor(m.values, out.values)


def _obstacles_to_pb(m: ObstacleSet, out: pb.ObstacleSet) -> None:
    out.stamp_ns, out.sequence, out.frame = m.stamp_ns, m.sequence, m.frame
    if m.spheres is not None:
        to_tensor(m.spheres.centers, out.spheres.centers)
        to_tensor(m.spheres.radii, out.spheres.radii)
        if m.spheres.velocities is not None:
            to_tensor(m.spheres.velocities, out.spheres.velocities)
    for c in m.clouds:
        pc = out.clouds.add()
        pc.name = c.name
        to_tensor(c.points, pc.points)


def _goal_to_pb(m: Goal, out: pb.Goal) -> None:
    out.stamp_ns, out.sequence, out.frame = m.stamp_ns, m.sequence, m.frame
    to_tensor(m.position, out.position)
    to_tensor(m.quaternion_xyzw, out.quaternion_xyzw)
    out.position_only = m.position_only
    out.position_tolerance_m = m.position_tolerance_m
    out.orientation_tolerance_rad = m.orientation_tolerance_rad


def _status_to_pb(m: ServerStatus, out: pb.ServerStatus) -> None:
    out.stamp_ns = m.stamp_ns
    for name in ("server_id", "robot", "model_id", "device", "software_version", "ready", "uptime_s",
                 "requests_ok", "requests_invalid", "requests_failed", "requests_expired", "requests_cancelled", "dof"):
        setattr(out, name, getattr(m, name))
    lat = m.compute_latency
    for name in ("count", "mean_s", "p50_s", "p90_s", "p99_s", "max_s"):
        setattr(out.compute_latency, name, getattr(lat, name))
    out.joint_names[:] = list(m.joint_names)
    out.link_names[:] = list(m.link_names)
    for name in pb.Limits.DESCRIPTOR.fields_by_name:
        setattr(out.limits, name, getattr(m.limits, name))


def _metrics_to_pb(m: EpisodeMetrics, out: pb.EpisodeMetrics) -> None:
    out.stamp_ns, out.scenario, out.seed = m.stamp_ns, m.scenario, m.seed
    out.sim_time_s, out.steps = m.sim_time_s, m.steps
    if m.min_clearance_m is not None:
        out.min_clearance_m = m.min_clearance_m
    out.collision_count, out.reached = m.collision_count, m.reached
    if m.time_to_goal_s is not None:
        out.time_to_goal_s = m.time_to_goal_s
    if m.at_goal_since_s is not None:
        out.at_goal_since_s = m.at_goal_since_s
    out.self_collision_count = m.self_collision_count
    if m.min_self_clearance_m is not None:
        out.min_self_clearance_m = m.min_self_clearance_m
    set_version(out)


def _sim_request_to_pb(m: SimControlRequest, out: pb.SimControlRequest) -> None:
    out.request_id = m.request_id
    a = m.action
    if isinstance(a, Reset):
        out.reset.SetInParent()
        if a.positions is not None:
            to_tensor(a.positions, out.reset.positions)
        if a.velocities is not None:
            to_tensor(a.velocities, out.reset.velocities)
    elif isinstance(a, LoadScenario):
        if a.name is not None:
            out.load_scenario.name = a.name
        else:
            out.load_scenario.text = a.text  # type: ignore[assignment]
    elif isinstance(a, SetSeed):
        out.set_seed.seed = a.seed
    elif isinstance(a, Step):
        out.step.periods = a.periods
    else:
        out.read_metrics.SetInParent()


def _sim_reply_to_pb(m: SimControlReply, out: pb.SimControlReply) -> None:
    out.request_id = m.request_id
    if m.error is not None:
        _error_to_pb(m.error, out.error)
    if m.state is not None:
        _state_to_pb(m.state, out.state)
        set_version(out.state)
    if m.metrics is not None:
        _metrics_to_pb(m.metrics, out.metrics)


# ---------------------------------------------------------------- protobuf -> dataclass


def _error_from_pb(p: pb.Error, ctx: Context) -> ErrorInfo:
    try:
        code = ErrorCode(p.code)
    except ValueError:
        code = ErrorCode.INTERNAL
        return ErrorInfo(code, f"peer sent unknown error code {p.code}: {p.message[:ctx.limits.max_text_bytes]}")
    if code is ErrorCode.OK:
        raise InvalidArgumentError("error.code: ERROR_CODE_OK in an error field; leave error unset on success")
    return ErrorInfo(code, _string(p.message, "error.message", ctx.limits.max_text_bytes))


def _query_from_pb(p: pb.DistanceQuery, ctx: Context) -> DistanceQuery:
    lim = ctx.limits
    b, n = p.q.shape, p.points.shape  # checked before the tensors are decoded
    if b and b[0] > lim.max_configs:
        raise TooLargeError(f"q: {b[0]} configurations, limit {lim.max_configs}")
    if n and n[0] > lim.max_points:
        raise TooLargeError(f"points: {n[0]} points, limit {lim.max_points}")
    if ctx.n_links is not None and len(p.links) > ctx.n_links:  # before the O(len) checks of each index
        raise InvalidArgumentError(f"links: {len(p.links)} indices, expected at most the model's {ctx.n_links} "
                                   f"(unique, each < {ctx.n_links})")
    query = DistanceQuery._from_fields(  # checks the values of q, points, radii
        q=_tensor(p, "q", FLOAT, 2, finite=False),
        points=_tensor(p, "points", FLOAT, 2, finite=False),
        mode=_enum_from_pb(p.mode, _MODES, "mode", "QUERY_MODE"),
        radii=_tensor(p, "radii", FLOAT, 1, required=False, finite=False),
        gradients=p.gradients,
        links=tuple(p.links),
        request_id=p.request_id,
        omit_argmin=p.omit_argmin,
        timeout_s=p.timeout_s,
        client_id=p.client_id,
    )
    check_query(query, ctx)
    return query


def check_query(query: DistanceQuery, ctx: Context = Context()) -> None:
    """Raise if ``query`` does not fit the receiver: dof, link indices, size limits."""
    lim = ctx.limits
    (b, dof), p = query.q.shape, query.points.shape[0]
    _check_dof(dof, "q", ctx)
    if ctx.n_links is not None and query.links:
        bad = [k for k in query.links if k >= ctx.n_links]
        if bad:
            raise InvalidArgumentError(f"links: index {bad[0]} out of range, the model has {ctx.n_links} links (0..{ctx.n_links - 1})")
    if b > lim.max_configs:
        raise TooLargeError(f"q: {b} configurations, limit {lim.max_configs}")
    if p > lim.max_points:
        raise TooLargeError(f"points: {p} points, limit {lim.max_points}")
    evaluations = b if query.mode is QueryMode.PAIRS else b * p
    if evaluations > lim.max_evaluations:
        raise TooLargeError(
            f"mode {query.mode.value!r}: {evaluations} evaluations (B={b}, P={p}), "
            f"limit {lim.max_evaluations}; split the batch"
        )
    est = estimate_reply_bytes(query, ctx.n_links or DEFAULT_LINKS)
    if est + REPLY_ENVELOPE_BYTES > lim.max_reply_bytes:  # the receiver's limit is on the whole payload
        raise TooLargeError(f"reply: estimated {est} bytes, limit {lim.max_reply_bytes}; split the batch or drop gradients")


def estimate_reply_bytes(query: DistanceQuery, n_links: int) -> int:
    """Bytes of the reply's arrays at 4 bytes per element (FP32 distances/gradients, INT32 argmin)."""
    n = math.prod(query.distances_shape(n_links))
    per = 1 + (query.q.shape[1] if query.gradients else 0) + (1 if query.wants_argmin else 0)  # + dof, + argmin
    return 4 * n * per


def _reply_from_pb(p: pb.DistanceReply, ctx: Context) -> DistanceReply:
    lim = ctx.limits
    if p.HasField("error"):
        return DistanceReply(
            request_id=p.request_id,
            error=_error_from_pb(p.error, ctx),  # raises on ERROR_CODE_OK: not an error
            model_id=_string(p.model_id, "model_id", lim.max_string_bytes),
            server_id=_string(p.server_id, "server_id", lim.max_string_bytes),
            compute_time_s=p.compute_time_s,
        )
    reply = DistanceReply._from_fields(  # checks the values of distances, gradients, argmin
        distances=_tensor(p, "distances", FLOAT, (2, 3), finite=False),
        gradients=_tensor(p, "gradients", FLOAT, len(p.distances.shape) + 1, required=False, finite=False),
        argmin=_tensor(p, "argmin", INT, 2, required=False),
        compute_time_s=p.compute_time_s,
        model_id=_string(p.model_id, "model_id", lim.max_string_bytes),
        server_id=_string(p.server_id, "server_id", lim.max_string_bytes),
        request_id=p.request_id,
        error=None,
    )
    if reply.gradients is not None:
        _check_dof(reply.gradients.shape[-1], "gradients", ctx)
    return reply


def _state_from_pb(p: pb.JointState, ctx: Context, prefix: str = "") -> JointState:
    m = JointState(
        positions=_tensor(p, "positions", FLOAT, 1, prefix),
        velocities=_tensor(p, "velocities", FLOAT, 1, prefix),
        stamp_ns=p.stamp_ns,
        sequence=p.sequence,
        obstacles_sequence=p.obstacles_sequence,
        goal_sequence=p.goal_sequence,
    )
    _check_dof(m.dof, prefix + "positions", ctx)
    return m


def _command_from_pb(p: pb.JointCommand, ctx: Context) -> JointCommand:
    m = JointCommand(
        values=_tensor(p, "values", FLOAT, 1),
        mode=_enum_from_pb(p.mode, _COMMAND_MODES, "mode", "COMMAND_MODE"),
        stamp_ns=p.stamp_ns,
        sequence=p.sequence,
        state_sequence=p.state_sequence,
    )
    _check_dof(m.dof, "values", ctx)
    return m


def _obstacles_from_pb(p: pb.ObstacleSet, ctx: Context) -> ObstacleSet:
    lim = ctx.limits
    spheres = None
    if p.HasField("spheres"):
        s = p.spheres
        spheres = Spheres(
            centers=_tensor(s, "centers", FLOAT, 2, "spheres."),
            radii=_tensor(s, "radii", FLOAT, 1, "spheres."),
            velocities=_tensor(s, "velocities", FLOAT, 2, "spheres.", required=False),
        )
        if len(spheres) > lim.max_spheres:
            raise TooLargeError(f"spheres: {len(spheres)} spheres, limit {lim.max_spheres}")
    if len(p.clouds) > lim.max_spheres:  # before converting each (millions of empty clouds fit 16 MiB)
        raise TooLargeError(f"clouds: {len(p.clouds)} clouds, limit {lim.max_spheres}")
    clouds = tuple(
        PointCloud(
            points=_tensor(c, "points", FLOAT, 2, f"clouds[{i}]."),
            name=_string(c.name, f"clouds[{i}].name", lim.max_string_bytes),
        )
        for i, c in enumerate(p.clouds)
    )
    total = sum(c.points.shape[0] for c in clouds)
    if total > lim.max_cloud_points:
        raise TooLargeError(f"clouds: {total} points in all, limit {lim.max_cloud_points}")
    return ObstacleSet(spheres=spheres, clouds=clouds, frame=_string(p.frame, "frame", lim.max_string_bytes),
                       stamp_ns=p.stamp_ns, sequence=p.sequence)


def _goal_from_pb(p: pb.Goal, ctx: Context) -> Goal:
    return Goal(
        position=_tensor(p, "position", FLOAT, 1),
        quaternion_xyzw=_tensor(p, "quaternion_xyzw", FLOAT, 1),
        frame=_string(p.frame, "frame", ctx.limits.max_string_bytes),
        position_only=p.position_only,
        position_tolerance_m=p.position_tolerance_m,
        orientation_tolerance_rad=p.orientation_tolerance_rad,
        stamp_ns=p.stamp_ns,
        sequence=p.sequence,
    )


def _status_from_pb(p: pb.ServerStatus, ctx: Context) -> ServerStatus:
    ms = ctx.limits.max_string_bytes
    lat = p.compute_latency
    limits = DEFAULT_LIMITS  # absent = the documented defaults
    if p.HasField("limits"):
        try:
            limits = Limits(**{name: getattr(p.limits, name) or getattr(DEFAULT_LIMITS, name)  # 0 = absent (proto3)
                               for name in pb.Limits.DESCRIPTOR.fields_by_name})
        except InvalidArgumentError as exc:
            raise InvalidArgumentError(f"limits: {exc.message}") from None
    return ServerStatus(
        server_id=_string(p.server_id, "server_id", ms),
        robot=_string(p.robot, "robot", ms),
        model_id=_string(p.model_id, "model_id", ms),
        device=_string(p.device, "device", ms),
        software_version=_string(p.software_version, "software_version", ms),
        ready=p.ready,
        uptime_s=p.uptime_s,
        requests_ok=p.requests_ok,
        requests_invalid=p.requests_invalid,
        requests_failed=p.requests_failed,
        requests_expired=p.requests_expired,
        requests_cancelled=p.requests_cancelled,
        compute_latency=LatencyStats(lat.count, lat.mean_s, lat.p50_s, lat.p90_s, lat.p99_s, lat.max_s),
        dof=p.dof,
        joint_names=tuple(_string(n, "joint_names[]", ms) for n in p.joint_names),
        link_names=tuple(_string(n, "link_names[]", ms) for n in p.link_names),
        limits=limits,
        stamp_ns=p.stamp_ns,
    )


def _metrics_from_pb(p: pb.EpisodeMetrics, ctx: Context) -> EpisodeMetrics:
    return EpisodeMetrics(
        scenario=_string(p.scenario, "scenario", ctx.limits.max_string_bytes),
        seed=p.seed,
        sim_time_s=p.sim_time_s,
        steps=p.steps,
        min_clearance_m=p.min_clearance_m if p.HasField("min_clearance_m") else None,
        collision_count=p.collision_count,
        reached=p.reached,
        time_to_goal_s=p.time_to_goal_s if p.HasField("time_to_goal_s") else None,
        stamp_ns=p.stamp_ns,
        at_goal_since_s=p.at_goal_since_s if p.HasField("at_goal_since_s") else None,
        self_collision_count=p.self_collision_count,
        min_self_clearance_m=p.min_self_clearance_m if p.HasField("min_self_clearance_m") else None,
    )


def _sim_request_from_pb(p: pb.SimControlRequest, ctx: Context) -> SimControlRequest:
    which = p.WhichOneof("action")
    if which is None:
        raise InvalidArgumentError("action: required, none of reset, load_scenario, set_seed, step, read_metrics is set")
    action: Any
    if which == "reset":
        r = p.reset
        action = Reset(
            positions=_tensor(r, "positions", FLOAT, 1, "reset.", required=False),
            velocities=_tensor(r, "velocities", FLOAT, 1, "reset.", required=False),
        )
        if action.positions is not None:
            _check_dof(action.positions.shape[0], "reset.positions", ctx)
    elif which == "load_scenario":
        src = p.load_scenario.WhichOneof("source")
        if src == "name":
            action = LoadScenario(name=_string(p.load_scenario.name, "load_scenario.name", ctx.limits.max_string_bytes))
        elif src == "text":
            action = LoadScenario(text=_string(p.load_scenario.text, "load_scenario.text", ctx.limits.max_text_bytes))
        else:
            raise InvalidArgumentError("load_scenario: expected exactly one of name or text")
    elif which == "set_seed":
        action = SetSeed(p.set_seed.seed)
    elif which == "step":
        action = Step(p.step.periods)
    else:
        action = ReadMetrics()
    return SimControlRequest(action=action, request_id=p.request_id)


def _sim_reply_from_pb(p: pb.SimControlReply, ctx: Context) -> SimControlReply:
    error = _error_from_pb(p.error, ctx) if p.HasField("error") else None
    state = _state_from_pb(p.state, ctx, "state.") if p.HasField("state") else None
    metrics = _metrics_from_pb(p.metrics, ctx) if p.HasField("metrics") else None
    return SimControlReply(request_id=p.request_id, error=error, state=state, metrics=metrics)


def _cancel_to_pb(m: CancelQuery, out: pb.CancelQuery) -> None:
    out.client_id = m.client_id
    out.request_ids[:] = list(m.request_ids)


def _cancel_from_pb(p: pb.CancelQuery, ctx: Context) -> CancelQuery:
    return CancelQuery(client_id=p.client_id, request_ids=tuple(p.request_ids))  # (it checks the count first)


@dataclass(frozen=True)
class _Codec:
    pb_class: type
    to_pb: Callable[[Any, Any], None]
    from_pb: Callable[[Any, Context], Any]
    reply: bool = False  # decoded under max_reply_bytes


CODECS: dict[type, _Codec] = {
    DistanceQuery: _Codec(pb.DistanceQuery, _query_to_pb, _query_from_pb),
    DistanceReply: _Codec(pb.DistanceReply, _reply_to_pb, _reply_from_pb, reply=True),
    JointState: _Codec(pb.JointState, _state_to_pb, _state_from_pb),
    JointCommand: _Codec(pb.JointCommand, _command_to_pb, _command_from_pb),
    ObstacleSet: _Codec(pb.ObstacleSet, _obstacles_to_pb, _obstacles_from_pb),
    Goal: _Codec(pb.Goal, _goal_to_pb, _goal_from_pb),
    ServerStatus: _Codec(pb.ServerStatus, _status_to_pb, _status_from_pb, reply=True),
    SimControlRequest: _Codec(pb.SimControlRequest, _sim_request_to_pb, _sim_request_from_pb),
    SimControlReply: _Codec(pb.SimControlReply, _sim_reply_to_pb, _sim_reply_from_pb, reply=True),
    EpisodeMetrics: _Codec(pb.EpisodeMetrics, _metrics_to_pb, _metrics_from_pb),
    CancelQuery: _Codec(pb.CancelQuery, _cancel_to_pb, _cancel_from_pb),
}
"""Every top-level message type: its protobuf class and converters."""
