"""Drive the MJX tactile simulator (``ftp1_jax.sim``) with a policy that sits behind the websocket server.

Against a running server (a trained checkpoint or a built-in stand-in):

    python scripts/serve_policy.py --policy random --port 8000 &
    python examples/sim_client.py --port 8000 --task lift_can --sensor SimGelSight,SimWristFT --episodes 4

Self-contained (starts a built-in policy server in this process on a free loopback port first):

    python examples/sim_client.py --serve random --task lift_can --episodes 2 --horizon 40

The simulator calls ``policy.infer(obs)`` once per environment whenever that environment's action queue is
empty and executes ``--replan-every`` rows of the returned chunk, so the chunking happens in the simulator
(an ``ActionChunkBroker`` would mix up the batched environments). ``ServedPolicy`` strips the
simulator-only keys (``privileged``, ``episode_info``, ``env_index``: ground truth for scripted experts)
before sending, so the served policy sees exactly what a robot would give it. Prints the summary dict
(success rate, 95 % interval, failure reasons) as JSON on the last line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from ftp1_jax.policies.base import PolicyInputSpec
from ftp1_jax.serving.client import WebsocketClientPolicy

SIM_ONLY_KEYS = ("privileged", "episode_info", "env_index")


class ServedPolicy:
    """A ``WebsocketClientPolicy`` behind the simulator's policy interface.

    ``needs_images`` (read by the simulator to decide whether to render cameras) comes from the server's
    metadata key ``"needs_images"`` (default True), ``chunk_starts_at_present`` (whether the simulator drops
    row 0 of each chunk) from ``"chunk_starts_at_present"`` (default False). ``action_dim`` and ``tactile_sensors`` are taken from the
    metadata when present, so ``ftp1_jax.sim.evaluate`` can check the policy fits the requested sensors.
    """

    def __init__(self, client: WebsocketClientPolicy, *, needs_images: bool | None = None):
        self._client = client
        meta = client.metadata
        self.needs_images = bool(meta.get("needs_images", True)) if needs_images is None else needs_images
        # an FTP-1 policy's row 0 is the present: the simulator drops it, as for the in-process Policy
        self.chunk_starts_at_present = bool(meta.get("chunk_starts_at_present", False))
        self.action_dim = meta.get("action_dim")
        self.tactile_sensors = meta.get("tactile_sensors")

    @property
    def metadata(self) -> dict:
        """The server's metadata."""
        return self._client.metadata

    @property
    def input_spec(self) -> PolicyInputSpec | None:
        """The served policy's input spec."""
        return self._client.input_spec

    def infer(self, obs: dict[str, Any]) -> dict:
        """Send ``obs`` without the simulator-only keys; return the server's reply."""
        return self._client.infer({k: v for k, v in obs.items() if k not in SIM_ONLY_KEYS})


def sim_input_spec(sensor_names: tuple[str, ...]) -> PolicyInputSpec:
    """For the in-process built-in server: a 120-D state, a prompt, and each tactile group's sensor name among
    ``sensor_names`` (groups optional; other keys unchecked)."""
    from ftp1_jax.policies.base import ArraySpec
    from ftp1_jax.policies.base import StringSpec

    return PolicyInputSpec(
        fields={
            "state": ArraySpec((120,), ("float32", "float64")),
            "prompt": StringSpec(),
            **{
                f"tactile_sensor/right_tactile_{group}": StringSpec(
                    frozenset(sensor_names), label="sensor", required=False
                )
                for group in ("gelsight", "optical2", "taxel4x4x3", "taxel12x32", "wristft")
            },
        },
        allow_extra=True,
    )


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """Command-line flags."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--serve", choices=("echo", "random"), help="start this built-in policy server in-process")
    p.add_argument("--task", required=True, help="sim task (see scripts/eval_sim.py --list)")
    p.add_argument("--sensor", default="SimGelSight,SimWristFT", help="comma-separated sim sensor names")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--seed", type=int, default=1_000_000)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--replan-every", type=int, default=8, help="chunk rows executed per policy query")
    p.add_argument("--horizon", type=int, default=None, help="control-step limit (default: the task's)")
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--tactile-size", type=int, default=64)
    p.add_argument(
        "--cache-dir", default=os.environ.get("FTP1_JAX_CACHE_DIR", ".jax_cache"), help="XLA cache"
    )
    images = p.add_mutually_exclusive_group()
    images.add_argument("--images", dest="needs_images", action="store_true", default=None)
    images.add_argument("--no-images", dest="needs_images", action="store_false")
    return p.parse_args(argv)


def run(args: argparse.Namespace, port: int) -> dict:
    """Connect to the server on ``port`` and evaluate; returns ``ftp1_jax.sim.evaluate``'s summary."""
    import jax

    jax.config.update("jax_compilation_cache_dir", args.cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    from ftp1_jax import sim

    with WebsocketClientPolicy(args.host, port, connect_timeout=30.0) as client:
        policy = ServedPolicy(client, needs_images=args.needs_images)
        print(
            f"connected to ws://{args.host}:{port}: {client.metadata.get('policy', 'policy')}",
            file=sys.stderr,
        )
        return sim.evaluate(
            policy,
            args.task,
            args.sensor,
            episodes=args.episodes,
            seed=args.seed,
            image_size=args.image_size,
            tactile_size=args.tactile_size,
            batch_size=args.batch_size,
            replan_every=args.replan_every,
            horizon=args.horizon,
            policy_name=f"served:{client.metadata.get('policy', 'policy')}",
        )


def main(argv: list[str] | None = None) -> int:
    """Evaluate the served policy and print the summary (JSON on the last line)."""
    args = parse_args(argv)
    if args.serve is None:
        summary = run(args, args.port)
    else:
        from ftp1_jax.serving.builtin_policies import EchoPolicy
        from ftp1_jax.serving.builtin_policies import RandomPolicy
        from ftp1_jax.serving.server import ServerThread
        from ftp1_jax.serving.server import WebsocketPolicyServer
        from ftp1_jax.sim import SENSOR_NAMES

        spec = sim_input_spec(tuple(SENSOR_NAMES))
        policy = (
            EchoPolicy(spec, echo_inputs=False)
            if args.serve == "echo"
            else RandomPolicy(spec, seed=args.seed)
        )
        with ServerThread(WebsocketPolicyServer(policy, "127.0.0.1", 0)) as running:
            args.host = "127.0.0.1"
            summary = run(args, running.port)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
