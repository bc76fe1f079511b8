"""numpy-friendly message dataclasses, one per ``idf.v1`` message (see SPEC.md for the contract).

Each dataclass checks its own structure at construction (shapes consistent, finite floats, ranges,
enum values), so a message that exists is well formed whether it was built locally or decoded.
Checks that depend on the receiver (robot dof, model links, size limits) live in
:mod:`protocol.convert`; field checks in :mod:`protocol.fields`. Float arrays keep float32/float64 (other numbers become float64), index
arrays keep int32/int64. Equality compares arrays by dtype, shape and value.

Frames: every position is in the robot's base frame (``frame="base"``, the URDF root).
Units: m, rad, s; stamps are int64 nanoseconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from enum import Enum

import numpy as np

from protocol.errors import ErrorCode, InvalidArgumentError, TooLargeError
from protocol.fields import (
    QUAT_NORM_TOL,
    UINT32_MAX,
    UINT64_MAX,
    as_tuple,
    check_bool,
    check_float,
    check_frame,
    check_int,
    check_stamp,
    check_str,
    enum_value,
    float_array,
    index_array,
    same,
    set_field,
)
from protocol.limits import DEFAULT_LIMITS, MAX_TIMEOUT_S, Limits


def _store(msg: object, **values: object) -> None:
    """Assign normalized fields of a frozen dataclass at once (what ``set_field`` does one by one)."""
    msg.__dict__.update(values)


class QueryMode(str, Enum):
    PAIRS = "pairs"  # B == P, one-to-one          -> (B, K)
    GRID = "grid"    # every config x every point  -> (B, P, K)
    MIN = "min"      # min over points per link    -> (B, K) + argmin (B, K)


_QUERY_MODES = {m.value: m for m in QueryMode}


class CommandMode(str, Enum):
    VELOCITY = "velocity"          # rad/s
    ACCELERATION = "acceleration"  # rad/s^2


class Message:
    """Base of every message dataclass: array-aware equality."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(same(getattr(self, f.name), getattr(other, f.name)) for f in fields(self))  # type: ignore[arg-type]

    __hash__ = None  # type: ignore[assignment]

    @classmethod
    def _from_fields(cls, **values: object):
        """``cls(**values)`` for a caller that gives every field (the codec's hot path): validated
        by ``__post_init__`` the same way, without the frozen ``__init__``'s per-field setattr."""
        if len(values) != len(cls.__dataclass_fields__):  # type: ignore[attr-defined]
            raise TypeError(f"{cls.__name__}._from_fields: expected every field, got {sorted(values)}")
        msg = object.__new__(cls)
        msg.__dict__.update(values)
        msg.__post_init__()  # type: ignore[attr-defined]
        return msg


# ---------------------------------------------------------------- distance queries


