"""Batched environment: physics, then tactile sensing and cameras as jitted, vmapped JAX functions.

Two physics backends run the same MuJoCo model (``EnvConfig.backend``):

- ``"mjx"``: MuJoCo MJX, the whole control step (``scene.SUBSTEPS`` physics steps + tactile) is one jitted,
  vmapped function. One compiled function serves every task: the per-episode randomisation is a pytree of
  model fields (:data:`OVERRIDE_FIELDS`) passed per environment and swapped into the MJX model inside the step.
  This is the backend for a GPU, where thousands of environments step at once.
- ``"mujoco"``: C MuJoCo, one ``MjModel`` copy per environment carrying its overrides, stepped in a loop on the
  host; the tactile sensors then run as one jitted, vmapped function over the stacked kinematics. On a CPU
  this is about 100x faster than MJX for the quickstart's batches (benchmarks/bench_sim.py) and needs no
  physics compile.
- ``"auto"`` (default): ``"mjx"`` when JAX's default backend is an accelerator, else ``"mujoco"``.

Both read the same fields after a step (``sensordata``, body and geom poses are those of the state before the
last integration, as MuJoCo computes them in ``mj_forward``), so sensors, cameras and the harness are shared.
The two integrate the same model but are not bit-identical (MJX computes in float32 and has its own
collision routines): generate and evaluate with one backend when comparing numbers.

Cameras are a separate jitted function (:meth:`SimEnv.render_cameras`), run only when a policy or the data
writer needs images.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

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
BACKENDS = ("auto", "mjx", "mujoco")
# C MuJoCo resets an env whose state blew up (and warns); MJX lets the NaN through. The C backend reports such
# an env with a NaN state from then on, so both end the episode as ``physics_nan``.
_BLOWUP_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)


class Kinematics(NamedTuple):
    """The state fields the sensors and cameras read, for one env (or stacked over envs by the C backend):
    qpos (nq,), qvel (nv,), xpos (nbody,3), xmat (nbody,3,3), geom_xpos (ngeom,3), geom_xmat (ngeom,3,3),
    sensordata (nsensordata,), cam_xpos (ncam,3), cam_xmat (ncam,3,3). An ``mjx.Data`` has the same fields."""

    qpos: jax.Array
    qvel: jax.Array
    xpos: jax.Array
    xmat: jax.Array
    geom_xpos: jax.Array
    geom_xmat: jax.Array
    sensordata: jax.Array
    cam_xpos: jax.Array
    cam_xmat: jax.Array


@dataclasses.dataclass
class MujocoBatch:
    """C-backend state of B envs: per-env models (with their overrides) and data, the stacked
    :class:`Kinematics` of the last step (float32) and which envs blew up (their ``qpos`` reads NaN)."""

    models: list[mujoco.MjModel]
    datas: list[mujoco.MjData]
    kin: Kinematics | None = None
    blown: np.ndarray | None = None

    def step(self, ctrl: np.ndarray, nstep: int) -> None:
        """Set each env's ``ctrl`` (B, nu) and advance it ``nstep`` physics steps."""
        if self.blown is None:
            self.blown = np.zeros(len(self.datas), bool)
        for i, (m, d, c) in enumerate(zip(self.models, self.datas, ctrl)):
            before = sum(d.warning[w].number for w in _BLOWUP_WARNINGS)
            d.ctrl[:] = c
            mujoco.mj_step(m, d, nstep=nstep)
            self.blown[i] |= sum(d.warning[w].number for w in _BLOWUP_WARNINGS) > before

    def gather(self) -> Kinematics:
        """Stack the per-env fields into one float32 :class:`Kinematics` of leading dimension B."""

        def st(name: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
            a = np.stack([getattr(d, name) for d in self.datas]).astype(np.float32)
            return a.reshape(a.shape[0], *shape) if shape else a

        qpos = st("qpos")
        if self.blown is not None:
            qpos[self.blown] = np.nan
        self.kin = Kinematics(
            qpos=qpos,
            qvel=st("qvel"),
            xpos=st("xpos"),
            xmat=st("xmat", (-1, 3, 3)),
            geom_xpos=st("geom_xpos"),
            geom_xmat=st("geom_xmat", (-1, 3, 3)),
            sensordata=st("sensordata"),
            cam_xpos=st("cam_xpos"),
            cam_xmat=st("cam_xmat", (-1, 3, 3)),
        )
        return self.kin


def _refresh_box_bounds(m: mujoco.MjModel) -> None:
    """Recompute the bounding sphere and box of every box geom from its (overridden) size, in place. C
    MuJoCo's collision filter skips a pair whose bounding volumes, computed when the model was compiled, do
    not meet, so a fixture grown by a task would otherwise be passed through (MJX has no such filter)."""
    box = m.geom_type == mujoco.mjtGeom.mjGEOM_BOX
    m.geom_rbound[box] = np.linalg.norm(m.geom_size[box], axis=1)
    m.geom_aabb[box, :3] = 0.0
    m.geom_aabb[box, 3:] = m.geom_size[box]


def resolve_backend(backend: str) -> str:
    """``"auto"`` -> ``"mjx"`` on an accelerator, ``"mujoco"`` on a CPU; other names pass through."""
    if backend not in BACKENDS:
        raise ValueError(f"sim backend: expected one of {BACKENDS}, found {backend!r}")
    if backend == "auto":
        return "mujoco" if jax.default_backend() == "cpu" else "mjx"
    return backend


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static configuration of a batch of environments.

    sensors: tactile sensor names recorded/observed; tactile_size: side of tactile images (px);
    camera_size: side of camera images (px); calibration: per-sensor gain/offset/noise; backend: physics
    backend (module docstring).
    """

    sensors: tuple[str, ...] = ("SimGelSight", "SimWristFT")
    tactile_size: int = 64
    camera_size: int = 224
    calibration: tuple[tuple[str, tactile.SensorCalibration], ...] = tuple(
        tactile.DEFAULT_CALIBRATION.items()
    )
    backend: str = "auto"

    def __post_init__(self):
        tactile.check_sensor_names(self.sensors, "EnvConfig.sensors")
        resolve_backend(self.backend)
        for name, v in (("tactile_size", self.tactile_size), ("camera_size", self.camera_size)):
            if not isinstance(v, int) or v < 8:
                raise ValueError(f"EnvConfig.{name}: expected an int >= 8, found {v!r}")


def default_overrides(m: mujoco.MjModel) -> dict[str, np.ndarray]:
    """The override pytree with the compiled model's own values (numpy, unbatched)."""
    return {k: np.array(getattr(m, k), dtype=np.float32) for k in OVERRIDE_FIELDS}


class SimEnv:
    """The shared scene as a batched environment (MJX or C MuJoCo physics, see the module docstring).

    ``reset(overrides, qpos)`` builds a batch (B envs) and ``step(state, ctrl, key)`` advances every env by
    one control step (``scene.SUBSTEPS`` physics steps) and returns sensor readings and privileged state.
    """

    def __init__(self, config: EnvConfig):
        self.config = config
        self.backend = resolve_backend(config.backend)
        self.mj_model = scene.build_model()
        self.ids = scene.scene_ids(self.mj_model)
        self._calib = dict(config.calibration)
        self._boxes = camera.visual_boxes(self.mj_model)
        if self.backend == "mjx":
            from mujoco import mjx  # here, not at the top: importing MJX costs about a second a process

            self.mjx_model = mjx.put_model(self.mj_model)
            self._data0 = mjx.make_data(self.mjx_model)
            self._step = jax.jit(jax.vmap(self._step_one))
        else:
            self._sense_batch = jax.jit(jax.vmap(self._sense))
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
        from mujoco import mjx

        m = self._model(ov)
        d = d.replace(ctrl=ctrl)

        def body(dd, _):
            return mjx.step(m, dd), None

        d, _ = jax.lax.scan(body, d, None, length=scene.SUBSTEPS)
        sens, priv = self._sense(ov, d, ft_bias, key)
        return d, sens, priv

    def reset(self, overrides: dict[str, np.ndarray], qpos: np.ndarray):
        """Batch of states at ``qpos`` (B, nq) with per-env model fields ``overrides`` (each (B, ...)).
        Returns (overrides as float32 JAX arrays, the backend's state: a batched ``mjx.Data`` or a
        :class:`MujocoBatch`)."""
        qpos = np.asarray(qpos, dtype=np.float32)
        if qpos.ndim != 2 or qpos.shape[1] != self.mj_model.nq:
            raise ValueError(f"SimEnv.reset: qpos must be (B, {self.mj_model.nq}), found {qpos.shape}")
        missing = set(OVERRIDE_FIELDS) - set(overrides)
        if missing:
            raise ValueError(f"SimEnv.reset: overrides lack fields {sorted(missing)}")
        b = qpos.shape[0]
        ov = {k: jnp.asarray(overrides[k], dtype=jnp.float32) for k in OVERRIDE_FIELDS}
        for k, v in ov.items():
            if v.shape[0] != b:
                raise ValueError(f"SimEnv.reset: overrides[{k!r}] has batch {v.shape[0]}, expected {b}")
        if self.backend == "mjx":
            # qpos committed to the device the rest of the state lives on, as the step's outputs are: an
            # uncommitted qpos would give the first step another input signature, compiled a second time.
            q = jax.device_put(qpos, self._data0.qpos.sharding)
            return ov, jax.vmap(lambda q: self._data0.replace(qpos=q))(q)
        ov_np = {k: np.asarray(v) for k, v in ov.items()}  # the float32 values MJX would see
        models, datas = [], []
        for i in range(b):
            m = copy.copy(self.mj_model)
            for k in OVERRIDE_FIELDS:
                getattr(m, k)[...] = ov_np[k][i]
            _refresh_box_bounds(m)
            d = mujoco.MjData(m)
            mujoco.mj_setConst(m, d)
            d.qpos[:] = qpos[i]
            models.append(m)
            datas.append(d)
        return ov, MujocoBatch(models, datas)

    def step(self, ov, data, ctrl: np.ndarray, ft_bias: np.ndarray, key: jax.Array):
        """Advance every env one control step. ctrl (B, nu); ft_bias (B, 6). Returns (data, sensors, priv):
        sensors ``{name: (B, N, *shape)}``, priv a dict of (B, ...) privileged arrays (see ``_sense``)."""
        b = ctrl.shape[0]
        keys = jax.random.split(key, b)
        ft_bias = jnp.asarray(ft_bias, jnp.float32)
        if self.backend == "mjx":
            return self._step(ov, data, jnp.asarray(ctrl, jnp.float32), ft_bias, keys)
        if len(data.datas) != b:
            raise ValueError(f"SimEnv.step: ctrl has batch {b}, the state has {len(data.datas)} envs")
        data.step(np.asarray(ctrl, np.float32), scene.SUBSTEPS)
        sens, priv = self._sense_batch(ov, data.gather(), ft_bias, keys)
        return data, sens, priv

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
        if isinstance(data, MujocoBatch):
            data = data.kin if data.kin is not None else data.gather()
        return self._render(ov, data)
