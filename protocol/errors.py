"""Error codes of the wire protocol and the typed exceptions that carry them.

Every exception here derives from :class:`idf.errors.IdfError` through :class:`ProtocolError` and
has a ``code`` (:class:`ErrorCode`, the same numbers as ``idf.v1.ErrorCode`` on the wire) and a
``request_id`` (0 when unknown). :func:`error_for` maps a code received from a peer back to its
exception class; :func:`code_of` maps any exception raised while serving to the code to reply with.
"""

from __future__ import annotations

from enum import IntEnum

from idf.errors import IdfError, ValidationError


class ErrorCode(IntEnum):
    """``idf.v1.ErrorCode`` without its ``ERROR_CODE_`` prefix (see SPEC.md, "Error codes")."""

    OK = 0
    INVALID_ARGUMENT = 1
    MALFORMED = 2
    UNSUPPORTED_VERSION = 3
    TOO_LARGE = 4
    NON_FINITE = 5
    UNAVAILABLE = 6
    TIMEOUT = 7
    INTERNAL = 8
    UNIMPLEMENTED = 9
    CANCELLED = 10  # (1.4)

    @property
    def wire_name(self) -> str:
        """The name in idf.proto, e.g. ``ERROR_CODE_TOO_LARGE``."""
        return f"ERROR_CODE_{self.name}"


class ProtocolError(IdfError):
    """A protocol-level failure with an :class:`ErrorCode` (local, or received from a peer)."""

    code: ErrorCode = ErrorCode.INTERNAL

    def __init__(self, message: str, request_id: int = 0):
        super().__init__(message)
        self.message = message
        self.request_id = request_id

    def __str__(self) -> str:
        return f"[{self.code.name}] {self.message}"


class InvalidArgumentError(ProtocolError, ValidationError):
    """A well-formed message with a bad value, shape, dtype or mode."""

    code = ErrorCode.INVALID_ARGUMENT


class NonFiniteError(InvalidArgumentError):
    """NaN or infinity where a finite number is required."""

    code = ErrorCode.NON_FINITE


class MalformedError(ProtocolError, ValueError):
    """Bytes that do not parse as the expected message (truncated, corrupted, another type)."""

    code = ErrorCode.MALFORMED


class UnsupportedVersionError(ProtocolError, ValueError):
    """Protocol version absent or with another major version."""

    code = ErrorCode.UNSUPPORTED_VERSION


class TooLargeError(ProtocolError, ValueError):
    """Payload, batch or estimated reply above the documented limits."""

    code = ErrorCode.TOO_LARGE


class UnavailableError(ProtocolError):
    """No server answered, the server is not ready, or its queue is full; retrying may work."""

    code = ErrorCode.UNAVAILABLE


class RequestTimeoutError(ProtocolError, TimeoutError):
    """No reply within the deadline (also a builtin :class:`TimeoutError`)."""

    code = ErrorCode.TIMEOUT


class InternalError(ProtocolError):
    """A failure inside the server (or a reply that breaks the contract)."""

    code = ErrorCode.INTERNAL


class UnimplementedError(ProtocolError):
    """An action, mode or enum value this side does not implement."""

    code = ErrorCode.UNIMPLEMENTED


class QueryCancelledError(ProtocolError):
    """The query was cancelled by its own client (a :class:`~protocol.messages.CancelQuery`): the
    reply to a query that client no longer waits for (protocol 1.4)."""

    code = ErrorCode.CANCELLED


_BY_CODE: dict[ErrorCode, type[ProtocolError]] = {
    cls.code: cls
    for cls in (
        InvalidArgumentError,
        NonFiniteError,
        MalformedError,
        UnsupportedVersionError,
        TooLargeError,
        UnavailableError,
        RequestTimeoutError,
        InternalError,
        UnimplementedError,
        QueryCancelledError,
    )
}


def error_for(code: int, message: str, request_id: int = 0) -> ProtocolError:
    """The exception for a code received from a peer (unknown codes become INTERNAL, said so)."""
    try:
        cls = _BY_CODE[ErrorCode(code)]
    except (ValueError, KeyError):
        return InternalError(f"peer sent unknown error code {code}: {message}", request_id)
    return cls(message, request_id)


def code_of(exc: BaseException) -> ErrorCode:
    """The code to reply with when ``exc`` escapes a request handler.

    ProtocolError keeps its code; any other :class:`ValidationError` (bad input caught by the core,
    e.g. joint limits) is INVALID_ARGUMENT; everything else is INTERNAL.
    """
    if isinstance(exc, ProtocolError):
        return exc.code
    if isinstance(exc, ValidationError):
        return ErrorCode.INVALID_ARGUMENT
    return ErrorCode.INTERNAL
