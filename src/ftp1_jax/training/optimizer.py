"""AdamW with FTP-1's (PyTorch's) semantics, as an optax transformation.

- Global-norm clipping of the (device-averaged) gradients, then AdamW with decoupled weight decay.
- Parameters that received no gradient in a step (`touched=False`) are skipped entirely, as PyTorch's AdamW
  skips parameters whose `.grad` is None: their value, first and second moments and their own step count
  stay bit-identical, and no weight decay is applied to them.
- Every leaf has its own step count for bias correction (PyTorch's per-parameter `state["step"]`), so a
  sensor encoder seen in few steps is bias-corrected by the number of updates it actually got.
- The learning rate follows the global step: linear warmup, then cosine decay to the final lr.

State (a plain dict, so checkpoints stay portable): {"step": int32[], "count": int32[] per leaf,
"mu": like params in ``OptimizerConfig.mu_dtype`` (float32 unless set), "nu": f32 like params}.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax

from ftp1_jax.shared import params_io
from ftp1_jax.training import paths as _paths
from ftp1_jax.training.config import OptimizerConfig
from ftp1_jax.training.config import ScheduleConfig


def make_schedule(cfg: ScheduleConfig, num_train_steps: int) -> optax.Schedule:
    """lr(step): linear warmup from peak/(warmup+1) to `peak_lr`, cosine to `decay_lr` at `decay_steps`."""
    decay_steps = cfg.decay_steps or num_train_steps
    if decay_steps <= cfg.warmup_steps:
        raise ValueError(
            f"schedule.decay_steps ({decay_steps}) must exceed schedule.warmup_steps ({cfg.warmup_steps})"
        )
    return optax.warmup_cosine_decay_schedule(
        init_value=cfg.peak_lr / (cfg.warmup_steps + 1),
        peak_value=cfg.peak_lr,
        warmup_steps=cfg.warmup_steps,
        decay_steps=decay_steps,
        end_value=cfg.decay_lr,
    )


def global_norm(tree: Any) -> jax.Array:
    """sqrt(sum of squares) over all leaves, in float32; scalar."""
    leaves = jax.tree.leaves(tree)
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in leaves))


def weight_decay_mask(params: Mapping[str, Any], cfg: OptimizerConfig) -> dict[str, Any]:
    """Nested dict of Python bools: True where weight decay applies."""
    patterns = _paths.compile_patterns(cfg.no_weight_decay, "optimizer.no_weight_decay")
    _paths.check_patterns_used(params_io.flatten(params, sep="/"), patterns, "optimizer.no_weight_decay")
    return _paths.map_with_path(lambda p, _: not _paths.matches_any(p, patterns), params)


def adamw(
    cfg: OptimizerConfig, schedule: optax.Schedule, decay_mask: Mapping[str, Any]
) -> optax.GradientTransformationExtraArgs:
    """Clip + AdamW; `update(grads, state, params, touched=tree of bool[])` returns updates to add."""

    mu_dtype = jnp.dtype(cfg.mu_dtype)
    if mu_dtype not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.bfloat16)):
        raise ValueError(f"optimizer.mu_dtype must be 'float32' or 'bfloat16', found {cfg.mu_dtype!r}")

    def init(params: Any) -> dict[str, Any]:
        return {
            "step": jnp.zeros((), jnp.int32),
            "count": jax.tree.map(lambda _: jnp.zeros((), jnp.int32), params),
            "mu": jax.tree.map(lambda p: jnp.zeros(p.shape, mu_dtype), params),
            "nu": jax.tree.map(lambda p: jnp.zeros(p.shape, jnp.float32), params),
        }

    def update(
        grads: Any, state: dict[str, Any], params: Any = None, *, touched: Any = None, **_: Any
    ) -> tuple[Any, dict[str, Any]]:
        if params is None:
            raise ValueError("adamw.update needs params (decoupled weight decay)")
        if touched is None:
            touched = jax.tree.map(lambda _: jnp.asarray(True), grads)
        norm = global_norm(grads)
        scale = jnp.where(norm > cfg.clip_global_norm, cfg.clip_global_norm / norm, 1.0)
        lr = schedule(state["step"])

        def leaf(g, p, mu, nu, count, used, decay):
            g = g.astype(jnp.float32) * scale
            new_count = count + used.astype(jnp.int32)
            new_mu = cfg.b1 * mu.astype(jnp.float32) + (1.0 - cfg.b1) * g
            new_nu = cfg.b2 * nu + (1.0 - cfg.b2) * jnp.square(g)
            c = jnp.maximum(new_count, 1).astype(jnp.float32)
            mu_hat = new_mu / (1.0 - cfg.b1**c)
            nu_hat = new_nu / (1.0 - cfg.b2**c)
            step = mu_hat / (jnp.sqrt(nu_hat) + cfg.eps)
            if decay:
                step = step + cfg.weight_decay * p.astype(jnp.float32)
            upd = (-lr * step).astype(p.dtype)
            return (
                jnp.where(used, upd, jnp.zeros_like(upd)),
                jnp.where(used, new_mu.astype(mu.dtype), mu),
                jnp.where(used, new_nu, nu),
                new_count,
            )

        out = jax.tree.map(leaf, grads, params, state["mu"], state["nu"], state["count"], touched, decay_mask)
        is_out = lambda x: isinstance(x, tuple)  # noqa: E731
        pick = lambda i: jax.tree.map(lambda t: t[i], out, is_leaf=is_out)  # noqa: E731
        new_state = {"step": state["step"] + 1, "count": pick(3), "mu": pick(1), "nu": pick(2)}
        return pick(0), new_state

    return optax.GradientTransformationExtraArgs(init, update)


def apply_updates(params: Any, updates: Any, touched: Any) -> Any:
    """params + updates where touched; untouched leaves are returned as they were (bit for bit)."""
    return jax.tree.map(lambda p, u, t: jnp.where(t, p + u, p), params, updates, touched)
