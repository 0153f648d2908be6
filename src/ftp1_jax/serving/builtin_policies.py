"""Two built-in stand-in policies for protocol tests, benchmarks and driving the simulator without a checkpoint.

Neither is a learned policy. Both read the current state (the last row of ``obs[state_key]``, zero-padded or
cut to ``action_dim``) and output an ``(action_horizon, action_dim)`` float32 ``"actions"`` chunk:

- ``EchoPolicy``: every action equals the current state ("hold still"), deterministic; with
  ``echo_inputs=True`` it also returns the observation itself under ``"observation"``.
- ``RandomPolicy``: the current state plus Gaussian noise of std ``scale`` from its own seeded generator.

Their metadata carries ``"needs_images": False`` (they never read images), which clients such as the
simulator example use to skip rendering.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from ftp1_jax.policies.base import ArraySpec
from ftp1_jax.policies.base import PolicyInputSpec
from ftp1_jax.policies.base import flatten_observation

ACTION_DIM = 120  # FTP-1's unified action space
ACTION_HORIZON = 32


def builtin_input_spec(state_key: str = "state", state_dim: int = ACTION_DIM) -> PolicyInputSpec:
    """The spec used by the built-in policies when none is given: a float ``state`` of ``(state_dim,)``
    (any other keys, e.g. images, prompt or tactile groups, are let through unchecked)."""
    return PolicyInputSpec(
        fields={state_key: ArraySpec((state_dim,), ("float32", "float64"))},
        allow_extra=True,
    )


def hold_actions(obs: dict[str, Any], state_key: str, action_horizon: int, action_dim: int) -> np.ndarray:
    """An ``(action_horizon, action_dim)`` float32 chunk repeating the current state (the last row of the state)."""
    flat = flatten_observation(obs)
    if state_key not in flat:
        raise KeyError(f"observation has no state key {state_key!r}; it has {sorted(flat)}")
    state = np.asarray(flat[state_key], dtype=np.float32)
    row = state.reshape(-1) if state.ndim < 2 else state.reshape(-1, state.shape[-1])[-1]
    out = np.zeros((action_horizon, action_dim), np.float32)
    n = min(action_dim, row.shape[0])
    out[:, :n] = row[:n]
    return out


class _HoldPolicy:
    """What both stand-ins share: the input spec, the state key and the chunk shape."""

    name = "hold"

    def __init__(
        self, input_spec: PolicyInputSpec | None, state_key: str, action_horizon: int, action_dim: int
    ):
        self._spec = builtin_input_spec(state_key, action_dim) if input_spec is None else input_spec
        self._state_key = state_key
        self._horizon = action_horizon
        self._dim = action_dim

    @property
    def metadata(self) -> dict:
        """Names the policy and its chunk shape."""
        return {
            "policy": self.name,
            "action_horizon": self._horizon,
            "action_dim": self._dim,
            "needs_images": False,
        }

    @property
    def input_spec(self) -> PolicyInputSpec:
        """The accepted observation."""
        return self._spec

    def _hold(self, obs: dict) -> np.ndarray:
        return hold_actions(obs, self._state_key, self._horizon, self._dim)


class EchoPolicy(_HoldPolicy):
    """Deterministic stand-in: hold-still actions from the state; optionally echoes the observation back."""

    name = "echo"

    def __init__(
        self,
        input_spec: PolicyInputSpec | None = None,
        *,
        state_key: str = "state",
        action_horizon: int = ACTION_HORIZON,
        action_dim: int = ACTION_DIM,
        echo_inputs: bool = True,
    ):
        super().__init__(input_spec, state_key, action_horizon, action_dim)
        self._echo = echo_inputs

    def infer(self, obs: dict) -> dict:
        """``{"actions": hold chunk}`` plus ``"observation": obs`` when echoing."""
        out: dict[str, Any] = {"actions": self._hold(obs)}
        if self._echo:
            out["observation"] = obs
        return out


class RandomPolicy(_HoldPolicy):
    """Random stand-in: the current state plus N(0, scale²) noise per action entry (seeded, own generator)."""

    name = "random"

    def __init__(
        self,
        input_spec: PolicyInputSpec | None = None,
        *,
        state_key: str = "state",
        action_horizon: int = ACTION_HORIZON,
        action_dim: int = ACTION_DIM,
        scale: float = 0.01,
        seed: int = 0,
    ):
        super().__init__(input_spec, state_key, action_horizon, action_dim)
        self._scale = float(scale)
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()  # np.random.Generator is not thread-safe

    @property
    def metadata(self) -> dict:
        """Names the policy, its chunk shape and noise scale."""
        return {**super().metadata, "scale": self._scale}

    def infer(self, obs: dict) -> dict:
        """``{"actions": state + noise}``."""
        base = self._hold(obs)
        with self._lock:
            noise = self._rng.standard_normal(base.shape, dtype=np.float32)
        return {"actions": base + np.float32(self._scale) * noise}
