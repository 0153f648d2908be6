#!/usr/bin/env python
"""Tables (markdown) and plots of the sim research results (``results/sim_research/*.json``).

    python scripts/experiments/sim_report.py [--results DIR] [--plots DIR]

Per arm and task, the episodes of all seeds are pooled: successes / episodes with a 95 % Wilson interval, and
the spread of the per-seed rates. Two arms differ "outside the intervals" when their intervals do not overlap.
The last line is one JSON object with every pooled number. Plots need matplotlib (``pip install -e .[plot]``);
without it the tables are still printed and ``plots`` is empty.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

from ftp1_jax.tools import plotting

REPO = pathlib.Path(__file__).resolve().parents[2]
SIX_TASKS = ("insert_hole", "insert_tube", "pull_out_key", "lift_can", "put_bottle", "wipe_board")
EXP1_ARMS = ("exp1_pi05", "exp1_tactile_vla", "exp1_ftp_pi05", "exp1_ftp1")
EXP2_ARMS = ("exp2_ftp1", "exp2_ftp_pi05", "exp2_ntp1")
EXP2_DEMOS = (20, 50)
CPU_ARMS = ("cpu_lift_pi05", "cpu_lift_tactile_vla", "cpu_lift_ftp_pi05", "cpu_lift_ftp1")
# The one-call GPU runs (configs/experiments/sim_research.toml, gpu0-gpu3): title, tasks, arms.
GPU_TABLES = (
    (
        "GPU, six tasks, 9 runs in one call (batch 64, 2,500 steps planned)",
        SIX_TASKS,
        ("gpu0_pi05", "gpu0_tactile_vla", "gpu0_ftp_pi05"),
    ),
    (
        "GPU, six tasks, 3 runs in one call (batch 128, 4,000 steps planned)",
        SIX_TASKS,
        ("gpu1_pi05", "gpu1_tactile_vla", "gpu1_ftp_pi05"),
    ),
    (
        "GPU, lift_can + wipe_board, 6 runs in one call (batch 64, 2,000 steps)",
        ("lift_can", "wipe_board"),
        ("gpu2_pi05", "gpu2_ftp_pi05"),
    ),
    (
        "GPU, lift_can at CPU scale (toy recipe), 3 runs in one call (batch 16, 4,000 steps planned)",
        ("lift_can",),
        ("gpu3_lift_tactile_vla",),
    ),
)
# Experiment 2 at CPU scale, by demonstrations of the unseen sensor: its arms.
CPU_EXP2_ARMS = {
    20: ("cpu_exp2_ftp1_n20", "cpu_exp2_ftp1_backbone_n20", "cpu_exp2_ntp1_n20", "cpu_exp2_ftp_pi05_n20"),
    50: ("cpu_exp2_ftp1_n50", "cpu_exp2_ntp1_n50"),
}


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of k successes in n trials."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, mid - half), min(1.0, mid + half))


def load(results: pathlib.Path) -> dict[str, dict]:
    """{id: record} of every result JSON (the packed exports and schedule summaries are not results)."""
    out = {}
    for p in sorted(results.glob("*.json")):
        rec = json.loads(p.read_text())
        if "id" in rec:
            out[rec["id"]] = rec
    return out


def pool(records: list[dict]) -> dict:
    """Pool the per-task episodes of several seeds of one arm: {task: {k, n, rate, ci95, seed_rates}, "mean": ...}."""
    tasks: dict[str, dict] = {}
    for r in records:
        for task, t in r.get("tasks", {}).items():
            e = tasks.setdefault(task, {"k": 0, "n": 0, "seed_rates": [], "failures": {}})
            e["k"] += t["successes"]
            e["n"] += t["episodes"]
            e["seed_rates"].append(t["success_rate"])
            for reason, c in t.get("failure_reasons", {}).items():
                e["failures"][reason] = e["failures"].get(reason, 0) + c
    for e in tasks.values():
        e["rate"] = e["k"] / max(e["n"], 1)
        e["ci95"] = wilson(e["k"], e["n"])
    k = sum(e["k"] for e in tasks.values())
    n = sum(e["n"] for e in tasks.values())
    mean = {
        "k": k,
        "n": n,
        "rate": sum(e["rate"] for e in tasks.values()) / max(len(tasks), 1),
        "ci95": wilson(k, n),
        "seeds": len(records),
        "steps": sorted({r["steps"] for r in records if "steps" in r}),
        "planned_steps": max((r.get("planned_steps", 0) for r in records), default=0),
    }
    return {"tasks": tasks, "mean": mean}


def arm_records(res: dict[str, dict], arm: str) -> list[dict]:
    return [r for i, r in sorted(res.items()) if r.get("run") == arm and "tasks" in r]


def cell(e: dict | None) -> str:
    if not e or not e["n"]:
        return "–"
    lo, hi = e["ci95"]
    return f"{e['rate']:.2f} ({lo:.2f}-{hi:.2f})"


def steps_cell(mean: dict) -> str:
    """The training steps of a pooled row's seeds: "4000", "1500-1750 of 2500" (stopped early), "–" (a baseline)."""
    steps, planned = mean.get("steps", []), mean.get("planned_steps", 0)
    if not steps:
        return "–"
    done = f"{steps[0]}" if steps[0] == steps[-1] else f"{steps[0]}-{steps[-1]}"
    return done if steps[0] >= planned else f"{done} of {planned}"


