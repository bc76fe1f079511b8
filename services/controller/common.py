"""Loop utilities shared by the controller services (QP-IK, MPPI); only :func:`run_control_loop`
imports Zenoh (:mod:`protocol`), when called.

* :class:`RateLoop` — a fixed-rate tick on absolute deadlines (no drift), counting overruns.
* :class:`StageTimer` — per-stage wall times (waiting for state, IDF query, solve, publish…)
  with percentiles over a bounded window and totals since start.
* :class:`Freshness` — when did an input last arrive; stale after a timeout.
* :class:`SafeStop` — the safe-stop state machine: which reasons hold now, when it stopped and
  resumed, how often and for how long.
* :class:`Reporter` — JSON reports, periodically and once at exit.
* :func:`install_stop_signals` — SIGINT/SIGTERM set an event instead of killing the loop.
* :class:`ClientProvider` — the controller cores' :class:`~idf.control.provider.DistanceProvider`
  over a :class:`protocol.IdfClient` (``min`` mode with gradients).
* :class:`PipelinedProvider` — overlaps tick t's distance query with tick t's solve, answering
  with the previous query corrected to first order.
* :func:`obstacle_points` — an ``ObstacleSet`` as query points, radii and velocities.
* :class:`Latest`, :func:`goal_from_message` — the latest message of a topic; a goal message as
  a :class:`~idf.control.tasks.PoseGoal` with its tolerances.
* :func:`run_control_loop` — the services' loop: inputs from the topics, one controller tick,
  one command out, reports, and the stand-still command at exit (Zenoh via :mod:`protocol`,
  imported there).

Clocks are ``time.monotonic`` seconds everywhere (``time.perf_counter`` for durations).
"""

from __future__ import annotations

import asyncio
import json
import signal
import sys
import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import IO, Callable, Iterator

import numpy as np

from idf.control.provider import MinDistances
from idf.control.tasks import PoseGoal, rotation_from_quaternion_xyzw
from idf.errors import ConfigError, IdfError

CLOCKS = ("realtime", "lockstep")  # a controller's pacing: its own rate, or one command per sim state
MIN_RATE_HZ = 200.0  # the paper's rate: a controller may not be configured slower


class RateLoop:
    """Ticks at ``rate_hz`` on absolute deadlines t₀ + i/rate.

    :meth:`sleep` waits for the next deadline: ``time.sleep`` until ``spin_s`` before it, then
    a busy wait (0 = never spin; spinning buys sub-100 µs accuracy at the cost of a core). A tick
    that ends after its successor's deadline is an overrun; the schedule then skips the missed
    deadlines instead of bursting to catch up.
    """

    def __init__(self, rate_hz: float, spin_s: float = 0.0, now: Callable[[], float] = time.monotonic):
        if not (np.isfinite(rate_hz) and rate_hz > 0):
            raise ConfigError(f"rate_hz: expected a positive rate in Hz, got {rate_hz!r}")
        if not (np.isfinite(spin_s) and spin_s >= 0):
            raise ConfigError(f"spin_s: expected a non-negative time in s, got {spin_s!r}")
        self.period = 1.0 / rate_hz
        self.spin_s = spin_s
        self._now = now
        self.restart()

    def restart(self) -> None:
        self._t0 = self._now()
        self._i = 0
        self.ticks = 0
        self.overruns = 0
        self.skipped = 0

    @property
    def next_deadline(self) -> float:
        return self._t0 + (self._i + 1) * self.period

    def sleep(self) -> None:
        """Block until the next deadline (returns at once after an overrun)."""
        self.ticks += 1
        self._i += 1
        deadline = self._t0 + self._i * self.period
        now = self._now()
        if now > deadline + self.period:  # missed at least one whole period
            self.overruns += 1
            missed = int((now - deadline) / self.period)
            self.skipped += missed
            self._i += missed
            return
        if now > deadline:
            self.overruns += 1
            return
        coarse = deadline - self.spin_s - now
        if coarse > 0:
            time.sleep(coarse)
        while self._now() < deadline:
            pass

    def achieved_hz(self) -> float:
        """Ticks per second since :meth:`restart`."""
        elapsed = self._now() - self._t0
        return self.ticks / elapsed if elapsed > 0 else 0.0


