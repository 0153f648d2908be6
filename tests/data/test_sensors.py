from __future__ import annotations

import json

import pytest

from ftp1_jax.data import sensors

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
        json.dumps(
            [{"name": "TestOnlyTaxel", "type": "matrix", "per_area_shape": [4, 4, 3], "areas": [0, 1]}]
        )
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
        sensors.RegisteredSensor.from_dict({"name": "X", "type": "state", "per_area_shape": [1], "shape": 2})
