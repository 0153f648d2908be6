"""FTP-1's additions to the VLA: the tactile path (48 MTTS slot tokens) and proprioception through adaRMS.

- ``ftp1``: :class:`TactileParts` tokens feed a third (tactile) expert; the action expert's adaRMS condition is
  ``[LN(mean_T state_encoder(state)) | LN(time condition)]`` (:func:`proprio_condition`; width 2·W_a; LayerNorms
  without affine, eps 1e-5).
- ``tactile_vla``: the same tactile tokens, projected to the VLM width by ``TactileParts.to_vlm``, join the prefix
  (no tactile expert).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from flax import nnx

from ftp1_jax.embodiment.schema import unique_sensors
from ftp1_jax.models import tactile as tactile_lib
from ftp1_jax.models.observation import Observation
from ftp1_jax.models.tactile_encoders import StateEncoder

if TYPE_CHECKING:  # annotations only: ModelConfig.create builds the VLA, which imports this module
    from ftp1_jax.models.config import ModelConfig

PROPRIO_LN_EPS = 1e-5


def bank_config(cfg: ModelConfig) -> tactile_lib.TactileBankConfig:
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


class TactileParts(tactile_lib.TactileEncoderBank):
    """The VLA's tactile path (FTP-1 and Tactile-VLA): the encoder bank of ``bank_config(cfg)``, computing in the
    model dtype with float32 parameters, plus for ``tactile_vla`` the projection ``to_vlm`` (D_t -> W_vlm).

    The VLA holds it as ``tactile``, so the bank's parameters keep their paths (``tactile/encoders/<key>/...``,
    ``tactile/area_embedding``, ``tactile/unified_proj``, ``tactile/shared_image_trunk``) and the projection is
    ``tactile/to_vlm/{kernel (D_t, W_vlm), bias}``.
    """

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        if not cfg.has_tactile:
            raise ValueError(
                f"TactileParts: variant {cfg.variant!r} has no tactile path (ftp1 or tactile_vla)"
            )
        super().__init__(bank_config(cfg), dtype=jnp.dtype(cfg.dtype), rngs=rngs)
        self.into_prefix = cfg.variant == "tactile_vla"
        self.to_vlm = nnx.Linear(cfg.tactile_width, cfg.vlm.width, rngs=rngs) if self.into_prefix else None

    @property
    def out_width(self) -> int:
        """Width D of ``tokens``' output: the VLM width for tactile_vla, else the token width D_t."""
        return self.to_vlm.out_features if self.into_prefix else self.config.token_dim

    def tokens(self, obs: Observation) -> tuple[jax.Array, jax.Array]:
        """The 48 slot tokens [B, 48, D] (D = ``out_width``) and their validity [B, 48] bool of ``obs.tactile``;
        invalid slots are exactly 0, and an observation without tactile groups gives 48 invalid zero slots."""
        groups = dict(obs.tactile)
        if not groups:
            b, s = obs.batch_size, self.config.num_slots
            return jnp.zeros((b, s, self.out_width), self.dtype), jnp.zeros((b, s), bool)
        tokens, valid = self(groups)
        if self.into_prefix:
            tokens = jnp.where(valid[..., None], self.to_vlm(tokens), 0)
        return tokens, valid


def build_state_encoder(cfg: ModelConfig, rngs: nnx.Rngs) -> StateEncoder:
    """FTP-1's Fourier state MLP feeding the adaRMS condition (also a pi05 model's with ``adarms_state_input``):
    state [..., S] -> [..., W_a], S = ``cfg.state_dim`` (default the action dim)."""
    return StateEncoder(
        cfg.state_dim or cfg.action_dim, cfg.action_expert.width, fourier_dim=cfg.fourier_dim, rngs=rngs
    )


def _layer_norm(x: jax.Array) -> jax.Array:
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + PROPRIO_LN_EPS)


def proprio_condition(state_features: jax.Array, time_cond: jax.Array) -> jax.Array:
    """[LN(mean over time of state_features) | LN(time_cond)]: state_features [B, T, W_a] (the state encoder's
    output), time_cond [..., B, W_a] (leading axes, e.g. sampler steps, share the state half) -> [..., B, 2·W_a]
    float32."""
    if state_features.ndim != 3:
        raise ValueError(
            f"proprio_condition: expected state features [B, T, W], found shape {tuple(state_features.shape)}"
        )
    state_emb = _layer_norm(jnp.mean(state_features.astype(jnp.float32), axis=1))
    state_emb = jnp.broadcast_to(state_emb, time_cond.shape[:-1] + state_emb.shape[-1:])
    return jnp.concatenate([state_emb, _layer_norm(time_cond.astype(jnp.float32))], axis=-1)
