"""An asyncio websocket server that serves one ``BasePolicy`` with openpi's protocol (see ``protocol.py``).

``policy.infer`` runs on a single worker thread, so the event loop keeps accepting connections, answering
``/healthz`` and keepalive pings while the (non re-entrant) JAX policy works; requests from several clients
queue for that worker. Malformed requests get an error reply and the connection stays open.

Bounds: the server binds loopback unless told otherwise; with an API key the handshake needs openpi-client's
``Authorization: Api-Key <key>`` header (else HTTP 401); a frame larger than ``max_request_bytes`` closes its
connection with code 1009 before the frame is read; at most ``max_queue`` requests wait for the worker (more
get a ``Busy`` error reply at once); a connection idle for ``idle_timeout`` seconds is closed.

Real-time chunking (docs/realtime.md): each connection keeps the last ``actions`` chunk it was sent. A request
with ``"rtc": {"shift": k, "delay": d}`` asks for the chunk that continues it: rows k.. of the kept chunk are the
previous chunk in the new chunk's time frame (k control steps have passed since it was queried), the first d
control steps are frozen (``policy.infer(obs, prev_actions=..., delay=d)``). ``"rtc": {"prev_actions": (n, A),
"delay": d}`` sends the previous rows explicitly (a client whose actions are relative to the pose of each query
re-expresses them itself). A request without ``rtc``, or the first of a connection, is a plain query.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hmac
import http
import logging
import signal
import threading
import time
import traceback
from collections.abc import Callable
from collections.abc import Mapping
from typing import Any

import numpy as np
import websockets
from websockets.asyncio.server import ServerConnection
from websockets.asyncio.server import serve
from websockets.frames import CloseCode
from websockets.http11 import Request
from websockets.http11 import Response

from ftp1_jax.policies.base import BasePolicy
from ftp1_jax.policies.base import InputValidationError
from ftp1_jax.policies.base import validate_observation
from ftp1_jax.serving import msgpack_numpy
from ftp1_jax.serving.protocol import API_KEY_HEADER
from ftp1_jax.serving.protocol import API_KEY_SCHEME
from ftp1_jax.serving.protocol import INPUT_SPEC_METADATA_KEY
from ftp1_jax.serving.protocol import RTC_KEY
from ftp1_jax.serving.protocol import TIMING_KEY
from ftp1_jax.serving.protocol import ErrorType
from ftp1_jax.serving.protocol import error_reply

logger = logging.getLogger("ftp1_jax.serving")

HEALTH_PATH = "/healthz"
DEFAULT_HOST = "127.0.0.1"  # loopback: serving to the network is an explicit choice (host="0.0.0.0")
DEFAULT_MAX_REQUEST_BYTES = 64 * 2**20
DEFAULT_MAX_QUEUE = 16
DEFAULT_IDLE_TIMEOUT_S = 600.0
# websockets buffers up to this many received frames per connection before it stops reading the socket
# (TCP back-pressure); with max_request_bytes it bounds what one pipelining client can make us hold.
_FRAME_BUFFER = (2, 1)


def rtc_arguments(rtc: Any, last_actions: Any) -> dict[str, Any]:
    """A request's ``rtc`` entry and the connection's last chunk (H, A) -> ``policy.infer`` keyword arguments
    (``prev_actions`` (n, A), ``delay``), or {} for a plain query (no ``rtc``, or no chunk sent yet)."""
    if rtc is None:
        return {}
    if not isinstance(rtc, Mapping):
        raise ValueError(
            f"'rtc' must be a dict with 'shift' or 'prev_actions' and 'delay', found {type(rtc).__name__}"
        )
    unknown = sorted(set(rtc) - {"shift", "delay", "prev_actions"})
    if unknown:
        raise ValueError(f"'rtc' has unknown keys {unknown}; expected 'shift', 'delay', 'prev_actions'")
    delay = rtc.get("delay", 0)
    if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
        raise ValueError(f"'rtc.delay' must be an int >= 0 (control steps), found {delay!r}")
    if "prev_actions" in rtc:
        prev = np.asarray(rtc["prev_actions"])
        if prev.ndim != 2:
            raise ValueError(f"'rtc.prev_actions' must be an (n, A) array, found shape {prev.shape}")
        return {"prev_actions": prev, "delay": delay}
    shift = rtc.get("shift")
    if isinstance(shift, bool) or not isinstance(shift, int) or shift < 0:
        raise ValueError(
            f"'rtc.shift' must be an int >= 0 (control steps since the last query), found {shift!r}"
        )
    if last_actions is None:
        return {}  # the connection's first query: nothing to continue
    last = np.asarray(last_actions)
    if shift >= last.shape[0]:
        raise ValueError(
            f"'rtc.shift' {shift} is past the last chunk sent on this connection ({last.shape[0]} rows)"
        )
    return {"prev_actions": last[shift:], "delay": delay}


def api_key_matches(header: str | None, api_key: str) -> bool:
    """Whether an ``Authorization`` header value is ``"Api-Key <api_key>"``, compared in constant time."""
    if header is None:
        return False
    expected = f"{API_KEY_SCHEME} {api_key}".encode()
    return hmac.compare_digest(header.encode("utf-8", "surrogateescape"), expected)


class WebsocketPolicyServer:
    """Serve ``policy`` over websockets at ``ws://host:port``.

    Args:
      policy: the policy; ``policy.input_spec`` (if not ``None``) validates every request.
      host: interface to bind (``"127.0.0.1"``, the default, for loopback only; ``"0.0.0.0"`` for all).
      port: TCP port; ``0`` picks a free one (read it from ``port`` once the server is ready).
      metadata: sent to clients on connect; defaults to ``policy.metadata``. The input spec is added under
        ``"input_spec"`` unless that key is already there.
      send_tracebacks: include the server-side traceback in ``InferenceError`` replies.
      api_key: when set, the websocket handshake must carry ``Authorization: Api-Key <api_key>`` (what
        openpi-client's ``WebsocketClientPolicy(..., api_key=...)`` sends); otherwise it is refused with HTTP
        401 and logged. ``/healthz`` stays open.
      max_request_bytes: largest request frame accepted; a larger one closes its connection with code 1009
        (message too big) as soon as its header arrives, before the payload is read.
      max_queue: most requests waiting for the policy worker (besides the one running); a request beyond
        that gets a ``Busy`` error reply at once.
      idle_timeout: seconds a connection may wait between requests before the server closes it (code 1000,
        reason ``"idle timeout"``); ``None`` for no limit.
    """

    def __init__(
        self,
        policy: BasePolicy,
        host: str = DEFAULT_HOST,
        port: int = 8000,
        *,
        metadata: Mapping[str, Any] | None = None,
        send_tracebacks: bool = True,
        api_key: str | None = None,
        max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES,
        max_queue: int = DEFAULT_MAX_QUEUE,
        idle_timeout: float | None = DEFAULT_IDLE_TIMEOUT_S,
    ):
        if api_key is not None and (
            not isinstance(api_key, str) or not api_key or api_key != api_key.strip()
        ):
            raise ValueError(
                "WebsocketPolicyServer: api_key must be a non-empty str without surrounding whitespace "
                f"(found {type(api_key).__name__} of length {len(api_key) if isinstance(api_key, str) else '-'})"
            )
        if not isinstance(max_request_bytes, int) or max_request_bytes < 1:
            raise ValueError(
                f"WebsocketPolicyServer: max_request_bytes must be a positive int, found {max_request_bytes!r}"
            )
        if not isinstance(max_queue, int) or max_queue < 0:
            raise ValueError(f"WebsocketPolicyServer: max_queue must be an int >= 0, found {max_queue!r}")
        if idle_timeout is not None and not idle_timeout > 0:
            raise ValueError(
                f"WebsocketPolicyServer: idle_timeout must be > 0 seconds or None, found {idle_timeout!r}"
            )
        self._api_key = api_key
        self._max_request_bytes = max_request_bytes
        self._max_queue = max_queue
        self._idle_timeout = idle_timeout
        self._in_flight = 0  # requests handed to the worker and not yet answered (event-loop thread only)
        self._policy = policy
        self._host = host
        self._requested_port = port
        self._port: int | None = None
        self._spec = policy.input_spec
        meta = dict(policy.metadata if metadata is None else metadata)
        if self._spec is not None:
            meta.setdefault(INPUT_SPEC_METADATA_KEY, self._spec.to_dict())
        try:
            self._metadata_frame = msgpack_numpy.packb(meta)
        except msgpack_numpy.CodecError as exc:
            raise ValueError(
                f"WebsocketPolicyServer: policy metadata is not msgpack-serialisable: {exc}"
            ) from exc
        self._send_tracebacks = send_tracebacks
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._stopping = False

    @property
    def port(self) -> int:
        """The bound TCP port (valid once ``serve`` has called its ``on_ready`` callback)."""
        if self._port is None:
            raise RuntimeError("WebsocketPolicyServer.port: the server is not listening yet")
        return self._port

    async def serve(self, stop: asyncio.Event, on_ready: Callable[[str, int], None] | None = None) -> None:
        """Listen until ``stop`` is set, then close every connection and return.

        ``on_ready(host, port)`` is called once the socket is bound.
        """
        self._stopping = False
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="policy-infer"
        )
        try:
            async with serve(
                self._handle_connection,
                self._host,
                self._requested_port,
                compression=None,
                max_size=self._max_request_bytes,
                max_queue=_FRAME_BUFFER,
                process_request=self._process_request,
            ) as server:
                self._port = int(next(iter(server.sockets)).getsockname()[1])
                logger.info(
                    "policy server listening on ws://%s:%d (api key %s, max request %d bytes, max queue %d, "
                    "idle timeout %s)",
                    self._host,
                    self._port,
                    "required" if self._api_key else "off",
                    self._max_request_bytes,
                    self._max_queue,
                    "off" if self._idle_timeout is None else f"{self._idle_timeout:g} s",
                )
                if on_ready is not None:
                    on_ready(self._host, self._port)
                await stop.wait()
                logger.info("policy server shutting down")
                self._stopping = True
                # Drop queued requests first so closing does not wait for a backlog of inferences.
                self._executor.shutdown(wait=False, cancel_futures=True)
                server.close()
                await server.wait_closed()
        finally:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None

    def run(self, on_ready: Callable[[str, int], None] | None = None) -> None:
        """Serve in the calling (main) thread until SIGINT or SIGTERM, then shut down cleanly and return.

        A second signal during shutdown falls back to Python's default handling.
        """

        async def main() -> None:
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            signals = (signal.SIGINT, signal.SIGTERM)

            def on_signal() -> None:
                for sig in signals:
                    loop.remove_signal_handler(sig)
                stop.set()

            for sig in signals:
                loop.add_signal_handler(sig, on_signal)
            try:
                await self.serve(stop, on_ready)
            finally:
                for sig in signals:
                    loop.remove_signal_handler(sig)

        asyncio.run(main())

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        """``/healthz`` answers 200; with an API key, a handshake without the right header gets 401."""
        if request.path == HEALTH_PATH:
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self._api_key is not None:
            header = request.headers.get(API_KEY_HEADER)
            if not api_key_matches(header, self._api_key):
                logger.warning(
                    "refused a connection from %s: %s API key (HTTP 401)",
                    connection.remote_address,
                    "missing" if header is None else "wrong",
                )
                response = connection.respond(
                    http.HTTPStatus.UNAUTHORIZED,
                    f"missing or wrong API key: send the header '{API_KEY_HEADER}: {API_KEY_SCHEME} <key>'\n",
                )
                response.headers["WWW-Authenticate"] = API_KEY_SCHEME
                return response
        return None

    async def _handle_connection(self, ws: ServerConnection) -> None:
        logger.info("connection from %s opened", ws.remote_address)
        try:
            await ws.send(self._metadata_frame)
            prev_total_ms: float | None = None
            session: dict[str, Any] = {}  # this connection's state: the last chunk sent ("actions")
            while True:
                try:
                    async with asyncio.timeout(self._idle_timeout):
                        message = await ws.recv()  # cancelling recv loses no data (websockets docs)
                except TimeoutError:
                    logger.info(
                        "connection from %s idle for %g s; closing it", ws.remote_address, self._idle_timeout
                    )
                    await ws.close(CloseCode.NORMAL_CLOSURE, "idle timeout")
                    return
                start = time.perf_counter()
                try:
                    reply = await self._answer(message, session)
                except Exception as exc:  # a server bug must not take the connection down
                    logger.exception("failed to answer a request")
                    reply = error_reply(
                        ErrorType.INTERNAL,
                        f"the server failed on this request: {type(exc).__name__}: {exc}",
                        traceback=traceback.format_exc() if self._send_tracebacks else None,
                    )
                if reply is None:  # shutting down
                    return
                if prev_total_ms is not None:
                    reply.setdefault(TIMING_KEY, {})["prev_total_ms"] = prev_total_ms
                await ws.send(self._pack_reply(reply))
                prev_total_ms = (time.perf_counter() - start) * 1000.0
        except websockets.ConnectionClosed as exc:
            if exc.sent is not None and exc.sent.code == CloseCode.MESSAGE_TOO_BIG:
                logger.warning(
                    "closed the connection from %s (code 1009): a request frame exceeded max_request_bytes=%d",
                    ws.remote_address,
                    self._max_request_bytes,
                )
        finally:
            logger.info("connection from %s closed", ws.remote_address)

    async def _answer(
        self, message: str | bytes, session: dict[str, Any] | None = None
    ) -> dict[str, Any] | None:
        """Turn one request frame into a reply dict (an output or an error); ``None`` if shutting down.
        ``session``: the connection's state (the last chunk sent, for real-time chunking requests)."""
        session = {} if session is None else session
        if isinstance(message, str):
            return error_reply(
                ErrorType.DECODE,
                f"expected a binary frame holding a msgpack-numpy dict, found a text frame ({len(message)} chars)",
            )
        try:
            obs = msgpack_numpy.unpackb(message)
        except msgpack_numpy.CodecError as exc:
            return error_reply(ErrorType.DECODE, f"{exc} (frame of {len(message)} bytes)")
        if not isinstance(obs, dict):
            return error_reply(
                ErrorType.VALIDATION, f"expected an observation dict, found {type(obs).__name__}"
            )
        try:
            infer_kwargs = rtc_arguments(obs.pop(RTC_KEY, None), session.get("actions"))
        except ValueError as exc:
            return error_reply(ErrorType.VALIDATION, str(exc), key=RTC_KEY)
        if self._spec is not None:
            try:
                validate_observation(obs, self._spec)
            except InputValidationError as exc:
                return error_reply(ErrorType.VALIDATION, str(exc), key=exc.key)

        assert self._executor is not None
        if self._in_flight > self._max_queue:  # one in-flight request runs, the others wait
            return error_reply(
                ErrorType.BUSY,
                f"the server is busy: {self._in_flight - 1} requests already wait for the policy "
                f"(max_queue={self._max_queue}); retry later",
            )
        submitted = time.perf_counter()
        try:
            future = asyncio.get_running_loop().run_in_executor(
                self._executor, self._timed_infer, obs, submitted, infer_kwargs
            )
        except RuntimeError:  # the executor is shut down: we are stopping
            if self._stopping:
                return None
            raise
        self._in_flight += 1
        try:
            output, queue_ms, infer_ms = await future
        except asyncio.CancelledError:  # dropped from the queue because we are stopping
            if self._stopping:
                return None
            raise
        except Exception as exc:
            logger.warning("policy.infer raised %s: %s", type(exc).__name__, exc)
            return error_reply(
                ErrorType.INFERENCE,
                f"policy.infer raised {type(exc).__name__}: {exc}",
                traceback=traceback.format_exc() if self._send_tracebacks else None,
            )
        finally:
            self._in_flight -= 1
        if not isinstance(output, Mapping):
            return error_reply(
                ErrorType.INFERENCE, f"policy.infer returned {type(output).__name__}, expected a dict"
            )
        reply = dict(output)
        if "actions" in reply:
            session["actions"] = reply["actions"]
        reply[TIMING_KEY] = {"infer_ms": infer_ms, "queue_ms": queue_ms}
        return reply

    def _timed_infer(
        self, obs: dict, submitted: float, kwargs: Mapping[str, Any] | None = None
    ) -> tuple[Any, float, float]:
        start = time.perf_counter()
        output = self._policy.infer(obs, **(kwargs or {}))
        end = time.perf_counter()
        return output, (start - submitted) * 1000.0, (end - start) * 1000.0

    def _pack_reply(self, reply: dict[str, Any]) -> bytes:
        try:
            return msgpack_numpy.packb(reply)
        except msgpack_numpy.CodecError as exc:
            timing = reply.get(TIMING_KEY)
            err = error_reply(ErrorType.INFERENCE, f"the policy output cannot be encoded: {exc}")
            if timing is not None:
                err[TIMING_KEY] = timing
            return msgpack_numpy.packb(err)


class ServerThread:
    """Run a ``WebsocketPolicyServer`` on its own event loop in a background thread.

    For tests, notebooks and in-process examples; use ``WebsocketPolicyServer.run`` for a real server.
    Use as a context manager, or call ``start`` and ``stop``.
    """

    def __init__(self, server: WebsocketPolicyServer, *, start_timeout: float = 10.0):
        self._server = server
        self._start_timeout = start_timeout
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_event: asyncio.Event | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="policy-server", daemon=True)

    @property
    def port(self) -> int:
        """The bound port."""
        return self._server.port

    def start(self) -> ServerThread:
        """Start the thread and wait until the server listens; re-raise a start-up failure."""
        self._thread.start()
        if not self._ready.wait(self._start_timeout):
            raise TimeoutError(f"ServerThread: server not listening after {self._start_timeout} s")
        if self._error is not None:
            raise RuntimeError(f"ServerThread: server failed to start: {self._error}") from self._error
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Ask the server to shut down and wait for the thread to end."""
        if self._loop is not None and self._stop_event is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop_event.set)
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError(f"ServerThread: server still running {timeout} s after stop")

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def _main(self) -> None:
        async def main() -> None:
            self._loop = asyncio.get_running_loop()
            self._stop_event = asyncio.Event()
            await self._server.serve(self._stop_event, on_ready=lambda host, port: self._ready.set())

        try:
            asyncio.run(main())
        except BaseException as exc:
            self._error = exc
            logger.exception("policy server thread failed")
        finally:
            self._ready.set()
