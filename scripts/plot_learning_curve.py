#!/usr/bin/env python
"""Plot a run's learning curve: simulator success rate (95 % Wilson interval) and training loss against step.

    python scripts/plot_learning_curve.py RUN_DIR/metrics.jsonl --out curve.png

Reads the ``{"step", "eval": {task: {...}}}`` records that ``eval.every`` writes and the interval losses.
Needs matplotlib (``pip install -e ".[plot]"``).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from ftp1_jax.tools import plotting


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("metrics", type=pathlib.Path, help="a run's metrics.jsonl")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("learning_curve.png"))
    a = p.parse_args(argv)
    plt = plotting.pyplot()
    if plt is None:
        print(f"error: {plotting.MISSING}", file=sys.stderr)
        return 2
    if not a.metrics.is_file():
        print(f"error: {a.metrics} does not exist", file=sys.stderr)
        return 2
    records = [json.loads(line) for line in a.metrics.read_text().splitlines() if line.strip()]
    evals = [r for r in records if "eval" in r]
    losses = [(r["step"], r["loss"]) for r in records if "loss" in r]
    if not evals:
        print(f"error: {a.metrics} has no eval records (train with --eval.every=N)", file=sys.stderr)
        return 2
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for task in sorted({t for r in evals for t in r["eval"]}):
        pts = [(r["step"], r["eval"][task]) for r in evals if task in r["eval"]]
        steps = [s for s, _ in pts]
        rate = [e["success_rate"] for _, e in pts]
        n = pts[-1][1]["episodes"]
        yerr = plotting.ci_error_bars([e for _, e in pts])
        ax.errorbar(steps, rate, yerr=yerr, marker="o", capsize=3, label=f"{task} ({n} episodes)")
    ax.set_xlabel("training step")
    ax.set_ylabel("success rate (95 % CI)")
    ax.set_ylim(0, 1)
    ax.legend(loc="upper left")
    if losses:
        ax2 = ax.twinx()
        ax2.plot(*zip(*losses), color="grey", alpha=0.5, label="loss")
        ax2.set_ylabel("training loss", color="grey")
        ax2.set_yscale("log")
    print(f"saved {plotting.save_figure(fig, a.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
