"""Model inputs: the ``Observation`` pytree, built from a trainer batch dict (``batch_observation``, as openpi's
``Observation.from_dict``), and the on-device preprocessing shared by training and inference.

The trainer's batch (``docs/data.md``, "the trainer's form") is a flat dict of arrays with R rows: ``state``
(R, T, 120), ``actions`` / ``action_mask`` (R, H, 120), ``images/<cam>`` (R, h, w, 3) uint8 + ``image_masks/<cam>``,
``tactile/<K>`` (R, T, N_K, *D) + ``tactile_area/<K>`` (R, N_K, -1 = padding) + ``tactile_present/<K>`` (R,) per
tokenizer key K, and the prompt as ``tokenized_prompt`` / ``tokenized_prompt_mask`` (R, L), which
``models.batch.tokenize_batch`` adds on the host from the ``prompt`` strings.

Image tactile may arrive as raw uint8 (the loader's ``tactile_images_on_device`` mode, the default for
training) with ``tactile_affine/<K>`` (R, 2, C) and ``tactile_clip/<K>`` (R,): the normalisation
``clip(x * scale + offset, -clip, clip)`` then runs here, inside the jitted step, and padded area slots
stay zero exactly as the host-normalised batch has them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from ftp1_jax.models.tactile import TactileGroup  # (key, values [B,N,*shape], areas [B,N], present [B])
from ftp1_jax.shared import array_typing as at

if TYPE_CHECKING:  # annotations only: config.create builds the VLA, which imports this module
    from ftp1_jax.models.config import ModelConfig

__all__ = [
    "Observation",
    "TactileGroup",
    "batch_observation",
    "normalize_tactile_on_device",
    "observation_from_batch",
    "preprocess_images",
    "resize_with_pad",
]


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


def observation_from_batch(
    batch: Mapping[str, Any], cfg: ModelConfig
) -> tuple[Observation, jax.Array, jax.Array]:
    """(Observation, actions (R, H, A), action_mask (R, H, A)) from a trainer batch; usable under jit."""
    for key in ("actions", "action_mask"):
        if key not in batch:
            raise KeyError(f"batch lacks {key!r}; keys: {sorted(batch)}")
    obs = batch_observation(batch, cfg)
    return obs, batch["actions"].astype(jnp.float32), batch["action_mask"].astype(jnp.float32)


def batch_observation(batch: Mapping[str, Any], cfg: ModelConfig) -> Observation:
    """The model's ``Observation`` of a trainer batch (R rows; the policy's batch has R = B): cameras, state
    (R, T, 120), prompt ids (R, L), and per tokenizer key K the tactile values (R, T = 1, N_K, *D) (uint8 image
    values with ``tactile_affine/<K>`` are normalised here, on the device), areas and presence. Usable under jit;
    the training step and ``Policy`` both build their model inputs with it."""
    missing = [f"images/{k}" for k in cfg.image_keys if f"images/{k}" not in batch]
    if missing:
        have = sorted(k for k in batch if k.startswith("images/"))
        raise KeyError(
            f"batch lacks camera(s) {missing} that the model expects ({cfg.image_keys}); it has {have}"
        )
    for key in ("state", "tokenized_prompt", "tokenized_prompt_mask"):
        if key not in batch:
            raise KeyError(
                f"batch lacks {key!r}; keys: {sorted(batch)} (run tokenize_batch on the host first)"
            )
    groups = {}
    for sensor in cfg.tactile_sensors:
        k = sensor.key
        if f"tactile/{k}" not in batch:
            continue
        values = batch[f"tactile/{k}"]
        if values.ndim == len(sensor.shape) + 3:  # (R, T, N, *D): history T must be 1
            if values.shape[1] != 1:
                raise ValueError(f"tactile/{k}: tactile history T={values.shape[1]} > 1 is not supported")
            values = values[:, 0]
        areas = batch[f"tactile_area/{k}"].astype(jnp.int32)
        if f"tactile_affine/{k}" in batch:
            values = normalize_tactile_on_device(
                values, batch[f"tactile_affine/{k}"], batch[f"tactile_clip/{k}"], areas
            )
        groups[k] = TactileGroup(
            k,
            values.astype(jnp.float32),
            areas,
            batch[f"tactile_present/{k}"].astype(bool),
        )
    return Observation(
        images={k: batch[f"images/{k}"] for k in cfg.image_keys},
        image_masks={k: batch[f"image_masks/{k}"].astype(bool) for k in cfg.image_keys},
        state=batch["state"].astype(jnp.float32),
        tokenized_prompt=batch["tokenized_prompt"].astype(jnp.int32),
        tokenized_prompt_mask=batch["tokenized_prompt_mask"].astype(bool),
        tactile=groups,
    )


def normalize_tactile_on_device(
    values: jax.Array, affine: jax.Array, clip: jax.Array, areas: jax.Array
) -> jax.Array:
    """uint8 image tactile (R, N, H, W, C) -> float32 ``clip(x * scale + offset, -clip, clip)``.

    affine: (R, 2, C) per-row (scale, offset); clip: (R,); areas: (R, N), -1 marks a padded slot, which
    stays 0 (as on the host). Equal to the loader's host normalisation within float32 rounding (1e-5).
    """
    if affine.ndim != 3 or affine.shape[1] != 2 or affine.shape[-1] != values.shape[-1]:
        raise ValueError(
            f"tactile_affine: expected (R, 2, C={values.shape[-1]}) for values {values.shape}, "
            f"found {affine.shape}"
        )
    extra = (1,) * (values.ndim - 2)  # N and the per-area dims before C
    scale = affine[:, 0].reshape(affine.shape[0], *extra, -1)
    offset = affine[:, 1].reshape(affine.shape[0], *extra, -1)
    bound = clip.astype(jnp.float32).reshape(-1, *(1,) * (values.ndim - 1))
    normed = jnp.clip(values.astype(jnp.float32) * scale + offset, -bound, bound)
    valid = (areas >= 0).reshape(*areas.shape, *(1,) * (values.ndim - 2))
    return jnp.where(valid, normed, 0.0)
