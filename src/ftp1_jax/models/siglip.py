"""SigLIP vision tower (big_vision ViT, as pi0 uses it) in Flax NNX.

Patch conv and learned position embedding in float32, then pre-LN encoder blocks (MHSA + GELU MLP, LayerNorm eps
1e-6) stacked on a leading axis, a final LayerNorm, no pooling, and a ``head`` Dense into the LLM width.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from ftp1_jax.models.layer_stack import make_stacked
from ftp1_jax.models.layer_stack import scan_stacked
from ftp1_jax.shared import array_typing as at

# Widths/depths/mlp/heads of the big_vision ViT family (Table 2 of arXiv 2106.04560, plus "mu" for tests).
_VIT_SIZES = {
    "mu": (32, 1, 128, 2),
    "Ti": (192, 12, 768, 3),
    "S": (384, 12, 1536, 6),
    "M": (512, 12, 2048, 8),
    "B": (768, 12, 3072, 12),
    "L": (1024, 24, 4096, 16),
    "So400m": (1152, 27, 4304, 16),
    "H": (1280, 32, 5120, 16),
}


@dataclasses.dataclass(frozen=True, slots=True)
class SiglipConfig:
    """Geometry of the vision tower. ``num_classes`` is the output (LLM) width of the ``head`` projection."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    patch_size: int = 14
    image_size: int = 224

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2


def get_siglip_config(variant: str | dict | SiglipConfig, image_size: int = 224, **overrides) -> SiglipConfig:
    """``"So400m/14"``-style names (size/patch) or explicit fields; ``overrides`` (e.g. depth=2) win."""
    if isinstance(variant, SiglipConfig):
        return dataclasses.replace(variant, **overrides) if overrides else variant
    if isinstance(variant, dict):
        return SiglipConfig(**{"image_size": image_size, **variant, **overrides})
    size, _, patch = variant.partition("/")
    if size not in _VIT_SIZES:
        raise ValueError(f"unknown SigLIP size {size!r} in {variant!r}; expected one of {sorted(_VIT_SIZES)}")
    width, depth, mlp_dim, heads = _VIT_SIZES[size]
    fields = dict(width=width, depth=depth, mlp_dim=mlp_dim, num_heads=heads, image_size=image_size)
    if patch:
        fields["patch_size"] = int(patch)
    fields.update(overrides)
    return SiglipConfig(**fields)


class MultiHeadAttention(nnx.Module):
    """Self-attention with per-head q/k/v kernels [D, N, H] and output [N, H, D], all with biases."""

    def __init__(self, width: int, num_heads: int, *, rngs: nnx.Rngs):
        head_dim = width // num_heads
        init = nnx.initializers.xavier_uniform(in_axis=-3, out_axis=(-2, -1))
        out_init = nnx.initializers.xavier_uniform(in_axis=(-3, -2), out_axis=-1)
        self.query = _Dense((width, num_heads, head_dim), (num_heads, head_dim), init, rngs=rngs)
        self.key = _Dense((width, num_heads, head_dim), (num_heads, head_dim), init, rngs=rngs)
        self.value = _Dense((width, num_heads, head_dim), (num_heads, head_dim), init, rngs=rngs)
        self.out = _Dense((num_heads, head_dim, width), (width,), out_init, rngs=rngs)

    @at.typecheck
    def __call__(self, x: at.Float[at.Array, "b t d"]) -> at.Float[at.Array, "b t d"]:
        """x: [B, T, D] -> [B, T, D]."""
        q = self.query("BTD,DNH->BTNH", x)
        k = self.key("BSD,DNH->BSNH", x)
        v = self.value("BSD,DNH->BSNH", x)
        q = q / jnp.sqrt(q.shape[-1]).astype(q.dtype)
        logits = jnp.einsum("BTNH,BSNH->BNTS", q, k, preferred_element_type=jnp.float32)
        probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
        encoded = jnp.einsum("BNTS,BSNH->BTNH", probs, v)
        return self.out("BTNH,NHD->BTD", encoded)


