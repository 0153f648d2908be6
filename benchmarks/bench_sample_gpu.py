"""Action sampling of the full-size FTP-1 (model level, no host transforms) on one GPU.

    python benchmarks/bench_sample_gpu.py [--preset ftp1_released] [--attention einsum|xla|cudnn]
        [--param-dtype bfloat16|float32] [--steps 10] [--iters 50] [--tiny]

Configuration (issue 8): released FTP-1 size, random weights, batch 1, two 224×224 cameras, a prompt at
max_token_len, a 120-D state, a GelSight-Mini-like sensor with 2 pads of 224×224×3 in areas 0 and 1 and a 6-axis F/T
in area 15; 10 Euler steps with the prefix+tactile KV cache. Prints compile time, median / p90 / p99 latency over
``--iters`` synchronised calls, peak device memory, the analytic FLOP count (``tools/flops.py``) and the fraction
of the GPU's dense bf16 peak it implies, and XLA's own count (``xla_flops``: its cost analysis counts a scanned
layer stack once, so that figure undercounts by about the depth; divide by the analytic one).
``--tiny`` swaps in the ``ftp1_debug`` geometry so the script runs on a CPU.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ftp1_jax.models.config import TactileSensorConfig
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.loading import abstract_model
from ftp1_jax.models.observation import Observation
from ftp1_jax.models.observation import TactileGroup
from ftp1_jax.shared import params_io
from ftp1_jax.tools.flops import model_flops

H100_BF16_DENSE_TFLOPS = 989.0  # SXM, dense (no sparsity)


def build_config(args):
    if args.tiny:
        cfg = get_model_config("ftp1_debug")
        sensors = (
            TactileSensorConfig("GelSightMini", "image", (16, 16, 3)),
            TactileSensorConfig("WristFT6", "state", (6,)),
        )
    else:
        cfg = get_model_config(args.preset)
        sensors = (
            TactileSensorConfig("GelSightMini", "image", (224, 224, 3)),
            TactileSensorConfig("WristFT6", "state", (6,)),
        )
    return cfg.replace(
        tactile_sensors=sensors,
        dtype="bfloat16",
        attention_impl=args.attention,
        remat_policy="nothing_saveable",
    )


def random_state_on_device(cfg, param_dtype):
    """Random weights created directly on the device, in ``param_dtype`` (N(0, 1/fan_in), vectors N(0, 0.1))."""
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


def make_observation(cfg, batch: int = 1):
    rng = np.random.default_rng(0)
    s = cfg.image_size
    images = {k: jnp.asarray(rng.uniform(-1, 1, (batch, s, s, 3)), jnp.float32) for k in cfg.image_keys}
    masks = {k: jnp.ones((batch,), bool) for k in cfg.image_keys}
    tokens = jnp.asarray(rng.integers(3, 1000, (batch, cfg.token_len)), jnp.int32)
    img, ft = cfg.tactile_sensors
    groups = {
        "right_tactile_gripper": TactileGroup(
            img.key,
            jnp.asarray(rng.standard_normal((batch, 2, *img.shape)), jnp.float32),
            jnp.tile(jnp.asarray([[0, 1]], jnp.int32), (batch, 1)),
            jnp.ones((batch,), bool),
        ),
        "right_tactile_ft": TactileGroup(
            ft.key,
            jnp.asarray(rng.standard_normal((batch, 1, 6)), jnp.float32),
            jnp.full((batch, 1), 15, jnp.int32),
            jnp.ones((batch,), bool),
        ),
    }
    return Observation(
        images=images,
        image_masks=masks,
        state=jnp.asarray(rng.standard_normal((batch, 1, cfg.action_dim)), jnp.float32),
        tokenized_prompt=tokens,
        tokenized_prompt_mask=jnp.ones(tokens.shape, bool),
        tactile=groups,
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--preset", default="ftp1_released")
    parser.add_argument("--attention", default="cudnn", choices=["einsum", "xla", "cudnn"])
    parser.add_argument("--param-dtype", default="bfloat16", choices=["bfloat16", "float32"])
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--iters", type=int, default=50)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--tiny", action="store_true")
    args = parser.parse_args()

    cfg = build_config(args)
    device = jax.devices()[0]
    graphdef, state = random_state_on_device(cfg, jnp.dtype(args.param_dtype))
    obs = make_observation(cfg, args.batch)
    noise = jax.random.normal(jax.random.key(1), (args.batch, cfg.action_horizon, cfg.action_dim))

    def sample(state, obs, noise):
        model = nnx.merge(graphdef, state)
        return model.sample_actions(jax.random.key(0), obs, num_steps=args.steps, noise=noise)

    t0 = time.perf_counter()
    compiled = jax.jit(sample).lower(state, obs, noise).compile()
    compile_s = time.perf_counter() - t0
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
    for _ in range(5):
        jax.block_until_ready(compiled(state, obs, noise))
    times = []
    for _ in range(args.iters):
        t = time.perf_counter()
        jax.block_until_ready(compiled(state, obs, noise))
        times.append(time.perf_counter() - t)
    ms = np.asarray(times) * 1e3
    stats = device.memory_stats() or {}
    peak = stats.get("peak_bytes_in_use", float("nan"))
    med = float(np.median(ms))
    analytic = model_flops(cfg, batch=args.batch, image_pads=2).sampling(args.steps)
    result = {
        "device": device.device_kind,
        "preset": "ftp1_debug" if args.tiny else args.preset,
        "attention": args.attention,
        "param_dtype": args.param_dtype,
        "batch": args.batch,
        "steps": args.steps,
        "compile_s": round(compile_s, 2),
        "median_ms": round(med, 3),
        "p90_ms": round(float(np.percentile(ms, 90)), 3),
        "p99_ms": round(float(np.percentile(ms, 99)), 3),
        "peak_memory_gib": round(peak / 2**30, 2) if peak == peak else None,
        "analytic_flops": analytic,
        "analytic_tflops_per_s": round(analytic / (med / 1e3) / 1e12, 1),
        "analytic_fraction_of_bf16_peak": round(analytic / (med / 1e3) / (H100_BF16_DENSE_TFLOPS * 1e12), 4),
        "xla_flops": flops,
        "tflops_achieved": round(flops / (med / 1e3) / 1e12, 1) if flops == flops else None,
        "fraction_of_bf16_peak": round(flops / (med / 1e3) / (H100_BF16_DENSE_TFLOPS * 1e12), 4)
        if flops == flops
        else None,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
