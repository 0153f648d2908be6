"""Cost of a mixed-domain train step (each device a different domain/sensor set) against a single-domain
step of the same size (every device the same domain), on the toy model of tests/training.

  python benchmarks/bench_domain_step.py --devices=8 --fsdp=2 --width=256 --local_batch=16 --steps=20

--devices > 1 simulates CPU devices (set before jax is imported); on a GPU host pass --devices=0 to use the
real ones. Prints median and p90 milliseconds per step and the mixed/single ratio.
"""

from __future__ import annotations

import argparse
import os
import time


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--devices", type=int, default=8)
    ap.add_argument("--fsdp", type=int, default=2)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--local_batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()
    if args.devices > 0:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
        os.environ["XLA_FLAGS"] = (
            f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={args.devices}"
        )

    import jax
    import numpy as np

    from ftp1_jax.testing.toy_model import DOMAINS
    from ftp1_jax.testing.toy_model import ToyDataConfig
    from ftp1_jax.testing.toy_model import ToyModelConfig
    from ftp1_jax.testing.toy_model import make_device_batch
    from ftp1_jax.testing.toy_model import stack
    from ftp1_jax.training import config as _config
    from ftp1_jax.training import domain_step as _domain_step
    from ftp1_jax.training import init as _init
    from ftp1_jax.training import sharding as _sharding

    model = ToyModelConfig(action_dim=32, action_horizon=8, width=args.width)
    cfg = _config.get_config(
        "ftp1_toy",
        {"sharding.fsdp": str(args.fsdp), "sharding.min_shard_bytes": "4096"},
        section_types={"model": ToyModelConfig, "data": ToyDataConfig},
    )
    mesh = _sharding.make_mesh(cfg.sharding)
    n = mesh.size
    sharding = jax.sharding.NamedSharding(mesh, _sharding.batch_spec())

    def batch_for(domains):
        rows = [
            make_device_batch(np.random.default_rng([i, d]), d, args.local_batch, model)
            for i, d in enumerate(domains)
        ]
        return {k: jax.device_put(v, sharding) for k, v in stack(rows).items()}

    cases = {
        "mixed-domain (round robin over 3 domains)": [i % len(DOMAINS) for i in range(n)],
        "single-domain (all devices domain 2: gel_a+ft_c)": [2] * n,
        "single-domain (all devices domain 0: gel_a)": [0] * n,
    }
    print(
        f"devices={n} mesh={dict(mesh.shape)} width={args.width} local_batch={args.local_batch} backend={jax.default_backend()}"
    )
    runs = {}
    for name, domains in cases.items():
        spec, state = _init.create_state(model.create, cfg, mesh)
        batch = batch_for(domains)
        step = _domain_step.jit_train_step(spec, mesh, state, batch)
        t0 = time.perf_counter()
        state, m = step(state, batch)
        jax.block_until_ready(m["loss"])
        runs[name] = [step, state, batch, time.perf_counter() - t0, []]
    for _ in range(args.steps):  # interleaved, so load drift on a shared host hits every case alike
        for run in runs.values():
            step, state, batch, _, times = run
            t0 = time.perf_counter()
            state, m = step(state, batch)
            jax.block_until_ready(m["loss"])
            times.append((time.perf_counter() - t0) * 1e3)
            run[1] = state
    timings = {}
    for name, (_, _, _, compile_s, times) in runs.items():
        timings[name] = float(np.median(times))
        print(
            f"{name:52s} median {np.median(times):8.2f} ms  p90 {np.percentile(times, 90):8.2f} ms  (first call {compile_s:.1f} s)"
        )
    mixed = next(iter(timings.values()))
    for name, value in list(timings.items())[1:]:
        print(f"mixed / {name.split(' (')[0]} {name.split(' (')[1][:-1]!r} = {mixed / value:.3f}")


if __name__ == "__main__":
    main()
