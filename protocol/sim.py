"""Simulator episode control over ``<ns>/<robot>/sim/control`` (SPEC.md, "Simulator control").

Client: :class:`SimClient` (``reset``, ``load_scenario``, ``set_seed``, ``step``, ``metrics``),
each returning the :class:`SimControlReply` (state and metrics after the action) or raising the
simulator's error code. Server: :func:`serve_sim_control` runs ``handler(SimControlRequest) ->
SimControlReply`` on a worker thread (a long ``step`` never blocks Zenoh) and turns exceptions
into error replies.
"""

from __future__ import annotations

import itertools
import logging
import random
import time

import numpy as np
import zenoh

from protocol.codec import DEFAULT_DOF, decode, encode
from protocol.errors import ErrorCode, InternalError, MalformedError, ProtocolError, code_of, error_for
from protocol.keys import DEFAULT_NAMESPACE, DEFAULT_ROBOT, Keys
from protocol.limits import DEFAULT_LIMITS, Limits
from protocol.messages import (
    ErrorInfo,
    LoadScenario,
    ReadMetrics,
    Reset,
    SetSeed,
    SimAction,
    SimControlReply,
    SimControlRequest,
    Step,
)
from protocol.transport import QueryWorker, ReplyData, check_first_reply, check_timeout, encoding_for, payload_bytes

log = logging.getLogger("protocol.sim")
_REQUEST_ENCODING = encoding_for(SimControlRequest)
_REPLY_ENCODING = encoding_for(SimControlReply)


class SimClient:
    """Drive the simulator's episode: every call blocks until the simulator replied."""

    def __init__(
        self,
        session: zenoh.Session,
        robot: str = DEFAULT_ROBOT,
        namespace: str = DEFAULT_NAMESPACE,
        *,
        keys: Keys | None = None,
        dof: int | None = DEFAULT_DOF,
    ):
        self.session = session
        self.keys = keys or Keys(robot, namespace)
        self.dof = dof
        self._ids = itertools.count(random.getrandbits(32) << 16)

    def request(self, action: SimAction, timeout: float = 5.0) -> SimControlReply:
        """Send one action; raises the simulator's error (typed) or Unavailable/RequestTimeout."""
        check_timeout(timeout)
        req = SimControlRequest(action=action, request_id=next(self._ids) & ((1 << 64) - 1))
        key = self.keys.sim_control
        t0 = time.perf_counter()
        first = None
        for reply in self.session.get(key, payload=encode(req), encoding=_REQUEST_ENCODING,
                                      timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE):
            first = ReplyData.of(reply)
            break
        first = check_first_reply(first, time.perf_counter() - t0, timeout, key, req.request_id)
        reply = decode(first.payload, SimControlReply, dof=self.dof)
        if reply.error is not None:
            raise error_for(reply.error.code, reply.error.message, reply.request_id)
        if not first.ok:
            raise MalformedError(f"{key}: error reply without an error field", req.request_id)
        if reply.request_id != req.request_id:
            raise InternalError(f"{key}: reply for request {reply.request_id}, expected {req.request_id}")
        return reply

    def reset(self, positions: np.ndarray | None = None, velocities: np.ndarray | None = None,
              timeout: float = 5.0) -> SimControlReply:
        """Reset to ``positions`` (dof,) rad and ``velocities`` (dof,) rad/s (None: the scenario's start, zeros)."""
        return self.request(Reset(positions, velocities), timeout)

    def load_scenario(self, name: str | None = None, text: str | None = None, timeout: float = 10.0) -> SimControlReply:
        """Load a scenario by name or from its text (exactly one); the episode restarts."""
        return self.request(LoadScenario(name, text), timeout)

    def set_seed(self, seed: int, timeout: float = 5.0) -> SimControlReply:
        return self.request(SetSeed(seed), timeout)

    def step(self, periods: int = 1, timeout: float = 10.0) -> SimControlReply:
        """Advance ``periods`` control periods in lockstep (the reply comes after the last)."""
        return self.request(Step(periods), timeout)

    def metrics(self, timeout: float = 5.0) -> SimControlReply:
        return self.request(ReadMetrics(), timeout)


class SimControlService:
    """The simulator side of ``sim/control`` (see the module docstring)."""

    def __init__(self, session: zenoh.Session, keys: Keys, handler, *, dof: int | None = DEFAULT_DOF,
                 limits: Limits = DEFAULT_LIMITS, queue_size: int = 8):
        self.keys, self._handler, self._dof, self._limits = keys, handler, dof, limits
        self._worker = QueryWorker(session, keys.sim_control, self._handle, self._reject,
                                   queue_size=queue_size, name="idf-sim-control")

    def _error(self, query: zenoh.Query, code: ErrorCode, message: str, request_id: int) -> None:
        reply = SimControlReply(request_id=request_id, error=ErrorInfo(code, message))
        query.reply_err(encode(reply), encoding=_REPLY_ENCODING)

    def _reject(self, query: zenoh.Query, reason: str) -> None:
        self._error(query, ErrorCode.UNAVAILABLE, reason, 0)

    def _handle(self, queries: list[zenoh.Query], received: list[float]) -> None:  # (no deadlines here)
        for zq in queries:
            request_id = 0
            try:
                req = decode(payload_bytes(zq), SimControlRequest, dof=self._dof, limits=self._limits)
                request_id = req.request_id
                reply = self._handler(req)
                if not isinstance(reply, SimControlReply):
                    raise TypeError(f"handler returned {type(reply).__name__}, expected SimControlReply")
                if reply.error is not None:
                    self._error(zq, reply.error.code, reply.error.message, request_id)
                    continue
                reply = SimControlReply(request_id=request_id, state=reply.state, metrics=reply.metrics)
                zq.reply(self.keys.sim_control, encode(reply), encoding=_REPLY_ENCODING)
            except Exception as exc:  # noqa: BLE001 - every failure becomes an error reply
                code = code_of(exc)
                msg = exc.message if isinstance(exc, ProtocolError) else f"{type(exc).__name__}: {exc}"
                if isinstance(exc, ProtocolError) and exc.request_id:
                    request_id = exc.request_id
                if code is ErrorCode.INTERNAL:
                    log.exception("sim control request %d failed", request_id)
                self._error(zq, code, msg, request_id)

    def close(self) -> None:
        self._worker.close()

    def __enter__(self) -> "SimControlService":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve_sim_control(session: zenoh.Session, keys: Keys, handler, **kwargs) -> SimControlService:
    """Serve ``handler(SimControlRequest) -> SimControlReply`` on ``keys.sim_control``."""
    return SimControlService(session, keys, handler, **kwargs)
