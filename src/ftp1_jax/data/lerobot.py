"""A LeRobot dataset (v2.1 or v3.0) as an FTP-1 store: the mapping file and ``LeRobotEpisodeReader``.

A **mapping** (JSON, ``LeRobotMapping.load(path)``) says which LeRobot features are what::

    {"cameras": {"camera_main_rgb": "observation.images.top",          # FTP-1 camera key -> feature
                 "right_wrist_camera_rgb": "observation.images.wrist"},
     "state": {"feature": "observation.state", "robot": "arm7_gripper"},  # a layout of configs/robots/
     "actions": {"feature": "action"},           # or "state": FTP-1's own rule, actions = future states
     "prompt": "task",                           # the frame's task; or a fixed string; or null ("finish tasks.")
     "tactile": [{"feature": "observation.tactile", "side": "right", "group": "xela",
                  "sensor": "XelaUSkin", "areas": [0, 1]}]}

The robot layout's ``state_dims`` place the state vector in the 120-D unified space (``action_dims`` the action
vector; default the same dims). Only joint dims can come from a LeRobot vector: arm joints (a prefix of dims
9..15 / 57..63), hand slots (16..47 / 64..95; slot 28 is the gripper) and supplementary joints (a prefix of
105..119). Tactile groups name a sensor of the registry (``configs/sensors/``): its type comes from there, and the
feature's per-frame shape must be (N areas, *per-area shape) (image sensors: (H, W, 3) or (N, H, W, 3), any
size; the loader resizes them).

``LeRobotEpisodeReader(root, mapping)`` then presents the dataset as FTP-1's zarr contract does (the
``ZarrEpisodeReader`` API: ``keys``, ``episode_bounds``, ``read_range``, ...), with keys
``<side>_arm_joints``, ``<side>_hand_joints`` + ``_idx``, ``supplementary_joints``, the cameras,
``sub_task_instruction`` and ``<side>_tactile_{data,area,sensor,type}_<group>``. ``data.sample.read_example``
therefore builds its samples by the zarr path's own code: the same horizon, masks, end-of-episode padding and
instruction-change rule. With ``actions.feature`` the action rows come from that feature instead of the
future states (``recorded_actions``), in the same representation (``action_joint_rep``: ``mix`` makes arm and
hand values relative to the current state, the gripper slot absolute).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from collections.abc import Mapping
from typing import Any

import numpy as np

from ftp1_jax.data.errors import DataError
from ftp1_jax.data.lerobot_format import LeRobotDataset
from ftp1_jax.data.zarr_io import CAMERA_KEYS
from ftp1_jax.embodiment import sensors as sensor_registry
from ftp1_jax.embodiment.unified import ACTION_DIM
from ftp1_jax.embodiment.unified import ARM_JOINT_DIM
from ftp1_jax.embodiment.unified import GRIPPER_HAND_SLOT
from ftp1_jax.embodiment.unified import HAND_SLOTS
from ftp1_jax.embodiment.unified import SIDE_OFFSETS
from ftp1_jax.embodiment.unified import SUPPLEMENTARY_DIM
from ftp1_jax.embodiment.unified import expand_dims
from ftp1_jax.shared.configs import config_dir
from ftp1_jax.shared.presets import load_preset

SUPP_START = 105
MAPPING_FIELDS = ("cameras", "state", "actions", "prompt", "tactile", "description")


def robot_dims(robot: str | Mapping[str, Any], where: str) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(state_dims, action_dims) of a robot layout: a name in ``configs/robots/``, a ``.toml`` path or a dict."""
    if isinstance(robot, Mapping):
        data = dict(robot)
    else:
        data = load_preset(config_dir("robots"), str(robot), "robot layout")
    if "state_dims" not in data:
        raise ValueError(f"{where}: robot layout {robot!r} has no state_dims (a LeRobot state needs them)")
    state = expand_dims(data["state_dims"], f"{where}: state_dims")
    action = expand_dims(data["action_dims"], f"{where}: action_dims") if data.get("action_dims") else state
    return state, action


