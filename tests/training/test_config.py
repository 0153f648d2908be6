"""Named configs, inheritance, typed command-line overrides and their errors."""

from __future__ import annotations

import pytest

from ftp1_jax.testing.toy_model import ToyDataConfig
from ftp1_jax.testing.toy_model import ToyModelConfig
from ftp1_jax.training import config as _config

SECTIONS = {"model": ToyModelConfig, "data": ToyDataConfig}
NAMES = [
    "ftp1_pretrain",
    "ftp1_pretrain_small",
    "ftp1_finetune",
    "ftp1_finetune_unseen",
    "ftp1_finetune_lora",
    "pi05_finetune_lora",
    "pi05",
    "tactile_vla",
    "ftp_pi05",
    "ntp1_pretrain",
    "ntp1",
    "ftp1_toy",
]


def _get(name, overrides=None, **kw):
    return _config.get_config(name, overrides, section_types=SECTIONS, **kw)


def test_every_named_config_loads():
    assert set(NAMES) <= set(_config.available_configs())
    for name in NAMES:
        cfg = _get(name)
        assert cfg.name == name
        assert isinstance(cfg.model, ToyModelConfig) and isinstance(cfg.data, ToyDataConfig)


def test_paper_numbers():
    pre = _get("ftp1_pretrain")
    assert (pre.batch_size, pre.num_train_steps) == (768, 50_000)
    assert (pre.schedule.peak_lr, pre.schedule.decay_lr) == (1e-4, 5e-5)
    assert pre.model.tactile_expert_variant == "gemma_300m" and pre.data.mixture == "ftp1_26_sources"
    assert (pre.optimizer.b1, pre.optimizer.b2, pre.optimizer.eps) == (0.9, 0.95, 1e-8)
    assert pre.init.pi05_checkpoint and not pre.init.ftp1_checkpoint
    small = _get("ftp1_pretrain_small")
    assert small.model.tactile_expert_variant == "gemma_small"
    assert (small.batch_size, small.num_train_steps, small.schedule.warmup_steps) == (128, 150_000, 300)
    assert (small.schedule.peak_lr, small.schedule.decay_lr, small.optimizer.clip_global_norm) == (
        5e-5,
        3e-6,
        1.5,
    )
    assert small.model.vlm_variant == "gemma_2b"  # inherited from ftp1_pretrain
    fine = _get("ftp1_finetune")
    assert (fine.batch_size, fine.num_train_steps) == (64, 20_000)
    assert (fine.schedule.peak_lr, fine.schedule.decay_lr) == (5e-5, 5e-6)
    assert fine.init.ftp1_checkpoint and not fine.init.pi05_checkpoint
    assert fine.init.allow_missing == () and fine.init.reinit == ()  # all from the FTP-1 checkpoint
    assert "^llm/layers/experts/tactile/" in pre.init.allow_missing and "^action_in_proj/" in pre.init.reinit
    assert _get("ftp1_finetune_unseen").init.allow_missing == ("^tactile/encoders/",)
    assert _get("pi05").model.variant == "pi05" and _get("tactile_vla").model.variant == "tactile_vla"
    assert _get("ftp_pi05").init.pi05_checkpoint and _get("ftp_pi05").model.variant == "ftp1"
    assert _get("ntp1_pretrain").model.variant == "pi05" and _get("ntp1").model.variant == "ftp1"


def test_lora_configs():
    lo = _get("ftp1_finetune_lora")
    assert lo.model.lora["experts"] == ["vlm", "tactile", "action"] and lo.model.lora["rank"] == 16
    assert (
        lo.model.tactile_expert_variant == "gemma_small" and lo.model.vlm_variant == "gemma_2b"
    )  # as released
    assert (lo.batch_size, lo.sharding.fsdp, lo.sharding.frozen_dtype) == (16, 1, "bfloat16")
    assert "^tactile/encoders/" in lo.init.trainable and not any(
        p.startswith("^img") for p in lo.init.trainable
    )
    assert lo.init.ftp1_checkpoint == "checkpoints/ftp1_released" and lo.init.pi05_checkpoint == ""
    unseen = _get("ftp1_finetune_unseen")
    assert unseen.model.lora == lo.model.lora and unseen.init.trainable == lo.init.trainable
    assert unseen.init.allow_missing == ("^tactile/encoders/",) and unseen.data.mixture == "unseen_sensor"
    pi = _get("pi05_finetune_lora")
    assert pi.model.variant == "pi05" and pi.model.lora["experts"] == ["vlm", "action"]
    assert pi.init.pi05_checkpoint and "^action_in_proj/" in pi.init.reinit


def test_a_toml_file_as_the_config(tmp_path):
    user = tmp_path / "my_robot.toml"
    user.write_text('base = "ftp1_toy"\nnum_train_steps = 7\n[schedule]\npeak_lr = 0.5\n')
    cfg = _get(str(user))
    assert cfg.name == "my_robot" and cfg.num_train_steps == 7 and cfg.schedule.peak_lr == 0.5
    assert cfg.batch_size == 8  # from ftp1_toy
    (tmp_path / "child.toml").write_text('base = "my_robot.toml"\nseed = 5\n')  # a path base sits beside it
    child = _get(str(tmp_path / "child.toml"))
    assert (child.name, child.seed, child.num_train_steps) == ("child", 5, 7)
    with pytest.raises(_config.ConfigError, match=r"config file .*nope\.toml does not exist"):
        _get(str(tmp_path / "nope.toml"))


