"""PolicyInputSpec and validate_observation: what passes, what fails and what the errors say."""

from __future__ import annotations

import numpy as np
import pytest

from ftp1_jax.policies.base import ArraySpec
from ftp1_jax.policies.base import InputValidationError
from ftp1_jax.policies.base import PolicyInputSpec
from ftp1_jax.policies.base import StringSpec
from ftp1_jax.policies.base import validate_observation


@pytest.fixture
def spec(policy) -> PolicyInputSpec:
    return policy.input_spec


def problems(obs: dict, spec: PolicyInputSpec) -> dict[str, str]:
    with pytest.raises(InputValidationError) as info:
        validate_observation(obs, spec)
    return {p.key: p.message for p in info.value.problems}


def test_valid_observations_pass_with_free_image_dims_nested_or_flat(spec, obs_factory) -> None:
    for h, w in [(24, 32), (224, 224), (1, 640)]:
        assert validate_observation(obs_factory(0, h, w), spec) is None
    obs = obs_factory(1)
    flat = {
        "images/camera_main_rgb": obs["images"]["camera_main_rgb"],
        **{k: obs[k] for k in ("state", "prompt")},
    }
    flat["tactile/right_gripper"] = obs["tactile"]["right_gripper"]
    assert validate_observation(flat, spec) is None
    obs["images"]["right_wrist_camera_rgb"] = np.zeros((8, 8, 3), np.uint8)  # optional key
    assert validate_observation(obs, spec) is None


def test_wrong_shape_dtype_missing_unknown_keys_are_all_reported(spec, obs_factory) -> None:
    obs = obs_factory(0)
    obs["state"] = obs["state"][:119].astype(np.float64)
    obs["images"]["camera_main_rgb"] = np.zeros((8, 8, 4), np.uint8)
    del obs["prompt"]
    obs["extra"] = np.zeros(1)
    found = problems(obs, spec)
    assert set(found) == {"state", "images/camera_main_rgb", "prompt", "extra"}
    assert "expected shape (120,), found (119,)" in found["state"]
    assert "expected dtype float32, found float64" in found["state"]
    assert "expected shape (*, *, 3), found (8, 8, 4)" in found["images/camera_main_rgb"]
    assert found["prompt"].startswith("missing")
    assert found["extra"].startswith("unexpected key")


def test_unknown_sensor_names_the_sensor_and_the_known_ones(spec, obs_factory) -> None:
    found = problems(obs_factory(0, sensor="Xela"), spec)
    assert found == {
        "tactile/right_gripper/sensor": "unknown sensor 'Xela'; known: ['DIGIT', 'GelSightMini']"
    }
    obs = obs_factory(0)
    obs["tactile"]["right_gripper"]["sensor"] = np.array(["DIGIT", "Paxini"])  # per-time-step names
    assert "unknown sensor 'Paxini'" in problems(obs, spec)["tactile/right_gripper/sensor"]
    obs["tactile"]["right_gripper"]["sensor"] = np.array(["DIGIT", "DIGIT"])
    assert validate_observation(obs, spec) is None


def test_non_arrays_and_structural_errors(spec, obs_factory) -> None:
    obs = obs_factory(0)
    obs["state"] = obs["state"].tolist()
    assert "found list" in problems(obs, spec)["state"]
    with pytest.raises(InputValidationError, match="expected the observation to be a dict, found list"):
        validate_observation([1, 2], spec)
    obs = obs_factory(0)
    obs["images/camera_main_rgb"] = obs["images"]["camera_main_rgb"]
    assert "given twice" in problems(obs, spec)["images/camera_main_rgb"]
    obs = obs_factory(0)
    obs[3] = np.zeros(1)
    assert problems(obs, spec)["3"] == "expected a str key, found int"


def test_allow_extra_and_scalar_specs() -> None:
    spec = PolicyInputSpec({"t": ArraySpec((), ("int64",))}, allow_extra=True)
    assert validate_observation({"t": np.int64(3), "anything": "goes"}, spec) is None
    assert "expected shape ()" in problems({"t": np.zeros(1, np.int64)}, spec)["t"]


def test_spec_round_trips_through_dict_and_rejects_bad_definitions(spec) -> None:
    assert PolicyInputSpec.from_dict(spec.to_dict()) == spec
    with pytest.raises(ValueError, match="not a numpy dtype name"):
        ArraySpec((3,), ("floaty",))
    with pytest.raises(ValueError, match="cannot cross the wire"):
        ArraySpec((3,), ("complex64",))
    with pytest.raises(ValueError, match="non-negative ints or None"):
        ArraySpec((-1,), ("float32",))
    with pytest.raises(ValueError, match="is a prefix of key"):
        PolicyInputSpec({"a": StringSpec(), "a/b": StringSpec()})
    with pytest.raises(ValueError, match="found str"):
        StringSpec("GelSightMini")
    with pytest.raises(TypeError):
        spec.fields["state"] = StringSpec()  # read-only mapping


def test_base_policy_protocol_is_structural(policy) -> None:
    from ftp1_jax.policies.base import BasePolicy
    from ftp1_jax.serving.action_chunk_broker import ActionChunkBroker
    from ftp1_jax.serving.builtin_policies import EchoPolicy
    from ftp1_jax.serving.builtin_policies import RandomPolicy

    for p in (policy, EchoPolicy(), RandomPolicy(), ActionChunkBroker(EchoPolicy(), 4)):
        assert isinstance(p, BasePolicy), type(p).__name__

    class NoSpec:
        metadata: dict = {}  # noqa: RUF012

        def infer(self, obs: dict) -> dict:
            return obs

    assert not isinstance(NoSpec(), BasePolicy)
