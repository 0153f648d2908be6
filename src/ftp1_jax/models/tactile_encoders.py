"""FTP-1's tactile network parts (Flax NNX): the per-type encoders, the shared T3 image trunk with ``image_proj``
and ``unified_proj``. ``models/tactile.py`` assembles them into the 48-slot :class:`TactileEncoderBank`.

- ``image``: a per-sensor T3 ViT (``models/vit.py`` ``T3SensorEncoder``), then :class:`SharedImageTrunk`;
- ``matrix``: :class:`ArrayEncoder` (Fourier channels + CNN);
- ``state``: :class:`StateEncoder` (Fourier features + MLP; also FTP-1's proprioception encoder);
- ``binary``: :class:`BinaryEncoder` (an embedding of 0/1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ftp1_jax.models.vit import TRUNK_LN_EPS
from ftp1_jax.models.vit import T3Trunk

UNIFIED_PROJ_LN_EPS = 1e-5

# --------------------------------------------------------------------------------------------------
# Fourier features
# --------------------------------------------------------------------------------------------------


def fourier_scaling_factors(
    num_features: int = 8, min_period: float = 1e-3, max_period: float = 1.0
) -> np.ndarray:
    """(num_features // 2,) float32 angular frequencies 2*pi/period, periods geometric in [min, max].

    Reproduces FTP-1's float32 arithmetic (torch's symmetric float32 ``linspace``, then
    ``min * (max/min) ** fraction``, ``1/period * 2 * pi``): bit for bit where numpy's float32 pow rounds as
    libm's does, within one ulp where its SIMD pow does not. A 1-ulp change moves the phase of the highest
    band (~6283 x) by ~4e-4 |x|.
    """
    if num_features % 2 or num_features <= 0:
        raise ValueError(f"fourier_scaling_factors: num_features must be even and > 0, found {num_features}")
    n = num_features // 2
    f32 = np.float32
    if n == 1:
        fraction = np.zeros((1,), f32)
    else:
        step = f32(1.0) / f32(n - 1)
        fraction = np.array(
            [f32(i) * step if i < n // 2 else f32(1.0) - f32(n - 1 - i) * step for i in range(n)], f32
        )
    period = f32(min_period) * np.power(f32(max_period / min_period), fraction).astype(f32)
    return ((f32(1.0) / period.astype(f32)) * f32(2.0) * f32(math.pi)).astype(f32)


def fourier_features(
    x: jax.Array, num_features: int = 8, min_period: float = 1e-3, max_period: float = 1.0
) -> jax.Array:
    """x (..., D) -> (..., D * F) with feature d*F + j = [sin(x_d s_0..s_{F/2-1}), cos(x_d s_...)][j]."""
    scale = jnp.asarray(fourier_scaling_factors(num_features, min_period, max_period))
    angles = x.astype(jnp.float32)[..., None] * scale
    feats = jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)
    return feats.reshape(*x.shape[:-1], x.shape[-1] * num_features)


def fourier_embed(
    x: jax.Array, num_features: int = 8, min_period: float = 1e-3, max_period: float = 1.0
) -> jax.Array:
    """x (..., D) -> (..., D + D*F): the raw values, then :func:`fourier_features` (float32)."""
    return jnp.concatenate(
        [x.astype(jnp.float32), fourier_features(x, num_features, min_period, max_period)], axis=-1
    )


# --------------------------------------------------------------------------------------------------
# Per-type encoders
# --------------------------------------------------------------------------------------------------


def _linear(d_in: int, d_out: int, dtype: jnp.dtype, rngs: nnx.Rngs) -> nnx.Linear:
    return nnx.Linear(d_in, d_out, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)


class StateEncoder(nnx.Module):
    """FTP-1 ``FourierStateEncoder``: [x | Fourier(x)] -> Linear 2W, GELU, Linear 2W, GELU, Linear W.

    Used for ``state`` tactile keys (input D -> D_t) and as FTP-1's proprioception ``state_encoder``
    (D = 120 -> W_a). Params: ``fc1/{kernel (D*(1+F), 2W), bias}``, ``fc2 (2W, 2W)``, ``fc3 (2W, W)``.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        *,
        fourier_dim: int = 8,
        min_period: float = 1e-3,
        max_period: float = 1.0,
        dtype: jnp.dtype = jnp.float32,
        rngs: nnx.Rngs,
    ):
        self.in_dim = in_dim
        self.fourier = (fourier_dim, min_period, max_period)
        self.dtype = dtype
        self.fc1 = _linear(in_dim * (1 + fourier_dim), 2 * out_dim, dtype, rngs)
        self.fc2 = _linear(2 * out_dim, 2 * out_dim, dtype, rngs)
        self.fc3 = _linear(2 * out_dim, out_dim, dtype, rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """x (..., D) -> (..., W)."""
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"StateEncoder: expected last dim {self.in_dim}, found shape {tuple(x.shape)}")
        h = fourier_embed(x, *self.fourier).astype(self.dtype)
        h = jax.nn.gelu(self.fc1(h), approximate=False)
        h = jax.nn.gelu(self.fc2(h), approximate=False)
        return self.fc3(h)


