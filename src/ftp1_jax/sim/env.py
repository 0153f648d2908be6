"""Batched MJX environment: physics + tactile sensing in one jitted, vmapped control step.

One compiled function serves every task: the per-episode randomisation is a pytree of model fields
(:data:`OVERRIDE_FIELDS`) passed per environment and swapped into the MJX model inside the vmapped step.
Cameras are a separate jitted function (:meth:`SimEnv.render_cameras`), run only when a policy or the data
writer needs images.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from ftp1_jax.sim import camera
from ftp1_jax.sim import scene
from ftp1_jax.sim import tactile

OVERRIDE_FIELDS = (
    "geom_size",
    "geom_pos",
    "geom_rgba",
    "body_mass",
    "body_inertia",
    "pair_friction",
    "site_pos",
)
CAMERA_NAMES = ("camera_main_rgb", "right_wrist_camera_rgb")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static configuration of a batch of environments.

    sensors: tactile sensor names recorded/observed; tactile_size: side of tactile images (px);
    camera_size: side of camera images (px); calibration: per-sensor gain/offset/noise.
    """

    sensors: tuple[str, ...] = ("SimGelSight", "SimWristFT")
    tactile_size: int = 64
    camera_size: int = 224
    calibration: tuple[tuple[str, tactile.SensorCalibration], ...] = tuple(
        tactile.DEFAULT_CALIBRATION.items()
    )

    def __post_init__(self):
        tactile.check_sensor_names(self.sensors, "EnvConfig.sensors")
        for name, v in (("tactile_size", self.tactile_size), ("camera_size", self.camera_size)):
            if not isinstance(v, int) or v < 8:
                raise ValueError(f"EnvConfig.{name}: expected an int >= 8, found {v!r}")


def default_overrides(m: mujoco.MjModel) -> dict[str, np.ndarray]:
    """The override pytree with the compiled model's own values (numpy, unbatched)."""
    return {k: np.array(getattr(m, k), dtype=np.float32) for k in OVERRIDE_FIELDS}


