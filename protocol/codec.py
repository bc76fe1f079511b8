"""Message dataclasses ↔ protobuf bytes, with validation at decode time.

``encode(msg)`` is deterministic (canonical field order, the version last) so equal messages give
equal bytes. ``decode(data, cls, ...)`` rejects, with a typed :class:`~protocol.errors.ProtocolError`
and never another exception: payloads above the limits (TOO_LARGE), bytes that do not parse
(MALFORMED), a missing version (MALFORMED: truncated) or another major (UNSUPPORTED_VERSION),
datatype/shape/byte-count mismatches and out-of-range values (INVALID_ARGUMENT), NaN/inf
(NON_FINITE), unknown enum values (UNIMPLEMENTED).

The server side uses :func:`decode_query`, :func:`encode_reply` and :func:`encode_error`; the client
side :func:`encode` and :func:`decode_reply`.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
from google.protobuf.message import Message as PbMessage

from protocol.convert import (  # noqa: F401 - re-exported
    CODECS,
    DEFAULT_DOF,
    DEFAULT_LINKS,
    PROTOCOL_VERSION,
    Context,
    check_query,
    estimate_reply_bytes,
    set_version,
)
from protocol.errors import (
    ErrorCode,
    InvalidArgumentError,
    MalformedError,
    ProtocolError,
    TooLargeError,
    UnsupportedVersionError,
)
from protocol import idf_pb2 as pb
from protocol.fields import set_field
from protocol.limits import DEFAULT_LIMITS, Limits
from protocol.messages import DistanceQuery, DistanceReply, ErrorInfo, Message
from protocol.tensors import tensor_field_parts

M = TypeVar("M", bound=Message)


# ---------------------------------------------------------------- public API


def to_protobuf(msg: Message) -> PbMessage:
    """The ``idf.v1`` protobuf message for a top-level dataclass, version set."""
    codec = CODECS.get(type(msg))
    if codec is None:
        names = ", ".join(c.__name__ for c in CODECS)
        raise InvalidArgumentError(f"encode: {type(msg).__name__} is not a top-level message; expected one of {names}")
    out = codec.pb_class()
    codec.to_pb(msg, out)
    set_version(out)
    return out


def encode(msg: Message) -> bytes:
    """Deterministic wire bytes of a top-level message (the dataclass already validated itself)."""
    return to_protobuf(msg).SerializeToString(deterministic=True)


def parse(data: object, cls: type[M], limits: Limits = DEFAULT_LIMITS) -> PbMessage:
    """Parse bytes into the protobuf message for ``cls`` and check size and version (no field checks)."""
    codec = CODECS[cls]
    if type(data) is not bytes:
        if hasattr(data, "to_bytes") and not isinstance(data, (bytearray, memoryview)):
            data = data.to_bytes()  # zenoh.ZBytes
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise MalformedError(f"{cls.__name__}: expected bytes, got {type(data).__name__}")
        data = bytes(data)
    limit = limits.max_reply_bytes if codec.reply else limits.max_payload_bytes
    if len(data) > limit:
        raise TooLargeError(f"{cls.__name__}: payload of {len(data)} bytes, limit {limit}")
    p = codec.pb_class()
    try:
        p.ParseFromString(data)
    except Exception as exc:  # noqa: BLE001 - any parser failure means "not this message"
        raise MalformedError(f"{cls.__name__}: payload of {len(data)} bytes does not parse ({exc})") from None
    if not p.HasField("version"):
        raise MalformedError(
            f"{cls.__name__}: no version field (truncated payload, or not an idf.v1.{cls.__name__}); "
            f"expected version {PROTOCOL_VERSION[0]}.x as the last field"
        )
    if p.version.major != PROTOCOL_VERSION[0]:
        raise UnsupportedVersionError(
            f"{cls.__name__}: protocol version {p.version.major}.{p.version.minor}, "
            f"this receiver speaks {PROTOCOL_VERSION[0]}.x (major must match)"
        )
    return p


def decode(
    data: object,
    cls: type[M],
    *,
    dof: int | None = DEFAULT_DOF,
    n_links: int | None = DEFAULT_LINKS,
    limits: Limits = DEFAULT_LIMITS,
) -> M:
    """Decode and validate a ``cls`` message (see the module docstring for what is rejected).

    ``dof`` (None = any) is the robot's joint count, ``n_links`` (None = any) the model's links.
    Errors carry the message's ``request_id`` when it could be read.
    """
    if cls not in CODECS:
        names = ", ".join(c.__name__ for c in CODECS)
        raise InvalidArgumentError(f"decode: {getattr(cls, '__name__', cls)!r} is not a top-level message; expected one of {names}")
    p = parse(data, cls, limits)
    try:
        return CODECS[cls].from_pb(p, Context(dof, n_links, limits))
    except ProtocolError as exc:
        exc.request_id = getattr(p, "request_id", 0)
        raise


def decode_query(
    data: object, *, dof: int = DEFAULT_DOF, n_links: int = DEFAULT_LINKS, limits: Limits = DEFAULT_LIMITS
) -> DistanceQuery:
    """Server side: a validated :class:`DistanceQuery` that fits ``dof``, ``n_links`` and ``limits``."""
    return decode(data, DistanceQuery, dof=dof, n_links=n_links, limits=limits)


def encode_reply(
    query: DistanceQuery,
    distances: np.ndarray,
    gradients: np.ndarray | None = None,
    argmin: np.ndarray | None = None,
    *,
    compute_time_s: float = 0.0,
    model_id: str = "",
    server_id: str = "",
    n_links: int | None = None,
) -> bytes:
    """Server side: encode the answer to ``query`` after checking its shapes against the query
    (an ``argmin`` the query omitted is left out)."""
    reply = DistanceReply._from_fields(
        distances=distances,
        gradients=gradients,
        argmin=None if query.omit_argmin else argmin,
        compute_time_s=compute_time_s,
        model_id=model_id,
        server_id=server_id,
        request_id=query.request_id,
        error=None,
    )
    reply.check_answers(query, n_links)
    return _encode_answer(reply)


def _encode_answer(reply: DistanceReply) -> bytes:
    """``encode(reply)`` for an answer (no error), byte for byte, with the tensors' values copied
    once (into the joined result) instead of three times (tobytes, the protobuf field, the
    serialized string): protobuf writes fields in number order, so the serializations of fields
    1, then 3–5 (:func:`~protocol.tensors.tensor_field_parts`), then 6 and up, concatenate to the
    deterministic encoding. A 540 kB reply (15 000 × 9 distances) encodes in a fraction of the time."""
    head, tail = pb.DistanceReply(), pb.DistanceReply()
    head.request_id = reply.request_id
    tail.compute_time_s = reply.compute_time_s
    tail.model_id = reply.model_id
    tail.server_id = reply.server_id
    set_version(tail)
    parts = [head.SerializeToString(deterministic=True)]
    for number, arr in ((3, reply.distances), (4, reply.gradients), (5, reply.argmin)):
        if arr is not None:
            parts += tensor_field_parts(number, arr)
    parts.append(tail.SerializeToString(deterministic=True))
    return b"".join(parts)


def encode_error(code: ErrorCode | int, message: str, request_id: int = 0, *, server_id: str = "", model_id: str = "") -> bytes:
    """Server side: a DistanceReply carrying only an error (code must not be OK); the message is cut
    to SPEC §4.3's 1 MiB (receivers reject longer ones)."""
    raw = message.encode("utf-8", "surrogatepass")
    if len(raw) > DEFAULT_LIMITS.max_text_bytes:
        message = raw[: DEFAULT_LIMITS.max_text_bytes - 3].decode("utf-8", "ignore") + "\u2026"
    return encode(DistanceReply(error=ErrorInfo(ErrorCode(code), message), request_id=request_id,
                                server_id=server_id, model_id=model_id))


def decode_reply(
    data: object,
    query: DistanceQuery | None = None,
    *,
    n_links: int | None = None,
    limits: Limits = DEFAULT_LIMITS,
) -> DistanceReply:
    """Client side: decode a DistanceReply; with ``query``, also check it answers that query.

    An error reply is returned with ``error`` set (not raised); see :meth:`IdfClient.query`.
    """
    reply = decode(data, DistanceReply, dof=query.dof if query else None, n_links=n_links, limits=limits)
    if query is not None:
        try:
            reply.check_answers(query, n_links)
        except ProtocolError as exc:
            exc.request_id = reply.request_id
            raise
        if query.omit_argmin and reply.argmin is not None:  # a 1.0 server ignored omit_argmin
            set_field(reply, "argmin", None)  # (already validated: no second pass over the arrays)
    return reply
