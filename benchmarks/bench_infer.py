"""Latency of ``Policy.infer`` for the toy model on CPU: median / p90 / p99 over >= 100 calls after warm-up.

    python benchmarks/bench_infer.py [--calls 200] [--warmup 5] [--steps 10] [--model ftp1_debug]

Random weights (``create_model``), synthetic z-score stats for the domain (so the normalisation code runs), two
224x224 uint8 cameras (the toy model resizes them to its 28 px on device), every toy tactile group, pre-tokenised
prompt, batch 1. Each call is the full raw path (validate, transforms, jitted sample, unnormalise) and returns
numpy, so it includes the device sync. The last printed line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np


def bench_observation(cfg, camera_size: int = 224, seed: int = 0) -> dict:
    """One raw observation: 224 px uint8 cameras, a group per tactile encoder, pre-tokenised prompt."""
    from ftp1_jax.embodiment.schema import image_hwc

    rng = np.random.default_rng(seed)
    obs = {
        f"images/{k[:-2] if k.endswith('_0') else k}": rng.integers(
            0, 256, (camera_size, camera_size, 3), dtype=np.uint8
        )
        for k in cfg.image_keys
    }
    obs["state"] = rng.normal(size=cfg.action_dim).astype(np.float32)
    ids = np.zeros(cfg.token_len, np.int32)
    n = min(cfg.token_len, 20)
    ids[:n] = rng.integers(3, min(cfg.vocab_size, 1000), n)
    obs["tokenized_prompt"], obs["tokenized_prompt_mask"] = ids, np.arange(cfg.token_len) < n
    slot = 0
    for s in cfg.tactile_sensors:
        name = f"right_tactile_{s.sensor.lower()}"
        if s.type == "image":
            (h, w), c, _ = image_hwc(s.shape)
            values, areas = rng.integers(0, 256, (2, h, w, c), dtype=np.uint8), [slot, slot + 1]
        elif s.type == "state":
            values, areas = rng.normal(size=(1, *s.shape)).astype(np.float32), [15]
        else:
            values, areas = rng.normal(size=(2, *s.shape)).astype(np.float32), [slot, slot + 1]
        if s.type == "binary":
            values = (values > 0).astype(np.float32)
        slot += 0 if s.type == "state" else 2
        obs[f"tactile/{name}"] = values
        obs[f"tactile_area/{name}"] = np.array(areas, np.int32)
        obs[f"tactile_sensor/{name}"] = s.sensor
    return obs


def percentiles(ms: list[float]) -> dict:
    """median / p90 / p99 / mean / min of per-call milliseconds (``tools.bench.latency_stats``)."""
    from ftp1_jax.tools.bench import latency_stats  # imports JAX: only after main() chose the platform

    return latency_stats(np.asarray(ms) / 1e3)


def time_policy(policy, obs: dict, calls: int, warmup: int) -> dict:
    """Warm up (the first call compiles), then time ``calls`` infer calls (wall clock, numpy returned)."""
    t0 = time.perf_counter()
    first = policy.infer(obs)
    first_ms = (time.perf_counter() - t0) * 1e3
    for _ in range(max(warmup - 1, 0)):
        policy.infer(obs)
    total, model, transform = [], [], []
    for _ in range(calls):
        t = time.perf_counter()
        out = policy.infer(obs)
        total.append((time.perf_counter() - t) * 1e3)
        model.append(out["policy_timing"]["model_ms"])
        transform.append(out["policy_timing"]["transform_ms"])
    return {
        "calls": calls,
        "first_call_ms": first_ms,
        "compile_ms": first["policy_timing"]["compile_ms"],
        "infer": percentiles(total),
        "model_median_ms": float(np.median(model)),
        "transform_median_ms": float(np.median(transform)),
        "num_compiled": policy.num_compiled,
        "finite": bool(np.all(np.isfinite(first["actions"]))),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="ftp1_debug", help="configs/models preset")
    p.add_argument("--calls", type=int, default=200)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--steps", type=int, default=10)
    a = p.parse_args(argv)
    if a.calls < 100:
        p.error("--calls must be >= 100")
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    from ftp1_jax.models.config import get_model_config
    from ftp1_jax.models.loading import create_model
    from ftp1_jax.policies.policy import Policy
    from ftp1_jax.testing.fakes import synthetic_norm_stats

    cfg = get_model_config(a.model)
    t0 = time.perf_counter()
    model = create_model(cfg, seed=0)
    init_s = time.perf_counter() - t0
    policy = Policy(model, synthetic_norm_stats(cfg), domain="bench", num_steps=a.steps)
    res = time_policy(policy, bench_observation(cfg), a.calls, a.warmup)
    res |= {
        "model": a.model,
        "device": str(jax.devices()[0]),
        "num_steps": a.steps,
        "init_s": init_s,
        "cpu_count": os.cpu_count(),
        "load_avg": list(os.getloadavg()),
    }
    r = res["infer"]
    print(
        f"{a.model} on {res['device']}: compile {res['compile_ms']:.0f} ms; infer median {r['median_ms']:.2f} ms, "
        f"p90 {r['p90_ms']:.2f}, p99 {r['p99_ms']:.2f} over {a.calls} calls (model {res['model_median_ms']:.2f} ms, "
        f"host transforms {res['transform_median_ms']:.2f} ms)"
    )
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
