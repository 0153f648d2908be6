"""Analytic matmul FLOP counts of FTP-1's sampling and training (the numbers docs/performance.md divides by time).

Counted: every weight matmul (2 FLOPs per multiply-add, tokens × weight size) and the two attention matmuls
(QKᵀ and PV: 4·T·S·N·H per layer). Not counted: norms, activations, softmax, RoPE, the patch/conv embeddings of
non-image paths (all small). Convolutions of image patch embeddings are counted as their matmul.
"""

from __future__ import annotations

import dataclasses

from ftp1_jax.models.config import ModelConfig
from ftp1_jax.models.gemma import GemmaConfig


@dataclasses.dataclass(frozen=True)
class Counts:
    prefix: float  # SigLIP + VLM prefix pass
    tactile: float  # T3 encoders + trunk + tactile expert
    suffix_step: float  # one action-expert denoising step against the cache

    def sampling(self, steps: int) -> float:
        return self.prefix + self.tactile + steps * self.suffix_step


def _gemma_layer_weights(c: GemmaConfig) -> int:
    return (
        c.num_heads * c.width * c.head_dim * 2
        + 2 * c.num_kv_heads * c.width * c.head_dim
        + 3 * c.width * c.mlp_dim
    )


def _gemma(c: GemmaConfig, tokens: int, keys: int) -> float:
    per_layer = 2 * tokens * _gemma_layer_weights(c) + 4 * tokens * keys * c.num_heads * c.head_dim
    return float(c.depth * per_layer)


def _vit(width: int, depth: int, mlp: int, tokens: int, patch_in: int) -> float:
    block = 2 * tokens * (4 * width * width + 2 * width * mlp) + 4 * tokens * tokens * width
    return float(depth * block + 2 * tokens * patch_in * width)


def model_flops(
    cfg: ModelConfig, *, batch: int = 1, prompt_len: int | None = None, image_pads: int = 0
) -> Counts:
    """Per-call FLOPs for ``batch`` observations of ``len(cfg.image_keys)`` cameras, a prompt of ``prompt_len``
    tokens (default max_token_len) and ``image_pads`` tactile image areas (T3 path); 48 tactile slots."""
    s = cfg.siglip
    prompt = cfg.token_len if prompt_len is None else prompt_len
    img_tokens = s.num_patches
    siglip = len(cfg.image_keys) * (
        _vit(s.width, s.depth, s.mlp_dim, img_tokens, s.patch_size**2 * 3)
        + 2 * img_tokens * s.width * cfg.vlm.width
    )
    t_prefix = len(cfg.image_keys) * img_tokens + prompt
    prefix = siglip + _gemma(cfg.vlm, t_prefix, t_prefix)
    tactile = 0.0
    if cfg.variant == "ftp1":
        patch, enc, trk = cfg.t3["patch"], cfg.t3_encoder, cfg.t3_trunk
        pad_tokens = (224 // patch) ** 2 + 1
        encoder = _vit(enc.width, enc.depth, enc.mlp_dim, pad_tokens, patch**2 * 3)
        trunk = _vit(trk.width, trk.depth, trk.mlp_dim, pad_tokens, 0)
        per_pad = encoder + trunk
        tactile = image_pads * per_pad + _gemma(cfg.tactile_expert, 48, 48)
    keys = t_prefix + (48 if cfg.variant == "ftp1" else 0) + cfg.action_horizon
    suffix = _gemma(cfg.action_expert, cfg.action_horizon, keys)
    suffix += 2 * cfg.action_horizon * 2 * cfg.action_dim * cfg.action_expert.width
    return Counts(prefix=batch * prefix, tactile=batch * tactile, suffix_step=batch * suffix)


def train_step_flops(cfg: ModelConfig, *, batch: int, image_pads: int = 0, remat: bool = True) -> float:
    """One training step: the joint forward (prefix + tactile + one suffix), backward (2×), and with full remat one
    more forward (4× forward in all)."""
    c = model_flops(cfg, batch=batch, image_pads=image_pads)
    forward = c.prefix + c.tactile + c.suffix_step
    return (4.0 if remat else 3.0) * forward