class StageTimer:
    """Wall time of named stages: ``with timer.stage("qp"): ...`` or :meth:`record`.

    Keeps the last ``window`` samples per stage for percentiles, plus count and total since
    start (or the last :meth:`reset`).
    """

    def __init__(self, window: int = 10_000):
        if window < 1:
            raise ConfigError(f"window: expected ≥ 1 samples, got {window!r}")
        self.window = window
        self._samples: dict[str, deque[float]] = {}
        self._count: dict[str, int] = {}
        self._total: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.record(name, time.perf_counter() - t0)

    def record(self, name: str, seconds: float) -> None:
        if name not in self._samples:
            self._samples[name] = deque(maxlen=self.window)
            self._count[name] = 0
            self._total[name] = 0.0
        self._samples[name].append(seconds)
        self._count[name] += 1
        self._total[name] += seconds

    def reset(self) -> None:
        self._samples.clear()
        self._count.clear()
        self._total.clear()

    def summary(self) -> dict[str, dict[str, float]]:
        """Per stage: count and mean since start; p50/p90/p99/max (ms) over the window."""
        out = {}
        for name, buf in self._samples.items():
            a = np.fromiter(buf, float, len(buf)) * 1e3
            p50, p90, p99 = np.percentile(a, [50, 90, 99]) if len(a) else (np.nan,) * 3
            out[name] = {
                "count": self._count[name],
                "mean_ms": self._total[name] / self._count[name] * 1e3,
                "p50_ms": float(p50), "p90_ms": float(p90), "p99_ms": float(p99),
                "max_ms": float(a.max()) if len(a) else float("nan"),
            }
        return out


class Freshness:
    """Arrival time of the latest value of an input; stale once older than ``timeout_s``."""

    def __init__(self, name: str, timeout_s: float, now: Callable[[], float] = time.monotonic):
        if not (np.isfinite(timeout_s) and timeout_s > 0):
            raise ConfigError(f"{name} timeout: expected a positive time in s, got {timeout_s!r}")
        self.name, self.timeout_s, self._now = name, timeout_s, now
        self.last: float | None = None

    def mark(self, t: float | None = None) -> None:
        self.last = self._now() if t is None else t

    def age(self, now: float | None = None) -> float:
        """Seconds since the last value (``inf`` before the first)."""
        if self.last is None:
            return float("inf")
        return (self._now() if now is None else now) - self.last

    def fresh(self, now: float | None = None) -> bool:
        return self.age(now) <= self.timeout_s


@dataclass
class SafeStop:
    """Which reasons hold the robot stopped; records every stop/resume transition.

    ``update(reasons)`` once per tick with the set of current reasons (e.g. ``{"state_stale"}``,
    ``{"idf_timeout"}``, ``{"qp_failed"}``); it returns True while stopped. A stop lasts from
    the first tick with a reason to the first tick without one.
    """

    log: Callable[[str], None] | None = None
    now: Callable[[], float] = time.monotonic
    active: frozenset = frozenset()
    stops: int = 0
    ticks_stopped: int = 0
    by_reason: dict = field(default_factory=dict)  # reason -> ticks it held
    stopped_s: float = 0.0
    _since: float | None = None

    def update(self, reasons: set[str] | frozenset[str]) -> bool:
        reasons = frozenset(reasons)
        t = self.now()
        if reasons and not self.active:
            self.stops += 1
            self._since = t
            self._say(f"safe-stop: {', '.join(sorted(reasons))}")
        elif self.active and not reasons:
            self.stopped_s += t - (self._since or t)
            self._since = None
            self._say(f"resumed after {', '.join(sorted(self.active))}")
        elif reasons != self.active:
            self._say(f"safe-stop reasons now: {', '.join(sorted(reasons))}")
        self.active = reasons
        if reasons:
            self.ticks_stopped += 1
            for r in reasons:
                self.by_reason[r] = self.by_reason.get(r, 0) + 1
        return bool(reasons)

    @property
    def stopped(self) -> bool:
        return bool(self.active)

    def summary(self) -> dict:
        ongoing = self.now() - self._since if self._since is not None else 0.0
        return {"stopped": self.stopped, "reasons": sorted(self.active), "stops": self.stops,
                "ticks_stopped": self.ticks_stopped, "ticks_by_reason": dict(self.by_reason),
                "stopped_s": self.stopped_s + ongoing}

    def _say(self, msg: str) -> None:
        if self.log is not None:
            self.log(msg)


