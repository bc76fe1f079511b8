from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class DataType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DATA_TYPE_UNSPECIFIED: _ClassVar[DataType]
    DATA_TYPE_FP32: _ClassVar[DataType]
    DATA_TYPE_FP64: _ClassVar[DataType]
    DATA_TYPE_INT32: _ClassVar[DataType]
    DATA_TYPE_INT64: _ClassVar[DataType]

class ErrorCode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ERROR_CODE_OK: _ClassVar[ErrorCode]
    ERROR_CODE_INVALID_ARGUMENT: _ClassVar[ErrorCode]
    ERROR_CODE_MALFORMED: _ClassVar[ErrorCode]
    ERROR_CODE_UNSUPPORTED_VERSION: _ClassVar[ErrorCode]
    ERROR_CODE_TOO_LARGE: _ClassVar[ErrorCode]
    ERROR_CODE_NON_FINITE: _ClassVar[ErrorCode]
    ERROR_CODE_UNAVAILABLE: _ClassVar[ErrorCode]
    ERROR_CODE_TIMEOUT: _ClassVar[ErrorCode]
    ERROR_CODE_INTERNAL: _ClassVar[ErrorCode]
    ERROR_CODE_UNIMPLEMENTED: _ClassVar[ErrorCode]
    ERROR_CODE_CANCELLED: _ClassVar[ErrorCode]

class QueryMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    QUERY_MODE_UNSPECIFIED: _ClassVar[QueryMode]
    QUERY_MODE_PAIRS: _ClassVar[QueryMode]
    QUERY_MODE_GRID: _ClassVar[QueryMode]
    QUERY_MODE_MIN: _ClassVar[QueryMode]

class CommandMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    COMMAND_MODE_UNSPECIFIED: _ClassVar[CommandMode]
    COMMAND_MODE_VELOCITY: _ClassVar[CommandMode]
    COMMAND_MODE_ACCELERATION: _ClassVar[CommandMode]
DATA_TYPE_UNSPECIFIED: DataType
DATA_TYPE_FP32: DataType
DATA_TYPE_FP64: DataType
DATA_TYPE_INT32: DataType
DATA_TYPE_INT64: DataType
ERROR_CODE_OK: ErrorCode
ERROR_CODE_INVALID_ARGUMENT: ErrorCode
ERROR_CODE_MALFORMED: ErrorCode
ERROR_CODE_UNSUPPORTED_VERSION: ErrorCode
ERROR_CODE_TOO_LARGE: ErrorCode
ERROR_CODE_NON_FINITE: ErrorCode
ERROR_CODE_UNAVAILABLE: ErrorCode
ERROR_CODE_TIMEOUT: ErrorCode
ERROR_CODE_INTERNAL: ErrorCode
ERROR_CODE_UNIMPLEMENTED: ErrorCode
ERROR_CODE_CANCELLED: ErrorCode
QUERY_MODE_UNSPECIFIED: QueryMode
QUERY_MODE_PAIRS: QueryMode
QUERY_MODE_GRID: QueryMode
QUERY_MODE_MIN: QueryMode
COMMAND_MODE_UNSPECIFIED: CommandMode
COMMAND_MODE_VELOCITY: CommandMode
COMMAND_MODE_ACCELERATION: CommandMode

class ProtocolVersion(_message.Message):
    __slots__ = ("major", "minor")
    MAJOR_FIELD_NUMBER: _ClassVar[int]
    MINOR_FIELD_NUMBER: _ClassVar[int]
    major: int
    minor: int
    def __init__(self, major: _Optional[int] = ..., minor: _Optional[int] = ...) -> None: ...

