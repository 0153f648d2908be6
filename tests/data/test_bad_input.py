"""Bad input gives a DataError naming dataset/file, key, episode and step; never a silent zero."""

from __future__ import annotations

import numpy as np
import pytest

from ftp1_jax.data.errors import DataError
from ftp1_jax.data.generate import synthetic_episode
from ftp1_jax.data.sample import SampleSpec
from ftp1_jax.data.sample import read_example
from ftp1_jax.data.zarr_io import ZarrEpisodeReader
from ftp1_jax.data.zarr_io import ZarrEpisodeWriter

SPEC = SampleSpec(action_horizon=8)


def _store(tmp_path, mutate, name="bad.zarr", length=12):
    ep = synthetic_episode(
        np.random.default_rng(0),
        length,
        sensors=[{"sensor": "ATI-Mini45", "group": "ft", "areas": [15]}],
        camera_size=(16, 16),
    )
    mutate(ep)
    path = tmp_path / name
    with ZarrEpisodeWriter(path, image_codec="none") as w:
        w.add_episode(ep)
    return ZarrEpisodeReader(path)


def test_nan_names_key_episode_step(tmp_path):
    def mutate(ep):
        ep["right_arm_joints"][9, 2] = np.nan

    r = _store(tmp_path, mutate)
    read_example(r, 0, 0, SPEC)  # rows 0..7 are clean
    with pytest.raises(
        DataError,
        match=r"non-finite values: dataset=D, file=.*bad\.zarr, key=right_arm_joints, episode=0, step=9",
    ):
        read_example(r, 0, 5, SPEC, dataset="D")


def test_unknown_sensor_and_wrong_shape(tmp_path, caplog):
    """strict_sensors=True: an unregistered sensor, or one registered with another per-area shape, is an error;
    by default both load as the data defines them, with one warning per (dataset, sensor)."""
    from ftp1_jax.data.sample import reset_sensor_warnings

    strict = SampleSpec(action_horizon=8, strict_sensors=True)
    r = _store(
        tmp_path, lambda ep: ep.__setitem__("right_tactile_sensor_ft", np.array(["Mystery"] * 12)), "u.zarr"
    )
    with pytest.raises(
        DataError,
        match=r"unknown tactile sensor 'Mystery'.*configs/sensors/Mystery\.json.*key=right_tactile_data_ft",
    ):
        read_example(r, 0, 3, strict)
    reset_sensor_warnings()
    with caplog.at_level("WARNING", logger="ftp1_jax.data"):
        assert read_example(r, 0, 3, SPEC, dataset="D")["tactile_sensor/right_tactile_ft"] == "Mystery"
        read_example(r, 0, 4, SPEC, dataset="D")
    assert [rec.getMessage().split(";")[0].split(" (")[0] for rec in caplog.records] == [
        "unknown tactile sensor 'Mystery'"
    ]
    assert "tokenizer key Mystery_state_6" in caplog.records[0].getMessage()

    def wrong(ep):
        ep["right_tactile_data_ft"] = np.zeros((12, 1, 5), dtype=np.float32)

    r = _store(tmp_path, wrong, "s.zarr")
    with pytest.raises(
        DataError,
        match=r"registered as type 'state' with per-area shape \(6,\), found type 'state' with per-area shape \(5,\)",
    ):
        read_example(r, 0, 0, strict)
    assert read_example(r, 0, 0, SPEC)["tactile/right_tactile_ft"].shape == (1, 1, 5)


def test_missing_keys(tmp_path):
    r = _store(tmp_path, lambda ep: ep.pop("right_tactile_area_ft"), "a.zarr")
    with pytest.raises(DataError, match=r"has data but no area key.*key=right_tactile_area_ft"):
        read_example(r, 0, 0, SPEC)
    r = _store(tmp_path, lambda ep: ep.pop("right_hand_joints_idx"), "b.zarr")
    with pytest.raises(DataError, match=r"right_hand_joints_idx is missing"):
        read_example(r, 0, 0, SPEC)
    r = _store(tmp_path, lambda ep: ep.pop("camera_main_rgb"), "c.zarr")
    with pytest.raises(DataError, match="no camera key"):
        read_example(r, 0, 0, SPEC)


def test_bad_hand_slots_and_arm_width(tmp_path):
    r = _store(tmp_path, lambda ep: ep.__setitem__("right_hand_joints_idx", np.full((12, 1), 40)), "h.zarr")
    with pytest.raises(DataError, match=r"hand slots must be distinct values in 0..31, found \[40\].*step=2"):
        read_example(r, 0, 2, SPEC)
    r = _store(
        tmp_path, lambda ep: ep.__setitem__("right_arm_joints", np.zeros((12, 8), np.float32)), "j.zarr"
    )
    with pytest.raises(DataError, match=r"\(T, J<=7\)"):
        read_example(r, 0, 0, SPEC)


def test_short_episode_pads_and_glitch_rule(tmp_path):
    def glitch(ep):
        ep["right_arm_joints"][3] = 500.0  # |v| > 100: replaced by the nearest clean frame (FTP-1 rule)

    r = _store(tmp_path, glitch, "g.zarr", length=5)
    s = read_example(r, 0, 1, SPEC)  # horizon 8 > 4 remaining frames
    assert s["action_real_horizon"] == 4
    np.testing.assert_array_equal(s["actions"][4:], np.repeat(s["actions"][3:4], 4, axis=0))
    np.testing.assert_array_equal(
        s["actions"][2, 9:16], s["actions"][1, 9:16]
    )  # frame 3 -> nearest clean frame 2 (tie: earlier)
