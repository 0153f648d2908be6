"""Read one training sample from a zarr episode exactly as FTP-1's ``ZarrDataset.__getitem__`` does.

``read_example(reader, episode, step, spec)`` returns the frame as stored, as a flat example
(``data.transforms``), **un-normalised**:

- ``state`` (T_s, 120) float64, ``actions`` (H, 120) float64, ``action_mask`` (H, 120) float64,
  ``action_real_horizon`` (rows before end-of-episode padding);
- ``images/<cam>_<i>`` (h, w, 3) uint8 at the stored size (``i`` = 0 is the oldest history frame; without
  history it is the current frame), channels last;
- ``tactile/<side>_tactile_<group>`` (T_t, N, *D) in the stored dtype; ``tactile_area/<group>`` (N,) int32
  (+24 on the left hand); ``tactile_sensor/<group>`` / ``tactile_type/<group>`` str;
- ``prompt`` (str, the raw instruction).

FTP-1's sample is that example through ``sample_transforms(spec, domain)`` (the prompt format, the camera
resize and the tactile image resize to (224, 224, 3) uint8 with OpenCV-exact bilinear, of ``data.transforms``:
the transform objects the data pipeline and the policy share).

Representations (FTP-1's names): pose reps ``relative`` (released), ``abs``, ``rel`` (legacy), ``delta``;
joint reps ``abs``/``absolute``, ``relative``, ``mix`` (arm and hand relative except FAAS slot 28, which
stays absolute; supplementary absolute). See ``docs/data.md`` and ``FTP1_DATA_CONTRACT.md`` section 3.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from typing import Any

import numpy as np

from ftp1_jax.data.errors import DataError
from ftp1_jax.data.errors import where
from ftp1_jax.data.transforms import Group
from ftp1_jax.data.transforms import PrepareTactile
from ftp1_jax.data.transforms import make_transforms
from ftp1_jax.data.zarr_io import CAMERA_KEYS
from ftp1_jax.data.zarr_io import ZarrEpisodeReader
from ftp1_jax.embodiment import sensors as sensor_registry
from ftp1_jax.embodiment.rotation import matrix_to_pose9
from ftp1_jax.embodiment.rotation import pose6_to_matrix
from ftp1_jax.embodiment.schema import TACTILE_IMAGE_SIZE
from ftp1_jax.embodiment.schema import TACTILE_TYPES
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.embodiment.unified import ACTION_DIM
from ftp1_jax.embodiment.unified import AREAS_PER_HAND
from ftp1_jax.embodiment.unified import ARM_BLOCK_DIM
from ftp1_jax.embodiment.unified import ARM_JOINT_DIM
from ftp1_jax.embodiment.unified import GRIPPER_HAND_SLOT
from ftp1_jax.embodiment.unified import HAND_SLOTS
from ftp1_jax.embodiment.unified import SUPPLEMENTARY_DIM
from ftp1_jax.embodiment.unified import tactile_slots

POSE_REPS = ("relative", "abs", "rel", "delta")
JOINT_REPS = ("abs", "absolute", "relative", "mix")
GLITCH_THRESHOLD = 100.0
DEFAULT_PROMPT = "finish tasks."
log = logging.getLogger("ftp1_jax.data")


@dataclasses.dataclass(frozen=True)
class SampleSpec:
    """How samples are cut and represented (FTP-1 ``MultiZarrDataConfig`` fields of the same meaning).

    ``*_history`` are FTP-1's ``*_down_sample_steps``: frame offsets into the past, one per extra history
    frame (empty = history off, the released setting). ``image_size`` (h, w): cameras stored at another size
    are resized bilinearly (FTP-1 never resizes cameras and its training transform rejects non-224 frames).
    ``tactile_image_size`` (h, w): the size every image-type tactile area is resized to (FTP-1: 224 x 224, the
    default; a toy model with a small T3 encoder can train on the pads' own size).
    ``strict_sensors``: a tactile sensor missing from the registry, or registered with another type or per-area
    shape, is a ``DataError`` instead of a warning (off: the data defines the sensor, as in FTP-1).
    """

    action_horizon: int = 32
    action_down_sample_steps: int = 1
    proprioception_pose_rep: str = "relative"
    action_pose_rep: str = "relative"
    proprioception_joint_rep: str = "abs"
    action_joint_rep: str = "mix"
    state_history: tuple[int, ...] = ()
    image_history: tuple[int, ...] = ()
    tactile_history: tuple[int, ...] = ()
    use_domain_condition: bool = False
    image_size: tuple[int, int] = (224, 224)
    tactile_image_size: tuple[int, int] = (TACTILE_IMAGE_SIZE, TACTILE_IMAGE_SIZE)
    strict_sensors: bool = False

    def __post_init__(self) -> None:
        if self.action_horizon < 1 or self.action_down_sample_steps < 1:
            raise ValueError(
                f"SampleSpec: action_horizon and action_down_sample_steps must be >= 1, found "
                f"{self.action_horizon}, {self.action_down_sample_steps}"
            )
        for name in ("proprioception_pose_rep", "action_pose_rep"):
            if getattr(self, name) not in POSE_REPS:
                raise ValueError(
                    f"SampleSpec.{name} must be one of {POSE_REPS}, found {getattr(self, name)!r}"
                )
        for name in ("proprioception_joint_rep", "action_joint_rep"):
            if getattr(self, name) not in JOINT_REPS:
                raise ValueError(
                    f"SampleSpec.{name} must be one of {JOINT_REPS}, found {getattr(self, name)!r}"
                )
        for name in ("state_history", "image_history", "tactile_history", "image_size", "tactile_image_size"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        for name in ("image_size", "tactile_image_size"):
            if len(getattr(self, name)) != 2 or min(getattr(self, name)) < 1:
                raise ValueError(f"SampleSpec.{name} must be (h, w), found {getattr(self, name)}")

    @property
    def state_frames(self) -> int:
        return 1 + len(self.state_history)

    @property
    def image_frames(self) -> int:
        return 1 + len(self.image_history)

    @property
    def tactile_frames(self) -> int:
        return 1 + len(self.tactile_history)


class _EpisodeView:
    """Reads of one sample: frames of one episode, each low-dim key read once over the window it needs."""

    def __init__(self, reader: ZarrEpisodeReader, episode: int, dataset: str | None):
        self.reader = reader
        self.episode = episode
        self.dataset = dataset
        self.start, self.end = reader.episode_bounds(episode)
        self.keys = reader.keys
        self.key_set = reader.key_set
        self._cache: dict[str, tuple[int, np.ndarray]] = {}

    def loc(self, key: str | None = None, frames: Any = None) -> str:
        step = None
        if frames is not None:
            f = np.atleast_1d(np.asarray(frames)) - self.start
            step = int(f[0]) if f.size == 1 else f.tolist()
        return where(path=self.reader.path, key=key, episode=self.episode, step=step, dataset=self.dataset)

    def frames(
        self, key: str, frames: np.ndarray, *, lo: int, hi: int, check_finite: bool = True
    ) -> np.ndarray:
        """``data/<key>`` at absolute ``frames``, reading [lo, hi) once per sample and key."""
        cached = self._cache.get(key)
        if cached is None or cached[0] > lo or cached[0] + len(cached[1]) < hi:
            cached = (lo, self.reader.read_range(key, lo, hi))
            self._cache[key] = cached
        out = cached[1][np.asarray(frames, dtype=np.int64) - cached[0]]
        if check_finite and out.dtype.kind == "f" and not np.all(np.isfinite(out)):
            bad = np.asarray(frames).reshape(-1)[
                np.nonzero(~np.isfinite(out.reshape(len(out), -1)).all(axis=1))[0]
            ]
            raise DataError(f"non-finite values: {self.loc(key, bad)}")
        return out

    def frame(self, key: str, frame: int, *, check_finite: bool = True) -> np.ndarray:
        """``data/<key>`` at one absolute frame (from this sample's window of the key when it holds it)."""
        cached = self._cache.get(key)
        if cached is not None and cached[0] <= frame < cached[0] + len(cached[1]):
            k = frame - cached[0]
            out = cached[1][k : k + 1].copy()
        else:
            out = self.reader.read_range(key, frame, frame + 1)
        if check_finite and out.dtype.kind == "f" and not np.all(np.isfinite(out)):
            raise DataError(f"non-finite values: {self.loc(key, np.array([frame]))}")
        return out[0]


def _convert_pose_rep(mats: np.ndarray, base: np.ndarray, rep: str) -> np.ndarray:
    """FTP-1's ``convert_pose_mat_rep`` forward: mats (K,4,4), base (4,4)."""
    if rep == "abs":
        return mats
    if rep == "relative":
        return np.linalg.inv(base) @ mats
    if rep == "rel":
        out = np.copy(mats)
        out[..., :3, :3] = mats[..., :3, :3] @ np.linalg.inv(base[:3, :3])
        out[..., :3, 3] = mats[..., :3, 3] - base[:3, 3]
        return out
    if rep == "delta":
        all_pos = np.concatenate([base[None, :3, 3], mats[..., :3, 3]], axis=0)
        all_rot = np.concatenate([base[None, :3, :3], mats[..., :3, :3]], axis=0)
        out = np.copy(mats)
        out[..., :3, :3] = np.matmul(all_rot[1:], np.linalg.inv(all_rot[:-1]))
        out[..., :3, 3] = np.diff(all_pos, axis=0)
        return out
    raise ValueError(f"unsupported pose rep {rep!r}")


def _replace_joint_glitches(joints: np.ndarray) -> np.ndarray:
    """Frames (K, J) with any |v| > 100 take the nearest clean frame of the same array (ties: earlier);
    all-bad gives zeros (FTP-1 behaviour; non-finite values are rejected earlier)."""
    bad = np.any(np.abs(joints) > GLITCH_THRESHOLD, axis=-1)
    if not np.any(bad):
        return joints
    good = np.nonzero(~bad)[0]
    if good.size == 0:
        return np.zeros_like(joints)
    out = joints.copy()
    for b in np.nonzero(bad)[0]:
        out[b] = joints[good[np.argmin(np.abs(good - b))]]
    return out


def _history_frames(t: int, offsets: tuple[int, ...], start: int, end: int) -> np.ndarray:
    """FTP-1 target frames, oldest first: [t - offsets[-1], ..., t - offsets[0], t] clipped to the episode."""
    idx = np.array([t] + [t - o for o in offsets], dtype=np.int64)[::-1]
    return np.clip(idx, start, end - 1)


def _joint_rep(rep: str) -> str:
    return "absolute" if rep in ("abs", "absolute") else rep


def _side_block(
    view: _EpisodeView,
    side: str,
    spec: SampleSpec,
    prepare: PrepareTactile,
    state_idx: np.ndarray,
    tactile_idx: np.ndarray,
    action_idx: np.ndarray,
    cam_proj: np.ndarray,
    lo: int,
    hi: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    ts, ta = len(state_idx), len(action_idx)
    states = np.zeros((ts, ARM_BLOCK_DIM))
    actions = np.zeros((ta, ARM_BLOCK_DIM))
    mask = np.zeros((ta, ARM_BLOCK_DIM))
    tactile: dict[str, Any] = {"data": {}, "area": {}, "sensor": {}, "type": {}}
    if f"{side}_hand_joints" not in view.key_set:
        return states, actions, mask, tactile
    t = int(state_idx[-1])
    action_rep = _joint_rep(spec.action_joint_rep)

    def read(key: str, frames: np.ndarray) -> np.ndarray:
        return view.frames(key, frames, lo=lo, hi=hi)

    # Wrist pose (9-D), in the camera frame of frame t.
    wrist_key = f"{side}_wrist_pose"
    if wrist_key in view.key_set:
        _expect_shape(view, wrist_key, (6,))
        obs = cam_proj @ pose6_to_matrix(read(wrist_key, state_idx))
        base = obs[-1]
        states[:, :9] = matrix_to_pose9(_convert_pose_rep(obs, base, spec.proprioception_pose_rep))
        act = cam_proj @ pose6_to_matrix(read(wrist_key, action_idx))
        actions[:, :9] = matrix_to_pose9(_convert_pose_rep(act, base, spec.action_pose_rep))
        mask[:, :9] = 1

    # Arm joints, zero-padded to 7.
    arm_key = f"{side}_arm_joints"
    if arm_key in view.key_set:
        arm_obs = _replace_joint_glitches(read(arm_key, state_idx))
        j = arm_obs.shape[-1]
        if arm_obs.ndim != 2 or j > ARM_JOINT_DIM:
            raise DataError(
                f"arm joints must be (T, J<=7), found per-frame shape {arm_obs.shape[1:]}: {view.loc(arm_key)}"
            )
        arm_obs = np.concatenate([arm_obs, np.zeros((ts, ARM_JOINT_DIM - j))], axis=-1)
        arm_base = arm_obs[-1]
        if spec.proprioception_joint_rep == "relative":
            arm_obs = arm_obs - arm_base
        arm_act = _replace_joint_glitches(read(arm_key, action_idx))
        arm_act = np.concatenate([arm_act, np.zeros((ta, ARM_JOINT_DIM - j))], axis=-1)
        if action_rep in ("relative", "mix"):
            arm_act = arm_act - arm_base
        states[:, 9:16] = arm_obs
        actions[:, 9:16] = arm_act
        mask[:, 9 : 9 + j] = 1

    # Hand values into their FAAS slots.
    hand_key, idx_key = f"{side}_hand_joints", f"{side}_hand_joints_idx"
    if idx_key not in view.key_set:
        raise DataError(f"{hand_key} exists but {idx_key} is missing: {view.loc(idx_key)}")
    hand_obs = read(hand_key, state_idx)
    if hand_obs.ndim != 2:
        raise DataError(
            f"hand joints must be (T, K), found per-frame shape {hand_obs.shape[1:]}: {view.loc(hand_key)}"
        )
    hand_idx = view.frame(idx_key, t).astype(np.int32)
    if hand_idx.shape != hand_obs.shape[1:]:
        raise DataError(
            f"{idx_key} row has shape {hand_idx.shape}, expected {hand_obs.shape[1:]} (one slot per hand value): "
            f"{view.loc(idx_key, t)}"
        )
    if hand_idx.size and (
        hand_idx.min() < 0 or hand_idx.max() >= HAND_SLOTS or len(set(hand_idx.tolist())) != hand_idx.size
    ):
        raise DataError(
            f"hand slots must be distinct values in 0..31, found {hand_idx.tolist()}: {view.loc(idx_key, t)}"
        )
    hand_base = hand_obs[-1]
    if spec.proprioception_joint_rep == "relative":
        hand_obs = hand_obs - hand_base
    hand_raw = read(hand_key, action_idx)
    hand_act = hand_raw.copy()
    if action_rep in ("relative", "mix"):
        hand_act = hand_act - hand_base
    if action_rep == "mix":
        keep = hand_idx == GRIPPER_HAND_SLOT
        hand_act[:, keep] = hand_raw[:, keep]
    states[:, 16 + hand_idx] = hand_obs
    actions[:, 16 + hand_idx] = hand_act
    mask[:, 16 + hand_idx] = 1

    # Tactile groups of this side, in key-listing order.
    prefix = f"{side}_tactile_data_"
    tt = int(tactile_idx[-1])
    tlo, thi = int(tactile_idx.min()), int(tactile_idx.max()) + 1
    for key in view.keys:
        if not key.startswith(prefix):
            continue
        group = key[len(prefix) :]
        name = f"{side}_tactile_{group}"
        companions = {c: f"{side}_tactile_{c}_{group}" for c in ("area", "sensor", "type")}
        for c, ck in companions.items():
            if ck not in view.key_set:
                raise DataError(f"tactile group {group!r} has data but no {c} key: {view.loc(ck)}")
        ttype = str(view.frame(companions["type"], tt)).strip()
        sensor = str(view.frame(companions["sensor"], tt)).strip()
        values = view.frames(key, tactile_idx, lo=tlo, hi=thi)
        areas = view.frame(companions["area"], tt).astype(np.int32).reshape(-1)
        if values.ndim < 3 or values.shape[1] != areas.size:
            raise DataError(
                f"tactile data must be (T, N, *D) with N = {areas.size} areas, found per-frame shape "
                f"{values.shape[1:]}: {view.loc(key, tt)}"
            )
        if areas.size and (areas.min() < 0 or areas.max() >= AREAS_PER_HAND):
            raise DataError(
                f"tactile areas must be in 0..23, found {areas.tolist()}: {view.loc(companions['area'], tt)}"
            )
        if ttype not in TACTILE_TYPES:
            raise DataError(
                f"tactile type must be one of {TACTILE_TYPES}, found {ttype!r}: {view.loc(companions['type'], tt)}"
            )
        # The registry documents a sensor as the loader delivers it: image areas after PrepareTactile.
        delivered = prepare.target_shape(sensor) if ttype == "image" else None
        try:
            found = TactileSensor(sensor, ttype, delivered or values.shape[2:])
        except ValueError as err:
            raise DataError(f"{err}: {view.loc(companions['sensor'], tt)}") from err
        _check_sensor(view, found, spec, key, tt)
        tactile["data"][name] = values
        tactile["area"][name] = tactile_slots(side, areas)
        tactile["sensor"][name] = sensor
        tactile["type"][name] = ttype

    usage_key = f"{side}_hand_usage"
    if usage_key in view.key_set:
        usage = read(usage_key, action_idx).astype(np.float64).reshape(ta, -1)
        if usage.shape[1] != 1:
            raise DataError(
                f"hand usage must be (T,), found per-frame shape {usage.shape[1:]}: {view.loc(usage_key)}"
            )
        mask = mask * usage
    return states, actions, mask, tactile


_SENSOR_WARNINGS: set[tuple[str, str]] = set()
_SENSOR_WARNINGS_LOCK = threading.Lock()


def _check_sensor(view: _EpisodeView, found: TactileSensor, spec: SampleSpec, key: str, t: int) -> None:
    """The data defines a tactile group's sensor, type and per-area shape (as in FTP-1); the registry documents
    them. A sensor the registry lacks, or has with another type or per-area shape, loads as the data says, with
    one warning per (dataset, sensor); ``spec.strict_sensors`` makes both cases a ``DataError``."""
    sensor, ttype, shape = found.sensor, found.type, found.shape
    reg = sensor_registry.get_sensor(sensor) if sensor_registry.has_sensor(sensor) else None
    if reg is not None and reg.matches(found):  # image areas: at the configured tactile_image_size
        return
    if reg is None:
        problem = f"unknown tactile sensor {sensor!r}"
        error = (
            f"{problem} (registered: {sensor_registry.list_sensors()}); add configs/sensors/{sensor}.json or "
            "register_sensor(...)"
        )
    else:
        problem = (
            f"sensor {sensor!r} is registered as type {reg.type!r} with per-area shape {reg.shape}, "
            f"found type {ttype!r} with per-area shape {shape}"
        )
        error = f"{problem}; fix configs/sensors/{sensor}.json or the dataset"
    if spec.strict_sensors:
        raise DataError(f"{error} (strict_sensors is on): {view.loc(key, t)}")
    ident = (view.dataset or str(view.reader.path), sensor)
    with _SENSOR_WARNINGS_LOCK:
        if ident in _SENSOR_WARNINGS:
            return
        _SENSOR_WARNINGS.add(ident)
    log.warning(
        "%s; loading it as the data defines it: type %r, per-area shape %s, tokenizer key %s "
        "(warned once per dataset and sensor; strict_sensors = true makes this an error): %s",
        problem,
        ttype,
        shape,
        found.key,
        view.loc(key, t),
    )


def reset_sensor_warnings() -> None:
    """Forget which (dataset, sensor) pairs were warned about, so the next sample warns again."""
    with _SENSOR_WARNINGS_LOCK:
        _SENSOR_WARNINGS.clear()


def _expect_shape(view: _EpisodeView, key: str, frame_shape: tuple[int, ...]) -> None:
    got = view.reader.shape(key)[1:]
    if tuple(got) != frame_shape:
        raise DataError(f"expected per-frame shape {frame_shape}, found {tuple(got)}: {view.loc(key)}")


def _camera_frame(img: np.ndarray, view: _EpisodeView, key: str, frame: int) -> np.ndarray:
    """A stored camera frame as (H, W, 3) uint8 (channels-first frames transposed); ``ResizeImages`` sizes it."""
    if img.ndim == 3 and img.shape[0] == 3:
        img = np.transpose(img, (1, 2, 0))
    if img.ndim != 3 or img.shape[2] != 3:
        raise DataError(
            f"camera frames must be (H, W, 3) or (3, H, W), found {img.shape}: {view.loc(key, frame)}"
        )
    if img.dtype != np.uint8:
        raise DataError(f"camera frames must be uint8, found {img.dtype}: {view.loc(key, frame)}")
    return img


def read_example(
    reader: ZarrEpisodeReader,
    episode: int,
    step: int,
    spec: SampleSpec,
    *,
    dataset: str | None = None,
    load_images: bool = True,
) -> dict[str, Any]:
    """The frame at (``episode``, ``step``) of ``reader`` as stored, as an example (``data.transforms``): FTP-1's
    ``ZarrDataset.__getitem__`` before its resizes and prompt format (cameras and image tactile at the stored
    size, the raw instruction); ``tactile_area/<group>`` are global slots (left + 24)."""
    view = _EpisodeView(reader, episode, dataset)
    prepare = PrepareTactile(spec.tactile_image_size)
    start, end = view.start, view.end
    if not 0 <= step < end - start:
        raise DataError(f"step outside [0, {end - start}): {view.loc(frames=start + step)}")
    t = start + step
    h, s = spec.action_horizon, spec.action_down_sample_steps
    slice_end = min(end, t + (h - 1) * s + 1)
    action_idx = np.arange(t, slice_end, s, dtype=np.int64)
    state_idx = _history_frames(t, spec.state_history, start, end)
    tactile_idx = _history_frames(t, spec.tactile_history, start, end)
    image_idx = _history_frames(t, spec.image_history, start, end)
    lo = max(int(state_idx[0]) - 5, start)
    hi = min(int(action_idx[-1]) + 5, end)
    lo, hi = min(lo, int(state_idx.min())), max(hi, int(action_idx[-1]) + 1)

    # Cameras.
    images: dict[str, np.ndarray] = {}
    cams = [k for k in CAMERA_KEYS if k in view.key_set]
    if not cams:
        raise DataError(f"no camera key; at least one of {list(CAMERA_KEYS)} is required: {view.loc()}")
    if load_images:
        for i, f in enumerate(image_idx):
            for cam in cams:
                img = reader.read_range(cam, int(f), int(f) + 1)[0]
                images[f"{cam}_{i}"] = _camera_frame(img, view, cam, int(f))

    # Camera frame of frame t.
    cam_proj = np.eye(4)
    has_ego = "camera_ego_pose" in view.key_set
    if has_ego:
        _expect_shape(view, "camera_ego_pose", (6,))
        try:
            inv = np.linalg.inv(pose6_to_matrix(view.frame("camera_ego_pose", t)))
            cam_proj = inv if np.all(np.isfinite(inv)) else np.eye(4)
        except np.linalg.LinAlgError:
            cam_proj = np.eye(4)

    blocks = {
        side: _side_block(view, side, spec, prepare, state_idx, tactile_idx, action_idx, cam_proj, lo, hi)
        for side in ("right", "left")
    }

    # Head (ego camera) unless static over [state_idx[0] - 5, last action row + 5).
    ts, ta = len(state_idx), len(action_idx)
    head_state, head_act, head_mask = np.zeros((ts, 9)), np.zeros((ta, 9)), np.zeros((ta, 9))
    if has_ego:
        ws, we = max(int(state_idx[0]) - 5, start), min(int(action_idx[-1]) + 5, end)
        window = view.frames("camera_ego_pose", np.arange(ws, we), lo=lo, hi=hi)
        if not np.all(np.isclose(window, window[0], atol=1e-6)):
            ego = pose6_to_matrix(view.frames("camera_ego_pose", state_idx, lo=lo, hi=hi))
            base = ego[-1]
            head_state = matrix_to_pose9(_convert_pose_rep(ego, base, spec.proprioception_pose_rep))
            act = pose6_to_matrix(window[action_idx - ws])
            head_act = matrix_to_pose9(_convert_pose_rep(act, base, spec.action_pose_rep))
            head_mask = np.ones((ta, 9))

    # Supplementary joints in the 15 reserved dims.
    supp_state, supp_act, supp_mask = np.zeros((ts, 15)), np.zeros((ta, 15)), np.zeros((ta, 15))
    if "supplementary_joints" in view.key_set:
        obs = view.frames("supplementary_joints", state_idx, lo=lo, hi=hi)
        if obs.ndim != 2 or obs.shape[1] > SUPPLEMENTARY_DIM:
            raise DataError(
                f"supplementary joints must be (T, D<=15), found per-frame shape {obs.shape[1:]}: {view.loc('supplementary_joints')}"
            )
        d = obs.shape[1]
        base = obs[-1]
        if spec.proprioception_joint_rep == "relative":
            obs = obs - base
        act = view.frames("supplementary_joints", action_idx, lo=lo, hi=hi)
        if _joint_rep(spec.action_joint_rep) == "relative":
            act = act - base
        supp_state[:, :d], supp_act[:, :d], supp_mask[:, :d] = obs, act, 1

    r, left = blocks["right"], blocks["left"]
    state = np.concatenate([r[0], left[0], head_state, supp_state], axis=-1)
    actions = np.concatenate([r[1], left[1], head_act, supp_act], axis=-1)
    mask = np.concatenate([r[2], left[2], head_mask, supp_mask], axis=-1)
    assert state.shape[-1] == ACTION_DIM
    recorded = getattr(reader, "recorded_actions", None)  # a store with an action feature (data/lerobot.py)
    rows = recorded(episode, action_idx, t, spec.action_joint_rep) if recorded is not None else None
    if rows is not None:
        actions, mask = rows
    real = actions.shape[0]
    if real < h:
        actions = np.concatenate([actions, np.repeat(actions[-1:], h - real, axis=0)], axis=0)
        mask = np.concatenate([mask, np.repeat(mask[-1:], h - real, axis=0)], axis=0)

    if "sub_task_instruction" in view.key_set:
        instr = view.frames("sub_task_instruction", action_idx, lo=lo, hi=hi)
        if instr.dtype.kind == "U":  # numpy strings compare as their str values
            prompt = str(instr[0])
            changed = np.nonzero(instr != instr[0])[0]
        else:
            texts = [str(x) for x in instr]
            prompt = texts[0]
            changed = np.nonzero(np.asarray(texts) != prompt)[0]
        if changed.size:
            mask[int(changed[0]) :] = 0
    else:
        prompt = DEFAULT_PROMPT

    example: dict[str, Any] = {
        "state": state,
        "actions": actions,
        "action_mask": mask,
        "action_real_horizon": real,
        "prompt": prompt,
    }
    example.update({f"images/{k}": v for k, v in images.items()})
    for side in ("right", "left"):
        tac = blocks[side][3]
        for name, values in tac["data"].items():
            example[f"tactile/{name}"] = values
            example[f"tactile_area/{name}"] = tac["area"][name]
            example[f"tactile_sensor/{name}"] = tac["sensor"][name]
            example[f"tactile_type/{name}"] = tac["type"][name]
    return example


def sample_transforms(spec: SampleSpec, domain_name: str) -> Group:
    """The un-normalised sample's transforms of ``spec`` (prompt, camera and tactile image sizes), exactly the
    first input transforms of ``DomainSource`` and of a ``Policy`` trained with ``spec``."""
    return make_transforms(
        domain=domain_name,
        image_size=spec.image_size,
        tactile_image_size=spec.tactile_image_size,
        use_domain_condition=spec.use_domain_condition,
    )
