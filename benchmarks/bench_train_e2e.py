"""The real trainer end to end (``training.train.main``: zarr data, the Grain pipeline, the jitted train step) on
FTP-1-contract data of the GPU benchmark's shapes, beside the step alone and the loader alone.

    python benchmarks/bench_train_e2e.py [--config ftp1_pretrain_small] [--batch 16] [--read-threads 8]
        [--prefetch 4] [--warmup-steps 3] [--steps 20] [--replay-steps 10] [--loader-batches 10]
        [--episodes 4] [--episode-length 200] [--image-codec jpegxl|jpeg2k|none] [--data-dir DIR]
        [--attention cudnn|einsum|xla] [--remat-policy NAME] [--mu-dtype float32|bfloat16] [--tokenizer PATH]
        [--tiny]

Data (written once per shape into ``--data-dir``, default a folder under the system temp dir, with
``data/generate.py``): one domain of ``--episodes`` episodes, two 224×224 cameras (``camera_ego_rgb``,
``right_wrist_camera_rgb``, stored with ``--image-codec``; FTP-1 writes JPEG XL), a GelSight Mini with 2 pads of
224×224×3 in areas 0 and 1, an ATI Mini45 F/T in area 15, a 120-D unified state/action, horizon 32; an FTP-1
dataset-config JSON pointing at it and norm stats computed from it. The model: ``--config``'s, with these
cameras and sensors (``--tiny``: the toy ``ftp1_toy`` model, a few short episodes, on CPU).

The run is ``train.main(config)`` with a data factory that wraps the real iterator
(``data.loader.make_train_iterator`` + the prompt tokenizer) and times it:

1. loader alone: ``--loader-batches`` batches pulled before training starts (wall, process CPU time);
2. end to end: ``--warmup-steps`` steps (the first compiles), then ``--steps`` timed steps on fresh batches;
3. step only: ``--replay-steps`` more steps on the last batch again (no loading; the same compiled step, the same
   host-to-device copy and loop), then the iterator stops the run (no final checkpoint is written).

A step's time is the wall time between two ``next()`` calls of the trainer; the loop settles step k's metrics
while step k + 1 runs, so in steady state it is the slower of the device step and the host work. Loader cores:
process CPU seconds per step of phase 2 minus phase 3 (what loading added), divided by the step time; and the
loader-alone CPU seconds per sample times the step-only rate (the cores a loader needs to keep up with the step).
The prompt tokenizer is ``--tokenizer`` (PaliGemma's sentencepiece model), else the byte tokenizer at the model's
vocabulary (prompts are padded to max_token_len either way, so the device work is the same).
Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import pathlib
import shutil
import sys
import tempfile
import time

import numpy as np

CAMERAS = ("camera_ego_rgb", "right_wrist_camera_rgb")
SENSORS = (
    {"sensor": "GelSightMini", "group": "gripper", "areas": [0, 1]},
    {"sensor": "ATI-Mini45", "group": "wristft", "areas": [15]},
)


FULL_DEFAULTS = dict(
    read_threads=8,
    warmup_steps=3,
    steps=20,
    replay_steps=10,
    loader_batches=10,
    episodes=4,
    episode_length=200,
)
TINY_DEFAULTS = dict(
    read_threads=2, warmup_steps=2, steps=4, replay_steps=4, loader_batches=2, episodes=2, episode_length=40
)


class _RunDone(Exception):
    """Raised by the timing iterator after the last replayed step: stops ``train.main`` without a final save."""


def write_dataset(
    root: pathlib.Path, *, episodes: int, length: int, codec: str, image_size: int
) -> pathlib.Path:
    """The benchmark domain under ``root`` (reused when present): ``root/BenchGripper/data.zarr`` and
    ``root/dataset_config.json``. Returns the dataset-config path."""
    from ftp1_jax.data.generate import write_synthetic_dataset

    store = root / "BenchGripper" / "data.zarr"
    if not (store / "meta" / "episode_ends" / ".zarray").exists():
        tmp = store.with_name("data.zarr.tmp")
        if tmp.exists():
            shutil.rmtree(tmp)
        write_synthetic_dataset(
            tmp,
            num_episodes=episodes,
            episode_lengths=[length] * episodes,
            seed=0,
            image_codec=codec,
            sensors=[dict(s) for s in SENSORS],
            cameras=CAMERAS,
            camera_size=(image_size, image_size),
            arms=("right",),
            hand="gripper",
            tactile_image_size=(image_size, image_size),
        )
        tmp.rename(store)
    config_path = root / "dataset_config.json"
    payload = {"datasets": [{"name": "BenchGripper", "path": str(store.parent)}]}
    tmp_config = config_path.with_name(config_path.name + ".tmp")
    tmp_config.write_text(json.dumps(payload, indent=1))
    tmp_config.replace(config_path)
    return config_path


def build_config(args, dataset_config: pathlib.Path, stats_dir: pathlib.Path, run_dir: pathlib.Path):
    """The TrainConfig of the run: ``--config`` (or ftp1_toy for --tiny) with the benchmark's data and sensors."""
    import jax

    from ftp1_jax.data.config import DataConfig
    from ftp1_jax.data.norm_stats import compute_norm_stats
    from ftp1_jax.embodiment.schema import TactileSensor
    from ftp1_jax.training import config as train_config

    cfg = train_config.get_config("ftp1_toy" if args.tiny else args.config)
    horizon = args.horizon
    model = cfg.model.replace(
        image_keys=tuple(f"{c}_0" for c in CAMERAS),
        tactile_sensors=(
            TactileSensor("GelSightMini", "image", (224, 224, 3)),
            TactileSensor("ATI-Mini45", "state", (6,)),
        ),
        action_horizon=horizon,
        attention_impl="xla" if args.tiny and args.attention == "cudnn" else args.attention,
        remat_policy=args.remat,
        tokenizer_path="",
    )
    data = DataConfig(
        dataset_config=str(dataset_config),
        action_horizon=horizon,
        num_read_threads=args.read_threads,
        prefetch=args.prefetch,
    )
    if not (stats_dir / "share_norm_stats_all_t0_zscore.json").exists():
        compute_norm_stats(data, stats_dir)
    data = dataclasses.replace(data, norm_stats_dir=str(stats_dir))
    total = args.warmup_steps + args.steps + args.replay_steps + 1  # the run never reaches its last step
    never = 10**9
    return dataclasses.replace(
        cfg,
        model=model,
        data=data,
        batch_size=args.batch,
        num_train_steps=total,
        checkpoint_dir=str(run_dir),
        overwrite=True,
        resume=False,
        optimizer=dataclasses.replace(cfg.optimizer, mu_dtype=args.mu_dtype),
        sharding=dataclasses.replace(cfg.sharding, fsdp=jax.device_count(), data=-1),
        schedule=dataclasses.replace(cfg.schedule, warmup_steps=1),
        checkpoint=dataclasses.replace(cfg.checkpoint, save_interval=never, export_params=False),
        logging=dataclasses.replace(
            cfg.logging, log_interval=never, tensorboard=False, progress_bar=False, wandb=False
        ),
        init=train_config.InitConfig(),
    )


