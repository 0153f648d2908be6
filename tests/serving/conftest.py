"""Fixtures for the serving tests: a deterministic FTP-1-shaped test policy and a loopback server."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from ftp1_jax.policies.base import ArraySpec
from ftp1_jax.policies.base import PolicyInputSpec
from ftp1_jax.policies.base import StringSpec
from ftp1_jax.serving.client import WebsocketClientPolicy
from ftp1_jax.serving.server import ServerThread
from ftp1_jax.serving.server import WebsocketPolicyServer

HORIZON = 7  # deliberately not 32 or 50, so a default-shaped chunk would not pass by accident
STATE_DIM = 120
SENSORS = frozenset({"GelSightMini", "DIGIT"})


def make_spec() -> PolicyInputSpec:
    """Images of any size, a 120-D float32 state, a prompt and one 2-pad image tactile group."""
    return PolicyInputSpec(
        fields={
            "images/camera_main_rgb": ArraySpec((None, None, 3), ("uint8",)),
            "images/right_wrist_camera_rgb": ArraySpec((None, None, 3), ("uint8",), required=False),
            "state": ArraySpec((STATE_DIM,), ("float32",)),
            "prompt": StringSpec(),
            "tactile/right_gripper/data": ArraySpec((2, None, None, 3), ("uint8",)),
            "tactile/right_gripper/areas": ArraySpec((2,), ("int32", "int64")),
            "tactile/right_gripper/sensor": StringSpec(SENSORS, label="sensor"),
        }
    )


class DeterministicPolicy:
    """Actions depend on every input (state, image and tactile means, prompt length, sensor, areas).

    Records how many ``infer`` calls overlap, to check the server never calls it re-entrantly. ``gate``,
    when set, makes ``infer`` block until the test opens it.
    """

    def __init__(self) -> None:
        self._spec = make_spec()
        self.calls = 0
        self.max_active = 0
        self._active = 0
        self._count_lock = threading.Lock()
        self.gate: threading.Event | None = None
        self.entered = threading.Event()
        self.delay_s = 0.0

    @property
    def metadata(self) -> dict:
        return {"policy": "deterministic-test", "action_horizon": HORIZON}

    @property
    def input_spec(self) -> PolicyInputSpec:
        return self._spec

    def infer(self, obs: dict) -> dict:
        with self._count_lock:
            self._active += 1
            self.calls += 1
            self.max_active = max(self.max_active, self._active)
        try:
            self.entered.set()
            if self.gate is not None:
                self.gate.wait(10.0)
            if self.delay_s:
                time.sleep(self.delay_s)
            if obs["prompt"] == "raise":
                raise RuntimeError("policy exploded on purpose")
            return expected_output(obs)
        finally:
            with self._count_lock:
                self._active -= 1


def expected_output(obs: dict) -> dict:
    """The deterministic policy's output, computed independently of any server."""
    images = obs["images"] if "images" in obs else {"camera_main_rgb": obs["images/camera_main_rgb"]}
    tactile = obs["tactile"]["right_gripper"]
    image_term = np.float32(np.mean(images["camera_main_rgb"], dtype=np.float64) / 255.0)
    tactile_term = np.float32(np.mean(tactile["data"], dtype=np.float64) / 255.0)
    sensor_term = np.float32(sorted(SENSORS).index(tactile["sensor"]))
    steps = np.arange(1, HORIZON + 1, dtype=np.float32)[:, None] / np.float32(HORIZON)
    actions = obs["state"][None, :] * steps + image_term + 2 * tactile_term + 3 * sensor_term
    return {
        "actions": actions.astype(np.float32),
        "prompt_len": np.int64(len(obs["prompt"])),
        "areas_sum": np.asarray(tactile["areas"]).sum(),
    }


def make_obs(seed: int, height: int = 24, width: int = 32, sensor: str = "GelSightMini") -> dict:
    """A valid observation (odd image sizes: the spec leaves H and W free)."""
    rng = np.random.default_rng(seed)
    return {
        "images": {"camera_main_rgb": rng.integers(0, 256, (height, width, 3), dtype=np.uint8)},
        "state": rng.standard_normal(STATE_DIM).astype(np.float32),
        "prompt": f"pick up the cube {seed}",
        "tactile": {
            "right_gripper": {
                "data": rng.integers(0, 256, (2, 16, 12, 3), dtype=np.uint8),
                "areas": np.array([0, 1], dtype=np.int32),
                "sensor": sensor,
            }
        },
    }


@pytest.fixture
def policy() -> DeterministicPolicy:
    return DeterministicPolicy()


@pytest.fixture
def server(policy: DeterministicPolicy) -> Iterator[ServerThread]:
    """A real server on a free loopback port, in a background thread."""
    with ServerThread(WebsocketPolicyServer(policy, "127.0.0.1", 0)) as running:
        yield running


@pytest.fixture
def obs_factory():
    """``make_obs(seed, height=24, width=32, sensor="GelSightMini")``."""
    return make_obs


@pytest.fixture
def expected():
    """``expected_output(obs)``: the deterministic policy's answer computed in-process."""
    return expected_output


@pytest.fixture
def run_clients():
    """``run(running, n_clients, worker, *, together=False, timeout_s=30.0) -> errors``: ``worker(client, c)`` on
    one thread per client c, each with its own ``WebsocketClientPolicy`` of the server ``running`` (``together``:
    they start their requests at once, behind a barrier); returns what the workers raised."""

    def run(
        running: ServerThread, n_clients: int, worker, *, together: bool = False, timeout_s: float = 30.0
    ):
        errors: list[BaseException] = []
        start = threading.Barrier(n_clients) if together else None

        def body(c: int) -> None:
            try:
                with WebsocketClientPolicy(
                    "127.0.0.1", running.port, connect_timeout=5.0, request_timeout=10.0
                ) as client:
                    if start is not None:
                        start.wait(5.0)
                    worker(client, c)
            except BaseException as exc:
                errors.append(exc)

        threads = [threading.Thread(target=body, args=(c,)) for c in range(n_clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout_s)
        alive = [i for i, t in enumerate(threads) if t.is_alive()]
        if alive:
            errors.append(TimeoutError(f"clients {alive} still running after {timeout_s} s"))
        return errors

    return run
