"""idf wire protocol: schema (idf.proto), key expressions, codes, codec and Zenoh helpers.

The contract is protocol/SPEC.md. Pure parts (no transport): :mod:`protocol.messages`,
:mod:`protocol.codec`, :mod:`protocol.errors`, :mod:`protocol.keys`, :mod:`protocol.limits`.
Zenoh parts: :mod:`protocol.zenoh_config`, :mod:`protocol.client`, :mod:`protocol.fleet` (several
servers), :mod:`protocol.topics`, :mod:`protocol.sim`, :mod:`protocol.server`, :mod:`protocol.liveliness`,
:mod:`protocol.router` (``python -m protocol.router``).
"""

from protocol.client import DistanceResult, IdfClient
from protocol.codec import (
    PROTOCOL_VERSION,
    decode,
    decode_query,
    decode_reply,
    encode,
    encode_error,
    encode_reply,
)
from protocol.errors import (
    ErrorCode,
    InternalError,
    InvalidArgumentError,
    MalformedError,
    NonFiniteError,
    ProtocolError,
    RequestTimeoutError,
    TooLargeError,
    UnavailableError,
    UnimplementedError,
    UnsupportedVersionError,
)
from protocol.fleet import FleetClient, FleetConfig
from protocol.keys import Keys
from protocol.limits import DEFAULT_LIMITS, Limits
from protocol.liveliness import declare_alive, live, watch_alive
from protocol.messages import (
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
from protocol.server import DistanceAnswer, DistanceService, ServerInfo, serve_distance
from protocol.sim import SimClient, SimControlService, serve_sim_control
from protocol.topics import Publisher, Subscriber, Topics
from protocol.zenoh_config import ZenohOptions, add_zenoh_args, open_session, zenoh_config

__all__ = [
    "PROTOCOL_VERSION",
    "CommandMode",
    "DEFAULT_LIMITS",
    "DistanceAnswer",
    "DistanceQuery",
    "DistanceReply",
    "DistanceResult",
    "DistanceService",
    "EpisodeMetrics",
    "ErrorCode",
    "ErrorInfo",
    "FleetClient",
    "FleetConfig",
    "Goal",
    "IdfClient",
    "InternalError",
    "InvalidArgumentError",
    "JointCommand",
    "JointState",
    "Keys",
    "LatencyStats",
    "Limits",
    "LoadScenario",
    "MalformedError",
    "NonFiniteError",
    "ObstacleSet",
    "PointCloud",
    "ProtocolError",
    "Publisher",
    "QueryMode",
    "ReadMetrics",
    "RequestTimeoutError",
    "Reset",
    "ServerInfo",
    "ServerStatus",
    "SetSeed",
    "SimClient",
    "SimControlReply",
    "SimControlRequest",
    "SimControlService",
    "Spheres",
    "Step",
    "Subscriber",
    "TooLargeError",
    "Topics",
    "UnavailableError",
    "UnimplementedError",
    "UnsupportedVersionError",
    "ZenohOptions",
    "add_zenoh_args",
    "declare_alive",
    "decode",
    "decode_query",
    "decode_reply",
    "encode",
    "encode_error",
    "encode_reply",
    "live",
    "open_session",
    "serve_distance",
    "serve_sim_control",
    "watch_alive",
    "zenoh_config",
]
