"""Websocket policy serving (openpi-compatible msgpack-numpy protocol): server, client, chunk broker."""

from ftp1_jax.serving.action_chunk_broker import ActionChunkBroker
from ftp1_jax.serving.client import WebsocketClientPolicy
from ftp1_jax.serving.protocol import ErrorType
from ftp1_jax.serving.protocol import ServerError
from ftp1_jax.serving.server import ServerThread
from ftp1_jax.serving.server import WebsocketPolicyServer

__all__ = [
    "ActionChunkBroker",
    "ErrorType",
    "ServerError",
    "ServerThread",
    "WebsocketClientPolicy",
    "WebsocketPolicyServer",
]
