"""One full-finetune train step of the full-size FTP-1 on one GPU: the trainer's own step (shard_map domain step,
AdamW with untouched-parameter skipping, bf16 compute copy of float32 master weights).

    python benchmarks/bench_train_gpu.py [--config ftp1_pretrain_small] [--batch 16] [--attention cudnn|einsum|xla]
        [--remat-policy nothing_saveable|dots_with_no_batch_dims_saveable|dots_saveable|everything_saveable]
        [--mu-dtype float32|bfloat16] [--iters 20] [--warmup 3] [--tiny]

Configuration (issue 8): released FTP-1 size (gemma_small tactile expert), random weights, per-GPU batch 16 of
2 cameras 224×224, a prompt at max_token_len, a 120-D state, a GelSight-Mini-like sensor with 2 pads of 224×224×3 in
areas 0 and 1 and a 6-axis F/T in area 15, horizon 32. Prints compile time, median / p90 step time, samples/s, peak
device memory, MFU (model FLOPs = 3 x the forward FLOPs of ``tools/flops.py`` per sample, as a fraction of the
989 TFLOP/s dense bf16 peak) and the hardware fraction (``analytic_fraction_of_bf16_peak``: 4 x forward with the
full recompute of ``nothing_saveable``, 3 x otherwise); XLA's ``xla_flops_per_step`` counts scanned layers once
and undercounts. ``--remat-policy`` is ``ModelConfig.remat_policy`` (the names of ``models/layer_stack.py``
``REMAT_POLICIES``, each a ``jax.checkpoint_policies`` policy); ``--attention`` is ``ModelConfig.attention_impl``.
``--tiny`` uses the toy geometry so the script runs on a CPU (``cudnn`` becomes ``xla`` there).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import numpy as np
from jax.sharding import NamedSharding

from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.layer_stack import REMAT_POLICIES
from ftp1_jax.tools.bench import BF16_DENSE_PEAK_TFLOPS
from ftp1_jax.tools.bench import latency_stats
from ftp1_jax.tools.bench import mfu
from ftp1_jax.tools.bench import peak_memory_gib
from ftp1_jax.tools.flops import model_flops
from ftp1_jax.tools.flops import train_step_flops
from ftp1_jax.training import domain_step
from ftp1_jax.training import init as train_init
from ftp1_jax.training import sharding
from ftp1_jax.training.config import get_config


def make_batch(model_cfg, rows: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A trainer batch (docs/data.md, the trainer's form) with random contents."""
    rng = np.random.default_rng(seed)
    s = model_cfg.image_size
    b = {
        "state": rng.standard_normal((rows, 1, 120)).astype(np.float32),
        "actions": rng.standard_normal((rows, model_cfg.action_horizon, 120)).astype(np.float32),
        "action_mask": (rng.uniform(size=(rows, model_cfg.action_horizon, 120)) < 0.3).astype(np.float32),
        "tokenized_prompt": rng.integers(3, 1000, (rows, model_cfg.token_len)).astype(np.int32),
        "tokenized_prompt_mask": np.ones((rows, model_cfg.token_len), bool),
        "domain_id": np.zeros(rows, np.int32),
    }
    for cam in model_cfg.image_keys:
        b[f"images/{cam}"] = rng.integers(0, 256, (rows, s, s, 3), dtype=np.uint8)
        b[f"image_masks/{cam}"] = np.ones(rows, bool)
    img, ft = model_cfg.tactile_sensors
    b[f"tactile/{img.key}"] = rng.standard_normal((rows, 1, 2, *img.shape)).astype(np.float32)
    b[f"tactile_area/{img.key}"] = np.tile(np.array([[0, 1]], np.int32), (rows, 1))
    b[f"tactile_present/{img.key}"] = np.ones(rows, bool)
    b[f"tactile/{ft.key}"] = rng.standard_normal((rows, 1, 1, 6)).astype(np.float32)
    b[f"tactile_area/{ft.key}"] = np.full((rows, 1), 15, np.int32)
    b[f"tactile_present/{ft.key}"] = np.ones(rows, bool)
    return b


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--config", default="ftp1_pretrain_small")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--attention", default="cudnn", choices=["einsum", "xla", "cudnn"])
    parser.add_argument(
        "--remat-policy",
        "--remat",
        dest="remat",
        default="nothing_saveable",
        choices=sorted(REMAT_POLICIES),
        help="ModelConfig.remat_policy of the scanned layers",
    )
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--mu-dtype", default="float32", choices=["float32", "bfloat16"])
    parser.add_argument("--tiny", action="store_true")
    args = parser.parse_args(argv)

    cfg = get_config(args.config)
    size = 16 if args.tiny else 224
    sensors = (
        TactileSensor("GelSightMini", "image", (size, size, 3)),
        TactileSensor("WristFT6", "state", (6,)),
    )
    base_model = get_model_config("ftp1_debug") if args.tiny else cfg.model
    model_cfg = base_model.replace(
        tactile_sensors=sensors,
        image_keys=("camera_ego_rgb_0", "right_wrist_camera_rgb_0"),
        attention_impl="xla" if args.tiny and args.attention == "cudnn" else args.attention,
        remat_policy=args.remat,
        dtype="float32" if args.tiny else "bfloat16",
    )
    n = jax.device_count()
    cfg = dataclasses.replace(
        cfg,
        model=model_cfg,
        batch_size=args.batch * n,
        optimizer=dataclasses.replace(cfg.optimizer, mu_dtype=args.mu_dtype),
        sharding=dataclasses.replace(cfg.sharding, fsdp=n, compute_dtype=model_cfg.dtype),
    )
    mesh = sharding.make_mesh(cfg.sharding)
    t0 = time.perf_counter()
    spec, state = train_init.create_state(model_cfg.create, cfg, mesh)
    jax.block_until_ready(state)
    init_s = time.perf_counter() - t0
    host = make_batch(model_cfg, args.batch * n)
    batch_sh = NamedSharding(mesh, sharding.batch_spec())
    batch = {k: jax.make_array_from_process_local_data(batch_sh, v) for k, v in host.items()}
    step = domain_step.jit_train_step(spec, mesh, state, batch)
    t0 = time.perf_counter()
    compiled = step.lower(state, batch).compile()
    compile_s = time.perf_counter() - t0
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
    for _ in range(args.warmup):
        state, metrics = compiled(state, batch)
    jax.block_until_ready(metrics)
    times = []
    for _ in range(args.iters):
        t = time.perf_counter()
        state, metrics = compiled(state, batch)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t)
    stats = latency_stats(times)
    med_s = stats["median_ms"] / 1e3
    rows = args.batch * n
    hardware = train_step_flops(model_cfg, batch=rows, image_pads=2, remat=args.remat == "nothing_saveable")
    c = model_flops(model_cfg, batch=1, image_pads=2)
    model_per_sample = 3.0 * (c.prefix + c.tactile + c.suffix_step)  # forward + backward, no recompute
    peak = peak_memory_gib()
    print(
        json.dumps(
            {
                "device": jax.devices()[0].device_kind,
                "devices": n,
                "config": args.config,
                "per_device_batch": args.batch,
                "attention": model_cfg.attention_impl,
                "remat": args.remat,
                "mu_dtype": args.mu_dtype,
                "init_s": round(init_s, 1),
                "compile_s": round(compile_s, 1),
                "median_ms": round(stats["median_ms"], 2),
                "p90_ms": round(stats["p90_ms"], 2),
                "samples_per_s": round(rows / med_s, 2),
                "samples_per_s_per_device": round(args.batch / med_s, 2),
                "peak_memory_gib": None if peak is None else round(peak, 2),
                "loss": float(np.asarray(metrics["loss"])),
                "model_flops_per_sample": model_per_sample,
                "mfu": mfu(model_per_sample * rows / n, med_s),
                "analytic_flops_per_step": hardware,
                "analytic_fraction_of_bf16_peak": mfu(hardware / n, med_s),
                "peak_tflops": BF16_DENSE_PEAK_TFLOPS,
                "xla_flops_per_step": flops,
                "fraction_of_bf16_peak": mfu(flops, med_s) if flops == flops else None,
            }
        )
    )


if __name__ == "__main__":
    main()
