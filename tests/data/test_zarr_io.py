from __future__ import annotations

import json
import os

import numpy as np
import pytest
import zarr
from numcodecs.compat import ensure_ndarray

from ftp1_jax.data.codecs import BLOSC_DISK
from ftp1_jax.data.codecs import JPEG2K
from ftp1_jax.data.codecs import JPEGXL
from ftp1_jax.data.codecs import get_codec
from ftp1_jax.data.codecs import is_lossy_image_codec
from ftp1_jax.data.codecs import register_image_codecs
from ftp1_jax.data.errors import DataError
from ftp1_jax.data.zarr_io import ZarrEpisodeReader
from ftp1_jax.data.zarr_io import ZarrEpisodeWriter
from ftp1_jax.data.zarr_io import optimal_chunk_steps


def _zarr_python(path):
    register_image_codecs()
    return zarr.open_group(str(path), mode="r", zarr_format=2)


def test_reader_equals_zarr_python_on_fixture(basic_fixture):
    for store in ("GripperSim/lift_block_all.zarr", "BimanualDex/pour_cup.zarr"):
        path = basic_fixture / "data" / store
        r = ZarrEpisodeReader(path)
        g = _zarr_python(path)
        assert sorted(r.keys) == sorted(g["data"].array_keys())
        np.testing.assert_array_equal(r.episode_ends, g["meta/episode_ends"][:])
        for k in r.keys:
            ref = g["data"][k][:]
            got = r.read_range(k, 0, r.num_frames)
            assert got.dtype == ref.dtype, k
            np.testing.assert_array_equal(got, ref, err_msg=k)
    r = ZarrEpisodeReader(basic_fixture / "data" / "BimanualDex" / "pour_cup.zarr")
    assert r.compressor("camera_ego_rgb")["id"] == "imagecodecs_jpegxl"
    assert r.num_episodes == 2 and r.episode_length(1) == 26 and r.episode_bounds(1) == (30, 56)
    g = _zarr_python(r.path)
    np.testing.assert_array_equal(r.read("camera_ego_rgb", 1, [0, 7]), g["data/camera_ego_rgb"][[30, 37]])
    assert str(r.read("sub_task_instruction", 1, 3)) == str(g["data/sub_task_instruction"][33])


def _episode(rng, t, width=100):
    return {
        "camera_main_rgb": rng.integers(0, 256, (t, 24, 32, 3), dtype=np.uint8),
        "right_arm_joints": rng.normal(size=(t, 7)).astype(np.float32),
        "right_hand_joints_idx": np.full((t, 1), 28, dtype=np.int64),
        "right_tactile_sensor_gripper": np.array(["GelSightMini"] * t),
        "sub_task_instruction": np.array([f"task {t}".ljust(width)] * t),
        "lefthand_used": np.ones(t, dtype=bool),
    }


@pytest.mark.parametrize("codec", ["jpegxl", "jpeg2k", "none"])
def test_writer_output_reads_back_with_zarr_python(tmp_path, codec):
    rng = np.random.default_rng(1)
    eps = [_episode(rng, t) for t in (5, 9, 4)]
    path = tmp_path / "x.zarr"
    with ZarrEpisodeWriter(path, image_codec=codec) as w:
        for ep in eps[:2]:
            w.add_episode(ep)
    with ZarrEpisodeWriter(path, image_codec=codec) as w:  # appends, rewriting the partial chunk
        w.add_episode(eps[2])
    g = _zarr_python(path)
    np.testing.assert_array_equal(g["meta/episode_ends"][:], [5, 14, 18])
    meta = json.loads((path / "data" / "right_arm_joints" / ".zarray").read_text())
    assert meta["compressor"] == {"id": "blosc", "cname": "zstd", "clevel": 5, "shuffle": 2, "blocksize": 0}
    assert meta["chunks"] == [5, 7] and meta["dimension_separator"] == "." and meta["dtype"] == "<f4"
    cam_meta = json.loads((path / "data" / "camera_main_rgb" / ".zarray").read_text())
    assert (
        cam_meta["compressor"]["id"]
        == {"jpegxl": "imagecodecs_jpegxl", "jpeg2k": "imagecodecs_jpeg2k", "none": "blosc"}[codec]
    )
    for k in eps[0]:
        whole = np.concatenate([e[k] for e in eps])
        if k == "camera_main_rgb" and codec != "none":
            diff = np.abs(g["data"][k][:].astype(int) - whole.astype(int))
            assert diff.mean() < 12 and g["data"][k].shape == whole.shape  # lossy codecs
            continue
        np.testing.assert_array_equal(g["data"][k][:], whole, err_msg=k)
    r = ZarrEpisodeReader(path)
    np.testing.assert_array_equal(r.read("right_arm_joints", 2, slice(None)), eps[2]["right_arm_joints"])
    np.testing.assert_array_equal(r.read("camera_main_rgb", 1, [3]), g["data/camera_main_rgb"][[8]])


