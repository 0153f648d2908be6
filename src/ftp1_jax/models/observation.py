"""Model inputs: the ``Observation`` pytree and the on-device preprocessing shared by training and inference."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ftp1_jax.models.tactile import TactileGroup  # (key, values [B,N,*shape], areas [B,N], present [B])
from ftp1_jax.shared import array_typing as at

__all__ = ["Observation", "TactileGroup", "preprocess_images", "resize_with_pad"]


@struct.dataclass
class Observation:
    """A batch of observations.

    images: name -> [B, H, W, 3] float32 in [-1, 1]; image_masks: name -> [B] bool; state: [B, S] (or [B, T, S]
    for a history) float32, normalised; tokenized_prompt / tokenized_prompt_mask: [B, L] int32 / bool;
    tactile: group name -> TactileGroup.
    """

    images: dict[str, jax.Array]
    image_masks: dict[str, jax.Array]
    state: jax.Array
    tokenized_prompt: jax.Array | None = None
    tokenized_prompt_mask: jax.Array | None = None
    tactile: dict[str, TactileGroup] = struct.field(default_factory=dict)

    @property
    def batch_size(self) -> int:
        return self.state.shape[0]


@at.typecheck
def resize_with_pad(
    images: at.Num[at.Array, "*b h w c"], height: int, width: int
) -> at.Num[at.Array, "*b _ _ c"]:
    """Aspect-preserving bilinear resize then pad (as tf.image.resize_with_pad / openpi). [*b, h, w, c] -> [*b, H, W, c].

    float images must be in [-1, 1] and are padded with -1; uint8 images are rounded and padded with 0.
    """
    batched = images.ndim == 4
    if not batched:
        images = images[None]
    cur_h, cur_w = images.shape[1:3]
    ratio = max(cur_w / width, cur_h / height)
    new_h, new_w = int(cur_h / ratio), int(cur_w / ratio)
    resized = jax.image.resize(images, (images.shape[0], new_h, new_w, images.shape[3]), method="linear")
    if images.dtype == jnp.uint8:
        resized = jnp.round(resized).clip(0, 255).astype(jnp.uint8)
        pad_value = 0
    else:
        resized = resized.clip(-1.0, 1.0)
        pad_value = -1.0
    pad_h0, rem_h = divmod(height - new_h, 2)
    pad_w0, rem_w = divmod(width - new_w, 2)
    out = jnp.pad(
        resized,
        ((0, 0), (pad_h0, pad_h0 + rem_h), (pad_w0, pad_w0 + rem_w), (0, 0)),
        constant_values=pad_value,
    )
    return out if batched else out[0]


@at.typecheck
def preprocess_images(
    obs: Observation, image_keys: tuple[str, ...], image_size: int
) -> tuple[dict[str, at.Float[at.Array, "b _ _ 3"]], dict[str, at.Bool[at.Array, " b"]]]:
    """Select ``image_keys`` in order, resize-with-pad to ``image_size`` where needed, default masks to True."""
    images, masks = {}, {}
    for key in image_keys:
        if key not in obs.images:
            raise ValueError(
                f"observation lacks camera {key!r}; it has {sorted(obs.images)} (model expects {image_keys})"
            )
        img = obs.images[key]
        if img.dtype == jnp.uint8:
            img = img.astype(jnp.float32) / 127.5 - 1.0
        if img.shape[1:3] != (image_size, image_size):
            img = resize_with_pad(img, image_size, image_size)
        images[key] = img
        mask = obs.image_masks.get(key)
        masks[key] = jnp.ones(img.shape[0], dtype=bool) if mask is None else mask.astype(bool)
    return images, masks
