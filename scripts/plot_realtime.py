#!/usr/bin/env python
"""Plot ``scripts/eval_realtime.py``'s results: success (95 % interval) and boundary jump against delay per
execution mode, and the commanded wrist height / gripper of the first episode under naive and RTC execution.

    python scripts/plot_realtime.py runs/realtime/results.json [--also OTHER/results.json] --out realtime.png
        [--traces runs/realtime/traces.json --trace-delay 4 --trace-out trace.png]

Needs matplotlib (``pip install -e ".[plot]"``).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from ftp1_jax.tools import plotting

ORDER = ("sync", "naive", "rtc", "rtc_ones", "rtc_train")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("results", type=pathlib.Path, help="a results.json of eval_realtime.py")
    p.add_argument(
        "--also", type=pathlib.Path, action="append", default=[], help="another results.json (repeatable)"
    )
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("realtime.png"))
    p.add_argument("--traces", type=pathlib.Path, default=None, help="a traces.json of eval_realtime.py")
    p.add_argument("--trace-delay", type=int, default=4)
    p.add_argument("--trace-out", type=pathlib.Path, default=pathlib.Path("realtime_trace.png"))
    a = p.parse_args(argv)
    plt = plotting.pyplot()
    if plt is None:
        print(f"error: {plotting.MISSING}", file=sys.stderr)
        return 2
    rows = []
    for path in [a.results, *a.also]:
        if not path.is_file():
            print(f"error: {path} does not exist", file=sys.stderr)
            return 2
        rows += json.loads(path.read_text())["rows"]
    by_label: dict[str, list[dict]] = {}
    for r in rows:
        by_label.setdefault(r["label"], []).append(r)
    # naive at d = 0 is sync by construction
    if "naive" in by_label and "sync" in by_label:
        by_label["naive"] += [r for r in by_label["sync"] if r["delay"] == 0]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    for label in [x for x in ORDER if x in by_label] + [x for x in by_label if x not in ORDER]:
        rs = sorted(by_label[label], key=lambda r: r["delay"])
        d = [r["delay"] for r in rs]
        sr = [r["success_rate"] for r in rs]
        ax1.errorbar(d, sr, yerr=plotting.ci_error_bars(rs), marker="o", capsize=3, label=label)
        ax2.plot(d, [r["smoothness"]["boundary_wrist_jump_mm"] for r in rs], marker="o", label=label)
    ax1.set(xlabel="inference delay d (control steps, 40 ms)", ylabel="success rate (95 % CI)")
    ax2.set(xlabel="inference delay d (control steps, 40 ms)", ylabel="wrist jump at chunk boundaries (mm)")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    print(f"wrote {plotting.save_figure(fig, a.out)}")
    if a.traces is not None:
        traces = json.loads(a.traces.read_text())
        fig, axes = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True)
        for label in ("naive", "rtc", "rtc_ones"):
            tr = traces.get(f"{label}_d{a.trace_delay}")
            if tr is None:
                continue
            c = tr["commands"]
            t = range(len(c))
            (line,) = axes[0].plot(t, [1e3 * x[2] for x in c], label=label)
            axes[1].plot(t, [1e3 * x[3] for x in c], color=line.get_color(), label=label)
            for s in tr["switches"][1:]:
                axes[0].axvline(s, color=line.get_color(), alpha=0.15)
        axes[0].set(ylabel="commanded wrist z (mm)", title=f"first episode, d = {a.trace_delay}")
        axes[1].set(xlabel="control step", ylabel="commanded opening (mm)")
        for ax in axes:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        print(f"wrote {plotting.save_figure(fig, a.trace_out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
