"""The server's guards: loopback by default, API key on the handshake, frame-size limit, bounded queue,
idle timeout, non-finite inputs, and a bounded soak of 4 clients x 5,000 requests."""

from __future__ import annotations

import inspect
import logging
import os
import pathlib
import selectors
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest
import websockets
from websockets.sync.client import connect

from ftp1_jax.serving import server as server_module
from ftp1_jax.serving.builtin_policies import EchoPolicy
from ftp1_jax.serving.builtin_policies import builtin_input_spec
from ftp1_jax.serving.client import WebsocketClientPolicy
from ftp1_jax.serving.msgpack_numpy import packb
from ftp1_jax.serving.msgpack_numpy import unpackb
from ftp1_jax.serving.protocol import ServerError
from ftp1_jax.serving.server import ServerThread
from ftp1_jax.serving.server import WebsocketPolicyServer
from ftp1_jax.serving.server import api_key_matches

SCRIPT = pathlib.Path(__file__).resolve().parents[2] / "scripts" / "serve_policy.py"
KEY = "k3y-for-tests"


def client_for(running: ServerThread, **kwargs) -> WebsocketClientPolicy:
    return WebsocketClientPolicy(
        "127.0.0.1", running.port, connect_timeout=5.0, request_timeout=10.0, **kwargs
    )


def echo_policy(dim: int = 8, horizon: int = 2) -> EchoPolicy:
    return EchoPolicy(
        builtin_input_spec("state", dim),
        state_key="state",
        action_horizon=horizon,
        action_dim=dim,
        echo_inputs=False,
    )


def test_default_bind_address_is_loopback() -> None:
    assert inspect.signature(WebsocketPolicyServer).parameters["host"].default == "127.0.0.1"
    sys.path.insert(0, str(SCRIPT.parent))
    try:
        import serve_policy
    finally:
        sys.path.remove(str(SCRIPT.parent))
    args = serve_policy.parse_args([])
    assert args.host == "127.0.0.1" and args.max_request_mb == 64 and args.api_key is None
    assert serve_policy.parse_args(["--host", "0.0.0.0"]).host == "0.0.0.0"


def test_api_key_comparison_is_exact_and_constant_time(monkeypatch) -> None:
    calls = []
    real = server_module.hmac.compare_digest
    monkeypatch.setattr(server_module.hmac, "compare_digest", lambda a, b: calls.append((a, b)) or real(a, b))
    assert api_key_matches(f"Api-Key {KEY}", KEY)
    assert not api_key_matches(f"Api-Key {KEY}x", KEY)
    assert not api_key_matches(f"Bearer {KEY}", KEY)
    assert not api_key_matches(KEY, KEY)
    assert not api_key_matches(None, KEY)
    assert calls[0] == (f"Api-Key {KEY}".encode(), f"Api-Key {KEY}".encode()) and len(calls) == 4
    with pytest.raises(ValueError, match="api_key must be a non-empty str"):
        WebsocketPolicyServer(echo_policy(), api_key="")


def test_api_key_is_required_at_the_handshake(policy, obs_factory, expected, caplog) -> None:
    caplog.set_level(logging.WARNING, logger="ftp1_jax.serving")
    with ServerThread(WebsocketPolicyServer(policy, port=0, api_key=KEY)) as running:
        uri = f"ws://127.0.0.1:{running.port}"
        with client_for(running, api_key=KEY) as client:  # our client
            obs = obs_factory(3)
            np.testing.assert_array_equal(client.infer(obs)["actions"], expected(obs)["actions"])
        # openpi-client 0.1.2's WebsocketClientPolicy(host, port, api_key=KEY) connects exactly like this:
        headers = {"Authorization": f"Api-Key {KEY}"}
        with connect(uri, compression=None, max_size=None, additional_headers=headers) as ws:
            assert unpackb(ws.recv())["policy"] == "deterministic-test"
        for headers, why in [(None, "missing"), ({"Authorization": "Api-Key wrong"}, "wrong")]:
            with pytest.raises(websockets.InvalidStatus) as info:
                connect(uri, compression=None, additional_headers=headers, open_timeout=5.0)
            assert info.value.response.status_code == 401
            assert (
                "refused a connection from ('127.0.0.1'" in caplog.text
                and f"{why} API key (HTTP 401)" in caplog.text
            )
        for key in (None, "wrong"):
            with pytest.raises(PermissionError, match="HTTP 401"):
                WebsocketClientPolicy("127.0.0.1", running.port, api_key=key, connect_timeout=5.0)
        with urllib.request.urlopen(f"http://127.0.0.1:{running.port}/healthz", timeout=5.0) as resp:
            assert resp.status == 200
    assert policy.calls == 1


