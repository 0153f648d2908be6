"""Pure host-side transforms of the inference policy, mirroring the training data pipeline (``ftp1_jax.data``).

Every function takes numpy arrays of ONE example (no batch axis) and returns new arrays:

- cameras: uint8 (H, W, 3) of any size -> the data pipeline's camera size with OpenCV-exact bilinear
  (``data.resize.resize_linear``, as ``data.sample`` does); the model maps uint8 to [-1, 1] itself;
- tactile: image areas made 3-channel and resized to the encoder's per-area shape (the loader's rule), other
  types checked against the encoder shape; then FTP-1 normalisation with the domain's stats;
- state: unified (120,) -> FTP-1 normalisation (domain stats, then shared);
- prompt: stripped, ``.`` appended, optional ``[<domain>] `` prefix (``data.sample.build_raw_sample``'s rule);
- actions: unnormalisation (shared inverse, then domain inverse), float64.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ftp1_jax.data import normalize as norm_lib
from ftp1_jax.data.resize import resize_linear
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.embodiment.schema import image_hwc


def format_prompt(text: str, *, domain: str | None = None, use_domain_condition: bool = False) -> str:
    """The training pipeline's prompt: stripped, ending in ``.``, with ``[<domain>] `` when conditioned."""
    prompt = str(text).strip()
    if not prompt.endswith("."):
        prompt += "."
    if use_domain_condition:
        prompt = f"[{domain}] {prompt}"
    return prompt


def resize_camera(image: np.ndarray, size: tuple[int, int], where: str) -> np.ndarray:
    """uint8 (H, W, 3) -> uint8 (size[0], size[1], 3) (bilinear, OpenCV-exact; a no-op at that size)."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
        raise ValueError(
            f"{where}: expected a uint8 (H, W, 3) image, found {img.dtype} array of shape {img.shape}"
        )
    if img.shape[:2] != tuple(size):
        img = resize_linear(img, size[0], size[1])
    return np.ascontiguousarray(img)


def prepare_tactile(values: np.ndarray, encoder: TactileSensor, where: str) -> np.ndarray:
    """Raw group values (N, *D) -> (N, *encoder.shape) in their dtype.

    Image encoders: areas (H, W) or (H, W, 3) are made 3-channel when the encoder has 3 channels and resized
    to the encoder's (H, W) (channels-first encoders get a transpose after the resize). Other types must match
    the encoder shape exactly.
    """
    v = np.asarray(values)
    shape = tuple(encoder.shape)
    if encoder.type != "image":
        if v.shape[1:] != shape:
            raise ValueError(
                f"{where}: sensor {encoder.sensor} ({encoder.type}) expects areas of shape {shape}, "
                f"found values of shape {v.shape} (N areas first)"
            )
        return v
    (h, w), channels, layout = image_hwc(shape)
    if v.ndim == 3 and channels == 3:
        v = np.repeat(v[..., None], 3, axis=-1)
    expected_rank = 3 if layout == "hw" else 4
    if v.ndim != expected_rank or (layout != "hw" and v.shape[-1] != channels):
        want = "(N, H, W)" if layout == "hw" else f"(N, H, W, {channels}) or (N, H, W)"
        raise ValueError(
            f"{where}: image sensor {encoder.sensor} expects areas {want}, found values of shape {v.shape}"
        )
    if v.shape[1:3] != (h, w):
        v = np.stack([resize_linear(a, h, w) for a in v])
    if layout == "chw":
        v = np.transpose(v, (0, 3, 1, 2))
    return np.ascontiguousarray(v)


def normalize_tactile(values: np.ndarray, key: str, stats: Sequence[norm_lib.NormStats]) -> np.ndarray:
    """(N, *shape) raw values of encoder ``key`` -> float32 normalised (stats keyed by tokenizer key)."""
    out = norm_lib.normalize({"tactile": {key: np.asarray(values)[None]}}, stats)["tactile"][key][0]
    return np.asarray(out, np.float32)


def normalize_state(state: np.ndarray, stats: Sequence[norm_lib.NormStats]) -> np.ndarray:
    """Unified state (..., 120) -> float32 normalised state."""
    out = norm_lib.normalize({"state": np.asarray(state, np.float64)}, stats)["state"]
    return np.asarray(out, np.float32)


def unnormalize_actions(actions: np.ndarray, stats: Sequence[norm_lib.NormStats]) -> np.ndarray:
    """Normalised unified actions (H, 120) -> raw-scale float64 (shared inverse first, then domain)."""
    return np.asarray(
        norm_lib.unnormalize({"actions": np.asarray(actions, np.float64)}, stats)["actions"], np.float64
    )
