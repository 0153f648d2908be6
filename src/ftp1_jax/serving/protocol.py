"""The request/response protocol spoken by ``WebsocketPolicyServer`` (openpi-compatible, plus error replies).

1. On connect the server sends one binary frame: the packed metadata dict.
2. Each request is one binary frame holding a packed observation dict; each is answered, in order, by one
   binary frame holding either the policy output dict plus ``"server_timing"``, or an error reply::

       {"error": {"type": <ErrorType>, "message": str, "key": str | None, "traceback": str | None},
        "server_timing": {...}}

   after which the connection stays open for the next request.

openpi's server instead answers an exception with a text frame carrying the traceback and closes the
connection; ``WebsocketClientPolicy`` understands both.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from typing import Any

ERROR_KEY = "error"
TIMING_KEY = "server_timing"
INPUT_SPEC_METADATA_KEY = "input_spec"  # where the server puts PolicyInputSpec.to_dict() in its metadata
RTC_KEY = "rtc"  # request key: real-time chunking against the connection's last chunk (server.rtc_arguments)
API_KEY_HEADER = "Authorization"  # openpi-client sends "Authorization: Api-Key <key>" on the handshake
API_KEY_SCHEME = "Api-Key"


class ErrorType(enum.StrEnum):
    """The ``error.type`` values a server may send."""

    DECODE = "DecodeError"  # the frame is text, not msgpack, or holds a malformed/refused array
    VALIDATION = "ValidationError"  # the observation does not match the policy input spec
    INFERENCE = "InferenceError"  # policy.infer raised, or returned something that cannot be sent back
    INTERNAL = "InternalError"  # the server itself failed on this request (a bug; please report it)
    BUSY = "Busy"  # max_queue requests already wait for the policy; retry later


def error_reply(
    error_type: ErrorType, message: str, *, key: str | None = None, traceback: str | None = None
) -> dict[str, Any]:
    """Build the error reply dict for one failed request."""
    return {ERROR_KEY: {"type": str(error_type), "message": message, "key": key, "traceback": traceback}}


def is_error_reply(reply: Any) -> bool:
    """Whether a decoded reply is an error reply (a dict whose ``"error"`` is a dict with a ``"type"``)."""
    return (
        isinstance(reply, Mapping)
        and isinstance(reply.get(ERROR_KEY), Mapping)
        and "type" in reply[ERROR_KEY]
    )


class ServerError(RuntimeError):
    """The server answered a request with an error (a binary error reply or an openpi-style text frame).

    Attributes:
      type: an ``ErrorType`` value, or ``"TextFrame"`` for an openpi-style text reply.
      message: the server's message.
      key: the observation key path at fault, when the server named one.
      traceback: the server-side traceback, when the server sent one.
    """

    def __init__(self, type: str, message: str, key: str | None = None, traceback: str | None = None):
        self.type = type
        self.message = message
        self.key = key
        self.traceback = traceback
        where = f" (key {key!r})" if key else ""
        super().__init__(f"policy server replied {type}{where}: {message}")

    @classmethod
    def from_reply(cls, reply: Mapping[str, Any]) -> ServerError:
        """Build from a decoded error reply."""
        err = reply[ERROR_KEY]
        return cls(str(err.get("type")), str(err.get("message", "")), err.get("key"), err.get("traceback"))
