"""A real server on a loopback port, driven by the client: round trips, error replies, concurrency."""

from __future__ import annotations

import threading
import time
import urllib.request

import numpy as np
import pytest
import websockets
from websockets.sync.client import connect
from websockets.sync.server import serve as sync_serve

from ftp1_jax.policies.base import BasePolicy
from ftp1_jax.policies.base import PolicyInputSpec
from ftp1_jax.serving.client import WebsocketClientPolicy
from ftp1_jax.serving.msgpack_numpy import packb
from ftp1_jax.serving.msgpack_numpy import unpackb
from ftp1_jax.serving.protocol import ServerError
from ftp1_jax.serving.server import ServerThread
from ftp1_jax.serving.server import WebsocketPolicyServer


def assert_same_output(reply: dict, want: dict) -> None:
    assert set(reply) == set(want) | {"server_timing"}
    for key, value in want.items():
        assert reply[key].dtype == value.dtype, key
        np.testing.assert_array_equal(reply[key], value, err_msg=key)


def client_for(server: ServerThread, **kwargs) -> WebsocketClientPolicy:
    return WebsocketClientPolicy(
        "127.0.0.1", server.port, connect_timeout=5.0, request_timeout=10.0, **kwargs
    )


def test_round_trip_equals_in_process_infer(server, policy, obs_factory, expected) -> None:
    with client_for(server) as client:
        assert client.metadata == {**policy.metadata, "input_spec": policy.input_spec.to_dict()}
        assert client.input_spec == policy.input_spec
        assert isinstance(client, BasePolicy)
        for seed, (h, w) in enumerate([(24, 32), (224, 224), (5, 3)]):
            obs = obs_factory(seed, h, w)
            reply = client.infer(obs)
            assert_same_output(reply, policy.infer(obs))
            assert_same_output(reply, expected(obs))
            timing = reply["server_timing"]
            assert timing["infer_ms"] >= 0.0 and timing["queue_ms"] >= 0.0
            assert ("prev_total_ms" in timing) == (seed > 0)
    assert policy.calls == 6  # 3 through the server, 3 in-process


def test_malformed_requests_get_error_replies_and_the_connection_stays_usable(
    server, policy, obs_factory, expected
) -> None:
    good = obs_factory(0)
    with connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None) as ws:
        unpackb(ws.recv())  # metadata
        for frame, kind, text in [
            (b"\xc1 not msgpack", "DecodeError", "not a valid msgpack frame"),
            ("hello", "DecodeError", "found a text frame"),
            (packb([1, 2, 3]), "ValidationError", "expected an observation dict, found list"),
        ]:
            ws.send(frame)
            err = unpackb(ws.recv())["error"]
            assert err["type"] == kind and text in err["message"]
            ws.send(packb(good))  # same connection still answers
            assert_same_output(unpackb(ws.recv()), expected(good))

    with client_for(server) as client:
        wrong_key = {**good, "statez": good["state"]}
        del wrong_key["state"]
        bad_shape = {**good, "state": good["state"][:60]}
        bad_dtype = {**good, "state": good["state"].astype(np.float64)}
        bad_sensor = obs_factory(0, sensor="Xela")
        for obs, key, text in [
            (wrong_key, "state", "missing"),
            (bad_shape, "state", "expected shape (120,), found (60,)"),
            (bad_dtype, "state", "expected dtype float32, found float64"),
            (bad_sensor, "tactile/right_gripper/sensor", "unknown sensor 'Xela'"),
        ]:
            with pytest.raises(ServerError) as info:
                client.infer(obs)
            assert info.value.type == "ValidationError" and info.value.key == key
            assert text in info.value.message
            assert_same_output(client.infer(good), expected(good))
    assert policy.calls == 7  # only the valid requests reached the policy


def test_policy_exception_is_reported_and_the_server_stays_up(server, obs_factory, expected) -> None:
    with client_for(server) as client:
        with pytest.raises(ServerError) as info:
            client.infer({**obs_factory(0), "prompt": "raise"})
        assert info.value.type == "InferenceError"
        assert "RuntimeError: policy exploded on purpose" in info.value.message
        assert "Traceback" in info.value.traceback and "policy exploded" in info.value.traceback
        obs = obs_factory(1)
        assert_same_output(client.infer(obs), expected(obs))


def test_burst_of_concurrent_clients_all_complete_correctly(
    server, policy, obs_factory, expected, run_clients
) -> None:
    n_clients, n_requests = 4, 10
    policy.delay_s = 0.002  # make overlapping requests likely, so re-entrancy would show
    results: dict[tuple[int, int], dict] = {}

    def worker(client, c: int) -> None:
        for r in range(n_requests):
            results[c, r] = client.infer(obs_factory(100 * c + r))

    errors = run_clients(server, n_clients, worker, together=True)
    assert not errors, errors
    assert len(results) == n_clients * n_requests
    for (c, r), reply in results.items():
        assert_same_output(reply, expected(obs_factory(100 * c + r)))
    assert policy.calls == n_clients * n_requests
    assert policy.max_active == 1  # one worker thread: infer never runs re-entrantly
    assert max(reply["server_timing"]["queue_ms"] for reply in results.values()) > 0.0


def test_pipelined_requests_are_answered_in_order(server, obs_factory, expected) -> None:
    obs = [obs_factory(s) for s in range(10)]
    with connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None) as ws:
        unpackb(ws.recv())
        for o in obs:
            ws.send(packb(o))
        for o in obs:
            assert_same_output(unpackb(ws.recv(timeout=10.0)), expected(o))


