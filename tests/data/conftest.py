"""Shared, session-scoped data for the data-pipeline tests (toy sizes)."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest


@pytest.fixture(scope="session")
def basic_fixture(shared_reference: pathlib.Path) -> pathlib.Path:
    return shared_reference / "ftp1_zarr_fixtures" / "basic"


@pytest.fixture(scope="session")
def parity_arrays(basic_fixture: pathlib.Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Our parity output for the `basic` fixture (computed once)."""
    from ftp1_jax.tools import parity_data

    out = tmp_path_factory.mktemp("parity") / "pred.npz"
    arrays = parity_data.run(basic_fixture, out)
    return {"arrays": arrays, "npz": out}


@pytest.fixture(scope="session")
def reference(basic_fixture: pathlib.Path) -> dict:
    """The fixture's reference samples (tests only; the parity tool never reads them)."""
    z = np.load(basic_fixture / "samples.npz")
    return {
        "npz": {k: z[k] for k in z.files},
        "json": json.loads((basic_fixture / "samples.json").read_text()),
    }


@pytest.fixture(scope="session")
def toy_config(tmp_path_factory: pytest.TempPathFactory):
    """The toy_sim mixture generated into a temp root, with norm stats computed (horizon 8)."""
    from ftp1_jax.data.config import DataConfig
    from ftp1_jax.data.norm_stats import compute_norm_stats

    root = tmp_path_factory.mktemp("toy")
    cfg = DataConfig(
        mixture="toy_sim", root=str(root / "gen"), action_horizon=8, norm_stats_dir=str(root / "stats")
    )
    from ftp1_jax.data.mixture import resolve_domains

    resolve_domains(cfg)  # generates the data
    compute_norm_stats(cfg, cfg.norm_stats_dir)
    return cfg
