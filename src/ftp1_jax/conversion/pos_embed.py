"""T3/DeiT position embeddings at another token grid: bicubic resize with torch's semantics, in numpy.

``torch.nn.functional.interpolate(mode="bicubic", align_corners=False)``, as T3's ``ViTEncoder.load`` uses for an
image size other than the checkpoint's, reproduced without torch (the converters do not import it).
"""

from __future__ import annotations

import math

import numpy as np

from ftp1_jax.conversion.tree_map import ConversionError


def cubic_weights(t: np.ndarray, a: float = -0.75) -> np.ndarray:
    """(n,) fractional offsets -> (n, 4) cubic-convolution weights for taps at -1, 0, 1, 2 (torch's A=-0.75)."""

    def near(x):  # |x| <= 1
        return ((a + 2) * x - (a + 3)) * x * x + 1

    def far(x):  # 1 < |x| < 2
        return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a

    return np.stack([far(t + 1), near(t), near(1 - t), far(2 - t)], axis=-1)


def bicubic_resize_torch(x: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """x (H, W, D) -> (h, w, D) like ``torch.nn.functional.interpolate(mode='bicubic', align_corners=False)``
    (source coordinate (i + 0.5) * in/out - 0.5, A = -0.75, border taps clamped), computed in float64."""
    out = np.asarray(x, np.float64)
    for axis, n_out in enumerate(out_hw):
        n_in = out.shape[axis]
        src = (np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5
        base = np.floor(src).astype(np.int64)
        w = cubic_weights(src - base)
        idx = np.clip(base[:, None] + np.arange(-1, 3)[None], 0, n_in - 1)
        taken = np.take(out, idx, axis=axis)  # axis -> (n_out, 4)
        shape = [1] * taken.ndim
        shape[axis], shape[axis + 1] = n_out, 4
        out = (taken * w.reshape(shape)).sum(axis=axis + 1)
    return out


def interpolate_pos_embed(pos_embed: np.ndarray, new_grid: tuple[int, int], num_extra: int = 1) -> np.ndarray:
    """T3/DeiT ``pos_embed`` (1, extra + g*g, D) -> (1, extra + h*w, D): the square patch grid is resized
    bicubically (torch semantics), the CLS row is kept. As ``ViTEncoder.load`` does for other image sizes."""
    pe = np.asarray(pos_embed, np.float32)
    n = pe.shape[1] - num_extra
    g = math.isqrt(n)
    if pe.ndim != 3 or g * g != n:
        raise ConversionError(f"pos_embed: expected (1, {num_extra} + g*g, D), found {pe.shape}")
    if (g, g) == tuple(new_grid):
        return pe
    grid = bicubic_resize_torch(pe[0, num_extra:].reshape(g, g, -1), tuple(new_grid))
    return np.concatenate([pe[:, :num_extra], grid.reshape(1, -1, pe.shape[-1]).astype(np.float32)], axis=1)
