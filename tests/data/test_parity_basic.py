"""Our samples for ftp1_zarr_fixtures/basic against FTP-1's reference samples.

Tolerances: integers, masks and strings exact; floats max|err| <= 1e-5 * max(1, max|ref|), the figures printed.
Float state and actions pass through sin/cos/arctan2 and reductions (rotations, relative poses), whose last
bit depends on the CPU and on numpy's SIMD or libm build: on one machine they are bitwise equal to the
reference, on another one float64 ulp (2.2e-16) away, so no test claims bitwise floats. Lossless images are
exact (cameras are stored at 224x224 so nothing is resized; image tactile is resized by our OpenCV-exact
integer bilinear, which is bitwise equal to cv2.resize here). The float arrays stored only as sha256
(cameras and tactile) come from the stored values through correctly rounded IEEE operations alone
(``x/255*2-1``, then the stored statistics), which every CPU rounds alike, so their hashes hold. State dims the README lists as float-rounding noise (std < 1e-6) are compared through the raw
arrays only.

Lossy images: arrays decoded from a key whose zarr codec is lossy (``ZarrEpisodeReader.is_lossy``: here the
JPEG XL ``camera_ego_rgb``) may differ by one uint8 step (2/255 after ``x/255*2-1``) from the reference,
because libjxl picks SIMD code paths at run time (an AMD CPU without AVX-512 decodes some pixels one step
apart from the machine that made the fixture). They are compared within one step; their sha256 cannot hold
across CPUs, so for those stored only as hashes the shape, dtype and the stored sum are checked (the sum
within the bound one step per value allows).
"""

from __future__ import annotations

import hashlib
import pathlib
import re

import numpy as np
import pytest

from ftp1_jax.data.mixture import read_ftp1_dataset_config
from ftp1_jax.data.zarr_io import ZarrEpisodeReader

STEP = 2.0 / 255.0  # one uint8 step of a camera image after x/255*2-1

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


def _source_key(field: str) -> str | None:
    """The zarr data key a sample field is decoded from, for the fields that come from images."""
    head, _, rest = field.partition("/")
    if head == "image":
        return re.sub(r"_\d+$", "", rest)  # <cam>_<history index>
    if head in ("tactile_raw", "tactile"):
        side, _, group = rest.partition("_tactile_")
        return f"{side}_tactile_data_{group}"
    return None


@pytest.fixture(scope="module")
def lossy(basic_fixture, reference) -> set[str]:
    """The ``sNN/<field>`` keys decoded from a key with a lossy codec in the sample's source zarr."""
    domains = {d.name: d for d in read_ftp1_dataset_config(basic_fixture / "dataset_config.json")}
    readers: dict[pathlib.Path, ZarrEpisodeReader] = {}
    out = set()
    for sample in reference["json"]["samples"]:
        row = sample["row"]
        path = pathlib.Path(domains[row["domain_entry"]].path) / row["zarr_file"]
        reader = readers.setdefault(path, ZarrEpisodeReader(path))
        for field in sample["arrays"]:
            src = _source_key(field)
            if src is not None and reader.is_lossy(src):
                out.add(f"{sample['id']}/{field}")
    return out


def _levels(key: str, x: np.ndarray) -> np.ndarray:
    """The uint8 levels of an array decoded from a lossy image key (int64)."""
    field = key.split("/", 1)[1]
    if field.startswith("image/"):
        levels = np.rint((x.astype(np.float64) + 1.0) * 127.5)
        back = (levels.astype(np.float32) / np.float32(255.0) * np.float32(2.0) - np.float32(1.0)).astype(
            x.dtype
        )
        np.testing.assert_array_equal(back, x, err_msg=f"{key}: not uint8/255*2-1 values")
        return levels.astype(np.int64)
    if field.startswith("tactile_raw/") and x.dtype == np.uint8:
        return x.astype(np.int64)
    raise AssertionError(
        f"{key}: no one-step rule for a {x.dtype} {field.split('/')[0]} array from a lossy key"
    )


