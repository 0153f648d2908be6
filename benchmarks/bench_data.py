"""Data-loader throughput on one CPU core for a released-style sample, against raw chunk decode.

    python benchmarks/bench_data.py [--episodes 4 --length 120 --samples 200 --rounds 5 --keep DIR]

Sample: two 224x224 cameras stored with FTP-1's JPEG XL compressor (one frame per chunk), one GelSightMini
group of two 224x224x3 pads and an ATI-Mini45 F/T group (Blosc zstd, as FTP-1's parsers write tactile),
right arm + gripper, horizon 32. The process is pinned to one core. Reported, for both loader modes:

- raw decode: per sample, decoding (numcodecs, no cache, bytes already in memory) every chunk that sample
  touches;
- loader: ``DomainSource[i]`` (file read + decode + 120-D state/actions + masks + tactile resize +
  normalisation) on the same random indices, with image tactile normalised to float32 on the CPU
  (``host``) or left uint8 for the accelerator (``tactile_images_on_device``, the trainer's default);
- overhead = loader / raw - 1, and samples/s = 1 / loader time.

Raw decode and both modes run interleaved sample by sample (so load from other processes hits all three
alike), in ``--rounds`` rounds of ``--samples`` fresh random indices each. ``ms_per_sample`` is the median
over rounds of each round's mean (the figure samples/s and overhead use); ``per_sample_median_ms`` is the
median over all samples. Also: one random frame of the (blosc) tactile array read by our chunk reader,
zarr-python and tensorstore (tensorstore cannot open the JPEG XL camera arrays at all).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import tempfile
import time

import numpy as np


def _pin_one_core() -> None:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--length", type=int, default=120)
    parser.add_argument("--samples", type=int, default=200, help="random samples per round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument(
        "--keep", type=pathlib.Path, default=None, help="reuse/keep the generated dataset here"
    )
    args = parser.parse_args()
    _pin_one_core()

    from ftp1_jax.data.codecs import get_codec
    from ftp1_jax.data.config import DomainConfig
    from ftp1_jax.data.generate import write_synthetic_dataset
    from ftp1_jax.data.norm_stats import StatsAccumulator
    from ftp1_jax.data.sample import SampleSpec
    from ftp1_jax.data.source import DomainSource

    root = args.keep or pathlib.Path(tempfile.mkdtemp()) / "bench"
    store = root / "Bench" / "data.zarr"
    if not store.exists():
        t0 = time.perf_counter()
        write_synthetic_dataset(
            store,
            num_episodes=args.episodes,
            episode_lengths=[args.length] * args.episodes,
            seed=0,
            image_codec="jpegxl",
            cameras=("camera_main_rgb", "right_wrist_camera_rgb"),
            camera_size=(224, 224),
            arms=("right",),
            hand="gripper",
            tactile_image_size=(224, 224),
            sensors=[
                {"sensor": "GelSightMini", "group": "gripper", "areas": [0, 1]},
                {"sensor": "ATI-Mini45", "group": "wristft", "areas": [15]},
            ],
        )
        print(f"wrote {store} in {time.perf_counter() - t0:.1f} s")
    spec = SampleSpec(action_horizon=32)
    dom = DomainConfig("Bench", str(store.parent))
    stats_src = DomainSource(dom, spec, None, load_images=False)
    acc = StatsAccumulator()
    for i in range(0, len(stats_src), 10):
        acc.add(stats_src.raw(i))
    from ftp1_jax.data.normalize import NormStats

    stats = [acc.finalize(), NormStats.empty()]
    src = DomainSource(dom, spec, stats)
    src_dev = DomainSource(dom, spec, stats, tactile_images_on_device=True)
    rng = np.random.default_rng(0)

    # Raw decode of the chunks each sample touches.
    reader = src.readers[0]
    metas = {k: reader._array(k) for k in reader.keys}

    def chunks_of(i: int) -> list[tuple[str, int]]:
        _, e, s = src.locate(int(i))
        start, end = reader.episode_bounds(e)
        t = start + s
        last = min(end, t + 32) - 1
        out = []
        for k, a in metas.items():
            c = a.chunks[0]
            lo, hi = (
                (t, t)
                if (k.endswith("_rgb") or "tactile_data" in k)
                else (max(start, t - 5), min(end - 1, last + 5))
            )
            out += [(k, j) for j in range(lo // c, hi // c + 1)]
        return out

    src[0]
    src_dev[0]
    rounds = []  # (rounds, 3, samples): raw decode, loader host, loader device
    for _ in range(args.rounds):
        idx = rng.integers(0, len(src), size=args.samples)
        blobs = [
            [(metas[k].chunk_file(j).read_bytes(), metas[k].compressor_config) for k, j in chunks_of(i)]
            for i in idx
        ]
        times = np.zeros((3, len(idx)))
        for n, i in enumerate(idx):
            t0 = time.perf_counter()
            for raw, cfg in blobs[n]:
                get_codec(cfg).decode(raw)
            t1 = time.perf_counter()
            src[int(i)]
            t2 = time.perf_counter()
            src_dev[int(i)]
            t3 = time.perf_counter()
            times[:, n] = (t1 - t0, t2 - t1, t3 - t2)
        rounds.append(times)
    all_t = np.stack(rounds)
    per_round = all_t.mean(axis=2)  # (rounds, 3)
    med_round = np.median(per_round, axis=0)
    med_sample = np.median(all_t.transpose(1, 0, 2).reshape(3, -1), axis=1)
    raw_s = float(med_round[0])

    def mode(col: int) -> dict:
        over = per_round[:, col] / per_round[:, 0] - 1.0
        return {
            "raw_decode_ms_per_sample": raw_s * 1e3,
            "loader_ms_per_sample": float(med_round[col]) * 1e3,
            "overhead_pct": (float(med_round[col]) / raw_s - 1.0) * 100.0,
            "overhead_pct_per_round": [round(float(x) * 100.0, 1) for x in over],
            "samples_per_s_one_core": 1.0 / float(med_round[col]),
            "per_sample_median_ms": {
                "raw_decode": float(med_sample[0]) * 1e3,
                "loader": float(med_sample[col]) * 1e3,
            },
            "goal_overhead_le_25pct": bool(float(med_round[col]) / raw_s - 1.0 <= 0.25),
            "goal_ge_50_samples_per_s": bool(1.0 / float(med_round[col]) >= 50.0),
        }

    # Backends for the blosc tactile array (random single frames).
    import zarr

    key = "right_tactile_data_gripper"
    frames = rng.integers(0, reader.num_frames, size=50)
    fresh = type(reader)(store, cache_chunks=0)
    t0 = time.perf_counter()
    for f in frames:
        fresh.read_range(key, int(f), int(f) + 1)
    ours_ms = (time.perf_counter() - t0) / len(frames) * 1e3
    g = zarr.open_group(str(store), mode="r", zarr_format=2)
    t0 = time.perf_counter()
    for f in frames:
        g["data"][key][int(f)]
    zarr_ms = (time.perf_counter() - t0) / len(frames) * 1e3
    try:
        import tensorstore as ts

        arr = ts.open(
            {
                "driver": "zarr",
                "kvstore": {"driver": "file", "path": str(store / "data" / key)},
                "context": {"cache_pool": {"total_bytes_limit": 0}},
            }
        ).result()
        t0 = time.perf_counter()
        for f in frames:
            arr[int(f)].read().result()
        ts_ms = (time.perf_counter() - t0) / len(frames) * 1e3
        try:
            ts.open(
                {
                    "driver": "zarr",
                    "kvstore": {"driver": "file", "path": str(store / "data" / "camera_main_rgb")},
                }
            ).result()
            ts_jxl = "opens"
        except Exception as err:
            ts_jxl = f"fails: {type(err).__name__}"
    except ImportError:
        ts_ms, ts_jxl = float("nan"), "tensorstore not installed"

    result = {
        "samples": int(all_t.shape[2]),
        "rounds": int(all_t.shape[0]),
        "load_average_1_5_15_min": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "host_float32_tactile": mode(1),
        "tactile_images_on_device": mode(2),
        "tactile_frame_read_ms": {"ours": ours_ms, "zarr_python": zarr_ms, "tensorstore": ts_ms},
        "tensorstore_on_jpegxl_camera": ts_jxl,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
