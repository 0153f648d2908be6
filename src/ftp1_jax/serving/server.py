"""An asyncio websocket server that serves one ``BasePolicy`` with openpi's protocol (see ``protocol.py``).

``policy.infer`` runs on a single worker thread, so the event loop keeps accepting connections, answering
``/healthz`` and keepalive pings while the (non re-entrant) JAX policy works; requests from several clients
queue for that worker. Malformed requests get an error reply and the connection stays open.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import http
import logging
import signal
import threading
import time
import traceback
from collections.abc import Callable
from collections.abc import Mapping
from typing import Any

import websockets
from websockets.asyncio.server import ServerConnection
from websockets.asyncio.server import serve
from websockets.http11 import Request
from websockets.http11 import Response

from ftp1_jax.policies.base import BasePolicy
from ftp1_jax.policies.base import InputValidationError
from ftp1_jax.policies.base import validate_observation
from ftp1_jax.serving import msgpack_numpy
from ftp1_jax.serving.protocol import INPUT_SPEC_METADATA_KEY
from ftp1_jax.serving.protocol import TIMING_KEY
from ftp1_jax.serving.protocol import ErrorType
from ftp1_jax.serving.protocol import error_reply

logger = logging.getLogger("ftp1_jax.serving")

HEALTH_PATH = "/healthz"


def _health_check(connection: ServerConnection, request: Request) -> Response | None:
    if request.path == HEALTH_PATH:
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None


class WebsocketPolicyServer:
    """Serve ``policy`` over websockets at ``ws://host:port``.

    Args:
      policy: the policy; ``policy.input_spec`` (if not ``None``) validates every request.
      host: interface to bind (``"0.0.0.0"`` for all, ``"127.0.0.1"`` for loopback only).
      port: TCP port; ``0`` picks a free one (read it from ``port`` once the server is ready).
      metadata: sent to clients on connect; defaults to ``policy.metadata``. The input spec is added under
        ``"input_spec"`` unless that key is already there.
      send_tracebacks: include the server-side traceback in ``InferenceError`` replies.
    """

    def __init__(
        self,
        policy: BasePolicy,
        host: str = "0.0.0.0",
        port: int = 8000,
        *,
        metadata: Mapping[str, Any] | None = None,
        send_tracebacks: bool = True,
    ):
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
                max_size=None,
                process_request=_health_check,
            ) as server:
                self._port = int(next(iter(server.sockets)).getsockname()[1])
                logger.info("policy server listening on ws://%s:%d", self._host, self._port)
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

    async def _handle_connection(self, ws: ServerConnection) -> None:
        logger.info("connection from %s opened", ws.remote_address)
        try:
            await ws.send(self._metadata_frame)
            prev_total_ms: float | None = None
            while True:
                message = await ws.recv()
                start = time.perf_counter()
                try:
                    reply = await self._answer(message)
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
        except websockets.ConnectionClosed:
            pass
        finally:
            logger.info("connection from %s closed", ws.remote_address)

    async def _answer(self, message: str | bytes) -> dict[str, Any] | None:
        """Turn one request frame into a reply dict (an output or an error); ``None`` if shutting down."""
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
        if self._spec is not None:
            try:
                validate_observation(obs, self._spec)
            except InputValidationError as exc:
                return error_reply(ErrorType.VALIDATION, str(exc), key=exc.key)

        assert self._executor is not None
        submitted = time.perf_counter()
        try:
            future = asyncio.get_running_loop().run_in_executor(
                self._executor, self._timed_infer, obs, submitted
            )
        except RuntimeError:  # the executor is shut down: we are stopping
            if self._stopping:
                return None
            raise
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
        if not isinstance(output, Mapping):
            return error_reply(
                ErrorType.INFERENCE, f"policy.infer returned {type(output).__name__}, expected a dict"
            )
        reply = dict(output)
        reply[TIMING_KEY] = {"infer_ms": infer_ms, "queue_ms": queue_ms}
        return reply

    def _timed_infer(self, obs: dict, submitted: float) -> tuple[Any, float, float]:
        start = time.perf_counter()
        output = self._policy.infer(obs)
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
