"""The tactile schema: one sensor type everywhere, the group spec, and the one parser of FTP-1's tactile JSON."""

from __future__ import annotations

import json

import pytest

from ftp1_jax.embodiment import schema
from ftp1_jax.embodiment import sensors as registry
from ftp1_jax.embodiment.schema import TactileGroupSpec
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.ftp1_parts import bank_config
from ftp1_jax.policies import robots


def test_sensor_key_round_trip_and_validation():
    s = TactileSensor("XelaUSkin", "matrix", [4, 4, 3])
    assert s.shape == (4, 4, 3) and s.key == "XelaUSkin_matrix_4_4_3"
    assert TactileSensor.from_key(s.key, (4, 4, 3)) == s
    assert TactileSensor.from_key("ATI-Mini45_state_6", (6,)) == TactileSensor("ATI-Mini45", "state", (6,))
    assert TactileSensor.from_dict(s.to_dict()) == s
    with pytest.raises(ValueError, match="type must be one of"):
        TactileSensor("X", "video", (3,))
    with pytest.raises(ValueError, match="non-empty and positive"):
        TactileSensor("X", "state", ())
    with pytest.raises(ValueError, match="without '/'"):
        TactileSensor("a/b", "state", (1,))
    with pytest.raises(ValueError, match="expected <sensor>_<type>_<per-area shape 6>"):
        TactileSensor.from_key("X_state_7", (6,))
    with pytest.raises(ValueError, match=r"missing \['shape'\]"):
        TactileSensor.from_dict({"sensor": "X", "type": "state"})


def test_one_sensor_type_in_the_registry_the_model_config_and_the_bank():
    gel = registry.get_sensor("GelSightMini")
    assert (
        isinstance(gel, TactileSensor) and gel.key == "GelSightMini_image_224_224_3" and gel.areas == (0, 1)
    )
    cfg = get_model_config("ftp1_debug")
    assert cfg.tactile_sensors and all(type(s) is TactileSensor for s in cfg.tactile_sensors)
    assert bank_config(cfg).specs == schema.unique_sensors(cfg.tactile_sensors)
    assert schema.unique_sensors(
        [("A", "state", (2,)), TactileSensor("A", "state", (2,)), ("B", "binary", [1])]
    ) == (
        TactileSensor("A", "state", (2,)),
        TactileSensor("B", "binary", (1,)),
    )


def test_parse_tactile_input_config_keeps_ftp1_slots(shared_reference):
    """FTP-1 writes left-hand function_areas already + 24 (FTP1_CHECKPOINT_FORMAT.md section 5)."""
    path = shared_reference / "ftp1_fixtures" / "tiny_c" / "checkpoint" / "tactile_input_config_file.json"
    groups = schema.parse_tactile_input_config(json.loads(path.read_text()), str(path))
    dex = groups["TinyBimanualDex_Train"]
    left = dex["left_tactile_fingertips"]
    assert left.areas == (24, 25, 26) and left.side == "left" and left.frames == 1 and not left.required
    assert dex["left_tactile_palm"].areas == (29,)
    assert all(g.side == "right" and max(g.areas) < 24 for n, g in dex.items() if n.startswith("right"))
    bad = {
        "D": {"right_tactile_x": {"shape": [1, 2, 6], "function_areas": [0], "sensor": "S", "type": "state"}}
    }
    with pytest.raises(ValueError, match=r"x.json: D/right_tactile_x: 1 function_areas for N=2 areas"):
        schema.parse_tactile_input_config(bad, "x.json")
    bad["D"]["right_tactile_x"]["function_areas"] = [0, 48]
    with pytest.raises(ValueError, match=r"expected areas in 0\.\.47, found \[0, 48\]"):
        schema.parse_tactile_input_config(bad, "x.json")
    with pytest.raises(ValueError, match=r"missing fields \['type'\]"):
        schema.parse_tactile_input_config(
            {"D": {"g": {"shape": [1, 1, 1], "function_areas": [0], "sensor": "S"}}}
        )


def test_match_sensor_picks_by_name_type_then_shape():
    encoders = (
        TactileSensor("Gel", "image", (224, 224, 3)),
        TactileSensor("Gel", "image", (32, 32, 3)),
        TactileSensor("FT", "state", (6,)),
    )
    assert schema.match_sensor(encoders, "FT") == encoders[2]
    assert schema.match_sensor(encoders, "Gel", "image", (32, 32, 3)) == encoders[1]
    with pytest.raises(ValueError, match="matches several encoders"):
        schema.match_sensor(encoders, "Gel", "image", (64, 64, 3), where="here")
    with pytest.raises(
        ValueError, match=r"here: the model has no tactile encoder for sensor 'FT' of type 'matrix'"
    ):
        schema.match_sensor(encoders, "FT", "matrix", where="here")


def test_robot_groups_take_type_and_shape_from_the_registry():
    sim = robots.get_robot_layout("sim")
    gel = next(g for g in sim.tactile if g.name == "right_tactile_gelsight")
    reg = registry.get_sensor("SimGelSight")
    assert gel == TactileGroupSpec(
        "right_tactile_gelsight", TactileSensor(reg.sensor, reg.type, reg.shape), (0, 1)
    )
    assert gel.sensor.type == "image" and not gel.required
    own = robots.tactile_group_from_dict(
        {"name": "left_pad", "sensor": "NotRegistered", "type": "state", "shape": [3], "areas": [24]}
    )
    assert own.sensor == TactileSensor("NotRegistered", "state", (3,)) and own.required and own.side == "left"
    with pytest.raises(
        ValueError, match="'NotRegistered' is not in the sensor registry; give its type and shape"
    ):
        robots.tactile_group_from_dict({"name": "g", "sensor": "NotRegistered", "areas": [0]})
    with pytest.raises(ValueError, match=r"unknown fields \['slots'\]"):
        robots.tactile_group_from_dict({"name": "g", "sensor": "SimWristFT", "areas": [15], "slots": [1]})