def table(rows: dict[str, dict], tasks: list[str], title: str) -> list[str]:
    out = [
        f"**{title}**",
        "",
        "| arm | seeds | steps | " + " | ".join(tasks) + " | mean |",
        "|---" * (len(tasks) + 4) + "|",
    ]
    for arm, p in rows.items():
        cells = [cell(p["tasks"].get(t)) for t in tasks]
        out.append(
            f"| {arm} | {p['mean'].get('seeds', 0)} | {steps_cell(p['mean'])} | "
            + " | ".join(cells)
            + f" | {cell(p['mean'])} |"
        )
    return [*out, ""]


def separated(a: dict, b: dict) -> bool:
    """True when the two 95 % intervals do not overlap."""
    return a["ci95"][1] < b["ci95"][0] or b["ci95"][1] < a["ci95"][0]


def differences(rows: dict[str, dict], tasks: list[str]) -> list[str]:
    names = list(rows)
    out = []
    for i, x in enumerate(names):
        for y in names[i + 1 :]:
            for t in [*tasks, "mean"]:
                ex = rows[x]["mean"] if t == "mean" else rows[x]["tasks"].get(t)
                ey = rows[y]["mean"] if t == "mean" else rows[y]["tasks"].get(t)
                if ex and ey and ex["n"] and ey["n"] and separated(ex, ey):
                    hi, lo = (x, y) if ex["rate"] > ey["rate"] else (y, x)
                    out.append(f"- {t}: {hi} > {lo} outside the intervals")
    return out or ["- no difference lies outside the 95 % intervals"]


def baseline_rows(res: dict[str, dict], name: str) -> dict[str, dict]:
    out = {}
    for i, r in sorted(res.items()):
        if i.startswith(f"baseline_{name}_"):
            out[r["policy"]] = pool([r]) | {}
    return out


def task_rows(baselines: dict[str, dict], tasks: tuple[str, ...] | list[str]) -> dict[str, dict]:
    """Pooled baseline rows cut to ``tasks`` (for the tables of fewer tasks): cells and a mean over those tasks."""
    out = {}
    for name, p in baselines.items():
        cells = {t: p["tasks"][t] for t in tasks if t in p["tasks"]}
        if cells:
            k, n = sum(e["k"] for e in cells.values()), sum(e["n"] for e in cells.values())
            rate = sum(e["rate"] for e in cells.values()) / len(cells)
            out[name] = {
                "tasks": cells,
                "mean": {"k": k, "n": n, "rate": rate, "ci95": wilson(k, n), "seeds": 1},
            }
    return out


