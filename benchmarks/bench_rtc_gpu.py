"""The cost of real-time chunking at sampling time: guided (inference-time RTC) and prefix (training-time RTC)
sampling against plain sampling, full-size FTP-1 on one GPU, at batch 1 by default.

    python benchmarks/bench_rtc_gpu.py [--preset ftp1_released] [--attention einsum|xla|cudnn]
        [--param-dtype bfloat16|float32] [--batch 1] [--steps 10] [--delay 4] [--execute N]
        [--iters 30] [--warmup 5] [--out rtc.json] [--tiny]

The model, observation and random weights are ``bench_sample_gpu.py``'s (two 224 x 224 cameras, a prompt at
max_token_len, a GelSight-like sensor with 2 pads and a wrist F/T; ``rtc_prefix`` set so that one set of weights
serves all three modes). Each mode is one jitted ``VLA.sample_actions`` (prefix + tactile pass, then the Euler
steps): ``plain`` (no previous chunk), ``guided`` (a previous chunk with ``--delay`` + 1 frozen rows, the
present one included, and ``H - execute`` overlapping rows; every Euler step also takes a vector-Jacobian product
of the action expert) and ``prefix`` (the same previous chunk as a clean prefix). Prints the compile time and
median / p90 ms of each over ``--iters`` synchronised calls and the ratios to plain; ``--tiny`` swaps in the
``ftp1_debug`` geometry so the script runs on a CPU. Last line: one JSON object (also written to ``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

from bench_sample_gpu import build_config
from bench_sample_gpu import random_state_on_device


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--preset", default="ftp1_released")
    parser.add_argument("--attention", default="einsum", choices=["einsum", "xla", "cudnn"])
    parser.add_argument("--param-dtype", default="bfloat16", choices=["bfloat16", "float32"])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--delay", type=int, default=4, help="control steps frozen (plus the present row)")
    parser.add_argument(
        "--execute", type=int, default=None, help="rows executed per chunk (default: half the horizon)"
    )
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--out", type=pathlib.Path, default=None, help="write the JSON result here")
    parser.add_argument("--tiny", action="store_true")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.tiny:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from ftp1_jax.models import rtc as rtc_lib
    from ftp1_jax.tools.bench import compile_timed
    from ftp1_jax.tools.bench import latency_stats
    from ftp1_jax.tools.bench import time_calls

    cfg = build_config(args)
    h, a, b = cfg.action_horizon, cfg.action_dim, args.batch
    frozen = args.delay + 1
    execute = h // 2 if args.execute is None else args.execute
    if args.delay < 0 or frozen >= h or not 1 <= execute < h or h - execute < frozen:
        print(
            f"error: --delay {args.delay} / --execute {execute} do not fit a horizon of {h} rows "
            f"(need delay + 1 <= H - execute and execute < H)",
            file=sys.stderr,
        )
        return 2
    cfg = cfg.replace(rtc_prefix=frozen)
    if args.tiny:
        from ftp1_jax.models.loading import model_from_params
        from ftp1_jax.models.loading import random_params

        graphdef, state = nnx.split(
            model_from_params(cfg, random_params(cfg), dtype=jnp.dtype(args.param_dtype))
        )
    else:
        graphdef, state = random_state_on_device(cfg, jnp.dtype(args.param_dtype))
    from ftp1_jax.testing.fakes import fake_obs

    obs = fake_obs(cfg, b)
    noise = jax.random.normal(jax.random.key(1), (b, h, a))
    prev = rtc_lib.PrevChunk(
        actions=jax.random.normal(jax.random.key(2), (b, h, a)),
        delay=jnp.full((b,), frozen, jnp.int32),
        overlap=jnp.full((b,), h - execute, jnp.int32),
        dim_mask=jnp.ones((b, a), jnp.float32),
    )

    def plain(state, obs, noise):
        model = nnx.merge(graphdef, state)
        return model.sample_actions(None, obs, num_steps=args.steps, noise=noise)

    def with_prev(mode):
        settings = rtc_lib.RTCSettings(mode=mode)

        def fn(state, obs, noise, prev):
            model = nnx.merge(graphdef, state)
            return model.sample_actions(None, obs, num_steps=args.steps, noise=noise, prev=prev, rtc=settings)

        return fn

    results = {}
    for name, fn, fargs in (
        ("plain", plain, (state, obs, noise)),
        ("guided", with_prev("guided"), (state, obs, noise, prev)),
        ("prefix", with_prev("prefix"), (state, obs, noise, prev)),
    ):
        compiled, compile_s = compile_timed(jax.jit(fn), *fargs)
        stats = latency_stats(time_calls(compiled, fargs, iters=args.iters, warmup=args.warmup))
        results[name] = {"compile_s": compile_s, **stats}
        print(
            f"{name:7s} batch {b}: median {stats['median_ms']:.2f} ms (p90 {stats['p90_ms']:.2f}), compile "
            f"{compile_s:.1f} s",
            flush=True,
        )
    base = results["plain"]["median_ms"]
    ratios = {k: results[k]["median_ms"] / base for k in ("guided", "prefix")}
    print(f"guided / plain {ratios['guided']:.2f}x, prefix / plain {ratios['prefix']:.2f}x", flush=True)
    out = {
        "device": jax.devices()[0].device_kind,
        "preset": "ftp1_debug" if args.tiny else args.preset,
        "attention": args.attention,
        "param_dtype": args.param_dtype,
        "batch": b,
        "num_steps": args.steps,
        "horizon": h,
        "frozen_rows": frozen,
        "overlap_rows": h - execute,
        "results": results,
        "guided_over_plain": ratios["guided"],
        "prefix_over_plain": ratios["prefix"],
    }
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
