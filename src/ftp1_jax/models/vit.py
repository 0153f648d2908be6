"""timm-style ViT pieces used by T3 and FTP-1's image tactile path (Flax NNX).

- :class:`ViTBlock`: timm ``Block`` (pre-norm LayerNorm -> fused-qkv attention -> proj, LayerNorm -> MLP
  with exact GELU), no LayerScale, no drop-path.
- :class:`T3SensorEncoder`: T3's per-sensor ``ViTEncoder`` (patch-16 conv, CLS + learned ``pos_embed``,
  blocks with LayerNorm eps 1e-6, no final norm and no head).
- :class:`T3Trunk`: T3's ``TransformerTrunk`` (blocks + final LayerNorm, eps 1e-5) with the three T3 poolings.
- :class:`ViTGeometry`: the one description of such a stack's sizes (``ModelConfig.t3_encoder`` / ``t3_trunk``,
  the tactile bank, the T3 importer's reading of a checkpoint), with ``build_encoder()`` / ``build_trunk()``.

Param trees (``nnx.to_pure_dict``), D width, N heads, H head dim, F MLP width:
``ViTBlock``: ``norm1/{scale,bias} (D,)``, ``attn/qkv/kernel (D,3,N,H)``, ``attn/qkv/bias (3,N,H)``,
``attn/proj/kernel (N,H,D)``, ``attn/proj/bias (D,)``, ``norm2``, ``mlp/fc1/{kernel (D,F), bias}``,
``mlp/fc2/{kernel (F,D), bias}``.
``T3SensorEncoder``: ``cls_token (1,1,D)``, ``pos_embed (1,1+P,D)``, ``patch_embed/{kernel (p,p,C,D), bias}``,
``blocks/<i>/...``. ``T3Trunk``: ``blocks/<i>/...``, ``norm/{scale,bias}``.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
from flax import nnx

ENCODER_LN_EPS = 1e-6
TRUNK_LN_EPS = 1e-5


class FusedQKVAttention(nnx.Module):
    """timm ``Attention`` with a fused qkv projection (rows [q | k | v], each head-major) and bias."""

    def __init__(self, width: int, num_heads: int, *, dtype: jnp.dtype = jnp.float32, rngs: nnx.Rngs):
        if width % num_heads:
            raise ValueError(f"FusedQKVAttention: width {width} is not divisible by num_heads {num_heads}")
        head_dim = width // num_heads
        self.num_heads = num_heads
        self.head_dim = head_dim
        self.dtype = dtype
        self.qkv = nnx.Einsum(
            "BTD,DSNH->BTSNH",
            (width, 3, num_heads, head_dim),
            (3, num_heads, head_dim),
            dtype=dtype,
            param_dtype=jnp.float32,
            kernel_init=nnx.initializers.lecun_normal(),
            rngs=rngs,
        )
        self.proj = nnx.Einsum(
            "BTNH,NHD->BTD",
            (num_heads, head_dim, width),
            (width,),
            dtype=dtype,
            param_dtype=jnp.float32,
            kernel_init=nnx.initializers.lecun_normal(),
            rngs=rngs,
        )

    def __call__(self, x: jax.Array) -> jax.Array:
        """x (B, T, D) -> (B, T, D); unmasked softmax attention, logits and softmax in float32."""
        qkv = self.qkv(x)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        logits = jnp.einsum("BTNH,BSNH->BNTS", q, k, preferred_element_type=jnp.float32)
        logits = logits * (self.head_dim**-0.5)
        probs = jax.nn.softmax(logits, axis=-1).astype(self.dtype)
        out = jnp.einsum("BNTS,BSNH->BTNH", probs, v.astype(self.dtype))
        return self.proj(out)


class Mlp(nnx.Module):
    """timm ``Mlp``: fc1 -> exact (erf) GELU -> fc2."""

    def __init__(self, width: int, hidden: int, *, dtype: jnp.dtype = jnp.float32, rngs: nnx.Rngs):
        self.fc1 = nnx.Linear(width, hidden, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
        self.fc2 = nnx.Linear(hidden, width, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """x (..., D) -> (..., D)."""
        return self.fc2(jax.nn.gelu(self.fc1(x), approximate=False))


class ViTBlock(nnx.Module):
    """timm ``Block``: ``x += attn(norm1(x)); x += mlp(norm2(x))``."""

    def __init__(
        self,
        width: int,
        num_heads: int,
        mlp_dim: int,
        *,
        ln_eps: float,
        dtype: jnp.dtype = jnp.float32,
        rngs: nnx.Rngs,
    ):
        self.norm1 = nnx.LayerNorm(width, epsilon=ln_eps, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
        self.attn = FusedQKVAttention(width, num_heads, dtype=dtype, rngs=rngs)
        self.norm2 = nnx.LayerNorm(width, epsilon=ln_eps, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
        self.mlp = Mlp(width, mlp_dim, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """x (B, T, D) -> (B, T, D)."""
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


def _blocks(
    depth: int, width: int, num_heads: int, mlp_dim: int, ln_eps: float, dtype: jnp.dtype, rngs: nnx.Rngs
) -> nnx.List:
    return nnx.List(
        [ViTBlock(width, num_heads, mlp_dim, ln_eps=ln_eps, dtype=dtype, rngs=rngs) for _ in range(depth)]
    )


class T3SensorEncoder(nnx.Module):
    """T3 per-sensor ViT encoder: tokens = blocks([CLS ; patches] + pos_embed); no final norm, no head.

    ``img_size`` (H, W) must be divisible by ``patch_size``; ``pos_embed`` has 1 + (H/p)(W/p) rows, CLS
    first, patches row-major. Images are channels-last (B, H, W, C).
    """

    def __init__(
        self,
        *,
        img_size: tuple[int, int],
        width: int,
        depth: int,
        num_heads: int,
        mlp_dim: int,
        patch_size: int = 16,
        in_chans: int = 3,
        ln_eps: float = ENCODER_LN_EPS,
        dtype: jnp.dtype = jnp.float32,
        rngs: nnx.Rngs,
    ):
        h, w = (int(s) for s in img_size)
        if h % patch_size or w % patch_size:
            raise ValueError(
                f"T3SensorEncoder: image size {h}x{w} is not divisible by the patch size {patch_size}"
            )
        self.img_size = (h, w)
        self.patch_size = patch_size
        self.in_chans = in_chans
        self.width = width
        self.dtype = dtype
        self.num_patches = (h // patch_size) * (w // patch_size)
        self.patch_embed = nnx.Conv(
            in_chans,
            width,
            kernel_size=(patch_size, patch_size),
            strides=(patch_size, patch_size),
            padding="VALID",
            dtype=dtype,
            param_dtype=jnp.float32,
            rngs=rngs,
        )
        self.cls_token = nnx.Param(1e-6 * jax.random.normal(rngs.params(), (1, 1, width), jnp.float32))
        self.pos_embed = nnx.Param(
            0.02 * jax.random.normal(rngs.params(), (1, 1 + self.num_patches, width), jnp.float32)
        )
        self.blocks = _blocks(depth, width, num_heads, mlp_dim, ln_eps, dtype, rngs)

    def embed(self, images: jax.Array) -> jax.Array:
        """images (B, H, W, C) -> (B, 1+P, D): [CLS ; patch tokens] + pos_embed, the input of blocks[0]."""
        expected = (*self.img_size, self.in_chans)
        if tuple(images.shape[1:]) != expected:
            raise ValueError(
                f"T3SensorEncoder: expected images (B, {expected[0]}, {expected[1]}, {expected[2]}) "
                f"channels-last, found {tuple(images.shape)}"
            )
        x = self.patch_embed(images.astype(self.dtype))
        b = x.shape[0]
        x = x.reshape(b, -1, self.width)
        cls = jnp.broadcast_to(self.cls_token[...].astype(self.dtype), (b, 1, self.width))
        return jnp.concatenate([cls, x], axis=1) + self.pos_embed[...].astype(self.dtype)

    def __call__(self, images: jax.Array) -> jax.Array:
        """images (B, H, W, C) -> tokens (B, 1+P, D) after the last block (no norm)."""
        x = self.embed(images)
        for block in self.blocks:
            x = block(x)
        return x


class T3Trunk(nnx.Module):
    """T3 ``TransformerTrunk``: ViT blocks + final LayerNorm (eps 1e-5 as torch's default)."""

    def __init__(
        self,
        *,
        width: int,
        depth: int,
        num_heads: int,
        mlp_dim: int,
        ln_eps: float = TRUNK_LN_EPS,
        dtype: jnp.dtype = jnp.float32,
        rngs: nnx.Rngs,
    ):
        self.width = width
        self.blocks = _blocks(depth, width, num_heads, mlp_dim, ln_eps, dtype, rngs)
        self.norm = nnx.LayerNorm(width, epsilon=ln_eps, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)

    def __call__(self, x: jax.Array, pooling: Literal["none", "cls", "global"] = "none") -> jax.Array:
        """x (B, T, D) -> pooling 'none': norm(blocks(x)) (B, T, D); 'cls': that at token 0 (B, D);
        'global': mean over tokens 1: of blocks(x) BEFORE the norm (B, D), as T3 does."""
        for block in self.blocks:
            x = block(x)
        if pooling == "none":
            return self.norm(x)
        if pooling == "cls":
            return self.norm(x)[:, 0]
        if pooling == "global":
            return x[:, 1:].mean(axis=1)
        raise ValueError(f"T3Trunk: pooling must be 'none', 'cls' or 'global', found {pooling!r}")


@dataclasses.dataclass(frozen=True)
class ViTGeometry:
    """Width D, depth, heads N and MLP width F of a T3 ViT stack. A per-sensor encoder also has its image input
    (``patch_size``, ``in_chans``, ``img_size`` (H, W)); a trunk leaves them None."""

    width: int
    depth: int
    num_heads: int
    mlp_dim: int
    patch_size: int | None = None
    in_chans: int | None = None
    img_size: tuple[int, int] | None = None

    def with_image(self, img_size: tuple[int, int], in_chans: int, patch_size: int) -> ViTGeometry:
        """This stack as an encoder of (H, W) = ``img_size`` images of ``in_chans`` channels in ``patch_size``
        patches."""
        return dataclasses.replace(
            self, patch_size=int(patch_size), in_chans=int(in_chans), img_size=tuple(int(x) for x in img_size)
        )

    def build_encoder(self, *, dtype: jnp.dtype = jnp.float32, rngs: nnx.Rngs) -> T3SensorEncoder:
        """The ``T3SensorEncoder`` of this geometry (its image input must be set: ``with_image``)."""
        missing = [f for f in ("patch_size", "in_chans", "img_size") if getattr(self, f) is None]
        if missing:
            raise ValueError(f"ViTGeometry.build_encoder: {missing} unset in {self}; use with_image(...)")
        return T3SensorEncoder(
            img_size=self.img_size,
            width=self.width,
            depth=self.depth,
            num_heads=self.num_heads,
            mlp_dim=self.mlp_dim,
            patch_size=self.patch_size,
            in_chans=self.in_chans,
            dtype=dtype,
            rngs=rngs,
        )

    def build_trunk(self, *, dtype: jnp.dtype = jnp.float32, rngs: nnx.Rngs) -> T3Trunk:
        """The ``T3Trunk`` of this geometry."""
        return T3Trunk(
            width=self.width,
            depth=self.depth,
            num_heads=self.num_heads,
            mlp_dim=self.mlp_dim,
            dtype=dtype,
            rngs=rngs,
        )

    def to_dict(self) -> dict:
        """The set fields (the T3 conversion report's ``geometry``)."""
        return {
            k: (list(v) if isinstance(v, tuple) else v)
            for k, v in dataclasses.asdict(self).items()
            if v is not None
        }
