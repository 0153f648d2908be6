"""LeRobot datasets on disk (codebase versions v2.1 and v3.0), read without torch or lerobot.

``LeRobotDataset(root)`` opens ``meta/`` and gives random access, by global frame index, to every feature under
its LeRobot name, in LeRobot's own terms:

- **v2.1:** ``meta/info.json``, ``meta/episodes.jsonl`` (index, tasks, length), ``meta/tasks.jsonl``,
  ``meta/episodes_stats.jsonl``; one parquet per episode (``data_path``) and one mp4 per camera per episode
  (``video_path``), frame k of the episode at ``timestamp`` in its video.
- **v3.0:** ``meta/info.json``, ``meta/episodes/chunk-*/file-*.parquet`` (per episode: ``length``,
  ``dataset_from_index`` / ``dataset_to_index``, ``data/chunk_index`` / ``data/file_index`` and per video key
  ``videos/<key>/chunk_index`` / ``file_index`` / ``from_timestamp``), ``meta/tasks.parquet``, ``meta/stats.json``;
  many episodes per parquet and per mp4 (``videos/<key>/chunk-*/file-*.mp4``), frame k of an episode at
  ``from_timestamp + timestamp`` in its file.

``read(feature, lo, hi)`` returns the frames [lo, hi) of one episode as numpy: numbers in their stored dtype and
shape ``(K, *shape)``; ``video`` features decoded to (K, H, W, 3) uint8 (PyAV, ``data.video``); ``image`` features
(embedded PNG/JPEG bytes in the parquet) decoded with imagecodecs to (K, H, W, 3) uint8. Parquet files are read
with pyarrow, one file at a time, and kept in an LRU of ``max_open_files`` tables; decoders in a ``VideoPool``.

Bad input is a ``DataError`` naming the file, the feature and the episode: a version newer than supported, a
missing feature or column, a video codec this PyAV cannot decode, a video shorter than its index.
"""

from __future__ import annotations

import collections
import json
import os
import pathlib
import threading
from typing import Any

import numpy as np

from ftp1_jax.data.errors import DataError
from ftp1_jax.data.errors import where
from ftp1_jax.data.video import VideoPool
from ftp1_jax.data.video import codec_available

try:  # pyarrow is a core dependency; the import error names it when an install lacks it
    import pyarrow as pa
    import pyarrow.parquet as pq
except ImportError as err:  # pragma: no cover - the install is broken
    raise ImportError("ftp1_jax.data.lerobot_format needs pyarrow, a dependency of ftp1_jax") from err

SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")
# LeRobot's own decode tolerance (lerobot.datasets.lerobot_dataset: tolerance_s = 1e-4)
TOLERANCE_S = 1e-4


def _version_tuple(v: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in v.lstrip("v").split("."))
    except ValueError:
        return (999,)


