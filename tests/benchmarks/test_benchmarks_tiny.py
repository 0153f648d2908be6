"""Every GPU benchmark runs on CPU with --tiny and prints what it promises (values checked, not timed).

bench_sample_gpu.py runs as a user runs it, a script in its own process. The others run one after another in one
more process (tests/benchmarks/run_benchmarks.py runs each as ``__main__``, as the interpreter would): each
process's start and imports cost seconds of CPU, and the compiled programs are each script's own either way.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]


def _env(xla_flags: str) -> dict[str, str]:
    """The environment of a benchmark process: one CPU device with ``xla_flags`` (the test session's, less its 8
    simulated devices); the compilation cache comes with the environment."""
    env = dict(os.environ)
    env.update(
        JAX_PLATFORMS="cpu",
        XLA_FLAGS=xla_flags,
        PYTHONPATH=os.pathsep.join([str(REPO / "src"), env.get("PYTHONPATH", "")]),
    )
    return env


def _last_json(stdout: str) -> tuple[dict, str]:
    return json.loads(stdout.strip().splitlines()[-1]), stdout


def _python(xla_flags: str, *argv: str | pathlib.Path, timeout: int) -> str:
    """``python *argv`` in the checkout with the environment of ``_env``; asserts it succeeds, returns its stdout."""
    done = subprocess.run(
        [sys.executable, *map(str, argv)],
        cwd=REPO,
        env=_env(xla_flags),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    return done.stdout


def run_benchmark(xla_flags: str, script: str, *args: str) -> tuple[dict, str]:
    """Run benchmarks/<script> --tiny as a script in its own process (see ``_env``); returns (its last line as
    JSON, its whole stdout)."""
    return _last_json(_python(xla_flags, f"benchmarks/{script}", "--tiny", *args, timeout=1800))


@pytest.fixture(scope="module")
def one_process(tmp_path_factory, single_device_xla_flags) -> tuple[dict, pathlib.Path]:
    """bench_infer_gpu, bench_rtc_gpu, bench_train_gpu and bench_train_e2e --tiny with the tests' arguments, one
    after another in one process (``run_benchmarks.py``, environment of ``_env``): ({script: {rc, stdout,
    error}}, the folder of their files)."""
    tmp = tmp_path_factory.mktemp("benchmarks")
    jobs = [
        ["bench_infer_gpu.py", ["--calls", "20", "--iters", "3", "--warmup", "1", "--unroll", "2"]],
        [
            "bench_rtc_gpu.py",
            [
                *("--iters", "3", "--warmup", "1", "--delay", "1", "--execute", "2"),
                "--out",
                str(tmp / "rtc.json"),
            ],
        ],
        [
            "bench_train_gpu.py",
            [
                *("--batch", "2", "--iters", "2", "--warmup", "1"),
                *("--remat-policy", "dots_with_no_batch_dims_saveable", "--attention", "einsum"),
            ],
        ],
        ["bench_train_e2e.py", ["--data-dir", str(tmp / "data")]],
    ]
    (tmp / "jobs.json").write_text(json.dumps(jobs))
    runner = REPO / "tests" / "benchmarks" / "run_benchmarks.py"
    _python(single_device_xla_flags, runner, tmp / "out.json", tmp / "jobs.json", timeout=3600)
    return json.loads((tmp / "out.json").read_text()), tmp


def shared_benchmark(one_process, script: str) -> tuple[dict, str]:
    """``script``'s run in ``one_process``: (its last line as JSON, its whole stdout)."""
    results, _ = one_process
    assert script in results, f"{script} did not run; the ones that did: {sorted(results)}"
    res = results[script]
    assert res["rc"] == 0, res["error"][-4000:]
    return _last_json(res["stdout"])


def _check_sampler_result(res: dict, batch: int, steps: int = 10) -> None:
    assert res["batch"] == batch and res["num_steps"] == steps
    for piece in ("prefix", "steps", "sample"):
        p = res[piece]
        assert p["compile_s"] > 0 and 0 < p["min_ms"] <= p["median_ms"] <= p["p90_ms"] <= p["p99_ms"]
        assert p["mfu"] == pytest.approx(p["analytic_flops"] / (p["median_ms"] / 1e3) / 989e12)
    assert res["sample"]["analytic_flops"] == pytest.approx(
        res["prefix"]["analytic_flops"] + res["steps"]["analytic_flops"]
    )
    assert res["chunks_per_s"] == pytest.approx(batch / (res["sample"]["median_ms"] / 1e3))
    assert res["step_ms"] == pytest.approx(res["steps"]["median_ms"] / steps)
    assert res["peak_memory_gib"] is None  # the CPU backend reports no memory stats


@pytest.mark.slow
def test_bench_sample_gpu_tiny_splits_the_sampler_and_summarises_the_trace(tmp_path, single_device_xla_flags):
    out, text = run_benchmark(
        single_device_xla_flags,
        "bench_sample_gpu.py",
        "--batch",
        "2",
        "--iters",
        "3",
        "--warmup",
        "1",
        "--trace",
        str(tmp_path),
    )
    assert out["preset"] == "ftp1_debug" and out["xla_flags"] == single_device_xla_flags
    (res,) = out["results"]
    _check_sampler_result(res, batch=2)
    assert res["precompute"] is True and res["unroll"] == 1
    k = res["kernels"]
    assert k["source"] == "cpu_hlo_ops" and pathlib.Path(k["file"]).is_relative_to(tmp_path / "b2")
    assert {name: p["calls"] for name, p in k["pieces"].items()} == {"prefix": 3, "steps": 3, "sample": 3}
    assert all(p["kernels_per_call"] > 0 and p["kernel_ms_per_call"] > 0 for p in k["pieces"].values())
    assert k["kernels_per_step"] == pytest.approx(k["pieces"]["steps"]["kernels_per_call"] / 10)
    assert "batch 2: sample" in text


