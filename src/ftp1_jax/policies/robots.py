"""Robot layouts: how a robot's own state / action vectors, cameras and tactile groups map onto FTP-1's spaces.

A ``RobotLayout`` is a frozen description, loaded from ``configs/robots/<name>.toml`` or built in code:

- ``state_dims[j]``: the unified (120-D) dim that robot state entry ``j`` occupies; unified dims no robot entry
  fills are zero, or ``state_constants`` (e.g. the identity relative wrist pose ``[0,0,0,1,0,0,0,1,0]``).
- ``action_dims[j]``: the unified dim robot action entry ``j`` is read from (default: ``state_dims``).
- ``relative_dims``: unified dims whose predicted action is relative to the current state (FTP-1's ``mix``
  joint representation: arm joints and hand slots relative, the gripper slot 28 absolute). The robot command is
  ``action[d] + state[d]`` there. Each must be filled by the state.
- ``cameras``: ``(observation name, model image key)`` pairs; ``None`` derives them from the model (its image
  keys without the history suffix ``_0``, e.g. ``camera_main_rgb_0`` -> ``images/camera_main_rgb``).
- ``tactile``: the tactile groups the robot provides; ``None`` takes them from the checkpoint's tactile input
  config for the domain (FTP-1's ``tactile_input_config_file.json``), else accepts any group.
- ``ignored_keys``: top-level observation keys dropped before validation (e.g. the simulator's
  ``privileged`` ground truth).

The identity layout (``IDENTITY``) is the unified space itself, with no relative conversion: the policy then
returns exactly what the model (and FTP-1's ``FTP1InferenceWrapper``) outputs after unnormalisation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from ftp1_jax.embodiment import unified
from ftp1_jax.embodiment.schema import TactileGroupSpec
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.embodiment.sensors import get_sensor
from ftp1_jax.embodiment.sensors import has_sensor
from ftp1_jax.shared.configs import config_dir
from ftp1_jax.shared.presets import load_preset

UNIFIED_DIM = unified.ACTION_DIM


def _dims(values: Any, what: str, where: str) -> tuple[int, ...]:
    dims = tuple(int(d) for d in values)
    bad = [d for d in dims if not 0 <= d < UNIFIED_DIM]
    if bad:
        raise ValueError(f"{where}: {what} must be unified dims in 0..{UNIFIED_DIM - 1}, found {bad}")
    if len(set(dims)) != len(dims):
        raise ValueError(f"{where}: {what} holds duplicate unified dims {sorted(dims)}")
    return dims


@dataclasses.dataclass(frozen=True)
class RobotLayout:
    """A robot's state / action / camera / tactile layout against the 120-D unified space (module docstring)."""

    name: str
    state_dims: tuple[int, ...] = tuple(range(UNIFIED_DIM))
    action_dims: tuple[int, ...] | None = None
    relative_dims: tuple[int, ...] = ()
    state_constants: tuple[tuple[int, float], ...] = ()
    cameras: tuple[tuple[str, str], ...] | None = None
    tactile: tuple[TactileGroupSpec, ...] | None = None
    ignored_keys: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        where = f"robot layout {self.name!r}"
        state = _dims(self.state_dims, "state_dims", where)
        action = state if self.action_dims is None else _dims(self.action_dims, "action_dims", where)
        rel = _dims(self.relative_dims, "relative_dims", where)
        missing = sorted(set(rel) - set(state))
        if missing:
            raise ValueError(
                f"{where}: relative_dims {missing} are not filled by the state (state_dims), so the current "
                "value to add is unknown"
            )
        consts = tuple((int(d), float(v)) for d, v in dict(self.state_constants).items())
        clash = sorted({d for d, _ in consts} & set(state))
        if clash:
            raise ValueError(f"{where}: state_constants set dims {clash} that state_dims also fill")
        _dims([d for d, _ in consts], "state_constants dims", where)
        cams = None if self.cameras is None else tuple((str(a), str(b)) for a, b in self.cameras)
        groups = None if self.tactile is None else tuple(self.tactile)
        if groups is not None:
            names = [g.name for g in groups]
            if len(set(names)) != len(names):
                raise ValueError(f"{where}: duplicate tactile group names {names}")
        object.__setattr__(self, "state_dims", state)
        object.__setattr__(self, "action_dims", action)
        object.__setattr__(self, "relative_dims", rel)
        object.__setattr__(self, "state_constants", consts)
        object.__setattr__(self, "cameras", cams)
        object.__setattr__(self, "tactile", groups)
        object.__setattr__(self, "ignored_keys", tuple(self.ignored_keys))

    @property
    def state_dim(self) -> int:
        """Length of the robot's own state vector."""
        return len(self.state_dims)

    @property
    def action_dim(self) -> int:
        """Length of the robot's own action vector."""
        return len(self.action_dims)

    @property
    def is_identity(self) -> bool:
        """True when robot vectors are the unified vectors and nothing is relative."""
        ident = tuple(range(UNIFIED_DIM))
        return (
            self.state_dims == ident
            and self.action_dims == ident
            and not self.relative_dims
            and not self.state_constants
        )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, where: str = "robot layout") -> RobotLayout:
        """Build from a TOML-style dict: ``name``, ``state_dims``, ``action_dims``, ``relative_dims``,
        ``state_constants`` ({dim: value}), ``cameras`` ({obs name: model key}), ``[[tactile]]`` tables
        (``tactile_group_from_dict``), ``ignored_keys``. Dim lists may hold ``"a:b"`` ranges."""
        d = dict(d)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {unknown}; known fields: {sorted(known)}")
        for key in ("state_dims", "action_dims", "relative_dims"):
            if d.get(key) is not None:
                d[key] = unified.expand_dims(d[key], f"{where}: {key}")
        if "state_constants" in d:
            d["state_constants"] = tuple((int(k), float(v)) for k, v in dict(d["state_constants"]).items())
        if d.get("cameras") is not None:
            d["cameras"] = tuple(dict(d["cameras"]).items())
        if d.get("tactile") is not None:
            d["tactile"] = tuple(
                g if isinstance(g, TactileGroupSpec) else tactile_group_from_dict(g, where=where)
                for g in d["tactile"]
            )
        d.setdefault("name", where)
        return cls(**d)