@dataclass(frozen=True, eq=False)
class DistanceQuery(Message):
    """Γ(q, y) − r for configurations ``q`` (B, dof) rad and points ``points`` (P, 3) m (base frame).

    ``radii`` (P,) m ≥ 0 turns points into spheres. ``links`` selects link indices (empty = all);
    the reply's K axis follows its order. PAIRS needs B == P.
    """

    q: np.ndarray
    points: np.ndarray
    mode: QueryMode = QueryMode.MIN
    radii: np.ndarray | None = None
    gradients: bool = False
    links: tuple[int, ...] = ()
    request_id: int = 0
    omit_argmin: bool = False  # MIN only: the reply carries no argmin
    # (1.3) s the client waits for the reply, from sending it (its get timeout); 0 = not said. A
    # server answers TIMEOUT rather than compute a query it has held longer (SPEC.md §7.1)
    timeout_s: float = 0.0
    # (1.4) random per client, nonzero: (client_id, request_id) names the query for a CancelQuery;
    # 0 = the query cannot be cancelled
    client_id: int = 0

    def __post_init__(self) -> None:
        if (self.q.ndim if type(self.q) is np.ndarray else np.ndim(self.q)) != 2:
            raise InvalidArgumentError(
                f"q: expected shape (B, dof), got {np.shape(self.q)}; use q[None] for one configuration"
            )
        q = float_array(self.q, "q", (None, None))
        points = float_array(self.points, "points", (None, 3))
        (b, dof), n_points = q.shape, points.shape[0]
        if b < 1 or dof < 1:
            raise InvalidArgumentError(f"q: expected shape (B, dof) with B >= 1, dof >= 1, got {q.shape}")
        if n_points < 1:
            raise InvalidArgumentError(f"points: expected shape (P, 3) with P >= 1, got {points.shape}")
        mode = _QUERY_MODES.get(self.mode) if isinstance(self.mode, str) else None  # a QueryMode or its value
        if mode is None:
            mode = enum_value(self.mode, QueryMode, "mode")  # converts or raises
        if mode is QueryMode.PAIRS and b != n_points:
            raise InvalidArgumentError(
                f"mode 'pairs': q has {b} configurations and points has {n_points} rows; "
                "expected equal counts (use 'grid' for every combination)"
            )
        radii = None if self.radii is None else float_array(self.radii, "radii", (n_points,), nonnegative=True)
        links = self.links
        if type(links) is not tuple or links:  # (an empty tuple needs no checks)
            links = tuple(check_int(v, f"links[{i}]", 0, UINT32_MAX) for i, v in enumerate(as_tuple(links, "links")))
            if len(set(links)) != len(links):
                raise InvalidArgumentError(f"links: expected unique link indices, got {list(links)}")
        gradients = check_bool(self.gradients, "gradients")
        request_id = check_int(self.request_id, "request_id", 0, UINT64_MAX)
        omit_argmin = check_bool(self.omit_argmin, "omit_argmin")
        timeout_s = check_float(self.timeout_s, "timeout_s", nonnegative=True)
        if timeout_s > MAX_TIMEOUT_S:
            raise InvalidArgumentError(f"timeout_s: expected at most {MAX_TIMEOUT_S:g} s (0 = not said), got {timeout_s}")
        client_id = check_int(self.client_id, "client_id", 0, UINT64_MAX)
        _store(self, q=q, points=points, mode=mode, radii=radii, gradients=gradients, links=links,
               request_id=request_id, omit_argmin=omit_argmin, timeout_s=timeout_s, client_id=client_id)
        if omit_argmin and mode is not QueryMode.MIN:
            raise InvalidArgumentError(f"omit_argmin: only in mode 'min', got mode {mode.value!r}")

    @property
    def batch(self) -> int:
        return self.q.shape[0]

    @property
    def n_points(self) -> int:
        return self.points.shape[0]

    @property
    def dof(self) -> int:
        return self.q.shape[1]

    @property
    def wants_argmin(self) -> bool:
        """Whether the reply carries argmin (MIN, unless omitted)."""
        return self.mode is QueryMode.MIN and not self.omit_argmin

    @property
    def evaluations(self) -> int:
        """Γ evaluations the query costs: B (PAIRS) or B·P (GRID, MIN)."""
        b = self.q.shape[0]
        return b if self.mode is QueryMode.PAIRS else b * self.points.shape[0]

    def distances_shape(self, n_links: int) -> tuple[int, ...]:
        """Shape of the reply's distances when the model has ``n_links`` links."""
        k = len(self.links) or n_links
        b = self.q.shape[0]
        return (b, self.points.shape[0], k) if self.mode is QueryMode.GRID else (b, k)


@dataclass(frozen=True, eq=False)
class ErrorInfo(Message):
    """A failed request: code (never OK) and a message naming the argument, value, expectation."""

    code: ErrorCode
    message: str = ""

    def __post_init__(self) -> None:
        code = enum_value(self.code, ErrorCode, "error.code")
        if code is ErrorCode.OK:
            raise InvalidArgumentError("error.code: OK is not an error; leave error unset instead")
        set_field(self, "code", code)
        set_field(self, "message", check_str(self.message, "error.message"))