def plot(path: pathlib.Path, groups: dict[str, dict], tasks: list[str], title: str) -> str | None:
    """A grouped bar chart with the intervals; None without matplotlib."""
    plt = plotting.pyplot()
    if plt is None:
        return None
    cols = [*tasks, "mean"]
    fig, ax = plt.subplots(figsize=(1.4 * len(cols) + 2, 3.2))
    w = 0.8 / max(len(groups), 1)
    for gi, (arm, p) in enumerate(groups.items()):
        es = [
            p["mean"] if c == "mean" else p["tasks"].get(c, {"rate": 0, "ci95": (0, 0), "n": 0}) for c in cols
        ]
        xs = [ci + gi * w for ci in range(len(cols))]
        rates = [e["rate"] for e in es]
        ax.bar(xs, rates, w, yerr=plotting.ci_error_bars(es, rate="rate"), capsize=2, label=arm)
    ax.set_xticks([ci + w * (len(groups) - 1) / 2 for ci in range(len(cols))], cols, rotation=20, fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_ylabel("success (95 % CI)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    plotting.save_figure(fig, path)
    plt.close(fig)
    return str(path)


def report(results: pathlib.Path, plots: pathlib.Path | None) -> tuple[list[str], dict]:
    """Markdown lines and the JSON summary of every experiment that has results."""
    res = load(results)
    lines: list[str] = []
    summary: dict = {"plots": []}
    six = list(SIX_TASKS)
    exp1 = {a: pool(arm_records(res, a)) for a in EXP1_ARMS if arm_records(res, a)}
    base6 = baseline_rows(res, "six")
    if exp1 or base6:
        lines += table(
            {**exp1, **base6}, six, "Experiment 1 / six-task policy: success, pooled over seeds (95 % CI)"
        )
        if len(exp1) > 1:
            lines += ["Differences outside the intervals:", *differences(exp1, six), ""]
        summary["exp1"] = exp1
        summary["baselines_six"] = base6
        if plots and exp1:
            p = plot(plots / "exp1.png", exp1, six, "Experiment 1: which architecture uses touch")
            if p:
                summary["plots"].append(p)
    summary["gpu"] = {}
    for title, tasks, arms in GPU_TABLES:
        rows = {a: pool(arm_records(res, a)) for a in arms if arm_records(res, a)}
        if rows:
            lines += table({**rows, **task_rows(base6, tasks)}, list(tasks), title)
            if len(rows) > 1:
                lines += ["Differences outside the intervals:", *differences(rows, list(tasks)), ""]
            summary["gpu"].update(rows)
    cpu = {a: pool(arm_records(res, a)) for a in CPU_ARMS if arm_records(res, a)}
    if cpu:
        lines += table(
            {**cpu, **task_rows(base6, ["lift_can"])},
            ["lift_can"],
            "Experiment 1 at CPU scale: lift_can (toy recipe, 4,000 steps)",
        )
        if len(cpu) > 1:
            lines += ["Differences outside the intervals:", *differences(cpu, ["lift_can"]), ""]
        summary["cpu_lift"] = cpu
    for demos, arms in CPU_EXP2_ARMS.items():
        cpu2 = {a: pool(arm_records(res, a)) for a in arms if arm_records(res, a)}
        if not cpu2:
            continue
        lines += table(
            {**cpu2, **task_rows(baseline_rows(res, "unseen"), ["lift_can"])},
            ["lift_can"],
            f"Experiment 2 at CPU scale: lift_can with SimOptical2 pads (unseen in pretraining), {demos} demonstrations",
        )
        if len(cpu2) > 1:
            lines += ["Differences outside the intervals:", *differences(cpu2, ["lift_can"]), ""]
        summary.setdefault("cpu_exp2", {}).update(cpu2)
    exp2 = {}
    unseen = ["lift_can", "pull_out_key", "insert_hole"]
    for n in EXP2_DEMOS:
        for arm in EXP2_ARMS:
            recs = arm_records(res, f"{arm}_n{n}")
            if recs:
                exp2[f"{arm}_n{n}"] = pool(recs)
    if exp2:
        base_u = baseline_rows(res, "unseen")
        lines += table(
            {**exp2, **base_u}, unseen, "Experiment 2: an unseen sensor (SimOptical2), by demonstrations"
        )
        if len(exp2) > 1:
            lines += ["Differences outside the intervals:", *differences(exp2, unseen), ""]
        summary["exp2"] = exp2
        if plots:
            p = plot(plots / "exp2.png", exp2, unseen, "Experiment 2: unseen sensor, 20 / 50 demonstrations")
            if p:
                summary["plots"].append(p)
    return lines, summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", type=pathlib.Path, default=REPO / "results" / "sim_research")
    ap.add_argument("--plots", type=pathlib.Path, default=None, help="write exp1.png / exp2.png here")
    a = ap.parse_args(argv)
    lines, summary = report(a.results, a.plots)
    print("\n".join(lines) if lines else f"no results in {a.results}")
    print(json.dumps(summary, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
