"""Action sampling of the full-size FTP-1 (model level, no host transforms) on one GPU.

    python benchmarks/bench_sample_gpu.py [--preset ftp1_released] [--attention einsum|xla|cudnn]
        [--param-dtype bfloat16|float32] [--batch 1,4,8] [--steps 10] [--iters 30] [--warmup 5]
        [--unroll 1|N|full] [--no-precompute] [--command-buffer default|off|while] [--xla-flags "..."]
        [--trace DIR] [--tiny]

Configuration (issue 8): released FTP-1 size, random weights, two 224×224 cameras, a prompt at max_token_len, a
120-D state, a GelSight-Mini-like sensor with 2 pads of 224×224×3 in areas 0 and 1 and a 6-axis F/T in area 15;
10 Euler steps with the prefix+tactile KV cache. For every batch size of ``--batch`` the sampler is timed as its
two separately jitted pieces, the prefix + tactile pass (``prefix``) and the Euler step loop (``steps``), and as
the whole call (``sample``), same math (``tools/bench.py``): compile time, median / p90 / p99 over ``--iters``
synchronised calls, analytic FLOPs (``tools/flops.py``) and MFU (fraction of the 989 TFLOP/s dense bf16 peak),
chunks/s, and the device's peak memory. ``--unroll`` / ``--no-precompute`` are the sampler's options
(``VLA.denoise``); ``--command-buffer`` / ``--xla-flags`` set XLA_FLAGS before JAX starts (``tools/xla_flags.py``);
``--trace DIR`` writes a ``jax.profiler`` trace per batch under DIR/b<B> and prints its per-kernel summary
(kernels and kernel time per call of each piece and per step; ``tools/trace_summary.py``).
``--tiny`` swaps in the ``ftp1_debug`` geometry (weights drawn with numpy) so the script runs on a CPU. Last line:
one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from ftp1_jax.tools.xla_flags import COMMAND_BUFFER_PRESETS
from ftp1_jax.tools.xla_flags import set_xla_flags


def build_config(args):
    from ftp1_jax.embodiment.schema import TactileSensor
    from ftp1_jax.models.config import get_model_config

    if args.tiny:
        cfg = get_model_config("ftp1_debug")
        sensors = (
            TactileSensor("GelSightMini", "image", (16, 16, 3)),
            TactileSensor("WristFT6", "state", (6,)),
        )
    else:
        cfg = get_model_config(args.preset)
        sensors = (
            TactileSensor("GelSightMini", "image", (224, 224, 3)),
            TactileSensor("WristFT6", "state", (6,)),
        )
    return cfg.replace(
        tactile_sensors=sensors,
        dtype="bfloat16",
        attention_impl="xla" if args.tiny and args.attention == "cudnn" else args.attention,
        remat_policy="nothing_saveable",
    )


def random_state_on_device(cfg, param_dtype):
    """Random weights created directly on the device, in ``param_dtype`` (N(0, 1/fan_in), vectors N(0, 0.1))."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from ftp1_jax.models.loading import abstract_model
    from ftp1_jax.shared import params_io

    abstract = abstract_model(cfg)
    graphdef, state = nnx.split(abstract)
    flat = params_io.flatten(nnx.to_pure_dict(state))
    paths = sorted(flat)

    @jax.jit
    def make(key):
        keys = jax.random.split(key, len(paths))
        out = {}
        for k, p in zip(keys, paths):
            shape = flat[p].shape
            std = 0.1 if len(shape) <= 1 or p[-1] in ("scale", "bias") else shape[-2] ** -0.5
            out[p] = (std * jax.random.normal(k, shape, jnp.float32)).astype(param_dtype)
        return out

    values = make(jax.random.key(0))
    nnx.replace_by_pure_dict(state, params_io.unflatten(values))
    return graphdef, state


def parse_unroll(text: str) -> int | bool:
    """``--unroll``: a positive int, or ``full`` (True: the step loop fully unrolled)."""
    if text == "full":
        return True
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--unroll expects a positive int or 'full', found {text!r}"
        ) from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"--unroll expects a positive int or 'full', found {text!r}")
    return value


def parse_batches(text: str) -> list[int]:
    """``--batch``: comma-separated positive ints, e.g. ``1,4,8``."""
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--batch expects comma-separated ints such as 1,4,8, found {text!r}"
        ) from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"--batch expects positive ints such as 1,4,8, found {text!r}")
    return values


