"""The openpi importer: completeness rule, error messages, both checkpoint styles, round trips."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from ftp1_jax.conversion import openpi as openpi_conv
from ftp1_jax.conversion.tree_map import ConversionError
from ftp1_jax.models.config import ModelConfig
from ftp1_jax.models.loading import model_from_params
from ftp1_jax.models.loading import param_shapes
from ftp1_jax.models.loading import random_params
from ftp1_jax.shared import params_io
from ftp1_jax.tools.parity_openpi import model_config_from_fixture

# An odd geometry: experts of different widths, 28 px images (4 patches of 14), horizon 5, 2 cameras.
ODD = ModelConfig(
    variant="pi05",
    vlm_variant=dict(width=48, depth=2, mlp_dim=80, num_heads=4, num_kv_heads=2, head_dim=8),
    action_expert_variant=dict(width=24, depth=2, mlp_dim=40, num_heads=4, num_kv_heads=2, head_dim=8),
    siglip_variant=dict(width=16, depth=1, mlp_dim=32, num_heads=2, patch_size=14),
    image_size=28,
    image_keys=("base_0_rgb", "left_wrist_0_rgb"),
    action_dim=6,
    action_horizon=5,
    max_token_len=7,
    vocab_size=97,
    dtype="float32",
)


@pytest.fixture(scope="module")
def fixture_params(shared_reference):
    fixture = shared_reference / "openpi_fixtures" / "pi05_tiny"
    import json

    cfg = model_config_from_fixture(json.loads((fixture / "config.json").read_text()))
    return fixture, cfg, openpi_conv.read_openpi_params(fixture / "checkpoint" / "params")


def test_released_and_training_checkpoints_give_identical_params(fixture_params):
    fixture, _cfg, released = fixture_params
    training = openpi_conv.read_openpi_params(fixture / "train_checkpoint" / "100" / "params")
    assert sorted(released) == sorted(training)
    for key in released:
        np.testing.assert_array_equal(released[key], training[key])
    with np.load(fixture / "params.npz") as flat:
        assert sorted(flat) == sorted(released)
        for key in flat:
            np.testing.assert_array_equal(flat[key], released[key])


def test_every_target_leaf_filled_once_and_every_source_key_used(fixture_params):
    _, cfg, source = fixture_params
    target = param_shapes(cfg)
    flat, report = openpi_conv.convert_openpi(source, target)
    assert set(flat) == set(target)
    assert sorted(report.loaded.values()) == sorted(source)
    assert not report.skipped and not report.initialised


def test_shape_mismatch_names_key_and_shapes(fixture_params):
    _, cfg, source = fixture_params
    bad = dict(source)
    key = "PaliGemma/llm/layers/attn/q_einsum_1/w"
    bad[key] = np.zeros((4, 8, 64, 15), np.float32)
    with pytest.raises(ConversionError) as err:
        openpi_conv.convert_openpi(bad, param_shapes(cfg))
    message = str(err.value)
    assert key in message and "expected shape (4, 8, 64, 16)" in message and "found (4, 8, 64, 15)" in message


def test_unknown_and_missing_keys_are_errors(fixture_params):
    _, cfg, source = fixture_params
    extra = dict(source, **{"PaliGemma/llm/layers/attn/q_einsum/lora_a": np.zeros(3)})
    with pytest.raises(ConversionError, match=r"neither converted nor explicitly skipped.*lora_a"):
        openpi_conv.convert_openpi(extra, param_shapes(cfg))
    missing = {k: v for k, v in source.items() if k != "time_mlp_in/bias"}
    with pytest.raises(ConversionError, match="time_mlp_in/bias"):
        openpi_conv.convert_openpi(missing, param_shapes(cfg))


def test_bfloat16_source_is_read_and_cast(fixture_params):
    import ml_dtypes

    _, cfg, source = fixture_params
    bf16 = {k: v.astype(ml_dtypes.bfloat16) for k, v in source.items()}
    flat, _ = openpi_conv.convert_openpi(bf16, param_shapes(cfg))
    key = ("action_in_proj", "kernel")
    assert flat[key].dtype == np.float32
    np.testing.assert_array_equal(
        flat[key], source["action_in_proj/kernel"].astype(ml_dtypes.bfloat16).astype(np.float32)
    )


@pytest.mark.parametrize("variant", ["pi05", "pi0"])
def test_round_trip_other_geometry_through_disk(tmp_path, variant):
    """ours -> openpi layout -> orbax on disk -> importer -> ours, bit for bit, on a geometry unlike the fixtures."""
    cfg = dataclasses.replace(ODD, variant=variant)
    ours = random_params(cfg, seed=3)
    src = tmp_path / "openpi_ckpt"
    exported = openpi_conv.to_openpi(ours)
    params_io.save_params(
        src / "params", params_io.unflatten({tuple(k.split("/")): v for k, v in exported.items()})
    )
    report = openpi_conv.convert_openpi_checkpoint(src, tmp_path / "ours", cfg)
    assert len(report.loaded) == len(ours)
    back = params_io.flatten(params_io.load_params(tmp_path / "ours" / "params"))
    assert set(back) == set(ours)
    for path, value in ours.items():
        np.testing.assert_array_equal(back[path], value)
    model = model_from_params(cfg, back)
    assert model.llm.expert_names == ("vlm", "action")


def test_convert_weights_cli(shared_reference, tmp_path):
    fixture = shared_reference / "openpi_fixtures" / "pi0_tiny"
    cmd = [
        sys.executable,
        "scripts/convert_weights.py",
        "openpi",
        str(fixture / "checkpoint"),
        str(tmp_path / "out"),
        "--fixture-config",
        str(fixture / "config.json"),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=pathlib_root(), timeout=300)
    assert done.returncode == 0, done.stderr
    assert "loaded 50 target leaves" in done.stdout
    back = params_io.flatten(params_io.load_params(tmp_path / "out" / "params"))
    with np.load(fixture / "params.npz") as ref:
        np.testing.assert_array_equal(back[("state_proj", "kernel")], ref["state_proj/kernel"])


def pathlib_root():
    import pathlib

    return pathlib.Path(__file__).resolve().parents[2]
