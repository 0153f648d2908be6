"""ActionChunkBroker: one policy query per chunk, one row per step, pass-through of non-chunk keys."""

from __future__ import annotations

import numpy as np
import pytest

from ftp1_jax.serving.action_chunk_broker import ActionChunkBroker
from ftp1_jax.serving.builtin_policies import EchoPolicy


class CountingPolicy:
    """Chunk row k of query q is q*100 + k, so every returned row says which query and step it came from."""

    metadata: dict = {"policy": "counting"}  # noqa: RUF012
    input_spec = None

    def __init__(self, chunk: int = 6) -> None:
        self.queries = 0
        self.chunk = chunk

    def infer(self, obs: dict) -> dict:
        self.queries += 1
        rows = self.queries * 100 + np.arange(self.chunk, dtype=np.float32)
        return {"actions": np.stack([rows, -rows], axis=1), "server_timing": {"infer_ms": 1.0}}


def test_broker_steps_through_chunks_and_requeries() -> None:
    policy = CountingPolicy(chunk=6)
    broker = ActionChunkBroker(policy, action_horizon=4)
    rows = [broker.infer({})["actions"] for _ in range(9)]
    assert policy.queries == 3
    assert [r[0] for r in rows] == [100, 101, 102, 103, 200, 201, 202, 203, 300]
    np.testing.assert_array_equal(rows[5], [201.0, -201.0])
    assert broker.infer({})["server_timing"] == {"infer_ms": 1.0}
    broker.reset()
    assert broker.infer({})["actions"][0] == 400 and policy.queries == 4
    assert broker.metadata == {"policy": "counting"} and broker.input_spec is None


def test_broker_rejects_short_chunks_and_bad_horizon() -> None:
    with pytest.raises(ValueError, match=r"at least 7 .*found shape \(6, 2\)"):
        ActionChunkBroker(CountingPolicy(chunk=6), action_horizon=7).infer({})
    with pytest.raises(ValueError, match="expected action_horizon >= 1, found 0"):
        ActionChunkBroker(CountingPolicy(), action_horizon=0)


def test_broker_over_echo_policy_holds_the_first_state_for_a_chunk() -> None:
    broker = ActionChunkBroker(EchoPolicy(action_horizon=3, echo_inputs=False), action_horizon=3)
    states = [np.full(120, float(i), np.float32) for i in range(4)]
    firsts = [broker.infer({"state": s})["actions"][0] for s in states]
    assert firsts == [0.0, 0.0, 0.0, 3.0]  # steps 1 and 2 replay the chunk computed from state 0
