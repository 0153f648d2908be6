"""Data-loader throughput on one CPU core for a released-style sample, against raw chunk decode.

    python benchmarks/bench_data.py [--episodes 4 --length 120 --samples 200 --keep DIR]

Sample: two 224x224 cameras stored with FTP-1's JPEG XL compressor (one frame per chunk), one GelSightMini
group of two 224x224x3 pads and an ATI-Mini45 F/T group (Blosc zstd, as FTP-1's parsers write tactile),
right arm + gripper, horizon 32. The process is pinned to one core. Reported:

- raw decode: per sample, decoding (numcodecs, no cache) every chunk that sample touches;
- loader: ``DomainSource[i]`` (read + 120-D state/actions + masks + tactile resize + normalisation) on the
  same random indices; overhead = loader / raw - 1; also with ``tactile_images_on_device`` (image tactile
  stays uint8 and is normalised on the accelerator by a per-channel affine);
- backend comparison for one random frame of the (blosc) tactile array: our chunk reader, zarr-python,
  tensorstore (tensorstore cannot open the JPEG XL camera arrays at all).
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
    parser.add_argument("--samples", type=int, default=200)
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
    idx = rng.integers(0, len(src), size=args.samples)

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

    blobs = [
        [(metas[k].chunk_file(j).read_bytes(), metas[k].compressor_config) for k, j in chunks_of(i)]
        for i in idx
    ]
    # Interleaved per sample (raw decode, loader, loader with on-device tactile images) so that load from
    # other processes on the machine hits all three alike.
    src[int(idx[0])]
    src_dev[int(idx[0])]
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
    raw_s, load_s, load_dev_s = times.mean(axis=1)
    med = np.median(times, axis=1)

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
        "samples": len(idx),
        "raw_decode_ms_per_sample": raw_s * 1e3,
        "loader_ms_per_sample": load_s * 1e3,
        "loader_samples_per_s_one_core": 1.0 / load_s,
        "raw_decode_samples_per_s_one_core": 1.0 / raw_s,
        "loader_overhead_over_raw_decode_pct": (load_s / raw_s - 1.0) * 100.0,
        "loader_tactile_images_on_device_ms_per_sample": load_dev_s * 1e3,
        "loader_tactile_images_on_device_samples_per_s_one_core": 1.0 / load_dev_s,
        "loader_tactile_images_on_device_overhead_pct": (load_dev_s / raw_s - 1.0) * 100.0,
        "median_ms_raw_loader_loader_on_device": [float(x) * 1e3 for x in med],
        "tactile_frame_read_ms": {"ours": ours_ms, "zarr_python": zarr_ms, "tensorstore": ts_ms},
        "tensorstore_on_jpegxl_camera": ts_jxl,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
