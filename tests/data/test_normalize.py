from __future__ import annotations

import json

import numpy as np
import pytest

from ftp1_jax.data.errors import DataError
from ftp1_jax.data.normalize import NormStats
from ftp1_jax.data.normalize import load_domain_stats
from ftp1_jax.data.normalize import normalize
from ftp1_jax.data.normalize import normalize_array
from ftp1_jax.data.normalize import unnormalize


def test_ftp1_files_load_as_they_are(basic_fixture, shared_reference):
    assets = basic_fixture / "assets" / "ftp1" / "ftp1_fixture_basic_zscore_mix"
    ind, share = load_domain_stats(assets, "GripperSim")
    assert ind.norm_type == "zscore" and share.params == {}
    assert ind.params["state"]["mean"].shape == (120,) and ind.params["state"]["mean"].dtype == np.float64
    assert ind.params["tactile"]["GelSightMini_image_224_224_3"]["input_preprocess"] == "div255_mul2_minus1"
    (dex, _) = load_domain_stats(assets, "BimanualDex")
    assert dex.params["tactile"]["XelaUSkin_matrix_4_4_3"]["mean"].shape == (4, 4, 3)
    ckpt = shared_reference / "ftp1_fixtures" / "tiny_a" / "checkpoint" / "normalization"
    tiny = load_domain_stats(ckpt, "TinyGripper_Train")
    assert tiny[0].params["actions"]["std"].shape == (120,)


def test_round_trip_and_ftp1_formula(tmp_path):
    rng = np.random.default_rng(0)
    mean, std = rng.normal(size=120), rng.uniform(0.5, 2, size=120)
    std[3] = 1e-12  # guarded -> 1
    tac_mean, tac_std = rng.normal(size=(4, 4, 3)), rng.uniform(0.5, 2, size=(4, 4, 3))
    stats = NormStats(
        "zscore",
        False,
        {
            "state": {"mean": mean, "std": std},
            "actions": {"mean": mean, "std": std},
            "tactile": {"Xela_matrix_4_4_3": {"mean": tac_mean, "std": tac_std}, "B_binary_1": "ignore"},
        },
        {
            "state": list(range(120)),
            "actions": list(range(120)),
            "tactile": {"Xela_matrix_4_4_3": [0, 1, 2], "B_binary_1": [0]},
        },
        {"state": 120, "actions": 120, "tactile": {"Xela_matrix_4_4_3": 3, "B_binary_1": 1}},
    )
    stats.save(tmp_path / "s.json")
    loaded = NormStats.load(tmp_path / "s.json")
    np.testing.assert_array_equal(loaded.params["tactile"]["Xela_matrix_4_4_3"]["std"], tac_std)
    x = rng.normal(size=(8, 120))
    tac = rng.normal(size=(1, 5, 4, 4, 3)).astype(np.float32)
    binary = np.array([[[1.0], [0.0]]], dtype=np.float32)
    sample = {
        "state": x[:1],
        "actions": x,
        "tactile": {"right_tactile_t": tac, "right_tactile_b": binary},
        "tactile_sensor": {"right_tactile_t": "Xela", "right_tactile_b": "B"},
        "tactile_type": {"right_tactile_t": "matrix", "right_tactile_b": "binary"},
        "tactile_function_area": {"right_tactile_t": np.arange(5), "right_tactile_b": np.arange(2)},
    }
    n = normalize(sample, [loaded, NormStats.empty()])
    safe = np.where(np.abs(std) < 1e-8, 1, std)
    np.testing.assert_array_equal(
        n["actions"], np.clip((x - mean) / safe, -10, 10).astype(np.float32).astype(np.float64)
    )
    assert n["actions"].dtype == np.float64 and n["tactile"]["right_tactile_t"].dtype == np.float32
    np.testing.assert_array_equal(n["tactile"]["right_tactile_b"], binary)
    back = unnormalize(n, [loaded])
    ok = np.abs((x - mean) / safe) < 10
    np.testing.assert_allclose(back["actions"][ok], x[ok], atol=1e-5)
    np.testing.assert_allclose(back["tactile"]["right_tactile_t"], tac, atol=1e-5)
    assert sample["actions"] is x  # pure


def test_quantile_and_image_modes():
    q = {"q01": np.array([0.0, -1.0]), "q99": np.array([2.0, 1.0])}
    np.testing.assert_allclose(normalize_array(np.array([1.0, 5.0]), q, "quantile"), [0.0, 2.0], atol=1e-5)
    img = np.array([[0, 255, 51]], dtype=np.uint8)
    np.testing.assert_allclose(normalize_array(img, "image_norm", "zscore"), [[-1, 1, -0.6]], atol=1e-6)
    p = {"mean": np.zeros(3), "std": np.full(3, 0.5), "input_preprocess": "div255_mul2_minus1"}
    np.testing.assert_allclose(normalize_array(img, p, "zscore"), [[-2, 2, -1.2]], atol=1e-6)


def test_missing_tactile_stats_and_bad_files(tmp_path):
    stats = NormStats("zscore", False, {"tactile": {}}, {"tactile": {}}, {"tactile": {}})
    sample = {
        "tactile": {"left_tactile_x": np.zeros((1, 2, 6))},
        "tactile_sensor": {"left_tactile_x": "ATI"},
        "tactile_type": {"left_tactile_x": "state"},
        "tactile_function_area": {"left_tactile_x": np.arange(2)},
    }
    with pytest.raises(
        DataError, match=r"no tactile norm stats for 'left_tactile_x' \(sensor 'ATI', type 'state'"
    ):
        normalize(sample, [stats])
    (tmp_path / "bad.json").write_text(
        json.dumps({"norm_type": "minmax", "params": {}, "norm_dim": {}, "data_dim": {}})
    )
    with pytest.raises(DataError, match="norm_type must be one of"):
        NormStats.load(tmp_path / "bad.json")
    with pytest.raises(DataError, match="missing norm stats for domain 'Nope'"):
        load_domain_stats(tmp_path, "Nope")


def test_corrupt_dims_are_reset_on_load():
    payload = {
        "norm_type": "zscore",
        "params": {"state": {"mean": [1e7, 2.0], "std": [1.0, 5000.0]}},
        "norm_dim": {"state": [0, 1]},
        "data_dim": {"state": 2},
    }
    s = NormStats.from_json(payload)
    np.testing.assert_array_equal(s.params["state"]["mean"], [0.0, 0.0])
    np.testing.assert_array_equal(s.params["state"]["std"], [1.0, 1.0])