class Reporter:
    """Writes one JSON object per line: every ``interval_s`` (0: never) and at exit."""

    def __init__(self, make_report: Callable[[], dict], interval_s: float = 1.0,
                 stream: IO[str] | None = None, now: Callable[[], float] = time.monotonic):
        if not (np.isfinite(interval_s) and interval_s >= 0):
            raise ConfigError(f"report interval: expected a time ≥ 0 s, got {interval_s!r}")
        self._make, self.interval_s, self._now = make_report, interval_s, now
        self.stream = stream if stream is not None else sys.stderr
        self._next = self._now() + interval_s

    def maybe(self) -> None:
        """Report if the interval has passed (cheap to call every tick)."""
        if self.interval_s > 0 and self._now() >= self._next:
            self._next = self._now() + self.interval_s
            self.emit({"event": "periodic"})

    def emit(self, extra: dict | None = None, stream: IO[str] | None = None) -> dict:
        rep = dict(extra or {}) | self._make()
        out = self.stream if stream is None else stream
        out.write(json.dumps(rep, default=_json_default) + "\n")
        out.flush()
        return rep


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def open_output(path: str | None, flag: str) -> IO[str] | None:
    """``path`` opened for writing now, before the run: a bad path is a ConfigError naming the flag
    at start, not a traceback at exit that loses the report (None: no file asked for)."""
    if not path:
        return None
    try:
        return open(path, "w")
    except OSError as exc:
        raise ConfigError(f"{flag}: cannot write {path!r} ({exc.strerror or exc})") from None


def install_stop_signals(event: threading.Event | None = None) -> threading.Event:
    """SIGINT and SIGTERM set (and return) ``event``; the loop checks it and exits cleanly."""
    event = event or threading.Event()

    def handler(signum, frame):  # noqa: ARG001 - signal API
        event.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return event


def log_line(name: str) -> Callable[[str], None]:
    """A logger printing ``[name] message`` to stderr."""
    def log(msg: str) -> None:
        print(f"[{name}] {msg}", file=sys.stderr, flush=True)
    return log