def add_sampler_arguments(parser: argparse.ArgumentParser) -> None:
    """The sampler / XLA / trace options shared with ``bench_infer_gpu.py``."""
    parser.add_argument("--batch", type=parse_batches, default=[1], help="batch sizes, e.g. 1,4,8")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--unroll", type=parse_unroll, default=1, help="step-loop unroll factor, or 'full'")
    parser.add_argument(
        "--no-precompute",
        action="store_true",
        help="compute each step's conditioning inside the loop (the sampler before issue 16)",
    )
    parser.add_argument("--command-buffer", default="default", choices=COMMAND_BUFFER_PRESETS)
    parser.add_argument("--xla-flags", default="", help="raw XLA flags appended to $XLA_FLAGS")
    parser.add_argument(
        "--trace", default=None, metavar="DIR", help="write a profiler trace per batch under DIR"
    )
    parser.add_argument("--trace-calls", type=int, default=3)


def sampler_report(graphdef, state, make_inputs, args, check=None) -> list[dict]:
    """``tools.bench.time_sampler`` for every ``--batch``; make_inputs(batch) -> (obs, noise); ``check`` is passed
    on (actions [B, AH, AD] -> float, reported as ``check``)."""
    import pathlib

    from ftp1_jax.tools.bench import time_sampler

    results = []
    for b in args.batch:
        obs, noise = make_inputs(b)
        res = time_sampler(
            graphdef,
            state,
            obs,
            noise,
            num_steps=args.steps,
            unroll=args.unroll,
            precompute=not args.no_precompute,
            iters=args.iters,
            warmup=args.warmup,
            trace_dir=None if args.trace is None else pathlib.Path(args.trace) / f"b{b}",
            trace_calls=args.trace_calls,
            check=check,
        )
        p, st, sa = res["prefix"], res["steps"], res["sample"]
        line = (
            f"batch {b}: sample {sa['median_ms']:.2f} ms (p90 {sa['p90_ms']:.2f}, MFU {sa['mfu']:.3f}, "
            f"{res['chunks_per_s']:.1f} chunks/s) = prefix {p['median_ms']:.2f} ms (MFU {p['mfu']:.3f}) + "
            f"{args.steps} steps {st['median_ms']:.2f} ms ({res['step_ms']:.3f} ms/step); compile "
            f"{p['compile_s']:.1f} + {st['compile_s']:.1f} s (whole {sa['compile_s']:.1f} s); peak "
            f"{res['peak_memory_gib']} GiB"
        )
        if "kernels" in res:
            k = res["kernels"]
            line += (
                f"; kernels/call prefix {k['pieces']['prefix']['kernels_per_call']:.0f}, steps "
                f"{k['pieces']['steps']['kernels_per_call']:.0f} ({k['kernels_per_step']:.1f}/step, "
                f"{k['kernel_ms_per_step']:.3f} ms/step busy)"
            )
        print(line, flush=True)
        results.append(res)
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--preset", default="ftp1_released")
    parser.add_argument("--attention", default="einsum", choices=["einsum", "xla", "cudnn"])
    parser.add_argument("--param-dtype", default="bfloat16", choices=["bfloat16", "float32"])
    parser.add_argument("--tiny", action="store_true")
    add_sampler_arguments(parser)
    args = parser.parse_args(argv)
    xla_flags = set_xla_flags(args.command_buffer, args.xla_flags)
    if args.tiny:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp

    from ftp1_jax.testing.fakes import fake_obs

    cfg = build_config(args)
    device = jax.devices()[0]
    if args.tiny:  # numpy draws: no device init to compile (one jit of hundreds of draws is slow on a CPU)
        from flax import nnx

        from ftp1_jax.models.loading import model_from_params
        from ftp1_jax.models.loading import random_params

        graphdef, state = nnx.split(
            model_from_params(cfg, random_params(cfg), dtype=jnp.dtype(args.param_dtype))
        )
    else:
        graphdef, state = random_state_on_device(cfg, jnp.dtype(args.param_dtype))

    def make_inputs(b):
        noise = jax.random.normal(jax.random.key(1), (b, cfg.action_horizon, cfg.action_dim))
        return fake_obs(cfg, b), noise

    results = sampler_report(graphdef, state, make_inputs, args)
    print(
        json.dumps(
            {
                "device": device.device_kind,
                "preset": "ftp1_debug" if args.tiny else args.preset,
                "attention": args.attention,
                "param_dtype": args.param_dtype,
                "xla_flags": xla_flags,
                "results": results,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
