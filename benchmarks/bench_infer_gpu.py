"""``Policy.infer`` for the full-size ``ftp1_released`` architecture on the accelerator, in bfloat16, and its
sampler split into the prefix + tactile pass and the Euler step loop at several batch sizes.

    python benchmarks/bench_infer_gpu.py [--calls 100] [--steps 10] [--batch 1,4,8] [--trace DIR]
        [--unroll 1|N|full] [--no-precompute] [--command-buffer default|off|while] [--xla-flags "..."]
    python benchmarks/bench_infer_gpu.py --tiny --calls 20                # the same script on CPU, toy sizes

Random weights: the model is built abstractly (``nnx.eval_shape``) and initialised by one jitted function that
casts every floating parameter to bfloat16 on the device (no float32 copy of the 3B parameters survives on the
host or device); with ``--tiny`` they are drawn with numpy (``loading.random_params``). Inputs, batch 1: two 224x224 uint8 cameras, a GelSight-Mini-like image sensor with 2 pads
224x224x3 in areas 0 and 1, a 6-axis F/T (state) in area 15, a 20-token prompt padded to max_token_len; 10
denoising steps. Prints the compile time, median / p90 / p99 of >= 20 infer calls (each returns numpy, so each
includes the device sync), their MFU (analytic sampling FLOPs of ``tools/flops.py`` over the infer median, as a
fraction of the 989 TFLOP/s dense bf16 peak), peak device memory (``jax.devices()[0].memory_stats()``) and the FLOP count from
XLA's cost analysis (prefix + tactile pass once, plus ``steps`` action-expert passes).

Then, for every ``--batch`` (the policy's transformed observation repeated B times), the sampler's pieces are
timed as separately jitted functions with the same math (``tools/bench.py``, the options of
``bench_sample_gpu.py``): prefix + tactile pass, step loop and whole call, each with compile time, median / p90,
analytic FLOPs and MFU, chunks/s and peak memory; ``--trace DIR`` adds a profiler trace per batch (DIR/b<B>) and
its per-kernel summary (kernels per call of each piece, per step). Each piece's actions, mapped to robot actions
as ``infer`` maps its chunk, are compared with ``infer``'s for the same noise (``check``: the largest absolute
difference over the rows; ``infer_actions_max_abs`` gives the scale), so the pieces timed are the computation
``infer`` runs. ``--unroll`` / ``--no-precompute`` set the
sampler options of the policy and of the pieces; ``--command-buffer`` / ``--xla-flags`` set XLA_FLAGS before JAX
starts. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from bench_infer import bench_observation
from bench_infer import time_policy
from bench_sample_gpu import add_sampler_arguments
from bench_sample_gpu import sampler_report

from ftp1_jax.tools.xla_flags import set_xla_flags


def build_config(tiny: bool):
    """ftp1_released (or ftp1_debug with --tiny) with the benchmark's sensors, in bfloat16."""
    from ftp1_jax.embodiment.schema import TactileSensor
    from ftp1_jax.models.config import get_model_config

    pad = (224, 224, 3) if not tiny else (16, 16, 3)
    cfg = get_model_config("ftp1_debug" if tiny else "ftp1_released")
    return cfg.replace(
        tactile_sensors=(
            TactileSensor("GelSightMini", "image", pad),
            TactileSensor("ATI-Mini45", "state", (6,)),
        ),
        image_keys=("camera_ego_rgb_0", "right_wrist_camera_rgb_0"),
        dtype="bfloat16",
    )


def init_bf16(cfg, seed: int = 0):
    """The model with random bfloat16 parameters created directly on the default device by one jit."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    graphdef, _ = nnx.split(nnx.eval_shape(lambda: cfg.create(nnx.Rngs(seed))))

    def init():
        state = nnx.state(cfg.create(nnx.Rngs(seed)))
        to_bf16 = lambda x: x.astype(jnp.bfloat16) if jnp.issubdtype(x.dtype, jnp.floating) else x  # noqa: E731
        return jax.tree.map(to_bf16, state)

    state = jax.jit(init)()
    jax.block_until_ready(state)
    return nnx.merge(graphdef, state)


def flop_count(policy, obs: dict) -> dict:
    """XLA cost-analysis FLOPs of the prefix/tactile pass and of one action-expert step."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from ftp1_jax.tools.bench import sampler_pieces

    gd, state = policy.sampler.graphdef, policy.sampler.state
    observation, _ = policy.transform(obs)
    h, d = policy.cfg.action_horizon, policy.cfg.action_dim
    fill = sampler_pieces(gd, num_steps=policy.sampler.num_steps)["prefix"]  # the prefix pass timed later

    def vel(state, o, cache, cached, x, t):
        return nnx.merge(gd, state).velocity_cached(o, cache, cached, x, t)

    def flops(compiled) -> float:
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, list | tuple) else cost
        return float((cost or {}).get("flops", float("nan")))

    fill_c = fill.lower(state, observation).compile()
    cache, cached = jax.eval_shape(fill, state, observation)
    x = jax.ShapeDtypeStruct((1, h, d), jnp.float32)
    t = jax.ShapeDtypeStruct((1,), jnp.float32)
    vel_c = jax.jit(vel).lower(state, observation, cache, cached, x, t).compile()
    f_fill, f_step = flops(fill_c), flops(vel_c)
    from ftp1_jax.tools.flops import model_flops

    # XLA's cost analysis counts a scanned layer stack's loop body once, so these undercount by about the
    # depth; the analytic count (tools/flops.py) is the one to divide by.
    analytic = model_flops(policy.cfg, batch=1, image_pads=2).sampling(policy.sampler.num_steps)
    return {
        "xla_prefix_tactile_gflop": f_fill / 1e9,
        "xla_action_step_gflop": f_step / 1e9,
        "xla_total_gflop": (f_fill + policy.sampler.num_steps * f_step) / 1e9,
        "analytic_total_gflop": analytic / 1e9,
    }


