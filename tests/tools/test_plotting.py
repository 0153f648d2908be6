"""The plotting scripts' one matplotlib set-up (tools/plotting.py): optional matplotlib, interval bars, saving."""

from __future__ import annotations

import importlib.util
import json
import pathlib
import sys

import pytest

from ftp1_jax.tools import plotting

REPO = pathlib.Path(__file__).resolve().parents[2]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"{name}_under_test", REPO / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_interval_bars():
    points = [{"success_rate": 0.5, "ci95": [0.25, 0.75]}, {"success_rate": 1.0, "ci95": [0.5, 1.0]}]
    assert plotting.ci_error_bars(points) == [[0.25, 0.5], [0.25, 0.0]]
    assert plotting.ci_error_bars([{"rate": 0.2, "ci95": (0.0, 0.5)}], rate="rate") == [[0.2], [0.3]]


def test_save_figure_lays_out_makes_folders_and_writes_at_the_dpi(tmp_path):
    calls = []

    class Fig:
        def tight_layout(self):
            calls.append("layout")

        def savefig(self, path, dpi):
            calls.append(("save", dpi))
            pathlib.Path(path).write_bytes(b"png")

    out = plotting.save_figure(Fig(), tmp_path / "a" / "b" / "c.png")
    assert out == tmp_path / "a" / "b" / "c.png" and out.read_bytes() == b"png"
    assert calls == ["layout", ("save", 120)]


@pytest.mark.parametrize("name", ["plot_learning_curve", "plot_realtime"])
def test_scripts_import_and_say_what_is_missing_without_matplotlib(name, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    assert plotting.pyplot() is None
    data = tmp_path / "in.json"
    data.write_text(json.dumps({"rows": []}))
    assert _script(name).main([str(data), "--out", str(tmp_path / "x.png")]) == 2
    assert capsys.readouterr().err.strip() == f"error: {plotting.MISSING}"
    assert not (tmp_path / "x.png").exists()
