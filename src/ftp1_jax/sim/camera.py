"""Headless RGB cameras as a JAX ray caster over the scene's boxes and table plane.

No OpenGL is needed (CI machines have no EGL/OSMesa by default): every pixel casts one ray from the MuJoCo
camera pose (``cam_xpos``/``cam_xmat`` of the MJX state, MuJoCo's convention: the camera looks along its -z
axis, +y up) with the camera's vertical field of view, hits the nearest box (slab test in the box frame) or
the finite table plane, and is shaded with Lambert lighting from one directional light plus ambient, with a
hard shadow ray towards the light. Geoms with alpha 0 are invisible. The images are exact for the primitive
scene and vmappable over environments.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

LIGHT_DIR = np.array([0.35, -0.45, 1.0]) / np.linalg.norm([0.35, -0.45, 1.0])  # towards the light
SKY = np.array([0.62, 0.70, 0.80])
AMBIENT = 0.35
INF = 1e6


def camera_rays(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """(H*W, 3) unit ray directions in the camera frame (x right, y up, looking along -z)."""
    f = 1.0 / np.tan(np.deg2rad(fovy_deg) / 2.0)
    ys = 1.0 - (np.arange(height) + 0.5) * 2.0 / height
    xs = ((np.arange(width) + 0.5) * 2.0 / width - 1.0) * (width / height)
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    d = np.stack([xx, yy, -np.full_like(xx, f)], axis=-1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


def _hit_boxes(o: jax.Array, d: jax.Array, pos, mat, half, visible) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Nearest hit of rays o,d (R,3) with boxes pos (B,3), mat (B,3,3), half (B,3). Returns t (R,), normal
    (R,3), box index (R,)."""
    ol = jnp.einsum("bji,rbj->rbi", mat, o[:, None, :] - pos[None])  # (R,B,3) in box frames
    dl = jnp.einsum("bji,rj->rbi", mat, d)
    inv = 1.0 / jnp.where(jnp.abs(dl) < 1e-9, 1e-9, dl)
    t1 = (-half[None] - ol) * inv
    t2 = (half[None] - ol) * inv
    tmin = jnp.minimum(t1, t2)
    tmax = jnp.maximum(t1, t2)
    tn = jnp.max(tmin, axis=-1)
    tf = jnp.min(tmax, axis=-1)
    hit = (tn <= tf) & (tn > 1e-4) & visible[None]
    t = jnp.where(hit, tn, INF)
    b = jnp.argmin(t, axis=-1)
    tb = jnp.take_along_axis(t, b[:, None], axis=-1)[:, 0]
    axis = jnp.argmax(jnp.take_along_axis(tmin, b[:, None, None], axis=1)[:, 0], axis=-1)  # (R,)
    sign = -jnp.sign(
        jnp.take_along_axis(jnp.take_along_axis(dl, b[:, None, None], axis=1)[:, 0], axis[:, None], -1)
    )
    nl = jax.nn.one_hot(axis, 3) * sign
    n = jnp.einsum("rij,rj->ri", mat[b], nl)
    return tb, n, b


def _hit_plane(o: jax.Array, d: jax.Array, half_xy: jax.Array) -> jax.Array:
    """Hit distance (R,) of rays with the table z=0 limited to |x|,|y| < half_xy; INF where missed."""
    t = -o[:, 2] / jnp.where(jnp.abs(d[:, 2]) < 1e-9, -1e-9, d[:, 2])
    p = o + t[:, None] * d
    ok = (t > 1e-4) & (jnp.abs(p[:, 0]) < half_xy[0]) & (jnp.abs(p[:, 1]) < half_xy[1])
    return jnp.where(ok, t, INF)


def render(
    rays_cam: jax.Array,
    cam_pos: jax.Array,
    cam_mat: jax.Array,
    box_pos: jax.Array,
    box_mat: jax.Array,
    box_half: jax.Array,
    box_rgb: jax.Array,
    box_visible: jax.Array,
    table_half: jax.Array,
    table_rgb: jax.Array,
    height: int,
    width: int,
) -> jax.Array:
    """RGB image (H,W,3) uint8 of the boxes (B,...) and table seen from a camera at cam_pos (3,) with world
    rotation cam_mat (3,3); ``rays_cam`` (H*W,3) from :func:`camera_rays`."""
    d = rays_cam @ cam_mat.T
    o = jnp.broadcast_to(cam_pos, d.shape)
    tb, nb, b = _hit_boxes(o, d, box_pos, box_mat, box_half, box_visible)
    tp = _hit_plane(o, d, table_half)
    use_box = tb < tp
    t = jnp.minimum(tb, tp)
    n = jnp.where(use_box[:, None], nb, jnp.array([0.0, 0.0, 1.0]))
    albedo = jnp.where(use_box[:, None], box_rgb[b], table_rgb)
    p = o + t[:, None] * d
    light = jnp.asarray(LIGHT_DIR, dtype=jnp.float32)
    so = p + 1e-4 * n
    sd = jnp.broadcast_to(light, so.shape)
    ts, _, _ = _hit_boxes(so, sd, box_pos, box_mat, box_half, box_visible)
    lit = (ts >= INF * 0.5).astype(jnp.float32)
    lam = jnp.clip(n @ light, 0.0, 1.0) * lit
    col = albedo * (AMBIENT + (1.0 - AMBIENT) * lam)[:, None]
    col = jnp.where((t < INF * 0.5)[:, None], col, jnp.asarray(SKY, dtype=jnp.float32))
    img = jnp.clip(jnp.round(col * 255.0), 0, 255).astype(jnp.uint8)
    return img.reshape(height, width, 3)


def visual_boxes(m: mujoco.MjModel) -> np.ndarray:
    """Ids of the visible box geoms of ``m`` (alpha > 0), in id order."""
    return np.array(
        [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX and m.geom_rgba[g, 3] > 0],
        dtype=np.int32,
    )