def test_lossy_keys_are_found_by_codec(lossy, reference):
    # the fixture's one lossy stream: BimanualDex's JPEG XL ego camera, in every BimanualDex sample
    bimanual = {s["id"] for s in reference["json"]["samples"] if s["domain_name"] == "BimanualDex"}
    assert lossy == {f"{sid}/image/camera_ego_rgb_0" for sid in bimanual} and len(lossy) == 5


def test_every_reference_array_is_reproduced(parity_arrays, reference, lossy):
    ours = parity_arrays["arrays"]
    worst: dict[str, float] = {}
    lossy_steps: dict[str, int] = {}
    for key, ref in reference["npz"].items():
        assert key in ours, f"missing {key}"
        got = ours[key]
        sid, field = key.split("/", 1)
        assert got.shape == ref.shape, (key, got.shape, ref.shape)
        assert got.dtype == ref.dtype, key
        if key in lossy:  # within one uint8 step: lossy decoders are not bit-stable across CPUs
            steps = int(np.max(np.abs(_levels(key, got) - _levels(key, ref))))
            assert steps <= 1, f"{key}: {steps} uint8 steps from the reference (lossy codec: 1 allowed)"
            lossy_steps[key] = steps
            continue
        if field in ("state", "actions"):
            dom = reference["json"]["samples"][int(sid[1:])]["domain_name"]
            keep = [i for i in range(120) if field == "actions" or i not in NOISE_STATE_DIMS.get(dom, [])]
            got, ref = got[..., keep], ref[..., keep]
        if ref.dtype.kind in "biu" or field.startswith(
            ("action_mask", "state_mask", "image_mask", "tactile_function_area")
        ):
            np.testing.assert_array_equal(got, ref, err_msg=key)
        else:
            err = float(np.max(np.abs(got.astype(np.float64) - ref.astype(np.float64)))) if ref.size else 0.0
            assert err <= _tol(ref), (key, err)
            worst[field.split("/")[0]] = max(worst.get(field.split("/")[0], 0.0), err)
    # Within tolerance, not bitwise: the float fields' last bit depends on the CPU (module docstring). Keep the
    # figures visible in -rA output.
    print("max abs error per field:", worst, "; uint8 steps of lossy-decoded arrays:", lossy_steps)
    assert {"state", "state_raw", "actions", "actions_raw"} <= set(worst), sorted(worst)
    assert lossy_steps, "no stored array comes from a lossy key: the one-step rule is untested"


def test_arrays_stored_only_as_hashes_match(parity_arrays, reference, lossy):
    """Arrays of the samples without stored arrays: sha256 of the C-order bytes where the source is lossless;
    shape, dtype and the stored sum (within one step per value) where it is lossy."""
    ours = parity_arrays["arrays"]
    hashed, summed = 0, 0
    for sample in reference["json"]["samples"]:
        sid = sample["id"]
        for field, meta in sample["arrays"].items():
            key = f"{sid}/{field}"
            assert key in ours, key
            got = np.asarray(ours[key]).copy(order="C")
            assert list(got.shape) == list(meta["shape"]), key
            assert str(got.dtype) == meta["dtype"], (key, got.dtype, meta["dtype"])
            if key in reference["npz"]:
                continue
            if key in lossy:
                step = STEP if field.startswith("image/") else 1.0
                _levels(key, got)  # values on the uint8 grid
                diff = abs(float(got.sum(dtype=np.float64)) - float(meta["sum"]))
                assert diff <= got.size * step, (
                    f"{key}: sum off by {diff} (one step per value: {got.size * step})"
                )
                summed += 1
            else:
                assert hashlib.sha256(got.tobytes()).hexdigest() == meta["sha256"], key
                hashed += 1
    assert hashed >= 20 and summed >= 4, (hashed, summed)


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
