"""Rollout pictures: cameras and tactile images side by side, as a PNG strip (``FrameStrip``) or an MP4 video of
every control step (``FrameVideo``, H.264 through PyAV, the LeRobot reader's decoder library)."""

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


def frame_row(cams: dict, sens: dict, sensors) -> np.ndarray:
    """Env 0's frame as one (S, S * n_tiles, 3) uint8 row: main camera | wrist camera | each pad's tactile tile.
    cams: {camera: (B, S, S, 3) uint8}; sens: {sensor: (B, N, *shape)}; sensors: the image / taxel sensors."""
    size = cams[env_mod.CAMERA_NAMES[0]].shape[1]
    tiles = [cams[c][0] for c in env_mod.CAMERA_NAMES]
    for s in sensors:
        tiles += [_to_rgb(a, size) for a in sens[s][0]]
    return np.concatenate(tiles, axis=1)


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
        self.rows.append(frame_row(cams, sens, self.sensors))

    def save(self, path: str | pathlib.Path) -> str:
        """Write the strip as PNG; returns the path."""
        if not self.rows:
            raise ValueError("FrameStrip.save: no frames were recorded")
        p = pathlib.Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(imagecodecs.png_encode(np.concatenate(self.rows, axis=0)))
        return str(p)


class FrameVideo:
    """``frame_hook`` for :func:`rollout.run_batch`: every control step of env 0 (the layout of
    :func:`frame_row`), scaled by ``scale`` (nearest), saved as an H.264 MP4 at ``fps`` (25: the sim's control
    rate, so the video runs in real time)."""

    def __init__(self, sensors: tuple[str, ...], fps: int = 25, scale: int = 4, max_frames: int = 1000):
        self.sensors = [s for s in sensors if tactile.sensor_type(s) != "state"]
        self.fps, self.scale, self.max_frames = fps, scale, max_frames
        self.frames: list[np.ndarray] = []

    def __call__(self, t: int, cams: dict, sens: dict) -> None:
        if cams is None or len(self.frames) >= self.max_frames:
            return
        row = frame_row(cams, sens, self.sensors)
        self.frames.append(np.repeat(np.repeat(row, self.scale, axis=0), self.scale, axis=1))

    def save(self, path: str | pathlib.Path) -> str:
        """Write the MP4 (yuv420p, so odd sizes are padded by a black pixel); returns the path."""
        import av

        if not self.frames:
            raise ValueError("FrameVideo.save: no frames were recorded")
        p = pathlib.Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        h, w = self.frames[0].shape[:2]
        ph, pw = h + h % 2, w + w % 2
        with av.open(str(p), mode="w") as container:
            stream = container.add_stream("libx264", rate=self.fps)
            stream.width, stream.height, stream.pix_fmt = pw, ph, "yuv420p"
            stream.options = {"crf": "18"}
            for f in self.frames:
                padded = np.zeros((ph, pw, 3), np.uint8)
                padded[:h, :w] = f
                for packet in stream.encode(av.VideoFrame.from_ndarray(padded, format="rgb24")):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
        return str(p)


def make_recorder(path: str | pathlib.Path, sensors: tuple[str, ...]) -> FrameStrip | FrameVideo:
    """The recorder for an output path: ``.mp4`` -> FrameVideo, ``.png`` -> FrameStrip (every 5th step)."""
    suffix = pathlib.Path(path).suffix.lower()
    if suffix == ".mp4":
        return FrameVideo(sensors)
    if suffix == ".png":
        return FrameStrip(sensors, every=5)
    raise ValueError(
        f"video path {path}: expected a .mp4 (video) or .png (frame strip) file, found {suffix!r}"
    )
