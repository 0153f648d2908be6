"""What the GPU benchmarks share: latency statistics, compile timing, peak memory, MFU, and the sampler timed as
its two separately jitted pieces (prefix + tactile pass, Euler step loop) beside the whole call, with an optional
profiler trace and its per-kernel summary (``tools/trace_summary.py``).

Import after ``tools/xla_flags.set_xla_flags`` when a benchmark sets XLA flags.
"""

from __future__ import annotations

import pathlib
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from flax import nnx

from ftp1_jax.tools.flops import model_flops
from ftp1_jax.tools.trace_summary import ANNOTATION_PREFIX
from ftp1_jax.tools.trace_summary import summarize

BF16_DENSE_PEAK_TFLOPS = 989.0  # H100 / H200 SXM, dense bfloat16 (no sparsity); what MFU divides by


def latency_stats(seconds: list[float] | np.ndarray) -> dict[str, float]:
    """median / p90 / p99 / mean / min in milliseconds of per-call wall times (seconds)."""
    ms = np.asarray(seconds, np.float64) * 1e3
    if ms.size == 0:
        raise ValueError("latency_stats: no timings")
    return {
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
        "min_ms": float(ms.min()),
    }


def compile_timed(fn: Callable, *args) -> tuple[Any, float]:
    """``jax.jit(fn).lower(*args).compile()`` and the seconds it took (jitted ``fn`` is taken as is)."""
    jitted = fn if hasattr(fn, "lower") else jax.jit(fn)
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return compiled, time.perf_counter() - t0


def time_calls(fn: Callable, args: tuple, *, iters: int, warmup: int) -> list[float]:
    """Wall seconds of ``iters`` synchronised calls ``fn(*args)`` after ``warmup`` untimed ones."""
    if iters < 1:
        raise ValueError(f"time_calls: iters must be >= 1, found {iters}")
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    out = []
    for _ in range(iters):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        out.append(time.perf_counter() - t)
    return out


def peak_memory_gib(device=None) -> float | None:
    """``peak_bytes_in_use`` of the device in GiB (None where the backend reports no memory stats, e.g. CPU)."""
    device = device or jax.devices()[0]
    stats = device.memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**30


def mfu(flops: float, seconds: float, peak_tflops: float = BF16_DENSE_PEAK_TFLOPS) -> float:
    """Model FLOPs utilisation: ``flops / seconds`` as a fraction of the dense bf16 peak."""
    return flops / seconds / (peak_tflops * 1e12)


def tile_batch(tree: Any, batch: int) -> Any:
    """Repeat every leaf of a batch-1 pytree (Observation, noise) ``batch`` times along axis 0."""

    def tile(x):
        if np.shape(x)[:1] != (1,):
            raise ValueError(
                f"tile_batch: expected leaves with a leading batch axis of 1, found shape {np.shape(x)}"
            )
        return np.repeat(np.asarray(x), batch, axis=0)

    return jax.tree.map(tile, tree)


def sampler_pieces(
    graphdef, *, num_steps: int, unroll: int | bool = 1, precompute: bool = True
) -> dict[str, Callable]:
    """The sampler as jitted pieces of the model ``nnx.merge(graphdef, state)``, same math as
    ``VLA.sample_actions``: ``prefix(state, obs) -> (kv_cache, layout)`` (prefix + tactile pass),
    ``steps(state, obs, kv_cache, layout, noise) -> actions`` (the Euler loop), ``sample(state, obs, noise)``."""

    def prefix(state, obs):
        return nnx.merge(graphdef, state).fill_cache(obs)

    def steps(state, obs, kv_cache, layout, noise):
        model = nnx.merge(graphdef, state)
        return model.denoise(
            obs, kv_cache, layout, noise, num_steps=num_steps, unroll=unroll, precompute=precompute
        )

    def sample(state, obs, noise):
        model = nnx.merge(graphdef, state)
        return model.sample_actions(
            jax.random.key(0), obs, num_steps=num_steps, noise=noise, unroll=unroll, precompute=precompute
        )

    return {"prefix": jax.jit(prefix), "steps": jax.jit(steps), "sample": jax.jit(sample)}


