"""The matplotlib set-up of the plotting scripts (``scripts/plot_learning_curve.py``, ``scripts/plot_realtime.py``,
``scripts/experiments/sim_report.py``).

matplotlib is optional (``pip install -e ".[plot]"``): this module imports without it, and ``pyplot()`` says
whether it is there.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Mapping
from collections.abc import Sequence
from types import ModuleType
from typing import Any

MISSING = 'matplotlib is needed (pip install -e ".[plot]")'
DPI = 120


def pyplot() -> ModuleType | None:
    """``matplotlib.pyplot`` on the non-interactive Agg backend (files only, no display); None without
    matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def ci_error_bars(points: Sequence[Mapping[str, Any]], rate: str = "success_rate") -> list[list[float]]:
    """matplotlib ``yerr`` of N points with ``points[i][rate]`` and a 95 % interval ``points[i]["ci95"]`` (lo, hi):
    [[rate - lo] * N, [hi - rate] * N] (2, N)."""
    return [[p[rate] - p["ci95"][0] for p in points], [p["ci95"][1] - p[rate] for p in points]]


def save_figure(fig: Any, path: str | os.PathLike) -> pathlib.Path:
    """Lay ``fig`` out tightly and write it to ``path`` (PNG at ``DPI``), creating missing folders; returns the
    path."""
    path = pathlib.Path(path)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path
