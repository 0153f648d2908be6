"""The asynchronous chunk broker (serving/realtime_broker.py) and the server's per-connection previous chunk."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from ftp1_jax.policies.base import ArraySpec
from ftp1_jax.policies.base import PolicyInputSpec
from ftp1_jax.serving.client import WebsocketClientPolicy
from ftp1_jax.serving.protocol import ServerError
from ftp1_jax.serving.realtime_broker import RealtimeChunkBroker
from ftp1_jax.serving.server import ServerThread
from ftp1_jax.serving.server import WebsocketPolicyServer
from ftp1_jax.serving.server import rtc_arguments

H = 8


def _chunk(q: int) -> np.ndarray:
    """Chunk of query q: row r holds 100·q + r (so an executed row names its query and row)."""
    return (100.0 * q + np.arange(H, dtype=np.float64))[:, None]


def _run(mode: str, delay: int, steps: int, execute: int = 4, skip: int = 1):
    """Drive a broker with an instant policy; returns (commanded row codes or -1 for a hold, queries sent
    (step, request), switches)."""
    broker = RealtimeChunkBroker(execute=execute, delay=delay, mode=mode, skip=skip)
    out, queries = [], []
    for t in range(steps):
        req = broker.poll()
        if req is not None:
            queries.append((t, req))
            broker.deliver(_chunk(len(queries) - 1), frame=f"f{len(queries) - 1}")
        row = broker.act()
        out.append(-1 if row is None else int(row[0][0]))
        if row is not None:
            assert row[1] == f"f{int(row[0][0]) // 100}"  # every row comes with its chunk's frame
    return out, queries, broker.switches


def test_zero_delay_is_the_synchronous_harness_in_every_mode():
    for mode in ("sync", "naive", "rtc"):
        rows, queries, switches = _run(mode, 0, 12)
        assert rows == [1, 2, 3, 4, 101, 102, 103, 104, 201, 202, 203, 204], mode
        assert [t for t, _ in queries] == [0, 4, 8] and switches == [0, 4, 8]


def test_sync_holds_while_the_robot_waits():
    rows, queries, switches = _run("sync", 2, 14)
    assert rows == [-1, -1, 1, 2, 3, 4, -1, -1, 101, 102, 103, 104, -1, -1]
    assert [t for t, _ in queries] == [0, 6, 12] and switches == [2, 8]


def test_naive_async_queries_ahead_and_switches_at_the_row_of_the_present():
    rows, queries, switches = _run("naive", 2, 12)
    # first chunk: nothing to execute yet, so the robot waits for it; then each query goes out 2 steps before
    # the current chunk's 4 rows run out, and its reply takes over at its row 2 + 1 (the present step)
    assert rows == [-1, -1, 1, 2, 3, 4, 103, 104, 105, 106, 203, 204]
    assert [t for t, _ in queries] == [0, 4, 8] and switches == [2, 6, 10]
    assert all(r.prev_actions is None for _, r in queries)


def test_rtc_sends_the_rest_of_the_current_chunk_in_the_new_frame():
    rows, queries, _ = _run("rtc", 2, 12)
    assert rows == [-1, -1, 1, 2, 3, 4, 103, 104, 105, 106, 203, 204]
    (_, first), (t1, second), (t2, third) = queries
    assert first.prev_actions is None
    # query at step 4, 2 steps into chunk 0 (which began at step 2): new row i is chunk 0's row 2 + i; rows
    # 0..2 (the present and the 2 delay steps) are what executes before the switch: chunk 0's rows 2, 3, 4
    np.testing.assert_array_equal(second.prev_actions[:, 0], np.arange(2, H))
    assert second.delay == 2 and second.prev_frame == "f0"
    assert rows[t1 : t1 + 2] == [3, 4]
    np.testing.assert_array_equal(third.prev_actions[:, 0], 100 + np.arange(4, H))
    assert third.prev_frame == "f1" and rows[t2 : t2 + 2] == [105, 106]


def test_a_delay_longer_than_the_chunk_covers_holds_and_clamps_the_frozen_rows():
    rows, queries, _ = _run("rtc", 4, 16, execute=4)
    # chunk 1 begins at its row 4 + 1 and is queried for again at once; its rows run out (H = 8) one step before
    # chunk 2 arrives
    assert rows[:14] == [-1, -1, -1, -1, 1, 2, 3, 4, 105, 106, 107, -1, 205, 206]
    assert queries[2][1].delay == 3  # 4 rows of chunk 1 left: the present + 3


def test_broker_errors_name_what_was_expected():
    with pytest.raises(ValueError, match="mode must be one of"):
        RealtimeChunkBroker(execute=4, delay=0, mode="ensemble")
    with pytest.raises(ValueError, match="delay must be an int >= 0"):
        RealtimeChunkBroker(execute=4, delay=-1, mode="rtc")
    b = RealtimeChunkBroker(execute=4, delay=0, mode="rtc")
    with pytest.raises(ValueError, match="no query is in flight"):
        b.deliver(_chunk(0))
    b.poll()
    with pytest.raises(ValueError, match="not delivered"):
        b.act()
    with pytest.raises(ValueError, match=r"expected a chunk \(H > 0, A\)"):
        b.deliver(np.zeros(3))


class _ContinuingPolicy:
    """Records the RTC arguments of each call; chunk j of the server has rows 100·j + r."""

    def __init__(self):
        self.calls: list[tuple[float, np.ndarray | None, int]] = []
        self.lock = threading.Lock()
        self.input_spec = PolicyInputSpec(fields={"state": ArraySpec((1,), ("float64",))}, allow_extra=False)
        self.metadata = {"action_horizon": H}

    def infer(self, obs: dict, *, prev_actions: np.ndarray | None = None, delay: int = 0) -> dict:
        with self.lock:
            j = len(self.calls)
            self.calls.append((float(obs["state"][0]), prev_actions, delay))
        return {"actions": (100.0 * j + np.arange(H, dtype=np.float64))[:, None] + 0 * obs["state"][0]}


def test_server_carries_the_previous_chunk_per_connection():
    policy = _ContinuingPolicy()
    server = WebsocketPolicyServer(policy, port=0)
    with ServerThread(server) as running:
        a = WebsocketClientPolicy("127.0.0.1", running.port, connect_timeout=5.0, request_timeout=10.0)
        b = WebsocketClientPolicy("127.0.0.1", running.port, connect_timeout=5.0, request_timeout=10.0)
        with a, b:
            first_a = a.infer(
                {"state": np.array([1.0]), "rtc": {"shift": 3, "delay": 2}}
            )  # nothing yet: plain
            first_b = b.infer({"state": np.array([2.0])})
            second_a = a.infer({"state": np.array([1.0]), "rtc": {"shift": 3, "delay": 2}})
            second_b = b.infer({"state": np.array([2.0]), "rtc": {"shift": 5, "delay": 1}})
            explicit = b.infer(
                {"state": np.array([2.0]), "rtc": {"prev_actions": np.ones((4, 1)), "delay": 0}}
            )
            with pytest.raises(ServerError, match=r"rtc\.shift"):
                a.infer({"state": np.array([1.0]), "rtc": {"shift": H, "delay": 0}})
            with pytest.raises(ServerError, match="unknown keys"):
                a.infer({"state": np.array([1.0]), "rtc": {"offset": 1}})
    assert explicit["actions"].shape == (H, 1)
    (_, p0, _), (_, p1, _), (s2, p2, d2), (s3, p3, d3), (_, p4, d4) = policy.calls
    assert p0 is None and p1 is None  # first query of each connection
    # a's second query continues a's own first chunk, b's continues b's
    assert s2 == 1.0 and d2 == 2
    np.testing.assert_array_equal(p2, first_a["actions"][3:])
    assert s3 == 2.0 and d3 == 1
    np.testing.assert_array_equal(p3, first_b["actions"][5:])
    assert not np.array_equal(first_a["actions"], first_b["actions"])
    np.testing.assert_array_equal(p4, np.ones((4, 1)))
    assert d4 == 0 and second_a["actions"].shape == (H, 1) and second_b["actions"].shape == (H, 1)


def test_rtc_arguments_validate_the_request():
    last = np.zeros((H, 2))
    assert rtc_arguments(None, last) == {}
    assert rtc_arguments({"shift": 2, "delay": 1}, None) == {}
    kw = rtc_arguments({"shift": 2, "delay": 1}, last)
    assert kw["delay"] == 1 and kw["prev_actions"].shape == (H - 2, 2)
    for bad, msg in (
        ({"shift": -1}, "rtc.shift"),
        ({"shift": 1, "delay": True}, "rtc.delay"),
        ({"prev_actions": np.zeros(3)}, "prev_actions"),
        ([1, 2], "must be a dict"),
    ):
        with pytest.raises(ValueError, match=msg):
            rtc_arguments(bad, last)
