"""Typed publish/subscribe of state, commands, obstacles, goals and episode metrics.

>>> topics = Topics(session, robot="panda")
>>> states = topics.state_subscriber()             # keeps the latest, queues the rest
>>> commands = topics.command_publisher()
>>> s = states.recv(timeout=1.0)                   # JointState
>>> commands.put(JointCommand(values=qd, state_sequence=s.sequence))

Subscribers decode and validate every sample; an invalid one is counted (``rejected``,
``last_error``) and skipped, never raised into Zenoh's thread. State and commands are sent
``express`` at real-time priority; everything else at data priority. All are reliable.
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import Callable, Generic, TypeVar

import zenoh

from protocol.codec import DEFAULT_DOF, decode, encode
from protocol.errors import InvalidArgumentError, ProtocolError, RequestTimeoutError
from protocol.keys import DEFAULT_NAMESPACE, DEFAULT_ROBOT, Keys
from protocol.limits import DEFAULT_LIMITS, Limits
from protocol.messages import EpisodeMetrics, Goal, JointCommand, JointState, Message, ObstacleSet
from protocol.transport import encoding_for

log = logging.getLogger("protocol.topics")

M = TypeVar("M", bound=Message)


class Publisher(Generic[M]):
    """Publishes messages of one type on one key."""

    def __init__(self, session: zenoh.Session, key: str, cls: type[M], *, realtime: bool = False):
        self.key, self.cls = key, cls
        self._pub = session.declare_publisher(
            key, encoding=encoding_for(cls),
            priority=zenoh.Priority.REAL_TIME if realtime else zenoh.Priority.DATA,
            express=realtime, reliability=zenoh.Reliability.RELIABLE,
        )

    def put(self, msg: M) -> None:
        if not isinstance(msg, self.cls):
            raise InvalidArgumentError(f"{self.key}: expected a {self.cls.__name__}, got {type(msg).__name__}")
        self._pub.put(encode(msg))

    def close(self) -> None:
        self._pub.undeclare()

    def __enter__(self) -> "Publisher[M]":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Subscriber(Generic[M]):
    """Receives messages of one type: ``latest()``, ``recv(timeout)`` and/or a callback.

    The queue keeps the newest ``queue_size`` messages (older ones are dropped, counted in
    ``dropped``). ``callback(msg)`` runs on a Zenoh callback thread: keep it short.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        cls: type[M],
        callback: Callable[[M], None] | None = None,
        *,
        dof: int | None = DEFAULT_DOF,
        limits: Limits = DEFAULT_LIMITS,
        queue_size: int = 16,
    ):
        self.key, self.cls = key, cls
        self._callback, self._dof, self._limits = callback, dof, limits
        self._queue: queue.Queue[M] = queue.Queue(maxsize=queue_size)
        self._lock = threading.Lock()
        self._latest: M | None = None
        self.received = 0
        self.rejected = 0
        self.dropped = 0
        self.last_error: ProtocolError | None = None
        self.latest_rejected = False  # the newest sample was refused (``latest()`` is older than it)
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), self.cls, dof=self._dof, limits=self._limits)
        except ProtocolError as exc:
            with self._lock:
                self.rejected += 1
                self.last_error = exc
                self.latest_rejected = True
            log.warning("%s: rejected a sample: %s", self.key, exc)
            return
        with self._lock:
            self.received += 1
            self._latest = msg
            self.latest_rejected = False
            while True:
                try:
                    self._queue.put_nowait(msg)
                    break
                except queue.Full:
                    try:
                        self._queue.get_nowait()
                        self.dropped += 1
                    except queue.Empty:
                        pass
        if self._callback is not None:
            try:
                self._callback(msg)
            except Exception:  # noqa: BLE001 - a user bug must not kill the subscriber
                log.exception("%s: callback failed", self.key)

    def latest(self) -> M | None:
        """The most recent valid message (None before the first)."""
        return self._latest

    def recv(self, timeout: float = 1.0) -> M:
        """The oldest queued message, waiting up to ``timeout`` s (RequestTimeoutError)."""
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            raise RequestTimeoutError(f"{self.key}: no {self.cls.__name__} within {timeout} s") from None

    def drain(self) -> list[M]:
        """Every queued message, oldest first, without waiting."""
        out = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> "Subscriber[M]":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Topics:
    """Publishers and subscribers of one robot's topics, keys and payloads built for you."""

    def __init__(
        self,
        session: zenoh.Session,
        robot: str = DEFAULT_ROBOT,
        namespace: str = DEFAULT_NAMESPACE,
        *,
        keys: Keys | None = None,
        dof: int | None = DEFAULT_DOF,
        limits: Limits = DEFAULT_LIMITS,
    ):
        self.session = session
        self.keys = keys or Keys(robot, namespace)
        self.dof, self.limits = dof, limits

    def _sub(self, key: str, cls: type[M], callback: Callable[[M], None] | None, queue_size: int) -> Subscriber[M]:
        return Subscriber(self.session, key, cls, callback, dof=self.dof, limits=self.limits, queue_size=queue_size)

    def state_publisher(self) -> Publisher[JointState]:
        return Publisher(self.session, self.keys.state, JointState, realtime=True)

    def state_subscriber(self, callback: Callable[[JointState], None] | None = None, queue_size: int = 16) -> Subscriber[JointState]:
        return self._sub(self.keys.state, JointState, callback, queue_size)

    def command_publisher(self) -> Publisher[JointCommand]:
        return Publisher(self.session, self.keys.command, JointCommand, realtime=True)

    def command_subscriber(self, callback: Callable[[JointCommand], None] | None = None, queue_size: int = 16) -> Subscriber[JointCommand]:
        return self._sub(self.keys.command, JointCommand, callback, queue_size)

    def obstacles_publisher(self) -> Publisher[ObstacleSet]:
        return Publisher(self.session, self.keys.obstacles, ObstacleSet)

    def obstacles_subscriber(self, callback: Callable[[ObstacleSet], None] | None = None, queue_size: int = 4) -> Subscriber[ObstacleSet]:
        return self._sub(self.keys.obstacles, ObstacleSet, callback, queue_size)

    def goal_publisher(self) -> Publisher[Goal]:
        return Publisher(self.session, self.keys.goal, Goal)

    def goal_subscriber(self, callback: Callable[[Goal], None] | None = None, queue_size: int = 4) -> Subscriber[Goal]:
        return self._sub(self.keys.goal, Goal, callback, queue_size)

    def metrics_publisher(self) -> Publisher[EpisodeMetrics]:
        return Publisher(self.session, self.keys.sim_metrics, EpisodeMetrics)

    def metrics_subscriber(self, callback: Callable[[EpisodeMetrics], None] | None = None, queue_size: int = 16) -> Subscriber[EpisodeMetrics]:
        return self._sub(self.keys.sim_metrics, EpisodeMetrics, callback, queue_size)
