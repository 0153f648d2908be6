"""The config locator: packaged configs through importlib.resources, $FTP1_CONFIG_DIR, and its users."""

from __future__ import annotations

import fnmatch
import pathlib
import shutil
import tomllib

import pytest

import ftp1_jax
from ftp1_jax.data import mixture
from ftp1_jax.models import config as model_config
from ftp1_jax.policies import robots
from ftp1_jax.shared import configs
from ftp1_jax.training import config as train_config

REPO = pathlib.Path(__file__).resolve().parents[2]


def test_packaged_configs_are_the_repository_configs(monkeypatch):
    monkeypatch.delenv(configs.ENV_VAR, raising=False)
    root = configs.packaged_config_root()
    assert root == pathlib.Path(ftp1_jax.__file__).parent / "configs"
    assert root.resolve() == (REPO / "configs").resolve()
    for kind in configs.KINDS:
        assert configs.config_dir(kind) == root / kind and (root / kind).is_dir()
    assert (configs.config_dir("models") / "pi05_base.toml").is_file()
    assert "pi05_base" in model_config.model_config_names()
    assert "ftp1_toy" in train_config.available_configs()
    assert robots.get_robot_layout("sim").name == "sim"


def test_every_config_file_is_shipped_as_package_data():
    patterns = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    globs = patterns["ftp1_jax"]
    files = [p.relative_to(REPO).as_posix() for p in (REPO / "configs").rglob("*") if p.is_file()]
    assert len(files) > 40
    unshipped = [f for f in files if not any(fnmatch.fnmatch(f, g) for g in globs)]
    assert unshipped == [], f"configs/ files not matched by package-data {globs}: {unshipped}"


def test_override_folder_replaces_the_kinds_it_has(tmp_path, monkeypatch):
    (tmp_path / "models").mkdir()
    shutil.copy(REPO / "configs" / "models" / "pi05_debug.toml", tmp_path / "models" / "pi05_debug.toml")
    (tmp_path / "models" / "mine.toml").write_text('base = "pi05_debug"\naction_dim = 9\n')
    (tmp_path / "train").mkdir()
    shutil.copy(REPO / "configs" / "train" / "ftp1_toy.toml", tmp_path / "train" / "my_toy.toml")
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "mine.json").write_text(
        '{"sources": [{"name": "A", "path": "a", "group": "g", "sample_scale": 1.0}]}'
    )
    monkeypatch.setenv(configs.ENV_VAR, str(tmp_path))
    assert configs.config_dir("models") == tmp_path / "models"
    assert model_config.model_config_names() == ["mine", "pi05_debug"]
    assert model_config.get_model_config("mine").action_dim == 9
    with pytest.raises(ValueError, match=rf"no model config named 'pi05_base' in {tmp_path / 'models'}"):
        model_config.get_model_config("pi05_base")
    assert train_config.available_configs() == ["my_toy"]
    assert mixture.load_mixture("mine")["sources"][0]["name"] == "A"
    # robots/ is not in the override folder: the packaged layouts stay
    assert configs.config_dir("robots") == configs.packaged_config_root() / "robots"
    assert robots.get_robot_layout("sim").name == "sim"


def test_bad_override_and_kind_are_clear_errors(tmp_path, monkeypatch):
    with pytest.raises(
        ValueError, match=r"one of \('data', 'models', 'robots', 'sensors', 'train'\), found 'model'"
    ):
        configs.config_dir("model")
    monkeypatch.setenv(configs.ENV_VAR, str(tmp_path / "nope"))
    with pytest.raises(FileNotFoundError, match=rf"FTP1_CONFIG_DIR={tmp_path / 'nope'}: not a directory"):
        configs.config_dir("models")
    (tmp_path / "Models").mkdir()
    monkeypatch.setenv(configs.ENV_VAR, str(tmp_path))
    with pytest.raises(FileNotFoundError, match=r"holds none of the config folders data/, models/"):
        configs.config_dir("models")
