"""Two built-in stand-in policies for protocol tests, benchmarks and driving the simulator without a checkpoint.

Neither is a learned policy. Both read the current state (the last row of ``obs[state_key]``, zero-padded or
cut to ``action_dim``) and output an ``(action_horizon, action_dim)`` float32 ``"actions"`` chunk:

- ``EchoPolicy``: every action equals the current state ("hold still"), deterministic; with
  ``echo_inputs=True`` it also returns the observation itself under ``"observation"``.
- ``RandomPolicy``: the current state with seeded random changes from its own generator, chosen by ``noise``:
  ``"gaussian"`` (the default, ``scripts/serve_policy.py --policy random``) adds N(0, scale^2) to every entry;
  ``"uniform"`` (the simulator's random baseline, ``ftp1_jax.sim.api.make_policy("random")``) draws the right
  wrist's translation offset U(-scale, scale) per axis and the right gripper opening U(opening_range).

Both declare ``needs_images = False`` (attribute and metadata: they never read images), which the simulator and
clients such as the simulator example use to skip rendering.
"""

from __future__ import annotations

import threading
from typing import Any
from typing import Literal

import numpy as np

from ftp1_jax.embodiment import unified
from ftp1_jax.policies.base import ArraySpec
from ftp1_jax.policies.base import PolicyInputSpec
from ftp1_jax.policies.base import flatten_observation

ACTION_DIM = unified.ACTION_DIM  # FTP-1's unified action space
ACTION_HORIZON = 32
NOISE_KINDS = ("gaussian", "uniform")
# The dims ``noise="uniform"`` draws: the right wrist's translation (relative to the present pose) and the right
# gripper opening (absolute, metres), as FTP-1's unified action space lays them out.
WRIST_TRANSLATION_DIMS = unified.arm_slice("right", unified.WRIST_POSITION)  # 0..2
GRIPPER_DIM = unified.hand_dim("right", unified.GRIPPER_HAND_SLOT)  # 44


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
    needs_images = False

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
            "needs_images": self.needs_images,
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
    """Random stand-in: every row starts as the current state, then gets seeded random changes (own generator).

    ``noise="gaussian"``: every entry plus N(0, scale^2). ``noise="uniform"``: the right wrist's translation
    (dims 0..2, an offset from the present pose) is set to U(-scale, scale) per axis and the right gripper
    opening (dim 44, metres) to U(*opening_range); the other entries keep the state. Per query it draws, in this
    order, ``(action_horizon, 3)`` offsets then ``(action_horizon,)`` openings (``"uniform"``) or one
    ``(action_horizon, action_dim)`` float32 standard normal (``"gaussian"``).
    """

    name = "random"

    def __init__(
        self,
        input_spec: PolicyInputSpec | None = None,
        *,
        state_key: str = "state",
        action_horizon: int = ACTION_HORIZON,
        action_dim: int = ACTION_DIM,
        noise: Literal["gaussian", "uniform"] = "gaussian",
        scale: float = 0.01,
        opening_range: tuple[float, float] | None = None,
        seed: int = 0,
    ):
        super().__init__(input_spec, state_key, action_horizon, action_dim)
        if noise not in NOISE_KINDS:
            raise ValueError(f"RandomPolicy: noise must be one of {NOISE_KINDS}, found {noise!r}")
        if not scale >= 0:
            raise ValueError(f"RandomPolicy: scale must be >= 0, found {scale}")
        if (opening_range is None) != (noise == "gaussian"):
            raise ValueError(
                "RandomPolicy: opening_range (low, high) metres is required by noise='uniform' and unused by "
                f"noise='gaussian'; found noise={noise!r}, opening_range={opening_range}"
            )
        lo, hi = (0.0, 0.0) if opening_range is None else (float(v) for v in opening_range)
        if not lo <= hi:
            raise ValueError(
                f"RandomPolicy: opening_range must be (low, high) with low <= high, found {opening_range}"
            )
        if noise == "uniform" and action_dim <= GRIPPER_DIM:
            raise ValueError(
                f"RandomPolicy: noise='uniform' draws the gripper opening at dim {GRIPPER_DIM}, so it needs "
                f"action_dim > {GRIPPER_DIM}; found action_dim={action_dim}"
            )
        self._noise = noise
        self._scale = float(scale)
        self._opening_range = (lo, hi)  # drawn only by noise="uniform"
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()  # np.random.Generator is not thread-safe

    @property
    def metadata(self) -> dict:
        """Names the policy, its chunk shape, noise kind and scale (and opening range for ``"uniform"``)."""
        meta = {**super().metadata, "noise": self._noise, "scale": self._scale}
        if self._noise == "uniform":
            meta["opening_range"] = list(self._opening_range)
        return meta

    def infer(self, obs: dict) -> dict:
        """``{"actions": (action_horizon, action_dim) float32}``: the state with the random changes above."""
        actions = self._hold(obs)
        with self._lock:
            if self._noise == "gaussian":
                actions += np.float32(self._scale) * self._rng.standard_normal(
                    actions.shape, dtype=np.float32
                )
            else:
                h = actions.shape[0]
                actions[:, WRIST_TRANSLATION_DIMS] = self._rng.uniform(-self._scale, self._scale, (h, 3))
                actions[:, GRIPPER_DIM] = self._rng.uniform(*self._opening_range, h)
        return {"actions": actions}