class ClientProvider:
    """:class:`~idf.control.provider.DistanceProvider` over the distance service.

    ``client`` is a :class:`protocol.IdfClient`; each call is one ``min`` query bounded by
    ``timeout_s`` and raises the protocol's typed errors (``RequestTimeoutError``,
    ``UnavailableError``, …: all :class:`~idf.errors.IdfError`). The last round trip and server
    compute time are kept in ``last_latency_s`` / ``last_compute_s``.
    """

    def __init__(self, client, timeout_s: float):
        if not (np.isfinite(timeout_s) and timeout_s > 0):
            raise ConfigError(f"idf timeout: expected a positive time in s, got {timeout_s!r}")
        self.client, self.timeout_s = client, timeout_s
        self.last_latency_s = float("nan")
        self.last_compute_s = float("nan")
        self.model_id = ""
        self._loops = threading.local()  # an asyncio loop per calling thread, kept

    def _event_loop(self) -> asyncio.AbstractEventLoop:
        """This thread's event loop for the gathered queries, created once: ``asyncio.run`` per
        call cost 35–150 ms more on the main thread here (6 × 100-state queries over Zenoh, 2-core
        VM: 53 ms p50 against 15 ms on a kept loop, on a worker thread, or with a non-default SIGINT
        handler, for which asyncio.run installs none of its own)."""
        loop = getattr(self._loops, "loop", None)
        if loop is None or loop.is_closed():
            loop = self._loops.loop = asyncio.new_event_loop()
        return loop

    def min_distances(self, q, points, radii=None, gradients=True) -> MinDistances:
        r = self.client.query(np.atleast_2d(q), points, mode="min", gradients=gradients, radii=radii,
                              timeout=self.timeout_s)
        self.last_latency_s, self.last_compute_s, self.model_id = r.latency_s, r.compute_time_s, r.model_id
        grads = None if r.gradients is None else np.asarray(r.gradients, np.float64)
        return MinDistances(np.asarray(r.distances, np.float64), np.asarray(r.argmin), grads)

    def min_distance_values(self, q, points, radii=None) -> np.ndarray:
        """(B, K) float32 m: the min over points only — the reply carries no arg-mins (half the
        bytes of :meth:`min_distances` without gradients; MPPI's rollout queries)."""
        r = self.client.query(np.atleast_2d(q), points, mode="min", radii=radii, timeout=self.timeout_s, argmin=False)
        self.last_latency_s, self.last_compute_s, self.model_id = r.latency_s, r.compute_time_s, r.model_id
        return np.asarray(r.distances, np.float32)

    def min_distance_values_many(self, groups, radii=None) -> list[np.ndarray]:
        """:meth:`min_distance_values` for several (q (B_i, dof), points (P, 3)) groups sharing the
        radii, all in flight at once (the server takes the queued ones in one batch): a list of
        (B_i, K) float32 m, in order. ``last_latency_s`` is the whole wait, ``last_compute_s`` the
        server's compute summed. It returns (or raises the first failing query's error) only when
        every query has ended, so none is left in flight behind it."""
        async def all_of():
            return await asyncio.gather(*(self.client.query_async(np.atleast_2d(q), pts, mode="min", radii=radii,
                                                                  timeout=self.timeout_s, argmin=False)
                                          for q, pts in groups), return_exceptions=True)

        t0 = time.perf_counter()
        rs = self._event_loop().run_until_complete(all_of())
        for r in rs:
            if isinstance(r, BaseException):
                raise r
        self.last_latency_s = time.perf_counter() - t0
        self.last_compute_s = float(sum(r.compute_time_s for r in rs))
        self.model_id = rs[-1].model_id if rs else self.model_id
        return [np.asarray(r.distances, np.float32) for r in rs]

    def grid_distances(self, q, points, radii=None, gradients=True) -> tuple[np.ndarray, np.ndarray | None]:
        """Every (configuration, point) pair, one ``grid`` query: distances (B, P, K) m (Γ − r)
        and gradients (B, P, K, dof) m/rad (None when not requested)."""
        r = self.client.query(np.atleast_2d(q), points, mode="grid", gradients=gradients, radii=radii,
                              timeout=self.timeout_s)
        self.last_latency_s, self.last_compute_s, self.model_id = r.latency_s, r.compute_time_s, r.model_id
        grads = None if r.gradients is None else np.asarray(r.gradients, np.float64)
        return np.asarray(r.distances, np.float64), grads