def test_loop_keeps_serving_while_infer_is_busy(server, policy, obs_factory, expected) -> None:
    policy.gate = threading.Event()
    obs = obs_factory(0)
    replies: list[dict] = []
    with client_for(server) as busy:
        worker = threading.Thread(target=lambda: replies.append(busy.infer(obs)))
        worker.start()
        assert policy.entered.wait(5.0)
        # While infer is blocked: a new client gets its metadata and /healthz answers.
        with client_for(server) as other:
            assert other.metadata["policy"] == "deterministic-test"
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5.0) as resp:
            assert resp.status == 200 and resp.read() == b"OK\n"
        assert worker.is_alive() and not replies
        policy.gate.set()
        worker.join(10.0)
    assert len(replies) == 1
    assert_same_output(replies[0], expected(obs))


class _UnencodablePolicy:
    metadata: dict = {}  # noqa: RUF012
    input_spec: PolicyInputSpec | None = None

    def infer(self, obs: dict) -> dict:
        return {"actions": np.zeros(2, np.complex64)} if obs.get("complex") else {"actions": {1, 2}}


def test_unencodable_policy_output_is_an_inference_error() -> None:
    running = ServerThread(WebsocketPolicyServer(_UnencodablePolicy(), "127.0.0.1", 0))
    with running, client_for(running) as client:
        assert client.metadata == {} and client.input_spec is None
        for obs, text in [({}, "type set"), ({"complex": True}, "complex64")]:
            with pytest.raises(ServerError) as info:
                client.infer(obs)
            assert info.value.type == "InferenceError"
            assert "cannot be encoded" in info.value.message and text in info.value.message


def test_client_raises_on_openpi_style_text_frame_errors() -> None:
    def handler(ws) -> None:  # what openpi's server does on an exception
        ws.send(packb({"policy": "openpi-like", "input_spec": "its own format"}))
        ws.recv()
        ws.send("Traceback (most recent call last): ValueError: boom")
        ws.close(1011)

    with sync_serve(handler, "127.0.0.1", 0) as openpi_like:
        thread = threading.Thread(target=openpi_like.serve_forever, daemon=True)
        thread.start()
        port = openpi_like.socket.getsockname()[1]
        with WebsocketClientPolicy("127.0.0.1", port, connect_timeout=5.0) as client:
            assert client.get_server_metadata()["policy"] == "openpi-like"
            assert client.input_spec is None  # an unreadable spec is ignored, not fatal
            with pytest.raises(ServerError) as info:
                client.infer({"state": np.zeros(3, np.float32)})
            assert info.value.type == "TextFrame" and "ValueError: boom" in info.value.message
        openpi_like.shutdown()
        thread.join(5.0)


def test_client_gives_up_after_connect_timeout() -> None:
    with ServerThread(WebsocketPolicyServer(_UnencodablePolicy(), "127.0.0.1", 0)) as running:
        port = running.port
    with pytest.raises(ConnectionError, match=f"no policy server at ws://127.0.0.1:{port}"):
        WebsocketClientPolicy("127.0.0.1", port, connect_timeout=0.3, retry_interval=0.1)


def test_client_side_validation_uses_the_served_spec(server, policy, obs_factory) -> None:
    with (
        client_for(server, validate=True) as client,
        pytest.raises(ValueError, match="unknown sensor 'Xela'"),
    ):
        client.infer(obs_factory(0, sensor="Xela"))
    assert policy.calls == 0  # rejected before sending


def test_stop_drops_queued_requests_and_waits_for_the_running_one(policy, obs_factory) -> None:
    policy.gate = threading.Event()
    running = ServerThread(WebsocketPolicyServer(policy, "127.0.0.1", 0)).start()
    outcomes: dict[str, object] = {}

    def call(name: str) -> None:
        try:
            with client_for(running) as client:
                outcomes[name] = client.infer(obs_factory(0))
        except BaseException as exc:
            outcomes[name] = exc

    first = threading.Thread(target=call, args=("first",))
    first.start()
    assert policy.entered.wait(5.0)
    queued = threading.Thread(target=call, args=("queued",))
    queued.start()
    deadline = time.monotonic() + 5.0
    while running._server._executor._work_queue.qsize() == 0 and time.monotonic() < deadline:
        time.sleep(0.01)  # wait until the second request sits in the worker queue
    stopper = threading.Thread(target=running.stop)
    stopper.start()
    queued.join(5.0)
    assert isinstance(outcomes["queued"], websockets.ConnectionClosed)  # dropped, not run
    assert stopper.is_alive()  # still waiting for the running inference
    policy.gate.set()
    for t in (stopper, first):
        t.join(10.0)
    assert not stopper.is_alive() and policy.calls == 1
    assert isinstance(outcomes["first"], websockets.ConnectionClosed)  # its connection was closed on shutdown


def test_a_server_side_failure_is_an_internal_error_reply(server, monkeypatch, obs_factory, expected) -> None:
    import ftp1_jax.serving.server as server_module

    def broken(obs, spec):
        raise ZeroDivisionError("validator bug")

    with client_for(server) as client:
        monkeypatch.setattr(server_module, "validate_observation", broken)
        with pytest.raises(ServerError) as info:
            client.infer(obs_factory(0))
        assert info.value.type == "InternalError" and "ZeroDivisionError: validator bug" in info.value.message
        monkeypatch.undo()
        obs = obs_factory(1)
        assert_same_output(client.infer(obs), expected(obs))
