"""Simulated tactile sensors, computed in JAX from the contact geometry of the MJX state.

Shared core: for each gel pad, a ``G x G`` grid of points on the pad's inner face is tested against the analytic
signed distance of the object box; ``h = clip(margin - sdf, 0, h_max)`` is the gel indentation (metres), blurred
a little to mimic elastomer spread. Sensors read that height map plus the 3-D contact force on the pad (MJX
``force`` sensor on the pad body, pad frame) or the wrist F/T site:

| name            | type   | per-area shape | what it is                                                        |
|-----------------|--------|----------------|-------------------------------------------------------------------|
| `SimGelSight`   | image  | (S, S, 3) u8   | GelSight-Mini-like: height map shaded by three coloured lights     |
| `SimOptical2`   | image  | (S, S, 3) u8   | second optical style: one white side light, dark marker grid that |
|                 |        |                | shifts with shear force                                           |
| `SimTaxel4x4x3` | matrix | (4, 4, 3) f32  | taxels: pad force (normal, shear x, shear z) split by indentation |
| `SimTaxel12x32` | matrix | (12, 32) f32   | taxels: normal force split by indentation (rows along pad x)      |
| `SimWristFT`    | state  | (6,) f32       | wrist force (N) and torque (N m), tared at reset                  |

Pads are function areas 0 (left pad, thumb side) and 1 (right pad); the wrist F/T is area 15.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ftp1_jax.embodiment.sensors import RegisteredSensor
from ftp1_jax.embodiment.sensors import get_sensor
from ftp1_jax.sim import scene

GRID = 16  # height-map samples per pad side
MARGIN = 0.0012  # m: the gel registers an object closer than this to the pad face
H_MAX = 0.003  # m: full indentation of the gel
DOME = 0.0008  # m: the gel face bulges this much at its centre (GelSight gels are slightly domed)

# The sensors this module renders (``render_sensor``). Their type, per-area shape and function areas are the
# sensor registry's (configs/sensors/Sim*.json, ``embodiment.sensors``), the one table of sensors.
SENSOR_NAMES: tuple[str, ...] = ("SimGelSight", "SimOptical2", "SimTaxel4x4x3", "SimTaxel12x32", "SimWristFT")


@dataclasses.dataclass(frozen=True)
class SensorCalibration:
    """Per-sensor calibration and noise. ``gain`` scales the signal, ``offset`` is added after it (image:
    in 0..255 units; arrays: in N or N m), ``noise_std`` is i.i.d. Gaussian noise in the output's units."""

    gain: float = 1.0
    offset: float = 0.0
    noise_std: float = 0.0


DEFAULT_CALIBRATION: dict[str, SensorCalibration] = {
    "SimGelSight": SensorCalibration(gain=1.0, offset=0.0, noise_std=2.0),
    "SimOptical2": SensorCalibration(gain=1.0, offset=0.0, noise_std=2.0),
    "SimTaxel4x4x3": SensorCalibration(gain=1.0, offset=0.0, noise_std=0.02),
    "SimTaxel12x32": SensorCalibration(gain=1.0, offset=0.0, noise_std=0.005),
    "SimWristFT": SensorCalibration(gain=1.0, offset=0.0, noise_std=0.05),
}


def check_sensor_names(names: tuple[str, ...] | list[str], where: str) -> tuple[str, ...]:
    """Validate sensor names; raises ValueError naming the unknown ones and the known set."""
    unknown = [n for n in names if n not in SENSOR_NAMES]
    if unknown:
        raise ValueError(
            f"{where}: unknown sim sensor(s) {unknown}; expected names from {list(SENSOR_NAMES)}"
        )
    if not names:
        raise ValueError(f"{where}: at least one sensor name is required, from {list(SENSOR_NAMES)}")
    if len(set(names)) != len(names):
        raise ValueError(f"{where}: sensor names repeat in {list(names)}")
    return tuple(names)


def _registered(name: str) -> RegisteredSensor:
    """The registry entry of sim sensor ``name``."""
    if name not in SENSOR_NAMES:
        raise ValueError(f"unknown sim sensor {name!r}; expected one of {list(SENSOR_NAMES)}")
    return get_sensor(name)


def sensor_type(name: str) -> str:
    """``image`` | ``matrix`` | ``state`` of sim sensor ``name`` (the registry's)."""
    return _registered(name).type


def sensor_shape(name: str, image_size: int) -> tuple[int, tuple[int, ...]]:
    """(number of areas N, per-area shape) of sensor ``name`` as rendered for tactile images of ``image_size``
    (image sensors: (image_size, image_size, C); others: the registry's shape)."""
    reg = _registered(name)
    shape = (image_size, image_size, reg.shape[-1]) if reg.type == "image" else reg.shape
    return len(reg.areas), shape


