"""Step through a policy's action chunk one action at a time, querying the policy once per chunk."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ftp1_jax.policies.base import BasePolicy
from ftp1_jax.policies.base import PolicyInputSpec


class ActionChunkBroker:
    """Wrap ``policy`` so that each ``infer`` returns one step of a cached chunk.

    The first call (and every ``action_horizon``-th call after it) forwards the observation to ``policy``;
    the other calls ignore their observation and return the next row of each chunked array. Arrays named in
    ``chunk_keys`` must have a leading (time) axis of at least ``action_horizon``; every other value of the
    reply (e.g. ``server_timing``) is passed through unchanged.

    Args:
      policy: the wrapped policy (local or a ``WebsocketClientPolicy``).
      action_horizon: how many steps of each chunk to execute before querying again.
      chunk_keys: the reply keys holding chunks.
    """

    def __init__(self, policy: BasePolicy, action_horizon: int, *, chunk_keys: Sequence[str] = ("actions",)):
        if not isinstance(action_horizon, int) or action_horizon < 1:
            raise ValueError(f"ActionChunkBroker: expected action_horizon >= 1, found {action_horizon!r}")
        self._policy = policy
        self._horizon = action_horizon
        self._chunk_keys = tuple(chunk_keys)
        self._chunk: dict[str, Any] | None = None
        self._step = 0

    @property
    def metadata(self) -> dict:
        """The wrapped policy's metadata."""
        return self._policy.metadata

    @property
    def input_spec(self) -> PolicyInputSpec | None:
        """The wrapped policy's input spec."""
        return self._policy.input_spec

    def infer(self, obs: dict) -> dict:
        """Return step ``k`` of the current chunk, fetching a new chunk when ``k`` wraps to 0."""
        if self._chunk is None:
            reply = self._policy.infer(obs)
            for key in self._chunk_keys:
                value = reply.get(key)
                if not isinstance(value, np.ndarray) or value.ndim < 1 or value.shape[0] < self._horizon:
                    found = f"shape {value.shape}" if isinstance(value, np.ndarray) else type(value).__name__
                    raise ValueError(
                        f"ActionChunkBroker: reply key {key!r} must be an array with a leading axis of at least "
                        f"{self._horizon} (the action horizon), found {found}"
                    )
            self._chunk = reply
            self._step = 0
        out = {
            key: (value[self._step] if key in self._chunk_keys else value)
            for key, value in self._chunk.items()
        }
        self._step += 1
        if self._step >= self._horizon:
            self.reset()
        return out

    def reset(self) -> None:
        """Forget the cached chunk so the next ``infer`` queries the policy (call at episode start)."""
        self._chunk = None
        self._step = 0
