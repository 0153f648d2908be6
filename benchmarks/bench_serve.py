"""Round-trip latency of the websocket policy server vs in-process infer of the same policy.

Payload: two 224x224x3 uint8 camera images + a 120-D float32 state (about 301 KB per request). The policy is
the built-in EchoPolicy (hold-still actions, a (32, 120) float32 chunk back), so the figures measure the
serving overhead (encode, loopback websocket, decode, validation, worker hand-off), not a model.

    .venv/bin/python benchmarks/bench_serve.py [--calls 200] [--clients 4]
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time

import numpy as np

from ftp1_jax.policies.base import ArraySpec
from ftp1_jax.policies.base import PolicyInputSpec
from ftp1_jax.policies.base import validate_observation
from ftp1_jax.serving import msgpack_numpy
from ftp1_jax.serving.builtin_policies import EchoPolicy
from ftp1_jax.serving.client import WebsocketClientPolicy
from ftp1_jax.serving.server import ServerThread
from ftp1_jax.serving.server import WebsocketPolicyServer


def make_payload(seed: int = 0) -> dict:
    """Two 224x224x3 uint8 images and a 120-D float32 state."""
    rng = np.random.default_rng(seed)
    return {
        "images": {
            "camera_main_rgb": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "right_wrist_camera_rgb": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        },
        "state": rng.standard_normal(120).astype(np.float32),
    }


def spec() -> PolicyInputSpec:
    """The payload's input spec (image sizes free)."""
    image = ArraySpec((None, None, 3), ("uint8",))
    return PolicyInputSpec(
        {
            "images/camera_main_rgb": image,
            "images/right_wrist_camera_rgb": image,
            "state": ArraySpec((120,), ("float32",)),
        }
    )


def timed_ms(fn, calls: int) -> list[float]:
    """Per-call wall times in ms (after 10 warm-up calls)."""
    for _ in range(10):
        fn()
    out = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1000.0)
    return out


def summary(name: str, ms: list[float]) -> str:
    """``name: median X ms, p99 Y ms (n)``."""
    p99 = float(np.percentile(ms, 99))
    return f"{name:<36} median {statistics.median(ms):8.3f} ms   p99 {p99:8.3f} ms   (n={len(ms)})"


def main() -> None:
    """Run and print the figures."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--clients", type=int, default=4, help="clients for the throughput figure")
    args = parser.parse_args()

    policy = EchoPolicy(spec(), echo_inputs=False)
    obs = make_payload()
    frame = msgpack_numpy.packb(obs)
    print(f"payload: {len(frame) / 1e3:.1f} KB per request; reply chunk (32, 120) float32")

    print(summary("in-process infer", timed_ms(lambda: policy.infer(obs), args.calls)))
    print(
        summary(
            "in-process validate + infer",
            timed_ms(lambda: (validate_observation(obs, policy.input_spec), policy.infer(obs)), args.calls),
        )
    )
    print(
        summary(
            "codec: pack + unpack request",
            timed_ms(lambda: msgpack_numpy.unpackb(msgpack_numpy.packb(obs)), args.calls),
        )
    )

    with ServerThread(WebsocketPolicyServer(policy, "127.0.0.1", 0)) as running:
        with WebsocketClientPolicy("127.0.0.1", running.port) as client:
            reply = client.infer(obs)
            np.testing.assert_array_equal(reply["actions"], policy.infer(obs)["actions"])
            server_infer = []

            def call() -> None:
                server_infer.append(client.infer(obs)["server_timing"]["infer_ms"])

            print(summary("websocket round trip (loopback)", timed_ms(call, args.calls)))
            print(summary("  of which server-side infer", server_infer[10:]))

        per_client = max(args.calls // args.clients, 10)
        barrier = threading.Barrier(args.clients + 1)

        def worker() -> None:
            with WebsocketClientPolicy("127.0.0.1", running.port) as c:
                c.infer(obs)
                barrier.wait()
                for _ in range(per_client):
                    c.infer(obs)
                barrier.wait()

        threads = [threading.Thread(target=worker) for _ in range(args.clients)]
        for t in threads:
            t.start()
        barrier.wait()
        t0 = time.perf_counter()
        barrier.wait()
        elapsed = time.perf_counter() - t0
        for t in threads:
            t.join()
        total = per_client * args.clients
        print(
            f"{args.clients} clients x {per_client} requests: {total / elapsed:8.1f} req/s ({elapsed * 1e3 / total:.3f} ms/req)"
        )


if __name__ == "__main__":
    main()
