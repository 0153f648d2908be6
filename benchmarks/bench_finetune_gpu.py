"""Memory and speed of the three fine-tuning setups of the released FTP-1 on one GPU (issue 18, docs/training.md).

    python benchmarks/bench_finetune_gpu.py [--setups full,lora,lora_frozen_siglip] [--batches 16,32]
        [--iters 10] [--attention cudnn] [--remat nothing_saveable] [--mu-dtype float32] [--out FILE.jsonl] [--tiny]

Setups (all from ``configs/train/ftp1_finetune_lora.toml``, random weights, the trainer's own step):

- ``full``: no adapters, every parameter trains (float32 master weights, AdamW moments for all);
- ``lora``: LoRA (rank 16) on the VLM, tactile and action experts, the config's trainable patterns plus SigLIP
  (``^img/``); the other base weights frozen in bfloat16;
- ``lora_frozen_siglip``: the config as it is (SigLIP frozen too).

Each (setup, per-GPU batch) runs in its own process, so ``peak_bytes_in_use`` is that run's own peak (it includes the
jitted initialisation before the first step; ``xla_step_gib`` is the step alone); a run that fails (out of memory)
is reported with its error. The batch is bench_train_gpu.py's: 2 cameras 224×224, a prompt at
max_token_len, a GelSight-Mini-like sensor with 2 pads of 224×224×3 and a 6-axis F/T, horizon 32. Prints one JSON
line per run, then a markdown table (setup, batch, trainable parameters, peak GiB, samples/s, step ms).
``--tiny`` uses the toy geometry so the script runs on a CPU (no device peak there: see ``xla_step_gib``, XLA's
estimate of the step's arguments + temporaries, and ``state_gib``, the train state's bytes).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import subprocess
import sys

SETUPS = ("full", "lora", "lora_frozen_siglip")
HERE = pathlib.Path(__file__).resolve().parent


def setup_config(
    setup: str, *, tiny: bool, attention: str, remat: str, mu_dtype: str, batch: int, devices: int
):
    """The TrainConfig of one setup (ftp1_finetune_lora with the setup's changes) at per-device `batch`."""
    from ftp1_jax.embodiment.schema import TactileSensor
    from ftp1_jax.models.config import get_model_config
    from ftp1_jax.training.config import get_config

    if setup not in SETUPS:
        raise SystemExit(f"unknown setup {setup!r}; expected one of {SETUPS}")
    cfg = get_config("ftp1_finetune_lora")
    size = 16 if tiny else 224
    sensors = (
        TactileSensor("GelSightMini", "image", (size, size, 3)),
        TactileSensor("WristFT6", "state", (6,)),
    )
    model = (get_model_config("ftp1_debug").replace(lora=cfg.model.lora) if tiny else cfg.model).replace(
        tactile_sensors=sensors,
        image_keys=("camera_ego_rgb_0", "right_wrist_camera_rgb_0"),
        attention_impl="xla" if tiny and attention == "cudnn" else attention,
        remat_policy=remat,
        dtype="float32" if tiny else "bfloat16",
        tactile_shared_trunk=True,
    )
    init = cfg.init
    if setup == "full":
        model = model.without_lora()
        init = dataclasses.replace(init, trainable=())
    elif setup == "lora":
        init = dataclasses.replace(init, trainable=(*init.trainable, "^img/"))
    return dataclasses.replace(
        cfg,
        model=model,
        init=init,
        batch_size=batch * devices,
        optimizer=dataclasses.replace(cfg.optimizer, mu_dtype=mu_dtype),
        sharding=dataclasses.replace(cfg.sharding, fsdp=devices, compute_dtype=model.dtype),
    )


def run_one(args: argparse.Namespace) -> dict:
    """One setup at one per-device batch in this process; returns the measurements."""
    import jax
    import numpy as np

    from ftp1_jax.models import lora
    from ftp1_jax.testing.fakes import fake_batch
    from ftp1_jax.testing.timing import time_train_steps
    from ftp1_jax.training import state as train_state

    n = jax.device_count()
    cfg = setup_config(
        args.one,
        tiny=args.tiny,
        attention=args.attention,
        remat=args.remat,
        mu_dtype=args.mu_dtype,
        batch=args.batch,
        devices=n,
    )
    timing = time_train_steps(cfg, fake_batch(cfg.model, args.batch * n, mask_fraction=0.3), iters=args.iters)
    init_s, compile_s, metrics = timing.init_s, timing.compile_s, timing.metrics
    trainable, frozen = train_state.split_trainable(timing.state.params, timing.spec.trainable)
    n_train, n_frozen = lora.count_params(trainable), lora.count_params(frozen)
    state_bytes = sum(x.nbytes for x in jax.tree.leaves(timing.state))
    mem = timing.compiled.memory_analysis()
    xla_bytes = (
        None
        if mem is None
        else mem.argument_size_in_bytes
        + mem.output_size_in_bytes
        + mem.temp_size_in_bytes
        - mem.alias_size_in_bytes
    )
    ms = timing.median_ms
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    gib = 2**30
    return {
        "setup": args.one,
        "device": jax.devices()[0].device_kind,
        "devices": n,
        "per_device_batch": args.batch,
        "attention": cfg.model.attention_impl,
        "remat": args.remat,
        "mu_dtype": args.mu_dtype,
        "frozen_dtype": cfg.sharding.frozen_dtype,
        "lora_experts": list(cfg.model.lora.experts),
        "trainable_params": n_train,
        "frozen_params": n_frozen,
        "init_s": round(init_s, 1),
        "compile_s": round(compile_s, 1),
        "median_ms": round(ms, 1),
        "samples_per_s": round(args.batch * n / (ms / 1e3), 2),
        "peak_memory_bytes": peak,
        "peak_memory_gib": round(peak / gib, 2) if peak else None,
        "xla_step_gib": round(xla_bytes / gib, 3) if xla_bytes is not None else None,
        "state_gib": round(state_bytes / gib, 3),
        "loss": float(np.asarray(metrics["loss"])),
    }


def table(rows: list[dict]) -> str:
    """Markdown table of the runs (failed runs show their error)."""
    lines = [
        "| setup | per-GPU batch | trainable params | peak memory (GiB) | samples/s | step (ms) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['setup']} | {r['per_device_batch']} | | failed: {r['error']} | | |")
            continue
        peak = r["peak_memory_gib"] if r["peak_memory_gib"] is not None else f"n/a (XLA {r['xla_step_gib']})"
        lines.append(
            f"| {r['setup']} | {r['per_device_batch']} | {r['trainable_params'] / 1e6:.1f}M | {peak} | "
            f"{r['samples_per_s']} | {r['median_ms']} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--setups", default=",".join(SETUPS))
    parser.add_argument("--batches", default="16,32", help="per-GPU batch sizes")
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--attention", default="cudnn", choices=["einsum", "xla", "cudnn"])
    parser.add_argument("--remat", default="nothing_saveable")
    parser.add_argument("--mu-dtype", default="float32", choices=["float32", "bfloat16"])
    parser.add_argument("--tiny", action="store_true", help="toy geometry (runs on a CPU)")
    parser.add_argument("--out", type=pathlib.Path, help="also append the JSON lines to this file")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one setup in this process
    parser.add_argument("--batch", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(run_one(args)), flush=True)
        return
    setups = [s for s in args.setups.split(",") if s]
    unknown = [s for s in setups if s not in SETUPS]
    if unknown:
        raise SystemExit(f"unknown setup(s) {unknown}; expected some of {SETUPS}")
    common = ["--iters", str(args.iters), "--attention", args.attention, "--remat", args.remat]
    common += ["--mu-dtype", args.mu_dtype] + (["--tiny"] if args.tiny else [])
    rows = []
    for setup in setups:
        for batch in (int(b) for b in args.batches.split(",") if b):
            cmd = [
                sys.executable,
                str(pathlib.Path(__file__).resolve()),
                "--one",
                setup,
                "--batch",
                str(batch),
            ]
            done = subprocess.run(cmd + common, capture_output=True, text=True)
            lines = [ln for ln in done.stdout.splitlines() if ln.startswith("{")]
            if done.returncode == 0 and lines:
                row = json.loads(lines[-1])
            else:
                tail = (done.stderr or done.stdout).strip().splitlines()
                reason = next(
                    (ln for ln in reversed(tail) if "RESOURCE_EXHAUSTED" in ln or "Error" in ln), ""
                )
                row = {
                    "setup": setup,
                    "per_device_batch": batch,
                    "error": (reason or f"exit {done.returncode}")[:200],
                }
            print(json.dumps(row), flush=True)
            if args.out:
                with args.out.open("a") as f:
                    f.write(json.dumps(row) + "\n")
            rows.append(row)
    print()
    print(table(rows))


if __name__ == "__main__":
    main()
