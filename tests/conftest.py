"""Test-wide setup: CPU JAX with 8 simulated devices, compile settings for speed, a persistent compilation cache
shared with the subprocesses the tests start, and access to the ground-truth fixtures in ../shared/reference.

Compiling, not running, is most of the suite's time on CPU, so XLA's LLVM backend runs at optimisation level 1
(``--xla_backend_optimization_level=1``: about a third less compile time than the default, the same code paths;
floating-point results can differ from the default level in the last bits, so nothing compares against numbers
computed at another level). The settings go into the environment before JAX starts, so that every subprocess a
test starts (scripts, benchmarks, servers) compiles the same way and reads and writes the same cache. A flag or
cache folder set in the environment (`FTP1_JAX_CACHE_DIR`) wins.

A user's clone has no ../shared: tests that need it skip with the reason. CI sets FTP1_REQUIRE_SHARED=1
(see .ci/run), which turns such a skip into a failure.
"""

from __future__ import annotations

import os
import pathlib

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]

# XLA flags of the test processes: 8 simulated CPU devices, and the LLVM optimisation level (see above).
TEST_XLA_FLAGS = {
    "xla_force_host_platform_device_count": "8",
    "xla_backend_optimization_level": "1",
}


def _with_test_flags(flags: str) -> str:
    """``flags`` (an XLA_FLAGS value) plus each of TEST_XLA_FLAGS that it does not already set."""
    extra = [f"--{k}={v}" for k, v in TEST_XLA_FLAGS.items() if k not in flags]
    return " ".join([flags, *extra]).strip()


os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ["XLA_FLAGS"] = _with_test_flags(os.environ.get("XLA_FLAGS", ""))
# The persistent compilation cache: $FTP1_JAX_CACHE_DIR, else .jax_cache in the checkout.
_cache_dir = os.environ.get("FTP1_JAX_CACHE_DIR", str(REPO_ROOT / ".jax_cache"))
os.environ["FTP1_JAX_CACHE_DIR"] = os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache_dir
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_compilation_cache_dir", _cache_dir)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture(scope="session")
def single_device_xla_flags() -> str:
    """The tests' XLA_FLAGS less the simulated device count: for a subprocess that must see one CPU device."""
    return " ".join(
        f for f in os.environ["XLA_FLAGS"].split() if "xla_force_host_platform_device_count" not in f
    )


def _shared_reference_dir() -> pathlib.Path:
    env = os.environ.get("FTP1_SHARED_REFERENCE")
    return pathlib.Path(env) if env else REPO_ROOT.parent / "shared" / "reference"


def require_reference(*parts: str) -> pathlib.Path:
    """Return ../shared/reference/<parts>; skip (or fail under FTP1_REQUIRE_SHARED=1) when absent."""
    path = _shared_reference_dir().joinpath(*parts)
    if not path.exists():
        reason = (
            f"ground-truth fixture {path} is absent (it lives in ../shared/reference beside the "
            "checkout, which a user's clone does not have)"
        )
        if os.environ.get("FTP1_REQUIRE_SHARED") == "1":
            pytest.fail(reason + "; FTP1_REQUIRE_SHARED=1 makes this a failure", pytrace=False)
        pytest.skip(reason)
    return path


@pytest.fixture(scope="session")
def shared_reference() -> pathlib.Path:
    """The ../shared/reference folder (read-only ground truth)."""
    return require_reference()


@pytest.hookimpl(optionalhook=True)  # known only when pytest-xdist is loaded (not under -p no:xdist)
def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """Worker processes for ``-n auto`` (pyproject.toml's addopts): one per CPU core this process may use, at most
    4 (each worker holds its own 8 simulated devices, compiled programs and session fixtures)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(cores, 4))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Files with a ``slow`` test run first (otherwise collection order, each file's tests kept together and in
    order): parallel workers then start the longest files early rather than finishing on one alone."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)
