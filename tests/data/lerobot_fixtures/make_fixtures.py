#!/usr/bin/env python
"""Write the LeRobot fixtures with the real ``lerobot`` package, and lerobot's own decoding of them.

Run in a private environment that has lerobot (never needed by CI or the tests):

    # v3.0 (lerobot 0.4.4: the newest release for CPython 3.11; writes codebase version v3.0)
    python -m venv /tmp/lr3 && /tmp/lr3/bin/pip install lerobot==0.4.4
    /tmp/lr3/bin/python tests/data/lerobot_fixtures/make_fixtures.py v30_video_av1 v30_images
    # v2.1 (lerobot 0.3.3: the last release that writes codebase version v2.1; 0.4.0 moved to v3.0)
    python -m venv /tmp/lr21 && /tmp/lr21/bin/pip install lerobot==0.3.3
    /tmp/lr21/bin/python tests/data/lerobot_fixtures/make_fixtures.py v21_video_h264

lerobot decodes videos with torchcodec, which needs the system's FFmpeg libraries (here Debian's 5.1:
``apt-get install libavcodec-dev libavformat-dev libavutil-dev libswscale-dev libavdevice-dev libavfilter-dev``).
Each ``<name>/`` gets ``dataset/`` (the LeRobot dataset as lerobot wrote it) and ``reference.npz``: every frame
by global index as ``lerobot.datasets.lerobot_dataset.LeRobotDataset.__getitem__`` returns it (videos and images
turned back from float CHW in [0, 1] to uint8 HWC with ``round(x * 255)``), under each feature's LeRobot name,
plus ``episode_index``, ``frame_index``, ``index`` and ``task``; ``reference.json`` records the lerobot version,
the codec and the video backend that decoded it. Content: 3 episodes (9, 12, 7 frames) at 10 fps; two 32 x 48
cameras (moving gradients), an 8-D state (7 joints + gripper), an 8-D action, a (2, 4, 4, 3) XelaUSkin tactile
array; two tasks.
"""

from __future__ import annotations

import json
import pathlib
import shutil
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
LENGTHS = (9, 12, 7)
TASKS = ("pick up the red cube", "place the cube in the bowl", "pick up the red cube")
H, W = 32, 48
FPS = 10


def features(image_dtype: str) -> dict:
    cam = {"dtype": image_dtype, "shape": (H, W, 3), "names": ["height", "width", "channels"]}
    return {
        "observation.images.top": dict(cam),
        "observation.images.wrist": dict(cam),
        "observation.state": {
            "dtype": "float32",
            "shape": (8,),
            "names": [f"j{i}" for i in range(7)] + ["grip"],
        },
        "action": {"dtype": "float32", "shape": (8,), "names": [f"j{i}" for i in range(7)] + ["grip"]},
        "observation.tactile": {"dtype": "float32", "shape": (2, 4, 4, 3), "names": None},
    }


def frame(episode: int, k: int, rng: np.random.Generator) -> dict:
    y, x = np.mgrid[0:H, 0:W]
    top = np.stack(
        [(x * 5 + k * 7 + episode * 30) % 256, (y * 7 + k * 3) % 256, (x + y + 40 * episode) % 256], -1
    )
    wrist = np.stack([(y * 6 + k * 9) % 256, (x * 4 + episode * 50) % 256, ((x - y) * 3 + k * 5) % 256], -1)
    t = k / 10.0
    state = np.concatenate([np.sin(t + np.arange(7) * 0.3 + episode), [0.02 + 0.01 * np.cos(t)]])
    action = state + rng.normal(0, 0.01, 8)
    return {
        "observation.images.top": top.astype(np.uint8),
        "observation.images.wrist": wrist.astype(np.uint8),
        "observation.state": state.astype(np.float32),
        "action": action.astype(np.float32),
        "observation.tactile": rng.normal(0, 1, (2, 4, 4, 3)).astype(np.float32),
    }


def write(name: str) -> None:
    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = HERE / name
    if out.exists():
        shutil.rmtree(out)
    root = out / "dataset"
    images = name.endswith("images")
    vcodec = "h264" if "h264" in name else "libsvtav1"
    kwargs = {} if images else {"vcodec": vcodec}
    try:
        ds = LeRobotDataset.create(
            repo_id=f"ftp1_jax/{name}",
            fps=FPS,
            features=features("image" if images else "video"),
            root=root,
            robot_type="arm7_gripper",
            use_videos=not images,
            **kwargs,
        )
    except TypeError:  # lerobot 0.3.3's create() has no vcodec; its encoder takes it per call
        ds = LeRobotDataset.create(
            repo_id=f"ftp1_jax/{name}",
            fps=FPS,
            features=features("image" if images else "video"),
            root=root,
            robot_type="arm7_gripper",
            use_videos=not images,
        )
        import lerobot.datasets.video_utils as vu

        original = vu.encode_video_frames

        def encode(*a, **kw):
            kw["vcodec"] = vcodec
            return original(*a, **kw)

        vu.encode_video_frames = encode
        import lerobot.datasets.lerobot_dataset as ld

        ld.encode_video_frames = encode
    rng = np.random.default_rng(0)
    for e, (n, task) in enumerate(zip(LENGTHS, TASKS)):
        for k in range(n):
            try:
                ds.add_frame({**frame(e, k, rng), "task": task})
            except TypeError:  # lerobot 0.3.3: add_frame(frame, task)
                ds.add_frame(frame(e, k, rng), task)
        ds.save_episode()
    if hasattr(ds, "finalize"):
        ds.finalize()
    for tmp in root.glob("images"):
        shutil.rmtree(tmp)

    back = LeRobotDataset(f"ftp1_jax/{name}", root=root)
    ref: dict[str, list] = {}
    for i in range(len(back)):
        item = back[i]
        for key, value in item.items():
            if key == "task":
                ref.setdefault(key, []).append(value)
                continue
            if not hasattr(value, "numpy"):
                continue
            arr = value.numpy()
            if key in back.meta.camera_keys:
                arr = np.round(np.transpose(arr, (1, 2, 0)) * 255.0).astype(np.uint8)
            ref.setdefault(key, []).append(arr)
    arrays = {k: np.stack(v) if k != "task" else np.array(v, dtype=str) for k, v in ref.items()}
    np.savez_compressed(out / "reference.npz", **arrays)
    info = json.loads((root / "meta" / "info.json").read_text())
    (out / "reference.json").write_text(
        json.dumps(
            {
                "lerobot": lerobot.__version__,
                "codebase_version": info["codebase_version"],
                "video_backend": getattr(back, "video_backend", None) if not images else None,
                "codec": None
                if images
                else info["features"]["observation.images.top"]["info"]["video.codec"],
                "frames": len(back),
            },
            indent=2,
        )
        + "\n"
    )
    print(f"{name}: {len(back)} frames, keys {sorted(arrays)}")


if __name__ == "__main__":
    for n in sys.argv[1:]:
        write(n)