def test_optimal_chunks_follow_ftp1_rule():
    assert optimal_chunk_steps((224, 224, 3), np.uint8, 100) == 14
    assert optimal_chunk_steps((6,), np.float32, 40) == 40


def test_writer_refuses_bad_episodes(tmp_path):
    rng = np.random.default_rng(0)
    w = ZarrEpisodeWriter(tmp_path / "w.zarr", image_codec="none")
    w.add_episode(_episode(rng, 4, width=20))
    with pytest.raises(DataError, match=r"fixed width 20.*key=sub_task_instruction, episode=1, step=0"):
        w.add_episode(_episode(rng, 3, width=30))
    bad = _episode(rng, 3, width=20)
    bad["right_arm_joints"] = bad["right_arm_joints"][:2]
    with pytest.raises(DataError, match="one length T"):
        w.add_episode(bad)
    bad = _episode(rng, 3, width=20)
    del bad["lefthand_used"]
    with pytest.raises(DataError, match=r"missing \['lefthand_used'\]"):
        w.add_episode(bad)
    bad = _episode(rng, 3, width=20)
    bad["camera_main_rgb"] = bad["camera_main_rgb"][:, :10]
    with pytest.raises(DataError, match="per-frame shape"):
        w.add_episode(bad)
    with pytest.raises(DataError, match="string arrays are only allowed"):
        ZarrEpisodeWriter(tmp_path / "s.zarr").add_episode({"foo": np.array(["a", "b"])})


def test_reader_errors_name_file_key_and_frames(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "r.zarr"
    with ZarrEpisodeWriter(path, image_codec="none", chunk_steps=3) as w:
        w.add_episode(_episode(rng, 7))
    chunk = path / "data" / "right_arm_joints" / "1.0"
    chunk.write_bytes(b"garbage")
    r = ZarrEpisodeReader(path)
    with pytest.raises(DataError, match=r"undecodable chunk \(blosc\).*right_arm_joints/1\.0, frames 3\.\.5"):
        r.read("right_arm_joints", 0, 4)
    np.testing.assert_array_equal(
        r.read("right_arm_joints", 0, [0, 6]).shape, (2, 7)
    )  # other chunks still fine
    os.remove(chunk)
    with pytest.raises(DataError, match="missing chunk file"):
        ZarrEpisodeReader(path).read("right_arm_joints", 0, 4)
    with pytest.raises(DataError, match=r"step outside \[0, 7\).*key=lefthand_used, episode=0, step=9"):
        r.read("lefthand_used", 0, 9)
    with pytest.raises(DataError, match=r"missing key.*key=nope"):
        r.read("nope", 0, 0)
    meta = json.loads((path / "data" / "lefthand_used" / ".zarray").read_text())
    meta["shape"] = [6]
    (path / "data" / "lefthand_used" / ".zarray").write_text(json.dumps(meta))
    with pytest.raises(DataError, match=r"length 6 != episode_ends\[-1\] = 7.*key=lefthand_used"):
        ZarrEpisodeReader(path)
    with pytest.raises(DataError, match=r"no \.zgroup"):
        ZarrEpisodeReader(tmp_path)


@pytest.mark.parametrize(
    "config",
    [
        JPEGXL,
        {"id": "imagecodecs_jpegxl"},
        {"id": "imagecodecs_jpegxl", "lossless": True, "distance": 0.3},
        JPEG2K,
        {"id": "imagecodecs_jpeg2k"},
        {"id": "imagecodecs_jpeg2k", "reversible": False},
        {"id": "imagecodecs_jpeg2k", "level": 50, "reversible": True},
        {"id": "imagecodecs_jpeg", "level": 95},
        BLOSC_DISK,
    ],
    ids=str,
)
def test_is_lossy_image_codec_matches_a_round_trip(config):
    """The flag that the parity tests use to allow one uint8 step is what the codec really does."""
    rng = np.random.default_rng(3)
    y, x = np.mgrid[:48, :64]
    img = np.stack([(3 * x + y) % 256, (4 * y) % 256, (x * y) % 256], -1) // 2
    img = (img + rng.integers(0, 40, img.shape)).astype(np.uint8)
    codec = get_codec(config)
    back = ensure_ndarray(codec.decode(codec.encode(img))).view(np.uint8).reshape(img.shape)
    assert is_lossy_image_codec(config) == (not np.array_equal(back, img)), config


def test_reader_flags_the_lossy_keys_of_the_fixture(basic_fixture):
    r = ZarrEpisodeReader(basic_fixture / "data" / "BimanualDex" / "pour_cup.zarr")
    assert [k for k in r.keys if r.is_lossy(k)] == ["camera_ego_rgb"]
    g = ZarrEpisodeReader(basic_fixture / "data" / "GripperSim" / "lift_block_all.zarr")
    assert not any(g.is_lossy(k) for k in g.keys)
    assert not is_lossy_image_codec(None)