@dataclasses.dataclass(frozen=True)
class TactileFeature:
    """One tactile group from a LeRobot array feature: ``<side>_tactile_<group>`` of a registered sensor."""

    feature: str
    side: str
    group: str
    sensor: str
    areas: tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class LeRobotMapping:
    """Which LeRobot features are FTP-1's cameras, state, actions, prompt and tactile groups (module docstring)."""

    cameras: tuple[tuple[str, str], ...]
    state_feature: str
    state_dims: tuple[int, ...]
    action_feature: str | None = None  # None: FTP-1's rule (actions = future states)
    action_dims: tuple[int, ...] = ()
    prompt: str | None = "task"  # "task": the frame's task; None: no instruction; else a fixed string
    tactile: tuple[TactileFeature, ...] = ()
    source: str = "<dict>"

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, source: str = "<dict>") -> LeRobotMapping:
        """Parse and check a mapping dict; errors name ``source`` and the field."""
        unknown = sorted(set(d) - set(MAPPING_FIELDS))
        if unknown:
            raise ValueError(f"{source}: unknown mapping fields {unknown}; known: {list(MAPPING_FIELDS)}")
        cams = d.get("cameras") or {}
        if not isinstance(cams, Mapping) or not cams:
            raise ValueError(
                f"{source}: 'cameras' must map FTP-1 camera keys {list(CAMERA_KEYS)} to features"
            )
        bad = sorted(set(cams) - set(CAMERA_KEYS))
        if bad:
            raise ValueError(f"{source}: cameras {bad} are not FTP-1 camera keys {list(CAMERA_KEYS)}")
        state = d.get("state")
        if not isinstance(state, Mapping) or "feature" not in state or "robot" not in state:
            raise ValueError(f"{source}: 'state' must be {{'feature': <LeRobot feature>, 'robot': <layout>}}")
        state_dims, action_dims = robot_dims(state["robot"], f"{source}: state.robot")
        _split_dims(state_dims, f"{source}: state.robot state_dims")
        actions = d.get("actions", "state")
        if actions == "state":
            action_feature = None
        elif isinstance(actions, Mapping) and "feature" in actions:
            action_feature = str(actions["feature"])
            extra = sorted(set(action_dims) - set(state_dims))
            if extra:
                raise ValueError(
                    f"{source}: the robot's action_dims {extra} are not in its state_dims; relative actions "
                    "need the current state of every commanded dim"
                )
        else:
            raise ValueError(f"{source}: 'actions' must be \"state\" or {{'feature': <LeRobot feature>}}")
        prompt = d.get("prompt", "task")
        groups = []
        for i, g in enumerate(d.get("tactile") or []):
            miss = sorted({"feature", "side", "group", "sensor", "areas"} - set(g))
            if miss:
                raise ValueError(f"{source}: tactile[{i}] lacks {miss}")
            if g["side"] not in SIDE_OFFSETS:
                raise ValueError(
                    f"{source}: tactile[{i}].side must be 'right' or 'left', found {g['side']!r}"
                )
            if not sensor_registry.has_sensor(str(g["sensor"])):
                raise ValueError(
                    f"{source}: tactile[{i}].sensor {g['sensor']!r} is not in the sensor registry "
                    f"({sensor_registry.list_sensors()}); add configs/sensors/{g['sensor']}.json"
                )
            groups.append(
                TactileFeature(
                    str(g["feature"]), str(g["side"]), str(g["group"]), str(g["sensor"]), tuple(g["areas"])
                )
            )
        return cls(
            cameras=tuple((str(k), str(v)) for k, v in cams.items()),
            state_feature=str(state["feature"]),
            state_dims=state_dims,
            action_feature=action_feature,
            action_dims=action_dims if action_feature else (),
            prompt=None if prompt is None else str(prompt),
            tactile=tuple(groups),
            source=source,
        )

    @classmethod
    def load(cls, path: str | os.PathLike) -> LeRobotMapping:
        """From a JSON file (see the module docstring)."""
        path = pathlib.Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"LeRobot mapping file does not exist: {path}")
        return cls.from_dict(json.loads(path.read_text()), source=str(path))