def tactile_group_from_dict(d: Mapping[str, Any], *, where: str = "robot layout") -> TactileGroupSpec:
    """A ``[[tactile]]`` table -> ``TactileGroupSpec``: ``name``, ``sensor`` (a name), ``areas`` (slots 0..47, the
    left hand's per-hand area + 24), optional ``required`` (default true), ``type`` and ``shape``. Type and
    shape default to the sensor registry's (``configs/sensors/<sensor>.json``); the policy then serves the
    checkpoint's encoder of that sensor and type (``schema.match_sensor``), resizing image areas to it."""
    d = dict(d)
    known = {"name", "sensor", "areas", "required", "type", "shape"}
    missing, unknown = sorted({"name", "sensor", "areas"} - set(d)), sorted(set(d) - known)
    if missing or unknown:
        raise ValueError(
            f"{where}: tactile group {d.get('name')!r}: missing fields {missing}, unknown fields {unknown}; "
            f"known: {sorted(known)}"
        )
    name = str(d["sensor"])
    if "type" not in d or "shape" not in d:
        if not has_sensor(name):
            raise ValueError(
                f"{where}: tactile group {d['name']!r}: sensor {name!r} is not in the sensor registry; give its "
                "type and shape in the table, or add configs/sensors/" + name + ".json"
            )
        reg = get_sensor(name)
        d.setdefault("type", reg.type)
        d.setdefault("shape", reg.shape)
    sensor = TactileSensor(name, str(d["type"]), tuple(d["shape"]))
    return TactileGroupSpec(str(d["name"]), sensor, tuple(d["areas"]), required=bool(d.get("required", True)))


IDENTITY = RobotLayout("identity")
"""The unified layout itself: state and actions are 120-D unified vectors, nothing relative."""


def get_robot_layout(name: str | RobotLayout | Mapping[str, Any] | None) -> RobotLayout:
    """A layout by name (``configs/robots/<name>.toml``; ``identity`` / None = ``IDENTITY``), dict or itself."""
    if name is None or name == "identity":
        return IDENTITY
    if isinstance(name, RobotLayout):
        return name
    if isinstance(name, Mapping):
        return RobotLayout.from_dict(name)
    folder = config_dir("robots")
    data = load_preset(folder, name, "robot layout")
    data.setdefault("name", name)
    return RobotLayout.from_dict(data, where=str(folder / f"{name}.toml"))


# ---------------------------------------------------------------------------------------------------------
# pure mappings


def state_to_unified(state: np.ndarray, layout: RobotLayout) -> np.ndarray:
    """Robot state (..., S) -> unified state (..., 120) float64 (unfilled dims 0 or ``state_constants``)."""
    state = np.asarray(state, np.float64)
    if state.shape[-1:] != (layout.state_dim,):
        raise ValueError(
            f"robot layout {layout.name!r}: expected a state of length {layout.state_dim}, found shape {state.shape}"
        )
    out = np.zeros((*state.shape[:-1], UNIFIED_DIM), np.float64)
    for d, v in layout.state_constants:
        out[..., d] = v
    out[..., list(layout.state_dims)] = state
    return out


def unified_to_actions(actions: np.ndarray, unified_state: np.ndarray, layout: RobotLayout) -> np.ndarray:
    """Unified action chunk (H, 120) + current unified state (120,) -> robot actions (H, A) float64.

    Relative dims get the current state added (absolute commands); other dims are copied.
    """
    actions = np.asarray(actions, np.float64)
    if actions.shape[-1] != UNIFIED_DIM:
        raise ValueError(f"expected unified actions (..., {UNIFIED_DIM}), found shape {actions.shape}")
    out = actions.copy()
    rel = [d for d in layout.relative_dims if d in set(layout.action_dims)]
    if rel:
        out[..., rel] = out[..., rel] + np.asarray(unified_state, np.float64)[..., None, rel]
    return out[..., list(layout.action_dims)]


def actions_to_unified(actions: np.ndarray, unified_state: np.ndarray, layout: RobotLayout) -> np.ndarray:
    """Inverse of ``unified_to_actions``: robot actions (H, A) + unified state (120,) -> unified (H, 120).

    Dims the robot does not command are 0 (what FTP-1's mask leaves unsupervised).
    """
    actions = np.asarray(actions, np.float64)
    if actions.shape[-1:] != (layout.action_dim,):
        raise ValueError(
            f"robot layout {layout.name!r}: expected actions of width {layout.action_dim}, found shape {actions.shape}"
        )
    out = np.zeros((*actions.shape[:-1], UNIFIED_DIM), np.float64)
    out[..., list(layout.action_dims)] = actions
    rel = [d for d in layout.relative_dims if d in set(layout.action_dims)]
    if rel:
        out[..., rel] = out[..., rel] - np.asarray(unified_state, np.float64)[..., None, rel]
    return out