def test_overrides_parse_by_field_type():
    cfg = _config.parse_cli(
        [
            "--config=ftp1_toy",
            "--num_train_steps=20",
            "--checkpoint_dir=/tmp/run",
            "--data.seed=3",
            "--schedule.peak_lr=2e-4",
            "--optimizer.ema_decay=0.99",
            "--resume=true",
            "--init.freeze=^trunk_in/,^head/",
            "--checkpoint.keep_period=none",
        ],
        section_types=SECTIONS,
    )
    assert cfg.num_train_steps == 20 and cfg.checkpoint_dir == "/tmp/run" and cfg.data.seed == 3
    assert cfg.schedule.peak_lr == 2e-4 and cfg.optimizer.ema_decay == 0.99 and cfg.resume is True
    assert cfg.init.freeze == ("^trunk_in/", "^head/") and cfg.checkpoint.keep_period is None
    assert str(cfg.run_dir) == "/tmp/run"


def test_override_errors_name_the_path():
    with pytest.raises(_config.ConfigError, match=r"'schedule\.peak_lrr'.*Did you mean 'peak_lr'"):
        _get("ftp1_toy", {"schedule.peak_lrr": "1"})
    with pytest.raises(_config.ConfigError, match=r"--num_train_steps=ten: expected an integer"):
        _get("ftp1_toy", {"num_train_steps": "ten"})
    with pytest.raises(_config.ConfigError, match=r"'model\.widht'.*Did you mean 'width'"):
        _get("ftp1_toy", {"model.widht": "3"})
    with pytest.raises(_config.ConfigError, match="is a section"):
        _get("ftp1_toy", {"schedule": "3"})
    with pytest.raises(_config.ConfigError, match="exclude each other"):
        _get("ftp1_toy", {"resume": "true", "overwrite": "true"})
    with pytest.raises(_config.ConfigError, match="given twice"):
        _config.parse_overrides(["--a=1", "--a=2"])
    with pytest.raises(_config.ConfigError, match="--field=value"):
        _config.parse_overrides(["num_train_steps=3"])


def test_bare_flag_sets_a_boolean_field():
    def cli(*args):
        return _config.parse_cli(["--config=ftp1_toy", *args], section_types=SECTIONS)

    assert _config.parse_overrides(["--resume", "--a.b=1"]) == {"resume": None, "a.b": "1"}
    assert cli().resume is False
    assert cli("--resume").resume is True
    assert cli("--resume=true").resume is True and cli("--resume=false").resume is False
    cfg = cli("--overwrite", "--logging.progress_bar=false", "--checkpoint.async_save=false")
    assert cfg.overwrite is True and cfg.logging.progress_bar is False and cfg.checkpoint.async_save is False
    assert cli("--logging.tensorboard").logging.tensorboard is True
    with pytest.raises(_config.ConfigError, match=r"--num_train_steps has no value.*int field.*=VALUE"):
        cli("--num_train_steps")
    with pytest.raises(_config.ConfigError, match=r"'resum'.*Did you mean 'resume'"):
        cli("--resum")
    with pytest.raises(_config.ConfigError, match="is a section"):
        cli("--schedule")
    with pytest.raises(_config.ConfigError, match="given twice"):
        cli("--resume", "--resume=false")
    with pytest.raises(_config.ConfigError, match="exclude each other"):
        cli("--resume", "--overwrite")
    with pytest.raises(_config.ConfigError, match="--config=NAME is required"):
        _config.parse_cli(["--config", "--resume"], section_types=SECTIONS)


def test_field_type_names_the_annotation():
    assert _config.field_type("checkpoint.save_interval", section_types=SECTIONS) is int
    assert _config.field_type("resume", section_types=SECTIONS) is bool
    with pytest.raises(_config.ConfigError, match=r"'checkpoint\.save_intervall'"):
        _config.field_type("checkpoint.save_intervall", section_types=SECTIONS)


def test_unknown_config_suggests_a_name():
    with pytest.raises(_config.ConfigError, match=r"Did you mean 'ftp1_toy'"):
        _get("ftp1_tyo")


def test_toml_errors(tmp_path):
    (tmp_path / "a.toml").write_text('base = "b"\n')
    (tmp_path / "b.toml").write_text('base = "a"\n')
    with pytest.raises(_config.ConfigError, match="cycle: a -> b -> a"):
        _get("a", config_dir=tmp_path)
    (tmp_path / "c.toml").write_text("batch_size = 'many'\n")
    with pytest.raises(_config.ConfigError, match="batch_size: expected an integer, found 'many'"):
        _get("c", config_dir=tmp_path)
    (tmp_path / "d.toml").write_text("[optimizer]\nb3 = 1.0\n")
    with pytest.raises(_config.ConfigError, match=r"'optimizer\.b3'"):
        _get("d", config_dir=tmp_path)


def test_config_round_trips_to_json():
    cfg = _get("ftp1_finetune_unseen")
    d = _config.config_to_dict(cfg)
    assert d["name"] == "ftp1_finetune_unseen" and d["model"]["action_dim"] == 120
    assert d["init"]["allow_missing"] == ["^tactile/encoders/"] and d["schedule"]["decay_lr"] == 1e-5


def test_default_section_types_point_at_the_owners():
    assert _config.SECTION_TYPES == {
        "model": "ftp1_jax.models.config:ModelConfig",
        "data": "ftp1_jax.data.config:DataConfig",
    }
    resolved = _config.resolve_section_types(SECTIONS)
    assert resolved["model"] is ToyModelConfig


def test_data_workers_are_a_dotted_override_and_bad_counts_are_refused():
    cfg = _config.get_config("ftp1_toy_sim", {"data.num_workers": "3"})
    assert cfg.data.num_workers == 3 and _config.get_config("ftp1_toy_sim").data.num_workers == 0
    with pytest.raises(ValueError, match=r"DataConfig\.num_workers must be an int >= 0, found -1"):
        _config.get_config("ftp1_toy_sim", {"data.num_workers": "-1"})