@dataclass(frozen=True, eq=False)
class DistanceReply(Message):
    """Answer to a :class:`DistanceQuery`: distances (…, K) m, gradients (…, K, dof) m/rad,
    argmin (B, K) point indices (MIN only), or ``error`` and no arrays."""

    distances: np.ndarray | None = None
    gradients: np.ndarray | None = None
    argmin: np.ndarray | None = None
    compute_time_s: float = 0.0
    model_id: str = ""
    server_id: str = ""
    request_id: int = 0
    error: ErrorInfo | None = None

    def __post_init__(self) -> None:
        request_id = check_int(self.request_id, "request_id", 0, UINT64_MAX)
        compute_time_s = check_float(self.compute_time_s, "compute_time_s", nonnegative=True)
        check_str(self.model_id, "model_id")
        check_str(self.server_id, "server_id")
        if self.error is not None:
            if not isinstance(self.error, ErrorInfo):
                raise InvalidArgumentError(f"error: expected an ErrorInfo, got {self.error!r}")
            if any(a is not None for a in (self.distances, self.gradients, self.argmin)):
                raise InvalidArgumentError("error reply: expected no distances, gradients or argmin")
            _store(self, request_id=request_id, compute_time_s=compute_time_s)
            return
        if self.distances is None:
            raise InvalidArgumentError("distances: required in a reply without error")
        d = self.distances
        d = float_array(d, "distances", (None,) * (d.ndim if type(d) is np.ndarray else np.ndim(d)))
        if d.ndim not in (2, 3):
            raise InvalidArgumentError(f"distances: expected shape (B, K) or (B, P, K), got {d.shape}")
        g = None if self.gradients is None else float_array(self.gradients, "gradients", (*d.shape, None))
        argmin = self.argmin
        if argmin is not None:
            if d.ndim != 2:
                raise InvalidArgumentError(f"argmin: only for (B, K) distances, got distances {d.shape}")
            argmin = index_array(argmin, "argmin", d.shape)
        _store(self, request_id=request_id, compute_time_s=compute_time_s, distances=d, gradients=g, argmin=argmin)

    def check_answers(self, query: DistanceQuery, n_links: int | None = None) -> None:
        """Raise unless this (successful) reply has the shapes ``query`` asks for.

        ``n_links`` (the model's K) is checked when given; with ``query.links`` K must match it.
        """
        if self.error is not None:
            return
        d, g, a = self.distances, self.gradients, self.argmin
        assert d is not None
        k = d.shape[-1]
        if k < 1:
            raise InvalidArgumentError(f"distances: shape {d.shape} has no links (K = 0), expected K >= 1")
        if query.links:
            if k != len(query.links):
                raise InvalidArgumentError(f"distances: K = {k}, expected {len(query.links)} (the requested links)")
        elif n_links is not None and k != n_links:
            raise InvalidArgumentError(f"distances: K = {k}, expected the model's {n_links} links")
        want = query.distances_shape(k)
        if d.shape != want:
            raise InvalidArgumentError(f"distances: shape {d.shape}, expected {want} for mode {query.mode.value!r}")
        if query.gradients != (g is not None):
            raise InvalidArgumentError(f"gradients: {'missing' if query.gradients else 'not requested'}")
        if g is not None and g.shape[-1] != query.q.shape[1]:
            raise InvalidArgumentError(f"gradients: last axis {g.shape[-1]}, expected dof {query.dof}")
        if a is None:
            if query.mode is QueryMode.MIN and not query.omit_argmin:
                raise InvalidArgumentError("argmin: missing")
            return
        if query.mode is not QueryMode.MIN:
            raise InvalidArgumentError("argmin: only in mode min")  # (with omit_argmin it may come: a 1.0 server)
        p = query.points.shape[0]
        if a.size and np.maximum.reduce(a, None) >= p:
            raise InvalidArgumentError(f"argmin: index {int(a.max())} out of range for {p} points")



MAX_CANCEL_IDS = 1024  # request ids in one CancelQuery


