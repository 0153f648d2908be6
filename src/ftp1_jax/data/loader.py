"""The trainer's data loader: the Grain pipeline of a ``DataConfig`` in the trainer's one-dict-per-step form.

``make_train_iterator(config, layout)`` is what ``ftp1_jax.training.train`` calls for a ``DataConfig`` (the
contract is ``training/data_iface.py``; openpi's ``training/data_loader.py`` has the same job). It sits above
``pipeline`` (one-domain device batches, Grain) and ``trainer_batch`` (the stacked form, which serving also uses
and which needs no Grain).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ftp1_jax.data.config import DataConfig
from ftp1_jax.data.pipeline import DomainBatchIterator
from ftp1_jax.data.pipeline import make_domain_batch_iterator
from ftp1_jax.data.trainer_batch import build_schema
from ftp1_jax.data.trainer_batch import stack_device_batches


class StackedBatchIterator:
    """The trainer's ``BatchIterator``: ``next`` gives one stacked dict per step (module docstring)."""

    def __init__(self, inner: DomainBatchIterator):
        self.inner = inner
        self.tactile, self.cams = build_schema([s[0] for s in inner.sources])
        self.domain_names = [s.domain.name for s in inner.sources]

    def __iter__(self) -> StackedBatchIterator:
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        return stack_device_batches(next(self.inner), self.tactile, self.cams)

    @property
    def skipped_samples(self) -> int:
        """Samples the inner iterator left out under ``on_bad_sample="skip"`` (logged by the trainer)."""
        return self.inner.skipped_samples

    def get_state(self) -> dict[str, Any]:
        return self.inner.get_state()

    def set_state(self, state: dict[str, Any]) -> None:
        self.inner.set_state(state)

    def close(self) -> None:
        """Stop the inner iterator's read-ahead (its worker processes, when ``data.num_workers > 0``)."""
        self.inner.close()

    def norm_stats(self) -> dict[str, Any]:
        """{norm_domain: [per-domain stats JSON, shared stats JSON]} (FTP-1 format), for checkpoints/exports."""
        out: dict[str, Any] = {}
        for s in self.inner.sources:
            if s.stats is not None:
                out.setdefault(s.domain.norm_domain, [x.to_json() for x in s.stats])
        return out


def make_train_iterator(config: DataConfig, layout: Any) -> StackedBatchIterator:
    """The trainer's iterator (``ftp1_jax.training.data_iface``): a ``StackedBatchIterator`` whose ``next`` is
    this process's share of one global step (``layout.num_local_devices`` one-domain blocks of
    ``layout.local_batch_size`` rows), with ``get_state``/``set_state``, ``domain_names``, ``norm_stats()``."""
    inner = make_domain_batch_iterator(
        config,
        batch_size=layout.local_batch_size,
        seed=layout.seed,
        process_index=layout.process_index,
        process_count=layout.process_count,
        local_devices=layout.num_local_devices,
    )
    return StackedBatchIterator(inner)
