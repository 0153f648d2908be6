"""Read and write FTP-1's on-disk contract: a zarr v2 group with ``data/<key>`` and ``meta/episode_ends``.

The reader parses each ``.zarray`` itself and decodes only the chunk files a request touches, through the
numcodecs codec named in the metadata (Blosc, imagecodecs JPEG XL / JPEG 2000 / ..., filters included). It
keeps a few decoded chunks per array, so reading the frames of one sample never loads a whole episode or
dataset. (Why not tensorstore or zarr-python for every read: see ``docs/data.md``; tensorstore cannot decode
the imagecodecs ids, and per-call overhead of zarr-python is several times the decode time of a small chunk.)

The writer produces what FTP-1's ``ReplayBuffer.add_episode(..., compressors="disk")`` produces (Blosc zstd
clevel 5 bitshuffle, time-only chunks of about 2 MB chosen on the first episode, chunks crossing episode
boundaries, ``"dimension_separator": "."``), with camera streams optionally stored one frame per chunk with
FTP-1's JPEG XL or JPEG 2000 image compressor. FTP-1's own tools read it with zarr-python.
"""

from __future__ import annotations

import collections
import json
import math
import os
import pathlib
import re
import sys
from typing import Any

import numpy as np

from ftp1_jax.data.codecs import BLOSC_DISK
from ftp1_jax.data.codecs import IMAGE_CODECS
from ftp1_jax.data.codecs import get_codec
from ftp1_jax.data.codecs import is_lossy_image_codec
from ftp1_jax.data.errors import DataError
from ftp1_jax.data.errors import where

CAMERA_KEYS = ("camera_main_rgb", "camera_ego_rgb", "right_wrist_camera_rgb", "left_wrist_camera_rgb")
STRING_KEY_PATTERN = re.compile(r"^((left|right)_tactile_(sensor|type)_.+|sub_task_instruction)$")
_CHUNK_TARGET_BYTES = 2e6


def optimal_chunk_steps(frame_shape: tuple[int, ...], dtype: np.dtype, first_episode_len: int) -> int:
    """FTP-1's time-axis chunk length: min(first-episode length, ceil(2e6 / bytes per frame))."""
    frame_bytes = max(1, int(np.prod(frame_shape, dtype=np.int64)) * np.dtype(dtype).itemsize)
    return max(1, min(int(first_episode_len), math.ceil(_CHUNK_TARGET_BYTES / frame_bytes)))


