"""scripts/convert_weights.py ftp1 and t3 from the command line, on the shared fixtures."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import numpy as np

from ftp1_jax.shared import params_io

REPO = pathlib.Path(__file__).resolve().parents[2]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "scripts/convert_weights.py", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_ftp1_release_to_our_checkpoint(shared_reference, tmp_path):
    fixture = shared_reference / "ftp1_fixtures" / "tiny_a"
    done = _run(
        "ftp1",
        str(fixture / "checkpoint"),
        str(tmp_path / "out"),
        "--sizes",
        str(fixture / "tiny_overrides.json"),
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "skipped paligemma_with_expert.gemma_expert.lm_head.weight: dead lm_head" in done.stdout
    params = params_io.flatten(params_io.load_params(tmp_path / "out" / "params"))
    assert sum(int(np.prod(v.shape)) for v in params.values()) > 0
    # The tied token embedding is the file's lm_head.
    from ftp1_jax.conversion.safetensors_io import load_safetensors

    ref = load_safetensors(fixture / "checkpoint" / "model.safetensors")[
        "paligemma_with_expert.paligemma.lm_head.weight"
    ]
    np.testing.assert_array_equal(params[("llm", "embedder", "input_embedding")], ref)
    assets = tmp_path / "out" / "assets"
    assert json.loads((assets / "model_config.json").read_text())["variant"] == "ftp1"
    assert (
        assets / "normalization" / "TinyGripper_Train" / "independent_norm_stats_all_t0_zscore.json"
    ).exists()


def test_t3_to_our_checkpoint(shared_reference, tmp_path):
    fixture = shared_reference / "t3_fixtures" / "tiny_a"
    done = _run("t3", str(fixture / "checkpoint"), str(tmp_path / "t3"))
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "t3" / "params").is_dir()


def test_bad_source_is_a_clear_error(tmp_path):
    done = _run("ftp1", str(tmp_path / "nope"), str(tmp_path / "out"))
    assert done.returncode != 0
    assert "nope" in done.stderr