class ArrayEncoder(nnx.Module):
    """FTP-1 ``MatrixCNNEncoder`` for per-area (H, W) or (H, W, C) taxel arrays.

    Channels [raw C | Fourier C*F (channel c*F + j)] -> ``num_layers`` x [Conv3x3 (2 D_t), exact GELU,
    MaxPool2 while either side > 4] -> flatten in NCHW order -> Linear 2 D_t -> ReLU -> Linear D_t.
    Params: ``convs/<i>/{kernel (3,3,C_in,2D_t), bias}``, ``fc1/{kernel (2D_t*h*w, 2D_t), bias}``,
    ``fc2/{kernel (2D_t, D_t), bias}``; ``pools`` records which conv layers pool.
    """

    def __init__(
        self,
        shape: Sequence[int],
        out_dim: int,
        *,
        num_layers: int = 3,
        fourier_dim: int = 8,
        min_period: float = 1e-3,
        max_period: float = 1.0,
        dtype: jnp.dtype = jnp.float32,
        rngs: nnx.Rngs,
    ):
        shape = tuple(int(s) for s in shape)
        if len(shape) not in (2, 3):
            raise ValueError(f"ArrayEncoder: per-area shape must be (H, W) or (H, W, C), found {shape}")
        self.shape = shape
        h, w = shape[0], shape[1]
        c = 1 if len(shape) == 2 else shape[2]
        self.fourier = (fourier_dim, min_period, max_period)
        self.dtype = dtype
        hidden = 2 * out_dim
        convs, pools = [], []
        c_in = c * (1 + fourier_dim)
        for _ in range(num_layers):
            convs.append(
                nnx.Conv(
                    c_in,
                    hidden,
                    kernel_size=(3, 3),
                    padding=((1, 1), (1, 1)),
                    dtype=dtype,
                    param_dtype=jnp.float32,
                    rngs=rngs,
                )
            )
            pool = h > 4 or w > 4
            pools.append(pool)
            if pool:
                h, w = h // 2, w // 2
            c_in = hidden
        self.convs = nnx.List(convs)
        self.pools = tuple(pools)
        self.out_hw = (h, w)
        self.fc1 = _linear(hidden * h * w, hidden, dtype, rngs)
        self.fc2 = _linear(hidden, out_dim, dtype, rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """x (B, *shape) -> (B, D_t)."""
        if tuple(x.shape[1:]) != self.shape:
            raise ValueError(f"ArrayEncoder: expected (B, {self.shape}), found {tuple(x.shape)}")
        if len(self.shape) == 2:
            x = x[..., None]
        h = fourier_embed(x, *self.fourier).astype(self.dtype)  # (B, H, W, C*(1+F)), raw channels first
        for conv, pool in zip(self.convs, self.pools):
            h = jax.nn.gelu(conv(h), approximate=False)
            if pool:
                h = nnx.max_pool(h, window_shape=(2, 2), strides=(2, 2), padding="VALID")
        h = jnp.transpose(h, (0, 3, 1, 2)).reshape(h.shape[0], -1)  # torch Flatten of NCHW
        return self.fc2(jax.nn.relu(self.fc1(h)))


class BinaryEncoder(nnx.Module):
    """FTP-1 binary tokenizer: ``Embedding(2, D_t)`` indexed by the 0/1 value (truncated like ``.long()``).

    Params: ``embedding/embedding (2, D_t)``.
    """

    def __init__(self, out_dim: int, *, dtype: jnp.dtype = jnp.float32, rngs: nnx.Rngs):
        self.dtype = dtype
        self.embedding = nnx.Embed(2, out_dim, param_dtype=jnp.float32, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """x (B, 1) values in [0, 1] -> (B, D_t). Values are truncated to int and clipped to {0, 1}."""
        if x.shape[-1] != 1:
            raise ValueError(f"BinaryEncoder: expected (B, 1), found {tuple(x.shape)}")
        idx = jnp.clip(x[..., 0].astype(jnp.int32), 0, 1)
        return self.embedding(idx).astype(self.dtype)


class SharedImageTrunk(T3Trunk):
    """The shared T3 trunk of all image sensors + ``image_proj`` on the CLS token after the final norm.

    With ``token_dim=None`` there is no projection and the module is a plain :class:`T3Trunk` (T3 parity).
    """

    def __init__(
        self,
        *,
        width: int,
        depth: int,
        num_heads: int,
        mlp_dim: int,
        token_dim: int | None,
        ln_eps: float = TRUNK_LN_EPS,
        dtype: jnp.dtype = jnp.float32,
        rngs: nnx.Rngs,
    ):
        super().__init__(
            width=width,
            depth=depth,
            num_heads=num_heads,
            mlp_dim=mlp_dim,
            ln_eps=ln_eps,
            dtype=dtype,
            rngs=rngs,
        )
        self.image_proj = _linear(width, token_dim, dtype, rngs) if token_dim is not None else None

    def project(self, tokens: jax.Array) -> jax.Array:
        """ViT tokens (B, 1+P, E) -> image_proj(norm(blocks(tokens))[:, 0]) (B, D_t)."""
        if self.image_proj is None:
            raise ValueError("SharedImageTrunk.project: built with token_dim=None (no image_proj)")
        return self.image_proj(self(tokens, pooling="cls"))


class UnifiedProj(nnx.Module):
    """FTP-1 ``unified_proj``: LayerNorm (eps 1e-5) -> Linear -> exact GELU -> Linear, all D_t wide."""

    def __init__(self, width: int, *, dtype: jnp.dtype = jnp.float32, rngs: nnx.Rngs):
        self.norm = nnx.LayerNorm(
            width, epsilon=UNIFIED_PROJ_LN_EPS, dtype=dtype, param_dtype=jnp.float32, rngs=rngs
        )
        self.fc1 = _linear(width, width, dtype, rngs)
        self.fc2 = _linear(width, width, dtype, rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """x (..., D_t) -> (..., D_t)."""
        return self.fc2(jax.nn.gelu(self.fc1(self.norm(x)), approximate=False))
