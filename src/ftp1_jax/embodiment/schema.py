"""The tactile input schema: what a sensor is, what a group of its areas is, and FTP-1's tactile input config.

- :class:`TactileSensor` ``(sensor, type, shape)``: one tactile sensor kind as an encoder sees it; ``.key`` is
  FTP-1's tokenizer / norm-stat key ``f"{sensor}_{type}_{'_'.join(shape)}"``. The model config's
  ``tactile_sensors``, the tactile bank's encoders, the sensor registry (``embodiment/sensors.py``), the trainer's
  batch keys and the policy's tactile groups all use this one type.
- :class:`TactileGroupSpec` ``(name, sensor, areas, frames, required)``: one group ``<side>_tactile_<group>`` of
  areas of one sensor on one hand, its areas as global function-area slots (0..47; the left hand's + 24 is
  applied once, by ``unified.tactile_slots``, where per-hand areas are read).
- :func:`parse_tactile_input_config`: the one parser of FTP-1's ``tactile_input_config(_file).json``.
- :func:`match_sensor`: pick a model's encoder by sensor name (and type; the shape breaks ties).

The numeric layout (120-D unified vector, 48 slots, 24 areas per hand, the left offset) is
``embodiment/unified.py``'s; this module imports it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any
from typing import Literal

from ftp1_jax.embodiment.unified import NUM_TACTILE_SLOTS

TACTILE_TYPES = ("image", "matrix", "state", "binary")
TACTILE_IMAGE_SIZE = 224  # FTP-1's loader resizes every image-type tactile area to 224 x 224 x 3
GROUP_FIELDS = ("shape", "function_areas", "sensor", "type")  # one tactile_input_config entry


@dataclasses.dataclass(frozen=True)
class TactileSensor:
    """One tactile sensor kind: name, type (``image|matrix|state|binary``) and per-area shape (without T and N).

    ``key`` is FTP-1's tokenizer key; the model has one encoder per key, and norm stats are keyed by it.
    """

    sensor: str
    type: str
    shape: tuple[int, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.sensor, str) or not self.sensor or "/" in self.sensor:
            raise ValueError(f"tactile sensor: expected a non-empty name without '/', found {self.sensor!r}")
        if self.type not in TACTILE_TYPES:
            raise ValueError(
                f"tactile sensor {self.sensor}: type must be one of {TACTILE_TYPES}, found {self.type!r}"
            )
        shape = tuple(int(s) for s in self.shape)
        if not shape or any(s <= 0 for s in shape):
            raise ValueError(
                f"tactile sensor {self.sensor} ({self.type}): per-area shape must be non-empty and positive, "
                f"found {shape}"
            )
        object.__setattr__(self, "shape", shape)

    @property
    def key(self) -> str:
        """FTP-1's tokenizer key ``{sensor}_{type}_{d1}_{d2}...``, e.g. ``XelaUSkin_matrix_4_4_3``."""
        return f"{self.sensor}_{self.type}_{'_'.join(str(d) for d in self.shape)}"

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, where: str = "tactile sensor") -> TactileSensor:
        """From ``{"sensor", "type", "shape"}`` (the model config's ``tactile_sensors`` entries)."""
        if isinstance(d, TactileSensor):
            return d
        missing = [k for k in ("sensor", "type", "shape") if k not in d]
        unknown = sorted(set(d) - {"sensor", "type", "shape"})
        if missing or unknown:
            raise ValueError(
                f"{where}: expected the fields sensor, type, shape; missing {missing}, unknown {unknown}"
            )
        return cls(str(d["sensor"]), str(d["type"]), tuple(d["shape"]))

    def to_dict(self) -> dict[str, Any]:
        """``{"sensor", "type", "shape"}`` (shape as a list), the inverse of ``from_dict``."""
        return {"sensor": self.sensor, "type": self.type, "shape": list(self.shape)}

    @classmethod
    def from_key(cls, key: str, shape: Sequence[int]) -> TactileSensor:
        """The sensor whose ``key`` is ``key``, given its per-area ``shape`` (a batch's ``tactile/<key>`` array)."""
        shape = tuple(int(d) for d in shape)
        suffix = "_" + "_".join(str(d) for d in shape)
        head = key[: -len(suffix)] if key.endswith(suffix) else ""
        sensor, _, ttype = head.rpartition("_")
        if not sensor or ttype not in TACTILE_TYPES:
            raise ValueError(
                f"tactile key {key!r}: expected <sensor>_<type>_<per-area shape {'_'.join(map(str, shape))}> "
                f"with a type in {TACTILE_TYPES}"
            )
        return cls(sensor, ttype, shape)


