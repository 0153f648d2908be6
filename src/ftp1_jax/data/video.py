"""Random access to the frames of mp4 files with PyAV: open decoders kept and reused, bounded by an LRU.

``VideoPool(max_open)`` hands out one ``VideoDecoder`` per file and closes the least recently used one when more
than ``max_open`` are open. ``VideoDecoder.frames(timestamps)`` returns (K, H, W, 3) uint8 RGB frames, each the
frame whose presentation time is nearest the requested one (within ``tolerance_s``, LeRobot's rule). A request
ahead of the last decoded frame by at most ``max_forward_frames``, decodes forward from there; any other request seeks
to the keyframe before it. Reopening a large video for every sample (a known pitfall of other loaders) never
happens: a file is opened once while it stays in the pool.

Decoders: whatever the PyAV wheel's FFmpeg has; h264 and AV1 (``libdav1d``) are tested. An unknown codec, a
file that cannot be opened and a timestamp past the last frame are ``DataError``s naming the file and the time.
"""

from __future__ import annotations

import collections
import fractions
import os
import pathlib
import threading

import numpy as np

from ftp1_jax.data.errors import DataError

try:  # PyAV is a core dependency; the import error names it when an install lacks it
    import av
except ImportError as err:  # pragma: no cover - the install is broken
    raise ImportError("ftp1_jax.data.video needs PyAV (`pip install av`), a dependency of ftp1_jax") from err


def codec_available(name: str) -> bool:
    """Whether this PyAV build can decode codec ``name`` (``"h264"``, ``"av1"``, ...)."""
    try:
        av.codec.Codec(name, "r")
    except Exception:
        return False
    return True


class VideoDecoder:
    """One open mp4 file (its first video stream); ``frames`` as in the module docstring."""

    def __init__(self, path: str | os.PathLike, *, tolerance_s: float = 1e-4, max_forward_frames: int = 4):
        self.path = pathlib.Path(path)
        self.tolerance_s = float(tolerance_s)
        if not self.path.is_file():
            raise DataError(f"video file does not exist: file={self.path}")
        try:
            self._container = av.open(str(self.path))
        except Exception as err:
            raise DataError(f"cannot open video ({type(err).__name__}: {err}): file={self.path}") from err
        streams = self._container.streams.video
        if not streams:
            self._container.close()
            raise DataError(f"no video stream: file={self.path}")
        self._stream = streams[0]
        self._stream.thread_type = "AUTO"
        self.codec = self._stream.codec_context.name
        if not codec_available(self.codec):
            self._container.close()
            raise DataError(
                f"unknown video codec {self.codec!r}: this PyAV build has no decoder for it: file={self.path}"
            )
        self._time_base = fractions.Fraction(self._stream.time_base)
        rate = self._stream.average_rate or self._stream.guessed_rate
        # decode forward instead of seeking when the frame asked for is at most this far ahead (LeRobot writes a
        # keyframe every 2 frames, so a seek costs at most one extra frame; past a few frames seeking wins)
        self.max_forward_s = float(max_forward_frames) / float(rate) if rate else 0.0
        self._iter = None
        self.closed = False
        self._last_time = None  # presentation time of the last decoded frame, s
        self._recent: collections.OrderedDict[float, np.ndarray] = collections.OrderedDict()

    def close(self) -> None:
        """Close the file (the decoder cannot be used afterwards)."""
        self._iter = None
        self.closed = True
        self._container.close()

    def _time(self, frame: av.VideoFrame) -> float:
        return float(frame.pts * self._time_base)

    def _seek(self, t: float) -> None:
        target = int(max(0.0, t - self.tolerance_s) / self._time_base)
        self._container.seek(target, backward=True, any_frame=False, stream=self._stream)
        self._iter = self._container.decode(self._stream)
        self._last_time = None

    def _next(self) -> av.VideoFrame | None:
        try:
            return next(self._iter)
        except StopIteration:
            return None
        except av.error.FFmpegError as err:
            raise DataError(f"video decode failed ({err}): file={self.path}") from err

    def _remember(self, t: float, rgb: np.ndarray) -> None:
        self._recent[t] = rgb
        while len(self._recent) > 4:
            self._recent.popitem(last=False)

    def frame(self, t: float) -> np.ndarray:
        """The (H, W, 3) uint8 frame nearest time ``t`` (seconds from the file's start)."""
        for tt, rgb in self._recent.items():
            if abs(tt - t) <= self.tolerance_s:
                return rgb
        ahead = self._last_time is not None and self._last_time < t <= self._last_time + self.max_forward_s
        if self._iter is None or not ahead:
            self._seek(t)
        while True:
            frame = self._next()
            if frame is None:
                last = "none" if self._last_time is None else f"{self._last_time:.6f} s"
                raise DataError(
                    f"video is shorter than its index: no frame at {t:.6f} s (last frame decoded: {last}): "
                    f"file={self.path}"
                )
            ft = self._time(frame)
            self._last_time = ft
            if ft < t - self.tolerance_s:
                continue
            if abs(ft - t) > self.tolerance_s:
                raise DataError(
                    f"no video frame within {self.tolerance_s} s of {t:.6f} s (next frame at {ft:.6f} s): "
                    f"file={self.path}"
                )
            rgb = frame.to_ndarray(format="rgb24")
            self._remember(ft, rgb)
            return rgb

    def frames(self, timestamps: np.ndarray) -> np.ndarray:
        """(K,) seconds -> (K, H, W, 3) uint8 (decoded in time order, returned in the order asked)."""
        ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        order = np.argsort(ts, kind="stable")
        out: list[np.ndarray | None] = [None] * len(ts)
        for k in order:
            out[int(k)] = self.frame(float(ts[k]))
        return np.stack(out) if out else np.zeros((0, 0, 0, 3), np.uint8)


