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
from ftp1_jax.data.transforms import Normalize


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
        "tactile/right_tactile_t": tac,
        "tactile/right_tactile_b": binary,
        "tactile_sensor/right_tactile_t": "Xela",
        "tactile_sensor/right_tactile_b": "B",
        "tactile_type/right_tactile_t": "matrix",
        "tactile_type/right_tactile_b": "binary",
        "tactile_area/right_tactile_t": np.arange(5),
        "tactile_area/right_tactile_b": np.arange(2),
        "prompt": "p.",
    }
    n = normalize(sample, [loaded, NormStats.empty()])
    safe = np.where(np.abs(std) < 1e-8, 1, std)
    np.testing.assert_array_equal(
        n["actions"], np.clip((x - mean) / safe, -10, 10).astype(np.float32).astype(np.float64)
    )
    assert n["actions"].dtype == np.float64 and n["tactile/right_tactile_t"].dtype == np.float32
    np.testing.assert_array_equal(n["tactile/right_tactile_b"], binary)
    assert n["prompt"] == "p." and n["tactile_area/right_tactile_t"] is sample["tactile_area/right_tactile_t"]
    back = unnormalize(n, [loaded])
    ok = np.abs((x - mean) / safe) < 10
    np.testing.assert_allclose(back["actions"][ok], x[ok], atol=1e-5)
    np.testing.assert_allclose(back["tactile/right_tactile_t"], tac, atol=1e-5)
    assert sample["actions"] is x and sample["tactile/right_tactile_t"] is tac  # pure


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
        "tactile/left_tactile_x": np.zeros((1, 2, 6)),
        "tactile_sensor/left_tactile_x": "ATI",
        "tactile_type/left_tactile_x": "state",
        "tactile_area/left_tactile_x": np.arange(2),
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


def test_normalize_transform_on_the_flat_example_equals_numpy():
    """``transforms.Normalize`` on a flat example, bit for bit against FTP-1's formulas written out in numpy:
    per-domain stats, then shared ones, each result rounded to float32; only ``norm_dim`` is touched; image
    tactile (uint8, through the cached tables) is ``x/255*2-1`` z-scored per channel; on device it stays uint8
    with the affine (2, C) of the same stats."""
    rng = np.random.default_rng(4)
    mean, std = rng.normal(size=120), rng.uniform(0.5, 2, size=120)
    std[7] = 0.0  # guarded -> 1
    s_mean, s_std = rng.normal(size=120), rng.uniform(0.5, 2, size=120)
    t_mean, t_std = rng.normal(size=(4, 4, 3)), rng.uniform(0.1, 2, size=(4, 4, 3))
    i_mean, i_std = rng.normal(size=3) * 0.1, rng.uniform(0.3, 0.6, size=3)
    dims = list(range(100))  # actions: the last 20 dims are not normalised
    per_domain = NormStats(
        "zscore",
        False,
        {
            "state": {"mean": mean, "std": std},
            "actions": {"mean": mean[:100], "std": std[:100]},
            "tactile": {
                "Xela_matrix_4_4_3": {"mean": t_mean, "std": t_std},
                "Gel_image_128_128_3": {
                    "mean": i_mean,
                    "std": i_std,
                    "input_preprocess": "div255_mul2_minus1",
                },
            },
        },
        {
            "state": list(range(120)),
            "actions": dims,
            "tactile": {"Xela_matrix_4_4_3": [0, 1, 2], "Gel_image_128_128_3": [0, 1, 2]},
        },
        {"state": 120, "actions": 120, "tactile": {"Xela_matrix_4_4_3": 3, "Gel_image_128_128_3": 3}},
    )
    shared = NormStats(
        "zscore",
        False,
        {"state": {"mean": s_mean, "std": s_std}},
        {"state": list(range(120))},
        {"state": 120},
    )
    state, actions = rng.normal(size=(2, 120)) * 3, rng.normal(size=(8, 120)) * 3
    matrix = rng.normal(size=(1, 5, 4, 4, 3)).astype(np.float32)
    image = rng.integers(0, 256, size=(1, 2, 128, 128, 3), dtype=np.uint8)
    example = {
        "state": state,
        "actions": actions,
        "action_mask": np.ones((8, 120)),
        "images/camera_main_rgb_0": np.zeros((4, 4, 3), np.uint8),
        "prompt": "go.",
        "tactile/right_tactile_xela": matrix,
        "tactile_area/right_tactile_xela": np.arange(5, dtype=np.int32),
        "tactile_sensor/right_tactile_xela": "Xela",
        "tactile_type/right_tactile_xela": "matrix",
        "tactile/left_tactile_gel": image,
        "tactile_area/left_tactile_gel": np.array([24, 25], np.int32),
        "tactile_sensor/left_tactile_gel": "Gel",
        "tactile_type/left_tactile_gel": "image",
    }

    def z(x, m, s):
        return np.clip((x - m) / np.where(np.abs(s) < 1e-8, 1.0, s), -10.0, 10.0).astype(np.float32)

    want_state = z(z(state, mean, std).astype(np.float64), s_mean, s_std).astype(np.float64)
    want_actions = actions.copy()
    want_actions[:, :100] = z(actions[:, :100], mean[:100], std[:100])
    want_image = z(image / 255.0 * 2.0 - 1.0, i_mean, i_std)

    out = Normalize((per_domain, shared))(example)
    assert set(out) == set(example)
    for key, want in (
        ("state", want_state),
        ("actions", want_actions),
        ("tactile/right_tactile_xela", z(matrix, t_mean, t_std)),
        ("tactile/left_tactile_gel", want_image),
    ):
        assert out[key].dtype == want.dtype and out[key].tobytes() == want.tobytes(), key
    for key in ("images/camera_main_rgb_0", "action_mask", "tactile_area/left_tactile_gel", "prompt"):
        assert out[key] is example[key]
    assert example["state"] is state and example["tactile/left_tactile_gel"] is image  # pure

    dev = Normalize((per_domain, shared), images_on_device=True)(example)
    assert dev["tactile/left_tactile_gel"] is image
    for key in ("state", "actions", "tactile/right_tactile_xela"):
        assert dev[key].tobytes() == out[key].tobytes(), key
    affine = np.stack([2.0 / 255.0 / i_std, (-1.0 - i_mean) / i_std]).astype(np.float32)
    np.testing.assert_array_equal(dev["tactile_affine/left_tactile_gel"], affine)
    assert dev["tactile_clip/left_tactile_gel"] == np.float32(10.0)
    on_device = np.clip(image * affine[0] + affine[1], -10, 10)
    np.testing.assert_allclose(on_device, want_image, atol=1e-5)