def time_sampler(
    graphdef,
    state,
    obs,
    noise,
    *,
    num_steps: int,
    unroll: int | bool = 1,
    precompute: bool = True,
    iters: int = 30,
    warmup: int = 5,
    image_pads: int = 2,
    trace_dir: str | pathlib.Path | None = None,
    trace_calls: int = 3,
    check: Callable[[np.ndarray], float] | None = None,
) -> dict[str, Any]:
    """Time the sampler's pieces (``sampler_pieces``) at the batch of ``obs`` / ``noise`` [B, AH, AD].

    Returns per piece (``prefix``, ``steps``, ``sample``): compile_s, latency stats, analytic FLOPs
    (``tools/flops.py``, ``image_pads`` tactile image areas) and MFU; plus ``chunks_per_s`` (B / sample median),
    ``step_ms`` (steps median / num_steps), ``peak_memory_gib``. With ``trace_dir``: ``trace_calls`` more calls of
    each piece under ``jax.profiler.trace`` (annotated ``bench:<piece>``) and ``kernels``, the trace's per-kernel
    summary, with ``kernels_per_step`` / ``kernel_ms_per_step`` of the step loop. With ``check``: ``check`` maps
    the actions [B, AH, AD] (numpy) of the compiled step loop (after the compiled prefix pass) and of the compiled
    whole call to a float each (say their distance from a reference), returned as ``check`` {steps, sample}.
    """
    model_cfg = nnx.merge(graphdef, state).cfg
    b = int(np.shape(noise)[0])
    counts = model_flops(model_cfg, batch=b, image_pads=image_pads)
    flops = {
        "prefix": counts.prefix + counts.tactile,
        "steps": num_steps * counts.suffix_step,
        "sample": counts.sampling(num_steps),
    }
    fns = sampler_pieces(graphdef, num_steps=num_steps, unroll=unroll, precompute=precompute)
    prefix_c, prefix_s = compile_timed(fns["prefix"], state, obs)
    kv_cache, layout = jax.block_until_ready(prefix_c(state, obs))
    steps_c, steps_s = compile_timed(fns["steps"], state, obs, kv_cache, layout, noise)
    sample_c, sample_s = compile_timed(fns["sample"], state, obs, noise)
    calls = {
        "prefix": (prefix_c, (state, obs), prefix_s),
        "steps": (steps_c, (state, obs, kv_cache, layout, noise), steps_s),
        "sample": (sample_c, (state, obs, noise), sample_s),
    }
    out: dict[str, Any] = {"batch": b, "num_steps": num_steps, "unroll": unroll, "precompute": precompute}
    if check is not None:  # the very executables timed below
        out["check"] = {
            "steps": float(check(np.asarray(steps_c(state, obs, kv_cache, layout, noise)))),
            "sample": float(check(np.asarray(sample_c(state, obs, noise)))),
        }
    for name, (fn, args, compile_s) in calls.items():
        stats = latency_stats(time_calls(fn, args, iters=iters, warmup=warmup))
        out[name] = {
            "compile_s": compile_s,
            **stats,
            "analytic_flops": flops[name],
            "mfu": mfu(flops[name], stats["median_ms"] / 1e3),
        }
    out["chunks_per_s"] = b / (out["sample"]["median_ms"] / 1e3)
    out["step_ms"] = out["steps"]["median_ms"] / num_steps
    out["peak_memory_gib"] = peak_memory_gib()
    if trace_dir is not None:
        trace_dir = pathlib.Path(trace_dir)
        options = jax.profiler.ProfileOptions()
        options.python_tracer_level = 0  # Python function events would crowd out the device events
        with jax.profiler.trace(str(trace_dir), create_perfetto_trace=True, profiler_options=options):
            for name, (fn, args, _) in calls.items():
                for _ in range(trace_calls):
                    with jax.profiler.TraceAnnotation(f"{ANNOTATION_PREFIX}{name}"):
                        jax.block_until_ready(fn(*args))
        summary = summarize(trace_dir)
        loop = summary["pieces"]["steps"]
        summary["kernels_per_step"] = loop["kernels_per_call"] / num_steps
        summary["kernel_ms_per_step"] = loop["kernel_ms_per_call"] / num_steps
        out["kernels"] = summary
    return out
