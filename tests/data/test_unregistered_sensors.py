"""Sensors are defined by the data, as in FTP-1: an FTP-1-contract dataset whose tactile sensors are missing from
configs/sensors/ (or registered with another per-area shape) loads by default with one warning per (dataset,
sensor), runs through ``parity data`` and the training loader, and is an error under ``strict_sensors``."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from ftp1_jax.data.config import DataConfig
from ftp1_jax.data.config import DomainConfig
from ftp1_jax.data.errors import DataError
from ftp1_jax.data.generate import synthetic_episode
from ftp1_jax.data.norm_stats import compute_norm_stats
from ftp1_jax.data.sample import reset_sensor_warnings
from ftp1_jax.data.zarr_io import ZarrEpisodeWriter
from ftp1_jax.embodiment import sensors as sensor_registry
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.tools import parity

DOMAIN, REPO, HORIZON = "OXTLike", "unregistered_sensors", 4
# group key -> (sensor, type, per-area shape, areas). PaXiniGen3 is not in the registry (it has PaxiniGen3);
# PaxiniGen3 is registered as (10, 10, 3), so the left fingertips disagree with it and the left palm does not.
GROUPS = {
    "right_tactile_ft": ("ATI-Nano17", "state", (6,), [15]),
    "right_tactile_fingertips": ("PaXiniGen3", "matrix", (3, 3, 3), [0, 1]),
    "right_tactile_switch": ("FSRSwitch", "binary", (1,), [5]),
    "left_tactile_fingertips": ("PaxiniGen3", "matrix", (3, 3, 3), [0, 1]),
    "left_tactile_palm": ("PaxiniGen3", "matrix", (10, 10, 3), [5]),
}
WARNED = {
    "ATI-Nano17",
    "PaXiniGen3",
    "FSRSwitch",
    "PaxiniGen3",
}  # once each, although PaxiniGen3 is in two groups
SAMPLES = [(0, 0), (0, 5), (1, 9)]  # (episode, step)


def _episode(rng: np.random.Generator, length: int) -> dict[str, np.ndarray]:
    ep = synthetic_episode(rng, length, sensors=[], arms=("right", "left"), camera_size=(16, 16))
    for name, (sensor, ttype, shape, areas) in GROUPS.items():
        side, _, group = name.split("_", 2)
        n = len(areas)
        if ttype == "binary":
            data = rng.integers(0, 2, (length, n, *shape)).astype(np.float32)
        else:
            data = rng.normal(0.0, 2.0, (length, n, *shape)).astype(np.float32)
        ep[f"{side}_tactile_data_{group}"] = data
        ep[f"{side}_tactile_area_{group}"] = np.tile(np.array(areas, np.int64), (length, 1))
        ep[f"{side}_tactile_sensor_{group}"] = np.array([sensor] * length)
        ep[f"{side}_tactile_type_{group}"] = np.array([ttype] * length)
    return ep


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A parity-data fixture folder (data/, dataset_config.json, fixture_config.json, assets/ norm stats)."""
    assert not sensor_registry.has_sensor("ATI-Nano17") and not sensor_registry.has_sensor("PaXiniGen3")
    assert not sensor_registry.has_sensor("FSRSwitch")
    assert sensor_registry.get_sensor("PaxiniGen3").shape == (10, 10, 3)
    root = tmp_path_factory.mktemp("unregistered")
    rng = np.random.default_rng(7)
    episodes = [_episode(rng, 12), _episode(rng, 14)]
    with ZarrEpisodeWriter(root / "data" / DOMAIN / "episodes.zarr", image_codec="none") as w:
        for ep in episodes:
            w.add_episode(ep)
    (root / "dataset_config.json").write_text(
        json.dumps({"datasets": [{"name": DOMAIN, "path": f"data/{DOMAIN}"}]})
    )
    cli = ["ftp1", f"--repo_id={REPO}", f"--model.action_horizon={HORIZON}", "--norm_type=zscore"]
    requests = [
        {"domain_entry": DOMAIN, "zarr_file": "episodes.zarr", "episode": e, "step": s} for e, s in SAMPLES
    ]
    (root / "fixture_config.json").write_text(json.dumps({"ftp1_cli_args": cli, "samples": requests}))
    data_cfg = DataConfig(
        domains=(DomainConfig(DOMAIN, str(root / "data" / DOMAIN)),), action_horizon=HORIZON, seed=3
    )
    compute_norm_stats(data_cfg, root / "assets" / "ftp1" / REPO)
    return root, episodes, data_cfg


def _warned(records) -> dict[str, int]:
    out: dict[str, int] = {}
    for rec in records:
        if rec.name == "ftp1_jax.data" and rec.levelno == logging.WARNING:
            sensor = rec.getMessage().split("'")[1]
            out[sensor] = out.get(sensor, 0) + 1
    return out


