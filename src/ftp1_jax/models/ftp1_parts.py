"""FTP-1's additions to the VLA: the tactile encoder bank (48 MTTS slots) and proprioception through adaRMS.

- ``ftp1``: tactile tokens feed a third (tactile) expert; the action expert's adaRMS condition is
  ``[LN(mean_T state_encoder(state)) | LN(time condition)]`` (width 2·W_a; LayerNorms without affine, eps 1e-5).
- ``tactile_vla``: the same tactile tokens, projected to the VLM width, join the prefix (no tactile expert).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from ftp1_jax.embodiment.schema import unique_sensors
from ftp1_jax.models import tactile as tactile_lib
from ftp1_jax.models.tactile_encoders import StateEncoder

PROPRIO_LN_EPS = 1e-5


def bank_config(cfg) -> tactile_lib.TactileBankConfig:
    """The tactile bank geometry of a ModelConfig (encoders from ``cfg.tactile_sensors``, T3 sizes from
    ``cfg.t3_encoder`` / ``cfg.t3_trunk``)."""
    return tactile_lib.TactileBankConfig(
        token_dim=cfg.tactile_width,
        specs=unique_sensors(cfg.tactile_sensors),
        fourier_dim=cfg.fourier_dim,
        patch_size=cfg.t3["patch"],
        image_encoder=cfg.t3_encoder,
        trunk=cfg.t3_trunk,
        shared_trunk=bool(cfg.tactile_shared_trunk),
    )


def build_tactile_parts(cfg, rngs: nnx.Rngs) -> dict[str, nnx.Module]:
    """The VLA's tactile submodules, in creation order: ``tactile`` (encoder bank), ``state_encoder`` and, for
    tactile_vla, ``tactile_to_vlm``. The VLA assigns them itself (their parameter paths are these names)."""
    # Compute in the model dtype (bfloat16 for the GPU configs); parameters stay float32 like every other module.
    parts: dict[str, nnx.Module] = {
        "tactile": tactile_lib.TactileEncoderBank(bank_config(cfg), dtype=jnp.dtype(cfg.dtype), rngs=rngs)
    }
    parts["state_encoder"] = build_state_encoder(cfg, rngs)
    if cfg.variant == "tactile_vla":
        parts["tactile_to_vlm"] = nnx.Linear(cfg.tactile_width, cfg.vlm.width, rngs=rngs)
    return parts


def build_state_encoder(cfg, rngs: nnx.Rngs) -> StateEncoder:
    """FTP-1's Fourier state MLP feeding the adaRMS condition (also a pi05 model's with ``adarms_state_input``)."""
    return StateEncoder(
        cfg.state_dim or cfg.action_dim, cfg.action_expert.width, fourier_dim=cfg.fourier_dim, rngs=rngs
    )


def tactile_tokens(model: nnx.Module, obs) -> tuple[jax.Array, jax.Array]:
    """The 48 slot tokens [B, 48, D] (D_t, or the VLM width for tactile_vla) and their validity [B, 48]."""
    groups = dict(obs.tactile)
    if not groups:
        b = obs.batch_size
        width = model.cfg.tactile_width
        tokens, valid = (
            jnp.zeros((b, tactile_lib.NUM_TACTILE_SLOTS, width)),
            jnp.zeros((b, tactile_lib.NUM_TACTILE_SLOTS), bool),
        )
    else:
        tokens, valid = model.tactile(groups)
    if model.cfg.variant == "tactile_vla":
        tokens = jnp.where(valid[..., None], model.tactile_to_vlm(tokens), 0)
    return tokens, valid


def _layer_norm(x: jax.Array) -> jax.Array:
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + PROPRIO_LN_EPS)


def proprio_condition(model: nnx.Module, obs, time_cond: jax.Array) -> jax.Array:
    """[LN(mean over time of state_encoder(state)) | LN(time_cond)]: state [B, S] or [B, T, S], time_cond
    [..., B, W_a] (leading axes, e.g. sampler steps, share the state half) -> [..., B, 2·W_a]."""
    state = obs.state if obs.state.ndim == 3 else obs.state[:, None, :]
    state_emb = _layer_norm(jnp.mean(model.state_encoder(state.astype(jnp.float32)), axis=1))
    state_emb = jnp.broadcast_to(state_emb, time_cond.shape[:-1] + state_emb.shape[-1:])
    return jnp.concatenate([state_emb, _layer_norm(time_cond.astype(jnp.float32))], axis=-1)
