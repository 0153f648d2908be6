"""Compute per-domain normalisation statistics, streamed (memory does not grow with the dataset).

What is computed (FTP-1 ``generate_norm_stats`` with ``independent_norm_mode="all"``):

- ``state``: per-dim mean/std over every row of every sample, without the mask;
- ``actions``: per-dim mean/std over the rows where the action mask is 1 (padded rows included); a dim with
  no valid row gets mean 0, std 1;
- non-image tactile: per element of the per-area shape, pooled over areas, frames, both hands and every
  group with the same ``<sensor>_<type>_<shape>`` key;
- image tactile (after the loader's 224x224 resize): per-channel mean/std of ``x/255*2-1`` over every pixel,
  stored with ``"input_preprocess": "div255_mul2_minus1"``; ``binary``: ``"ignore"``;
- any std with |std| <= 1e-8 or non-finite becomes 1 (population std, float64).

Moments are merged with Chan's parallel update in float64, so the result equals a two-pass numpy
computation to ~1e-12 relative (FTP-1 accumulates tactile in float32; its image channel stats differ from
exact ones by ~1e-3). Quantile mode keeps a fixed-size uniform reservoir of rows per key (exact while a key
has fewer rows than the reservoir) and takes q01/q99 from it; constant dims get q01-0.5 / q99+0.5.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from collections.abc import Iterable
from typing import Any

import numpy as np

from ftp1_jax.data.config import DataConfig
from ftp1_jax.data.config import DomainConfig
from ftp1_jax.data.normalize import IMAGE_PREPROCESS
from ftp1_jax.data.normalize import NormStats
from ftp1_jax.data.normalize import group_names
from ftp1_jax.data.normalize import stats_file_names
from ftp1_jax.data.source import DomainSource
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.shared.files import atomic_write_text

STD_FLOOR = 1e-8


@dataclasses.dataclass
class Moments:
    """Running count/mean/M2 per element of ``shape`` (float64)."""

    shape: tuple[int, ...]
    count: np.ndarray = None  # type: ignore[assignment]
    mean: np.ndarray = None  # type: ignore[assignment]
    m2: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.count = np.zeros(self.shape)
        self.mean = np.zeros(self.shape)
        self.m2 = np.zeros(self.shape)

    def update(self, x: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Add rows ``x`` (K, *shape); ``mask`` (K, *shape) selects valid entries (None = all)."""
        x = np.asarray(x, dtype=np.float64)
        if mask is None:
            n_b = np.full(self.shape, float(x.shape[0]))
            if x.shape[0] == 0:
                return
            mean_b = x.mean(axis=0)
            m2_b = ((x - mean_b) ** 2).sum(axis=0)
        else:
            w = (np.asarray(mask) > 0).astype(np.float64)
            n_b = w.sum(axis=0)
            safe = np.where(n_b > 0, n_b, 1.0)
            mean_b = (x * w).sum(axis=0) / safe
            m2_b = (((x - mean_b) ** 2) * w).sum(axis=0)
        n = self.count + n_b
        safe_n = np.where(n > 0, n, 1.0)
        delta = mean_b - self.mean
        self.mean = self.mean + delta * n_b / safe_n
        self.m2 = self.m2 + m2_b + delta**2 * self.count * n_b / safe_n
        self.count = n

    def finalize(self, *, empty_mean: float = 0.0) -> dict[str, np.ndarray]:
        """{"mean", "std"}; elements without data get mean ``empty_mean``, std 1; tiny/non-finite std -> 1."""
        has = self.count > 0
        mean = np.where(has, self.mean, empty_mean)
        std = np.sqrt(np.where(has, self.m2 / np.where(has, self.count, 1.0), 1.0))
        std = np.where((np.abs(std) <= STD_FLOOR) | ~np.isfinite(std), 1.0, std)
        return {"mean": mean, "std": std}


