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

LeRobot (``--part lerobot``, or in ``all``): a LeRobot v3.0 domain written as lerobot writes it (``--episodes``
episodes of ``--length`` frames in one parquet and one mp4 per camera, yuv420p, a keyframe every 2 frames, crf 30),
once with h264 and once with AV1 cameras at 224 x 224; ``DomainSource[i]`` (two decoded frames, the 8-D state
placed in the unified space, a 32-row action chunk from the action feature, the prompt) on random indices, and the
decode of two frames alone.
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
    parser.add_argument(
        "--part",
        choices=("all", "zarr", "lerobot"),
        default="all",
        help="zarr: FTP-1's zarr path; lerobot: a LeRobot v3.0 domain with h264 and AV1 cameras",
    )
    args = parser.parse_args()
    _pin_one_core()
    if args.part == "lerobot":
        print(json.dumps({"lerobot_v3": bench_lerobot(args)}, indent=2))
        return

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
    if args.part == "all":
        result["lerobot_v3"] = bench_lerobot(args)
    print(json.dumps(result, indent=2))


# ------------------------------------------------------------------------------------------------ LeRobot
def write_lerobot_v3(
    root: pathlib.Path, *, vcodec: str, episodes: int, length: int, size: int, fps: int = 30
) -> None:
    """A LeRobot v3.0 dataset as lerobot writes it (one parquet and one mp4 per camera holding every episode; PyAV
    with lerobot's encoder settings: yuv420p, a keyframe every 2 frames, crf 30), with an 8-D state and action."""
    import av
    import pyarrow as pa
    import pyarrow.parquet as pq

    n = episodes * length
    rng = np.random.default_rng(0)
    cams = ("observation.images.top", "observation.images.wrist")
    y, x = np.mgrid[0:size, 0:size]
    for c, cam in enumerate(cams):
        path = root / "videos" / cam / "chunk-000" / "file-000.mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(path), "w") as out:
            stream = out.add_stream(vcodec, fps, options={"g": "2", "crf": "30"})
            stream.pix_fmt, stream.width, stream.height = "yuv420p", size, size
            for k in range(n):
                img = np.stack([(x + 3 * k) % 256, (y * 2 + k + 50 * c) % 256, (x + y + k) % 256], -1)
                disc = (x - (k * 3) % size) ** 2 + (y - size // 2) ** 2 < (size // 8) ** 2
                img[disc] = 255
                for p in stream.encode(av.VideoFrame.from_ndarray(img.astype(np.uint8), format="rgb24")):
                    out.mux(p)
            for p in stream.encode():
                out.mux(p)
    frame = np.tile(np.arange(length), episodes)
    ep = np.repeat(np.arange(episodes), length)
    state = rng.normal(0, 0.5, (n, 8)).astype(np.float32)
    fsl = lambda a: pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1])  # noqa: E731
    data = pa.table(
        {
            "observation.state": fsl(state),
            "action": fsl(state + 0.01),
            "timestamp": pa.array((frame / fps).astype(np.float32)),
            "frame_index": pa.array(frame.astype(np.int64)),
            "episode_index": pa.array(ep.astype(np.int64)),
            "index": pa.array(np.arange(n, dtype=np.int64)),
            "task_index": pa.array(np.zeros(n, np.int64)),
        }
    )
    (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(data, root / "data" / "chunk-000" / "file-000.parquet")
    meta = root / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    rows = {
        "episode_index": list(range(episodes)),
        "tasks": [["pick up the cube"]] * episodes,
        "length": [length] * episodes,
        "data/chunk_index": [0] * episodes,
        "data/file_index": [0] * episodes,
        "dataset_from_index": [e * length for e in range(episodes)],
        "dataset_to_index": [(e + 1) * length for e in range(episodes)],
    }
    for cam in cams:
        rows[f"videos/{cam}/chunk_index"] = [0] * episodes
        rows[f"videos/{cam}/file_index"] = [0] * episodes
        rows[f"videos/{cam}/from_timestamp"] = [e * length / fps for e in range(episodes)]
        rows[f"videos/{cam}/to_timestamp"] = [(e + 1) * length / fps for e in range(episodes)]
    pq.write_table(pa.table(rows), meta / "episodes" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table({"task_index": [0], "task": ["pick up the cube"]}), meta / "tasks.parquet")
    codec = "av1" if "av1" in vcodec else vcodec
    video = {
        "dtype": "video",
        "shape": [size, size, 3],
        "names": ["height", "width", "channels"],
        "info": {"video.codec": codec},
    }
    vec = {"dtype": "float32", "shape": [8], "names": None}
    info = {
        "codebase_version": "v3.0",
        "fps": fps,
        "total_episodes": episodes,
        "total_frames": n,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": {cams[0]: video, cams[1]: dict(video), "observation.state": vec, "action": dict(vec)},
    }
    (meta / "info.json").write_text(json.dumps(info, indent=2))


def bench_lerobot(args: argparse.Namespace) -> dict:
    """samples/s on one core of ``DomainSource[i]`` on a LeRobot v3.0 domain: two 224 px mp4 cameras (h264, AV1),
    state and a 32-row action chunk from the action feature, random indices; and the decode alone."""
    from ftp1_jax.data.config import DomainConfig
    from ftp1_jax.data.sample import SampleSpec
    from ftp1_jax.data.source import DomainSource
    from ftp1_jax.data.video import VideoDecoder

    mapping = {
        "cameras": {
            "camera_main_rgb": "observation.images.top",
            "right_wrist_camera_rgb": "observation.images.wrist",
        },
        "state": {"feature": "observation.state", "robot": "arm7_gripper"},
        "actions": {"feature": "action"},
        "prompt": "task",
    }
    base = args.keep or pathlib.Path(tempfile.mkdtemp())
    out = {}
    for vcodec in ("h264", "libsvtav1"):
        root = base / f"lerobot_{vcodec}"
        if not (root / "meta" / "info.json").exists():
            t0 = time.perf_counter()
            write_lerobot_v3(root, vcodec=vcodec, episodes=args.episodes, length=args.length, size=224)
            print(f"wrote {root} in {time.perf_counter() - t0:.1f} s")
        (root / "ftp1_mapping.json").write_text(json.dumps(mapping))
        dom = DomainConfig("LeRobotBench", str(root), format="lerobot", mapping="ftp1_mapping.json")
        src = DomainSource(dom, SampleSpec(action_horizon=32), None)
        ds = src.readers[0].dataset
        rng = np.random.default_rng(0)
        src[0]
        per_round, decode_round = [], []
        for _ in range(args.rounds):
            idx = rng.integers(0, len(src), size=args.samples)
            t_load = t_dec = 0.0
            for i in idx:
                t0 = time.perf_counter()
                s = src[int(i)]
                t1 = time.perf_counter()
                j = int(rng.integers(0, len(src)))
                for cam in mapping["cameras"].values():
                    ds.read(cam, j, j + 1)
                t2 = time.perf_counter()
                t_load, t_dec = t_load + t1 - t0, t_dec + t2 - t1
            per_round.append(t_load / len(idx))
            decode_round.append(t_dec / len(idx))
        assert s["images/camera_main_rgb_0"].shape == (224, 224, 3) and s["actions"].shape == (32, 120)
        # the pitfall the pool avoids: a fresh decoder (open + seek + decode) per frame
        t0 = time.perf_counter()
        for j in rng.integers(0, len(src), size=50):
            for cam in mapping["cameras"].values():
                path, offset = ds.video_file(ds.episode_of(int(j)), cam)
                dec = VideoDecoder(path)
                dec.frame(offset + float(ds.timestamps(int(j), int(j) + 1)[0]))
                dec.close()
        reopen_ms = (time.perf_counter() - t0) / 50 * 1e3
        ms = float(np.median(per_round)) * 1e3
        out[ds.videos.codec(ds.video_file(0, "observation.images.top")[0])] = {
            "loader_ms_per_sample": ms,
            "loader_ms_per_round": [round(x * 1e3, 2) for x in per_round],
            "decode_two_frames_ms": float(np.median(decode_round)) * 1e3,
            "decode_two_frames_reopening_each_ms": reopen_ms,
            "samples_per_s_one_core": 1e3 / ms,
            "goal_ge_50_samples_per_s": bool(1e3 / ms >= 50.0),
            "videos_opened": ds.videos.opened,
        }
    return out


if __name__ == "__main__":
    main()