class PipelinedProvider:
    """A distance provider that hides the query round trip (``min`` and ``grid`` queries).

    ``min_distances(q, points, …)`` / ``grid_distances(q, points, …)`` send the query for ``q`` on
    a worker thread and return the latest completed answer of the same kind, for an earlier
    configuration q', moved to first order to ``q``: Γ(q) ≈ Γ(q') + ∂Γ/∂q(q') · (q − q'),
    gradients kept. That answer is used while it is at most ``max_age_s`` old (from when it was
    asked) and was asked for as many points (the arg-min / point indices must match); otherwise the
    call waits for the query in flight and uses it if it is at most ``timeout_s`` old, like a plain
    query: the first call, the first after a failure and every call while round trips exceed
    ``max_age_s`` are synchronous. Obstacle motion since q' is not corrected here: the QP's speed
    term covers it up to speed × age (1 mm at 0.5 m/s and 2 ms). Raises the underlying provider's
    error, or ``RequestTimeoutError``, when no usable answer comes.
    """

    def __init__(self, provider, max_age_s: float, timeout_s: float, now: Callable[[], float] = time.monotonic):
        for name, v in (("max_age_s", max_age_s), ("timeout_s", timeout_s)):
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"{name}: expected a positive time in s, got {v!r}")
        self.provider, self.max_age_s, self.timeout_s, self._now = provider, max_age_s, timeout_s, now
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="idf-pipeline")
        self._inflight: dict[str, tuple[Future, np.ndarray, int, float]] = {}  # per kind: "min", "grid"
        self._answer: dict[str, tuple[object, np.ndarray, int, float]] = {}
        self.blocked = 0  # calls that waited for their own answer
        self.last_age_s = float("nan")

    def _take(self, kind: str, wait_s: float) -> BaseException | None:
        """Collect the ``kind`` query in flight if it finishes within ``wait_s``; its error, if any."""
        fut, q, n, t = self._inflight[kind]
        if not wait([fut], timeout=wait_s).done:
            return None
        del self._inflight[kind]
        try:
            answer = fut.result()
        except Exception as exc:  # noqa: BLE001 - handed to the caller
            return exc
        self._answer[kind] = (answer, q, n, t)
        return None

    def _usable(self, kind: str, n_points: int, max_age_s: float) -> bool:
        a = self._answer.get(kind)
        return a is not None and a[2] == n_points and self._now() - a[3] <= max_age_s

    def _pipelined(self, kind: str, call: Callable, q, points, radii, gradients: bool):
        """(answer, q') of the freshest usable ``kind`` answer, after starting the next query."""
        if not gradients:
            raise IdfError("PipelinedProvider: gradients are required for its first-order correction")
        q = np.atleast_2d(np.asarray(q, np.float64))
        inflight = self._inflight.get(kind)
        error = self._take(kind, 0.0) if inflight is not None and inflight[0].done() else None
        if kind not in self._inflight:
            self._inflight[kind] = (self._pool.submit(call, q, points, radii, True), q, len(points), self._now())
        if not self._usable(kind, len(points), self.max_age_s):
            self.blocked += 1
            error = self._take(kind, max(self.timeout_s - (self._now() - self._inflight[kind][3]), 0.0)) or error
            if not self._usable(kind, len(points), self.timeout_s):  # what we waited for: as a plain query
                if error is not None:
                    raise error
                from protocol.errors import RequestTimeoutError

                raise RequestTimeoutError(f"pipelined distance query: no usable answer within {self.timeout_s} s")
        answer, q_asked, _, t_asked = self._answer[kind]
        self.last_age_s = self._now() - t_asked
        return answer, q - q_asked

    def min_distances(self, q, points, radii=None, gradients=True) -> MinDistances:
        md, dq = self._pipelined("min", self.provider.min_distances, q, points, radii, gradients)
        return MinDistances(md.distances + np.einsum("bkj,bj->bk", md.gradients, dq), md.argmin, md.gradients)

    def grid_distances(self, q, points, radii=None, gradients=True) -> tuple[np.ndarray, np.ndarray]:
        (d, g), dq = self._pipelined("grid", self.provider.grid_distances, q, points, radii, gradients)
        return d + np.einsum("bpkj,bj->bpk", g, dq), g

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


