"""scripts/experiments/sim_report.py: the one-call GPU tables, their steps column and their baseline cells."""

from __future__ import annotations

import importlib.util
import json
import pathlib

REPORT = pathlib.Path(__file__).resolve().parents[2] / "scripts" / "experiments" / "sim_report.py"


def _report_module():
    spec = importlib.util.spec_from_file_location("sim_report", REPORT)
    rep = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rep)
    return rep


def _write(folder: pathlib.Path, rid: str, run: str, cells: dict[str, tuple[int, int]], **extra) -> None:
    tasks = {t: {"successes": k, "episodes": n, "success_rate": k / n} for t, (k, n) in cells.items()}
    (folder / f"{rid}.json").write_text(json.dumps({"id": rid, "run": run, "tasks": tasks, **extra}))


def test_gpu_table_pools_two_tasks_marks_early_stops_and_cuts_the_baselines(tmp_path):
    rep = _report_module()
    for seed, (k_lift, steps) in enumerate(((10, 2000), (20, 1750))):
        _write(
            tmp_path,
            f"gpu2_pi05__seed{seed}",
            "gpu2_pi05",
            {"lift_can": (k_lift, 50), "wipe_board": (1, 50)},
            steps=steps,
            planned_steps=2000,
        )
    _write(
        tmp_path,
        "gpu2_ftp_pi05__seed0",
        "gpu2_ftp_pi05",
        {"lift_can": (1, 100), "wipe_board": (0, 100)},
        steps=2000,
        planned_steps=2000,
    )
    six = {t: (50, 100) for t in rep.SIX_TASKS} | {"wipe_board": (0, 100)}
    _write(tmp_path, "baseline_six_expert_notouch", "", six, policy="expert_notouch")
    lines, summary = rep.report(tmp_path, plots=None)

    pooled = summary["gpu"]["gpu2_pi05"]
    assert (pooled["tasks"]["lift_can"]["k"], pooled["tasks"]["lift_can"]["n"]) == (30, 100)
    assert (pooled["mean"]["k"], pooled["mean"]["n"]) == (32, 200)
    assert pooled["mean"]["steps"] == [1750, 2000] and pooled["mean"]["planned_steps"] == 2000
    title = next(i for i, line in enumerate(lines) if line.startswith("**GPU, lift_can + wipe_board"))
    header, _, *rows = lines[title + 2 :]
    assert header == "| arm | seeds | steps | lift_can | wipe_board | mean |"
    assert rows[0].startswith("| gpu2_pi05 | 2 | 1750-2000 of 2000 | 0.30 (")
    assert rows[1].startswith("| gpu2_ftp_pi05 | 1 | 2000 | 0.01 (")
    # The baseline row has the two tasks' cells alone and their mean (0.50 and 0.00 -> 0.25), no steps.
    notouch = next(r for r in rows if r.startswith("| expert_notouch "))
    assert notouch.startswith("| expert_notouch | 1 | – | 0.50 (") and notouch.count("(") == 3
    assert "| 0.25 (" in notouch
    assert "- lift_can: gpu2_pi05 > gpu2_ftp_pi05 outside the intervals" in lines
    # No six-task GPU rows were written, so those tables are absent.
    assert not any(line.startswith("**GPU, six tasks") for line in lines)


def test_steps_cell():
    rep = _report_module()
    assert rep.steps_cell({"steps": [4000], "planned_steps": 4000}) == "4000"
    assert rep.steps_cell({"steps": [1000, 1500], "planned_steps": 4000}) == "1000-1500 of 4000"
    assert rep.steps_cell({"steps": [], "planned_steps": 0}) == "–"