def image_hwc(shape: Sequence[int]) -> tuple[tuple[int, int], int, Literal["hwc", "chw", "hw"]]:
    """Per-area image shape -> ((H, W), channels, layout); (3, H, W) is channels-first as in FTP-1."""
    shape = tuple(shape)
    if len(shape) == 2:
        return (shape[0], shape[1]), 1, "hw"
    if len(shape) == 3 and shape[0] == 3:
        return (shape[1], shape[2]), 3, "chw"
    if len(shape) == 3:
        return (shape[0], shape[1]), shape[2], "hwc"
    raise ValueError(f"image tactile shape must be (H, W), (H, W, C) or (3, H, W), found {shape}")


def unique_sensors(
    items: Iterable[TactileSensor | tuple[str, str, Sequence[int]]],
) -> tuple[TactileSensor, ...]:
    """Sensors (or plain (sensor, type, per-area shape) triples) -> one per key, in first-seen order."""
    out: dict[str, TactileSensor] = {}
    for item in items:
        s = (
            item
            if isinstance(item, TactileSensor)
            else TactileSensor(str(item[0]), str(item[1]), tuple(item[2]))
        )
        out.setdefault(s.key, s)
    return tuple(out.values())


@dataclasses.dataclass(frozen=True)
class TactileGroupSpec:
    """One tactile group: the areas of one sensor on one hand, as FTP-1 names them (``<side>_tactile_<group>``).

    Attributes:
      name: the group name, e.g. ``right_tactile_gelsight`` (observation / sample keys ``tactile/<name>``).
      sensor: the sensor of every area.
      areas: global function-area slots, one per area (0..47: 0-23 right hand, 24-47 left hand).
      frames: history frames T of the group's values (T, N, *shape); FTP-1 releases T = 1.
      required: whether an observation must carry the group (a missing optional group leaves its slots empty).
    """

    name: str
    sensor: TactileSensor
    areas: tuple[int, ...]
    frames: int = 1
    required: bool = False

    def __post_init__(self) -> None:
        areas = tuple(int(a) for a in self.areas)
        bad = [a for a in areas if not 0 <= a < NUM_TACTILE_SLOTS]
        if not areas or bad:
            raise ValueError(
                f"tactile group {self.name!r}: expected areas in 0..{NUM_TACTILE_SLOTS - 1}, found {list(areas)}"
            )
        if not isinstance(self.sensor, TactileSensor):
            raise ValueError(
                f"tactile group {self.name!r}: expected a TactileSensor, found {type(self.sensor).__name__}"
            )
        if int(self.frames) < 1:
            raise ValueError(f"tactile group {self.name!r}: frames must be >= 1, found {self.frames}")
        object.__setattr__(self, "areas", areas)
        object.__setattr__(self, "frames", int(self.frames))
        object.__setattr__(self, "required", bool(self.required))

    @property
    def side(self) -> str:
        """``left`` for ``left_*`` groups, else ``right`` (FTP-1's group names start with the side)."""
        return "left" if self.name.startswith("left") else "right"


