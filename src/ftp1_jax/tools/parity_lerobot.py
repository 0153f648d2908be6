"""LeRobot parity: every frame of ``<fixture>/dataset`` as our reader decodes it, by global index.

    python -m ftp1_jax.tools.parity lerobot --fixture DIR --out PRED.npz

Reads only ``DIR/dataset`` (a LeRobot v2.1 or v3.0 dataset; never the fixture's reference arrays). Writes one
array per feature under its LeRobot name, frames stacked in global-index order: numbers as stored
((N, *shape), the stored dtype), ``video`` and ``image`` features as (N, H, W, 3) uint8; plus ``episode_index``,
``frame_index``, ``index``, ``task_index`` (int64), ``timestamp`` (float32, s) and ``task`` (the frame's task, ``<U``). Any LeRobot dataset can be checked
this way against lerobot's own decoding (``tests/data/lerobot_fixtures/make_fixtures.py`` writes that side).
"""

from __future__ import annotations

import pathlib

import numpy as np

from ftp1_jax.data.lerobot_format import BOOKKEEPING
from ftp1_jax.data.lerobot_format import LeRobotDataset


def read_all(ds: LeRobotDataset) -> dict[str, np.ndarray]:
    """Every feature (and ``episode_index``, ``frame_index``, ``index``, ``task``) over all frames of ``ds``."""
    names = [n for n in ds.features if n not in BOOKKEEPING] + list(BOOKKEEPING)
    parts: dict[str, list[np.ndarray]] = {n: [] for n in [*names, "task"]}
    for e in range(ds.num_episodes):
        lo, hi = int(ds.episode_starts[e]), int(ds.episode_ends[e])
        for n in names:
            parts[n].append(np.asarray(ds.read(n, lo, hi)))
        parts["task"].append(ds.task_strings(lo, hi))
    out = {n: np.concatenate(v, 0) for n, v in parts.items() if v}
    for n in ("episode_index", "frame_index", "index", "task_index"):
        out[n] = out[n].astype(np.int64).reshape(-1)
    out["timestamp"] = out["timestamp"].reshape(-1)
    return out


def run(fixture: pathlib.Path, out: pathlib.Path) -> dict[str, np.ndarray]:
    """Read ``fixture/dataset`` and write ``out`` (npz); returns the arrays."""
    ds = LeRobotDataset(pathlib.Path(fixture) / "dataset")
    try:
        arrays = read_all(ds)
    finally:
        ds.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, **arrays)
    return arrays