class _Dense(nnx.Module):
    """A kernel of arbitrary shape applied by einsum, plus a bias over the output axes."""

    def __init__(
        self,
        kernel_shape: tuple[int, ...],
        bias_shape: tuple[int, ...],
        init: nnx.Initializer,
        *,
        rngs: nnx.Rngs,
    ):
        self.kernel = nnx.Param(init(rngs.params(), kernel_shape, jnp.float32))
        self.bias = nnx.Param(jnp.zeros(bias_shape, jnp.float32))

    def __call__(self, eqn: str, x: jax.Array) -> jax.Array:
        return jnp.einsum(eqn, x, self.kernel[...].astype(x.dtype)) + self.bias[...].astype(x.dtype)


class EncoderBlock(nnx.Module):
    """Pre-LN transformer block: x + MHSA(LN(x)), then x + MLP(LN(x)) with tanh-GELU."""

    def __init__(self, cfg: SiglipConfig, dtype: str, *, rngs: nnx.Rngs):
        ln = dict(epsilon=1e-6, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
        dense = dict(
            dtype=dtype,
            param_dtype=jnp.float32,
            kernel_init=nnx.initializers.xavier_uniform(),
            bias_init=nnx.initializers.normal(stddev=1e-6),
            rngs=rngs,
        )
        self.norm1 = nnx.LayerNorm(cfg.width, **ln)
        self.attn = MultiHeadAttention(cfg.width, cfg.num_heads, rngs=rngs)
        self.norm2 = nnx.LayerNorm(cfg.width, **ln)
        self.fc1 = nnx.Linear(cfg.width, cfg.mlp_dim, **dense)
        self.fc2 = nnx.Linear(cfg.mlp_dim, cfg.width, **dense)

    @at.typecheck
    def __call__(self, x: at.Float[at.Array, "b t d"]) -> at.Float[at.Array, "b t d"]:
        """x: [B, T, D] -> [B, T, D]."""
        x = x + self.attn(self.norm1(x))
        return x + self.fc2(jax.nn.gelu(self.fc1(self.norm2(x))))


class Siglip(nnx.Module):
    """Images [B, H, W, 3] in [-1, 1] -> tokens [B, P, out_width] (P = (H/patch)·(W/patch))."""

    def __init__(
        self,
        cfg: SiglipConfig,
        out_width: int,
        *,
        dtype: str = "float32",
        remat_policy: str = "nothing_saveable",
        rngs: nnx.Rngs,
    ):
        self.cfg = cfg
        self.dtype = dtype
        self.remat_policy = remat_policy
        p = cfg.patch_size
        self.patch_embed = nnx.Conv(
            3, cfg.width, (p, p), strides=(p, p), padding="VALID", param_dtype=jnp.float32, rngs=rngs
        )
        self.pos_embed = nnx.Param(
            nnx.initializers.normal(stddev=cfg.width**-0.5)(rngs.params(), (1, cfg.num_patches, cfg.width))
        )
        self.blocks = make_stacked(lambda r: EncoderBlock(cfg, dtype, rngs=r), cfg.depth, rngs)
        self.final_norm = nnx.LayerNorm(
            cfg.width, epsilon=1e-6, dtype=dtype, param_dtype=jnp.float32, rngs=rngs
        )
        self.head = nnx.Linear(
            cfg.width,
            out_width,
            dtype=dtype,
            param_dtype=jnp.float32,
            kernel_init=nnx.initializers.zeros,
            rngs=rngs,
        )

    @at.typecheck
    def __call__(self, images: at.Float[at.Array, "b height width 3"]) -> at.Float[at.Array, "b p d"]:
        """images: [B, H, W, 3] float in [-1, 1] -> [B, P, out_width] in the compute dtype."""
        x = self.patch_embed(images.astype(jnp.float32))
        b, h, w, c = x.shape
        x = x.reshape(b, h * w, c)
        if x.shape[1] != self.pos_embed.shape[1]:
            raise ValueError(
                f"image of {images.shape[1]}x{images.shape[2]} gives {x.shape[1]} patches, but the position embedding "
                f"has {self.pos_embed.shape[1]} (image_size={self.cfg.image_size}, patch={self.cfg.patch_size})"
            )
        x = (x + self.pos_embed[...]).astype(self.dtype)
        x, _ = scan_stacked(self.blocks, lambda blk, x, _: (blk(x), None), x, remat_policy=self.remat_policy)
        return self.head(self.final_norm(x))
