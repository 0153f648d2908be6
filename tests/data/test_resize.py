from __future__ import annotations

import numpy as np

from ftp1_jax.data.resize import resize_linear
from ftp1_jax.data.zarr_io import ZarrEpisodeReader


def test_uint8_resize_equals_opencv_on_fixture_pads(basic_fixture, reference):
    """FTP-1 resized these 48x48 GelSight pads with cv2.resize; ours is bitwise equal (0 grey levels)."""
    r = ZarrEpisodeReader(basic_fixture / "data" / "GripperSim" / "lift_block_all.zarr")
    for sid, ep, step in (("s01", 0, 17), ("s06", 1, 36)):
        ref = reference["npz"][f"{sid}/tactile_raw/right_tactile_gripper"][0]
        raw = r.read("right_tactile_data_gripper", ep, step)
        ours = np.stack([resize_linear(a, 224, 224) for a in raw])
        assert int(np.abs(ours.astype(int) - ref.astype(int)).max()) == 0


def test_resize_properties():
    const = np.full((7, 5, 3), 77, dtype=np.uint8)
    np.testing.assert_array_equal(resize_linear(const, 13, 9), np.full((13, 9, 3), 77, dtype=np.uint8))
    img = np.random.default_rng(0).integers(0, 256, (6, 8, 3), dtype=np.uint8)
    np.testing.assert_array_equal(resize_linear(img, 6, 8), img)
    grey = resize_linear(img[..., 0], 12, 16)
    assert grey.shape == (12, 16) and grey.dtype == np.uint8
    f = resize_linear(np.arange(4.0).reshape(1, 4), 1, 8)  # float path: linear ramp, clamped at the ends
    np.testing.assert_allclose(f[0], [0, 0.25, 0.75, 1.25, 1.75, 2.25, 2.75, 3.0])