class _ZarrArray:
    """One zarr v2 array on a local file system, read chunk by chunk with a small decoded-chunk cache."""

    def __init__(self, path: pathlib.Path, *, cache_chunks: int = 4):
        self.path = path
        meta_file = path / ".zarray"
        try:
            meta = json.loads(meta_file.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise DataError(f"cannot read zarr array metadata: {where(path=meta_file)}: {err}") from err
        if meta.get("zarr_format") != 2:
            raise DataError(
                f"expected zarr_format 2, found {meta.get('zarr_format')!r}: {where(path=meta_file)}"
            )
        if meta.get("order", "C") != "C":
            raise DataError(
                f"only C-order zarr arrays are supported, found {meta['order']!r}: {where(path=meta_file)}"
            )
        self.shape = tuple(int(s) for s in meta["shape"])
        self.chunks = tuple(int(c) for c in meta["chunks"])
        self.dtype = np.dtype(meta["dtype"]) if meta["dtype"] != "|O" else np.dtype(object)
        self.compressor_config = meta.get("compressor")
        self.filter_configs = meta.get("filters") or []
        self.separator = meta.get("dimension_separator", ".")
        self.fill_value = meta.get("fill_value")
        self._compressor = get_codec(self.compressor_config) if self.compressor_config else None
        self._filters = [get_codec(f) for f in self.filter_configs]
        self._cache: collections.OrderedDict[int, np.ndarray] = collections.OrderedDict()
        self._cache_size = cache_chunks
        self._tail_chunks = tuple(0 for _ in self.shape[1:])
        # Chunk file names as plain strings (pathlib joins cost more than the decode of a small chunk).
        tail = "".join(self.separator + "0" for _ in self.shape[1:])
        self._name_fmt = (
            str(path).replace("{", "{{").replace("}", "}}")
            + os.sep
            + "{}"
            + (tail if self.separator == "." else tail.replace("/", os.sep))
        )
        # Plain Blosc chunks are decoded into a reused buffer (an evicted cache entry) instead of a fresh
        # allocation per chunk; the bytes are the same. list.pop / list.append are atomic, so Grain's read
        # threads never share a spare buffer.
        self._decode_into = (
            self.dtype.kind in "biufc"
            and not self._filters
            and (self.compressor_config or {}).get("id") == "blosc"
        )
        self._spares: list[np.ndarray] = []

    def __len__(self) -> int:
        return self.shape[0] if self.shape else 0

    def chunk_file(self, index: int) -> pathlib.Path:
        """Path of time-chunk ``index`` (all other axes are a single chunk in FTP-1 data)."""
        names = [str(index), *(str(c) for c in self._tail_chunks)]
        return self.path / self.separator.join(names) if self.separator == "." else self.path.joinpath(*names)

    def _decode_chunk(self, index: int) -> np.ndarray:
        cached = self._cache.get(index)
        if cached is not None:
            self._cache.move_to_end(index)
            return cached
        try:
            with open(self._name_fmt.format(index), "rb") as fh:
                raw = fh.read()
        except FileNotFoundError as err:
            raise DataError(
                f"missing chunk file (zarr would fill it with {self.fill_value!r}; refusing to invent data): "
                f"{where(path=self.chunk_file(index))}, frames {index * self.chunks[0]}..{(index + 1) * self.chunks[0] - 1}, "
                f"key={self.path.name}"
            ) from err
        try:
            arr = self._decode_blosc_into(raw) if self._decode_into else None
            if arr is None:
                arr = self._decode_general(raw)
        except Exception as err:
            codec = (self.compressor_config or {}).get("id", "none")
            raise DataError(
                f"undecodable chunk ({codec}): {where(path=self.chunk_file(index))}, frames "
                f"{index * self.chunks[0]}..{(index + 1) * self.chunks[0] - 1}, key={self.path.name}: "
                f"{type(err).__name__}: {err}"
            ) from err
        self._cache[index] = arr
        if len(self._cache) > self._cache_size:
            _, old = self._cache.popitem(last=False)
            # Recycle only a buffer this reader allocated and nothing else still refers to (the two
            # references are ``old`` and getrefcount's argument).
            if (
                self._decode_into
                and old is not arr
                and not self._spares
                and old.flags.owndata
                and old.flags.writeable
                and sys.getrefcount(old) <= 2
            ):
                self._spares.append(old)
        return arr

    def _decode_general(self, raw: bytes) -> np.ndarray:
        buf: Any = self._compressor.decode(raw) if self._compressor else raw
        for f in reversed(self._filters):
            buf = f.decode(buf)
        if self.dtype == object:
            return np.asarray(buf, dtype=object).reshape(self.chunks)
        if isinstance(buf, np.ndarray):
            return np.ascontiguousarray(buf).reshape(-1).view(np.uint8).view(self.dtype).reshape(self.chunks)
        return np.frombuffer(buf, dtype=self.dtype).reshape(self.chunks)

    def _decode_blosc_into(self, raw: bytes) -> np.ndarray | None:
        """Decode a plain Blosc chunk into the spare buffer (or a new one); None unless it decodes to exactly
        one full chunk (the caller then takes the general path, which reports errors)."""
        nbytes = self.dtype.itemsize * math.prod(self.chunks)
        # Blosc header: bytes 4..7 hold the decoded size (little-endian); anything else takes the general path.
        if len(raw) < 16 or int.from_bytes(raw[4:8], "little") != nbytes:
            return None
        try:
            out = self._spares.pop()
        except IndexError:
            out = np.empty(self.chunks, dtype=self.dtype)
        try:
            res = self._compressor.decode(raw, out=out)
        except Exception:
            return None
        if not (
            isinstance(res, np.ndarray) and res.ctypes.data == out.ctypes.data and res.nbytes == out.nbytes
        ):
            return None  # a codec that did not decode in place
        return out

    def read_range(self, start: int, stop: int) -> np.ndarray:
        """Frames [start, stop) as a fresh array of shape (stop - start, *shape[1:])."""
        if not 0 <= start <= stop <= len(self):
            raise DataError(
                f"frame range [{start}, {stop}) outside [0, {len(self)}): {where(path=self.path)}"
            )
        c = self.chunks[0]
        out = np.empty((stop - start, *self.shape[1:]), dtype=self.dtype)
        pos = start
        while pos < stop:
            ci = pos // c
            chunk = self._decode_chunk(ci)
            hi = min(stop, (ci + 1) * c)
            out[pos - start : hi - start] = chunk[pos - ci * c : hi - ci * c, ...]
            pos = hi
        return out

    def read_frames(self, frames: np.ndarray) -> np.ndarray:
        """Arbitrary absolute frames (K,) -> (K, *shape[1:])."""
        frames = np.asarray(frames, dtype=np.int64)
        if frames.size and (frames.min() < 0 or frames.max() >= len(self)):
            raise DataError(f"frames {frames.tolist()} outside [0, {len(self)}): {where(path=self.path)}")
        if frames.size and np.all(np.diff(frames) == 1):
            return self.read_range(int(frames[0]), int(frames[-1]) + 1)
        c = self.chunks[0]
        out = np.empty((frames.size, *self.shape[1:]), dtype=self.dtype)
        for n, f in enumerate(frames):
            out[n] = self._decode_chunk(int(f) // c)[int(f) % c]
        return out


class ZarrEpisodeReader:
    """Random access per (episode, step) into one FTP-1 ``*.zarr`` file (zarr v2 group).

    ``read(key, episode, steps)`` returns ``data/<key>`` at those steps of that episode (steps relative to the
    episode start; an int gives one frame without the time axis, a slice or index array gives (K, ...)).
    Checks on open: ``.zgroup`` present, ``meta/episode_ends`` strictly increasing and non-negative, every
    ``data/`` array as long as ``episode_ends[-1]``.
    """

    def __init__(self, path: str | os.PathLike, *, cache_chunks: int = 4):
        self.path = pathlib.Path(path)
        if not (self.path / ".zgroup").is_file():
            raise DataError(f"not a zarr v2 group (no .zgroup): {where(path=self.path)}")
        ends_dir = self.path / "meta" / "episode_ends"
        if not (ends_dir / ".zarray").is_file():
            raise DataError(f"missing meta/episode_ends: {where(path=self.path)}")
        ends_arr = _ZarrArray(ends_dir)
        ends = ends_arr.read_range(0, len(ends_arr)).astype(np.int64)
        if ends.ndim != 1:
            raise DataError(
                f"meta/episode_ends must be 1-D, found shape {ends.shape}: {where(path=ends_dir)}"
            )
        if ends.size and (ends[0] < 0 or np.any(np.diff(ends) < 0)):
            raise DataError(
                f"meta/episode_ends must be non-decreasing and >= 0, found {ends.tolist()}: {where(path=ends_dir)}"
            )
        self.episode_ends = ends
        self.episode_starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
        data_dir = self.path / "data"
        if not data_dir.is_dir():
            raise DataError(f"missing data/ group: {where(path=self.path)}")
        self._arrays: dict[str, _ZarrArray] = {}
        total = int(ends[-1]) if ends.size else 0
        for child in os.listdir(data_dir):
            if not (data_dir / child / ".zarray").is_file():
                continue
            arr = _ZarrArray(data_dir / child, cache_chunks=cache_chunks)
            if len(arr) != total:
                raise DataError(
                    f"data array length {len(arr)} != episode_ends[-1] = {total}: {where(path=self.path, key=child)}"
                )
            self._arrays[child] = arr
        self._keys = tuple(self._arrays)
        self._key_set = frozenset(self._arrays)

    # ----------------------------------------------------------------- metadata
    @property
    def keys(self) -> list[str]:
        """Data keys in directory-listing order (FTP-1 does not sort them either)."""
        return list(self._keys)

    @property
    def key_set(self) -> frozenset[str]:
        """The data keys as a set (fixed when the reader opens)."""
        return self._key_set

    @property
    def num_episodes(self) -> int:
        return int(self.episode_ends.size)

    @property
    def num_frames(self) -> int:
        return int(self.episode_ends[-1]) if self.episode_ends.size else 0

    def __contains__(self, key: str) -> bool:
        return key in self._arrays

    def episode_length(self, episode: int) -> int:
        """Number of frames of ``episode``."""
        s, e = self.episode_bounds(episode)
        return e - s

    def episode_bounds(self, episode: int) -> tuple[int, int]:
        """(start, end) absolute frames of ``episode``, end exclusive."""
        if not 0 <= episode < self.num_episodes:
            raise DataError(f"episode {episode} outside [0, {self.num_episodes}): {where(path=self.path)}")
        return int(self.episode_starts[episode]), int(self.episode_ends[episode])

    def shape(self, key: str) -> tuple[int, ...]:
        """Full on-disk shape (T_total, ...) of ``data/<key>``."""
        return self._array(key).shape

    def dtype(self, key: str) -> np.dtype:
        return self._array(key).dtype

    def compressor(self, key: str) -> dict | None:
        """The ``.zarray`` compressor config of ``data/<key>``."""
        return self._array(key).compressor_config

    def is_lossy(self, key: str) -> bool:
        """Whether ``data/<key>`` is stored with a lossy image codec (compressor or filter); its decoded
        values may then differ by one uint8 step between CPUs (``codecs.is_lossy_image_codec``)."""
        arr = self._array(key)
        return any(is_lossy_image_codec(c) for c in (arr.compressor_config, *arr.filter_configs))

    def chunks(self, key: str) -> tuple[int, ...]:
        return self._array(key).chunks

    def _array(self, key: str) -> _ZarrArray:
        try:
            return self._arrays[key]
        except KeyError:
            raise DataError(
                f"missing key (have {sorted(self._arrays)}): {where(path=self.path, key=key)}"
            ) from None

    # ----------------------------------------------------------------- reading
    def read(self, key: str, episode: int, steps: int | slice | np.ndarray | list[int]) -> np.ndarray:
        """``data/<key>`` at ``steps`` (relative to the episode start) of ``episode``."""
        start, end = self.episode_bounds(episode)
        length = end - start
        arr = self._array(key)
        if isinstance(steps, (int, np.integer)):
            if not 0 <= steps < length:
                raise DataError(
                    f"step outside [0, {length}): {where(path=self.path, key=key, episode=episode, step=int(steps))}"
                )
            return arr.read_range(start + int(steps), start + int(steps) + 1)[0]
        if isinstance(steps, slice):
            lo, hi, stride = steps.indices(length)
            if stride == 1:
                return arr.read_range(start + lo, start + max(lo, hi))
            steps = np.arange(lo, hi, stride)
        steps = np.asarray(steps, dtype=np.int64)
        if steps.size and (steps.min() < 0 or steps.max() >= length):
            raise DataError(
                f"steps outside [0, {length}): {where(path=self.path, key=key, episode=episode, step=steps.tolist())}"
            )
        return arr.read_frames(start + steps)

    def read_frames(self, key: str, frames: np.ndarray | list[int]) -> np.ndarray:
        """``data/<key>`` at absolute frames (K,) -> (K, ...)."""
        return self._array(key).read_frames(np.asarray(frames, dtype=np.int64))

    def read_range(self, key: str, start: int, stop: int) -> np.ndarray:
        """``data/<key>`` at absolute frames [start, stop)."""
        return self._array(key).read_range(start, stop)


def _is_camera(key: str, arr: np.ndarray) -> bool:
    return (key in CAMERA_KEYS or key.endswith("_rgb")) and arr.dtype == np.uint8 and arr.ndim == 4


class ZarrEpisodeWriter:
    """Write episodes into a zarr v2 group in FTP-1's contract (see the module docstring).

    ``add_episode(data)`` takes a dict of time-major numpy arrays of one length T; string arrays (numpy ``<U``)
    are allowed for ``*_tactile_sensor_*``, ``*_tactile_type_*`` and ``sub_task_instruction``. The store is
    valid after every ``add_episode`` (metadata and the trailing partial chunk are rewritten). Opening an
    existing store appends to it.

    image_codec: ``"jpegxl"`` (FTP-1's default image compressor), ``"jpeg2k"``, or ``"none"``: how camera
        streams (``camera_*_rgb`` / ``*_camera_rgb``, (T,H,W,3) uint8) are stored. With a codec they get one
        frame per chunk; with ``"none"`` they are Blosc like every other key.
    chunk_steps: time-chunk length for non-camera arrays; ``None`` = FTP-1's ``get_optimal_chunks`` rule on
        the first episode.
    """

    def __init__(
        self, path: str | os.PathLike, *, image_codec: str = "jpegxl", chunk_steps: int | None = None
    ):
        if image_codec not in IMAGE_CODECS:
            raise ValueError(f"image_codec must be one of {sorted(IMAGE_CODECS)}, found {image_codec!r}")
        if chunk_steps is not None and chunk_steps < 1:
            raise ValueError(f"chunk_steps must be >= 1, found {chunk_steps}")
        self.path = pathlib.Path(path)
        self.image_codec = image_codec
        self.chunk_steps = chunk_steps
        self._meta: dict[str, dict[str, Any]] = {}
        self._pending: dict[str, np.ndarray] = {}
        self._flushed: dict[str, int] = {}  # frames written as full chunks
        self._episode_ends: list[int] = []
        self._closed = False
        if (self.path / ".zgroup").exists():
            self._open_existing()
        else:
            self._create()

    # ----------------------------------------------------------------- setup
    def _create(self) -> None:
        for sub in (self.path, self.path / "data", self.path / "meta"):
            sub.mkdir(parents=True, exist_ok=True)
            (sub / ".zgroup").write_text(json.dumps({"zarr_format": 2}, indent=4))
            (sub / ".zattrs").write_text("{}")
        self._write_episode_ends()

    def _open_existing(self) -> None:
        reader = ZarrEpisodeReader(self.path)
        self._episode_ends = [int(e) for e in reader.episode_ends]
        for key in reader.keys:
            meta = json.loads((self.path / "data" / key / ".zarray").read_text())
            self._meta[key] = meta
            c = int(meta["chunks"][0])
            n = reader.num_frames
            full = (n // c) * c
            self._flushed[key] = full
            self._pending[key] = reader.read_range(key, full, n)

    # ----------------------------------------------------------------- writing
    def add_episode(self, data: dict[str, np.ndarray]) -> None:
        """Append one episode: ``data[key]`` is (T, ...) for every key, the same T everywhere."""
        if self._closed:
            raise RuntimeError(f"ZarrEpisodeWriter({self.path}) is closed")
        episode = len(self._episode_ends)
        arrays = {k: np.asarray(v) for k, v in data.items()}
        if not arrays:
            raise DataError(f"empty episode dict: {where(path=self.path, episode=episode)}")
        lengths = {k: (v.shape[0] if v.ndim else None) for k, v in arrays.items()}
        t_values = set(lengths.values())
        if len(t_values) != 1 or None in t_values:
            raise DataError(
                f"all arrays must be time-major with one length T, found {lengths}: {where(path=self.path, episode=episode)}"
            )
        t = t_values.pop()
        if t == 0:
            raise DataError(f"episode of length 0: {where(path=self.path, episode=episode)}")
        if self._meta and set(arrays) != set(self._meta):
            missing, extra = sorted(set(self._meta) - set(arrays)), sorted(set(arrays) - set(self._meta))
            raise DataError(
                f"episode keys differ from the store's: missing {missing}, extra {extra}: {where(path=self.path, episode=episode)}"
            )
        for key, arr in arrays.items():
            self._check_dtype(key, arr, episode)
        if not self._meta:
            for key, arr in arrays.items():
                self._meta[key] = self._new_meta(key, arr)
                (self.path / "data" / key).mkdir(parents=True, exist_ok=True)
                self._pending[key] = arr[:0].copy()
                self._flushed[key] = 0
        for key, arr in arrays.items():
            arr = self._conform(key, arr, episode)
            self._append(key, arr)
        self._episode_ends.append((self._episode_ends[-1] if self._episode_ends else 0) + t)
        total = self._episode_ends[-1]
        for key in self._meta:
            self._meta[key]["shape"][0] = total
            self._write_tail(key)
            self._write_meta(key)
        self._write_episode_ends()

    def _check_dtype(self, key: str, arr: np.ndarray, episode: int) -> None:
        if arr.dtype.kind == "U":
            if not STRING_KEY_PATTERN.match(key):
                raise DataError(
                    f"string arrays are only allowed for *_tactile_sensor_*, *_tactile_type_* and "
                    f"sub_task_instruction, found dtype {arr.dtype}: {where(path=self.path, key=key, episode=episode)}"
                )
        elif arr.dtype.kind not in "biuf":
            raise DataError(
                f"unsupported dtype {arr.dtype}: {where(path=self.path, key=key, episode=episode)}"
            )

    def _new_meta(self, key: str, arr: np.ndarray) -> dict[str, Any]:
        codec = IMAGE_CODECS[self.image_codec]
        if _is_camera(key, arr) and codec is not None:
            chunk0, compressor = 1, dict(codec)
        else:
            compressor = dict(BLOSC_DISK)
            chunk0 = self.chunk_steps or optimal_chunk_steps(arr.shape[1:], arr.dtype, arr.shape[0])
        fill: Any = "0" if arr.dtype.kind == "U" else (False if arr.dtype.kind == "b" else 0)
        return {
            "shape": [0, *arr.shape[1:]],
            "chunks": [chunk0, *arr.shape[1:]],
            "dtype": arr.dtype.str if arr.dtype.kind != "b" else "|b1",
            "fill_value": fill,
            "order": "C",
            "filters": None,
            "dimension_separator": ".",
            "compressor": compressor,
            "zarr_format": 2,
        }

    def _conform(self, key: str, arr: np.ndarray, episode: int) -> np.ndarray:
        meta = self._meta[key]
        want_dtype = np.dtype(meta["dtype"])
        if tuple(arr.shape[1:]) != tuple(meta["shape"][1:]):
            raise DataError(
                f"per-frame shape {arr.shape[1:]} differs from the store's {tuple(meta['shape'][1:])}: "
                f"{where(path=self.path, key=key, episode=episode)}"
            )
        if want_dtype.kind == "U":
            if arr.dtype.kind != "U":
                raise DataError(
                    f"expected a string array, found {arr.dtype}: {where(path=self.path, key=key, episode=episode)}"
                )
            width = want_dtype.itemsize // 4
            lens = np.char.str_len(arr)
            if lens.size and int(lens.max()) > width:
                step = int(np.argmax(lens))
                raise DataError(
                    f"string of length {int(lens.max())} exceeds the store's fixed width {width} (set by the first "
                    f"episode; FTP-1 would silently truncate it; pad the first episode's strings, e.g. ljust(100)): "
                    f"{where(path=self.path, key=key, episode=episode, step=step)}"
                )
            return arr.astype(want_dtype)
        if arr.dtype != want_dtype:
            if not np.can_cast(arr.dtype, want_dtype, casting="same_kind"):
                raise DataError(
                    f"dtype {arr.dtype} differs from the store's {want_dtype}: {where(path=self.path, key=key, episode=episode)}"
                )
            arr = arr.astype(want_dtype)
        return arr

    def _append(self, key: str, arr: np.ndarray) -> None:
        meta = self._meta[key]
        c = int(meta["chunks"][0])
        buf = np.concatenate([self._pending[key], arr], axis=0)
        n_full = buf.shape[0] // c
        for i in range(n_full):
            index = self._flushed[key] // c
            self._write_chunk(key, index, buf[i * c : (i + 1) * c])
            self._flushed[key] += c
        self._pending[key] = buf[n_full * c :].copy()

    def _write_chunk(self, key: str, index: int, chunk: np.ndarray) -> None:
        meta = self._meta[key]
        c = int(meta["chunks"][0])
        if chunk.shape[0] < c:
            pad = np.zeros((c - chunk.shape[0], *chunk.shape[1:]), dtype=chunk.dtype)
            chunk = np.concatenate([chunk, pad], axis=0)
        codec = get_codec(meta["compressor"])
        encoded = codec.encode(np.ascontiguousarray(chunk))
        tail = ".".join("0" for _ in chunk.shape[1:])
        name = f"{index}.{tail}" if tail else str(index)
        (self.path / "data" / key / name).write_bytes(bytes(encoded))

    def _write_tail(self, key: str) -> None:
        pending = self._pending[key]
        if pending.shape[0]:
            c = int(self._meta[key]["chunks"][0])
            self._write_chunk(key, self._flushed[key] // c, pending)

    def _write_meta(self, key: str) -> None:
        d = self.path / "data" / key
        d.mkdir(parents=True, exist_ok=True)
        (d / ".zarray").write_text(json.dumps(self._meta[key], indent=2))
        if not (d / ".zattrs").exists():
            (d / ".zattrs").write_text("{}")

    def _write_episode_ends(self) -> None:
        d = self.path / "meta" / "episode_ends"
        d.mkdir(parents=True, exist_ok=True)
        ends = np.asarray(self._episode_ends, dtype="<i8")
        chunk = max(1, math.ceil(len(ends) * 1.5))
        meta = {
            "shape": [len(ends)],
            "chunks": [chunk],
            "dtype": "<i8",
            "fill_value": 0,
            "order": "C",
            "filters": None,
            "dimension_separator": ".",
            "compressor": None,
            "zarr_format": 2,
        }
        (d / ".zarray").write_text(json.dumps(meta, indent=2))
        if not (d / ".zattrs").exists():
            (d / ".zattrs").write_text("{}")
        if len(ends):
            padded = np.zeros(chunk, dtype="<i8")
            padded[: len(ends)] = ends
            (d / "0").write_bytes(padded.tobytes())

    @property
    def num_episodes(self) -> int:
        return len(self._episode_ends)

    def close(self) -> None:
        """Finish writing (the store is already valid; this only marks the writer closed)."""
        self._closed = True

    def __enter__(self) -> ZarrEpisodeWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