class Reservoir:
    """Uniform reservoir of up to ``capacity`` rows (per element masks allowed) for quantiles."""

    def __init__(self, shape: tuple[int, ...], capacity: int, seed: int):
        self.shape, self.capacity = shape, capacity
        self.rows = np.empty((capacity, *shape))
        self.valid = np.zeros((capacity, *shape), dtype=bool)
        self.seen = 0
        self.rng = np.random.default_rng(seed)

    def update(self, x: np.ndarray, mask: np.ndarray | None = None) -> None:
        x = np.asarray(x, dtype=np.float64)
        m = np.ones(x.shape, dtype=bool) if mask is None else np.asarray(mask) > 0
        k = x.shape[0]
        direct = max(0, min(k, self.capacity - self.seen))
        if direct:
            self.rows[self.seen : self.seen + direct] = x[:direct]
            self.valid[self.seen : self.seen + direct] = m[:direct]
        if direct < k:  # Algorithm R, vectorised: row g replaces slot U(0, g] if it is < capacity
            g = self.seen + np.arange(direct, k)
            slots = self.rng.integers(0, g + 1)
            keep = slots < self.capacity
            self.rows[slots[keep]] = x[direct:][keep]
            self.valid[slots[keep]] = m[direct:][keep]
        self.seen += k

    def finalize(self) -> dict[str, np.ndarray]:
        n = min(self.seen, self.capacity)
        rows, valid = self.rows[:n], self.valid[:n]
        flat_r = rows.reshape(n, -1)
        flat_v = valid.reshape(n, -1)
        q01 = np.full(flat_r.shape[1], -0.5)
        q99 = np.full(flat_r.shape[1], 0.5)
        for j in range(flat_r.shape[1]):
            col = flat_r[flat_v[:, j], j]
            if col.size:
                q01[j], q99[j] = np.quantile(col, [0.01, 0.99])
        same = np.isclose(q01, q99, atol=STD_FLOOR)
        q01[same] -= 0.5
        q99[same] += 0.5
        return {"q01": q01.reshape(self.shape), "q99": q99.reshape(self.shape)}


class StatsAccumulator:
    """Streams un-normalised examples of one norm domain into FTP-1-format statistics."""

    def __init__(self, norm_type: str = "zscore", *, reservoir: int = 100_000, seed: int = 0):
        if norm_type not in ("zscore", "quantile"):
            raise ValueError(f"norm_type must be 'zscore' or 'quantile', found {norm_type!r}")
        self.norm_type = norm_type
        self.reservoir, self.seed = reservoir, seed
        self.acc: dict[str, Any] = {}
        self.masks: dict[str, bool] = {}
        self.kinds: dict[str, str] = {}

    def _get(self, key: str, shape: tuple[int, ...]) -> Any:
        if key not in self.acc:
            self.acc[key] = (
                Moments(shape)
                if self.norm_type == "zscore"
                else Reservoir(shape, self.reservoir, self.seed + len(self.acc))
            )
        return self.acc[key]

    def add(self, example: dict[str, Any]) -> None:
        """Add one un-normalised flat example's (``DomainSource.raw``) ``state`` (T, 120) rows, ``actions``
        (H, 120) rows where ``action_mask`` (H, 120) is 1, and ``tactile/<group>`` (T, N, *D) arrays."""
        state, actions = example["state"], example["actions"]
        self._get("state", (state.shape[-1],)).update(state)
        self._get("actions", (actions.shape[-1],)).update(actions, example["action_mask"])
        for name in group_names(example):
            arr = example[f"tactile/{name}"]
            ttype = example[f"tactile_type/{name}"]
            shape = tuple(arr.shape[2:])
            key = TactileSensor(example[f"tactile_sensor/{name}"], ttype, shape).key
            self.kinds[key] = ttype
            if ttype == "binary":
                continue
            if ttype == "image":
                pix = arr.reshape(-1, arr.shape[-1]).astype(np.float64) / 255.0 * 2.0 - 1.0
                self._get("tactile/" + key, (arr.shape[-1],)).update(pix)
            else:
                self._get("tactile/" + key, shape).update(arr.reshape(-1, *shape))

    def finalize(self) -> NormStats:
        """The per-domain ``NormStats`` (state, actions, tactile)."""
        params: dict[str, Any] = {"tactile": {}}
        norm_dim: dict[str, Any] = {"tactile": {}}
        data_dim: dict[str, Any] = {"tactile": {}}
        for key, kind in self.kinds.items():
            if kind == "binary":
                params["tactile"][key] = "ignore"
                last = int(key.rsplit("_", 1)[-1])
            else:
                acc = self.acc["tactile/" + key]
                p = acc.finalize()
                if kind == "image":
                    n = float(np.max(acc.count)) if isinstance(acc, Moments) else float(acc.seen)
                    p = dict(p, input_preprocess=IMAGE_PREPROCESS) if n >= 2 else "image_norm"
                params["tactile"][key] = p
                last = acc.shape[-1]
            norm_dim["tactile"][key] = list(range(last))
            data_dim["tactile"][key] = last
        for key in ("state", "actions"):
            if key in self.acc:
                params[key] = self.acc[key].finalize()
                norm_dim[key] = list(range(self.acc[key].shape[0]))
                data_dim[key] = self.acc[key].shape[0]
        return NormStats(self.norm_type, False, params, norm_dim, data_dim)


