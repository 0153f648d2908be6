"""Per-kernel summary of a ``jax.profiler`` trace, read from its perfetto JSON (no TensorBoard needed).

``jax.profiler.trace(DIR, create_perfetto_trace=True)`` writes ``DIR/plugins/profile/<run>/perfetto_trace.json.gz``
(Chrome trace-event JSON). Device work is recognised as:

- GPU: every complete event (``"ph": "X"``) on a thread named ``Stream ...`` of a process named ``/device:...``
  (the CUDA kernels and memcpys the profiler recorded);
- CPU (no such stream): every complete event that carries an ``hlo_op`` argument (XLA's CPU thunks), except the
  ``end: ...`` markers and thunks that enclose others (``while``, ``call``: their body's thunks are counted).

Kernels are attributed to host annotation windows: a benchmark wraps each timed call in
``jax.profiler.TraceAnnotation(f"{prefix}{name}")`` and blocks on its result inside, so every kernel that call
launched runs inside that window. ``summarize`` returns, per name: the number of calls, kernels and kernel time per
call, and the kernels that took the most time.

    python -m ftp1_jax.tools.trace_summary DIR [--prefix bench_]
"""

from __future__ import annotations

import argparse
import bisect
import collections
import gzip
import json
import pathlib
import sys
from typing import Any

ANNOTATION_PREFIX = "bench_"


def find_perfetto_trace(trace_dir: str | pathlib.Path) -> pathlib.Path:
    """The newest ``perfetto_trace.json.gz`` under ``trace_dir`` (searched recursively)."""
    root = pathlib.Path(trace_dir)
    found = sorted(root.rglob("perfetto_trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise FileNotFoundError(
            f"no perfetto_trace.json.gz under {root}; expected the output of "
            "jax.profiler.trace(DIR, create_perfetto_trace=True)"
        )
    return found[-1]


def load_events(path: str | pathlib.Path) -> list[dict[str, Any]]:
    """The ``traceEvents`` list of a (gzipped or plain) Chrome trace-event JSON file."""
    path = pathlib.Path(path)
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as f:
        payload = json.load(f)
    events = payload.get("traceEvents") if isinstance(payload, dict) else payload
    if not isinstance(events, list):
        raise ValueError(f"{path}: expected a trace-event JSON (a list or a dict with 'traceEvents')")
    return events


def device_events(events: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], str]:
    """The device work of a trace and how it was found (``"gpu_streams"`` or ``"cpu_hlo_ops"``); see the module
    docstring. Each returned event has ``ts`` and ``dur`` in microseconds."""
    process_names: dict[Any, str] = {}
    thread_names: dict[tuple[Any, Any], str] = {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            process_names[e.get("pid")] = str(e.get("args", {}).get("name", ""))
        elif e.get("ph") == "M" and e.get("name") == "thread_name":
            thread_names[(e.get("pid"), e.get("tid"))] = str(e.get("args", {}).get("name", ""))
    streams = {
        key
        for key, name in thread_names.items()
        if name.startswith("Stream") and process_names.get(key[0], "").startswith("/device:")
    }
    complete = [e for e in events if e.get("ph") == "X" and "ts" in e and "dur" in e]
    if streams:
        return [e for e in complete if (e.get("pid"), e.get("tid")) in streams], "gpu_streams"
    ops = [
        e
        for e in complete
        if "hlo_op" in (e.get("args") or {}) and not str(e.get("name", "")).startswith("end: ")
    ]
    return _leaves(ops), "cpu_hlo_ops"


def _leaves(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Drop events that enclose the next event of their thread (a CPU ``while`` / ``call`` thunk around its body),
    so that time is not counted twice."""
    by_thread: dict[tuple[Any, Any], list[dict[str, Any]]] = collections.defaultdict(list)
    for e in events:
        by_thread[(e.get("pid"), e.get("tid"))].append(e)
    out = []
    for thread in by_thread.values():
        thread.sort(key=lambda e: float(e["ts"]))
        for e, nxt in zip(thread, [*thread[1:], None]):
            if nxt is None or float(nxt["ts"]) >= float(e["ts"]) + float(e["dur"]):
                out.append(e)
    return out


def annotation_windows(
    events: list[dict[str, Any]], prefix: str = ANNOTATION_PREFIX
) -> dict[str, list[tuple]]:
    """Host annotations whose name starts with ``prefix``: {name without prefix: [(start_us, end_us), ...]}."""
    out: dict[str, list[tuple[float, float]]] = collections.defaultdict(list)
    for e in events:
        # the trace viewer shortens "a:b" names to "b" and keeps the full one as args.long_name
        name = str((e.get("args") or {}).get("long_name") or e.get("name", ""))
        if e.get("ph") == "X" and name.startswith(prefix):
            start = float(e["ts"])
            out[name[len(prefix) :]].append((start, start + float(e["dur"])))
    return {k: sorted(v) for k, v in out.items()}


def summarize(trace: str | pathlib.Path, *, prefix: str = ANNOTATION_PREFIX, top: int = 10) -> dict[str, Any]:
    """Per annotated name: ``calls``, ``kernels_per_call``, ``kernel_ms_per_call`` (summed kernel durations) and
    ``top`` kernels by total time (``name``, ``count_per_call``, ``ms_per_call``). ``trace``: a trace folder or a
    perfetto JSON file. Also ``source`` (how device work was found) and ``file``."""
    path = pathlib.Path(trace)
    path = find_perfetto_trace(path) if path.is_dir() else path
    events = load_events(path)
    kernels, source = device_events(events)
    windows = annotation_windows(events, prefix)
    if not windows:
        raise ValueError(f"{path}: no host annotation named {prefix}<name>; wrap each timed call in one")
    kernels = sorted(kernels, key=lambda e: float(e["ts"]))
    starts = [float(e["ts"]) for e in kernels]
    result: dict[str, Any] = {"file": str(path), "source": source, "pieces": {}}
    for name, spans in windows.items():
        count = 0
        total_us = 0.0
        by_kernel: dict[str, list[float]] = collections.defaultdict(lambda: [0, 0.0])
        for lo, hi in spans:
            i = bisect.bisect_left(starts, lo)
            while i < len(kernels) and starts[i] <= hi:
                e = kernels[i]
                dur = float(e["dur"])
                count += 1
                total_us += dur
                slot = by_kernel[str(e.get("name", "?"))]
                slot[0] += 1
                slot[1] += dur
                i += 1
        calls = len(spans)
        ranked = sorted(by_kernel.items(), key=lambda kv: -kv[1][1])[:top]
        result["pieces"][name] = {
            "calls": calls,
            "kernels_per_call": count / calls,
            "kernel_ms_per_call": total_us / calls / 1e3,
            "top": [
                {"name": k, "count_per_call": n / calls, "ms_per_call": us / calls / 1e3}
                for k, (n, us) in ranked
            ],
        }
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trace", help="a jax.profiler trace folder, or a perfetto_trace.json(.gz) file")
    p.add_argument("--prefix", default=ANNOTATION_PREFIX, help="annotation name prefix of the timed calls")
    p.add_argument("--top", type=int, default=10)
    a = p.parse_args(argv)
    print(json.dumps(summarize(a.trace, prefix=a.prefix, top=a.top), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
