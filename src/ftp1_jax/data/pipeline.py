"""Training input pipeline: one Grain source per domain, one domain per device batch, resumable.

Each epoch follows FTP-1's ``DomainBatchSampler``: every entry's indices are shuffled with
``random.Random(seed + epoch + entry)``, cut into batches of ``batch_size`` (a short tail is filled by cycling
its own indices), all batches are shuffled with ``random.Random(seed + epoch)``, and batch ``k`` goes to the
global device slot ``k % world`` (``world = process_count * local_devices``; process p owns slots
``p * local_devices ... + local_devices - 1``). A step hands every device its next batch, so one step
consumes ``world`` batches; an epoch has ``num_batches // world`` steps (the remainder is dropped so every
device steps together).

``next(it)`` returns a **list of ``local_devices`` batches**, each a dict of arrays stacked on a new axis 0
(``state`` (B, T_s, 120) float32, ``actions`` (B, H, 120), ``action_mask`` (B, H, 120), ``images/<cam>``
(B, h, w, 3) uint8, ``tactile/<key>`` (B, T_t, N, *D) float32, ``tactile_area/<key>`` (B, N) int32, string
fields as numpy ``<U`` arrays (B,), ``domain_id`` (B,) int32, ...; keys documented in ``docs/data.md``).
Different devices may hold different domains with different key sets, which is why they are not stacked.

``get_state()`` is a JSON-able dict ``{"epoch", "step", "seed", "world", "entries", "skipped", ...}``;
``set_state`` resumes at exactly the next batch the saved iterator would have produced.

``num_workers > 0`` builds the batches in that many Grain worker processes (``mp_prefetch``), which read them back
in order: the same batches as in process (the example building holds the GIL, so threads do not scale it).
``close()`` stops the workers or threads.

A sample that raises ``DataError`` (a corrupt chunk, NaN, a bad key; the message names dataset, file, key,
episode and step) stops the iterator, unless ``on_bad_sample="skip"``: then it is logged, left out, its row
is filled by cycling the batch's good samples (as FTP-1 fills a short tail), and ``skipped_samples`` counts
it. A batch with no good sample is an error either way.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import random
from collections.abc import Iterator
from collections.abc import Sequence
from typing import Any

import grain

from ftp1_jax.data.config import DataConfig
from ftp1_jax.data.config import DomainConfig
from ftp1_jax.data.errors import DataError
from ftp1_jax.data.mixture import resolve_domains
from ftp1_jax.data.normalize import NormStats
from ftp1_jax.data.normalize import load_domain_stats
from ftp1_jax.data.source import DomainSource
from ftp1_jax.data.trainer_batch import collate

log = logging.getLogger("ftp1_jax.data")


def epoch_batches(
    lengths: Sequence[int], batch_size: int, seed: int, epoch: int
) -> list[tuple[int, list[int]]]:
    """FTP-1's batch plan of one epoch: [(entry, [local indices] * batch_size)], shuffled."""
    batches: list[tuple[int, list[int]]] = []
    for d, n in enumerate(lengths):
        order = list(range(n))
        random.Random(seed + epoch + d).shuffle(order)
        full = (n // batch_size) * batch_size
        for i in range(0, full, batch_size):
            batches.append((d, order[i : i + batch_size]))
        if n % batch_size:
            tail = order[full:]
            batches.append((d, [tail[k % len(tail)] for k in range(batch_size)]))
    random.Random(seed + epoch).shuffle(batches)
    return batches


def load_stats_for(cfg: DataConfig, domains: Sequence[DomainConfig]) -> dict[str, list[NormStats]]:
    """Norm stats per norm domain from ``cfg.norm_stats_dir``.

    For a generated mixture (``root`` empty) without ``norm_stats_dir`` the stats are computed once into
    ``<generated root>/norm_stats``; otherwise an empty ``norm_stats_dir`` is an error.
    """
    if not cfg.norm_stats_dir:
        if cfg.mixture and not cfg.root:
            from ftp1_jax.data.norm_stats import compute_norm_stats

            stats_dir = pathlib.Path(domains[0].path).parent / "norm_stats"
            if not (stats_dir / f"share_norm_stats_all_t0_{cfg.norm_type}.json").exists():
                compute_norm_stats(cfg, stats_dir)
            cfg = dataclasses.replace(cfg, norm_stats_dir=str(stats_dir))
        else:
            raise DataError(
                "DataConfig.norm_stats_dir is empty; run scripts/compute_norm_stats.py first or pass normalize=False"
            )
    out: dict[str, list[NormStats]] = {}
    for d in domains:
        if d.norm_domain not in out:
            out[d.norm_domain] = load_domain_stats(
                cfg.norm_stats_dir,
                d.norm_domain,
                mode=cfg.norm_mode,
                norm_time_dim=cfg.norm_time_dim,
                norm_type=cfg.norm_type,
            )
    return out


class _StepSource:
    """Grain random-access source over the steps of one epoch for this process: element = step index."""

    def __init__(self, plan: list[tuple[int, list[int]]], world: int, first_slot: int, local: int):
        self.plan, self.world, self.first, self.local = plan, world, first_slot, local

    def __len__(self) -> int:
        return len(self.plan) // self.world

    def __getitem__(self, step: int) -> list[tuple[int, list[int]]]:
        base = int(step) * self.world + self.first
        return [self.plan[base + j] for j in range(self.local)]


class _BatchLoader:
    """Step assignment -> (one collated batch per local device, samples skipped); see the module docstring.
    A small picklable object (the sources and the bad-sample rule), so Grain worker processes can run it."""

    def __init__(self, sources: Sequence[DomainSource], on_bad_sample: str):
        self.sources = list(sources)
        self.grain_sources = [grain.MapDataset.source(s) for s in self.sources]
        self.on_bad_sample = on_bad_sample

    def __call__(self, assignment: list[tuple[int, list[int]]]) -> tuple[list[dict], int]:
        out, skipped = [], 0
        for entry, idx in assignment:
            src = self.grain_sources[entry]
            name = self.sources[entry].domain.name
            samples, bad = [], []
            for i in idx:
                try:
                    samples.append(src[i])
                except DataError as err:
                    if self.on_bad_sample == "raise":
                        raise
                    log.warning("skipping bad sample %d of domain %s (on_bad_sample=skip): %s", i, name, err)
                    bad.append((i, err))
            if bad and not samples:
                raise DataError(
                    f"every sample of a batch is bad (domain={name}, indices={idx}); the first: {bad[0][1]}"
                )
            if bad:
                samples = [samples[k % len(samples)] for k in range(len(idx))]
                skipped += len(bad)
            out.append(collate(samples, where=f"domain={name}, indices={idx}"))
        return out, skipped


class DomainBatchIterator(Iterator[list[dict]]):
    """Iterator of per-step lists of one-domain device batches (see the module docstring)."""

    def __init__(
        self,
        sources: Sequence[DomainSource],
        *,
        batch_size: int,
        seed: int,
        process_index: int = 0,
        process_count: int = 1,
        local_devices: int = 1,
        num_threads: int = 0,
        num_workers: int = 0,
        prefetch: int = 2,
        on_bad_sample: str = "raise",
    ):
        if on_bad_sample not in ("raise", "skip"):
            raise ValueError(f"on_bad_sample must be 'raise' or 'skip', found {on_bad_sample!r}")
        if batch_size < 1 or local_devices < 1 or process_count < 1 or not 0 <= process_index < process_count:
            raise ValueError(
                f"bad iterator layout: batch_size={batch_size}, local_devices={local_devices}, "
                f"process_index={process_index}, process_count={process_count}"
            )
        if num_threads < 0 or num_workers < 0:
            raise ValueError(
                f"num_threads and num_workers must be >= 0, found {num_threads} and {num_workers}"
            )
        self.sources = list(sources)
        self._loader = _BatchLoader(self.sources, on_bad_sample)
        self.lengths = [len(s) for s in self.sources]
        if not any(self.lengths):
            raise DataError("no samples in any domain")
        self.batch_size = batch_size
        self.seed = seed
        self.local = local_devices
        self.world = process_count * local_devices
        self.first_slot = process_index * local_devices
        self.num_threads = num_threads
        self.num_workers = num_workers
        self.prefetch = prefetch
        self.on_bad_sample = on_bad_sample
        self.skipped_samples = 0  # samples left out under on_bad_sample="skip", over the whole run
        self.epoch = 0
        self.step = 0
        self._it: Iterator | None = None
        nb = len(epoch_batches(self.lengths, batch_size, seed, 0))
        if nb < self.world:
            raise DataError(f"an epoch has {nb} batches of {batch_size}, fewer than the {self.world} devices")

    @property
    def steps_per_epoch(self) -> int:
        return len(epoch_batches(self.lengths, self.batch_size, self.seed, self.epoch)) // self.world

    def _start(self) -> None:
        plan = epoch_batches(self.lengths, self.batch_size, self.seed, self.epoch)
        ds = grain.MapDataset.source(_StepSource(plan, self.world, self.first_slot, self.local))
        ds = ds[self.step :].map(self._loader)
        if self.num_workers > 0:
            # Worker w builds the batches w, w + n, ...; the iterator reads them back in order, so the batches are
            # the in-process ones. Each epoch (and each set_state) starts fresh workers.
            opts = grain.ReadOptions(
                num_threads=max(1, self.num_threads), prefetch_buffer_size=max(1, self.prefetch)
            )
            mp = grain.MultiprocessingOptions(
                num_workers=self.num_workers, per_worker_buffer_size=max(1, self.prefetch)
            )
            self._it = iter(ds.to_iter_dataset(read_options=opts).mp_prefetch(mp))
        elif self.num_threads > 0:
            opts = grain.ReadOptions(num_threads=self.num_threads, prefetch_buffer_size=max(1, self.prefetch))
            self._it = iter(ds.to_iter_dataset(read_options=opts))
        else:  # in the calling thread; iter(MapDataset) would start Grain's default 16-thread read-ahead
            self._it = (ds[k] for k in range(len(ds)))

    def __next__(self) -> list[dict]:
        while True:
            if self._it is None:
                self._start()
            try:
                batch, skipped = next(self._it)
            except StopIteration:
                self.close()
                self.epoch += 1
                self.step = 0
                continue
            self.step += 1
            self.skipped_samples += skipped
            return batch

    def close(self) -> None:
        """Stop the read-ahead (worker processes and their shared memory, or threads); ``next`` starts it again."""
        it, self._it = self._it, None
        if callable(getattr(it, "close", None)):
            it.close()

    def get_state(self) -> dict[str, Any]:
        """JSON-able position: the next ``next()`` after ``set_state`` of this dict yields the same batch."""
        return {
            "epoch": self.epoch,
            "step": self.step,
            "seed": self.seed,
            "world": self.world,
            "first_slot": self.first_slot,
            "batch_size": self.batch_size,
            "entries": [s.domain.name for s in self.sources],
            "lengths": self.lengths,
            "skipped": self.skipped_samples,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Resume from ``get_state()``; the layout (entries, lengths, batch size, world) must match."""
        for key in ("seed", "world", "first_slot", "batch_size", "entries", "lengths"):
            mine = self.get_state()[key]
            saved = list(state[key]) if isinstance(mine, list) else state[key]
            if saved != mine:
                raise ValueError(
                    f"iterator state does not match this pipeline: {key} saved {state[key]!r}, now {mine!r}"
                )
        self.epoch, self.step = int(state["epoch"]), int(state["step"])
        self.skipped_samples = int(state.get("skipped", 0))  # absent in states saved before it was counted
        self.close()


def make_sources(
    data_config: DataConfig,
    *,
    normalize: bool = True,
    load_images: bool = True,
    stats: dict[str, list[NormStats]] | None = None,
) -> list[DomainSource]:
    """One ``DomainSource`` per (expanded) domain entry of ``data_config``."""
    domains = resolve_domains(data_config)
    if normalize and stats is None:
        stats = load_stats_for(data_config, domains)
    spec = data_config.sample_spec()
    return [
        DomainSource(
            d,
            spec,
            stats[d.norm_domain] if normalize and stats else None,
            domain_id=i,
            load_images=load_images,
            tactile_images_on_device=data_config.tactile_images_on_device,
            cache_chunks=data_config.cache_chunks,
        )
        for i, d in enumerate(domains)
    ]


def make_domain_batch_iterator(
    data_config: DataConfig,
    *,
    batch_size: int,
    seed: int | None = None,
    process_index: int = 0,
    process_count: int = 1,
    local_devices: int = 1,
    normalize: bool = True,
    stats: dict[str, list[NormStats]] | None = None,
) -> DomainBatchIterator:
    """The training iterator for ``data_config``: per step, ``local_devices`` one-domain batches of
    ``batch_size`` (per device). ``seed`` defaults to ``data_config.seed``."""
    sources = make_sources(data_config, normalize=normalize, stats=stats)
    return DomainBatchIterator(
        sources,
        batch_size=batch_size,
        seed=data_config.seed if seed is None else seed,
        process_index=process_index,
        process_count=process_count,
        local_devices=local_devices,
        num_threads=data_config.num_read_threads,
        num_workers=data_config.num_workers,
        prefetch=data_config.prefetch,
        on_bad_sample=data_config.on_bad_sample,
    )
