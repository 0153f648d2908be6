"""The policy's robot transforms: a robot's observation -> the data pipeline's example, and unified -> robot actions.

``RobotInputs`` is the first of the policy's input transforms; after it come the training config's own
(``data.transforms.make_transforms``: prompt format, camera resize, tactile prepare, normalisation), so a robot's
observation becomes exactly the example the data pipeline builds from a recorded frame:

- ``images/<name>`` -> ``images/<model image key>`` (the layout's ``cameras``);
- ``state`` (robot layout, (S,)) -> unified (T = 1, 120) float64 (``robots.state_to_unified``);
- ``tactile/<group>`` (N, *D) -> (T = 1, N, *D), with ``tactile_area/<group>`` (the observation's, else the
  group's default slots), ``tactile_sensor/<group>`` and ``tactile_type/<group>`` of the model's encoder;
- ``prompt`` (or ``tokenized_prompt`` + ``tokenized_prompt_mask``, int32 / bool) passes on.

``RobotOutputs`` is the last output transform: unified chunk (H, 120) + current unified state (120,) -> robot
actions (H, A) float32 (``robots.unified_to_actions``). ``resolve_groups`` matches a layout's (or a checkpoint's)
tactile groups to the model's encoders; ``robot_input_spec`` is the observation contract of ``RobotInputs``;
``training_transforms`` builds the training config's transforms that follow ``RobotInputs``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any

import numpy as np

from ftp1_jax.data import normalize as norm_lib
from ftp1_jax.data import transforms as data_transforms
from ftp1_jax.embodiment.schema import TactileGroupSpec
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.embodiment.schema import match_sensor
from ftp1_jax.embodiment.schema import sensor_of
from ftp1_jax.embodiment.unified import NUM_TACTILE_SLOTS
from ftp1_jax.models.config import ModelConfig
from ftp1_jax.policies import robots as robots_lib
from ftp1_jax.policies.base import ArraySpec
from ftp1_jax.policies.base import PolicyInputSpec
from ftp1_jax.policies.base import StringSpec

FLOAT_DTYPES = ("float32", "float64")
INT_DTYPES = ("int32", "int64")


def resolve_groups(
    sensors: Sequence[TactileSensor],
    layout: robots_lib.RobotLayout,
    tactile_groups: Mapping[str, Mapping[str, TactileGroupSpec]],
    domain: str,
) -> tuple[TactileGroupSpec, ...] | None:
    """The groups a policy accepts, each with the model's encoder (of ``sensors``) as its sensor, or None (any
    group: no layout groups and no tactile config). The robot's groups come first; else the checkpoint's groups
    of ``domain``, all optional (a missing group leaves its slots empty). An optional robot group the model
    cannot encode is not offered."""
    declared = layout.tactile
    if declared is None:
        declared = tuple(tactile_groups.get(domain, {}).values())
        if not declared:
            return None
        where = f"tactile config of domain {domain!r}"
    else:
        where = f"robot {layout.name!r}"
    groups = []
    for g in declared:
        s = g.sensor
        try:
            enc = match_sensor(sensors, s.sensor, s.type, s.shape, where=f"{where} group {g.name!r}")
        except ValueError:
            if g.required or layout.tactile is None:
                raise
            continue
        groups.append(dataclasses.replace(g, sensor=enc))
    return tuple(groups)


def robot_cameras(layout: robots_lib.RobotLayout, image_keys: Sequence[str]) -> tuple[tuple[str, str], ...]:
    """(observation name, model image key) pairs: the layout's ``cameras``, else the model's image keys without
    the history suffix ``_0`` (``camera_main_rgb_0`` -> ``images/camera_main_rgb``)."""
    cams = layout.cameras
    if cams is None:
        cams = tuple((k[:-2] if k.endswith("_0") else k, k) for k in image_keys)
    unknown = [m for _, m in cams if m not in image_keys]
    if unknown:
        raise ValueError(
            f"robot {layout.name!r}: cameras map to {unknown}, which are not model image keys {list(image_keys)}"
        )
    return tuple(cams)


def check_encoders(example: Mapping[str, Any], sensors: Sequence[TactileSensor]) -> None:
    """Every tactile group of a transformed example (values (T, N, *shape)) must be one of the model's encoders
    ``sensors``; a group prepared to another key is an error naming it (the model would ignore it)."""
    keys = {s.key for s in sensors}
    for name in norm_lib.group_names(example):
        found = sensor_of(example, name)
        if found.key not in keys:
            raise ValueError(
                f"observation key 'tactile/{name}': prepared to {found.key}, which the model has no encoder for; "
                f"its encoders: {sorted(keys)}"
            )


def _text(value: Any) -> str | None:
    """A string observation value (str, or a numpy string array of one element) as str."""
    if value is None:
        return None
    if isinstance(value, np.ndarray):
        return str(value.reshape(-1)[0]) if value.size else ""
    return str(value)


@dataclasses.dataclass(frozen=True)
class RobotInputs:
    """One validated, flattened robot observation -> the data pipeline's example (module docstring).

    Attributes:
      layout: the robot layout (state and action vectors, ignored keys).
      cameras: (observation name, model image key) pairs.
      groups: the tactile groups resolved against the model (``resolve_groups``), or None to resolve each
        observation group by its ``tactile_sensor/<group>`` against ``sensors``.
      sensors: the model's tactile encoders.
      default_prompt: the prompt of an observation that carries none.
    """

    layout: robots_lib.RobotLayout
    cameras: tuple[tuple[str, str], ...]
    groups: tuple[TactileGroupSpec, ...] | None
    sensors: tuple[TactileSensor, ...]
    default_prompt: str | None = None

    def __call__(self, flat: Mapping[str, Any]) -> dict[str, Any]:
        state = np.asarray(flat["state"], np.float64)
        if not np.all(np.isfinite(state)):
            raise ValueError(
                f"observation key 'state': non-finite values at {np.flatnonzero(~np.isfinite(state)).tolist()}"
            )
        out: dict[str, Any] = {"state": robots_lib.state_to_unified(state, self.layout)[None]}
        for name, key in self.cameras:
            out[f"images/{key}"] = flat[f"images/{name}"]
        out.update(self._prompt(flat))
        for name in sorted({k.split("/", 1)[1] for k in flat if k.startswith("tactile/")}):
            out.update(self._group(flat, name))
        return out

    def _prompt(self, flat: Mapping[str, Any]) -> dict[str, Any]:
        if "tokenized_prompt" in flat or "tokenized_prompt_mask" in flat:
            if "tokenized_prompt" not in flat or "tokenized_prompt_mask" not in flat:
                raise ValueError(
                    "observation: 'tokenized_prompt' and 'tokenized_prompt_mask' must be given together "
                    f"(found only {'tokenized_prompt' if 'tokenized_prompt' in flat else 'tokenized_prompt_mask'})"
                )
            return {
                "tokenized_prompt": np.asarray(flat["tokenized_prompt"], np.int32),
                "tokenized_prompt_mask": np.asarray(flat["tokenized_prompt_mask"], bool),
            }
        text = _text(flat.get("prompt", self.default_prompt))
        if text is None:
            raise ValueError(
                "observation: expected 'prompt' (or 'tokenized_prompt' + 'tokenized_prompt_mask'); found neither, "
                "and the policy has no default_prompt"
            )
        return {"prompt": text}

    def _group(self, flat: Mapping[str, Any], name: str) -> dict[str, Any]:
        where = f"observation key 'tactile/{name}'"
        values = np.asarray(flat[f"tactile/{name}"])
        sensor = _text(flat.get(f"tactile_sensor/{name}"))
        ttype = _text(flat.get(f"tactile_type/{name}"))
        known = {g.name: g for g in self.groups or ()}.get(name)
        if known is not None:
            enc, default_areas = known.sensor, known.areas
        else:
            if sensor is None:
                raise ValueError(
                    f"{where}: 'tactile_sensor/{name}' is required for a group the policy does not know"
                )
            shape = values.shape[1:] if ttype != "image" else None
            enc = match_sensor(self.sensors, sensor, ttype, shape, where=where)
            default_areas = None
        if ttype is not None and ttype != enc.type:
            raise ValueError(
                f"{where}: tactile_type {ttype!r} does not match the encoder {enc.key} ({enc.type})"
            )
        areas = flat.get(f"tactile_area/{name}", default_areas)
        areas = None if areas is None else np.asarray(areas).reshape(-1)
        if areas is None or areas.size == 0 or areas.dtype.kind not in "iu":
            raise ValueError(
                f"{where}: 'tactile_area/{name}' (function-area slots, one per area) is required"
            )
        if values.ndim < 1 or values.shape[0] != areas.size:
            raise ValueError(
                f"{where}: expected {areas.size} areas (one per slot {areas.tolist()}) on axis 0, found shape "
                f"{values.shape}"
            )
        if areas.min() < 0 or areas.max() >= NUM_TACTILE_SLOTS:
            raise ValueError(
                f"observation key 'tactile_area/{name}': slots must be in 0..{NUM_TACTILE_SLOTS - 1}, "
                f"found {areas.tolist()}"
            )
        if values.dtype.kind == "f" and not np.all(np.isfinite(values)):
            raise ValueError(f"{where}: non-finite values")
        if enc.type != "image" and values.shape[1:] != enc.shape:
            raise ValueError(
                f"{where}: sensor {enc.sensor} ({enc.type}) expects areas of shape {enc.shape}, found values of "
                f"shape {values.shape} (N areas first)"
            )
        return {
            f"tactile/{name}": values[None],
            f"tactile_area/{name}": areas.astype(np.int32),
            f"tactile_sensor/{name}": enc.sensor,
            f"tactile_type/{name}": enc.type,
        }


@dataclasses.dataclass(frozen=True)
class RobotOutputs:
    """``actions`` unified (H, 120) raw scale + ``state`` unified (120,) -> robot actions (H, A) float32 (relative
    dims get the current state added)."""

    layout: robots_lib.RobotLayout

    def __call__(self, data: Mapping[str, Any]) -> dict[str, Any]:
        actions = robots_lib.unified_to_actions(data["actions"], data["state"], self.layout)
        return {**data, "actions": actions.astype(np.float32)}


def robot_inputs(
    cfg: ModelConfig,
    layout: robots_lib.RobotLayout,
    tactile_groups: Mapping[str, Mapping[str, TactileGroupSpec]],
    domain: str,
    default_prompt: str | None = None,
) -> RobotInputs:
    """``RobotInputs`` of ``layout`` for the model ``cfg``: its cameras (``robot_cameras``) and tactile groups
    (``resolve_groups``; none for a model without tactile input)."""
    groups = resolve_groups(cfg.tactile_sensors, layout, tactile_groups, domain) if cfg.has_tactile else ()
    cams = robot_cameras(layout, cfg.image_keys)
    return RobotInputs(layout, cams, groups, cfg.tactile_sensors, default_prompt)


def robot_input_spec(
    inputs: RobotInputs, *, token_len: int, action_horizon: int, action_dim: int
) -> PolicyInputSpec:
    """The observation ``inputs`` accepts (``docs/policy.md``, "The observation"); exact when its groups are known."""
    fields: dict[str, Any] = {}
    for name, _ in inputs.cameras:
        fields[f"images/{name}"] = ArraySpec((None, None, 3), ("uint8",))
    fields["state"] = ArraySpec((inputs.layout.state_dim,), FLOAT_DTYPES)
    fields["prompt"] = StringSpec(required=False, label="prompt")
    fields["tokenized_prompt"] = ArraySpec((token_len,), INT_DTYPES, required=False)
    fields["tokenized_prompt_mask"] = ArraySpec((token_len,), ("bool",), required=False)
    fields["noise"] = ArraySpec((action_horizon, action_dim), FLOAT_DTYPES, required=False)
    for g in inputs.groups or ():
        n, enc = len(g.areas), g.sensor
        shape = (n, None, None, 3) if enc.type == "image" and len(enc.shape) == 3 else (n, *enc.shape)
        if enc.type == "image" and len(enc.shape) == 2:
            shape = (n, None, None)
        dtypes = ("uint8", *FLOAT_DTYPES) if enc.type == "image" else (*FLOAT_DTYPES, "bool", *INT_DTYPES)
        fields[f"tactile/{g.name}"] = ArraySpec(shape, dtypes, required=g.required)
        fields[f"tactile_area/{g.name}"] = ArraySpec((n,), INT_DTYPES, required=False)
        fields[f"tactile_sensor/{g.name}"] = StringSpec(frozenset({enc.sensor}), "sensor", required=False)
        fields[f"tactile_type/{g.name}"] = StringSpec(frozenset({enc.type}), "tactile type", required=False)
    return PolicyInputSpec(fields=fields, allow_extra=inputs.groups is None)


def training_transforms(
    cfg: ModelConfig,
    norm_stats: Sequence[norm_lib.NormStats],
    *,
    domain: str,
    data: Mapping[str, Any] | None = None,
) -> data_transforms.Group:
    """The training config's transforms of a model: ``data.transforms.make_transforms`` with the data settings
    ``data`` (a training config's ``data`` section: ``image_size``, ``tactile_image_size``,
    ``use_domain_condition``, ``tactile_images_on_device``; defaults: the model's image size, the size of its
    image encoders, off, on). A sensor whose image encoders have no per-area shape ``(*tactile_image_size, 3)``
    gets its encoder's shape (``PrepareTactile.shapes``; one encoder of that sensor, else left to fail the
    encoder match with its name)."""
    data = dict(data or {})
    by_sensor: dict[str, set[tuple[int, ...]]] = {}
    for s in cfg.tactile_sensors:
        if s.type == "image":
            by_sensor.setdefault(s.sensor, set()).add(s.shape)
    size = data.get("tactile_image_size")
    if size is None:
        hwc = {
            shape[:2]
            for shapes in by_sensor.values()
            for shape in shapes
            if len(shape) == 3 and shape[2] == 3
        }
        size = hwc.pop() if len(hwc) == 1 else None
    size = None if size is None else (int(size[0]), int(size[1]))
    common = None if size is None else (*size, 3)
    own = {n: next(iter(v)) for n, v in by_sensor.items() if common not in v and len(v) == 1}
    camera = data.get("image_size") or cfg.image_size
    camera = (int(camera), int(camera)) if isinstance(camera, int) else (int(camera[0]), int(camera[1]))
    return data_transforms.make_transforms(
        domain=domain,
        image_size=camera,
        tactile_image_size=size,
        use_domain_condition=bool(data.get("use_domain_condition", False)),
        stats=norm_stats,
        tactile_images_on_device=bool(data.get("tactile_images_on_device", True)),
        tactile_shapes=tuple(own.items()),
    )
