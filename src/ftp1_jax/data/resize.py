"""Image resizing as FTP-1's loader does it: ``cv2.resize(img, (W, H))`` with INTER_LINEAR, in numpy.

For uint8 input this reproduces OpenCV's fixed-point bilinear path: half-pixel centres, per-axis
coefficients (border handling differs per axis, see ``_taps``) rounded to 11 bits, an integer horizontal pass, and the SIMD vertical pass
``((S0 >> 4) * b0 >> 16) + ((S1 >> 4) * b1 >> 16) + 2 >> 2``. Float input uses the same taps in float64.
"""

from __future__ import annotations

import numpy as np

_COEF_BITS = 11
_COEF_SCALE = 1 << _COEF_BITS


def _taps(
    src: int, dst: int, *, clamp_weights: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per output index: the two source indices and their float32 weights.

    OpenCV zeroes the fractional weight at the borders for the horizontal axis only; vertically it keeps the
    weight and clips the row indices, so a border row is a weighted sum of the same source row twice.
    """
    scale = 1.0 / (dst / src)
    pos = ((np.arange(dst, dtype=np.float64) + 0.5) * scale - 0.5).astype(np.float32)
    i0 = np.floor(pos).astype(np.int64)
    frac = (pos - i0.astype(np.float32)).astype(np.float32)
    if not clamp_weights:
        i1 = np.clip(i0 + 1, 0, src - 1)
        i0 = np.clip(i0, 0, src - 1)
        return i0, i1, (np.float32(1.0) - frac).astype(np.float32), frac
    low = i0 < 0
    frac[low] = 0.0
    i0[low] = 0
    high = i0 >= src - 1
    frac[high] = 0.0
    i0[high] = src - 1
    i1 = np.minimum(i0 + 1, src - 1)
    w0 = (np.float32(1.0) - frac).astype(np.float32)
    return i0, i1, w0, frac


def resize_linear(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W) or (H, W, C) -> (height, width[, C]), bilinear like ``cv2.resize(image, (width, height))``.

    uint8 stays uint8 (OpenCV's fixed-point rounding); floating input is computed in float64 and returned in
    its dtype.
    """
    img = np.asarray(image)
    if img.ndim not in (2, 3):
        raise ValueError(f"resize_linear: expected (H, W) or (H, W, C), found shape {img.shape}")
    squeeze = img.ndim == 2
    if squeeze:
        img = img[..., None]
    h, w = img.shape[:2]
    if (h, w) == (height, width):
        out = img.copy()
        return out[..., 0] if squeeze else out
    x0, x1, ax0, ax1 = _taps(w, width, clamp_weights=True)
    y0, y1, by0, by1 = _taps(h, height, clamp_weights=False)
    if img.dtype == np.uint8:
        ia0 = np.rint(ax0 * _COEF_SCALE).astype(np.int64)
        ia1 = np.rint(ax1 * _COEF_SCALE).astype(np.int64)
        ib0 = np.rint(by0 * _COEF_SCALE).astype(np.int64)
        ib1 = np.rint(by1 * _COEF_SCALE).astype(np.int64)
        src = img.astype(np.int64)
        rows = src[:, x0] * ia0[None, :, None] + src[:, x1] * ia1[None, :, None]  # (h, width, C)
        s0 = rows[y0] >> 4
        s1 = rows[y1] >> 4
        v = ((s0 * ib0[:, None, None]) >> 16) + ((s1 * ib1[:, None, None]) >> 16)
        out = np.clip((v + 2) >> 2, 0, 255).astype(np.uint8)
    else:
        src = img.astype(np.float64)
        rows = src[:, x0] * ax0[None, :, None] + src[:, x1] * ax1[None, :, None]
        out = (rows[y0] * by0[:, None, None] + rows[y1] * by1[:, None, None]).astype(img.dtype)
    return out[..., 0] if squeeze else out
