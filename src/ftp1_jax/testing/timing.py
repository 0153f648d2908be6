"""``time_train_steps``: the one timing of compiled train steps that every training benchmark reports."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from jax.sharding import NamedSharding

from ftp1_jax.training import domain_step
from ftp1_jax.training import init as train_init
from ftp1_jax.training import sharding


@dataclasses.dataclass
class StepTiming:
    """What ``time_train_steps`` measured: seconds to build the state and to compile the step, the wall time of
    each timed step (seconds), and the spec, final state, last metrics and compiled step (for memory analysis)."""

    init_s: float
    compile_s: float
    times: list[float]
    spec: Any
    state: Any
    metrics: dict[str, Any]
    compiled: Any

    @property
    def median_ms(self) -> float:
        return float(np.median(self.times) * 1e3)


def time_train_steps(
    config: Any,
    host_batch: dict[str, np.ndarray],
    *,
    warmup: int = 3,
    iters: int = 20,
    model_factory: Callable | None = None,
) -> StepTiming:
    """Build ``config``'s train state on its mesh, compile its domain-parallel step for ``host_batch`` (this
    process's rows, the trainer's form), run ``warmup`` steps, then time ``iters`` steps one by one (each waits
    for its metrics)."""
    if iters < 1:
        raise ValueError(f"time_train_steps: iters must be >= 1, found {iters}")
    mesh = sharding.make_mesh(config.sharding)
    t0 = time.perf_counter()
    spec, state = train_init.create_state(model_factory or config.model.create, config, mesh)
    jax.block_until_ready(state)
    init_s = time.perf_counter() - t0
    batch_sh = NamedSharding(mesh, sharding.batch_spec())
    batch = {k: jax.make_array_from_process_local_data(batch_sh, v) for k, v in host_batch.items()}
    step = domain_step.jit_train_step(spec, mesh, state, batch)
    t0 = time.perf_counter()
    compiled = step.lower(state, batch).compile()
    compile_s = time.perf_counter() - t0
    metrics: dict[str, Any] = {}
    for _ in range(warmup):
        state, metrics = compiled(state, batch)
    jax.block_until_ready(metrics)
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        state, metrics = compiled(state, batch)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t)
    return StepTiming(init_s, compile_s, times, spec, state, metrics, compiled)
