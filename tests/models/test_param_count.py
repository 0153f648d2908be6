"""Full-size models are constructible abstractly and have exactly openpi's parameter counts."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from ftp1_jax.conversion import openpi as openpi_conv
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.loading import param_shapes


@pytest.mark.parametrize(
    ("name", "expected", "ref"),
    [
        ("pi05_base", 3353433872, "openpi_pi05_params.json"),
        ("pi0_base", 3238048528, "openpi_pi0_params.json"),
    ],
)
def test_full_size_counts_and_shapes_match_openpi(shared_reference, name, expected, ref):
    shapes = param_shapes(get_model_config(name))
    assert sum(int(np.prod(s.shape)) for s in shapes.values()) == expected
    openpi_tree = json.loads((shared_reference / ref).read_text())
    # Every openpi leaf converts onto one of ours with the same shape (the importer's rule table covers the tree).
    source = {k.removeprefix("params/"): np.empty(0) for k in openpi_tree}
    for key, meta in openpi_tree.items():
        decision = openpi_conv.RULES(key.removeprefix("params/"))
        assert decision is not None, key
        assert tuple(shapes[decision.path].shape) == tuple(meta["shape"]), key
    assert len(source) == len(shapes)


def test_param_count_cli_prints_total_last():
    done = subprocess.run(
        [sys.executable, "-m", "ftp1_jax.tools.param_count", "pi05_base"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "3353433872"