def sensor_areas(name: str) -> tuple[int, ...]:
    """Function-area ids (FTP-1 MTTS slots, right hand) of the sensor's areas (the registry's)."""
    return _registered(name).areas


# ---------------------------------------------------------------------------------------------------------
# Height maps


def pad_grid_local(side_sign: float) -> jax.Array:
    """(G*G, 3) grid points on a pad's inner face, in the pad frame. ``side_sign`` is -1 for the left pad
    (its face looks towards +y) and +1 for the right pad."""
    hx, hy, hz = scene.PAD_HALF
    u = jnp.linspace(-hx, hx, GRID)
    v = jnp.linspace(hz, -hz, GRID)  # row 0 at the top of the pad (towards the wrist)
    vv, uu = jnp.meshgrid(v, u, indexing="ij")
    dome = DOME * (1.0 - (uu / hx) ** 2) * (1.0 - (vv / hz) ** 2)
    yy = -side_sign * (hy + dome)
    return jnp.stack([uu, yy, vv], axis=-1).reshape(-1, 3)


def box_sdf(q: jax.Array, half: jax.Array) -> jax.Array:
    """Signed distance (...,) of points ``q`` (..., 3) in a box's frame to the box of half sizes (3,)."""
    d = jnp.abs(q) - half
    outside = jnp.linalg.norm(jnp.maximum(d, 0.0), axis=-1)
    inside = jnp.minimum(jnp.max(d, axis=-1), 0.0)
    return outside + inside


def _blur(h: jax.Array) -> jax.Array:
    k = jnp.array([0.25, 0.5, 0.25])
    hp = jnp.pad(h, 1, mode="edge")
    h1 = k[0] * hp[:-2, 1:-1] + k[1] * hp[1:-1, 1:-1] + k[2] * hp[2:, 1:-1]
    hp = jnp.pad(h1, 1, mode="edge")
    return k[0] * hp[1:-1, :-2] + k[1] * hp[1:-1, 1:-1] + k[2] * hp[1:-1, 2:]


def pad_height_map(
    pad_pos: jax.Array,
    pad_mat: jax.Array,
    obj_pos: jax.Array,
    obj_mat: jax.Array,
    obj_half: jax.Array,
    side: float,
) -> tuple[jax.Array, jax.Array]:
    """Gel indentation of one pad by the object box.

    pad_pos (3,), pad_mat (3,3) pad frame in the world; obj_pos (3,), obj_mat (3,3), obj_half (3,) the box.
    Returns (height (G,G) in metres, deepest penetration () in metres, >= 0).
    """
    local = pad_grid_local(side)
    world = pad_pos + local @ pad_mat.T
    q = (world - obj_pos) @ obj_mat
    sdf = box_sdf(q, obj_half).reshape(GRID, GRID)
    h = jnp.clip(MARGIN - sdf, 0.0, H_MAX)
    return _blur(h), jnp.maximum(-jnp.min(sdf), 0.0)


# ---------------------------------------------------------------------------------------------------------
# Sensor renderers (one pad at a time; vmapped by the caller)


def _normals(h: jax.Array, size: int) -> jax.Array:
    """Surface normals (S,S,3) of a height map (S,S) in metres over the pad's 20 mm width."""
    px = 2 * scene.PAD_HALF[0] / size
    gy, gx = jnp.gradient(h * 1.5, px)
    n = jnp.stack([-gx, gy, jnp.ones_like(h)], axis=-1)
    return n / jnp.linalg.norm(n, axis=-1, keepdims=True)


def gelsight_image(h: jax.Array, size: int) -> jax.Array:
    """GelSight-like RGB (size,size,3) float in 0..255 from a height map (G,G) in metres."""
    hs = jax.image.resize(h, (size, size), "bilinear")
    n = _normals(hs, size)
    az = jnp.deg2rad(jnp.array([90.0, 210.0, 330.0]))
    el = jnp.deg2rad(30.0)
    lights = jnp.stack([jnp.cos(az) * jnp.cos(el), jnp.sin(az) * jnp.cos(el), jnp.full(3, jnp.sin(el))], -1)
    flat = lights[:, 2]
    shade = n @ lights.T - flat  # (S,S,3): one light per colour channel
    yy, xx = jnp.mgrid[0:size, 0:size] / max(size - 1, 1) - 0.5
    vignette = 1.0 - 0.35 * (xx**2 + yy**2)
    bg = jnp.array([118.0, 122.0, 128.0]) * vignette[..., None]
    press = (hs / H_MAX)[..., None] * jnp.array([70.0, 45.0, -30.0])
    return bg + 160.0 * shade + press


