"""The one preset loader: `base` chains merged deeply, the same values for every named preset, clear errors."""

from __future__ import annotations

import tomllib

import pytest

from ftp1_jax.models.config import ModelConfig
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.config import model_config_names
from ftp1_jax.policies.robots import RobotLayout
from ftp1_jax.policies.robots import get_robot_layout
from ftp1_jax.shared.configs import config_dir
from ftp1_jax.shared.presets import PresetError
from ftp1_jax.shared.presets import deep_merge
from ftp1_jax.shared.presets import load_preset
from ftp1_jax.shared.presets import preset_names
from ftp1_jax.training import config as train_config


def _shallow(kind: str, name: str) -> dict:
    """A preset resolved with a top-level update over its base: how model presets were merged before the one
    loader (``dataclasses.replace(base_config, **table)``)."""
    with (config_dir(kind) / f"{name}.toml").open("rb") as f:
        raw = tomllib.load(f)
    base = raw.pop("base", None)
    return {**_shallow(kind, base), **raw} if base else raw


def test_deep_merge_merges_tables_and_replaces_everything_else():
    base = {"a": 1, "t": {"x": 1, "y": {"p": 1, "q": 2}}, "l": [1, 2], "s": "gemma_2b"}
    top = {"t": {"y": {"q": 3}, "z": 4}, "l": [9], "s": {"width": 8}}
    assert deep_merge(base, top) == {
        "a": 1,
        "t": {"x": 1, "y": {"p": 1, "q": 3}, "z": 4},
        "l": [9],
        "s": {"width": 8},
    }
    assert base["t"]["y"] == {"p": 1, "q": 2}  # inputs untouched


@pytest.mark.parametrize("name", model_config_names())
def test_every_model_preset_resolves_as_before(name):
    assert get_model_config(name) == ModelConfig.from_dict(_shallow("models", name))


@pytest.mark.parametrize("name", preset_names(config_dir("robots")))
def test_every_robot_layout_resolves_as_before(name):
    data = {"name": name, **_shallow("robots", name)}
    assert get_robot_layout(name) == RobotLayout.from_dict(data)


def test_model_presets_follow_their_base():
    paper, released = get_model_config("ftp1_paper"), get_model_config("ftp1_released")
    assert paper.tactile_expert_variant == "gemma_300m" and released.tactile_expert_variant == "gemma_small"
    assert paper.replace(tactile_expert_variant="gemma_small") == released
    pi0 = get_model_config("pi0_base")
    assert (pi0.variant, pi0.max_token_len, pi0.action_horizon) == ("pi0", 48, 50)  # horizon from pi05_base


def test_training_configs_merge_their_tables_deeply():
    # ftp1_finetune_lora <- ftp1_finetune <- ftp1_pretrain: [model] keeps the keys the children do not set
    cfg = train_config.get_config("ftp1_finetune_lora")
    assert cfg.model.tactile_expert_variant == "gemma_small"  # the child's
    assert (cfg.model.vlm_variant, cfg.model.action_horizon) == ("gemma_2b", 32)  # ftp1_pretrain's
    assert (cfg.schedule.peak_lr, cfg.schedule.warmup_steps) == (1e-4, 500)
    assert (
        cfg.init.ftp1_checkpoint == "checkpoints/ftp1_released" and cfg.init.reinit == ()
    )  # ftp1_finetune's
    assert cfg.optimizer.b2 == 0.95 and cfg.batch_size == 16
    raw = load_preset(config_dir("train"), "ftp1_finetune_lora", "training config")
    assert "base" not in raw and raw["model"]["lora"]["rank"] == 16 and raw["model"]["dtype"] == "bfloat16"


def test_a_base_dict_in_a_model_table_merges_like_a_preset_file():
    cfg = ModelConfig.from_dict({"base": "ftp1_debug", "action_horizon": 6, "t3": {"patch": 8}})
    want = get_model_config("ftp1_debug")
    assert cfg.action_horizon == 6 and cfg.image_keys == want.image_keys
    assert cfg.t3 == {**want.t3, "patch": 8}  # the table merges key by key


def test_robot_layouts_may_have_a_base(tmp_path):
    (tmp_path / "arm.toml").write_text('state_dims = ["9:16", 44]\nrelative_dims = ["9:16"]\n')
    (tmp_path / "arm_abs.toml").write_text('base = "arm"\nrelative_dims = []\n')
    assert load_preset(tmp_path, "arm_abs", "robot layout") == {
        "state_dims": ["9:16", 44],
        "relative_dims": [],
    }


def test_preset_errors_name_the_file_and_the_problem(tmp_path):
    (tmp_path / "alpha.toml").write_text("x = 1\n")
    with pytest.raises(
        PresetError, match=r"no robot layout named 'alpah' in .* \(have: alpha\)\. Did you mean 'alpha'"
    ):
        load_preset(tmp_path, "alpah", "robot layout")
    (tmp_path / "a.toml").write_text('base = "b"\n')
    (tmp_path / "b.toml").write_text('base = "a"\n')
    with pytest.raises(PresetError, match=r"model config inheritance cycle: a -> b -> a"):
        load_preset(tmp_path, "a", "model config")
    (tmp_path / "bad.toml").write_text("x = \n")
    with pytest.raises(PresetError, match=r"bad\.toml: invalid TOML"):
        load_preset(tmp_path, "bad", "model config")
    (tmp_path / "num.toml").write_text("base = 3\n")
    with pytest.raises(PresetError, match=r"num\.toml: base must be a preset name or a \.toml path, found 3"):
        load_preset(tmp_path, "num", "model config")
    with pytest.raises(PresetError, match=r"training config file .*nope\.toml does not exist"):
        load_preset(tmp_path, str(tmp_path / "nope.toml"), "training config")


def test_a_file_base_path_sits_beside_the_file(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "parent.toml").write_text("[t]\nx = 1\ny = 2\n")
    (tmp_path / "sub" / "child.toml").write_text('base = "parent.toml"\n[t]\ny = 3\n')
    assert load_preset(tmp_path, str(tmp_path / "sub" / "child.toml"), "training config") == {
        "t": {"x": 1, "y": 3}
    }
