"""The trainer's batch form (no Grain: the policy builds its one example with it too): one dict per step with rows [i*B, (i+1)*B) for local device i (one domain each).

Device batches of different domains have different tactile groups and cameras, so they are merged over a
**schema** fixed up front (from sample 0 of every entry): tactile arrays are keyed by tokenizer key
``K = <sensor>_<type>_<per-area shape>`` (the key of the model's encoder), every group of a sample with key K
is concatenated along the area axis (right hand first, groups sorted by name) and padded to the largest
area count ``N_K`` of any domain. Per step (R = local devices * B rows):

- ``state`` (R, T_s, 120) f32, ``state_mask`` (R, T_s) bool, ``actions`` / ``action_mask`` (R, H, 120) f32
- ``images/<cam>_<i>`` (R, h, w, 3) uint8 for the union of cameras; ``image_masks/<cam>_<i>`` (R,) bool
  (False where the row's domain has no such camera; the frame is then zeros)
- ``tactile/<K>`` (R, T_t, N_K, *D) f32 (uint8 for image keys with ``tactile_images_on_device``)
- ``tactile_area/<K>`` (R, N_K) int32 slots 0..47, -1 for padding; ``tactile_area_mask/<K>`` (R, N_K) bool
- ``tactile_present/<K>`` (R,) bool: the row's domain has sensor K (the trainer's per-encoder gradient gate)
- ``tactile_affine/<K>`` (R, 2, C) f32, ``tactile_clip/<K>`` (R,) f32 (image keys, on-device mode only)
- ``domain_id`` (R,) int32, ``data_index`` (R,) int64, ``prompt`` / ``domain`` / ``norm_domain`` (R,) ``<U``
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ftp1_jax.data.errors import DataError
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.embodiment.schema import sensor_of

# Passed through as they are, where the device batches have them (the policy's one example has no actions).
_PASS = (
    "state",
    "state_mask",
    "actions",
    "action_mask",
    "domain_id",
    "data_index",
    "prompt",
    "tokenized_prompt",
    "tokenized_prompt_mask",
    "domain",
    "norm_domain",
)


@dataclasses.dataclass(frozen=True)
class TactileSlot:
    """The batch layout of one sensor key: its frames, the largest area count of any domain, the dtype, and whether
    image values stay uint8 for the device. A layout, not a sensor: the sensor it lays out is ``sensor``."""

    sensor: TactileSensor
    frames: int
    areas: int
    dtype: str
    on_device: bool


def _groups_by_key(sample: dict) -> dict[str, list[str]]:
    """{tokenizer key: [group names]} of one sample (right hand first, then sorted names)."""
    out: dict[str, list[str]] = {}
    names = sorted(k.split("/", 1)[1] for k in sample if k.startswith("tactile/"))
    names.sort(key=lambda n: (not n.startswith("right_"), n))
    for n in names:
        out.setdefault(sensor_of(sample, n).key, []).append(n)
    return out


def build_schema(
    samples: Sequence[dict],
) -> tuple[dict[str, TactileSlot], dict[str, tuple[tuple[int, ...], str]]]:
    """(tactile schema per tokenizer key, camera schema {key: (shape, dtype)}) from one sample per entry."""
    tactile: dict[str, TactileSlot] = {}
    cams: dict[str, tuple[tuple[int, ...], str]] = {}
    for s in samples:
        for key, names in _groups_by_key(s).items():
            arrs = [s[f"tactile/{n}"] for n in names]
            slot = TactileSlot(
                sensor_of(s, names[0]),
                arrs[0].shape[0],
                sum(a.shape[1] for a in arrs),
                str(arrs[0].dtype),
                f"tactile_affine/{names[0]}" in s,
            )
            old = tactile.get(key)
            if old is not None and (old.frames, old.dtype) != (slot.frames, slot.dtype):
                raise DataError(f"tactile key {key}: domains disagree on frames/dtype ({old} vs {slot})")
            tactile[key] = slot if old is None or slot.areas > old.areas else old
        for k, v in s.items():
            if k.startswith("images/"):
                prev = cams.setdefault(k, (v.shape, str(v.dtype)))
                if prev != (v.shape, str(v.dtype)):
                    raise DataError(
                        f"camera {k}: domains disagree on shape/dtype ({prev} vs {v.shape}, {v.dtype})"
                    )
    return tactile, cams


def stack_device_batches(
    batches: Sequence[dict], tactile: dict[str, TactileSlot], cams: dict[str, tuple[tuple[int, ...], str]]
) -> dict[str, np.ndarray]:
    """Merge per-device one-domain batches (each (B, ...)) into one dict of (R, ...) arrays (module doc)."""
    out: dict[str, list[np.ndarray]] = {}
    for b in batches:
        rows = len(b["domain_id"])
        for k in _PASS:
            if k in b:
                out.setdefault(k, []).append(b[k])
        for cam, (shape, dtype) in cams.items():
            present = cam in b
            out.setdefault(cam, []).append(b[cam] if present else np.zeros((rows, *shape), dtype=dtype))
            mk = "image_masks/" + cam.split("/", 1)[1]
            out.setdefault(mk, []).append(b[mk] if present else np.zeros(rows, dtype=bool))
        first = {k: v[0] for k, v in b.items()}
        groups = _groups_by_key(first)
        for key, slot in tactile.items():
            data = np.zeros((rows, slot.frames, slot.areas, *slot.sensor.shape), dtype=slot.dtype)
            area = np.full((rows, slot.areas), -1, dtype=np.int32)
            names = groups.get(key, [])
            pos = 0
            for n in names:
                arr = b[f"tactile/{n}"]
                k_n = arr.shape[2]
                data[:, :, pos : pos + k_n] = arr
                area[:, pos : pos + k_n] = b[f"tactile_area/{n}"]
                pos += k_n
            out.setdefault(f"tactile/{key}", []).append(data)
            out.setdefault(f"tactile_area/{key}", []).append(area)
            out.setdefault(f"tactile_area_mask/{key}", []).append(area >= 0)
            out.setdefault(f"tactile_present/{key}", []).append(np.full(rows, bool(names)))
            if slot.on_device:
                aff = (
                    b[f"tactile_affine/{names[0]}"]
                    if names
                    else np.zeros((rows, 2, slot.sensor.shape[-1]), np.float32)
                )
                clip = b[f"tactile_clip/{names[0]}"] if names else np.zeros(rows, np.float32)
                out.setdefault(f"tactile_affine/{key}", []).append(aff)
                out.setdefault(f"tactile_clip/{key}", []).append(clip)
    return {k: np.concatenate(v, axis=0) for k, v in out.items()}


def collate(samples: Sequence[dict], *, where: str = "") -> dict[str, np.ndarray]:
    """Stack one-domain samples on a new axis 0 (strings become ``<U`` arrays); key sets must agree."""
    keys = list(samples[0])
    for s in samples[1:]:
        if set(s) != set(keys):
            diff = sorted(set(s) ^ set(keys))
            raise DataError(f"samples of one batch have different keys ({diff}); {where}")
    out: dict[str, np.ndarray] = {}
    for k in keys:
        vals = [s[k] for s in samples]
        if isinstance(vals[0], str):
            out[k] = np.asarray(vals, dtype=str)
        else:
            try:
                out[k] = np.stack([np.asarray(v) for v in vals])
            except ValueError as err:
                shapes = sorted({np.shape(v) for v in vals})
                raise DataError(f"cannot batch {k!r}: shapes {shapes}; {where}") from err
    return out


def example_batch(
    sample: dict, image_keys: Sequence[str], camera_size: Sequence[int]
) -> dict[str, np.ndarray]:
    """One model sample (``data.source.to_model_sample``) -> this form with R = 1, as a one-domain device batch
    of one row: the policy's model inputs. Model cameras (``image_keys``) the sample lacks are black, masked out."""
    batch = stack_device_batches([collate([sample])], *build_schema([sample]))
    for key in image_keys:
        if f"images/{key}" not in batch:
            batch[f"images/{key}"] = np.zeros((1, *camera_size, 3), np.uint8)
            batch[f"image_masks/{key}"] = np.zeros((1,), bool)
    return batch
