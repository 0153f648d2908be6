"""Real-time chunking (RTC): the previous chunk a new chunk continues, and the guidance weights of the sampler.

Two published ways to sample chunk k+1 while chunk k still executes (docs/realtime.md):

- **inference-time RTC** (arXiv 2506.07339, ``mode="guided"``): the first ``delay`` rows (those that execute while the
  new chunk is computed) are frozen to the previous chunk's; the overlap beyond them is pulled towards the previous
  chunk by inpainting guidance on the flow (a vector-Jacobian product through the denoised estimate, inside the
  compiled step); the rows the previous chunk does not cover are free. No retraining.
- **training-time RTC** (arXiv 2512.05964, ``mode="prefix"``): the model was trained with ``model.rtc_prefix`` to
  condition on a clean action prefix; at inference the first ``delay`` rows are the previous chunk's, marked as the
  prefix, and the rest is sampled with the plain Euler step (no guidance, no added cost).

Convention (the sampler's, openpi's): t = 1 is noise, t = 0 is data; x_t = t·noise + (1 - t)·actions; v ≈ noise -
actions, so the denoised estimate at t is x̂_0 = x_t - t·v.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

MODES = ("guided", "prefix")
SCHEDULES = ("exp", "linear", "ones", "zeros")


@dataclasses.dataclass(frozen=True)
class RTCSettings:
    """Static settings of a real-time-chunking sample (part of the compile key).

    mode: ``"guided"`` (inference-time RTC) or ``"prefix"`` (training-time RTC, a model trained with
    ``rtc_prefix``); max_guidance: the cap beta on the guidance weight (the paper's 5); schedule: the soft
    weights of the overlap rows past the frozen ones (``"exp"``, the paper's; ``"linear"``; ``"ones"``;
    ``"zeros"``: frozen rows only).
    """

    mode: str = "guided"
    max_guidance: float = 5.0
    schedule: str = "exp"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"RTC mode: expected one of {MODES}, found {self.mode!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"RTC schedule: expected one of {SCHEDULES}, found {self.schedule!r}")
        if not (isinstance(self.max_guidance, int | float) and math.isfinite(self.max_guidance)):
            raise ValueError(f"RTC max_guidance: expected a finite number, found {self.max_guidance!r}")
        if self.max_guidance < 0:
            raise ValueError(f"RTC max_guidance: expected >= 0, found {self.max_guidance}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PrevChunk:
    """The previous chunk as the new chunk's sampler sees it (traced arrays, B rows).

    actions [B, H, A]: the previous chunk in the new chunk's time frame and normalised model space (row i is the
    previous chunk's row for the same control step; rows past ``overlap`` are ignored); delay [B] int32: the
    leading rows that execute before the new chunk arrives, frozen to ``actions``; overlap [B] int32 (>= delay):
    rows of ``actions`` that are defined; dim_mask [B, A] float32: the action dims the previous chunk defines
    (1; frozen and guided) or leaves free (0).
    """

    actions: jax.Array
    delay: jax.Array
    overlap: jax.Array
    dim_mask: jax.Array


def frozen_rows(delay: jax.Array, horizon: int) -> jax.Array:
    """[B, H] bool: row i < delay[b] (the rows frozen to the previous chunk). delay [B] int."""
    return jnp.arange(horizon)[None, :] < jnp.asarray(delay)[:, None]


def guidance_weights(delay: jax.Array, overlap: jax.Array, horizon: int, schedule: str) -> jax.Array:
    """[B, H] float32 soft mask W of arXiv 2506.07339 (eq. 5): 1 on rows i < delay, a decay on delay <= i <
    overlap, 0 from ``overlap`` on. ``"exp"``: c·(e^c - 1)/(e - 1) with c = (overlap - i)/(overlap - delay + 1);
    ``"linear"``: c; ``"ones"``: 1; ``"zeros"``: 0. delay, overlap [B] int."""
    if schedule not in SCHEDULES:
        raise ValueError(f"RTC schedule: expected one of {SCHEDULES}, found {schedule!r}")
    i = jnp.arange(horizon, dtype=jnp.float32)[None, :]
    d = jnp.asarray(delay, jnp.float32)[:, None]
    o = jnp.asarray(overlap, jnp.float32)[:, None]
    c = jnp.clip((o - i) / jnp.maximum(o - d + 1.0, 1.0), 0.0, 1.0)
    if schedule == "exp":
        soft = c * jnp.expm1(c) / math.expm1(1.0)
    elif schedule == "linear":
        soft = c
    elif schedule == "ones":
        soft = jnp.ones_like(c)
    else:
        soft = jnp.zeros_like(c)
    w = jnp.where(i < o, soft, 0.0)
    return jnp.where(i < d, 1.0, w).astype(jnp.float32)


def guidance_scale(t: jax.Array, max_guidance: float) -> jax.Array:
    """min(beta, (1 - tau) / (tau · r²)) with tau = 1 - t (the paper's time) and r² = (1 - tau)² / (tau² + (1 -
    tau)²): in this convention ((1 - t)² + t²) / ((1 - t)·t); beta at t = 1 (pure noise). t: a scalar."""
    t = jnp.asarray(t, jnp.float32)
    tau = 1.0 - t
    safe = jnp.where((tau > 0) & (t > 0), tau * t, 1.0)
    raw = (tau * tau + t * t) / safe
    return jnp.where((tau > 0) & (t > 0), jnp.minimum(max_guidance, raw), max_guidance)
