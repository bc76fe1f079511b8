"""Every Zenoh key expression of the system, built in one place (SPEC.md, "Key expressions").

Layout, with ``<ns>`` the namespace (default ``idf``, may have several chunks: ``lab1/idf``) and
``<robot>`` the robot name (default ``panda``)::

    <ns>/<robot>/distance                  queryable  DistanceQuery -> DistanceReply (any server)
    <ns>/<robot>/distance/<server_id>      queryable  DistanceQuery -> DistanceReply (that server)
    <ns>/<robot>/status/<server_id>        queryable  (no payload)  -> ServerStatus
    <ns>/<robot>/cancel                    pub/sub    CancelQuery (client -> every server, 1.4)
    <ns>/<robot>/alive/<role>/<id>         liveliness token, role in server | sim | controller
    <ns>/<robot>/state                     pub/sub    JointState
    <ns>/<robot>/command                   pub/sub    JointCommand
    <ns>/<robot>/obstacles                 pub/sub    ObstacleSet
    <ns>/<robot>/goal                      pub/sub    Goal
    <ns>/<robot>/sim/control               queryable  SimControlRequest -> SimControlReply
    <ns>/<robot>/sim/metrics               pub/sub    EpisodeMetrics

Chunks (namespace parts, robot, ids) are ``[A-Za-z0-9_.-]+``: no wildcards, ``$`` or empty chunks.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from protocol.errors import InvalidArgumentError

CHUNK = re.compile(r"[A-Za-z0-9_.\-]+")
ROLES = ("server", "sim", "controller")
DEFAULT_NAMESPACE = "idf"
DEFAULT_ROBOT = "panda"


def check_chunk(value: object, name: str) -> str:
    """``value`` if it is one key chunk ``[A-Za-z0-9_.-]+`` (and not ``.``/``..``)."""
    if not isinstance(value, str) or not CHUNK.fullmatch(value) or value in (".", ".."):
        raise InvalidArgumentError(f"{name}: got {value!r}, expected a key chunk of [A-Za-z0-9_.-]+")
    return value


@dataclass(frozen=True)
class Keys:
    """Key expressions of one robot under one namespace."""

    robot: str = DEFAULT_ROBOT
    namespace: str = DEFAULT_NAMESPACE

    def __post_init__(self) -> None:
        check_chunk(self.robot, "robot")
        if not isinstance(self.namespace, str):
            raise InvalidArgumentError(f"namespace: expected a string, got {self.namespace!r}")
        for part in self.namespace.split("/"):
            check_chunk(part, f"namespace {self.namespace!r} part")

    @property
    def prefix(self) -> str:
        return f"{self.namespace}/{self.robot}"

    @property
    def all(self) -> str:
        """Every key of this robot (for recording or debugging)."""
        return f"{self.prefix}/**"

    # queryables
    @property
    def distance(self) -> str:
        """The shared distance key every server of this robot declares (one of them answers)."""
        return f"{self.prefix}/distance"

    def distance_of(self, server_id: str) -> str:
        """The distance key of one server only (load spreading, pinning a query to a server)."""
        return f"{self.prefix}/distance/{check_chunk(server_id, 'server_id')}"

    def status(self, server_id: str) -> str:
        return f"{self.prefix}/status/{check_chunk(server_id, 'server_id')}"

    @property
    def status_all(self) -> str:
        return f"{self.prefix}/status/*"

    @property
    def sim_control(self) -> str:
        return f"{self.prefix}/sim/control"

    # topics
    @property
    def cancel(self) -> str:
        """Where clients put :class:`~protocol.messages.CancelQuery` (every server subscribes)."""
        return f"{self.prefix}/cancel"

    @property
    def state(self) -> str:
        return f"{self.prefix}/state"

    @property
    def command(self) -> str:
        return f"{self.prefix}/command"

    @property
    def obstacles(self) -> str:
        return f"{self.prefix}/obstacles"

    @property
    def goal(self) -> str:
        return f"{self.prefix}/goal"

    @property
    def sim_metrics(self) -> str:
        return f"{self.prefix}/sim/metrics"

    # liveliness
    def alive(self, role: str, ident: str) -> str:
        return f"{self._alive_role(role)}/{check_chunk(ident, 'id')}"

    def alive_all(self, role: str) -> str:
        return f"{self._alive_role(role)}/*"

    def _alive_role(self, role: str) -> str:
        if role not in ROLES:
            raise InvalidArgumentError(f"role: got {role!r}, expected one of {', '.join(ROLES)}")
        return f"{self.prefix}/alive/{role}"

    def parse_alive(self, key: str) -> tuple[str, str]:
        """(role, id) of a liveliness key of this robot."""
        head = f"{self.prefix}/alive/"
        parts = key[len(head):].split("/") if key.startswith(head) else []
        if len(parts) != 2 or parts[0] not in ROLES:
            raise InvalidArgumentError(f"key: {key!r} is not {head}<role>/<id>")
        return parts[0], parts[1]