def max_abs_from(policy, actions: np.ndarray, unified_state: np.ndarray, want: np.ndarray) -> float:
    """Largest |robot action - want| over the rows of normalised unified ``actions`` [B, AH, AD], each mapped
    to robot actions as ``Policy.infer`` maps its chunk (``want`` [AH, A]: ``infer``'s with the same noise)."""
    return max(float(np.max(np.abs(policy.robot_actions(row, unified_state) - want))) for row in actions)


def _gib(n: int | None) -> float | None:
    return None if n is None else n / 2**30


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tiny", action="store_true", help="toy sizes (ftp1_debug), to run the script on CPU")
    p.add_argument("--calls", type=int, default=100)
    p.add_argument("--no-flops", action="store_true", help="skip the cost analysis (two extra compiles)")
    add_sampler_arguments(p)  # --batch --steps --iters --warmup --unroll --no-precompute --command-buffer ...
    a = p.parse_args(argv)
    if a.calls < 20:
        p.error("--calls must be >= 20")
    xla_flags = set_xla_flags(a.command_buffer, a.xla_flags)
    if a.tiny:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    from flax import nnx

    from ftp1_jax.policies.policy import Policy
    from ftp1_jax.testing.fakes import synthetic_norm_stats
    from ftp1_jax.tools.bench import mfu
    from ftp1_jax.tools.bench import tile_batch
    from ftp1_jax.tools.flops import model_flops

    dev = jax.devices()[0]
    cfg = build_config(a.tiny)
    t0 = time.perf_counter()
    if a.tiny:  # numpy draws: no device init to compile (slow on a CPU)
        import jax.numpy as jnp

        from ftp1_jax.models.loading import model_from_params
        from ftp1_jax.models.loading import random_params

        model = model_from_params(cfg, random_params(cfg), dtype=jnp.bfloat16)
    else:
        model = init_bf16(cfg)
    init_s = time.perf_counter() - t0
    params = nnx.state(model, nnx.Param)
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    param_bytes = sum(x.nbytes for x in jax.tree.leaves(params))
    mem0 = dev.memory_stats() or {}
    policy = Policy(
        model,
        synthetic_norm_stats(cfg),
        domain="bench",
        num_steps=a.steps,
        unroll=a.unroll,
        precompute=not a.no_precompute,
    )
    del model, params
    obs = bench_observation(cfg, camera_size=224)
    res = time_policy(policy, obs, a.calls, a.warmup)
    mem = dev.memory_stats() or {}
    res |= {
        "arch": "ftp1_debug (tiny)" if a.tiny else "ftp1_released",
        "device": f"{dev.platform}:{dev.device_kind}",
        "xla_flags": xla_flags,
        "dtype": "bfloat16",
        "num_steps": a.steps,
        "unroll": a.unroll,
        "precompute": not a.no_precompute,
        "batch": 1,
        "init_s": init_s,
        "params": n_params,
        "param_gib": param_bytes / 2**30,
        "bytes_in_use_after_init_gib": _gib(mem0.get("bytes_in_use")),
        "peak_after_init_gib": _gib(mem0.get("peak_bytes_in_use")),
        "peak_gib": _gib(mem.get("peak_bytes_in_use")),
    }
    analytic = model_flops(cfg, batch=1, image_pads=2).sampling(a.steps)
    res["mfu"] = mfu(analytic, res["infer"]["median_ms"] / 1e3)  # of the whole infer call
    if not a.no_flops:
        res |= flop_count(policy, obs)
    observation, unified_state = policy.transform(obs)
    noise = np.asarray(
        jax.random.normal(jax.random.key(1), (1, cfg.action_horizon, cfg.action_dim)), np.float32
    )
    want = policy.infer(obs, noise=noise)["actions"]  # (H, A): what the timed pieces must reproduce
    res["infer_actions_max_abs"] = float(np.max(np.abs(want)))
    r = res["infer"]
    print(
        f"{res['arch']} bf16 on {res['device']}: {n_params / 1e9:.2f} B params ({res['param_gib']:.2f} GiB); "
        f"init {init_s:.1f} s; compile {res['compile_ms'] / 1e3:.1f} s; infer median {r['median_ms']:.1f} ms, "
        f"p90 {r['p90_ms']:.1f}, p99 {r['p99_ms']:.1f} over {a.calls} calls (model {res['model_median_ms']:.1f} ms, "
        f"host {res['transform_median_ms']:.1f} ms), MFU {res['mfu']:.3f}; peak memory {res['peak_gib']} GiB (after init "
        f"{res['peak_after_init_gib']} GiB); finite actions: {res['finite']}"
        + (
            ""
            if a.no_flops
            else f"; {res['analytic_total_gflop']:.0f} GFLOP per call (analytic; XLA counts "
            f"{res['xla_total_gflop']:.0f}, scanned layers once)"
        )
    )
    res["sampler"] = sampler_report(
        policy.sampler.graphdef,
        policy.sampler.state,
        lambda b: (tile_batch(observation, b), tile_batch(noise, b)),
        a,
        check=lambda actions: max_abs_from(policy, actions, unified_state, want),
    )
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
