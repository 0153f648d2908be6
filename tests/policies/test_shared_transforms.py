"""Training and serving share one transform pipeline: a policy loaded from a training export holds the data
pipeline's own transform objects (equal: built by the same function from the same data settings), and a robot
observation of a recorded frame gives the model exactly the inputs the training step gets for that frame."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from flax import nnx

from ftp1_jax.data import transforms as T
from ftp1_jax.data.config import DataConfig
from ftp1_jax.data.config import DomainConfig
from ftp1_jax.data.generate import write_synthetic_dataset
from ftp1_jax.data.loader import make_train_iterator
from ftp1_jax.data.norm_stats import compute_norm_stats
from ftp1_jax.data.normalize import group_names
from ftp1_jax.data.pipeline import make_sources
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.models.batch import TokenizingIterator
from ftp1_jax.models.batch import make_tokenizer
from ftp1_jax.models.batch import numeric_only
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.loading import create_model
from ftp1_jax.models.observation import batch_observation
from ftp1_jax.policies import transforms as robot_transforms
from ftp1_jax.policies.checkpoint import resolve_checkpoint
from ftp1_jax.policies.policy import create_trained_policy
from ftp1_jax.training.checkpoints import export_params
from ftp1_jax.training.data_iface import BatchLayout

DOMAIN = "Gripper_Train"
SENSORS = ("GelSightMini", "ATI-Mini45", "XelaUSkin")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("shared_transforms")
    # stored cameras 40 x 48 and gel pads 24 x 20: both sides must resize to the training sizes
    write_synthetic_dataset(
        root / DOMAIN / "data.zarr",
        num_episodes=1,
        episode_lengths=[10],
        sensors=SENSORS,
        camera_size=(40, 48),
        tactile_image_size=(24, 20),
    )
    data = DataConfig(
        domains=(DomainConfig(DOMAIN, str(root / DOMAIN)),),
        action_horizon=4,
        image_size=(32, 32),
        tactile_image_size=(16, 16),
        use_domain_condition=True,
        norm_stats_dir=str(root / "stats"),
    )
    compute_norm_stats(data, root / "stats")
    cfg = get_model_config("ftp1_debug").replace(
        image_keys=("camera_main_rgb_0",),
        max_token_len=32,
        tactile_sensors=(
            TactileSensor("GelSightMini", "image", (16, 16, 3)),
            TactileSensor("ATI-Mini45", "state", (6,)),
            TactileSensor("XelaUSkin", "matrix", (4, 4, 3)),
        ),
    )
    source = make_sources(data)[0]
    params = nnx.to_pure_dict(nnx.state(create_model(cfg), nnx.Param))
    assets = {
        "config": {"name": "shared", "model": cfg.to_dict(), "data": data.to_dict()},
        "norm_stats": {DOMAIN: [s.to_json() for s in source.stats]},
    }
    export_params(root / "run" / "export", params, assets, step=1)
    return data, cfg, source, create_trained_policy(root / "run", domain=DOMAIN), root / "run"


def served_observation(source, index: int) -> dict:
    """What a robot in the unified layout sends for frame ``index`` of the recording: its frames as stored."""
    fi, episode, step = source.locate(index)
    reader = source.readers[fi]
    frame = reader.episode_bounds(episode)[0] + step
    raw = source.raw(index)  # the robot's own unified state and the groups' slots, sensors and types
    obs = {
        "images/camera_main_rgb": reader.read_range("camera_main_rgb", frame, frame + 1)[0],
        "state": raw["state"][-1],
        "prompt": str(reader.read_range("sub_task_instruction", frame, frame + 1)[0]),
    }
    for name in group_names(raw):
        side, _, group = name.split("_", 2)
        obs[f"tactile/{name}"] = reader.read_range(f"{side}_tactile_data_{group}", frame, frame + 1)[0]
        obs[f"tactile_area/{name}"] = raw[f"tactile_area/{name}"]
        obs[f"tactile_sensor/{name}"] = raw[f"tactile_sensor/{name}"]
    return obs


def test_the_policy_holds_the_training_pipelines_transforms(setup):
    data, cfg, source, policy, run = setup
    settings = {"image_size": (32, 32), "use_domain_condition": True, "tactile_image_size": (16, 16)}
    assert resolve_checkpoint(run).data == {**settings, "tactile_images_on_device": True}
    robot_in, *shared_in = policy.transforms.inputs
    *shared_out, robot_out = policy.transforms.outputs
    assert isinstance(robot_in, robot_transforms.RobotInputs)
    assert isinstance(robot_out, robot_transforms.RobotOutputs)
    assert tuple(shared_in) == source.transforms.inputs and tuple(shared_out) == source.transforms.outputs
    assert [type(t) for t in shared_in] == [T.FormatPrompt, T.ResizeImages, T.PrepareTactile, T.Normalize]
    fmt, resize, prepare, normalize = shared_in
    assert fmt == T.FormatPrompt(DOMAIN, True) and resize.size == (32, 32)
    assert prepare == T.PrepareTactile((16, 16)) and normalize.images_on_device
    assert policy.camera_size == (32, 32)
    # every setting is read from the training config: host normalisation too, where training used it
    host = dataclasses.replace(data, tactile_images_on_device=False)
    group = robot_transforms.training_transforms(cfg, source.stats, domain=DOMAIN, data=host.to_dict())
    assert group == make_sources(host)[0].transforms and not group.inputs[-1].images_on_device


def test_a_served_frame_gives_the_training_steps_model_inputs(setup):
    data, cfg, source, policy, _ = setup
    layout = BatchLayout(
        num_devices=1, num_local_devices=1, local_batch_size=1, process_index=0, process_count=1, seed=3
    )
    # the trainer's path: the data pipeline's iterator, host tokenisation (train.py), the step's model inputs
    it = TokenizingIterator(make_train_iterator(data, layout), make_tokenizer(cfg), discrete_state=False)
    for _ in range(2):
        batch = next(it)
        index = int(batch["data_index"][0])
        trained = batch_observation(numeric_only(batch), cfg)
        served, unified_state = policy.transform(served_observation(source, index))
        assert jax.tree.structure(served) == jax.tree.structure(trained)
        jax.tree.map(np.testing.assert_array_equal, served, trained)
        assert sorted(served.tactile) == sorted(s.key for s in cfg.tactile_sensors)
        # the outputs invert the pipeline's normalisation: the recorded chunk comes back in raw units
        raw = source.raw(index)
        np.testing.assert_array_equal(unified_state, raw["state"][-1])
        back = policy.robot_actions(np.asarray(batch["actions"][0]), unified_state)
        np.testing.assert_allclose(back, raw["actions"], rtol=1e-5, atol=1e-5)
    assert str(batch["prompt"][0]).startswith(f"[{DOMAIN}] ")
