from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ftp1_jax.embodiment import unified as u


def test_layout_constants():
    assert (
        u.ACTION_DIM == 120 and u.NUM_TACTILE_SLOTS == 48 and u.AREAS_PER_HAND == 24 and u.LEFT_OFFSET == 24
    )
    assert (slice(0, 48), slice(48, 96), slice(96, 105), slice(105, 120)) == (
        u.RIGHT_ARM,
        u.LEFT_ARM,
        u.HEAD,
        u.SUPPLEMENTARY,
    )
    assert u.arm_slice("left", u.WRIST_ROT6D) == slice(51, 57)
    assert u.arm_slice("right", u.ARM_JOINTS) == slice(9, 16)
    assert u.hand_dim("right", u.GRIPPER_HAND_SLOT) == 44 and u.hand_dim("left", 28) == 92
    assert u.tactile_slot("left", 15) == 39 and u.TACTILE_SLOT_NAMES[15] == "wrist_ft"
    with pytest.raises(ValueError, match="side"):
        u.hand_dim("middle", 0)
    with pytest.raises(ValueError, match=r"0\.\.23"):
        u.tactile_slot("right", 24)


def test_expand_dims_of_robot_layouts_and_lerobot_mappings():
    """One reading of ``[int | "a:b"]`` dim lists, shared by robot layouts (policies) and LeRobot mappings (data)."""
    from ftp1_jax.data import lerobot
    from ftp1_jax.policies import robots

    assert u.expand_dims([9, "10:16", 44], "f") == (9, 10, 11, 12, 13, 14, 15, 44)
    assert u.expand_dims(["0:0", "3:5"], "f") == (3, 4) and u.expand_dims([], "f") == ()
    with pytest.raises(
        ValueError, match=r"layout\.toml: state_dims: expected an int or an 'a:b' range, found '1-3'"
    ):
        u.expand_dims([0, "1-3"], "layout.toml: state_dims")
    layout = {"state_dims": ["0:3", 44], "action_dims": [44]}
    assert lerobot.robot_dims(layout, "m") == ((0, 1, 2, 44), (44,))
    robot = robots.get_robot_layout({"name": "r", **layout})
    assert (robot.state_dims, robot.action_dims) == ((0, 1, 2, 44), (44,))


def test_rotvec_matrix_matches_scipy_within_float64_rounding():
    rv = np.random.default_rng(0).normal(size=(200, 3))
    rv[:5] *= 1e-6  # small-angle branch
    # Bitwise where numpy's sin/cos are libm's (as scipy's are); numpy's AVX-512 SIMD sin/cos may round the
    # last bit differently, so a few float64 ulps of the entries' scale (1) are allowed, and printed.
    ours, theirs = u.rotvec_to_matrix(rv), Rotation.from_rotvec(rv).as_matrix()
    print(f"max |rotvec_to_matrix - scipy| = {float(np.abs(ours - theirs).max()):.3g}")
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=8 * np.finfo(np.float64).eps)
    back = u.matrix_to_rotvec(u.rotvec_to_matrix(rv))
    np.testing.assert_allclose(back, Rotation.from_matrix(u.rotvec_to_matrix(rv)).as_rotvec(), atol=1e-12)


def test_rot6d_is_rows_and_round_trips():
    r = Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix()
    d6 = u.matrix_to_rot6d(r)
    np.testing.assert_array_equal(d6, np.concatenate([r[0], r[1]]))
    np.testing.assert_allclose(u.rot6d_to_matrix(d6), r, atol=1e-12)
    np.testing.assert_allclose(
        u.rot6d_to_rotvec(u.rotvec_to_rot6d(np.array([0.3, -0.2, 1.1]))), [0.3, -0.2, 1.1], atol=1e-12
    )


def test_pose_helpers_keep_dtype_and_invert():
    pose = np.array([[0.1, 0.2, 0.3, 0.5, -0.4, 0.2]], dtype=np.float32)
    m = u.pose6_to_matrix(pose)
    assert m.dtype == np.float32 and m.shape == (1, 4, 4)
    p9 = u.matrix_to_pose9(m.astype(np.float64))
    np.testing.assert_allclose(u.pose9_to_matrix(p9), m, atol=1e-6)
    np.testing.assert_allclose(p9[0, :3], pose[0, :3], atol=1e-7)
