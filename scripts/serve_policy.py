"""Serve a policy over websockets with openpi's protocol (metadata on connect, msgpack-numpy request/reply).

Trained checkpoint:
    python scripts/serve_policy.py --checkpoint DIR --domain D --port 8000 [--host 0.0.0.0]
Built-in stand-ins (no checkpoint; for protocol tests and driving the simulator, NOT learned policies):
    python scripts/serve_policy.py --policy echo --port 8000     # actions hold the current state
    python scripts/serve_policy.py --policy random --port 8000   # state + N(0, scale^2) noise

Ctrl-C (SIGINT) or SIGTERM closes every connection and exits with status 0. `GET /healthz` answers 200.
Port 0 picks a free port; the bound address is printed as `serving on ws://HOST:PORT`.

The server binds 127.0.0.1 unless `--host 0.0.0.0` is given. `--api-key KEY` (or the environment variable
FTP1_POLICY_API_KEY) makes the handshake require `Authorization: Api-Key KEY` (openpi-client's header).
`--max-request-mb`, `--max-queue` and `--idle-timeout` bound frames, waiting requests and idle connections.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import pathlib
import sys

from ftp1_jax.policies.base import BasePolicy
from ftp1_jax.serving.builtin_policies import EchoPolicy
from ftp1_jax.serving.builtin_policies import RandomPolicy
from ftp1_jax.serving.builtin_policies import builtin_input_spec
from ftp1_jax.serving.server import DEFAULT_HOST
from ftp1_jax.serving.server import DEFAULT_IDLE_TIMEOUT_S
from ftp1_jax.serving.server import DEFAULT_MAX_QUEUE
from ftp1_jax.serving.server import DEFAULT_MAX_REQUEST_BYTES
from ftp1_jax.serving.server import WebsocketPolicyServer

API_KEY_ENV = "FTP1_POLICY_API_KEY"
_POLICY_MODULE = "ftp1_jax.policies.policy"


def load_trained_policy(checkpoint_dir: pathlib.Path, domain: str, robot: str | None = None) -> BasePolicy:
    """Build the trained policy: ``create_trained_policy(load_checkpoint_config(dir), dir, domain=domain,
    robot=robot)`` (``robot``: a layout name in ``configs/robots/``; None: the identity layout).

    Both functions come from ``ftp1_jax.policies.policy`` (imported lazily, so the built-in policies work
    without JAX or a model); the config is the one saved in the checkpoint's assets.
    """
    if not checkpoint_dir.is_dir():
        raise SystemExit(f"serve_policy: --checkpoint {checkpoint_dir} is not a directory")
    try:
        module = importlib.import_module(_POLICY_MODULE)
    except ModuleNotFoundError as exc:
        if exc.name != _POLICY_MODULE:
            raise
        raise SystemExit(
            f"serve_policy: {_POLICY_MODULE} does not exist yet, so trained checkpoints cannot be served; "
            "use --policy echo or --policy random for a built-in stand-in"
        ) from exc
    missing = [n for n in ("load_checkpoint_config", "create_trained_policy") if not hasattr(module, n)]
    if missing:
        raise SystemExit(
            f"serve_policy: {_POLICY_MODULE} lacks {', '.join(missing)} (needed for --checkpoint)"
        )
    config = module.load_checkpoint_config(checkpoint_dir)
    return module.create_trained_policy(config, checkpoint_dir, domain=domain, robot=robot)


def build_policy(args: argparse.Namespace) -> BasePolicy:
    """The policy the command line asks for."""
    if args.policy == "checkpoint":
        if args.checkpoint is None or args.domain is None:
            raise SystemExit(
                "serve_policy: --checkpoint DIR and --domain D are required (or pass --policy echo|random)"
            )
        return load_trained_policy(args.checkpoint, args.domain, args.robot)
    spec = builtin_input_spec(args.state_key, args.action_dim)
    common = {
        "state_key": args.state_key,
        "action_horizon": args.action_horizon,
        "action_dim": args.action_dim,
    }
    if args.policy == "echo":
        return EchoPolicy(spec, echo_inputs=False, **common)
    return RandomPolicy(spec, scale=args.scale, seed=args.seed, **common)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line flags."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy", choices=("checkpoint", "echo", "random"), default="checkpoint")
    parser.add_argument("--checkpoint", type=pathlib.Path, help="trained checkpoint directory")
    parser.add_argument(
        "--domain", help="data domain (embodiment) whose norm stats and tactile config to use"
    )
    parser.add_argument(
        "--robot",
        default=None,
        help="robot layout name in configs/robots/ (e.g. sim; default: the identity layout)",
    )
    parser.add_argument(
        "--host",
        default=DEFAULT_HOST,
        help=f"interface to bind (default {DEFAULT_HOST}, loopback only; 0.0.0.0 serves the network)",
    )
    parser.add_argument("--port", type=int, default=8000, help="TCP port (0 = any free port)")
    parser.add_argument(
        "--api-key",
        default=None,
        help=f"require 'Authorization: Api-Key KEY' on the handshake (default: ${API_KEY_ENV} if set)",
    )
    parser.add_argument(
        "--max-request-mb",
        type=float,
        default=DEFAULT_MAX_REQUEST_BYTES / 2**20,
        help="largest request frame in MiB; a larger one closes its connection (code 1009)",
    )
    parser.add_argument(
        "--max-queue",
        type=int,
        default=DEFAULT_MAX_QUEUE,
        help="most requests waiting for the policy; more get a Busy error reply",
    )
    parser.add_argument(
        "--idle-timeout",
        type=float,
        default=DEFAULT_IDLE_TIMEOUT_S,
        help="seconds a connection may sit idle between requests before it is closed (0 = no limit)",
    )
    parser.add_argument(
        "--state-key", default="state", help="built-in policies: observation key of the state"
    )
    parser.add_argument("--action-dim", type=int, default=120, help="built-in policies: state/action size")
    parser.add_argument("--action-horizon", type=int, default=32, help="built-in policies: chunk length")
    parser.add_argument("--scale", type=float, default=0.01, help="random policy: noise std")
    parser.add_argument("--seed", type=int, default=0, help="random policy: seed")
    parser.add_argument("--log-level", default="INFO")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Build the policy, serve until SIGINT/SIGTERM, return 0."""
    args = parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    if args.max_request_mb <= 0:
        raise SystemExit(f"serve_policy: --max-request-mb must be > 0, found {args.max_request_mb}")
    api_key = args.api_key if args.api_key is not None else os.environ.get(API_KEY_ENV) or None
    policy = build_policy(args)
    server = WebsocketPolicyServer(
        policy,
        args.host,
        args.port,
        api_key=api_key,
        max_request_bytes=round(args.max_request_mb * 2**20),
        max_queue=args.max_queue,
        idle_timeout=args.idle_timeout or None,
    )
    server.run(on_ready=lambda host, port: print(f"serving on ws://{host}:{port}", flush=True))
    logging.getLogger("ftp1_jax.serving").info("policy server stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