def _split_dims(dims: tuple[int, ...], where: str) -> dict[str, tuple[list[int], list[int]]]:
    """Unified dims -> {FTP-1 key: (vector positions, unified dims)} for arm, hand and supplementary keys."""
    out: dict[str, tuple[list[int], list[int]]] = {}
    for pos, d in enumerate(dims):
        if not 0 <= d < ACTION_DIM:
            raise ValueError(f"{where}: unified dim {d} outside 0..{ACTION_DIM - 1}")
        if d >= SUPP_START:
            key = "supplementary_joints"
        else:
            side = "right" if d < 48 else "left"
            local = d - SIDE_OFFSETS[side]
            if 9 <= local < 9 + ARM_JOINT_DIM:
                key = f"{side}_arm_joints"
            elif 16 <= local < 16 + HAND_SLOTS:
                key = f"{side}_hand_joints"
            else:
                raise ValueError(
                    f"{where}: unified dim {d} is a wrist-pose or head dim; a LeRobot state vector can fill arm "
                    "joints, hand slots and supplementary joints only"
                )
        out.setdefault(key, ([], []))
        out[key][0].append(pos)
        out[key][1].append(d)
    for key, (_, ds) in out.items():
        if key.endswith("hand_joints"):
            continue
        first = SUPP_START if key == "supplementary_joints" else 9 + SIDE_OFFSETS[key.split("_")[0]]
        if sorted(ds) != list(range(first, first + len(ds))) or ds != sorted(ds):
            raise ValueError(f"{where}: {key} dims must be a prefix from {first} in order, found {ds}")
        if key == "supplementary_joints" and len(ds) > SUPPLEMENTARY_DIM:
            raise ValueError(f"{where}: more than {SUPPLEMENTARY_DIM} supplementary dims")
    # a side with arm joints needs hand keys (FTP-1 zeroes a side without <side>_hand_joints)
    for side in ("right", "left"):
        if f"{side}_arm_joints" in out:
            out.setdefault(f"{side}_hand_joints", ([], []))
    return out


def _joint_relative(dims: list[int] | tuple[int, ...], rep: str) -> np.ndarray:
    """Which unified joint ``dims`` FTP-1's action joint representation ``rep`` makes relative (bool mask)."""
    rep = "absolute" if rep in ("abs", "absolute") else rep
    out = []
    for d in dims:
        if rep == "relative":
            out.append(True)
        elif rep == "mix":
            local = d - (48 if 48 <= d < 96 else 0)
            out.append(d < SUPP_START and local != 16 + GRIPPER_HAND_SLOT)
        else:
            out.append(False)
    return np.asarray(out, dtype=bool)


