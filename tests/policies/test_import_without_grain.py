"""Serving needs no training input pipeline: ``ftp1_jax.policies`` and ``ftp1_jax.serving`` import on a machine
without Grain (a subprocess whose ``sys.meta_path`` refuses ``grain``)."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

SRC = pathlib.Path(__file__).resolve().parents[2] / "src"

BLOCK = """
import importlib.abc, json, sys

class NoGrain(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "grain" or name.startswith("grain."):
            raise ImportError(f"No module named {name!r} (blocked by the test)")
        return None

sys.meta_path.insert(0, NoGrain())
"""

SERVING = [
    "ftp1_jax.policies",
    "ftp1_jax.policies.policy",
    "ftp1_jax.policies.checkpoint",
    "ftp1_jax.policies.transforms",
    "ftp1_jax.serving",
    "ftp1_jax.serving.builtin_policies",
]


def _run(code: str) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", BLOCK + code],
        capture_output=True,
        text=True,
        timeout=300,
        env={"PYTHONPATH": str(SRC), "JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"},
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_policies_and_serving_import_without_grain():
    code = f"""
import importlib
out = {{}}
for name in {SERVING!r}:
    try:
        importlib.import_module(name)
        out[name] = "ok"
    except ImportError as err:
        out[name] = f"ImportError: {{err}}"
from ftp1_jax.policies.policy import Policy
out["Policy"] = Policy.__name__
out["grain_loaded"] = any(m == "grain" or m.startswith("grain.") for m in sys.modules)
try:
    import ftp1_jax.data.pipeline
    out["pipeline"] = "imported"
except ImportError as err:
    out["pipeline"] = str(err)
print(json.dumps(out))
"""
    out = _run(code)
    assert {n: out[n] for n in SERVING} == dict.fromkeys(SERVING, "ok")
    assert out["Policy"] == "Policy" and out["grain_loaded"] is False
    # the blocker works: the training pipeline, which does need Grain, cannot be imported
    assert out["pipeline"] == "No module named 'grain' (blocked by the test)"
