"""The mixture table tool: FTP-1's scales and final shares from the data on disk, and the pinned copy."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest

from ftp1_jax.data.errors import DataError
from ftp1_jax.data.mixture import count_steps
from ftp1_jax.data.mixture import load_mixture
from ftp1_jax.data.mixture import mixture_domains
from ftp1_jax.tools import mixture_table as tool


@pytest.fixture(scope="module")
def grouped_mixture(toy_config, tmp_path_factory) -> tuple[pathlib.Path, pathlib.Path]:
    """Three sources in two groups over the generated toy folders, plus one absent source."""
    mix = {
        "description": "test",
        "groups": {"Hands": {"share": 0.3, "alpha": 0.5}, "Grippers": {"share": 0.7, "alpha": 0.0}},
        "sources": [
            {
                "name": "Dex",
                "path": "ToyBimanualDex",
                "group": "Hands",
                "sensors": ["XelaUSkin"],
                "tactile_types": ["matrix"],
                "sample_scale": None,
                "final_percentage": None,
            },
            {
                "name": "GripA",
                "path": "ToyGripper",
                "group": "Grippers",
                "sensors": ["GelSightMini"],
                "tactile_types": ["image"],
                "sample_scale": None,
                "final_percentage": None,
            },
            {"name": "GripB", "path": "ToyGripper", "group": "Grippers", "sample_scale": 0.5},
            {"name": "Absent", "path": "NotOnDisk", "group": "Hands", "sample_scale": None},
        ],
    }
    path = tmp_path_factory.mktemp("mix") / "grouped.json"
    path.write_text(json.dumps(mix))
    return path, pathlib.Path(toy_config.root)


def test_missing_source_is_an_error_naming_it(grouped_mixture):
    path, root = grouped_mixture
    with pytest.raises(DataError, match=r"'Absent'.*NotOnDisk"):
        tool.mixture_table(load_mixture(str(path)), root)


def test_table_follows_ftp1_rule_and_shares(grouped_mixture):
    path, root = grouped_mixture
    rows = {r["name"]: r for r in tool.mixture_table(load_mixture(str(path)), root, skip_missing=True)}
    assert set(rows) == {"Dex", "GripA", "GripB"}
    dex, grip = count_steps(root / "ToyBimanualDex"), count_steps(root / "ToyGripper")
    total = dex + 2 * grip  # FTP-1's target total: all steps of the present sources
    # Hands: one member, gets the whole 0.3 share; Grippers (alpha 0): equal weights, GripA computed.
    np.testing.assert_allclose(rows["Dex"]["sample_scale"], total * 0.3 / dex)
    np.testing.assert_allclose(rows["GripA"]["sample_scale"], total * 0.7 / 2 / grip)
    assert rows["GripB"]["sample_scale"] == 0.5 and rows["GripB"]["scale_from"] == "pinned"
    assert rows["Dex"]["scale_from"] == "computed" and rows["Dex"]["steps"] == dex
    finals = {k: r["final_steps"] for k, r in rows.items()}
    want = {k: 100 * v / sum(finals.values()) for k, v in finals.items()}
    for k, r in rows.items():
        np.testing.assert_allclose(r["final_percentage"], want[k])
    scale = rows["Dex"]["sample_scale"]
    assert rows["Dex"]["entries"] == int(scale) + (scale - int(scale) >= 0.01)


def test_pinned_copy_reproduces_the_mixture(grouped_mixture, tmp_path, capsys):
    path, root = grouped_mixture
    out = tmp_path / "pinned.json"
    assert (
        tool.main(["--mixture", str(path), "--root", str(root), "--skip-missing", "--write", str(out)]) == 0
    )
    printed = capsys.readouterr().out
    assert "GripA" in printed and "computed" in printed and "pinned" in printed
    pinned = load_mixture(str(out))
    by_name = {s["name"]: s for s in pinned["sources"]}
    assert by_name["Absent"]["sample_scale"] is None  # absent sources stay as they were
    assert all(by_name[n]["final_percentage"] is not None for n in ("Dex", "GripA", "GripB"))
    pinned["sources"] = [s for s in pinned["sources"] if s["name"] != "Absent"]
    original = load_mixture(str(path))
    original["sources"] = [s for s in original["sources"] if s["name"] != "Absent"]
    got = {d.name: d.sample_scale for d in mixture_domains(pinned, root)}
    want = {d.name: d.sample_scale for d in mixture_domains(original, root)}
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-5)


def test_cli_reports_a_missing_folder(grouped_mixture, capsys):
    path, root = grouped_mixture
    assert tool.main(["--mixture", str(path), "--root", str(root)]) == 2
    assert "NotOnDisk" in capsys.readouterr().err
