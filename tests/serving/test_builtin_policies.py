"""The built-in RandomPolicy: both noise kinds as exact draws of its seeded generator, metadata, bad arguments."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from ftp1_jax.serving.builtin_policies import GRIPPER_DIM
from ftp1_jax.serving.builtin_policies import RandomPolicy


def test_gaussian_noise_is_state_plus_scaled_normal() -> None:
    policy = RandomPolicy(action_horizon=3, action_dim=5, scale=0.5, seed=7)
    state = np.array([[9.0, 9, 9, 9, 9, 9], [1.0, 2, 3, 4, 5, 6]])  # history: the last row is the state
    rng = np.random.default_rng(7)
    for _ in range(2):  # the second query continues the same stream
        actions = policy.infer({"state": state})["actions"]
        expect = np.tile(np.float32([1, 2, 3, 4, 5]), (3, 1)) + np.float32(0.5) * rng.standard_normal(
            (3, 5), dtype=np.float32
        )
        np.testing.assert_array_equal(actions, expect)
    assert policy.metadata == {
        "policy": "random",
        "action_horizon": 3,
        "action_dim": 5,
        "needs_images": False,
        "noise": "gaussian",
        "scale": 0.5,
    }


def test_uniform_noise_draws_wrist_offsets_then_openings() -> None:
    policy = RandomPolicy(action_horizon=4, noise="uniform", scale=0.02, opening_range=(0.01, 0.05), seed=3)
    state = np.arange(120, dtype=np.float32)
    actions = policy.infer({"state": state})["actions"]
    rng = np.random.default_rng(3)
    offsets, openings = rng.uniform(-0.02, 0.02, (4, 3)), rng.uniform(0.01, 0.05, 4)
    expect = np.tile(state, (4, 1))
    expect[:, 0:3] = offsets
    expect[:, GRIPPER_DIM] = openings
    np.testing.assert_array_equal(actions, expect)
    assert GRIPPER_DIM == 44 and actions.dtype == np.float32
    assert policy.metadata["noise"] == "uniform" and policy.metadata["opening_range"] == [0.01, 0.05]


def test_concurrent_queries_draw_disjoint_parts_of_one_stream() -> None:
    policy = RandomPolicy(action_horizon=2, action_dim=4, scale=1.0, seed=11)
    outs: list[np.ndarray] = []
    threads = [
        threading.Thread(target=lambda: outs.append(policy.infer({"state": np.zeros(4)})["actions"]))
        for _ in range(8)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    draws = np.random.default_rng(11).standard_normal((8, 2, 4), dtype=np.float32)
    got = sorted(o.tobytes() for o in outs)
    assert got == sorted(d.tobytes() for d in draws)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"noise": "laplace"}, r"noise must be one of \('gaussian', 'uniform'\), found 'laplace'"),
        ({"scale": -1.0}, "scale must be >= 0, found -1.0"),
        ({"noise": "uniform"}, "opening_range .* is required by noise='uniform'.*opening_range=None"),
        ({"opening_range": (0.0, 0.1)}, r"unused by noise='gaussian'.*opening_range=\(0.0, 0.1\)"),
        ({"noise": "uniform", "opening_range": (0.1, 0.0)}, r"low <= high, found \(0.1, 0.0\)"),
        (
            {"noise": "uniform", "opening_range": (0.0, 0.1), "action_dim": 32},
            "dim 44, so it needs action_dim > 44; found action_dim=32",
        ),
    ],
)
def test_bad_arguments_name_what_was_expected_and_found(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        RandomPolicy(**kwargs)
