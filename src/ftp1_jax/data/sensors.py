"""Registry of tactile sensors: name -> type, per-area shape (as the loader delivers it) and default areas.

Entries live in ``configs/sensors/*.json`` (one JSON object, or a list of objects, per file; every file in
the folder is loaded, so adding a sensor is adding a file). Extra folders can be named in the environment
variable ``FTP1_SENSOR_CONFIG_DIRS`` (``os.pathsep``-separated). ``register_sensor`` adds one at run time.

Fields: ``name`` (as stored in ``<side>_tactile_sensor_<group>``), ``type`` (``image`` | ``matrix`` |
``state`` | ``binary``), ``per_area_shape`` (the shape of one area **after** the loader: image sensors are
(224, 224, 3) because the loader resizes every image area), ``areas`` (default function-area ids per hand,
0..23), and optional ``description``, ``evidence``, ``used_by``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from collections.abc import Iterable
from collections.abc import Sequence

from ftp1_jax.embodiment.unified import AREAS_PER_HAND

TACTILE_TYPES = ("image", "matrix", "state", "binary")
IMAGE_SIZE = 224


@dataclasses.dataclass(frozen=True)
class SensorSpec:
    """One tactile sensor kind. ``per_area_shape`` is what one area looks like after the loader."""

    name: str
    type: str
    per_area_shape: tuple[int, ...]
    areas: tuple[int, ...] = ()
    description: str = ""
    evidence: str = ""
    used_by: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name:
            raise ValueError(f"SensorSpec: bad sensor name {self.name!r}")
        if self.type not in TACTILE_TYPES:
            raise ValueError(
                f"SensorSpec {self.name}: type must be one of {TACTILE_TYPES}, found {self.type!r}"
            )
        shape = tuple(int(s) for s in self.per_area_shape)
        if not shape or any(s <= 0 for s in shape):
            raise ValueError(
                f"SensorSpec {self.name}: per_area_shape must be non-empty positive, found {shape}"
            )
        if self.type == "image" and shape != (IMAGE_SIZE, IMAGE_SIZE, 3):
            raise ValueError(
                f"SensorSpec {self.name}: image sensors are delivered as (224, 224, 3) by the loader, found {shape}"
            )
        areas = tuple(int(a) for a in self.areas)
        if any(not 0 <= a < AREAS_PER_HAND for a in areas):
            raise ValueError(f"SensorSpec {self.name}: areas must be in 0..23, found {areas}")
        object.__setattr__(self, "per_area_shape", shape)
        object.__setattr__(self, "areas", areas)
        object.__setattr__(self, "used_by", tuple(self.used_by))

    @classmethod
    def from_dict(cls, d: dict, *, source: str = "") -> SensorSpec:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"sensor config {source or d.get('name')}: unknown fields {sorted(unknown)}")
        missing = {"name", "type", "per_area_shape"} - set(d)
        if missing:
            raise ValueError(f"sensor config {source or d.get('name')}: missing fields {sorted(missing)}")
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def tokenizer_key(spec: SensorSpec) -> str:
    """FTP-1's tokenizer / norm-stat key ``f"{sensor}_{type}_{'_'.join(per_area_shape)}"``."""
    return make_tokenizer_key(spec.name, spec.type, spec.per_area_shape)


def make_tokenizer_key(sensor: str, tactile_type: str, per_area_shape: Sequence[int]) -> str:
    """``<sensor>_<type>_<d1>_<d2>...`` from its parts, e.g. ``XelaUSkin_matrix_4_4_3``."""
    return f"{sensor}_{tactile_type}_{'_'.join(str(int(s)) for s in per_area_shape)}"


def default_config_dirs() -> list[pathlib.Path]:
    """The ``sensors`` config folder (``shared.configs.config_dir``: packaged, or ``$FTP1_CONFIG_DIR/sensors``),
    plus ``$FTP1_SENSOR_CONFIG_DIRS``."""
    from ftp1_jax.shared.configs import config_dir

    dirs: list[pathlib.Path] = [config_dir("sensors")]
    extra = os.environ.get("FTP1_SENSOR_CONFIG_DIRS", "")
    dirs.extend(pathlib.Path(p) for p in extra.split(os.pathsep) if p)
    return dirs


def load_sensor_files(dirs: Iterable[pathlib.Path]) -> dict[str, SensorSpec]:
    """Parse every ``*.json`` in ``dirs`` (sorted by file name); duplicate names are an error."""
    out: dict[str, SensorSpec] = {}
    origin: dict[str, pathlib.Path] = {}
    for d in dirs:
        for file in sorted(pathlib.Path(d).glob("*.json")):
            try:
                payload = json.loads(file.read_text())
            except json.JSONDecodeError as err:
                raise ValueError(f"sensor config {file}: invalid JSON: {err}") from err
            for obj in payload if isinstance(payload, list) else [payload]:
                spec = SensorSpec.from_dict(obj, source=str(file))
                if spec.name in out:
                    raise ValueError(f"sensor {spec.name!r} defined twice: {origin[spec.name]} and {file}")
                out[spec.name] = spec
                origin[spec.name] = file
    return out


_REGISTRY: dict[str, SensorSpec] | None = None


def _registry() -> dict[str, SensorSpec]:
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


def get_sensor(name: str) -> SensorSpec:
    """The registered spec of ``name``; an unknown name raises ``KeyError`` saying how to add it."""
    try:
        return _registry()[name]
    except KeyError:
        raise KeyError(
            f"unknown tactile sensor {name!r}; registered: {list_sensors()}. Add configs/sensors/{name}.json "
            f'(e.g. {{"name": "{name}", "type": "matrix", "per_area_shape": [4, 4, 3], "areas": [0, 1]}}) '
            "or call ftp1_jax.data.sensors.register_sensor(...)"
        ) from None


def register_sensor(
    name: str | SensorSpec,
    type: str | None = None,
    per_area_shape: Sequence[int] | None = None,
    areas: Sequence[int] = (),
    *,
    description: str = "",
    overwrite: bool = False,
) -> SensorSpec:
    """Add a sensor at run time (the config folder is the persistent way). Returns the spec."""
    if isinstance(name, SensorSpec):
        spec = name
    else:
        if type is None or per_area_shape is None:
            raise ValueError("register_sensor: type and per_area_shape are required")
        spec = SensorSpec(name, type, tuple(per_area_shape), tuple(areas), description=description)
    reg = _registry()
    if spec.name in reg and reg[spec.name] != spec and not overwrite:
        raise ValueError(
            f"sensor {spec.name!r} is already registered as {reg[spec.name]}; pass overwrite=True"
        )
    reg[spec.name] = spec
    return spec