class LeRobotEpisodeReader:
    """A LeRobot dataset behind FTP-1's store API (module docstring); ``path`` is the dataset root."""

    def __init__(
        self,
        root: str | os.PathLike,
        mapping: LeRobotMapping | str | os.PathLike,
        *,
        max_open_files: int = 8,
        max_open_videos: int = 8,
    ):
        self.mapping = mapping if isinstance(mapping, LeRobotMapping) else LeRobotMapping.load(mapping)
        self.dataset = LeRobotDataset(root, max_open_files=max_open_files, max_open_videos=max_open_videos)
        self.path = self.dataset.root
        ds, m = self.dataset, self.mapping
        loc = f"file={ds.info_path}, mapping={m.source}"
        self._keys: dict[str, tuple[str, Any]] = {}  # FTP-1 key -> (kind, payload)
        self._shapes: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
        for cam, feat in m.cameras:
            f = ds.feature(feat)
            shape = ds.feature_shape(feat)
            if f["dtype"] not in ("video", "image") or len(shape) != 3 or shape[2] != 3:
                raise DataError(
                    f"camera {cam} maps to feature {feat!r} of dtype {f['dtype']} and per-frame shape "
                    f"{tuple(f['shape'])}; a camera needs a video or image feature of (H, W, 3): {loc}, key={feat}"
                )
            self._keys[cam] = ("camera", feat)
            self._shapes[cam] = (shape, np.dtype(np.uint8))
        self._check_vector(m.state_feature, len(m.state_dims), "state", loc)
        for key, (pos, dims) in _split_dims(m.state_dims, m.source).items():
            self._keys[key] = ("state", np.asarray(pos, np.int64))
            self._shapes[key] = ((len(pos),), np.dtype(np.float64))
            if key.endswith("hand_joints"):
                side = key.split("_")[0]
                idx = np.asarray(dims, np.int64) - SIDE_OFFSETS[side] - 16
                self._keys[f"{key}_idx"] = ("constant", idx.astype(np.int32))
                self._shapes[f"{key}_idx"] = ((len(idx),), np.dtype(np.int32))
        if m.action_feature is not None:
            self._check_vector(m.action_feature, len(m.action_dims), "actions", loc)
            pos_of = {d: p for p, d in enumerate(m.state_dims)}
            self._action_state_pos = np.asarray([pos_of[d] for d in m.action_dims], np.int64)
        if m.prompt == "task":
            self._keys["sub_task_instruction"] = ("task", None)
            self._shapes["sub_task_instruction"] = ((), np.dtype(str))
        elif m.prompt is not None:
            self._keys["sub_task_instruction"] = ("constant", np.array(m.prompt))
            self._shapes["sub_task_instruction"] = ((), np.dtype(str))
        for g in m.tactile:
            if f"{g.side}_hand_joints" not in self._keys:
                raise DataError(
                    f"tactile group {g.side}_tactile_{g.group}: the robot layout fills no {g.side} arm or hand dims, "
                    f"and FTP-1 reads a side's tactile only with its hand joints (a side without them is all zero): "
                    f"{loc}, key={g.feature}"
                )
            self._add_tactile(g, loc)
        self.episode_starts = ds.episode_starts
        self.episode_ends = ds.episode_ends

    def _check_vector(self, feature: str, width: int, what: str, loc: str) -> None:
        f = self.dataset.feature(feature)
        shape = tuple(int(s) for s in f["shape"])
        if f["dtype"] in ("video", "image", "string") or shape != (width,):
            raise DataError(
                f"the mapping's {what} feature {feature!r} has dtype {f['dtype']} and per-frame shape {shape}; the "
                f"robot layout fills {width} dims, so it must be a ({width},) number vector: {loc}, key={feature}"
            )

    def _add_tactile(self, g: TactileFeature, loc: str) -> None:
        reg = sensor_registry.get_sensor(g.sensor)
        f = self.dataset.feature(g.feature)
        shape = self.dataset.feature_shape(g.feature)
        n = len(g.areas)
        if reg.type == "image":
            ok = (len(shape) == 3 and shape[2] == 3 and n == 1) or (
                len(shape) == 4 and shape[0] == n and shape[3] == 3
            )
            want = f"(H, W, 3) with one area, or ({n}, H, W, 3)"
        else:
            ok = f["dtype"] not in ("video", "image", "string") and shape in ((n, *reg.shape),) + (
                (tuple(reg.shape),) if n == 1 else ()
            )
            want = f"({n}, {', '.join(str(s) for s in reg.shape)})"
        if not ok:
            raise DataError(
                f"tactile group {g.side}_tactile_{g.group} (sensor {g.sensor}, type {reg.type}, {n} areas) maps to "
                f"feature {g.feature!r} of per-frame shape {shape}, expected {want}: {loc}, key={g.feature}"
            )
        base = f"{g.side}_tactile_{{}}_{g.group}"
        if reg.type == "image":
            per_area = shape if len(shape) == 4 else (1, *shape)  # (N, H, W, 3)
        else:
            per_area = shape if len(shape) == len(reg.shape) + 1 else (1, *shape)  # (N, *per-area shape)
        stored = np.dtype(np.uint8) if f["dtype"] in ("video", "image") else np.dtype(f["dtype"])
        self._keys[base.format("data")] = ("tactile", (g.feature, per_area))
        self._shapes[base.format("data")] = (per_area, stored)
        self._keys[base.format("area")] = ("constant", np.asarray(g.areas, np.int64))
        self._shapes[base.format("area")] = ((n,), np.dtype(np.int64))
        self._keys[base.format("sensor")] = ("constant", np.array(g.sensor))
        self._shapes[base.format("sensor")] = ((), np.dtype(str))
        self._keys[base.format("type")] = ("constant", np.array(reg.type))
        self._shapes[base.format("type")] = ((), np.dtype(str))

    # ----------------------------------------------------------------- the store API
    @property
    def keys(self) -> list[str]:
        """FTP-1 keys in a fixed order (cameras, state keys, instruction, tactile)."""
        return list(self._keys)

    @property
    def key_set(self) -> frozenset[str]:
        return frozenset(self._keys)

    @property
    def num_episodes(self) -> int:
        return self.dataset.num_episodes

    @property
    def num_frames(self) -> int:
        return self.dataset.num_frames

    def __contains__(self, key: str) -> bool:
        return key in self._keys

    def episode_bounds(self, episode: int) -> tuple[int, int]:
        """(start, end) global frames of episode position ``episode`` (0..num_episodes-1), end exclusive."""
        if not 0 <= episode < self.num_episodes:
            raise DataError(f"episode {episode} outside [0, {self.num_episodes}): file={self.path}")
        return int(self.episode_starts[episode]), int(self.episode_ends[episode])

    def episode_length(self, episode: int) -> int:
        s, e = self.episode_bounds(episode)
        return e - s

    def shape(self, key: str) -> tuple[int, ...]:
        """(T_total, *per-frame shape) of FTP-1 key ``key``."""
        return (self.num_frames, *self._entry_shape(key)[0])

    def dtype(self, key: str) -> np.dtype:
        return self._entry_shape(key)[1]

    def is_lossy(self, key: str) -> bool:
        """Cameras from videos are lossy (decoders may differ by one uint8 step)."""
        kind, feat = self._entry(key)
        return kind == "camera" and self.dataset.feature(feat)["dtype"] == "video"

    def _entry_shape(self, key: str) -> tuple[tuple[int, ...], np.dtype]:
        self._entry(key)
        return self._shapes[key]

    def _entry(self, key: str) -> tuple[str, Any]:
        try:
            return self._keys[key]
        except KeyError:
            raise DataError(
                f"missing key (the mapping gives {sorted(self._keys)}): file={self.path}, key={key}"
            ) from None

    def read_range(self, key: str, start: int, stop: int) -> np.ndarray:
        """FTP-1 key ``key`` at global frames [start, stop) of one episode."""
        kind, payload = self._entry(key)
        n = stop - start
        if kind == "constant":
            return np.broadcast_to(payload, (n, *np.shape(payload))).copy()
        if kind == "task":
            return self.dataset.task_strings(start, stop)
        if kind == "camera":
            return self.dataset.read(payload, start, stop)
        if kind == "state":
            return np.asarray(self.dataset.read(self.mapping.state_feature, start, stop), np.float64)[
                :, payload
            ]
        feature, per_area = payload
        values = self.dataset.read(feature, start, stop)
        return values.reshape(n, *per_area)

    def read(self, key: str, episode: int, steps: int | slice) -> np.ndarray:
        """FTP-1 key ``key`` at ``steps`` (relative to the episode start; an int or a unit-stride slice)."""
        start, end = self.episode_bounds(episode)
        if isinstance(steps, (int, np.integer)):
            return self.read_range(key, start + int(steps), start + int(steps) + 1)[0]
        lo, hi, stride = steps.indices(end - start)
        if stride != 1:
            raise ValueError("LeRobotEpisodeReader.read: only unit-stride slices")
        return self.read_range(key, start + lo, start + max(lo, hi))

    # ----------------------------------------------------------------- recorded actions
    def recorded_actions(
        self, episode: int, action_frames: np.ndarray, frame: int, joint_rep: str
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The action rows of the mapping's action feature at ``action_frames`` (K,) as unified (K, 120) float64
        and their mask (K, 120), in FTP-1's action joint representation ``joint_rep`` relative to the state at
        ``frame``; None when the mapping takes actions from future states."""
        m = self.mapping
        if m.action_feature is None:
            return None
        lo, hi = int(action_frames.min()), int(action_frames.max()) + 1
        rows = np.asarray(self.dataset.read(m.action_feature, lo, hi), np.float64)[action_frames - lo]
        if not np.all(np.isfinite(rows)):
            bad = int(action_frames[np.nonzero(~np.isfinite(rows).all(axis=1))[0][0]])
            raise DataError(
                f"non-finite values: file={self.path}, key={m.action_feature}, "
                f"episode={int(self.dataset.episode_index[episode])}, step={bad - int(self.episode_starts[episode])}"
            )
        state = np.asarray(self.dataset.read(m.state_feature, frame, frame + 1), np.float64)[0]
        rel = _joint_relative(m.action_dims, joint_rep)
        rows[:, rel] = rows[:, rel] - state[self._action_state_pos][rel]
        actions = np.zeros((len(action_frames), ACTION_DIM))
        mask = np.zeros((len(action_frames), ACTION_DIM))
        actions[:, list(m.action_dims)] = rows
        mask[:, list(m.action_dims)] = 1
        return actions, mask

    def close(self) -> None:
        self.dataset.close()
