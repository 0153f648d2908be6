"""The policy's compiled sampler: the trainer's batch form -> a normalised unified action chunk.

One ``jax.jit`` of ``batch_observation`` (``models/observation.py``, the training step's own model inputs) followed by
``VLA.sample_actions`` (prefix + tactile KV cache filled once, the action expert per Euler step). The model state is
an argument, not closed over, so the executable embeds no weights; each new input signature (tree structure,
shapes, dtypes) is lowered and compiled ahead of time once and cached. One function serves both paths: a call
with a previous chunk (real-time chunking, ``models/rtc.py``) is keyed also by its static ``RTCSettings``; a call
without one (``prev`` None) traces and compiles the plain sampler, unchanged.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ftp1_jax.models import observation
from ftp1_jax.models import rtc as rtc_lib

logger = logging.getLogger(__name__)


def signature(tree: Any) -> tuple:
    """The compile key of an input tree: its structure and every leaf's shape and dtype."""
    leaves, treedef = jax.tree.flatten(tree)
    return (str(treedef), tuple((tuple(np.shape(x)), np.asarray(x).dtype.str) for x in leaves))


class Sampler:
    """``sampler(batch, noise)``: batch (the trainer's numeric form, B rows) and noise (B, H, A) -> (B, H, A)
    normalised unified actions (numpy), with the compile time of this call in ms (0 when cached). ``graphdef`` /
    ``state`` are the split model (the state is an argument of the compiled function)."""

    def __init__(self, model: nnx.Module, *, num_steps: int, unroll: int | bool, precompute: bool, seed: int):
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, found {num_steps}")
        self.cfg = model.cfg
        self.num_steps, self.unroll, self.precompute = int(num_steps), unroll, bool(precompute)
        self.graphdef, self.state = nnx.split(model)
        self._rng = jax.random.key(seed)
        self._compiled: dict[tuple, Any] = {}
        self.trace_count = 0  # how often the sample function was traced (one per new input signature)
        shape = (1, self.cfg.action_horizon, self.cfg.action_dim)
        self._noise_fn = jax.jit(lambda key: jax.random.normal(key, shape, jnp.float32))
        self._sample_fn = jax.jit(self._sample, static_argnums=(4,))

    def draw_noise(self) -> np.ndarray:
        """(1, H, A) float32 initial noise from the sampler's key, split once per call."""
        self._rng, key = jax.random.split(self._rng)
        return np.asarray(self._noise_fn(key))

    def _sample(
        self,
        state: nnx.State,
        batch: dict[str, jax.Array],
        noise: jax.Array,
        prev: rtc_lib.PrevChunk | None,
        rtc: rtc_lib.RTCSettings | None,
    ) -> jax.Array:
        """noise (B, H, A) -> (B, H, A) actions; ``prev`` None (``rtc`` then None too) traces the plain sampler,
        with no VJP (``VLA.denoise`` branches on ``prev`` in Python)."""
        self.trace_count += 1
        model = nnx.merge(self.graphdef, state)
        obs = observation.batch_observation(batch, self.cfg)
        return model.sample_actions(
            jax.random.key(0),
            obs,
            num_steps=self.num_steps,
            noise=noise,
            unroll=self.unroll,
            precompute=self.precompute,
            prev=prev,
            rtc=rtc,
        )

    def __call__(
        self,
        batch: dict[str, np.ndarray],
        noise: np.ndarray,
        prev: rtc_lib.PrevChunk | None = None,
        rtc: rtc_lib.RTCSettings | None = None,
    ) -> tuple[np.ndarray, float]:
        """(B, H, A) normalised actions and the compile time in ms. ``prev`` (numpy leaves, B rows) and ``rtc``:
        sample the chunk that continues a previous one (``models/rtc.py``); None: the plain sampler."""
        rtc = None if prev is None else rtc or rtc_lib.RTCSettings()
        sig, args = (signature((batch, noise, prev)), rtc), (self.state, batch, noise, prev)
        fn, compile_ms = self._compiled.get(sig), 0.0
        if fn is None:
            t0 = time.perf_counter()
            fn = self._compiled[sig] = self._sample_fn.lower(*args, rtc).compile()
            compile_ms = (time.perf_counter() - t0) * 1e3
            logger.info("compiled the sample function for a new input signature in %.0f ms", compile_ms)
        return np.asarray(fn(*args)), compile_ms

    @property
    def num_compiled(self) -> int:
        """Number of input signatures compiled so far."""
        return len(self._compiled)