def test_nan_and_inf_inputs_are_validation_errors_naming_the_key(server, policy, obs_factory) -> None:
    with client_for(server) as client:
        for bad in (np.nan, np.inf, -np.inf):
            obs = obs_factory(0)
            obs["state"][[5, 7]] = bad
            with pytest.raises(ServerError) as info:
                client.infer(obs)
            assert info.value.type == "ValidationError" and info.value.key == "state"
            kind = "2 NaN, 0 inf" if np.isnan(bad) else "0 NaN, 2 inf"
            assert f"non-finite values at [5, 7] ({kind}; expected finite values" in info.value.message
        obs = obs_factory(0)
        obs["images"]["camera_main_rgb"] = obs["images"]["camera_main_rgb"].astype(np.float32)
        with pytest.raises(ServerError) as info:  # uint8 images cannot hold NaN; the dtype check comes first
            client.infer(obs)
        assert "expected dtype uint8, found float32" in info.value.message
    assert policy.calls == 0


def test_oversized_frame_closes_only_its_connection_with_1009(obs_factory, expected, policy, caplog) -> None:
    caplog.set_level(logging.WARNING, logger="ftp1_jax.serving")
    with ServerThread(WebsocketPolicyServer(policy, port=0, max_request_bytes=2**20)) as running:
        with client_for(running) as bystander:
            with connect(f"ws://127.0.0.1:{running.port}", compression=None, max_size=None) as ws:
                unpackb(ws.recv())
                with pytest.raises(websockets.ConnectionClosedError) as info:
                    ws.send(b"\0" * (3 * 2**20))
                    ws.recv(timeout=10.0)
                assert info.value.rcvd.code == 1009
            obs = obs_factory(1)
            np.testing.assert_array_equal(bystander.infer(obs)["actions"], expected(obs)["actions"])
        # the server thread logs the close after the client has seen it: give a loaded machine time
        deadline = time.monotonic() + 10.0
        while "exceeded max_request_bytes=1048576" not in caplog.text and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "exceeded max_request_bytes=1048576" in caplog.text
        with client_for(running) as fresh:  # and new connections are still served
            assert fresh.infer(obs_factory(2))["actions"].shape == expected(obs_factory(2))["actions"].shape


def test_requests_beyond_max_queue_get_busy_at_once(policy, obs_factory, expected) -> None:
    policy.gate = threading.Event()
    replies: dict[str, object] = {}
    with ServerThread(WebsocketPolicyServer(policy, port=0, max_queue=1)) as running:
        srv = running._server

        def call(name: str, seed: int) -> None:
            with client_for(running) as client:
                replies[name] = client.infer(obs_factory(seed))

        running_one = threading.Thread(target=call, args=("running", 0))
        running_one.start()
        assert policy.entered.wait(5.0)
        queued = threading.Thread(target=call, args=("queued", 1))
        queued.start()
        deadline = time.monotonic() + 5.0
        while srv._in_flight < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert srv._in_flight == 2
        with client_for(running) as third:
            with pytest.raises(ServerError) as info:  # answered while the gate is shut: not queued
                third.infer(obs_factory(2))
            assert info.value.type == "Busy" and "1 requests already wait" in info.value.message
            assert "max_queue=1" in info.value.message
            policy.gate.set()
            for t in (running_one, queued):
                t.join(10.0)
            obs = obs_factory(2)
            np.testing.assert_array_equal(third.infer(obs)["actions"], expected(obs)["actions"])
    for name, seed in (("running", 0), ("queued", 1)):
        np.testing.assert_array_equal(replies[name]["actions"], expected(obs_factory(seed))["actions"])
    assert policy.calls == 3