def obstacle_points(obstacles) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (P, 3) m, radii (P,) m and velocities (P, 3) m/s of a ``protocol.ObstacleSet``.

    Spheres first (their radius and velocity, zeros where the message gives none), then every
    cloud point (radius 0, static). ``None`` gives empty arrays. Speed bounds (QP-IK's stale
    obstacle margins) are the velocities' norms.
    """
    pts, rad, vel = [np.zeros((0, 3))], [np.zeros(0)], [np.zeros((0, 3))]
    if obstacles is not None:
        sph = obstacles.spheres
        if sph is not None and len(sph):
            pts.append(np.asarray(sph.centers, np.float64))
            rad.append(np.asarray(sph.radii, np.float64))
            v = sph.velocities
            vel.append(np.zeros((len(sph), 3)) if v is None else np.asarray(v, np.float64).reshape(len(sph), 3))
        cloud = obstacles.all_points()
        if len(cloud):
            pts.append(cloud)
            rad.append(np.zeros(len(cloud)))
            vel.append(np.zeros((len(cloud), 3)))
    return np.concatenate(pts), np.concatenate(rad), np.concatenate(vel)


def goal_from_message(msg, default_position_tolerance: float = 0.01,
                      default_orientation_tolerance: float = 0.1) -> tuple[PoseGoal, float, float]:
    """A ``protocol.Goal`` (base frame) as a :class:`PoseGoal` and its tolerances (m, rad); the
    defaults stand in for tolerances the message leaves at 0."""
    rot = None if msg.position_only else rotation_from_quaternion_xyzw(msg.quaternion_xyzw)
    return (PoseGoal(np.asarray(msg.position, np.float64), rot),
            msg.position_tolerance_m or default_position_tolerance,
            msg.orientation_tolerance_rad or default_orientation_tolerance)


class Latest:
    """Latest message of a topic and its arrival time (``time.monotonic`` s); thread safe."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.msg = None
        self.t: float | None = None
        self.count = 0

    def put(self, msg) -> None:
        with self._cond:
            self.msg, self.t = msg, time.monotonic()
            self.count += 1
            self._cond.notify_all()

    def get(self) -> tuple[object, float | None, int]:
        with self._cond:
            return self.msg, self.t, self.count

    def wait_newer(self, count: int, timeout: float) -> bool:
        """Wait until more than ``count`` messages arrived (True) or ``timeout`` s passed."""
        with self._cond:
            return self._cond.wait_for(lambda: self.count > count, timeout)

    def wait_sequence(self, sequence: int, timeout: float) -> bool:
        """Wait until the latest message's ``sequence`` is at least ``sequence`` (True; at once
        for 0, "not told") or ``timeout`` s passed (False)."""
        with self._cond:
            return sequence <= 0 or self._cond.wait_for(
                lambda: self.msg is not None and self.msg.sequence >= sequence, timeout)

    def age(self, now: float) -> float:
        return float("inf") if self.t is None else now - self.t