@dataclass(frozen=True, eq=False)
class CancelQuery(Message):
    """(1.4) The client ``client_id`` no longer wants the answers to its queries ``request_ids``
    (put on ``<ns>/<robot>/cancel``; every server drops those it still holds, SPEC.md §7.1)."""

    client_id: int
    request_ids: tuple[int, ...]

    def __post_init__(self) -> None:
        set_field(self, "client_id", check_int(self.client_id, "client_id", 1, UINT64_MAX))
        ids = as_tuple(self.request_ids, "request_ids")
        if not ids:  # the count before the per-id checks
            raise InvalidArgumentError(f"request_ids: expected 1 to {MAX_CANCEL_IDS} ids, got none")
        if len(ids) > MAX_CANCEL_IDS:
            raise TooLargeError(f"request_ids: {len(ids)} ids, limit {MAX_CANCEL_IDS}")
        set_field(self, "request_ids",
                  tuple(check_int(v, f"request_ids[{i}]", 0, UINT64_MAX) for i, v in enumerate(ids)))

# ---------------------------------------------------------------- state, commands


@dataclass(frozen=True, eq=False)
class JointState(Message):
    """Measured joint positions (dof,) rad and velocities (dof,) rad/s at ``stamp_ns``.
    ``obstacles_sequence`` / ``goal_sequence`` (1.6): the ``sequence`` of the publisher's newest
    ObstacleSet / Goal when the state was taken (0: not told) — what a lockstep controller waits
    for before it answers the state, so that it plans with the obstacles of that instant."""

    positions: np.ndarray
    velocities: np.ndarray
    stamp_ns: int = 0
    sequence: int = 0
    obstacles_sequence: int = 0
    goal_sequence: int = 0

    def __post_init__(self) -> None:
        p = float_array(self.positions, "positions", (None,))
        if p.shape[0] < 1:
            raise InvalidArgumentError("positions: expected at least one joint, got shape (0,)")
        set_field(self, "positions", p)
        set_field(self, "velocities", float_array(self.velocities, "velocities", p.shape))
        set_field(self, "stamp_ns", check_stamp(self.stamp_ns, "stamp_ns"))
        set_field(self, "sequence", check_int(self.sequence, "sequence", 0, UINT64_MAX))
        set_field(self, "obstacles_sequence", check_int(self.obstacles_sequence, "obstacles_sequence", 0, UINT64_MAX))
        set_field(self, "goal_sequence", check_int(self.goal_sequence, "goal_sequence", 0, UINT64_MAX))

    @property
    def dof(self) -> int:
        return self.positions.shape[0]


@dataclass(frozen=True, eq=False)
class JointCommand(Message):
    """Joint velocities (rad/s) or accelerations (rad/s²), ``values`` (dof,), per ``mode``."""

    values: np.ndarray
    mode: CommandMode = CommandMode.VELOCITY
    stamp_ns: int = 0
    sequence: int = 0
    state_sequence: int = 0

    def __post_init__(self) -> None:
        v = float_array(self.values, "values", (None,))
        if v.shape[0] < 1:
            raise InvalidArgumentError("values: expected at least one joint, got shape (0,)")
        set_field(self, "values", v)
        set_field(self, "mode", enum_value(self.mode, CommandMode, "mode"))
        set_field(self, "stamp_ns", check_stamp(self.stamp_ns, "stamp_ns"))
        set_field(self, "sequence", check_int(self.sequence, "sequence", 0, UINT64_MAX))
        set_field(self, "state_sequence", check_int(self.state_sequence, "state_sequence", 0, UINT64_MAX))

    @property
    def dof(self) -> int:
        return self.values.shape[0]


# ---------------------------------------------------------------- environment, goal


@dataclass(frozen=True, eq=False)
class Spheres(Message):
    """S spheres: centers (S, 3) m, radii (S,) m ≥ 0, optional velocities (S, 3) m/s."""

    centers: np.ndarray
    radii: np.ndarray
    velocities: np.ndarray | None = None

    def __post_init__(self) -> None:
        c = float_array(self.centers, "spheres.centers", (None, 3))
        set_field(self, "centers", c)
        set_field(self, "radii", float_array(self.radii, "spheres.radii", (c.shape[0],), nonnegative=True))
        if self.velocities is not None:
            set_field(self, "velocities", float_array(self.velocities, "spheres.velocities", c.shape))

    def __len__(self) -> int:
        return self.centers.shape[0]


@dataclass(frozen=True, eq=False)
class PointCloud(Message):
    """Points (N, 3) m with an optional label."""

    points: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        set_field(self, "points", float_array(self.points, "clouds.points", (None, 3)))
        set_field(self, "name", check_str(self.name, "clouds.name"))