class SimEnv:
    """The shared scene as a batched MJX environment.

    ``reset(overrides, qpos)`` builds a batch (B envs) and ``step(state, ctrl, key)`` advances every env by
    one control step (``scene.SUBSTEPS`` physics steps) and returns sensor readings and privileged state.
    """

    def __init__(self, config: EnvConfig):
        self.config = config
        self.mj_model = scene.build_model()
        self.ids = scene.scene_ids(self.mj_model)
        self.mjx_model = mjx.put_model(self.mj_model)
        self._data0 = mjx.make_data(self.mjx_model)
        self._calib = dict(config.calibration)
        self._boxes = camera.visual_boxes(self.mj_model)
        self._step = jax.jit(jax.vmap(self._step_one))
        self._render = jax.jit(jax.vmap(self._render_one))

    # ------------------------------------------------------------------ physics + tactile
    def _model(self, ov: dict[str, jax.Array]):
        return self.mjx_model.tree_replace({k: ov[k] for k in OVERRIDE_FIELDS})

    def _sense(self, ov, d, ft_bias, key):
        ids = self.ids
        og = ids.obj_geom
        obj_pos, obj_mat, obj_half = d.geom_xpos[og], d.geom_xmat[og], ov["geom_size"][og]
        heights, pens = [], []
        for side, b in zip((-1.0, 1.0), ids.pad_bodies):
            h, p = tactile.pad_height_map(d.xpos[b], d.xmat[b], obj_pos, obj_mat, obj_half, side)
            heights.append(h)
            pens.append(p)
        heights = jnp.stack(heights)
        sd = d.sensordata
        pad_force = jnp.stack([sd[a : a + 3] for a in ids.pad_force_sensor])
        ft = jnp.concatenate(
            [
                sd[ids.wrist_force_sensor : ids.wrist_force_sensor + 3],
                sd[ids.wrist_torque_sensor : ids.wrist_torque_sensor + 3],
            ]
        )
        wrist_ft = ft - ft_bias
        keys = jax.random.split(key, len(self.config.sensors))
        sens = {
            name: tactile.render_sensor(
                name, heights, pad_force, wrist_ft, self.config.tactile_size, self._calib[name], k
            )
            for name, k in zip(self.config.sensors, keys)
        }
        q = d.qpos
        priv = {
            "wrist_pos": q[jnp.array(ids.wrist_qpos)],
            "opening": q[ids.finger_qpos[0]] + q[ids.finger_qpos[1]],
            "obj_pos": q[ids.obj_qpos : ids.obj_qpos + 3],
            "obj_quat": q[ids.obj_qpos + 3 : ids.obj_qpos + 7],
            "obj_zaxis": obj_mat[:, 2],
            "obj_xaxis": obj_mat[:, 0],
            "pad_force": pad_force,
            "pad_penetration": jnp.stack(pens),
            "contact_area": jnp.mean(heights > 0.0, axis=(1, 2)),
            "wrist_ft": wrist_ft,
            "wrist_ft_raw": ft,
            "board_force": sd[ids.board_touch_sensor],
            "finite": jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel)),
        }
        return sens, priv

    def _step_one(self, ov, d, ctrl, ft_bias, key):
        m = self._model(ov)
        d = d.replace(ctrl=ctrl)

        def body(dd, _):
            return mjx.step(m, dd), None

        d, _ = jax.lax.scan(body, d, None, length=scene.SUBSTEPS)
        sens, priv = self._sense(ov, d, ft_bias, key)
        return d, sens, priv

    def reset(self, overrides: dict[str, np.ndarray], qpos: np.ndarray):
        """Batch of MJX states at ``qpos`` (B, nq) with per-env model fields ``overrides`` (each (B, ...))."""
        qpos = np.asarray(qpos, dtype=np.float32)
        if qpos.ndim != 2 or qpos.shape[1] != self.mj_model.nq:
            raise ValueError(f"SimEnv.reset: qpos must be (B, {self.mj_model.nq}), found {qpos.shape}")
        missing = set(OVERRIDE_FIELDS) - set(overrides)
        if missing:
            raise ValueError(f"SimEnv.reset: overrides lack fields {sorted(missing)}")
        b = qpos.shape[0]
        data = jax.vmap(lambda q: self._data0.replace(qpos=q))(jnp.asarray(qpos))
        ov = {k: jnp.asarray(overrides[k], dtype=jnp.float32) for k in OVERRIDE_FIELDS}
        for k, v in ov.items():
            if v.shape[0] != b:
                raise ValueError(f"SimEnv.reset: overrides[{k!r}] has batch {v.shape[0]}, expected {b}")
        return ov, data

    def step(self, ov, data, ctrl: np.ndarray, ft_bias: np.ndarray, key: jax.Array):
        """Advance every env one control step. ctrl (B, nu); ft_bias (B, 6). Returns (data, sensors, priv):
        sensors ``{name: (B, N, *shape)}``, priv a dict of (B, ...) privileged arrays (see ``_sense``)."""
        b = ctrl.shape[0]
        keys = jax.random.split(key, b)
        return self._step(ov, data, jnp.asarray(ctrl, jnp.float32), jnp.asarray(ft_bias, jnp.float32), keys)

    # ------------------------------------------------------------------ cameras
    @functools.cached_property
    def _rays(self):
        s = self.config.camera_size
        m = self.mj_model
        return tuple(
            camera.camera_rays(float(m.cam_fovy[c]), s, s)
            for c in (self.ids.main_camera, self.ids.wrist_camera)
        )

    def _render_one(self, ov, d):
        bx = jnp.asarray(self._boxes)
        s = self.config.camera_size
        out = []
        for rays, c in zip(self._rays, (self.ids.main_camera, self.ids.wrist_camera)):
            out.append(
                camera.render(
                    rays,
                    d.cam_xpos[c],
                    d.cam_xmat[c],
                    d.geom_xpos[bx],
                    d.geom_xmat[bx],
                    ov["geom_size"][bx],
                    ov["geom_rgba"][bx, :3],
                    ov["geom_rgba"][bx, 3] > 0,
                    ov["geom_size"][self.ids.table_geom, :2],
                    ov["geom_rgba"][self.ids.table_geom, :3],
                    s,
                    s,
                )
            )
        return dict(zip(CAMERA_NAMES, out))

    def render_cameras(self, ov, data) -> dict[str, jax.Array]:
        """Camera images ``{camera_main_rgb, right_wrist_camera_rgb: (B, S, S, 3) uint8}``."""
        return self._render(ov, data)