def _read_jsonl(path: pathlib.Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise DataError(f"missing LeRobot metadata file: file={path}")
    out = []
    for n, line in enumerate(path.read_text().splitlines()):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as err:
                raise DataError(f"not valid JSON on line {n + 1} ({err}): file={path}") from err
    return out


def _column_numpy(col: pa.ChunkedArray | pa.Array, shape: tuple[int, ...], dtype: str) -> np.ndarray:
    """A parquet column of fixed-shape lists (any nesting) -> (rows, *shape) numpy."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    n = len(arr)
    while True:
        if isinstance(arr, pa.ExtensionArray):
            arr = arr.storage
        elif (
            pa.types.is_list(arr.type)
            or pa.types.is_large_list(arr.type)
            or pa.types.is_fixed_size_list(arr.type)
        ):
            arr = arr.flatten()
        else:
            break
    flat = arr.to_numpy(zero_copy_only=False)
    if dtype == "string":
        return flat.astype(str).reshape(n, *shape) if shape not in ((), (1,)) else flat.astype(str)
    out = np.asarray(flat, dtype=np.dtype(dtype))
    expect = int(np.prod(shape)) if shape else 1
    if out.size != n * expect:
        raise ValueError(f"{out.size} values for {n} rows of shape {shape}")
    return out.reshape(n, *shape) if shape != (1,) or out.size != n else out.reshape(n, 1)


class LeRobotDataset:
    """One LeRobot dataset folder; see the module docstring. Thread-safe for reads."""

    def __init__(self, root: str | os.PathLike, *, max_open_files: int = 8, max_open_videos: int = 8):
        self.root = pathlib.Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise DataError(f"not a LeRobot dataset (no meta/info.json): file={info_path}")
        self.info = json.loads(info_path.read_text())
        self.info_path = info_path
        self.version = str(self.info.get("codebase_version", ""))
        if self.version not in SUPPORTED_VERSIONS:
            newer = _version_tuple(self.version) > _version_tuple(SUPPORTED_VERSIONS[-1])
            raise DataError(
                f"LeRobot codebase_version {self.version!r} is "
                f"{'newer than supported' if newer else 'not supported'} (supported: {list(SUPPORTED_VERSIONS)}): "
                f"file={info_path}, key=codebase_version"
            )
        self.v3 = self.version == "v3.0"
        self.fps = float(self.info["fps"])
        self.features: dict[str, dict[str, Any]] = dict(self.info["features"])
        self.video_keys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
        self.image_keys = [k for k, f in self.features.items() if f.get("dtype") == "image"]
        for k in self.video_keys:
            codec = (self.features[k].get("info") or {}).get("video.codec")
            if codec and not codec_available(str(codec)):
                raise DataError(
                    f"unknown video codec {codec!r}: this PyAV build has no decoder for it: "
                    f"file={info_path}, key=features.{k}.info.video.codec"
                )
        if self.v3:
            self._load_v3_meta()
        else:
            self._load_v2_meta()
        self.episode_ends = self.episode_starts + self.episode_lengths
        self.max_open_files = int(max_open_files)
        self._tables: collections.OrderedDict[pathlib.Path, dict[str, Any]] = collections.OrderedDict()
        self._tables_lock = threading.Lock()
        self.videos = VideoPool(max_open_videos, tolerance_s=TOLERANCE_S)

    # ----------------------------------------------------------------- metadata
    def _load_v2_meta(self) -> None:
        meta = self.root / "meta"
        eps = sorted(_read_jsonl(meta / "episodes.jsonl"), key=lambda e: int(e["episode_index"]))
        self.episode_index = np.array([int(e["episode_index"]) for e in eps], np.int64)
        self.episode_lengths = np.array([int(e["length"]) for e in eps], np.int64)
        self.episode_starts = np.concatenate([[0], np.cumsum(self.episode_lengths)[:-1]]).astype(np.int64)
        self.episode_tasks = [list(e.get("tasks", [])) for e in eps]
        self.tasks = {int(t["task_index"]): str(t["task"]) for t in _read_jsonl(meta / "tasks.jsonl")}
        stats_path = meta / "episodes_stats.jsonl"
        self.episode_stats = _read_jsonl(stats_path) if stats_path.is_file() else []
        self._episode_meta: list[dict[str, Any]] = [{} for _ in eps]

    def _load_v3_meta(self) -> None:
        meta = self.root / "meta"
        files = sorted((meta / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DataError(
                f"no episode metadata (meta/episodes/chunk-*/file-*.parquet): file={meta / 'episodes'}"
            )
        rows: list[dict[str, Any]] = []
        for f in files:
            cols = [c for c in pq.read_schema(f).names if not c.startswith("stats/")]
            rows.extend(pq.read_table(f, columns=cols).to_pylist())
        rows.sort(key=lambda r: int(r["episode_index"]))
        self.episode_index = np.array([int(r["episode_index"]) for r in rows], np.int64)
        self.episode_lengths = np.array([int(r["length"]) for r in rows], np.int64)
        self.episode_starts = np.array([int(r["dataset_from_index"]) for r in rows], np.int64)
        ends = np.array([int(r["dataset_to_index"]) for r in rows], np.int64)
        if np.any(ends - self.episode_starts != self.episode_lengths):
            bad = int(np.nonzero(ends - self.episode_starts != self.episode_lengths)[0][0])
            raise DataError(
                f"episode length {self.episode_lengths[bad]} != dataset_to_index - dataset_from_index "
                f"({ends[bad]} - {self.episode_starts[bad]}): file={meta / 'episodes'}, episode={bad}"
            )
        self.episode_tasks = [list(r.get("tasks") or []) for r in rows]
        tasks_path = meta / "tasks.parquet"
        if not tasks_path.is_file():
            raise DataError(f"missing LeRobot metadata file: file={tasks_path}")
        t = pq.read_table(tasks_path).to_pydict()
        names = t.get("task") or t.get("__index_level_0__")
        if names is None:
            raise DataError(f"tasks.parquet has no 'task' column (columns: {sorted(t)}): file={tasks_path}")
        self.tasks = {int(i): str(n) for i, n in zip(t["task_index"], names)}
        stats_path = meta / "stats.json"
        self.stats = json.loads(stats_path.read_text()) if stats_path.is_file() else {}
        self._episode_meta = rows

    @property
    def num_episodes(self) -> int:
        return int(self.episode_lengths.size)

    @property
    def num_frames(self) -> int:
        return int(self.episode_lengths.sum())

    def feature(self, name: str) -> dict[str, Any]:
        """The ``info.json`` entry of feature ``name``; a missing one is a ``DataError`` listing those present."""
        if name not in self.features:
            raise DataError(
                f"missing LeRobot feature {name!r} (features: {sorted(self.features)}): "
                f"file={self.info_path}, key={name}"
            )
        return self.features[name]

    def feature_shape(self, name: str) -> tuple[int, ...]:
        """Per-frame shape as stored: (H, W, C) for images and videos (LeRobot's ``names`` tell the order)."""
        f = self.feature(name)
        shape = tuple(int(s) for s in f["shape"])
        if f["dtype"] in ("video", "image"):
            names = list(f.get("names") or [])
            if names[:1] == ["channels"] or (len(shape) == 3 and shape[0] == 3 and shape[2] != 3):
                shape = (shape[1], shape[2], shape[0])
        return shape

    def episode_of(self, frame: int) -> int:
        """The episode position (0..num_episodes-1) holding global frame ``frame``."""
        e = int(np.searchsorted(self.episode_ends, frame, side="right"))
        if not 0 <= frame < self.num_frames or e >= self.num_episodes:
            raise DataError(f"frame {frame} outside [0, {self.num_frames}): file={self.root}")
        return e

    def _episode_loc(self, episode: int, key: str | None = None) -> str:
        return where(path=self.root, key=key, episode=int(self.episode_index[episode]))

    # ----------------------------------------------------------------- files
    def data_file(self, episode: int) -> pathlib.Path:
        """The parquet file that holds ``episode``'s rows."""
        if self.v3:
            m = self._episode_meta[episode]
            rel = self.info["data_path"].format(
                chunk_index=m["data/chunk_index"], file_index=m["data/file_index"]
            )
        else:
            ep = int(self.episode_index[episode])
            chunk = ep // int(self.info.get("chunks_size", 1000))
            rel = self.info["data_path"].format(episode_chunk=chunk, episode_index=ep)
        return self.root / rel

    def video_file(self, episode: int, key: str) -> tuple[pathlib.Path, float]:
        """(mp4 file, offset in s of the episode's first frame in it) of video feature ``key``."""
        if self.v3:
            m = self._episode_meta[episode]
            try:
                chunk, fidx = m[f"videos/{key}/chunk_index"], m[f"videos/{key}/file_index"]
                offset = float(m[f"videos/{key}/from_timestamp"])
            except KeyError as err:
                raise DataError(
                    f"episode metadata has no {err.args[0]!r}: {self._episode_loc(episode, key)}"
                ) from None
            rel = self.info["video_path"].format(video_key=key, chunk_index=chunk, file_index=fidx)
            return self.root / rel, offset
        ep = int(self.episode_index[episode])
        chunk = ep // int(self.info.get("chunks_size", 1000))
        rel = self.info["video_path"].format(episode_chunk=chunk, video_key=key, episode_index=ep)
        return self.root / rel, 0.0

    def _table(self, path: pathlib.Path) -> dict[str, Any]:
        """The parquet file's columns (pyarrow), its first global index and row count; LRU-cached."""
        with self._tables_lock:
            entry = self._tables.get(path)
            if entry is not None:
                self._tables.move_to_end(path)
                return entry
        if not path.is_file():
            raise DataError(f"missing LeRobot data file: file={path}")
        try:
            table = pq.read_table(path)
        except Exception as err:
            raise DataError(f"cannot read parquet ({type(err).__name__}: {err}): file={path}") from err
        if "index" not in table.column_names:
            raise DataError(f"parquet has no 'index' column (columns: {table.column_names}): file={path}")
        index = table.column("index").to_numpy().astype(np.int64)
        if index.size and np.any(np.diff(index) != 1):
            raise DataError(f"parquet 'index' column is not contiguous: file={path}")
        entry = {
            "table": table,
            "first": int(index[0]) if index.size else 0,
            "rows": int(index.size),
            "np": {},
        }
        with self._tables_lock:
            self._tables[path] = entry
            while len(self._tables) > self.max_open_files:
                self._tables.popitem(last=False)
        return entry

    @property
    def num_open_files(self) -> int:
        return len(self._tables)

    # ----------------------------------------------------------------- reading
    def _rows(self, episode: int, lo: int, hi: int) -> tuple[dict[str, Any], int, int]:
        start, end = int(self.episode_starts[episode]), int(self.episode_ends[episode])
        if not start <= lo <= hi <= end:
            raise DataError(
                f"frames [{lo}, {hi}) outside the episode's [{start}, {end}): {self._episode_loc(episode)}"
            )
        path = self.data_file(episode)
        entry = self._table(path)
        r0, r1 = lo - entry["first"], hi - entry["first"]
        if r0 < 0 or r1 > entry["rows"]:
            raise DataError(
                f"frames [{lo}, {hi}) are not in the data file (it holds [{entry['first']}, "
                f"{entry['first'] + entry['rows']})): file={path}, episode={int(self.episode_index[episode])}"
            )
        return entry, r0, r1

    def _numeric(self, entry: dict[str, Any], name: str, path: pathlib.Path, episode: int) -> np.ndarray:
        cached = entry["np"].get(name)
        if cached is not None:
            return cached
        table = entry["table"]
        if name not in table.column_names:
            raise DataError(
                f"missing LeRobot feature {name!r} in the data file (columns: {table.column_names}): "
                f"file={path}, key={name}, episode={int(self.episode_index[episode])}"
            )
        f = self.features.get(name, {"dtype": str(table.schema.field(name).type), "shape": [1]})
        shape = tuple(int(s) for s in f["shape"])
        dtype = f["dtype"]
        try:
            out = _column_numpy(table.column(name), shape, "string" if dtype == "string" else dtype)
        except (ValueError, TypeError, pa.ArrowException) as err:
            raise DataError(
                f"column does not hold per-frame shape {shape} of dtype {dtype} ({err}): file={path}, key={name}, "
                f"episode={int(self.episode_index[episode])}"
            ) from err
        if shape == (1,) and name in BOOKKEEPING:
            out = out.reshape(-1)
        entry["np"][name] = out
        return out

    def read(self, name: str, lo: int, hi: int) -> np.ndarray:
        """Feature ``name`` at global frames [lo, hi), all within one episode (see the module docstring)."""
        episode = self.episode_of(lo) if hi > lo else self.episode_of(max(lo - 1, 0))
        f = self.feature(name) if name not in BOOKKEEPING else {"dtype": "int64"}
        if f["dtype"] == "video":
            return self._read_video(name, episode, lo, hi)
        entry, r0, r1 = self._rows(episode, lo, hi)
        path = self.data_file(episode)
        if f["dtype"] == "image":
            return self._read_images(entry, name, path, episode, r0, r1)
        return self._numeric(entry, name, path, episode)[r0:r1]

    def timestamps(self, lo: int, hi: int) -> np.ndarray:
        """The ``timestamp`` column at global frames [lo, hi) of one episode (s, from the episode's start)."""
        return np.asarray(self.read("timestamp", lo, hi), np.float64).reshape(-1)

    def _read_video(self, name: str, episode: int, lo: int, hi: int) -> np.ndarray:
        path, offset = self.video_file(episode, name)
        ts = self.timestamps(lo, hi) + offset
        try:
            frames = self.videos.decode(path, ts)
        except DataError as err:
            raise DataError(
                f"{err}, key={name}, episode={int(self.episode_index[episode])}, frames=[{lo}, {hi})"
            ) from err
        expect = self.feature_shape(name)
        if frames.shape[1:] != expect:
            raise DataError(
                f"decoded frames have shape {frames.shape[1:]}, info.json says {expect}: file={path}, key={name}, "
                f"episode={int(self.episode_index[episode])}"
            )
        return frames

    def _read_images(
        self, entry: dict[str, Any], name: str, path: pathlib.Path, episode: int, r0: int, r1: int
    ) -> np.ndarray:
        import imagecodecs

        table = entry["table"]
        if name not in table.column_names:
            raise DataError(
                f"missing LeRobot feature {name!r} in the data file: file={path}, key={name}, "
                f"episode={int(self.episode_index[episode])}"
            )
        col = table.column(name).slice(r0, r1 - r0).combine_chunks()
        blobs = col.field("bytes").to_pylist() if pa.types.is_struct(col.type) else col.to_pylist()
        out = []
        for k, b in enumerate(blobs):
            if b is None:
                raise DataError(
                    f"embedded image is empty: file={path}, key={name}, episode={int(self.episode_index[episode])}, "
                    f"step={r0 + k}"
                )
            img = imagecodecs.imread(b)
            if img.ndim == 2:
                img = np.repeat(img[..., None], 3, axis=-1)
            out.append(np.ascontiguousarray(img[..., :3]).astype(np.uint8, copy=False))
        return np.stack(out) if out else np.zeros((0, *self.feature_shape(name)), np.uint8)

    def task_strings(self, lo: int, hi: int) -> np.ndarray:
        """The task string of each global frame [lo, hi) of one episode, as ``<U``."""
        idx = np.asarray(self.read("task_index", lo, hi), np.int64).reshape(-1)
        missing = sorted(set(idx.tolist()) - set(self.tasks))
        if missing:
            ep = int(self.episode_index[self.episode_of(lo)])
            raise DataError(f"task_index {missing} not in the tasks table: file={self.root}, episode={ep}")
        return np.array([self.tasks[int(i)] for i in idx], dtype=str)

    def close(self) -> None:
        """Close open videos and drop cached tables."""
        self.videos.close()
        with self._tables_lock:
            self._tables.clear()
