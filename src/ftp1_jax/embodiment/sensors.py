"""Registry of tactile sensors: name -> type, per-area shape (as the loader delivers it) and default areas.

Entries live in ``configs/sensors/*.json`` (one JSON object, or a list of objects, per file; every file in
the folder is loaded, so adding a sensor is adding a file). Extra folders can be named in the environment
variable ``FTP1_SENSOR_CONFIG_DIRS`` (``os.pathsep``-separated). ``register_sensor`` adds one at run time.

Fields, spelled as ``TactileSensor``'s: ``sensor`` (the name, as stored in ``<side>_tactile_sensor_<group>``),
``type`` (``image`` | ``matrix`` | ``state`` | ``binary``), ``shape`` (the shape of one area **after** the
loader: image sensors are (224, 224, 3), FTP-1's size, the default ``data.tactile_image_size``; a config may
deliver them at another height and width, see ``matches``), ``areas`` (default function-area ids per hand,
0..23), and optional ``description``, ``evidence``, ``used_by``. The simulator reads its sensors' types and
areas here too (``sim/tactile.py``): this folder is the one table of sensors.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from collections.abc import Iterable
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any

from ftp1_jax.embodiment.schema import TACTILE_IMAGE_SIZE
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.embodiment.unified import AREAS_PER_HAND
from ftp1_jax.shared.configs import config_dir

JSON_FIELDS = ("sensor", "type", "shape", "areas", "description", "evidence", "used_by")


@dataclasses.dataclass(frozen=True)
class RegisteredSensor(TactileSensor):
    """A registry entry: the sensor itself (name, type, per-area shape: a ``TactileSensor``) and what the
    registry adds about it, which the model and the data never read: default function areas per hand (0..23),
    a description, the evidence for it and the data sets that use it. ``shape`` is what one area looks like
    after the loader (image sensors: (224, 224, 3))."""

    areas: tuple[int, ...] = ()
    description: str = ""
    evidence: str = ""
    used_by: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.type == "image" and self.shape != (TACTILE_IMAGE_SIZE, TACTILE_IMAGE_SIZE, 3):
            raise ValueError(
                f"sensor {self.sensor}: image sensors are delivered as (224, 224, 3) by the loader, found "
                f"{self.shape}"
            )
        areas = tuple(int(a) for a in self.areas)
        if any(not 0 <= a < AREAS_PER_HAND for a in areas):
            raise ValueError(f"sensor {self.sensor}: areas must be in 0..23, found {areas}")
        object.__setattr__(self, "areas", areas)
        object.__setattr__(self, "used_by", tuple(self.used_by))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, where: str = "") -> RegisteredSensor:
        """From a ``configs/sensors/*.json`` object: ``sensor``, ``type``, ``shape`` and optional ``areas``,
        ``description``, ``evidence``, ``used_by``."""
        where = where or str(d.get("sensor"))
        unknown = set(d) - set(JSON_FIELDS)
        if unknown:
            raise ValueError(
                f"sensor config {where}: unknown fields {sorted(unknown)}; expected fields {list(JSON_FIELDS)}"
            )
        missing = {"sensor", "type", "shape"} - set(d)
        if missing:
            raise ValueError(f"sensor config {where}: missing fields {sorted(missing)}")
        return cls(
            d["sensor"],
            d["type"],
            tuple(d["shape"]),
            tuple(d.get("areas", ())),
            d.get("description", ""),
            d.get("evidence", ""),
            tuple(d.get("used_by", ())),
        )

    def matches(self, found: TactileSensor) -> bool:
        """Whether data delivering ``found`` agrees with this entry: the same type and per-area shape, where an
        image sensor's height and width are the loader's choice (``data.tactile_image_size``, 224 by default),
        so only its channels must agree."""
        if found.sensor != self.sensor or found.type != self.type:
            return False
        if self.type == "image":
            return len(found.shape) == len(self.shape) and found.shape[-1] == self.shape[-1]
        return found.shape == self.shape

    def to_dict(self) -> dict[str, Any]:
        """The ``configs/sensors/*.json`` object (the inverse of ``from_dict``)."""
        return {
            "sensor": self.sensor,
            "type": self.type,
            "shape": list(self.shape),
            "areas": list(self.areas),
            "description": self.description,
            "evidence": self.evidence,
            "used_by": list(self.used_by),
        }


def default_config_dirs() -> list[pathlib.Path]:
    """The ``sensors`` config folder (``shared.configs.config_dir``: packaged, or ``$FTP1_CONFIG_DIR/sensors``),
    plus ``$FTP1_SENSOR_CONFIG_DIRS``."""
    dirs: list[pathlib.Path] = [config_dir("sensors")]
    extra = os.environ.get("FTP1_SENSOR_CONFIG_DIRS", "")
    dirs.extend(pathlib.Path(p) for p in extra.split(os.pathsep) if p)
    return dirs


def load_sensor_files(dirs: Iterable[pathlib.Path]) -> dict[str, RegisteredSensor]:
    """Parse every ``*.json`` in ``dirs`` (sorted by file name); duplicate names are an error."""
    out: dict[str, RegisteredSensor] = {}
    origin: dict[str, pathlib.Path] = {}
    for d in dirs:
        for file in sorted(pathlib.Path(d).glob("*.json")):
            try:
                payload = json.loads(file.read_text())
            except json.JSONDecodeError as err:
                raise ValueError(f"sensor config {file}: invalid JSON: {err}") from err
            for obj in payload if isinstance(payload, list) else [payload]:
                spec = RegisteredSensor.from_dict(obj, where=str(file))
                if spec.sensor in out:
                    raise ValueError(
                        f"sensor {spec.sensor!r} defined twice: {origin[spec.sensor]} and {file}"
                    )
                out[spec.sensor] = spec
                origin[spec.sensor] = file
    return out


_REGISTRY: dict[str, RegisteredSensor] | None = None


def _registry() -> dict[str, RegisteredSensor]:
    global _REGISTRY
    if _REGISTRY is None:
        _REGISTRY = load_sensor_files(default_config_dirs())
    return _REGISTRY


def reload_registry() -> None:
    """Drop run-time registrations and re-read the config folders."""
    global _REGISTRY
    _REGISTRY = None


def list_sensors() -> list[str]:
    """Registered sensor names, sorted."""
    return sorted(_registry())


def has_sensor(name: str) -> bool:
    return name in _registry()


def get_sensor(name: str) -> RegisteredSensor:
    """The registered spec of ``name``; an unknown name raises ``KeyError`` saying how to add it."""
    try:
        return _registry()[name]
    except KeyError:
        raise KeyError(
            f"unknown tactile sensor {name!r}; registered: {list_sensors()}. Add configs/sensors/{name}.json "
            f'(e.g. {{"sensor": "{name}", "type": "matrix", "shape": [4, 4, 3], "areas": [0, 1]}}) '
            "or call ftp1_jax.embodiment.sensors.register_sensor(...)"
        ) from None


def register_sensor(
    name: str | RegisteredSensor,
    type: str | None = None,
    shape: Sequence[int] | None = None,
    areas: Sequence[int] = (),
    *,
    description: str = "",
    overwrite: bool = False,
) -> RegisteredSensor:
    """Add a sensor at run time (the config folder is the persistent way). Returns the spec."""
    if isinstance(name, RegisteredSensor):
        spec = name
    else:
        if type is None or shape is None:
            raise ValueError("register_sensor: type and shape are required")
        spec = RegisteredSensor(name, type, tuple(shape), tuple(areas), description=description)
    reg = _registry()
    if spec.sensor in reg and reg[spec.sensor] != spec and not overwrite:
        raise ValueError(
            f"sensor {spec.sensor!r} is already registered as {reg[spec.sensor]}; pass overwrite=True"
        )
    reg[spec.sensor] = spec
    return spec
