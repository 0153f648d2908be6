"""Run several ``benchmarks/<script> --tiny ARGS`` one after another in this one interpreter, each as ``__main__``.

    python tests/benchmarks/run_benchmarks.py OUT.json JOBS.json

JOBS.json is a list of ``[script, [args...]]``. Each script runs as the interpreter would run it (its folder first on
``sys.path``, ``sys.argv`` set, ``run_name="__main__"``), with its stdout captured; OUT.json gets, per script,
``{"rc": exit status, "stdout": what it printed, "error": the traceback or ""}``. A failing script does not stop
the ones after it. One interpreter instead of one per script saves each script's interpreter start and imports
(JAX, Flax, the project: seconds of CPU each); the compiled programs are each script's own either way.
"""

from __future__ import annotations

import contextlib
import io
import json
import pathlib
import runpy
import sys
import traceback

BENCHMARKS = pathlib.Path(__file__).resolve().parents[2] / "benchmarks"


def run_one(script: str, args: list[str]) -> dict:
    """``benchmarks/<script> --tiny *args`` as ``__main__``: {rc, stdout, error}."""
    path = BENCHMARKS / script
    out, rc, error = io.StringIO(), 0, ""
    argv, sys_path = sys.argv, list(sys.path)
    sys.argv = [str(path), "--tiny", *args]
    sys.path.insert(0, str(BENCHMARKS))
    try:
        with contextlib.redirect_stdout(out):
            runpy.run_path(str(path), run_name="__main__")
    except SystemExit as stop:  # sys.exit(main()), or argparse's exit
        if stop.code is None or isinstance(stop.code, int):
            rc = stop.code or 0
        else:
            rc, error = 1, str(stop.code)
    except Exception:  # reported to the test; the next script runs
        rc, error = 1, traceback.format_exc()
    finally:
        sys.argv, sys.path[:] = argv, sys_path
    return {"rc": rc, "stdout": out.getvalue(), "error": error}


def main(argv: list[str]) -> int:
    out_path, jobs_path = (pathlib.Path(a) for a in argv)
    results = {}
    for script, args in json.loads(jobs_path.read_text()):
        results[script] = run_one(script, args)
        out_path.write_text(json.dumps(results))  # what ran so far survives a crash of a later script
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
