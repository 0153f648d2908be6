from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from ftp1_jax.data.config import DataConfig
from ftp1_jax.data.norm_stats import Moments
from ftp1_jax.data.norm_stats import Reservoir
from ftp1_jax.data.norm_stats import compute_norm_stats
from ftp1_jax.data.normalize import NormStats
from ftp1_jax.data.normalize import load_domain_stats

REPO = __import__("pathlib").Path(__file__).resolve().parents[2]


def test_streamed_moments_equal_two_pass_numpy():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=(1000, 5))
    mask = rng.random((1000, 5)) > 0.3
    mask[:, 4] = False
    m, mm = Moments((5,)), Moments((5,))
    for chunk in np.array_split(np.arange(1000), 7):
        m.update(x[chunk])
        mm.update(x[chunk], mask[chunk])
    got = m.finalize()
    np.testing.assert_allclose(got["mean"], x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(got["std"], x.std(0), rtol=1e-12)
    gm = mm.finalize()
    for j in range(4):
        np.testing.assert_allclose(gm["mean"][j], x[mask[:, j], j].mean(), rtol=1e-12)
        np.testing.assert_allclose(gm["std"][j], x[mask[:, j], j].std(), rtol=1e-12)
    assert gm["mean"][4] == 0.0 and gm["std"][4] == 1.0  # no valid row
    const = Moments((1,))
    const.update(np.full((10, 1), 4.0))
    assert const.finalize()["std"][0] == 1.0  # zero std -> 1


def test_reservoir_quantiles_exact_when_it_fits():
    x = np.random.default_rng(1).normal(size=(500, 2))
    r = Reservoir((2,), 1000, 0)
    r.update(x)
    q = r.finalize()
    np.testing.assert_allclose(q["q01"], np.quantile(x, 0.01, axis=0))
    np.testing.assert_allclose(q["q99"], np.quantile(x, 0.99, axis=0))


def test_fixture_stats_match_ftp1_files(basic_fixture, tmp_path):
    cfg = DataConfig(dataset_config=str(basic_fixture / "dataset_config.json"), action_horizon=8)
    written = compute_norm_stats(cfg, tmp_path)
    assets = basic_fixture / "assets" / "ftp1" / "ftp1_fixture_basic_zscore_mix"
    for dom in ("GripperSim", "BimanualDex"):
        ours, ref = NormStats.load(written[dom]), load_domain_stats(assets, dom)[0]
        assert ours.norm_dim == ref.norm_dim and ours.data_dim == ref.data_dim
        for k in ("state", "actions"):
            for m in ("mean", "std"):
                np.testing.assert_allclose(
                    ours.params[k][m], ref.params[k][m], rtol=1e-9, atol=1e-12, err_msg=f"{dom}/{k}/{m}"
                )
        for key, p in ref.params["tactile"].items():
            # FTP-1 accumulates tactile in float32 (image channels: float32 running means, ~1e-3 off).
            atol = 3e-3 if key.endswith("_image_224_224_3") else 1e-6
            for m in ("mean", "std"):
                np.testing.assert_allclose(
                    ours.params["tactile"][key][m], p[m], atol=atol, err_msg=f"{dom}/{key}/{m}"
                )
            assert ours.params["tactile"][key].get("input_preprocess") == p.get("input_preprocess")
    ref_cfg = json.loads((assets / "tactile_input_config.json").read_text())
    assert json.loads((tmp_path / "tactile_input_config.json").read_text()) == ref_cfg
    share = NormStats.load(tmp_path / "share_norm_stats_all_t0_zscore.json")
    assert share.params == {} and share.norm_type == "zscore"


def test_script_with_data_config_file_quantile(basic_fixture, tmp_path):
    cfg = tmp_path / "data.toml"
    cfg.write_text(
        f'[data]\ndataset_config = "{basic_fixture / "dataset_config.json"}"\naction_horizon = 8\n'
    )
    out = tmp_path / "stats"
    res = subprocess.run(
        [
            sys.executable,
            str(REPO / "scripts" / "compute_norm_stats.py"),
            "--data-config",
            str(cfg),
            "--out",
            str(out),
            "--norm-type",
            "quantile",
            "--sample-ratio",
            "0.25",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    q = NormStats.load(out / "GripperSim" / "independent_norm_stats_all_t0_quantile.json")
    assert q.norm_type == "quantile"
    lo, hi = q.params["actions"]["q01"], q.params["actions"]["q99"]
    assert np.all(hi > lo) and lo[0] < 0 < hi[0]
    assert lo[60] == -0.5 and hi[60] == 0.5  # GripperSim has no left arm: no valid row -> -0.5 / 0.5
