"""Test-wide setup: CPU JAX with 8 simulated devices, a persistent compilation cache, and access to the
ground-truth fixtures in ../shared/reference.

A user's clone has no ../shared: tests that need it skip with the reason. CI sets FTP1_REQUIRE_SHARED=1
(see .ci/run), which turns such a skip into a failure.
"""

from __future__ import annotations

import os
import pathlib

os.environ.setdefault("JAX_PLATFORMS", "cpu")
_xla_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _xla_flags:
    os.environ["XLA_FLAGS"] = (_xla_flags + " --xla_force_host_platform_device_count=8").strip()

import jax  # noqa: E402
import pytest  # noqa: E402

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
_cache_dir = os.environ.get("FTP1_JAX_CACHE_DIR", str(REPO_ROOT / ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", _cache_dir)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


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