def test_idle_connection_is_closed_and_an_active_one_is_not(policy, obs_factory) -> None:
    with (
        ServerThread(WebsocketPolicyServer(policy, port=0, idle_timeout=2.0)) as running,
        connect(f"ws://127.0.0.1:{running.port}", compression=None, max_size=None) as ws,
    ):
        unpackb(ws.recv())
        # requests every 0.2 s: never idle for 2 s, even when a loaded machine stalls a thread for a second
        for seed in range(4):
            time.sleep(0.2)
            ws.send(packb(obs_factory(seed)))
            assert "actions" in unpackb(ws.recv(timeout=10.0))
        with pytest.raises(websockets.ConnectionClosedOK) as info:
            ws.recv(timeout=10.0)
        assert info.value.rcvd.code == 1000 and info.value.rcvd.reason == "idle timeout"
    assert policy.calls == 4


def _rss_bytes(pid: int) -> int:
    for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"no VmRSS in /proc/{pid}/status")


def test_script_limits_frame_size_and_memory_stays_flat() -> None:
    """A 100 MB frame against an 8 MB limit: closed with 1009, RSS does not grow by the frame."""
    proc = subprocess.Popen(
        [
            sys.executable,
            str(SCRIPT),
            "--policy",
            "echo",
            "--action-dim",
            "8",
            "--port",
            "0",
            "--max-request-mb",
            "8",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        assert sel.select(timeout=60.0), proc.stderr.read() if proc.poll() is not None else "no output"
        line = proc.stdout.readline()
        assert line.startswith("serving on ws://127.0.0.1:"), line  # loopback without --host
        port = int(line.rsplit(":", 1)[1])
        state = np.arange(8, dtype=np.float32)
        with WebsocketClientPolicy("127.0.0.1", port, connect_timeout=10.0, request_timeout=10.0) as client:
            for _ in range(20):  # warm up
                client.infer({"state": state})
            before = _rss_bytes(proc.pid)
            frame = b"\0" * (100 * 10**6)
            for _ in range(2):
                with connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None) as ws:
                    unpackb(ws.recv())
                    with pytest.raises(websockets.ConnectionClosedError) as info:
                        ws.send(frame)
                        ws.recv(timeout=10.0)
                    assert info.value.rcvd.code == 1009
            np.testing.assert_array_equal(client.infer({"state": state})["actions"], np.tile(state, (32, 1)))
            growth = _rss_bytes(proc.pid) - before
        assert growth < 20 * 10**6, f"server RSS grew by {growth / 1e6:.1f} MB after two 100 MB frames"
    finally:
        proc.terminate()
        proc.communicate(timeout=15.0)


@pytest.mark.slow
def test_soak_four_clients_five_thousand_requests(run_clients) -> None:
    n_clients, total = 4, 5000
    per_client = total // n_clients
    policy = echo_policy(dim=16, horizon=4)
    latencies: list[list[float]] = [[] for _ in range(n_clients)]
    with ServerThread(WebsocketPolicyServer(policy, port=0)) as running:
        with client_for(running) as warm:
            for i in range(200):
                warm.infer({"state": np.full(16, i, np.float32)})
        before = _rss_bytes(os.getpid())

        def worker(client, c: int) -> None:
            for r in range(per_client):
                state = np.full(16, c * per_client + r, np.float32)
                t0 = time.perf_counter()
                reply = client.infer({"state": state})
                latencies[c].append(time.perf_counter() - t0)
                if not np.array_equal(reply["actions"], np.tile(state, (4, 1))):
                    raise AssertionError(f"client {c} request {r}: wrong actions")

        errors = run_clients(running, n_clients, worker, timeout_s=120.0)
        growth = _rss_bytes(os.getpid()) - before
    assert not errors, errors[:3]
    lat = np.concatenate([np.asarray(x) for x in latencies]) * 1000.0
    assert lat.size == total
    print(
        f"\nsoak: {total} requests, {n_clients} clients: median {np.median(lat):.2f} ms, "
        f"p99 {np.percentile(lat, 99):.2f} ms, RSS growth {growth / 1e6:.1f} MB"
    )
    assert growth < 50 * 10**6, f"RSS grew by {growth / 1e6:.1f} MB over the soak"
