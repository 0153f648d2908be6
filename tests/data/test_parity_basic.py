"""Our samples for ftp1_zarr_fixtures/basic against FTP-1's reference samples.

Tolerances: integers, masks and strings exact; floats max|err| <= 1e-5 * max(1, max|ref|); images exact
(cameras are stored at 224x224 so nothing is resized; image tactile is resized by our OpenCV-exact bilinear,
which is bitwise equal to cv2.resize here; the allowed rounding would be 1 grey level). State dims the
README lists as float-rounding noise (std < 1e-6) are compared through the raw arrays only.
"""

from __future__ import annotations

import hashlib

import numpy as np

NOISE_STATE_DIMS = {
    "BimanualDex": [
        0,
        1,
        3,
        4,
        5,
        6,
        7,
        8,
        48,
        49,
        50,
        51,
        53,
        55,
        56,
        96,
        97,
        98,
        99,
        100,
        101,
        102,
        103,
        104,
    ]
}


def _tol(ref: np.ndarray) -> float:
    return 1e-5 * max(1.0, float(np.max(np.abs(ref)))) if ref.size else 0.0


def test_parity_writes_npz_with_the_same_arrays(parity_arrays):
    z = np.load(parity_arrays["npz"])
    assert set(z.files) == set(parity_arrays["arrays"])
    for k in ("s00/state_raw", "s09/tactile/left_tactile_fingertip"):
        np.testing.assert_array_equal(z[k], parity_arrays["arrays"][k])


def test_every_reference_array_is_reproduced(parity_arrays, reference):
    ours = parity_arrays["arrays"]
    worst: dict[str, float] = {}
    for key, ref in reference["npz"].items():
        assert key in ours, f"missing {key}"
        got = ours[key]
        sid, field = key.split("/", 1)
        assert got.shape == ref.shape, (key, got.shape, ref.shape)
        if field in ("state", "actions"):
            dom = reference["json"]["samples"][int(sid[1:])]["domain_name"]
            keep = [i for i in range(120) if field == "actions" or i not in NOISE_STATE_DIMS.get(dom, [])]
            got, ref = got[..., keep], ref[..., keep]
        if ref.dtype.kind in "biu" or field.startswith(
            ("action_mask", "state_mask", "image_mask", "tactile_function_area")
        ):
            np.testing.assert_array_equal(got, ref, err_msg=key)
            assert got.dtype == ref.dtype, key
        else:
            err = float(np.max(np.abs(got.astype(np.float64) - ref.astype(np.float64)))) if ref.size else 0.0
            assert err <= _tol(ref), (key, err)
            worst[field.split("/")[0]] = max(worst.get(field.split("/")[0], 0.0), err)
    # Everything here is bitwise in practice; keep the figure visible in -rA output.
    print("max abs error per field:", worst)
    assert max(worst.values()) == 0.0


def test_arrays_stored_only_as_hashes_match(parity_arrays, reference):
    """Images / image tactile of the samples without stored arrays: sha256 of the C-order bytes."""
    ours = parity_arrays["arrays"]
    checked = 0
    for sample in reference["json"]["samples"]:
        sid = sample["id"]
        for field, meta in sample["arrays"].items():
            key = f"{sid}/{field}"
            assert key in ours, key
            got = np.asarray(ours[key]).copy(order="C")
            assert list(got.shape) == list(meta["shape"]), key
            assert str(got.dtype) == meta["dtype"], (key, got.dtype, meta["dtype"])
            if key not in reference["npz"]:
                assert hashlib.sha256(got.tobytes()).hexdigest() == meta["sha256"], key
                checked += 1
    assert checked >= 20


def test_strings_and_metadata(parity_arrays, reference):
    ours = parity_arrays["arrays"]
    for sample in reference["json"]["samples"]:
        sid = sample["id"]
        assert str(ours[f"{sid}/prompt"]) == sample["prompt"]
        assert str(ours[f"{sid}/domain_name"]) == sample["domain_name"]
        assert int(ours[f"{sid}/action_real_horizon"]) == sample["action_real_horizon"]
        for k, v in sample["tactile_sensor"].items():
            assert str(ours[f"{sid}/tactile_sensor/{k}"]) == v
        for k, v in sample["tactile_type"].items():
            assert str(ours[f"{sid}/tactile_type/{k}"]) == v
        ours_tac = {k.split("/", 2)[2] for k in ours if k.startswith(f"{sid}/tactile_raw/")}
        assert ours_tac == set(sample["tactile_keys_in_returned_order"])


def test_mask_zeroed_after_instruction_change_and_padding(parity_arrays):
    a = parity_arrays["arrays"]
    m = a["s01/action_mask"]  # instruction changes at chunk row 5
    assert m[:5].sum() > 0 and m[5:].sum() == 0
    m4, act4 = a["s04/action_mask"], a["s04/actions_raw"]  # last frame: 1 real row, 7 padded
    np.testing.assert_array_equal(m4, np.repeat(m4[:1], 8, axis=0))
    np.testing.assert_array_equal(act4, np.repeat(act4[:1], 8, axis=0))
    assert a["s00/actions_raw"][0, 44] == a["s00/state_raw"][0, 44] != 0  # gripper slot 28 absolute in mix
