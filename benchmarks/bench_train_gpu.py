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

import jax
import numpy as np

from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.layer_stack import REMAT_POLICIES
from ftp1_jax.testing.fakes import fake_batch
from ftp1_jax.testing.timing import time_train_steps
from ftp1_jax.tools.bench import BF16_DENSE_PEAK_TFLOPS
from ftp1_jax.tools.bench import latency_stats
from ftp1_jax.tools.bench import mfu
from ftp1_jax.tools.bench import peak_memory_gib
from ftp1_jax.tools.flops import model_flops
from ftp1_jax.tools.flops import train_step_flops
from ftp1_jax.training.config import get_config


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
    host = fake_batch(model_cfg, args.batch * n, mask_fraction=0.3)
    timing = time_train_steps(cfg, host, warmup=args.warmup, iters=args.iters, model_factory=model_cfg.create)
    init_s, compile_s, times, metrics = timing.init_s, timing.compile_s, timing.times, timing.metrics
    cost = timing.compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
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