@pytest.mark.slow
def test_bench_infer_gpu_tiny_times_infer_and_the_split_sampler(one_process):
    """The benchmark's default path (the FLOP count included), and the pieces it times compute infer's actions."""
    out, _ = shared_benchmark(one_process, "bench_infer_gpu.py")
    assert out["finite"] is True and out["num_compiled"] == 1 and out["calls"] == 20
    assert out["unroll"] == 2 and out["precompute"] is True and out["num_steps"] == 10
    assert out["infer"]["median_ms"] >= out["model_median_ms"] > 0  # per call, infer's time holds the model's
    assert 0 < out["mfu"] < 1e-2  # a toy model on a CPU
    (res,) = out["sampler"]
    _check_sampler_result(res, batch=1)
    assert res["unroll"] == 2
    # The FLOP count (the path that used to fail: Policy has no num_steps): XLA's pieces add up, and the
    # analytic count is the one the sampler's MFU divides by.
    assert out["xla_prefix_tactile_gflop"] > 0 and out["xla_action_step_gflop"] > 0
    assert out["xla_total_gflop"] == pytest.approx(
        out["xla_prefix_tactile_gflop"] + 10 * out["xla_action_step_gflop"]
    )
    assert out["analytic_total_gflop"] * 1e9 == pytest.approx(res["sample"]["analytic_flops"])
    assert out["mfu"] == pytest.approx(
        res["sample"]["analytic_flops"] / (out["infer"]["median_ms"] / 1e3) / 989e12
    )
    # The compiled step loop (after the prefix pass) and the whole call give Policy.infer's actions for the
    # same noise: the same math in bfloat16, so within bfloat16 rounding of the actions' scale (0 on this CPU).
    scale = max(1.0, out["infer_actions_max_abs"])
    print(
        "infer's |actions| max:", out["infer_actions_max_abs"], "pieces' max |diff| from infer:", res["check"]
    )
    assert out["infer_actions_max_abs"] > 0.1  # real actions compared, not zeros
    assert set(res["check"]) == {"steps", "sample"}
    assert max(res["check"].values()) <= 1e-2 * scale, res["check"]


@pytest.mark.slow
def test_bench_train_gpu_tiny_takes_a_remat_policy(one_process):
    out, _ = shared_benchmark(one_process, "bench_train_gpu.py")  # --batch 2 --remat-policy dots_with_no_...
    assert out["remat"] == "dots_with_no_batch_dims_saveable" and out["attention"] == "einsum"
    assert out["loss"] == out["loss"] and out["loss"] > 0
    med_s = out["median_ms"] / 1e3
    assert out["samples_per_s"] == pytest.approx(2 / med_s, rel=1e-2)
    assert out["mfu"] == pytest.approx(2 * out["model_flops_per_sample"] / med_s / 989e12, rel=1e-2)
    # without full recompute the hardware count is the model count (3 x forward)
    assert out["analytic_flops_per_step"] == pytest.approx(2 * out["model_flops_per_sample"])


@pytest.mark.slow
def test_bench_train_e2e_tiny_runs_the_real_trainer(one_process):
    out, text = shared_benchmark(one_process, "bench_train_e2e.py")  # --data-dir <tmp>/data
    tmp_path = one_process[1]
    assert out["config"] == "ftp1_toy (tiny)" and out["global_batch"] == 2 and out["horizon"] == 32
    assert out["e2e"]["steps"] == 4 and out["step_only"]["steps"] == 4
    for phase in ("e2e", "step_only"):
        assert out[phase]["samples_per_s"] == pytest.approx(2 / (out[phase]["median_ms"] / 1e3))
    assert out["loader_alone"]["batches"] == 2 and out["loader_alone"]["samples"] == 4
    assert out["loader_alone"]["samples_per_s"] > 0 and out["loader_cores_for_step_only_rate"] > 0
    assert out["e2e_over_step_only"] == pytest.approx(
        out["e2e"]["samples_per_s"] / out["step_only"]["samples_per_s"]
    )
    assert (tmp_path / "data" / "BenchGripper" / "data.zarr" / "meta" / "episode_ends" / ".zarray").exists()
    assert "end to end" in text


@pytest.mark.slow
def test_bench_rtc_gpu_tiny_times_plain_guided_and_prefix_sampling(one_process):
    out, text = shared_benchmark(
        one_process, "bench_rtc_gpu.py"
    )  # --delay 1 --execute 2 --out <tmp>/rtc.json
    path = one_process[1] / "rtc.json"
    assert json.loads(path.read_text()) == out
    assert out["preset"] == "ftp1_debug" and out["batch"] == 1 and out["frozen_rows"] == 2
    assert out["overlap_rows"] == out["horizon"] - 2
    res = out["results"]
    for mode in ("plain", "guided", "prefix"):
        r = res[mode]
        assert r["compile_s"] > 0 and 0 < r["min_ms"] <= r["median_ms"] <= r["p90_ms"] <= r["p99_ms"]
    assert out["guided_over_plain"] == pytest.approx(res["guided"]["median_ms"] / res["plain"]["median_ms"])
    assert out["prefix_over_plain"] == pytest.approx(res["prefix"]["median_ms"] / res["plain"]["median_ms"])
    assert "guided / plain" in text and "median" in text
