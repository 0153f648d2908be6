"""Per-example transforms shared by the training pipeline and the policy, in the style of openpi's ``transforms.py``.

An **example** is a flat dict for one frame, keyed as the trainer's sample (``docs/data.md``):

- ``state`` (T, 120), ``actions`` (H, 120) (training only), ``action_mask`` (H, 120);
- ``images/<camera>_<i>`` (h, w, 3) uint8 at any size;
- ``tactile/<group>`` (T, N, *D), ``tactile_area/<group>`` (N,) int32 slots 0..47,
  ``tactile_sensor/<group>`` / ``tactile_type/<group>`` str;
- ``prompt`` str (or ``tokenized_prompt`` / ``tokenized_prompt_mask``).

A transform is a frozen dataclass whose call maps an example to a new one (pure: inputs are not modified).
``Group(inputs, outputs)``: the data pipeline (``data/source.py``) applies ``inputs`` to every frame it reads;
the policy (``policies/policy.py``) applies the same ``inputs`` to a robot's observation (after mapping it to
the unified space) and ``outputs`` to the sampled chunk. ``make_transforms`` builds the group from the data
settings both sides read from the training config, so serving cannot drift from training:

1. ``FormatPrompt``: stripped, ``.`` appended, ``[<domain>] `` prefixed when ``use_domain_condition``;
2. ``ResizeImages``: cameras to ``image_size`` (OpenCV-exact bilinear, ``data/resize.py``);
3. ``PrepareTactile``: image areas made 3-channel and resized to ``tactile_image_size`` (or, per sensor, to an
   encoder's own per-area image shape);
4. ``Normalize``: FTP-1 normalisation of state, actions and tactile with the domain's stats (per-domain, then
   shared). With ``images_on_device`` image-type tactile stays uint8 and gets ``tactile_affine/<group>``
   (2, C) and ``tactile_clip/<group>``; the jitted step applies them (``models/observation.py``), in training and
   serving alike;
5. outputs: ``Unnormalize`` of ``actions`` (shared inverse, then per-domain), float64.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from collections.abc import Sequence
from typing import Any
from typing import Protocol

import numpy as np

from ftp1_jax.data import normalize as norm_lib
from ftp1_jax.data.errors import DataError
from ftp1_jax.data.resize import resize_linear
from ftp1_jax.embodiment.schema import image_hwc


class DataTransformFn(Protocol):
    """One per-example transform: example dict -> new example dict."""

    def __call__(self, data: dict[str, Any]) -> dict[str, Any]: ...


@dataclasses.dataclass(frozen=True)
class Group:
    """Input transforms (raw example -> model example) and output transforms (model output -> actions)."""

    inputs: tuple[DataTransformFn, ...] = ()
    outputs: tuple[DataTransformFn, ...] = ()


def apply(transforms: Iterable[DataTransformFn], data: dict[str, Any]) -> dict[str, Any]:
    """``data`` through ``transforms`` in order."""
    for t in transforms:
        data = t(data)
    return data


# ---------------------------------------------------------------------------------------------------------
# inputs


@dataclasses.dataclass(frozen=True)
class FormatPrompt:
    """``prompt`` -> stripped, ending in ``.``, ``[<domain>] `` prefixed when ``use_domain_condition``."""

    domain: str
    use_domain_condition: bool = False

    def __call__(self, data: dict[str, Any]) -> dict[str, Any]:
        if "prompt" not in data:
            return data
        prompt = str(data["prompt"]).strip()
        if not prompt.endswith("."):
            prompt += "."
        if self.use_domain_condition:
            prompt = f"[{self.domain}] {prompt}"
        return {**data, "prompt": prompt}


@dataclasses.dataclass(frozen=True)
class ResizeImages:
    """Every ``images/<camera>`` uint8 (h, w, 3) -> (size[0], size[1], 3), bilinear (a no-op at that size)."""

    size: tuple[int, int]

    def __post_init__(self) -> None:
        object.__setattr__(self, "size", tuple(int(s) for s in self.size))

    def __call__(self, data: dict[str, Any]) -> dict[str, Any]:
        out = dict(data)
        for key, img in data.items():
            if not key.startswith("images/"):
                continue
            img = np.asarray(img)
            if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
                raise DataError(
                    f"{key}: expected a uint8 (H, W, 3) image, found {img.dtype} array of shape {img.shape}"
                )
            if img.shape[:2] != self.size:
                img = resize_linear(img, self.size[0], self.size[1])
            out[key] = np.ascontiguousarray(img)
        return out


@dataclasses.dataclass(frozen=True)
class PrepareTactile:
    """Image-type tactile groups (T, N, H, W) or (T, N, H, W, C) -> the per-area image shape, bilinear per area.

    The shape is ``(*image_size, 3)`` (the data pipeline's ``tactile_image_size``; FTP-1 resizes every image
    sensor to 224 x 224 x 3), or ``shapes[sensor]`` for a sensor listed there (a policy whose encoder of that
    sensor has another per-area shape, e.g. channels-first (3, H, W) or one-channel (H, W)). Other types pass.
    """

    image_size: tuple[int, int] | None = None
    shapes: tuple[tuple[str, tuple[int, ...]], ...] = ()

    def __post_init__(self) -> None:
        if self.image_size is not None:
            object.__setattr__(self, "image_size", tuple(int(s) for s in self.image_size))
        shapes = tuple(sorted((str(n), tuple(int(d) for d in s)) for n, s in dict(self.shapes).items()))
        object.__setattr__(self, "shapes", shapes)

    def target_shape(self, sensor: str) -> tuple[int, ...] | None:
        """The per-area shape image areas of ``sensor`` are delivered at (None: kept as they are)."""
        own = dict(self.shapes).get(sensor)
        if own is not None:
            return own
        return None if self.image_size is None else (*self.image_size, 3)

    def __call__(self, data: dict[str, Any]) -> dict[str, Any]:
        out = dict(data)
        for name in norm_lib.group_names(data):
            if str(data.get(f"tactile_type/{name}")) != "image":
                continue
            shape = self.target_shape(str(data.get(f"tactile_sensor/{name}")))
            if shape is not None:
                out[f"tactile/{name}"] = _image_areas(np.asarray(data[f"tactile/{name}"]), shape, name)
        return out


def _image_areas(values: np.ndarray, shape: tuple[int, ...], name: str) -> np.ndarray:
    """(T, N, H, W[, C]) image areas -> (T, N, *shape) in their dtype (``PrepareTactile``)."""
    (h, w), channels, layout = image_hwc(shape)
    v = values
    if v.ndim == 4 and channels == 3:
        v = np.repeat(v[..., None], 3, axis=-1)
    rank = 4 if layout == "hw" else 5
    if v.ndim != rank or (layout != "hw" and v.shape[-1] != channels):
        want = "(H, W)" if layout == "hw" else f"(H, W, {channels}) or (H, W)"
        raise DataError(
            f"tactile/{name}: image areas must be {want} for per-area shape {shape}, found values of shape "
            f"{values.shape} (T frames and N areas first)"
        )
    if v.shape[2:4] != (h, w):
        resized = np.empty((*v.shape[:2], h, w, *v.shape[4:]), dtype=v.dtype)
        for i in range(v.shape[0]):
            for j in range(v.shape[1]):
                resized[i, j] = resize_linear(v[i, j], h, w)
        v = resized
    if layout == "chw":
        v = np.moveaxis(v, -1, 2)
    return np.ascontiguousarray(v)


@dataclasses.dataclass(frozen=True)
class Normalize:
    """FTP-1 normalisation of ``state``, ``actions`` and every tactile group with ``stats``
    ([per-domain, shared] ``NormStats``; tactile stats by group name, else by the sensor's key).

    ``images_on_device``: image-type groups stay as they are (uint8) and get ``tactile_affine/<group>``
    (2, C) float32 [scale; offset] and ``tactile_clip/<group>`` float32, so that the jitted step computes
    ``clip(x * scale + offset, -clip, clip)`` (``models.observation.normalize_tactile_on_device``; equal to the host
    normalisation within float32 rounding).
    """

    stats: tuple[norm_lib.NormStats, ...]
    images_on_device: bool = False
    # (group, sensor, per-frame shape, area shape) -> (affine, clip): the stats are fixed, so this stays as small
    # as the number of distinct image groups.
    affine_cache: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "stats", tuple(self.stats))

    def __call__(self, data: dict[str, Any]) -> dict[str, Any]:
        names = norm_lib.group_names(data)
        device = [n for n in names if self.images_on_device and str(data[f"tactile_type/{n}"]) == "image"]
        kept = {f"tactile/{n}" for n in device}  # normalised on device
        out = {**data, **norm_lib.normalize({k: v for k, v in data.items() if k not in kept}, self.stats)}
        for n in device:
            affine, clip = self._image_affine(n, data)
            out[f"tactile_affine/{n}"] = affine
            out[f"tactile_clip/{n}"] = np.float32(clip)
        return out

    def _image_affine(self, name: str, data: dict[str, Any]) -> tuple[np.ndarray, float]:
        """(affine (2, C), clip) of image group ``name`` of example ``data`` (cached: the stats are fixed)."""
        values = np.asarray(data[f"tactile/{name}"])
        sensor = data.get(f"tactile_sensor/{name}")
        ident = (name, sensor, values.shape[1:], np.shape(data.get(f"tactile_area/{name}")))
        hit = self.affine_cache.get(ident)
        if hit is None:
            for s in self.stats:
                key = norm_lib.tactile_stats_key(name, data, s)
                if key is not None:
                    hit = norm_lib.image_affine(s.params["tactile"][key], s.norm_type, values.shape[-1])
                    break
            else:
                raise DataError(
                    f"tactile/{name}: no tactile norm stats for image group {name!r} (sensor "
                    f"{sensor!r}) in {[s.source for s in self.stats]}"
                )
            self.affine_cache[ident] = hit
        return hit[0].copy(), hit[1]


# ---------------------------------------------------------------------------------------------------------
# outputs


@dataclasses.dataclass(frozen=True)
class Unnormalize:
    """Normalised ``actions`` (H, 120) -> raw scale float64 (shared inverse first, then per-domain)."""

    stats: tuple[norm_lib.NormStats, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "stats", tuple(self.stats))

    def __call__(self, data: dict[str, Any]) -> dict[str, Any]:
        actions = np.asarray(data["actions"], np.float64)
        raw = norm_lib.unnormalize({"actions": actions}, self.stats)["actions"]
        return {**data, "actions": np.asarray(raw, np.float64)}


# ---------------------------------------------------------------------------------------------------------
# the group of a training config


def make_transforms(
    *,
    domain: str,
    image_size: Sequence[int] | None,
    tactile_image_size: Sequence[int] | None,
    use_domain_condition: bool = False,
    stats: Sequence[norm_lib.NormStats] | None = None,
    tactile_images_on_device: bool = False,
    tactile_shapes: Iterable[tuple[str, Sequence[int]]] = (),
) -> Group:
    """The transforms of one domain from the data settings (``DataConfig`` / ``SampleSpec`` fields; the policy
    reads the same fields from the checkpoint's training config). Without ``stats`` there is no normalisation
    (the un-normalised FTP-1 sample, ``data.sample.sample_transforms``). ``image_size=None`` leaves cameras
    as they are; ``tactile_shapes`` are ``PrepareTactile.shapes``."""
    inputs: list[DataTransformFn] = [FormatPrompt(domain, bool(use_domain_condition))]
    if image_size is not None:
        inputs.append(ResizeImages(tuple(image_size)))
    prepare = PrepareTactile(
        None if tactile_image_size is None else tuple(tactile_image_size),
        tuple((n, tuple(s)) for n, s in tactile_shapes),
    )
    inputs.append(prepare)
    outputs: list[DataTransformFn] = []
    if stats is not None:
        inputs.append(Normalize(tuple(stats), bool(tactile_images_on_device)))
        outputs.append(Unnormalize(tuple(stats)))
    return Group(tuple(inputs), tuple(outputs))
