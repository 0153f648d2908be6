"""Write small valid FTP-1 datasets for any mix of registered sensors (tests, the toy config, benchmarks).

Signals are smooth sums of sinusoids (poses, joints, F/T, taxels); camera and image-tactile frames are
gradients with a moving disc. Every episode has one ``sub_task_instruction`` change at 60 % of its length.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import shutil
import tempfile
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any

import numpy as np

from ftp1_jax.data.zarr_io import ZarrEpisodeWriter
from ftp1_jax.embodiment.sensors import get_sensor

INSPIRE_SLOTS = (22, 17, 12, 7, 2, 1)


def _smooth(rng: np.random.Generator, t: int, dims: int, scale: float = 1.0) -> np.ndarray:
    x = np.arange(t, dtype=np.float64)[:, None]
    freq = rng.uniform(0.02, 0.15, size=(3, dims))
    phase = rng.uniform(0, 2 * np.pi, size=(3, dims))
    amp = rng.uniform(0.2, 1.0, size=(3, dims)) * scale
    return (amp[:, None, :] * np.sin(freq[:, None, :] * x[None] * 2 * np.pi + phase[:, None, :])).sum(0)


def _frames(rng: np.random.Generator, t: int, h: int, w: int, channels: int = 3) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx / max(w - 1, 1), yy / max(h - 1, 1), 0.5 + 0.0 * xx], -1)[..., :channels] * 200
    tint = rng.uniform(0, 40, size=channels)
    cy, cx = rng.uniform(0.3, 0.7) * h, rng.uniform(0.3, 0.7) * w
    out = np.empty((t, h, w, channels), dtype=np.uint8)
    for k in range(t):
        py = cy + 0.25 * h * np.sin(0.2 * k)
        px = cx + 0.25 * w * np.cos(0.2 * k)
        disc = ((yy - py) ** 2 + (xx - px) ** 2) < (0.15 * min(h, w)) ** 2
        img = base + tint
        img[disc] = 255 - img[disc] * 0.5
        out[k] = np.clip(img, 0, 255).astype(np.uint8)
    return out


def synthetic_episode(
    rng: np.random.Generator,
    length: int,
    *,
    sensors: Sequence[str | Mapping[str, Any]],
    cameras: Sequence[str] = ("camera_main_rgb",),
    camera_size: tuple[int, int] = (224, 224),
    arms: Sequence[str] = ("right",),
    hand: str = "gripper",
    ego_pose: bool = False,
    supplementary: int = 0,
    tactile_image_size: tuple[int, int] = (32, 32),
    instructions: tuple[str, str] = ("reach the object", "grasp and lift the object."),
) -> dict[str, np.ndarray]:
    """One episode dict (key -> (T, ...)) in the FTP-1 contract.

    ``sensors``: registered sensor names, or ``{"sensor": name, "group": g, "side": s, "areas": [...],
    "gray": bool}`` (``gray``: image areas stored (H, W) instead of (H, W, 3));
    each becomes ``<side>_tactile_{data,area,sensor,type}_<group>`` on every arm (or the given side).
    ``hand``: ``gripper`` (one value in FAAS slot 28) or ``dex`` (6 Inspire values in slots 22,17,12,7,2,1).
    """
    t = int(length)
    ep: dict[str, np.ndarray] = {}
    for cam in cameras:
        ep[cam] = _frames(rng, t, *camera_size)
    if ego_pose:
        pose = np.concatenate(
            [_smooth(rng, t, 3, 0.05) + np.array([0.0, 0.0, 1.2]), _smooth(rng, t, 3, 0.05)], 1
        )
        ep["camera_ego_pose"] = pose.astype(np.float32)
    for side in arms:
        pos = _smooth(rng, t, 3, 0.1) + np.array([0.4, -0.2 if side == "right" else 0.2, 0.3])
        rot = _smooth(rng, t, 3, 0.2) + np.array([np.pi, 0.0, 0.0])
        ep[f"{side}_wrist_pose"] = np.concatenate([pos, rot], 1).astype(np.float32)
        ep[f"{side}_arm_joints"] = _smooth(rng, t, 7, 0.5).astype(np.float32)
        if hand == "gripper":
            ep[f"{side}_hand_joints"] = (0.04 + 0.04 * np.tanh(_smooth(rng, t, 1))).astype(np.float32)
            ep[f"{side}_hand_joints_idx"] = np.full((t, 1), 28, dtype=np.int64)
        elif hand == "dex":
            ep[f"{side}_hand_joints"] = (0.8 + 0.6 * np.tanh(_smooth(rng, t, 6))).astype(np.float32)
            ep[f"{side}_hand_joints_idx"] = np.tile(np.array(INSPIRE_SLOTS, dtype=np.int64), (t, 1))
        else:
            raise ValueError(f"hand must be 'gripper' or 'dex', found {hand!r}")
    for item in sensors:
        spec = dict(item) if isinstance(item, Mapping) else {"sensor": item}
        sensor = get_sensor(spec["sensor"])
        group = spec.get("group", sensor.sensor.lower().replace("-", ""))
        areas = list(spec.get("areas", sensor.areas or (0,)))
        n = len(areas)
        for side in [spec["side"]] if "side" in spec else arms:
            if sensor.type == "image":
                h, w = tactile_image_size
                data = np.stack([_frames(rng, t, h, w) for _ in range(n)], 1)
                if spec.get("gray"):
                    data = data[..., 0]
            elif sensor.type == "binary":
                data = (_smooth(rng, t, n) > 0).astype(np.float32).reshape(t, n, 1)
            else:
                d = int(np.prod(sensor.shape))
                data = _smooth(rng, t, n * d, 1.0).reshape(t, n, *sensor.shape).astype(np.float32)
            ep[f"{side}_tactile_data_{group}"] = data
            ep[f"{side}_tactile_area_{group}"] = np.tile(np.array(areas, dtype=np.int64), (t, 1))
            ep[f"{side}_tactile_sensor_{group}"] = np.array([sensor.sensor] * t)
            ep[f"{side}_tactile_type_{group}"] = np.array([sensor.type] * t)
    if supplementary:
        ep["supplementary_joints"] = _smooth(rng, t, supplementary, 0.3).astype(np.float32)
    change = max(1, int(0.6 * t))
    ep["sub_task_instruction"] = np.array(
        [instructions[0].ljust(100)] * change + [instructions[1].ljust(100)] * (t - change)
    )
    ep["timestamps"] = np.arange(t, dtype=np.int64)
    return ep


def write_synthetic_dataset(
    path: str | os.PathLike,
    *,
    num_episodes: int = 2,
    episode_lengths: Sequence[int] | tuple[int, int] = (20, 30),
    seed: int = 0,
    image_codec: str = "none",
    **episode_kwargs: Any,
) -> pathlib.Path:
    """Write ``num_episodes`` synthetic episodes to the zarr store ``path`` (see ``synthetic_episode``).

    ``episode_lengths``: an explicit list (one per episode) or a (min, max) range sampled with ``seed``.
    """
    rng = np.random.default_rng(seed)
    if len(episode_lengths) == num_episodes:
        lengths = [int(x) for x in episode_lengths]
    else:
        lo, hi = episode_lengths
        lengths = [int(x) for x in rng.integers(lo, hi + 1, size=num_episodes)]
    path = pathlib.Path(path)
    with ZarrEpisodeWriter(path, image_codec=image_codec) as w:
        for length in lengths:
            w.add_episode(synthetic_episode(rng, length, **episode_kwargs))
    return path


def materialize_mixture(mix: Mapping[str, Any], root: str | None = None) -> pathlib.Path:
    """Write every source's ``generate`` spec as ``<root>/<path>/data.zarr`` (default root: a cache folder
    keyed by the mixture's content) and return the root. Existing stores are kept."""
    if root is None:
        digest = hashlib.sha1(
            repr(sorted((s["name"], repr(s.get("generate"))) for s in mix["sources"])).encode()
        ).hexdigest()[:12]
        root = os.path.join(tempfile.gettempdir(), f"ftp1_jax_generated_{digest}")
    rootp = pathlib.Path(root)
    for i, s in enumerate(mix["sources"]):
        gen = s.get("generate")
        if gen is None:
            raise ValueError(f"mixture source {s['name']!r} has no data under {rootp} and no generate spec")
        store = rootp / s.get("path", s["name"]) / "data.zarr"
        if (store / "meta" / "episode_ends" / ".zarray").exists():
            continue
        kwargs = dict(gen)
        for key in ("cameras", "arms", "sensors", "episode_lengths", "camera_size", "tactile_image_size"):
            if key in kwargs and isinstance(kwargs[key], list):
                kwargs[key] = tuple(kwargs[key]) if key != "sensors" else kwargs[key]
        kwargs.setdefault("seed", 1000 + i)
        tmp = store.with_name("data.zarr.tmp")
        if tmp.exists():
            shutil.rmtree(tmp)
        write_synthetic_dataset(tmp, **kwargs)
        tmp.rename(store)
    return rootp
