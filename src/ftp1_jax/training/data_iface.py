"""The contract between the trainer and the data pipeline.

The project's `DataConfig` is read by `ftp1_jax.data.loader.make_train_iterator(config, layout)`; another data
section provides `make_train_iterator(layout: BatchLayout) -> BatchIterator` (both return a `BatchIterator`).
Each `next(it)` returns this process's share of one global step: a dict of numpy arrays whose leading dim is
`layout.num_local_devices * layout.local_batch_size`; rows [i*B, (i+1)*B) go to this process's i-th device
(mesh order) and all come from one domain. Required keys: `domain_id` int32[rows], `tactile_present/<key>`
bool[rows] for every sensor with an encoder, plus whatever the model's `compute_loss` reads.
`get_state()` returns a JSON-able dict describing the position after the batches served so far; `set_state`
restores it. Optional: `domain_names` (sequence indexed by domain id) and `norm_stats()` (JSON-able dict,
saved with every checkpoint and export), and `skipped_samples` (int: samples left out as bad so far; logged
as `skipped_samples` in metrics.jsonl).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any
from typing import Protocol

import numpy as np

from ftp1_jax.data.errors import DataError


@dataclasses.dataclass(frozen=True)
class BatchLayout:
    num_devices: int  # global
    num_local_devices: int  # this process's
    local_batch_size: int  # rows per device
    process_index: int
    process_count: int
    seed: int


class BatchIterator(Protocol):
    """What the trainer draws its batches from. An iterator may also have ``close()`` (worker processes, threads):
    the trainer calls it when the run ends."""

    def __next__(self) -> dict[str, np.ndarray]: ...

    def get_state(self) -> dict[str, Any]: ...

    def set_state(self, state: dict[str, Any]) -> None: ...


def check_batch(batch: Mapping[str, np.ndarray], layout: BatchLayout, step: int) -> np.ndarray:
    """Validate a host batch against `layout`; returns the domain id of each local device, int[num_local]."""
    rows = layout.num_local_devices * layout.local_batch_size
    if "domain_id" not in batch:
        raise KeyError(f"step {step}: the batch has no 'domain_id' (keys: {sorted(batch)})")
    for key, value in batch.items():
        if np.shape(value)[:1] != (rows,):
            raise ValueError(
                f"step {step}: batch[{key!r}] has shape {np.shape(value)}; expected leading dim {rows} "
                f"({layout.num_local_devices} local devices x {layout.local_batch_size} rows)"
            )
    dom = np.asarray(batch["domain_id"]).reshape(layout.num_local_devices, layout.local_batch_size)
    mixed = np.flatnonzero((dom != dom[:, :1]).any(axis=1))
    if mixed.size:
        raise ValueError(
            f"step {step}: local devices {mixed.tolist()} got rows from several domains {dom[mixed[0]].tolist()}; each device's rows must share one domain"
        )
    return dom[:, 0]


def check_finite(
    batch: Mapping[str, np.ndarray], layout: BatchLayout, step: int, names: Sequence[str] | None = None
) -> None:
    """Raise `DataError` if a float array of a host batch holds NaN or inf, naming the key, the step, the
    local devices and their domains, and the rows' `data_index` when the batch carries one."""
    for key, value in batch.items():
        arr = np.asarray(value)
        if arr.dtype.kind != "f":
            continue
        bad = ~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1) if arr.ndim else ~np.isfinite(arr)
        if not bad.any():
            continue
        rows = np.flatnonzero(bad)
        devices = sorted({int(r) // layout.local_batch_size for r in rows})
        dom = np.asarray(batch["domain_id"])[rows] if "domain_id" in batch else None
        domains = (
            sorted(
                {
                    (str(names[d]) if names is not None and 0 <= d < len(names) else f"domain_{d}")
                    for d in dom.tolist()
                }
            )
            if dom is not None
            else []
        )
        index = (
            f", data_index {np.asarray(batch['data_index'])[rows].tolist()[:8]}"
            if "data_index" in batch
            else ""
        )
        raise DataError(
            f"step {step}: batch[{key!r}] has non-finite values in rows {rows.tolist()[:8]} (local devices "
            f"{devices}, domain(s) {domains}{index})"
        )
