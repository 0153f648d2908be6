"""scripts/serve_policy.py as a subprocess: serves built-in policies, exits 0 on SIGINT/SIGTERM."""

from __future__ import annotations

import importlib.util
import os
import pathlib
import selectors
import signal
import subprocess
import sys
import types

import numpy as np
import pytest
import websockets

from ftp1_jax.serving.client import WebsocketClientPolicy

SCRIPT = pathlib.Path(__file__).resolve().parents[2] / "scripts" / "serve_policy.py"


def start_server(*args: str) -> tuple[subprocess.Popen, int]:
    """Start the script on a free port; return the process and the port it printed."""
    proc = subprocess.Popen(
        [sys.executable, str(SCRIPT), "--host", "127.0.0.1", "--port", "0", "--log-level", "WARNING", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    if not sel.select(timeout=30.0):
        proc.kill()
        pytest.fail(f"server did not start; stderr: {proc.communicate()[1]}")
    line = proc.stdout.readline()
    assert line.startswith("serving on ws://127.0.0.1:"), (line, proc.stderr.read() if proc.poll() else "")
    return proc, int(line.rsplit(":", 1)[1])


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_shuts_down_cleanly_with_exit_code_0(sig: signal.Signals) -> None:
    proc, port = start_server("--policy", "echo", "--action-horizon", "5")
    try:
        client = WebsocketClientPolicy("127.0.0.1", port, connect_timeout=10.0, request_timeout=10.0)
        state = np.arange(120, dtype=np.float32)
        reply = client.infer({"state": state, "image": np.zeros((4, 4, 3), np.uint8)})
        np.testing.assert_array_equal(reply["actions"], np.tile(state, (5, 1)))
        assert client.metadata["policy"] == "echo"
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=15.0)
        assert proc.returncode == 0, stderr
        with pytest.raises(websockets.ConnectionClosed):  # the server closed our connection on the way out
            client.infer({"state": state})
        client.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_random_policy_serves_seeded_noise_around_the_state() -> None:
    proc, port = start_server("--policy", "random", "--scale", "0.5", "--seed", "3")
    try:
        with WebsocketClientPolicy("127.0.0.1", port, connect_timeout=10.0, request_timeout=10.0) as client:
            state = np.full(120, 2.0, np.float32)
            actions = client.infer({"state": state})["actions"]
        noise = np.random.default_rng(3).standard_normal((32, 120), dtype=np.float32)
        np.testing.assert_allclose(actions, state + np.float32(0.5) * noise, rtol=0, atol=1e-6)
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=15.0)
        assert proc.returncode == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_checkpoint_mode_needs_checkpoint_and_domain(tmp_path: pathlib.Path) -> None:
    run = subprocess.run(
        [sys.executable, str(SCRIPT), "--port", "0"], capture_output=True, text=True, timeout=30
    )
    assert run.returncode != 0 and "--checkpoint DIR and --domain D are required" in run.stderr
    missing = tmp_path / "nope"
    run = subprocess.run(
        [sys.executable, str(SCRIPT), "--checkpoint", str(missing), "--domain", "univtac"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert run.returncode != 0 and f"--checkpoint {missing} is not a directory" in run.stderr


def _load_script():
    spec = importlib.util.spec_from_file_location("serve_policy_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_checkpoint_mode_calls_create_trained_policy_with_the_saved_config(tmp_path, monkeypatch) -> None:
    script = _load_script()
    calls = []
    fake = types.ModuleType("ftp1_jax.policies.policy")
    fake.load_checkpoint_config = lambda d: {"config_from": d}
    fake.create_trained_policy = lambda config, d, *, domain, robot: (
        calls.append((config, d, domain, robot)) or "policy"
    )
    monkeypatch.setitem(sys.modules, "ftp1_jax.policies.policy", fake)
    assert script.load_trained_policy(tmp_path, "univtac") == "policy"
    assert script.load_trained_policy(tmp_path, "Sim_lift_can", "sim") == "policy"
    assert calls == [
        ({"config_from": tmp_path}, tmp_path, "univtac", None),
        ({"config_from": tmp_path}, tmp_path, "Sim_lift_can", "sim"),
    ]
    del fake.load_checkpoint_config
    with pytest.raises(SystemExit, match="lacks load_checkpoint_config"):
        script.load_trained_policy(tmp_path, "univtac")
