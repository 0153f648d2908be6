"""Exponential moving average of the trainable parameters, kept beside them (same sharding)."""

from __future__ import annotations

from typing import Any

import jax


def ema_update(ema: Any, params: Any, decay: float) -> Any:
    """ema <- decay * ema + (1 - decay) * params, leaf by leaf (any matching pytrees)."""
    return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p.astype(e.dtype), ema, params)
