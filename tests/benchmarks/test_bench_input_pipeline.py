"""benchmarks/bench_input_pipeline.py runs on the toy mixture and reports samples/s by worker count (not timed)."""

from __future__ import annotations

import importlib.util
import pathlib
import sys

BENCH = pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "bench_input_pipeline.py"


def test_bench_input_pipeline_reports_every_worker_count_against_the_in_process_base(capsys):
    spec = importlib.util.spec_from_file_location("bench_input_pipeline", BENCH)
    bench = importlib.util.module_from_spec(spec)
    sys.modules["bench_input_pipeline"] = bench
    spec.loader.exec_module(bench)
    out = bench.main(["--workers", "1", "--batch", "2", "--batches", "2", "--rounds", "2", "--warmup", "1"])
    assert out["data"] == "toy_sim (generated)" and out["batch"] == 2
    assert [r["workers"] for r in out["rows"]] == [0, 1]
    assert out["rows"][0]["speedup"] == 1.0
    for r in out["rows"]:
        assert len(r["rounds"]) == 2 and r["samples_per_s"] > 0
        assert r["speedup"] == round(r["samples_per_s"] / out["rows"][0]["samples_per_s"], 2)
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith('{"config": "ftp1_toy"')