def run_control_loop(cfg, session, keys, ctrl, client: ClientProvider, *, name: str,
                     loop: RateLoop | None, to_command: Callable, report_extra: Callable[[], dict],
                     log: Callable[[str], None], running: str, stop: threading.Event) -> dict:
    """Serve ``ctrl`` until ``stop`` is set or ``cfg.duration_s`` passed; the final report.

    ``cfg`` has the fields the services share (``clock``, ``state_timeout_s``,
    ``obstacle_timeout_s``, ``report_interval_s``, ``duration_s``, ``controller_id``); ``ctrl``
    has ``robot``, ``timer``, ``counts``, ``set_goal(msg)``, ``tick(state, state_fresh,
    obstacles, obstacles_fresh)`` and ``report()``. ``to_command(result, state)`` turns a tick's
    result into ``(values, mode, stamp_ns)``. ``loop`` paces realtime ticks (None: free-running,
    or lockstep, where every new state gets one command). ``report_extra()`` adds the
    controller's keys to each report; ``running`` is logged once the topics are up.
    """
    from protocol import JointCommand, Topics, declare_alive

    lockstep = cfg.clock == "lockstep"
    dof = ctrl.robot.dof
    topics = Topics(session, keys=keys, dof=dof)
    state_in, obstacles_in, goal_in = Latest(), Latest(), Latest()
    obstacles_sub = topics.obstacles_subscriber(obstacles_in.put, queue_size=1)
    subs = [topics.state_subscriber(state_in.put, queue_size=1), obstacles_sub,
            topics.goal_subscriber(goal_in.put, queue_size=1)]
    commands = topics.command_publisher()
    token = declare_alive(session, keys, "controller", cfg.controller_id)
    t_start = time.monotonic()
    window = {"t": t_start, "ticks": 0, "hz": 0.0}
    seq = 0

    def report() -> dict:
        now = time.monotonic()
        ticks = ctrl.counts["ticks"]
        if now - window["t"] >= 0.5 * max(cfg.report_interval_s, 0.2):
            window["hz"] = (ticks - window["ticks"]) / (now - window["t"])
            window["t"], window["ticks"] = now, ticks
        elapsed = now - t_start
        return ({"controller": name, "id": cfg.controller_id, "clock": cfg.clock, "uptime_s": elapsed,
                 "control_rate_hz": ticks / elapsed if elapsed > 0 else 0.0,
                 "control_rate_hz_recent": window["hz"], "overruns": loop.overruns if loop else 0}
                | report_extra()
                | {"idf_latency_ms": client.last_latency_s * 1e3, "idf_compute_ms": client.last_compute_s * 1e3,
                   "model_id": client.model_id, "commands": seq, "obstacles_rejected": obstacles_sub.rejected}
                | ctrl.report())

    reporter = Reporter(report, cfg.report_interval_s, sys.stderr)
    log(running)
    seen_state, seen_goal = 0, 0
    answered = None  # lockstep: (state sequence, values, mode, stamp_ns) of the last answer
    # lockstep states answered without their obstacles/goal (the wait timed out), and states the
    # sim re-published, answered again as before
    ctrl.counts.update(unsynced_states=0, repeated_answers=0)
    reported_rejection = False
    deadline = t_start + cfg.duration_s if cfg.duration_s > 0 else float("inf")
    try:
        while not stop.is_set() and time.monotonic() < deadline:
            t0 = time.perf_counter()
            with ctrl.timer.stage("state"):
                if lockstep:
                    state_in.wait_newer(seen_state, cfg.state_timeout_s)
                state, _, count = state_in.get()
                repeat = lockstep and state is not None and answered is not None and state.sequence == answered[0]
                if lockstep and state is not None and count > seen_state and not repeat:
                    # the obstacles and goal of this state's instant, which the simulator sent
                    # before it on other keys (SPEC 6.8 "Lockstep"): runs repeat bit for bit
                    t_sync = time.monotonic() + cfg.state_timeout_s
                    synced = obstacles_in.wait_sequence(state.obstacles_sequence, cfg.state_timeout_s)
                    synced &= goal_in.wait_sequence(state.goal_sequence, max(0.0, t_sync - time.monotonic()))
                    if not synced:
                        ctrl.counts["unsynced_states"] += 1
            now = time.monotonic()
            fresh = count > seen_state if lockstep else state_in.age(now) <= cfg.state_timeout_s
            seen_state = count
            goal_msg, _, goal_count = goal_in.get()
            if goal_count != seen_goal:
                seen_goal = goal_count
                ctrl.set_goal(goal_msg)
            obstacles, _, _ = obstacles_in.get()
            # the newest obstacle message refused (too large, malformed): what we hold is not the
            # scene any more, whatever the timeout — safe stop until a valid one arrives
            rejected = obstacles_sub.latest_rejected
            if rejected and not reported_rejection:
                log(f"obstacles rejected, stopping until a valid set arrives: {obstacles_sub.last_error}")
            reported_rejection = rejected
            obstacles_fresh = not rejected and (
                cfg.obstacle_timeout_s <= 0 or obstacles_in.age(now) <= cfg.obstacle_timeout_s)
            if repeat and fresh:
                # the simulator re-published a state already answered (it heard no answer for
                # republish_s): the same answer again, not a new iteration, which would advance
                # the controller's own state (policy, sampler) and make the run unrepeatable
                _, values, mode, stamp_ns = answered
                ctrl.counts["repeated_answers"] += 1
            else:
                values, mode, stamp_ns = to_command(ctrl.tick(state, fresh, obstacles, obstacles_fresh), state)
                if lockstep and fresh:
                    answered = (state.sequence, values, mode, stamp_ns)
            with ctrl.timer.stage("publish"):
                seq += 1
                commands.put(JointCommand(values=values, mode=mode, stamp_ns=stamp_ns, sequence=seq,
                                          state_sequence=state.sequence if state is not None else 0))
            ctrl.timer.record("tick", time.perf_counter() - t0)
            reporter.maybe()
            if loop is not None:
                loop.sleep()
    finally:
        if not lockstep:  # leave the robot commanded to stand still (lockstep: sim time stops)
            try:
                commands.put(JointCommand(values=np.zeros(dof), mode="velocity",
                                          stamp_ns=time.time_ns(), sequence=seq + 1))
            except Exception as exc:  # noqa: BLE001 - the session may be closing
                log(f"final zero command not sent: {exc}")
        final = reporter.emit({"event": "final"}, stream=sys.stdout)
        token.undeclare()
        for s in subs:
            s.close()
        commands.close()
    return final