def parse_tactile_input_config(
    config: Mapping[str, Any], where: str = "tactile_input_config_file.json"
) -> dict[str, dict[str, TactileGroupSpec]]:
    """FTP-1 ``{domain: {group: {"shape": [T, N, *D], "function_areas": [N slots], "sensor", "type"}}}`` ->
    ``{domain: {group: TactileGroupSpec}}``. ``function_areas`` are global slots (left groups already + 24, as
    FTP-1 and ``data/norm_stats.py`` write them); every group is optional."""
    if not isinstance(config, Mapping):
        raise ValueError(f"{where}: expected {{domain: {{group: entry}}}}, found {type(config).__name__}")
    domains: dict[str, dict[str, TactileGroupSpec]] = {}
    for domain, groups in config.items():
        if not isinstance(groups, Mapping):
            raise ValueError(f"{where}: {domain}: expected {{group: entry}}, found {type(groups).__name__}")
        domains[str(domain)] = {}
        for name, entry in groups.items():
            loc = f"{where}: {domain}/{name}"
            missing = [f for f in GROUP_FIELDS if not isinstance(entry, Mapping) or f not in entry]
            if missing:
                raise ValueError(f"{loc}: missing fields {missing} (expected {list(GROUP_FIELDS)})")
            shape = tuple(int(s) for s in entry["shape"])
            if len(shape) < 3:
                raise ValueError(f"{loc}: shape must be [T, N, *D], found {list(shape)}")
            areas = tuple(int(a) for a in entry["function_areas"])
            if len(areas) != shape[1]:
                raise ValueError(f"{loc}: {len(areas)} function_areas for N={shape[1]} areas")
            try:
                sensor = TactileSensor(str(entry["sensor"]), str(entry["type"]), shape[2:])
                group = TactileGroupSpec(str(name), sensor, areas, frames=shape[0])
            except ValueError as err:
                raise ValueError(f"{loc}: {err}") from err
            domains[str(domain)][str(name)] = group
    return domains


def match_sensor(
    candidates: Sequence[TactileSensor],
    sensor: str,
    ttype: str | None = None,
    shape: Sequence[int] | None = None,
    *,
    where: str = "",
) -> TactileSensor:
    """The one of ``candidates`` (e.g. a model's encoders) for ``sensor`` (and ``ttype``; ``shape`` breaks ties)."""
    found = [s for s in candidates if s.sensor == sensor and (ttype is None or s.type == ttype)]
    if not found:
        raise ValueError(
            f"{where}: the model has no tactile encoder for sensor {sensor!r}"
            + (f" of type {ttype!r}" if ttype else "")
            + f"; its encoders: {[s.key for s in candidates]}"
        )
    if len(found) > 1 and shape is not None:
        exact = [s for s in found if tuple(s.shape) == tuple(shape)]
        found = exact or found
    if len(found) > 1:
        raise ValueError(
            f"{where}: sensor {sensor!r} matches several encoders {[s.key for s in found]}; send areas of one "
            "of their shapes"
        )
    return found[0]


def sensor_of(example: Mapping[str, Any], group: str, *, lead: int = 2) -> TactileSensor:
    """The sensor of tactile group ``group`` of a flat example: ``tactile_sensor/<group>`` and
    ``tactile_type/<group>`` strings, and the per-area shape of ``tactile/<group>`` after its ``lead`` leading
    axes ((T, N, *shape): 2, the loader's and the policy's examples; (N, *shape): 1, one robot frame)."""
    keys = [f"tactile/{group}", f"tactile_sensor/{group}", f"tactile_type/{group}"]
    missing = [k for k in keys if k not in example]
    if missing:
        raise KeyError(f"tactile group {group!r} lacks {missing}; the example has {sorted(example)}")
    values = example[keys[0]]
    shape = tuple(int(d) for d in getattr(values, "shape", ()))
    if len(shape) <= lead:
        raise ValueError(
            f"'{keys[0]}': expected {lead} leading axes then the per-area shape, found shape {shape}"
        )
    return TactileSensor(str(example[keys[1]]), str(example[keys[2]]), shape[lead:])
