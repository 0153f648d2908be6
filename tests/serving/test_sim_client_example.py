"""examples/sim_client.py's adapter: the served policy sees the simulator's observation minus its
ground-truth keys, and the in-process spec checks sensor names. (The full closed loop needs MJX compiles,
far too slow for a unit test; it is run by hand, see docs/serving.md.)"""

from __future__ import annotations

import importlib.util
import pathlib

import numpy as np
import pytest

from ftp1_jax.serving.builtin_policies import EchoPolicy
from ftp1_jax.serving.client import WebsocketClientPolicy
from ftp1_jax.serving.protocol import ServerError
from ftp1_jax.serving.server import ServerThread
from ftp1_jax.serving.server import WebsocketPolicyServer

EXAMPLE = pathlib.Path(__file__).resolve().parents[2] / "examples" / "sim_client.py"


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("sim_client_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def sim_like_obs(sensor: str = "SimGelSight") -> dict:
    """An observation laid out as ftp1_jax.sim.rollout builds it for one environment."""
    rng = np.random.default_rng(0)
    state = np.zeros(120)
    state[9:12] = [0.1, -0.05, 0.2]
    state[44] = 0.06
    return {
        "state": state,
        "prompt": "grasp a can of 5 cm without over-pressing and lift it",
        "images/camera_main_rgb": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        "tactile/right_tactile_gelsight": rng.integers(0, 256, (2, 16, 16, 3), dtype=np.uint8),
        "tactile_area/right_tactile_gelsight": np.array([0, 1], np.int32),
        "tactile_sensor/right_tactile_gelsight": sensor,
        "tactile_type/right_tactile_gelsight": "image",
        "env_index": 3,
        "privileged": {"wrist_pos": np.array([0.1, -0.05, 0.2]), "opening": np.float32(0.06)},
        "episode_info": {"can_half": 0.025, "anything": {1, 2}},  # a set cannot even be encoded
    }


def test_served_policy_strips_simulator_only_keys(example) -> None:
    policy = EchoPolicy(example.sim_input_spec(("SimGelSight", "SimWristFT")), action_horizon=4)
    with ServerThread(WebsocketPolicyServer(policy, "127.0.0.1", 0)) as running:
        client = WebsocketClientPolicy("127.0.0.1", running.port, connect_timeout=5.0, request_timeout=10.0)
        with client:
            served = example.ServedPolicy(client)
            assert (
                served.needs_images is False and served.action_dim == 120 and served.tactile_sensors is None
            )
            obs = sim_like_obs()
            reply = served.infer(obs)
            sent = reply["observation"]
            assert set(sent) == set(obs) - {"env_index", "privileged", "episode_info"}
            for key, value in sent.items():
                np.testing.assert_array_equal(value, obs[key], err_msg=key)
            np.testing.assert_array_equal(reply["actions"], np.tile(obs["state"].astype(np.float32), (4, 1)))
            with pytest.raises(ServerError, match="unknown sensor 'SimOptical2'") as info:
                served.infer(sim_like_obs("SimOptical2"))
            assert info.value.key == "tactile_sensor/right_tactile_gelsight"
