"""FTP-1's 120-D unified action space and 48-slot tactile token space, as named constants and slices.

Layout of the 120-D vector (state and every action row)::

    [ right arm 0..47 | left arm 48..95 | head 96..104 | supplementary 105..119 ]

Inside an arm block (offset ``o`` = 0 right, 48 left): wrist position ``o+0..o+2``, wrist rotation 6D
``o+3..o+8`` (rows 0 and 1 of R), arm joints ``o+9..o+15`` (zero-padded to 7), 32 FAAS hand slots
``o+16..o+47`` (hand value j goes to ``o+16+hand_joints_idx[j]``; a parallel gripper's width is slot 28).

Tactile function areas: 24 per hand (0-4 fingertips thumb..pinky, 5 palm, 6-14 other hand regions, 15 wrist
F/T, 16-20 finger torques thumb..pinky, 21-23 reserved; a parallel gripper's pads use 0 and 1). The left hand
adds 24, giving 48 slots.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ftp1_jax.embodiment.rotation import matrix_to_pose9
from ftp1_jax.embodiment.rotation import matrix_to_rot6d
from ftp1_jax.embodiment.rotation import matrix_to_rotvec
from ftp1_jax.embodiment.rotation import pose6_to_matrix
from ftp1_jax.embodiment.rotation import pose9_to_matrix
from ftp1_jax.embodiment.rotation import rot6d_to_matrix
from ftp1_jax.embodiment.rotation import rot6d_to_rotvec
from ftp1_jax.embodiment.rotation import rotvec_to_matrix
from ftp1_jax.embodiment.rotation import rotvec_to_rot6d

__all__ = [
    "ACTION_DIM",
    "AREAS_PER_HAND",
    "ARM_BLOCK_DIM",
    "ARM_JOINTS",
    "ARM_JOINT_DIM",
    "GRIPPER_HAND_SLOT",
    "HAND",
    "HAND_SLOTS",
    "HEAD",
    "LEFT_ARM",
    "LEFT_OFFSET",
    "NUM_TACTILE_SLOTS",
    "RIGHT_ARM",
    "SIDE_OFFSETS",
    "SUPPLEMENTARY",
    "SUPPLEMENTARY_DIM",
    "TACTILE_SLOT_NAMES",
    "WRIST_POSE",
    "WRIST_POSITION",
    "WRIST_ROT6D",
    "arm_slice",
    "expand_dims",
    "hand_dim",
    "matrix_to_pose9",
    "matrix_to_rot6d",
    "matrix_to_rotvec",
    "pose6_to_matrix",
    "pose9_to_matrix",
    "rot6d_to_matrix",
    "rot6d_to_rotvec",
    "rotvec_to_matrix",
    "rotvec_to_rot6d",
    "tactile_slot",
    "tactile_slots",
]

ACTION_DIM = 120
ARM_BLOCK_DIM = 48
ARM_JOINT_DIM = 7
HAND_SLOTS = 32
SUPPLEMENTARY_DIM = 15
GRIPPER_HAND_SLOT = 28

RIGHT_ARM = slice(0, 48)
LEFT_ARM = slice(48, 96)
HEAD = slice(96, 105)
SUPPLEMENTARY = slice(105, 120)
SIDE_OFFSETS = {"right": 0, "left": 48}

# Offsets inside one arm block.
WRIST_POSITION = slice(0, 3)
WRIST_ROT6D = slice(3, 9)
WRIST_POSE = slice(0, 9)
ARM_JOINTS = slice(9, 16)
HAND = slice(16, 48)

AREAS_PER_HAND = 24
NUM_TACTILE_SLOTS = 48
LEFT_OFFSET = 24

TACTILE_SLOT_NAMES: tuple[str, ...] = (
    "thumb_tip",
    "index_tip",
    "middle_tip",
    "ring_tip",
    "pinky_tip",
    "palm",
    "hand_region_6",
    "hand_region_7",
    "hand_region_8",
    "hand_region_9",
    "hand_region_10",
    "hand_region_11",
    "hand_region_12",
    "hand_region_13",
    "hand_region_14",
    "wrist_ft",
    "thumb_torque",
    "index_torque",
    "middle_torque",
    "ring_torque",
    "pinky_torque",
    "reserved_21",
    "reserved_22",
    "reserved_23",
)
assert len(TACTILE_SLOT_NAMES) == AREAS_PER_HAND


def arm_slice(side: str, part: slice) -> slice:
    """Absolute slice of ``part`` (e.g. ``WRIST_POSE``, ``HAND``) in the 120-D vector for ``side``."""
    if side not in SIDE_OFFSETS:
        raise ValueError(f"arm_slice: side must be 'right' or 'left', found {side!r}")
    o = SIDE_OFFSETS[side]
    return slice(o + part.start, o + part.stop)


def hand_dim(side: str, faas_slot: int) -> int:
    """Index in the 120-D vector of FAAS hand slot ``faas_slot`` (0..31) of ``side``."""
    if not 0 <= faas_slot < HAND_SLOTS:
        raise ValueError(f"hand_dim: FAAS slot must be in 0..31, found {faas_slot}")
    if side not in SIDE_OFFSETS:
        raise ValueError(f"hand_dim: side must be 'right' or 'left', found {side!r}")
    return SIDE_OFFSETS[side] + HAND.start + faas_slot


def tactile_slot(side: str, area: int) -> int:
    """Global tactile slot (0..47) of per-hand function area ``area`` (0..23) on ``side``."""
    return int(tactile_slots(side, [area])[0])


def tactile_slots(side: str, areas: Sequence[int] | np.ndarray) -> np.ndarray:
    """Global tactile slots (N,) int32 of per-hand function areas (N,) (0..23) on ``side``: the left hand adds
    ``LEFT_OFFSET`` (the one place that offset is applied)."""
    a = np.asarray(areas).astype(np.int32).reshape(-1)
    if a.size and (a.min() < 0 or a.max() >= AREAS_PER_HAND):
        raise ValueError(f"tactile_slot: area must be in 0..23, found {a.tolist()}")
    if side not in SIDE_OFFSETS:
        raise ValueError(f"tactile_slot: side must be 'right' or 'left', found {side!r}")
    return a + (LEFT_OFFSET if side == "left" else 0)


def expand_dims(values: Sequence[int | str], where: str) -> tuple[int, ...]:
    """Dims of the 120-D vector as robot layouts and LeRobot mappings write them: ``[9, "10:16", 44]`` ->
    ``(9, 10, 11, 12, 13, 14, 15, 44)`` (``"a:b"`` is the half-open range); ``where`` names the field in errors."""
    out: list[int] = []
    for v in values:
        if isinstance(v, str):
            try:
                a, b = (int(x) for x in v.split(":"))
            except ValueError as err:
                raise ValueError(f"{where}: expected an int or an 'a:b' range, found {v!r}") from err
            out.extend(range(a, b))
        else:
            out.append(int(v))
    return tuple(out)