class Tensor(_message.Message):
    __slots__ = ("datatype", "shape", "raw_contents")
    DATATYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    RAW_CONTENTS_FIELD_NUMBER: _ClassVar[int]
    datatype: DataType
    shape: _containers.RepeatedScalarFieldContainer[int]
    raw_contents: bytes
    def __init__(self, datatype: _Optional[_Union[DataType, str]] = ..., shape: _Optional[_Iterable[int]] = ..., raw_contents: _Optional[bytes] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: ErrorCode
    message: str
    def __init__(self, code: _Optional[_Union[ErrorCode, str]] = ..., message: _Optional[str] = ...) -> None: ...

class DistanceQuery(_message.Message):
    __slots__ = ("request_id", "mode", "q", "points", "radii", "gradients", "links", "omit_argmin", "timeout_s", "client_id", "version")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    Q_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    RADII_FIELD_NUMBER: _ClassVar[int]
    GRADIENTS_FIELD_NUMBER: _ClassVar[int]
    LINKS_FIELD_NUMBER: _ClassVar[int]
    OMIT_ARGMIN_FIELD_NUMBER: _ClassVar[int]
    TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    request_id: int
    mode: QueryMode
    q: Tensor
    points: Tensor
    radii: Tensor
    gradients: bool
    links: _containers.RepeatedScalarFieldContainer[int]
    omit_argmin: bool
    timeout_s: float
    client_id: int
    version: ProtocolVersion
    def __init__(self, request_id: _Optional[int] = ..., mode: _Optional[_Union[QueryMode, str]] = ..., q: _Optional[_Union[Tensor, _Mapping]] = ..., points: _Optional[_Union[Tensor, _Mapping]] = ..., radii: _Optional[_Union[Tensor, _Mapping]] = ..., gradients: _Optional[bool] = ..., links: _Optional[_Iterable[int]] = ..., omit_argmin: _Optional[bool] = ..., timeout_s: _Optional[float] = ..., client_id: _Optional[int] = ..., version: _Optional[_Union[ProtocolVersion, _Mapping]] = ...) -> None: ...

class DistanceReply(_message.Message):
    __slots__ = ("request_id", "error", "distances", "gradients", "argmin", "compute_time_s", "model_id", "server_id", "version")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    DISTANCES_FIELD_NUMBER: _ClassVar[int]
    GRADIENTS_FIELD_NUMBER: _ClassVar[int]
    ARGMIN_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_TIME_S_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    SERVER_ID_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    request_id: int
    error: Error
    distances: Tensor
    gradients: Tensor
    argmin: Tensor
    compute_time_s: float
    model_id: str
    server_id: str
    version: ProtocolVersion
    def __init__(self, request_id: _Optional[int] = ..., error: _Optional[_Union[Error, _Mapping]] = ..., distances: _Optional[_Union[Tensor, _Mapping]] = ..., gradients: _Optional[_Union[Tensor, _Mapping]] = ..., argmin: _Optional[_Union[Tensor, _Mapping]] = ..., compute_time_s: _Optional[float] = ..., model_id: _Optional[str] = ..., server_id: _Optional[str] = ..., version: _Optional[_Union[ProtocolVersion, _Mapping]] = ...) -> None: ...

class CancelQuery(_message.Message):
    __slots__ = ("client_id", "request_ids", "version")
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    REQUEST_IDS_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    client_id: int
    request_ids: _containers.RepeatedScalarFieldContainer[int]
    version: ProtocolVersion
    def __init__(self, client_id: _Optional[int] = ..., request_ids: _Optional[_Iterable[int]] = ..., version: _Optional[_Union[ProtocolVersion, _Mapping]] = ...) -> None: ...

class JointState(_message.Message):
    __slots__ = ("stamp_ns", "sequence", "positions", "velocities", "obstacles_sequence", "goal_sequence", "version")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    POSITIONS_FIELD_NUMBER: _ClassVar[int]
    VELOCITIES_FIELD_NUMBER: _ClassVar[int]
    OBSTACLES_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    GOAL_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    sequence: int
    positions: Tensor
    velocities: Tensor
    obstacles_sequence: int
    goal_sequence: int
    version: ProtocolVersion
    def __init__(self, stamp_ns: _Optional[int] = ..., sequence: _Optional[int] = ..., positions: _Optional[_Union[Tensor, _Mapping]] = ..., velocities: _Optional[_Union[Tensor, _Mapping]] = ..., obstacles_sequence: _Optional[int] = ..., goal_sequence: _Optional[int] = ..., version: _Optional[_Union[ProtocolVersion, _Mapping]] = ...) -> None: ...

class JointCommand(_message.Message):
    __slots__ = ("stamp_ns", "sequence", "mode", "values", "state_sequence", "version")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    VALUES_FIELD_NUMBER: _ClassVar[int]
    STATE_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    sequence: int
    mode: CommandMode
    values: Tensor
    state_sequence: int
    version: ProtocolVersion
    def __init__(self, stamp_ns: _Optional[int] = ..., sequence: _Optional[int] = ..., mode: _Optional[_Union[CommandMode, str]] = ..., values: _Optional[_Union[Tensor, _Mapping]] = ..., state_sequence: _Optional[int] = ..., version: _Optional[_Union[ProtocolVersion, _Mapping]] = ...) -> None: ...

class Spheres(_message.Message):
    __slots__ = ("centers", "radii", "velocities")
    CENTERS_FIELD_NUMBER: _ClassVar[int]
    RADII_FIELD_NUMBER: _ClassVar[int]
    VELOCITIES_FIELD_NUMBER: _ClassVar[int]
    centers: Tensor
    radii: Tensor
    velocities: Tensor
    def __init__(self, centers: _Optional[_Union[Tensor, _Mapping]] = ..., radii: _Optional[_Union[Tensor, _Mapping]] = ..., velocities: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class PointCloud(_message.Message):
    __slots__ = ("name", "points")
    NAME_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    name: str
    points: Tensor
    def __init__(self, name: _Optional[str] = ..., points: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class ObstacleSet(_message.Message):
    __slots__ = ("stamp_ns", "sequence", "frame", "spheres", "clouds", "version")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    SPHERES_FIELD_NUMBER: _ClassVar[int]
    CLOUDS_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    sequence: int
    frame: str
    spheres: Spheres
    clouds: _containers.RepeatedCompositeFieldContainer[PointCloud]
    version: ProtocolVersion
    def __init__(self, stamp_ns: _Optional[int] = ..., sequence: _Optional[int] = ..., frame: _Optional[str] = ..., spheres: _Optional[_Union[Spheres, _Mapping]] = ..., clouds: _Optional[_Iterable[_Union[PointCloud, _Mapping]]] = ..., version: _Optional[_Union[ProtocolVersion, _Mapping]] = ...) -> None: ...

class Goal(_message.Message):
    __slots__ = ("stamp_ns", "sequence", "frame", "position", "quaternion_xyzw", "position_only", "position_tolerance_m", "orientation_tolerance_rad", "version")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    POSITION_FIELD_NUMBER: _ClassVar[int]
    QUATERNION_XYZW_FIELD_NUMBER: _ClassVar[int]
    POSITION_ONLY_FIELD_NUMBER: _ClassVar[int]
    POSITION_TOLERANCE_M_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_TOLERANCE_RAD_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    sequence: int
    frame: str
    position: Tensor
    quaternion_xyzw: Tensor
    position_only: bool
    position_tolerance_m: float
    orientation_tolerance_rad: float
    version: ProtocolVersion
    def __init__(self, stamp_ns: _Optional[int] = ..., sequence: _Optional[int] = ..., frame: _Optional[str] = ..., position: _Optional[_Union[Tensor, _Mapping]] = ..., quaternion_xyzw: _Optional[_Union[Tensor, _Mapping]] = ..., position_only: _Optional[bool] = ..., position_tolerance_m: _Optional[float] = ..., orientation_tolerance_rad: _Optional[float] = ..., version: _Optional[_Union[ProtocolVersion, _Mapping]] = ...) -> None: ...

class LatencyStats(_message.Message):
    __slots__ = ("count", "mean_s", "p50_s", "p90_s", "p99_s", "max_s")
    COUNT_FIELD_NUMBER: _ClassVar[int]
    MEAN_S_FIELD_NUMBER: _ClassVar[int]
    P50_S_FIELD_NUMBER: _ClassVar[int]
    P90_S_FIELD_NUMBER: _ClassVar[int]
    P99_S_FIELD_NUMBER: _ClassVar[int]
    MAX_S_FIELD_NUMBER: _ClassVar[int]
    count: int
    mean_s: float
    p50_s: float
    p90_s: float
    p99_s: float
    max_s: float
    def __init__(self, count: _Optional[int] = ..., mean_s: _Optional[float] = ..., p50_s: _Optional[float] = ..., p90_s: _Optional[float] = ..., p99_s: _Optional[float] = ..., max_s: _Optional[float] = ...) -> None: ...

class Limits(_message.Message):
    __slots__ = ("max_payload_bytes", "max_reply_bytes", "max_configs", "max_points", "max_evaluations")
    MAX_PAYLOAD_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_REPLY_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_CONFIGS_FIELD_NUMBER: _ClassVar[int]
    MAX_POINTS_FIELD_NUMBER: _ClassVar[int]
    MAX_EVALUATIONS_FIELD_NUMBER: _ClassVar[int]
    max_payload_bytes: int
    max_reply_bytes: int
    max_configs: int
    max_points: int
    max_evaluations: int
    def __init__(self, max_payload_bytes: _Optional[int] = ..., max_reply_bytes: _Optional[int] = ..., max_configs: _Optional[int] = ..., max_points: _Optional[int] = ..., max_evaluations: _Optional[int] = ...) -> None: ...

class ServerStatus(_message.Message):
    __slots__ = ("stamp_ns", "server_id", "robot", "model_id", "device", "software_version", "ready", "uptime_s", "requests_ok", "requests_invalid", "requests_failed", "compute_latency", "dof", "joint_names", "link_names", "limits", "requests_expired", "requests_cancelled", "version")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SERVER_ID_FIELD_NUMBER: _ClassVar[int]
    ROBOT_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    SOFTWARE_VERSION_FIELD_NUMBER: _ClassVar[int]
    READY_FIELD_NUMBER: _ClassVar[int]
    UPTIME_S_FIELD_NUMBER: _ClassVar[int]
    REQUESTS_OK_FIELD_NUMBER: _ClassVar[int]
    REQUESTS_INVALID_FIELD_NUMBER: _ClassVar[int]
    REQUESTS_FAILED_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_LATENCY_FIELD_NUMBER: _ClassVar[int]
    DOF_FIELD_NUMBER: _ClassVar[int]
    JOINT_NAMES_FIELD_NUMBER: _ClassVar[int]
    LINK_NAMES_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    REQUESTS_EXPIRED_FIELD_NUMBER: _ClassVar[int]
    REQUESTS_CANCELLED_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    server_id: str
    robot: str
    model_id: str
    device: str
    software_version: str
    ready: bool
    uptime_s: float
    requests_ok: int
    requests_invalid: int
    requests_failed: int
    compute_latency: LatencyStats
    dof: int
    joint_names: _containers.RepeatedScalarFieldContainer[str]
    link_names: _containers.RepeatedScalarFieldContainer[str]
    limits: Limits
    requests_expired: int
    requests_cancelled: int
    version: ProtocolVersion
    def __init__(self, stamp_ns: _Optional[int] = ..., server_id: _Optional[str] = ..., robot: _Optional[str] = ..., model_id: _Optional[str] = ..., device: _Optional[str] = ..., software_version: _Optional[str] = ..., ready: _Optional[bool] = ..., uptime_s: _Optional[float] = ..., requests_ok: _Optional[int] = ..., requests_invalid: _Optional[int] = ..., requests_failed: _Optional[int] = ..., compute_latency: _Optional[_Union[LatencyStats, _Mapping]] = ..., dof: _Optional[int] = ..., joint_names: _Optional[_Iterable[str]] = ..., link_names: _Optional[_Iterable[str]] = ..., limits: _Optional[_Union[Limits, _Mapping]] = ..., requests_expired: _Optional[int] = ..., requests_cancelled: _Optional[int] = ..., version: _Optional[_Union[ProtocolVersion, _Mapping]] = ...) -> None: ...

class Reset(_message.Message):
    __slots__ = ("positions", "velocities")
    POSITIONS_FIELD_NUMBER: _ClassVar[int]
    VELOCITIES_FIELD_NUMBER: _ClassVar[int]
    positions: Tensor
    velocities: Tensor
    def __init__(self, positions: _Optional[_Union[Tensor, _Mapping]] = ..., velocities: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class LoadScenario(_message.Message):
    __slots__ = ("name", "text")
    NAME_FIELD_NUMBER: _ClassVar[int]
    TEXT_FIELD_NUMBER: _ClassVar[int]
    name: str
    text: str
    def __init__(self, name: _Optional[str] = ..., text: _Optional[str] = ...) -> None: ...

class SetSeed(_message.Message):
    __slots__ = ("seed",)
    SEED_FIELD_NUMBER: _ClassVar[int]
    seed: int
    def __init__(self, seed: _Optional[int] = ...) -> None: ...

class Step(_message.Message):
    __slots__ = ("periods",)
    PERIODS_FIELD_NUMBER: _ClassVar[int]
    periods: int
    def __init__(self, periods: _Optional[int] = ...) -> None: ...

class ReadMetrics(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class SimControlRequest(_message.Message):
    __slots__ = ("request_id", "reset", "load_scenario", "set_seed", "step", "read_metrics", "version")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    RESET_FIELD_NUMBER: _ClassVar[int]
    LOAD_SCENARIO_FIELD_NUMBER: _ClassVar[int]
    SET_SEED_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    READ_METRICS_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    request_id: int
    reset: Reset
    load_scenario: LoadScenario
    set_seed: SetSeed
    step: Step
    read_metrics: ReadMetrics
    version: ProtocolVersion
    def __init__(self, request_id: _Optional[int] = ..., reset: _Optional[_Union[Reset, _Mapping]] = ..., load_scenario: _Optional[_Union[LoadScenario, _Mapping]] = ..., set_seed: _Optional[_Union[SetSeed, _Mapping]] = ..., step: _Optional[_Union[Step, _Mapping]] = ..., read_metrics: _Optional[_Union[ReadMetrics, _Mapping]] = ..., version: _Optional[_Union[ProtocolVersion, _Mapping]] = ...) -> None: ...

class EpisodeMetrics(_message.Message):
    __slots__ = ("stamp_ns", "scenario", "seed", "sim_time_s", "steps", "min_clearance_m", "collision_count", "reached", "time_to_goal_s", "at_goal_since_s", "self_collision_count", "min_self_clearance_m", "version")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SCENARIO_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_S_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    MIN_CLEARANCE_M_FIELD_NUMBER: _ClassVar[int]
    COLLISION_COUNT_FIELD_NUMBER: _ClassVar[int]
    REACHED_FIELD_NUMBER: _ClassVar[int]
    TIME_TO_GOAL_S_FIELD_NUMBER: _ClassVar[int]
    AT_GOAL_SINCE_S_FIELD_NUMBER: _ClassVar[int]
    SELF_COLLISION_COUNT_FIELD_NUMBER: _ClassVar[int]
    MIN_SELF_CLEARANCE_M_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    scenario: str
    seed: int
    sim_time_s: float
    steps: int
    min_clearance_m: float
    collision_count: int
    reached: bool
    time_to_goal_s: float
    at_goal_since_s: float
    self_collision_count: int
    min_self_clearance_m: float
    version: ProtocolVersion
    def __init__(self, stamp_ns: _Optional[int] = ..., scenario: _Optional[str] = ..., seed: _Optional[int] = ..., sim_time_s: _Optional[float] = ..., steps: _Optional[int] = ..., min_clearance_m: _Optional[float] = ..., collision_count: _Optional[int] = ..., reached: _Optional[bool] = ..., time_to_goal_s: _Optional[float] = ..., at_goal_since_s: _Optional[float] = ..., self_collision_count: _Optional[int] = ..., min_self_clearance_m: _Optional[float] = ..., version: _Optional[_Union[ProtocolVersion, _Mapping]] = ...) -> None: ...

class SimControlReply(_message.Message):
    __slots__ = ("request_id", "error", "state", "metrics", "version")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    METRICS_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    request_id: int
    error: Error
    state: JointState
    metrics: EpisodeMetrics
    version: ProtocolVersion
    def __init__(self, request_id: _Optional[int] = ..., error: _Optional[_Union[Error, _Mapping]] = ..., state: _Optional[_Union[JointState, _Mapping]] = ..., metrics: _Optional[_Union[EpisodeMetrics, _Mapping]] = ..., version: _Optional[_Union[ProtocolVersion, _Mapping]] = ...) -> None: ...
