"""A fixture folder in the form of ftp1_zarr_fixtures/* built from our generator: more domains, other image
sizes, grey tactile images, episodes shorter than the horizon, and a history setting."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ftp1_jax.data.config import DataConfig
from ftp1_jax.data.generate import write_synthetic_dataset
from ftp1_jax.data.norm_stats import compute_norm_stats
from ftp1_jax.data.normalize import load_domain_stats
from ftp1_jax.tools import parity_data

CLI = [
    "ftp1",
    "--repo_id=mine",
    "--assets_base_dir=assets",
    "--model.action_horizon=8",
    "--action_joint_rep=mix",
    "--proprioception_pose_rep=relative",
    "--action_pose_rep=relative",
    "--proprioception_joint_rep=abs",
]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("fixture_like")
    write_synthetic_dataset(
        root / "data" / "Small" / "a.zarr",
        num_episodes=2,
        episode_lengths=[3, 5],
        seed=1,
        cameras=("camera_main_rgb",),
        camera_size=(48, 64),
        arms=("right", "left"),
        hand="dex",
        sensors=[{"sensor": "DIGIT", "group": "tip", "areas": [0, 1], "gray": True}],
        tactile_image_size=(20, 16),
    )
    for i, name in enumerate(("x.zarr", "y.zarr")):
        write_synthetic_dataset(
            root / "data" / "Two" / name,
            num_episodes=2,
            episode_lengths=[12, 9],
            seed=10 + i,
            cameras=("camera_ego_rgb", "left_wrist_camera_rgb"),
            camera_size=(32, 32),
            arms=("left",),
            ego_pose=True,
            supplementary=3,
            sensors=["ATI-Mini45"],
            image_codec="jpeg2k",
        )
    ds = {"datasets": [{"name": "Small", "path": "data/Small"}, {"name": "Two", "path": "data/Two"}]}
    (root / "dataset_config.json").write_text(json.dumps(ds))
    cfg = DataConfig(dataset_config=str(root / "dataset_config.json"), action_horizon=8)
    compute_norm_stats(cfg, root / "assets" / "ftp1" / "mine")
    requests = [
        {"domain_entry": "Small", "zarr_file": "a.zarr", "episode": 0, "step": 1},
        {"domain_entry": "Two", "zarr_file": "y.zarr", "episode": 1, "step": 4},
    ]
    (root / "fixture_config.json").write_text(json.dumps({"ftp1_cli_args": CLI, "samples": requests}))
    return root


def test_parity_tool_on_another_fixture(folder, tmp_path):
    out = parity_data.run(folder, tmp_path / "pred.npz")
    assert out["s00/actions_raw"].shape == (8, 120) and int(out["s00/action_real_horizon"]) == 2
    np.testing.assert_array_equal(
        out["s00/action_mask"][2:], np.repeat(out["s00/action_mask"][1:2], 6, axis=0)
    )
    assert out["s00/image/camera_main_rgb_0"].shape == (224, 224, 3)  # 48x64 camera resized
    assert out["s00/tactile_raw/left_tactile_tip"].shape == (1, 2, 224, 224, 3)  # grey 20x16 -> 224x224x3
    np.testing.assert_array_equal(out["s00/tactile_function_area/left_tactile_tip"], [24, 25])
    assert out["s00/tactile/left_tactile_tip"].dtype == np.float32
    # second domain: ego camera (head slots moving), left arm only, 3 supplementary joints
    m = out["s01/action_mask"]
    assert (
        m[0, 96:105].sum() == 9
        and m[0, 105:108].sum() == 3
        and m[0, 108:].sum() == 0
        and m[0, :48].sum() == 0
    )
    stats = load_domain_stats(folder / "assets" / "ftp1" / "mine", "Two")[0]
    raw = out["s01/actions_raw"]
    want = np.clip((raw - stats.params["actions"]["mean"]) / stats.params["actions"]["std"], -10, 10)
    np.testing.assert_allclose(out["s01/actions"], want, atol=1e-5)
    assert str(out["s01/prompt"]).endswith(".")


def test_history_frames(folder):
    from ftp1_jax.data.sample import SampleSpec
    from ftp1_jax.data.sample import read_example
    from ftp1_jax.data.zarr_io import ZarrEpisodeReader

    r = ZarrEpisodeReader(folder / "data" / "Two" / "x.zarr")
    spec = SampleSpec(action_horizon=4, state_history=(2,), image_history=(1,), tactile_history=(3,))
    s = read_example(r, 0, 1, spec)
    tip = "tactile/left_tactile_atimini45"
    assert s["state"].shape == (2, 120) and s[tip].shape == (2, 1, 6)
    assert {k for k in s if k.startswith("images/")} == {
        "images/camera_ego_rgb_0",
        "images/camera_ego_rgb_1",
        "images/left_wrist_camera_rgb_0",
        "images/left_wrist_camera_rgb_1",
    }
    now = read_example(r, 0, 1, SampleSpec(action_horizon=4))
    np.testing.assert_allclose(s["state"][-1], now["state"][0])
    np.testing.assert_array_equal(s["images/camera_ego_rgb_1"], now["images/camera_ego_rgb_0"])
    first = read_example(r, 0, 0, SampleSpec(action_horizon=4))  # history clipped to the episode start
    np.testing.assert_array_equal(s[tip][0], first[tip][0])


def test_cli_parsing():
    cli = parity_data.parse_ftp1_cli(
        ["ftp1", "--data.norm-type=quantile", "--no-use_domain_condition", "--model.action_horizon=4"]
    )
    assert (
        cli["_config"] == "ftp1" and cli["norm_type"] == "quantile" and cli["use_domain_condition"] is False
    )
    assert parity_data._spec_from(cli).action_horizon == 4