@dataclass(frozen=True, eq=False)
class ObstacleSet(Message):
    """Obstacles in ``frame`` ("base"): spheres and point clouds; replaces the previous set."""

    spheres: Spheres | None = None
    clouds: tuple[PointCloud, ...] = ()
    frame: str = "base"
    stamp_ns: int = 0
    sequence: int = 0

    def __post_init__(self) -> None:
        if self.spheres is not None and not isinstance(self.spheres, Spheres):
            raise InvalidArgumentError(f"spheres: expected Spheres or None, got {type(self.spheres).__name__}")
        clouds = as_tuple(self.clouds, "clouds")
        for i, c in enumerate(clouds):
            if not isinstance(c, PointCloud):
                raise InvalidArgumentError(f"clouds[{i}]: expected PointCloud, got {type(c).__name__}")
        set_field(self, "clouds", clouds)
        set_field(self, "frame", check_frame(self.frame, "frame"))
        set_field(self, "stamp_ns", check_stamp(self.stamp_ns, "stamp_ns"))
        set_field(self, "sequence", check_int(self.sequence, "sequence", 0, UINT64_MAX))

    def all_points(self) -> np.ndarray:
        """Every cloud point stacked, (N, 3) m float64."""
        if not self.clouds:
            return np.zeros((0, 3))
        return np.concatenate([c.points.astype(np.float64) for c in self.clouds])


@dataclass(frozen=True, eq=False)
class Goal(Message):
    """End-effector pose target in ``frame``: position (3,) m, unit quaternion (x, y, z, w)."""

    position: np.ndarray
    quaternion_xyzw: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    frame: str = "base"
    position_only: bool = False
    position_tolerance_m: float = 0.0
    orientation_tolerance_rad: float = 0.0
    stamp_ns: int = 0
    sequence: int = 0

    def __post_init__(self) -> None:
        set_field(self, "position", float_array(self.position, "position", (3,)))
        quat = float_array(self.quaternion_xyzw, "quaternion_xyzw", (4,))
        norm = float(np.linalg.norm(quat.astype(np.float64)))
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise InvalidArgumentError(f"quaternion_xyzw: norm {norm:.6g}, expected 1 ± {QUAT_NORM_TOL}")
        set_field(self, "quaternion_xyzw", quat)
        set_field(self, "frame", check_frame(self.frame, "frame"))
        set_field(self, "position_only", check_bool(self.position_only, "position_only"))
        set_field(self, "position_tolerance_m", check_float(self.position_tolerance_m, "position_tolerance_m", True))
        set_field(self, "orientation_tolerance_rad", check_float(self.orientation_tolerance_rad, "orientation_tolerance_rad", True))
        set_field(self, "stamp_ns", check_stamp(self.stamp_ns, "stamp_ns"))
        set_field(self, "sequence", check_int(self.sequence, "sequence", 0, UINT64_MAX))


# ---------------------------------------------------------------- server status


@dataclass(frozen=True, eq=False)
class LatencyStats(Message):
    """Latency summary over a recent window, seconds."""

    count: int = 0
    mean_s: float = 0.0
    p50_s: float = 0.0
    p90_s: float = 0.0
    p99_s: float = 0.0
    max_s: float = 0.0

    def __post_init__(self) -> None:
        set_field(self, "count", check_int(self.count, "count", 0, UINT64_MAX))
        for name in ("mean_s", "p50_s", "p90_s", "p99_s", "max_s"):
            set_field(self, name, check_float(getattr(self, name), name, nonnegative=True))

    @staticmethod
    def of(samples_s: np.ndarray | list[float]) -> "LatencyStats":
        """Summary of latency samples (s); empty → all zeros."""
        s = np.asarray(samples_s, dtype=np.float64)
        if s.size == 0:
            return LatencyStats()
        p50, p90, p99 = np.percentile(s, [50, 90, 99])
        return LatencyStats(int(s.size), float(s.mean()), float(p50), float(p90), float(p99), float(s.max()))