class VideoPool:
    """At most ``max_open`` open ``VideoDecoder``s, least recently used closed first; thread-safe hand-out.

    A decoder is not thread-safe itself: ``decode(path, timestamps)`` holds the file's lock while it decodes.
    """

    def __init__(self, max_open: int = 8, *, tolerance_s: float = 1e-4):
        if max_open < 1:
            raise ValueError(f"VideoPool.max_open must be >= 1, found {max_open}")
        self.max_open = int(max_open)
        self.tolerance_s = float(tolerance_s)
        self._open: collections.OrderedDict[pathlib.Path, tuple[VideoDecoder, threading.Lock]] = (
            collections.OrderedDict()
        )
        self._lock = threading.Lock()
        self.opened = 0  # files opened so far (a reopen after eviction counts again)

    def _get(self, path: pathlib.Path) -> tuple[VideoDecoder, threading.Lock]:
        with self._lock:
            entry = self._open.get(path)
            if entry is not None:
                self._open.move_to_end(path)
                return entry
            entry = (VideoDecoder(path, tolerance_s=self.tolerance_s), threading.Lock())
            self.opened += 1
            self._open[path] = entry
            while len(self._open) > self.max_open:
                _, (old, old_lock) = self._open.popitem(last=False)
                with old_lock:
                    old.close()
            return entry

    def decode(self, path: str | os.PathLike, timestamps: np.ndarray) -> np.ndarray:
        """Frames of ``path`` at ``timestamps`` (s): (K, H, W, 3) uint8."""
        while True:
            dec, lock = self._get(pathlib.Path(path))
            with lock:
                if not dec.closed:  # evicted by another thread between the hand-out and the lock: reopen
                    return dec.frames(timestamps)

    def codec(self, path: str | os.PathLike) -> str:
        """The codec name of ``path``'s video stream."""
        return self._get(pathlib.Path(path))[0].codec

    @property
    def num_open(self) -> int:
        return len(self._open)

    def close(self) -> None:
        """Close every open decoder."""
        with self._lock:
            for dec, lock in self._open.values():
                with lock:
                    dec.close()
            self._open.clear()