def test_parity_data_reproduces_the_stored_values_with_one_warning_per_sensor(dataset, tmp_path, caplog):
    root, episodes, _ = dataset
    reset_sensor_warnings()
    out = tmp_path / "pred.npz"
    with caplog.at_level(logging.WARNING, logger="ftp1_jax.data"):
        assert parity.main(["data", "--fixture", str(root), "--out", str(out)]) == 0
    assert _warned(caplog.records) == dict.fromkeys(WARNED, 1)
    messages = " ".join(r.getMessage() for r in caplog.records)
    assert "unknown tactile sensor 'ATI-Nano17'" in messages and f"dataset={DOMAIN}" in messages
    assert "'PaxiniGen3' is registered as type 'matrix' with per-area shape (10, 10, 3)" in messages
    assert "tokenizer key PaXiniGen3_matrix_3_3_3" in messages

    stats = json.loads(
        (root / "assets" / "ftp1" / REPO / DOMAIN / "independent_norm_stats_all_t0_zscore.json").read_text()
    )["params"]["tactile"]
    # One sensor at two per-area shapes keeps two tokenizer keys (and two sets of statistics), as in FTP-1.
    assert {"PaxiniGen3_matrix_3_3_3", "PaxiniGen3_matrix_10_10_3", "PaXiniGen3_matrix_3_3_3"} <= set(stats)
    assert stats["FSRSwitch_binary_1"] == "ignore"
    pred = np.load(out)
    for i, (episode, step) in enumerate(SAMPLES):
        sid = f"s{i:02d}"
        for name, (sensor, ttype, shape, areas) in GROUPS.items():
            side, _, group = name.split("_", 2)
            raw = episodes[episode][f"{side}_tactile_data_{group}"][step : step + 1]
            np.testing.assert_array_equal(pred[f"{sid}/tactile_raw/{name}"], raw, err_msg=f"{sid} {name}")
            assert str(pred[f"{sid}/tactile_sensor/{name}"]) == sensor
            assert str(pred[f"{sid}/tactile_type/{name}"]) == ttype
            offset = 24 if side == "left" else 0
            np.testing.assert_array_equal(pred[f"{sid}/tactile_function_area/{name}"], np.add(areas, offset))
            key = TactileSensor(sensor, ttype, shape).key
            if ttype == "binary":
                expected = raw  # "ignore": passed through
            else:
                std = np.asarray(stats[key]["std"])
                std = np.where(np.abs(std) < 1e-8, 1.0, std)
                expected = np.clip((raw - np.asarray(stats[key]["mean"])) / std, -10, 10)
            np.testing.assert_allclose(
                pred[f"{sid}/tactile/{name}"], expected, atol=1e-5, err_msg=f"{sid} {name}"
            )
    assert float(np.abs(pred["s01/tactile/right_tactile_fingertips"]).max()) > 0.1  # normalised, not zero


def test_strict_sensors_turns_both_cases_into_errors(dataset, tmp_path):
    root, _, data_cfg = dataset
    with pytest.raises(
        DataError, match=r"unknown tactile sensor '(ATI-Nano17|PaXiniGen3|FSRSwitch)'.*strict_sensors"
    ):
        parity.main(["data", "--fixture", str(root), "--out", str(tmp_path / "p.npz"), "--strict-sensors"])
    with pytest.raises(
        DataError, match=rf"unknown tactile sensor .*dataset={DOMAIN}, file=.*episodes\.zarr, key="
    ):
        compute_norm_stats(DataConfig(**{**data_cfg.__dict__, "strict_sensors": True}), tmp_path / "stats")
    # With only the registered PaxiniGen3 at another shape left, strict still refuses it.
    for sensor, ttype, shape, _ in GROUPS.values():
        if not sensor_registry.has_sensor(sensor):
            sensor_registry.register_sensor(sensor, ttype, shape)
    try:
        with pytest.raises(
            DataError,
            match=r"'PaxiniGen3' is registered as type 'matrix' with per-area shape \(10, 10, 3\), found type "
            r"'matrix' with per-area shape \(3, 3, 3\).*key=left_tactile_data_fingertips",
        ):
            parity.main(
                ["data", "--fixture", str(root), "--out", str(tmp_path / "p.npz"), "--strict-sensors"]
            )
    finally:
        sensor_registry.reload_registry()


def test_training_loader_keeps_every_tokenizer_key_apart(dataset, caplog):
    """The trainer's batches key tactile data by tokenizer key: PaxiniGen3 at (3, 3, 3) and at (10, 10, 3) and the
    unregistered PaXiniGen3 at (3, 3, 3) are three encoders' inputs."""
    from ftp1_jax.data.loader import StackedBatchIterator
    from ftp1_jax.data.pipeline import make_domain_batch_iterator

    root, _, data_cfg = dataset
    cfg = DataConfig(**{**data_cfg.__dict__, "norm_stats_dir": str(root / "assets" / "ftp1" / REPO)})
    reset_sensor_warnings()
    with caplog.at_level(logging.WARNING, logger="ftp1_jax.data"):
        batch = next(StackedBatchIterator(make_domain_batch_iterator(cfg, batch_size=2)))
    assert _warned(caplog.records) == dict.fromkeys(WARNED, 1)
    keys = {k.split("/", 1)[1] for k in batch if k.startswith("tactile/")}
    assert keys == {
        "ATI-Nano17_state_6",
        "PaXiniGen3_matrix_3_3_3",
        "FSRSwitch_binary_1",
        "PaxiniGen3_matrix_3_3_3",
        "PaxiniGen3_matrix_10_10_3",
    }
    assert batch["tactile/PaxiniGen3_matrix_10_10_3"].shape == (2, 1, 1, 10, 10, 3)
    np.testing.assert_array_equal(batch["tactile_area/PaxiniGen3_matrix_3_3_3"], [[24, 25], [24, 25]])
    assert batch["tactile_present/FSRSwitch_binary_1"].all()


def test_strict_sensors_from_the_training_cli():
    from ftp1_jax.training.config import parse_cli

    assert parse_cli(["--config=ftp1_toy"]).data.strict_sensors is False
    assert parse_cli(["--config=ftp1_toy", "--data.strict_sensors=true"]).data.strict_sensors is True