@dataclass(frozen=True, eq=False)
class ServerStatus(Message):
    """Health and identity of one distance server."""

    server_id: str
    robot: str = ""
    model_id: str = ""
    device: str = ""
    software_version: str = ""
    ready: bool = False
    uptime_s: float = 0.0
    requests_ok: int = 0
    requests_invalid: int = 0
    requests_failed: int = 0
    compute_latency: LatencyStats = field(default_factory=LatencyStats)
    dof: int = 0
    joint_names: tuple[str, ...] = ()
    link_names: tuple[str, ...] = ()
    limits: Limits = DEFAULT_LIMITS
    stamp_ns: int = 0
    requests_expired: int = 0  # (1.3) of requests_failed: answered TIMEOUT, the query's timeout_s passed
    requests_cancelled: int = 0  # (1.4) of requests_failed: answered CANCELLED, their client cancelled them

    def __post_init__(self) -> None:
        for name in ("server_id", "robot", "model_id", "device", "software_version"):
            set_field(self, name, check_str(getattr(self, name), name))
        set_field(self, "ready", check_bool(self.ready, "ready"))
        set_field(self, "uptime_s", check_float(self.uptime_s, "uptime_s", nonnegative=True))
        for name in ("requests_ok", "requests_invalid", "requests_failed", "requests_expired", "requests_cancelled"):
            set_field(self, name, check_int(getattr(self, name), name, 0, UINT64_MAX))
        if not isinstance(self.compute_latency, LatencyStats):
            raise InvalidArgumentError(f"compute_latency: expected LatencyStats, got {self.compute_latency!r}")
        if not isinstance(self.limits, Limits):
            raise InvalidArgumentError(f"limits: expected Limits, got {self.limits!r}")
        set_field(self, "dof", check_int(self.dof, "dof", 0, UINT32_MAX))
        set_field(self, "joint_names", tuple(check_str(n, "joint_names[]") for n in as_tuple(self.joint_names, "joint_names")))
        set_field(self, "link_names", tuple(check_str(n, "link_names[]") for n in as_tuple(self.link_names, "link_names")))
        set_field(self, "stamp_ns", check_stamp(self.stamp_ns, "stamp_ns"))


# ---------------------------------------------------------------- simulator episode control


@dataclass(frozen=True, eq=False)
class Reset(Message):
    """Reset the episode to ``positions`` (dof,) rad / ``velocities`` (dof,) rad/s (None = scenario start / zeros)."""

    positions: np.ndarray | None = None
    velocities: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.positions is None:
            if self.velocities is not None:
                raise InvalidArgumentError("reset.velocities: only allowed together with reset.positions")
            return
        p = float_array(self.positions, "reset.positions", (None,))
        if p.shape[0] < 1:
            raise InvalidArgumentError("reset.positions: expected at least one joint, got shape (0,)")
        set_field(self, "positions", p)
        if self.velocities is not None:
            set_field(self, "velocities", float_array(self.velocities, "reset.velocities", p.shape))


@dataclass(frozen=True, eq=False)
class LoadScenario(Message):
    """Load a scenario by ``name`` or from its file ``text`` (exactly one)."""

    name: str | None = None
    text: str | None = None

    def __post_init__(self) -> None:
        if (self.name is None) == (self.text is None):
            raise InvalidArgumentError("load_scenario: expected exactly one of name or text")
        if self.name is not None:
            set_field(self, "name", check_str(self.name, "load_scenario.name"))
            if not self.name:
                raise InvalidArgumentError("load_scenario.name: expected a non-empty name")
        else:
            set_field(self, "text", check_str(self.text, "load_scenario.text"))


@dataclass(frozen=True, eq=False)
class SetSeed(Message):
    seed: int

    def __post_init__(self) -> None:
        set_field(self, "seed", check_int(self.seed, "set_seed.seed", 0, UINT64_MAX))


@dataclass(frozen=True, eq=False)
class Step(Message):
    """Advance ``periods`` ≥ 1 control periods in lockstep."""

    periods: int = 1

    def __post_init__(self) -> None:
        set_field(self, "periods", check_int(self.periods, "step.periods", 1, UINT32_MAX))


@dataclass(frozen=True, eq=False)
class ReadMetrics(Message):
    pass


