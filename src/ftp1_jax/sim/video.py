"""Frame strips of a rollout: cameras and tactile images side by side, saved as one PNG."""

from __future__ import annotations

import pathlib

import imagecodecs
import numpy as np

from ftp1_jax.sim import env as env_mod
from ftp1_jax.sim import tactile


def _nearest(img: np.ndarray, size: int) -> np.ndarray:
    """Nearest-neighbour resize of an (H,W,3) image to (size,size,3)."""
    h, w = img.shape[:2]
    return img[(np.arange(size) * h // size)[:, None], (np.arange(size) * w // size)[None, :]]


def _to_rgb(arr: np.ndarray, size: int) -> np.ndarray:
    """A tactile area (image or taxel array) as an (size,size,3) uint8 tile."""
    if arr.dtype == np.uint8 and arr.ndim == 3:
        return _nearest(arr, size)
    a = np.asarray(arr, np.float32)
    a = a[..., 0] if a.ndim == 3 else a
    a = np.atleast_2d(a)
    v = np.clip(np.abs(a) / max(float(np.abs(a).max()), 1e-6), 0, 1)
    rgb = (np.stack([v, 0.3 * v, 1 - v], -1) * 255).astype(np.uint8)
    return _nearest(rgb, size)


class FrameStrip:
    """``frame_hook`` for :func:`rollout.run_batch`: keeps every ``every``-th frame of env 0, one row per
    kept frame: main camera | wrist camera | each pad's tactile tile (image / taxel sensors)."""

    def __init__(self, sensors: tuple[str, ...], every: int = 5, max_rows: int = 12):
        self.sensors = [s for s in sensors if tactile.sensor_type(s) != "state"]
        self.every = every
        self.max_rows = max_rows
        self.rows: list[np.ndarray] = []

    def __call__(self, t: int, cams: dict, sens: dict) -> None:
        if t % self.every or len(self.rows) >= self.max_rows or cams is None:
            return
        size = cams[env_mod.CAMERA_NAMES[0]].shape[1]
        tiles = [cams[c][0] for c in env_mod.CAMERA_NAMES]
        for s in self.sensors:
            tiles += [_to_rgb(a, size) for a in sens[s][0]]
        self.rows.append(np.concatenate(tiles, axis=1))

    def save(self, path: str | pathlib.Path) -> str:
        """Write the strip as PNG; returns the path."""
        if not self.rows:
            raise ValueError("FrameStrip.save: no frames were recorded")
        p = pathlib.Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(imagecodecs.png_encode(np.concatenate(self.rows, axis=0)))
        return str(p)
