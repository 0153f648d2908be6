"""The perfetto-trace kernel summary, the XLA flag presets and the benchmark statistics, on hand-made inputs."""

from __future__ import annotations

import gzip
import json

import numpy as np
import pytest

from ftp1_jax.tools import xla_flags
from ftp1_jax.tools.bench import latency_stats
from ftp1_jax.tools.bench import mfu
from ftp1_jax.tools.bench import tile_batch
from ftp1_jax.tools.trace_summary import summarize


def _meta(pid, tid, process, thread):
    return [
        {"ph": "M", "pid": pid, "name": "process_name", "args": {"name": process}},
        {"ph": "M", "pid": pid, "tid": tid, "name": "thread_name", "args": {"name": thread}},
    ]


def _x(pid, tid, ts, dur, name, **args):
    e = {"ph": "X", "pid": pid, "tid": tid, "ts": ts, "dur": dur, "name": name}
    if args:
        e["args"] = args
    return e


def _write(tmp_path, events):
    folder = tmp_path / "plugins" / "profile" / "run1"
    folder.mkdir(parents=True)
    with gzip.open(folder / "perfetto_trace.json.gz", "wt") as f:
        json.dump({"displayTimeUnit": "ns", "traceEvents": events}, f)
    return tmp_path


def test_gpu_stream_kernels_are_counted_per_annotated_call(tmp_path):
    events = [*_meta(1, 10, "/host:CPU", "python"), *_meta(2, 20, "/device:GPU:0", "Stream #13(Compute)")]
    events += _meta(2, 21, "/device:GPU:0", "XLA Ops")  # derived line: must not be counted
    # two calls of "steps" (3 kernels each), one of "prefix" (2 kernels); a kernel outside every window
    events += [
        _x(1, 10, 0, 100, "steps", long_name="bench_steps"),
        _x(1, 10, 200, 100, "bench_steps"),
        _x(1, 10, 400, 50, "bench_prefix"),
    ]
    for base in (0, 200):
        events += [
            _x(2, 20, base + 10, 5, "gemm"),
            _x(2, 20, base + 20, 3, "fusion.1"),
            _x(2, 20, base + 30, 3, "gemm"),
        ]
        events += [_x(2, 21, base + 10, 30, "xla_op_line")]
    events += [_x(2, 20, 410, 20, "conv"), _x(2, 20, 420, 10, "gemm"), _x(2, 20, 1000, 7, "late")]
    s = summarize(_write(tmp_path, events))
    assert s["source"] == "gpu_streams"
    steps, prefix = s["pieces"]["steps"], s["pieces"]["prefix"]
    assert steps["calls"] == 2 and steps["kernels_per_call"] == 3
    assert steps["kernel_ms_per_call"] == pytest.approx(11e-3)
    assert steps["top"][0] == {"name": "gemm", "count_per_call": 2.0, "ms_per_call": pytest.approx(8e-3)}
    assert prefix["calls"] == 1 and prefix["kernels_per_call"] == 2
    assert prefix["kernel_ms_per_call"] == pytest.approx(30e-3)


def test_cpu_thunks_count_leaves_only(tmp_path):
    events = [*_meta(1, 10, "/host:CPU", "python"), *_meta(1, 11, "/host:CPU", "worker")]
    events += [_x(1, 10, 0, 100, "bench_sample")]
    events += [
        _x(1, 11, 5, 60, "while.2", hlo_op="while.2"),  # encloses the two body thunks
        _x(1, 11, 10, 20, "dot.1", hlo_op="dot.1"),
        _x(1, 11, 31, 1, "end: dot.1"),
        _x(1, 11, 40, 10, "add.3", hlo_op="add.3"),
        _x(1, 11, 70, 5, "PjitFunction"),  # host bookkeeping: no hlo_op
    ]
    s = summarize(_write(tmp_path, events))
    assert s["source"] == "cpu_hlo_ops"
    piece = s["pieces"]["sample"]
    assert piece["kernels_per_call"] == 2
    assert piece["kernel_ms_per_call"] == pytest.approx(30e-3)
    assert [k["name"] for k in piece["top"]] == ["dot.1", "add.3"]


def test_missing_trace_and_annotations_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="perfetto_trace"):
        summarize(tmp_path)
    with pytest.raises(ValueError, match="bench_"):
        summarize(_write(tmp_path, [_x(1, 1, 0, 5, "x", hlo_op="x")]))


def test_command_buffer_presets(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    value = xla_flags.set_xla_flags("off", "--xla_gpu_autotune_level=0")
    assert value == "--xla_dump_to=/tmp/x --xla_gpu_enable_command_buffer= --xla_gpu_autotune_level=0"
    monkeypatch.delenv("XLA_FLAGS")
    assert xla_flags.set_xla_flags("default") == ""
    assert "XLA_FLAGS" not in __import__("os").environ
    assert xla_flags.command_buffer_flag("while").endswith("WHILE,CONDITIONAL")
    with pytest.raises(ValueError, match="preset"):
        xla_flags.command_buffer_flag("graphs")


def test_latency_stats_mfu_and_tiling():
    stats = latency_stats([0.001, 0.002, 0.003, 0.004])
    assert stats["median_ms"] == pytest.approx(2.5) and stats["min_ms"] == pytest.approx(1.0)
    assert stats["p90_ms"] == pytest.approx(3.7)
    assert mfu(989e12 * 0.5, 1.0) == pytest.approx(0.5)
    tiled = tile_batch({"a": np.arange(3)[None], "b": np.ones((1, 2, 2))}, 4)
    assert tiled["a"].shape == (4, 3) and np.array_equal(tiled["a"][3], np.arange(3))
    with pytest.raises(ValueError, match="leading batch axis of 1"):
        tile_batch({"a": np.ones((2, 3))}, 4)
    with pytest.raises(ValueError, match="no timings"):
        latency_stats([])
