"""Rotation helpers (pure numpy): rotation vector <-> matrix <-> FTP-1's "6D" form, 4x4 poses, 9-D poses.

FTP-1's 6D rotation is the **first two rows** of the rotation matrix (``R[..., :2, :].reshape(6)``), not its
columns. A 9-D pose is ``[x, y, z, R00, R01, R02, R10, R11, R12]``.
"""

from __future__ import annotations

import numpy as np


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) -> rotation matrices (..., 3, 3), float64.

    Computed through the unit quaternion (as scipy's ``Rotation.from_rotvec(...).as_matrix()`` does), with a
    Taylor expansion of sin(θ/2)/θ for small angles.
    """
    rv = np.asarray(rotvec, dtype=np.float64)
    if rv.shape[-1] != 3:
        raise ValueError(f"rotvec_to_matrix: expected a (..., 3) array, found shape {rv.shape}")
    angle = np.linalg.norm(rv, axis=-1)
    small = angle <= 1e-3
    a2 = angle * angle
    safe = np.where(small, 1.0, angle)
    scale = np.where(small, 0.5 - a2 / 48.0 + a2 * a2 / 3840.0, np.sin(0.5 * safe) / safe)
    x, y, z = (scale[..., None] * rv).transpose(-1, *range(rv.ndim - 1))
    w = np.cos(0.5 * angle)
    return _quat_to_matrix(x, y, z, w)


def _quat_to_matrix(x: np.ndarray, y: np.ndarray, z: np.ndarray, w: np.ndarray) -> np.ndarray:
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    out = np.empty((*x.shape, 3, 3), dtype=np.float64)
    out[..., 0, 0] = x2 - y2 - z2 + w2
    out[..., 1, 0] = 2 * (xy + zw)
    out[..., 2, 0] = 2 * (xz - yw)
    out[..., 0, 1] = 2 * (xy - zw)
    out[..., 1, 1] = -x2 + y2 - z2 + w2
    out[..., 2, 1] = 2 * (yz + xw)
    out[..., 0, 2] = 2 * (xz + yw)
    out[..., 1, 2] = 2 * (yz - xw)
    out[..., 2, 2] = -x2 - y2 + z2 + w2
    return out


def matrix_to_rotvec(matrix: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> rotation vectors (..., 3), float64 (angle in [0, π])."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_rotvec: expected a (..., 3, 3) array, found shape {m.shape}")
    quat = _matrix_to_quat(m)
    xyz, w = quat[..., :3], quat[..., 3]
    sign = np.where(w < 0, -1.0, 1.0)
    xyz, w = xyz * sign[..., None], w * sign
    norm = np.linalg.norm(xyz, axis=-1)
    angle = 2.0 * np.arctan2(norm, w)
    small = angle <= 1e-3
    a2 = angle * angle
    safe = np.where(small, 1.0, np.sin(0.5 * angle))
    scale = np.where(small, 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0, angle / safe)
    return scale[..., None] * xyz


def _matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Shepperd's method: (..., 3, 3) -> (..., 4) as (x, y, z, w), unit norm."""
    flat = m.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    diag = np.stack(
        [flat[:, 0, 0], flat[:, 1, 1], flat[:, 2, 2], flat[:, 0, 0] + flat[:, 1, 1] + flat[:, 2, 2]], -1
    )
    choice = np.argmax(diag, axis=-1)
    for n, (r, c) in enumerate(zip(flat, choice)):
        if c == 3:
            q = [r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1], 1 + diag[n, 3]]
        else:
            i, j, k = c, (c + 1) % 3, (c + 2) % 3
            q = [0.0, 0.0, 0.0, r[k, j] - r[j, k]]
            q[i] = 1 - diag[n, 3] + 2 * r[i, i]
            q[j] = r[j, i] + r[i, j]
            q[k] = r[k, i] + r[i, k]
        q = np.asarray(q)
        out[n] = q / np.linalg.norm(q)
    return out.reshape(*m.shape[:-2], 4)


def matrix_to_rot6d(matrix: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> FTP-1 6D (..., 6): rows 0 and 1 flattened. Keeps the dtype."""
    m = np.asarray(matrix)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_rot6d: expected a (..., 3, 3) array, found shape {m.shape}")
    return m[..., :2, :].reshape(*m.shape[:-2], 6).copy()


def rot6d_to_matrix(d6: np.ndarray) -> np.ndarray:
    """FTP-1 6D (..., 6) -> rotation matrices (..., 3, 3) by Gram-Schmidt on the two rows."""
    d = np.asarray(d6, dtype=np.float64)
    if d.shape[-1] != 6:
        raise ValueError(f"rot6d_to_matrix: expected a (..., 6) array, found shape {d.shape}")
    a1, a2 = d[..., :3], d[..., 3:]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), 1e-12)
    b2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = b2 / np.maximum(np.linalg.norm(b2, axis=-1, keepdims=True), 1e-12)
    b3 = np.cross(b1, b2, axis=-1)
    return np.stack([b1, b2, b3], axis=-2)


def rotvec_to_rot6d(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) -> FTP-1 6D (..., 6), float64."""
    return matrix_to_rot6d(rotvec_to_matrix(rotvec))


def rot6d_to_rotvec(d6: np.ndarray) -> np.ndarray:
    """FTP-1 6D (..., 6) -> rotation vectors (..., 3), float64."""
    return matrix_to_rotvec(rot6d_to_matrix(d6))


def pose6_to_matrix(pose: np.ndarray) -> np.ndarray:
    """xyz + rotation vector (..., 6) -> homogeneous 4x4 matrices (..., 4, 4) **in the pose's dtype**.

    FTP-1 computes the rotation in float64 and stores it in an array of the pose dtype, so float32 poses give
    float32 matrices.
    """
    p = np.asarray(pose)
    if p.shape[-1] != 6:
        raise ValueError(f"pose6_to_matrix: expected a (..., 6) pose array, found shape {p.shape}")
    dtype = p.dtype if np.issubdtype(p.dtype, np.floating) else np.float64
    out = np.zeros((*p.shape[:-1], 4, 4), dtype=dtype)
    out[..., :3, 3] = p[..., :3]
    out[..., :3, :3] = rotvec_to_matrix(p[..., 3:])
    out[..., 3, 3] = 1
    return out


def matrix_to_pose9(matrix: np.ndarray) -> np.ndarray:
    """Homogeneous matrices (..., 4, 4) -> 9-D poses (..., 9) = [xyz, rows 0-1 of R]. Keeps the dtype."""
    m = np.asarray(matrix)
    if m.shape[-2:] != (4, 4):
        raise ValueError(f"matrix_to_pose9: expected a (..., 4, 4) array, found shape {m.shape}")
    return np.concatenate([m[..., :3, 3], matrix_to_rot6d(m[..., :3, :3])], axis=-1)


def pose9_to_matrix(pose9: np.ndarray) -> np.ndarray:
    """9-D poses (..., 9) -> homogeneous matrices (..., 4, 4), float64 (rotation re-orthonormalised)."""
    p = np.asarray(pose9, dtype=np.float64)
    if p.shape[-1] != 9:
        raise ValueError(f"pose9_to_matrix: expected a (..., 9) array, found shape {p.shape}")
    out = np.zeros((*p.shape[:-1], 4, 4))
    out[..., :3, :3] = rot6d_to_matrix(p[..., 3:])
    out[..., :3, 3] = p[..., :3]
    out[..., 3, 3] = 1
    return out
