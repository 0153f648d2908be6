"""A small synchronous websocket client that behaves like a local ``BasePolicy``.

It talks to ``WebsocketPolicyServer`` and to openpi's server alike (same msgpack-numpy frames, metadata on
connect). Error replies, binary (ours) or text (openpi's), raise ``ServerError``.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time

import websockets
from websockets.sync.client import ClientConnection
from websockets.sync.client import connect

from ftp1_jax.policies.base import PolicyInputSpec
from ftp1_jax.policies.base import validate_observation
from ftp1_jax.serving import msgpack_numpy
from ftp1_jax.serving.protocol import API_KEY_HEADER
from ftp1_jax.serving.protocol import API_KEY_SCHEME
from ftp1_jax.serving.protocol import INPUT_SPEC_METADATA_KEY
from ftp1_jax.serving.protocol import ServerError
from ftp1_jax.serving.protocol import is_error_reply

logger = logging.getLogger("ftp1_jax.serving")


class WebsocketClientPolicy:
    """Connect to a policy server; ``infer(obs)`` sends one observation and returns the reply dict.

    Args:
      host: server host, or a full ``ws://`` / ``wss://`` URI (then ``port`` is ignored).
      port: server port.
      api_key: sent as ``Authorization: Api-Key <key>`` (as openpi-client does); a server started with an
        API key refuses a handshake without it (HTTP 401), and the client then raises ``PermissionError`` at
        once instead of retrying.
      connect_timeout: keep retrying the connection for this many seconds before raising ``ConnectionError``
        (openpi-client retries forever; a robot loop usually prefers a bounded wait).
      retry_interval: seconds between connection attempts.
      validate: check observations against the server's input spec (from its metadata) before sending.
      request_timeout: seconds to wait for each reply (``None``: forever). On a timeout the connection is
        closed (a late reply would otherwise be taken as the answer to the next request) and ``TimeoutError``
        is raised.

    One request is in flight at a time per client (calls from several threads are serialised); open one
    client per thread for concurrency.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int | None = 8000,
        *,
        api_key: str | None = None,
        connect_timeout: float = 30.0,
        retry_interval: float = 0.5,
        validate: bool = False,
        request_timeout: float | None = None,
    ):
        if host.startswith(("ws://", "wss://")):
            self._uri = host
        else:
            self._uri = f"ws://{host}" + (f":{port}" if port is not None else "")
        self._api_key = api_key
        self._lock = threading.Lock()
        self._stack = contextlib.ExitStack()
        self._ws, self._metadata = self._connect(connect_timeout, retry_interval)
        spec = self._metadata.get(INPUT_SPEC_METADATA_KEY) if isinstance(self._metadata, dict) else None
        self._input_spec: PolicyInputSpec | None = None
        if spec is not None:
            try:
                self._input_spec = PolicyInputSpec.from_dict(spec)
            except (
                ValueError,
                KeyError,
                TypeError,
                AttributeError,
            ) as exc:  # e.g. a non-ftp1 server's own key
                logger.warning("ignoring unreadable input_spec in the server metadata: %s", exc)
        self._validate = validate
        self._request_timeout = request_timeout

    def _connect(self, timeout: float, retry_interval: float) -> tuple[ClientConnection, dict]:
        headers = {API_KEY_HEADER: f"{API_KEY_SCHEME} {self._api_key}"} if self._api_key else None
        deadline = time.monotonic() + timeout
        while True:
            try:
                # Entered as a context manager (left in ``close``): websockets >= 17.1 deprecates bare connect().
                ws = self._stack.enter_context(
                    connect(
                        self._uri,
                        compression=None,
                        max_size=None,
                        additional_headers=headers,
                        open_timeout=timeout,
                    )
                )
                break
            except (OSError, websockets.InvalidHandshake, TimeoutError) as exc:
                if isinstance(exc, websockets.InvalidStatus) and exc.response.status_code == 401:
                    raise PermissionError(
                        f"WebsocketClientPolicy: {self._uri} refused the connection (HTTP 401): "
                        f"{'wrong' if self._api_key else 'no'} API key; pass api_key=KEY"
                    ) from exc
                if time.monotonic() + retry_interval > deadline:
                    raise ConnectionError(
                        f"WebsocketClientPolicy: no policy server at {self._uri} after {timeout} s "
                        f"({type(exc).__name__}: {exc})"
                    ) from exc
                logger.info("waiting for policy server at %s ...", self._uri)
                time.sleep(retry_interval)
        first = ws.recv()
        if isinstance(first, str):
            self._stack.close()
            raise ServerError(
                "TextFrame", f"expected a binary metadata frame on connect, found text: {first!r:.500}"
            )
        metadata = msgpack_numpy.unpackb(first)
        return ws, metadata

    @property
    def metadata(self) -> dict:
        """The metadata the server sent on connect."""
        return self._metadata

    def get_server_metadata(self) -> dict:
        """openpi-client's name for ``metadata``."""
        return self._metadata

    @property
    def input_spec(self) -> PolicyInputSpec | None:
        """The server policy's input spec, if its metadata carries one."""
        return self._input_spec

    def infer(self, obs: dict) -> dict:
        """Send ``obs``, wait for the reply; raise ``ServerError`` on an error reply."""
        if self._validate and self._input_spec is not None:
            validate_observation(obs, self._input_spec)
        frame = msgpack_numpy.packb(obs)
        with self._lock:
            self._ws.send(frame)
            try:
                reply = self._ws.recv(timeout=self._request_timeout)
            except TimeoutError:
                self._stack.close()
                raise TimeoutError(
                    f"WebsocketClientPolicy: no reply from {self._uri} within {self._request_timeout} s; "
                    "connection closed"
                ) from None
        if isinstance(reply, str):
            raise ServerError("TextFrame", reply)
        decoded = msgpack_numpy.unpackb(reply)
        if is_error_reply(decoded):
            raise ServerError.from_reply(decoded)
        return decoded

    def close(self) -> None:
        """Close the connection."""
        self._stack.close()

    def __enter__(self) -> WebsocketClientPolicy:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