def optical2_image(h: jax.Array, shear: jax.Array, size: int) -> jax.Array:
    """Second optical style (size,size,3) float in 0..255: one white light from the side, gray gel, a 7x9 dark
    marker grid displaced by the tangential pad force ``shear`` (2,) (N, pad x and z)."""
    hs = jax.image.resize(h, (size, size), "bilinear")
    n = _normals(hs, size)
    light = jnp.array([0.8, 0.0, 0.6])
    lam = jnp.clip(n @ light, 0.0, 1.0)
    base = 40.0 + 150.0 * lam
    img = jnp.stack([base * 0.95, base, base * 1.05], axis=-1)
    yy, xx = jnp.mgrid[0:size, 0:size] / max(size - 1, 1)
    shift = jnp.clip(shear * 0.004, -0.06, 0.06) * (hs / H_MAX + 0.15)[..., None].mean()
    gx = (xx - shift[0]) * 7.0
    gy = (yy + shift[1]) * 9.0
    dist = jnp.sqrt((gx - jnp.round(gx)) ** 2 + (gy - jnp.round(gy)) ** 2)
    marker = jnp.clip(1.0 - dist / 0.22, 0.0, 1.0)
    return img * (1.0 - 0.8 * marker[..., None])


def _pool(h: jax.Array, rows: int, cols: int) -> jax.Array:
    """Area-resize a (G,G) map to (rows, cols) with weights that sum to the same total."""
    r = jax.image.resize(h, (rows, cols), "linear", antialias=True)
    return jnp.maximum(r, 0.0)


def _split_force(h: jax.Array, rows: int, cols: int, force: jax.Array) -> jax.Array:
    """Distribute ``force`` (...,C) over a (rows, cols) grid in proportion to indentation; (rows, cols, C)."""
    w = _pool(h, rows, cols)
    w = w / jnp.maximum(jnp.sum(w), 1e-9)
    return w[..., None] * force


def taxel_4x4x3(h: jax.Array, pad_force: jax.Array) -> jax.Array:
    """(4,4,3) taxel forces (normal, shear along pad x, shear along pad z) in N; ``pad_force`` (3,) is the
    contact force on the pad in the pad frame (normal along pad y)."""
    f = jnp.stack([jnp.abs(pad_force[1]), pad_force[0], pad_force[2]])
    return _split_force(h, 4, 4, f)


def taxel_12x32(h: jax.Array, pad_force: jax.Array) -> jax.Array:
    """(12,32) normal-force taxels in N; rows run along the pad's x (20 mm), columns along its z (25 mm)."""
    return _split_force(h.T, 12, 32, jnp.abs(pad_force[1:2]))[..., 0]


def render_sensor(
    name: str,
    heights: jax.Array,
    pad_forces: jax.Array,
    wrist_ft: jax.Array,
    image_size: int,
    calib: SensorCalibration,
    key: jax.Array,
) -> jax.Array:
    """Output of sensor ``name`` for one environment.

    heights (2,G,G) pad height maps (m); pad_forces (2,3) pad-frame forces (N); wrist_ft (6,) tared wrist
    wrench. Returns (N, *per_area_shape): images as uint8, arrays and state as float32.
    """
    if name == "SimGelSight":
        out = jax.vmap(lambda h: gelsight_image(h, image_size))(heights)
    elif name == "SimOptical2":
        out = jax.vmap(lambda h, f: optical2_image(h, f[jnp.array([0, 2])], image_size))(heights, pad_forces)
    elif name == "SimTaxel4x4x3":
        out = jax.vmap(taxel_4x4x3)(heights, pad_forces)
    elif name == "SimTaxel12x32":
        out = jax.vmap(taxel_12x32)(heights, pad_forces)
    elif name == "SimWristFT":
        out = wrist_ft[None]
    else:
        raise ValueError(f"render_sensor: unknown sim sensor {name!r}; expected one of {list(SENSOR_NAMES)}")
    out = out * calib.gain + calib.offset
    if calib.noise_std > 0:
        out = out + calib.noise_std * jax.random.normal(key, out.shape)
    if sensor_type(name) == "image":
        return jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)
    return out.astype(jnp.float32)


def calibration_from_dict(overrides: dict[str, dict] | None) -> dict[str, SensorCalibration]:
    """Default calibration with per-sensor overrides ``{name: {"gain":..,"offset":..,"noise_std":..}}``."""
    out = dict(DEFAULT_CALIBRATION)
    for name, kw in (overrides or {}).items():
        check_sensor_names([name], "calibration")
        bad = set(kw) - {"gain", "offset", "noise_std"}
        if bad:
            raise ValueError(
                f"calibration[{name!r}]: unknown fields {sorted(bad)}; expected gain, offset, noise_std"
            )
        out[name] = dataclasses.replace(out[name], **{k: float(v) for k, v in kw.items()})
    return out


def as_numpy_tree(tree):
    """Device arrays of a pytree to numpy."""
    return jax.tree_util.tree_map(np.asarray, tree)