class TimingIterator:
    """Wraps the trainer's real iterator: loader-alone timing at construction, then per-``next()`` wall and CPU
    times through the end-to-end and replay phases (see the module docstring); raises ``_RunDone`` at the end."""

    def __init__(self, inner, *, loader_batches: int, warmup: int, steps: int, replay: int):
        self._inner = inner
        self._phases = (warmup, steps, replay)
        self.calls: list[tuple[float, float]] = []  # (wall, process CPU) at each next() entry
        self._last = None
        t0, c0 = time.perf_counter(), time.process_time()
        rows = 0
        for _ in range(loader_batches):
            batch = next(inner)
            rows += int(np.shape(batch["domain_id"])[0])
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        self.loader_alone = {
            "batches": loader_batches,
            "samples": rows,
            "wall_s": wall,
            "cpu_s": cpu,
            "samples_per_s": rows / wall,
            "cpu_s_per_sample": cpu / rows,
            "cores_busy": cpu / wall,
        }

    def __iter__(self):
        return self

    def __next__(self):
        warmup, steps, replay = self._phases
        k = len(self.calls)
        self.calls.append((time.perf_counter(), time.process_time()))
        if k >= warmup + steps + replay:
            raise _RunDone
        if k < warmup + steps:
            self._last = next(self._inner)
        return self._last

    def phase_times(self) -> dict[str, dict[str, float]]:
        """Per-step wall and CPU seconds of the ``e2e`` and ``replay`` phases (step k spans calls k .. k + 1)."""
        warmup, steps, replay = self._phases
        calls = np.asarray(self.calls)
        wall, cpu = np.diff(calls[:, 0]), np.diff(calls[:, 1])
        spans = {"e2e": (warmup, warmup + steps), "replay": (warmup + steps, warmup + steps + replay)}
        return {name: {"wall": wall[a:b], "cpu": cpu[a:b]} for name, (a, b) in spans.items()}

    def get_state(self):
        return self._inner.get_state()

    def set_state(self, state) -> None:
        self._inner.set_state(state)

    def __getattr__(self, name: str):
        return getattr(self._inner, name)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="ftp1_pretrain_small")
    p.add_argument("--batch", type=int, default=None, help="global batch (default 16 per device; --tiny: 2)")
    p.add_argument("--horizon", type=int, default=32)
    # None: the full-size default, or the --tiny one (in TINY_DEFAULTS)
    p.add_argument("--read-threads", type=int, default=None, help="DataConfig.num_read_threads (default 8)")
    p.add_argument("--prefetch", type=int, default=4, help="DataConfig.prefetch (Grain read-ahead buffer)")
    p.add_argument("--warmup-steps", type=int, default=None, help="default 3")
    p.add_argument("--steps", type=int, default=None, help="timed end-to-end steps (default 20)")
    p.add_argument("--replay-steps", type=int, default=None, help="default 10")
    p.add_argument("--loader-batches", type=int, default=None, help="default 10")
    p.add_argument("--episodes", type=int, default=None, help="default 4")
    p.add_argument("--episode-length", type=int, default=None, help="default 200")
    p.add_argument("--image-codec", default="jpegxl", choices=["jpegxl", "jpeg2k", "none"])
    p.add_argument("--data-dir", default=None, help="where the generated data lives (reused)")
    p.add_argument("--run-dir", default=None, help="the run directory (default: a temporary one)")
    p.add_argument("--attention", default="cudnn", choices=["einsum", "xla", "cudnn"])
    p.add_argument("--remat-policy", "--remat", dest="remat", default="nothing_saveable")
    p.add_argument("--mu-dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--tokenizer", default="", help="PaliGemma sentencepiece model (default: byte tokenizer)")
    p.add_argument("--tiny", action="store_true", help="toy model and data on CPU")
    a = p.parse_args(argv)
    for name, value in (TINY_DEFAULTS if a.tiny else FULL_DEFAULTS).items():
        if getattr(a, name) is None:
            setattr(a, name, value)
    if min(a.warmup_steps, a.steps, a.replay_steps, a.loader_batches) < 1:
        p.error("--warmup-steps, --steps, --replay-steps and --loader-batches must be >= 1")
    if a.tiny:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    from ftp1_jax.data.loader import make_train_iterator
    from ftp1_jax.models import batch as model_batch
    from ftp1_jax.models.layer_stack import REMAT_POLICIES
    from ftp1_jax.tools.bench import latency_stats
    from ftp1_jax.training import train as train_lib

    if a.remat not in REMAT_POLICIES:
        p.error(f"--remat-policy must be one of {sorted(REMAT_POLICIES)}, found {a.remat!r}")
    n = jax.device_count()
    a.batch = a.batch or (2 if a.tiny else 16 * n)
    image_size = 224
    key = f"{a.episodes}x{a.episode_length}_{a.image_codec}_{image_size}"
    data_root = pathlib.Path(
        a.data_dir
        or pathlib.Path(tempfile.gettempdir())
        / f"ftp1_jax_bench_e2e_{hashlib.sha1(key.encode()).hexdigest()[:10]}"
    )
    t0 = time.perf_counter()
    dataset_config = write_dataset(
        data_root, episodes=a.episodes, length=a.episode_length, codec=a.image_codec, image_size=image_size
    )
    data_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="ftp1_jax_bench_e2e_run_") as tmp:
        run_dir = pathlib.Path(a.run_dir or tmp)
        config = build_config(a, dataset_config, data_root / "norm_stats", run_dir)
        model_cfg = config.model
        tokenizer = model_batch.make_tokenizer(model_cfg, a.tokenizer or None) or model_batch.ByteTokenizer(
            model_cfg.vocab_size, model_cfg.token_len
        )
        timing: dict[str, TimingIterator] = {}

        def data_factory(layout):
            inner = model_batch.TokenizingIterator(make_train_iterator(config.data, layout), tokenizer)
            timing["it"] = TimingIterator(
                inner,
                loader_batches=a.loader_batches,
                warmup=a.warmup_steps,
                steps=a.steps,
                replay=a.replay_steps,
            )
            return timing["it"]

        t0 = time.perf_counter()
        try:
            train_lib.main(config, data_factory=data_factory)
        except _RunDone:
            pass
        else:
            raise RuntimeError("train.main returned before the timing iterator stopped it")
        run_s = time.perf_counter() - t0
    it = timing["it"]
    phases = it.phase_times()
    e2e, replay = latency_stats(phases["e2e"]["wall"]), latency_stats(phases["replay"]["wall"])
    e2e_sps = a.batch / (e2e["median_ms"] / 1e3)
    step_sps = a.batch / (replay["median_ms"] / 1e3)
    loader_cpu_per_step = float(np.median(phases["e2e"]["cpu"]) - np.median(phases["replay"]["cpu"]))
    first_call = it.calls[0][0]
    compile_s = it.calls[1][0] - first_call  # the first step: trace + compile + run
    res = {
        "device": jax.devices()[0].device_kind,
        "devices": n,
        "config": "ftp1_toy (tiny)" if a.tiny else a.config,
        "global_batch": a.batch,
        "horizon": a.horizon,
        "attention": model_cfg.attention_impl,
        "remat": a.remat,
        "mu_dtype": a.mu_dtype,
        "image_codec": a.image_codec,
        "read_threads": a.read_threads,
        "prefetch": a.prefetch,
        "host_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "data_s": data_s,
        "run_s": run_s,
        "first_step_s": compile_s,
        "e2e": {**e2e, "samples_per_s": e2e_sps, "steps": a.steps},
        "step_only": {**replay, "samples_per_s": step_sps, "steps": a.replay_steps},
        "e2e_over_step_only": e2e_sps / step_sps,
        "loader_alone": it.loader_alone,
        "loader_cpu_s_per_step": loader_cpu_per_step,
        "loader_cores_at_e2e_rate": loader_cpu_per_step / (e2e["median_ms"] / 1e3),
        "loader_cores_for_step_only_rate": it.loader_alone["cpu_s_per_sample"] * step_sps,
    }
    print(
        f"{res['config']} on {res['device']} x{n}, global batch {a.batch}: end to end {e2e_sps:.2f} samples/s "
        f"(step {e2e['median_ms']:.1f} ms, p90 {e2e['p90_ms']:.1f}) vs step only {step_sps:.2f} samples/s "
        f"({replay['median_ms']:.1f} ms); loader alone {it.loader_alone['samples_per_s']:.1f} samples/s on "
        f"{it.loader_alone['cores_busy']:.2f} cores ({a.read_threads} read threads); loader needs "
        f"{res['loader_cores_for_step_only_rate']:.2f} cores to keep up with the step "
        f"({res['host_cores']} host cores); first step {compile_s:.1f} s"
    )
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