def stats_entries(domains: Iterable[DomainConfig]) -> dict[str, DomainConfig]:
    """Per norm domain, the entry FTP-1 computes stats on: the highest ``use_trajectory_ratio``, first on ties."""
    out: dict[str, DomainConfig] = {}
    for d in domains:
        best = out.get(d.norm_domain)
        if best is None or d.use_trajectory_ratio > best.use_trajectory_ratio:
            out[d.norm_domain] = d
    return out


def tactile_input_config(data_config: DataConfig) -> dict[str, dict[str, Any]]:
    """FTP-1's ``tactile_input_config.json``: per entry, per tactile key of its first sample,
    ``{"shape": [T, N, *D], "function_areas": [...], "sensor": str, "type": str}``."""
    from ftp1_jax.data.mixture import resolve_domains

    spec = data_config.sample_spec()
    out: dict[str, dict[str, Any]] = {}
    for entry in resolve_domains(data_config):
        src = DomainSource(entry, spec, None, load_images=False)
        if not len(src):
            continue
        raw = src.raw(0)
        out[entry.name] = {
            k: {
                "shape": list(raw[f"tactile/{k}"].shape),
                "function_areas": raw[f"tactile_area/{k}"].tolist(),
                "sensor": raw[f"tactile_sensor/{k}"],
                "type": raw[f"tactile_type/{k}"],
            }
            for k in group_names(raw)
        }
    return out


def compute_norm_stats(
    data_config: DataConfig,
    out_dir: str | pathlib.Path,
    *,
    sample_ratio: float = 1.0,
    reservoir: int = 100_000,
    progress: bool = False,
) -> dict[str, pathlib.Path]:
    """Write ``<out_dir>/<norm_domain>/independent_norm_stats_all_t0_<type>.json`` per norm domain, the
    (empty, mode ``all``) ``share_norm_stats_all_t0_<type>.json`` and ``tactile_input_config.json``. ``sample_ratio`` < 1 uses every
    ``round(1/sample_ratio)``-th frame. Every file is written atomically (temporary name, then rename), the
    share file last. Returns {norm_domain: file}."""
    from ftp1_jax.data.mixture import resolve_domains

    if data_config.norm_mode != "all":
        raise NotImplementedError(
            f"norm_mode {data_config.norm_mode!r}: only 'all' is computed (loading any mode works)"
        )
    if not 0 < sample_ratio <= 1:
        raise ValueError(f"sample_ratio must be in (0, 1], found {sample_ratio}")
    out_dir = pathlib.Path(out_dir)
    spec = data_config.sample_spec()
    ind_name, share_name = stats_file_names("all", data_config.norm_time_dim, data_config.norm_type)
    written: dict[str, pathlib.Path] = {}
    for norm_domain, entry in stats_entries(resolve_domains(data_config)).items():
        src = DomainSource(entry, spec, None, load_images=False)
        acc = StatsAccumulator(data_config.norm_type, reservoir=reservoir, seed=data_config.seed)
        stride = max(1, round(1.0 / sample_ratio))
        for i in range(0, len(src), stride):
            acc.add(src.raw(i))
            if progress and i % 1000 == 0:
                print(f"{norm_domain}: {i}/{len(src)}", flush=True)
        path = out_dir / norm_domain / ind_name
        acc.finalize().save(path)
        written[norm_domain] = path
    atomic_write_text(
        out_dir / "tactile_input_config.json", json.dumps(tactile_input_config(data_config), indent=4)
    )
    # Written last: the loader takes an existing share file to mean the whole set is there.
    NormStats.empty(data_config.norm_type, data_config.norm_time_dim).save(out_dir / share_name)
    return written
