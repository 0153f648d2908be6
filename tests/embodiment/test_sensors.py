from __future__ import annotations

import json

import numpy as np
import pytest

from ftp1_jax.embodiment import sensors
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.embodiment.schema import sensor_of

PAPER_SENSORS = {
    "GelSightMini",
    "GelSightWedge",
    "GelSightSvelte",
    "GelSightFinray",
    "DIGIT",
    "DenseTact2",
    "3DViTac",
    "XelaUSkin",
    "AetherGloveV1",
    "ATI-Mini45",
    "InspireTorque",
    "InspireHand",
    "BinaryContact",
    "ATI-Axia80",
    "FrankaFT",
    "OptoForce",
    "PaxiniGen3",
    "OpenTouchGlove",
    "UnitreeG1Pressure",
    "DexUMIFSR",
    "SharpaWave",
}


def test_registry_holds_the_21_sensors_with_ftp1_keys():
    assert len(PAPER_SENSORS) == 21 and set(sensors.list_sensors()) >= PAPER_SENSORS
    names = sorted(PAPER_SENSORS)
    assert sensors.get_sensor("GelSightMini").key == "GelSightMini_image_224_224_3"
    assert sensors.get_sensor("XelaUSkin").key == "XelaUSkin_matrix_4_4_3"
    assert sensors.get_sensor("ATI-Mini45").key == "ATI-Mini45_state_6"
    assert sensors.get_sensor("3DViTac").key == "3DViTac_matrix_12_32"
    assert sensors.get_sensor("InspireTorque").key == "InspireTorque_state_1"
    assert sensors.get_sensor("BinaryContact").key == "BinaryContact_binary_1"
    assert {sensors.get_sensor(n).type for n in names} == {"image", "matrix", "state", "binary"}


def test_unknown_sensor_error_says_how_to_add_it():
    with pytest.raises(KeyError, match=r"configs/sensors/NoSuch\.json"):
        sensors.get_sensor("NoSuch")


def test_register_and_extend_by_folder(tmp_path, monkeypatch):
    (tmp_path / "mine.json").write_text(
        json.dumps([{"sensor": "TestOnlyTaxel", "type": "matrix", "shape": [4, 4, 3], "areas": [0, 1]}])
    )
    monkeypatch.setenv("FTP1_SENSOR_CONFIG_DIRS", str(tmp_path))
    sensors.reload_registry()
    try:
        spec = sensors.get_sensor("TestOnlyTaxel")
        assert spec.shape == (4, 4, 3) and spec.areas == (0, 1)
        assert sensors.has_sensor("GelSightMini")  # the repository folder is still loaded
        sensors.register_sensor("RunTime", "state", (3,), (15,))
        assert sensors.get_sensor("RunTime").key == "RunTime_state_3"
        with pytest.raises(ValueError, match="already registered"):
            sensors.register_sensor("RunTime", "state", (4,))
    finally:
        monkeypatch.delenv("FTP1_SENSOR_CONFIG_DIRS")
        sensors.reload_registry()
    assert not sensors.has_sensor("RunTime")


def test_bad_specs_are_rejected():
    with pytest.raises(ValueError, match="type must be one of"):
        sensors.RegisteredSensor("X", "video", (3,))
    with pytest.raises(ValueError, match=r"\(224, 224, 3\)"):
        sensors.RegisteredSensor("X", "image", (48, 48, 3))
    with pytest.raises(ValueError, match=r"areas must be in 0\.\.23"):
        sensors.RegisteredSensor("X", "state", (6,), (30,))
    with pytest.raises(ValueError, match="unknown fields"):
        sensors.RegisteredSensor.from_dict({"sensor": "X", "type": "state", "shape": [1], "name": "X"})


def test_registry_entries_match_the_data_they_describe():
    """An image sensor's height and width are the loader's (data.tactile_image_size); type, channels and every
    other sensor's shape must agree."""
    gel = sensors.get_sensor("SimGelSight")
    assert gel.matches(TactileSensor("SimGelSight", "image", (32, 32, 3)))
    assert gel.matches(TactileSensor("SimGelSight", "image", (224, 224, 3)))
    assert not gel.matches(TactileSensor("SimGelSight", "image", (32, 32, 4)))
    assert not gel.matches(TactileSensor("SimGelSight", "matrix", (32, 32, 3)))
    assert not gel.matches(TactileSensor("GelSightMini", "image", (224, 224, 3)))
    pax = sensors.get_sensor("PaxiniGen3")
    assert pax.matches(TactileSensor("PaxiniGen3", "matrix", (10, 10, 3)))
    assert not pax.matches(TactileSensor("PaxiniGen3", "matrix", (3, 3, 3)))


def test_json_fields_are_spelled_as_the_sensor_type():
    entry = sensors.RegisteredSensor.from_dict({"sensor": "X", "type": "state", "shape": [6], "areas": [15]})
    assert (entry.sensor, entry.type, entry.shape, entry.areas) == ("X", "state", (6,), (15,))
    assert sensors.RegisteredSensor.from_dict(entry.to_dict()) == entry
    with pytest.raises(ValueError, match=r"unknown fields \['name', 'per_area_shape'\]"):
        sensors.RegisteredSensor.from_dict({"name": "X", "type": "state", "per_area_shape": [6]})


def test_sensor_of_reads_a_flat_example():
    ex = {
        "tactile/g": np.zeros((1, 2, 4, 4, 3), np.float32),
        "tactile_sensor/g": np.str_("XelaUSkin"),
        "tactile_type/g": "matrix",
    }
    assert sensor_of(ex, "g") == TactileSensor("XelaUSkin", "matrix", (4, 4, 3))
    assert sensor_of({**ex, "tactile/g": ex["tactile/g"][0]}, "g", lead=1).key == "XelaUSkin_matrix_4_4_3"
    with pytest.raises(
        KeyError, match=r"tactile group 'h' lacks \['tactile/h', 'tactile_sensor/h', 'tactile_type/h'\]"
    ):
        sensor_of(ex, "h")
    with pytest.raises(
        ValueError, match=r"'tactile/g': expected 2 leading axes then the per-area shape, found shape \(2,\)"
    ):
        sensor_of({**ex, "tactile/g": np.zeros(2)}, "g")