SimAction = Reset | LoadScenario | SetSeed | Step | ReadMetrics
SIM_ACTIONS = (Reset, LoadScenario, SetSeed, Step, ReadMetrics)


@dataclass(frozen=True, eq=False)
class SimControlRequest(Message):
    action: SimAction
    request_id: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.action, SIM_ACTIONS):
            names = ", ".join(a.__name__ for a in SIM_ACTIONS)
            raise InvalidArgumentError(f"action: got {self.action!r}, expected one of {names}")
        set_field(self, "request_id", check_int(self.request_id, "request_id", 0, UINT64_MAX))


@dataclass(frozen=True, eq=False)
class EpisodeMetrics(Message):
    """Episode summary: clearance (m, min over the episode; negative = penetration), collisions,
    goal reached and when (s of sim time), sim time (s) and control periods since reset."""

    scenario: str = ""
    seed: int = 0
    sim_time_s: float = 0.0
    steps: int = 0
    min_clearance_m: float | None = None
    collision_count: int = 0
    reached: bool = False
    time_to_goal_s: float | None = None
    stamp_ns: int = 0
    at_goal_since_s: float | None = None  # (1.2) while at the goal: its latest entry (s of sim time)
    self_collision_count: int = 0  # (1.5) self-collision events: two of the robot's links came into contact
    min_self_clearance_m: float | None = None  # (1.5) m: smallest distance between two links that can touch

    def __post_init__(self) -> None:
        set_field(self, "scenario", check_str(self.scenario, "scenario"))
        set_field(self, "seed", check_int(self.seed, "seed", 0, UINT64_MAX))
        set_field(self, "sim_time_s", check_float(self.sim_time_s, "sim_time_s", nonnegative=True))
        set_field(self, "steps", check_int(self.steps, "steps", 0, UINT64_MAX))
        if self.min_clearance_m is not None:
            set_field(self, "min_clearance_m", check_float(self.min_clearance_m, "min_clearance_m"))
        set_field(self, "collision_count", check_int(self.collision_count, "collision_count", 0, UINT32_MAX))
        set_field(self, "reached", check_bool(self.reached, "reached"))
        if self.reached != (self.time_to_goal_s is not None):
            raise InvalidArgumentError(
                f"time_to_goal_s: expected a value iff reached, got reached={self.reached}, "
                f"time_to_goal_s={self.time_to_goal_s!r}"
            )
        if self.time_to_goal_s is not None:
            set_field(self, "time_to_goal_s", check_float(self.time_to_goal_s, "time_to_goal_s", nonnegative=True))
        set_field(self, "stamp_ns", check_stamp(self.stamp_ns, "stamp_ns"))
        if self.at_goal_since_s is not None:
            since = check_float(self.at_goal_since_s, "at_goal_since_s", nonnegative=True)
            if not self.reached or since < self.time_to_goal_s or since > self.sim_time_s:
                raise InvalidArgumentError(
                    f"at_goal_since_s: {since} s, expected only when reached, within [time_to_goal_s, "
                    f"sim_time_s] = [{self.time_to_goal_s}, {self.sim_time_s}]"
                )
            set_field(self, "at_goal_since_s", since)
        set_field(self, "self_collision_count", check_int(self.self_collision_count, "self_collision_count", 0, UINT32_MAX))
        if self.min_self_clearance_m is not None:
            set_field(self, "min_self_clearance_m", check_float(self.min_self_clearance_m, "min_self_clearance_m"))


@dataclass(frozen=True, eq=False)
class SimControlReply(Message):
    """Result of a :class:`SimControlRequest`: state and metrics after the action, or ``error``."""

    request_id: int = 0
    error: ErrorInfo | None = None
    state: JointState | None = None
    metrics: EpisodeMetrics | None = None

    def __post_init__(self) -> None:
        set_field(self, "request_id", check_int(self.request_id, "request_id", 0, UINT64_MAX))
        for name, cls in (("error", ErrorInfo), ("state", JointState), ("metrics", EpisodeMetrics)):
            v = getattr(self, name)
            if v is not None and not isinstance(v, cls):
                raise InvalidArgumentError(f"{name}: expected {cls.__name__} or None, got {v!r}")
