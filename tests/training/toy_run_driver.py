"""The toy training run of the crash tests, and a subprocess entry point that pauses at a chosen point so the
test can SIGKILL it there:

    python toy_run_driver.py RUN_DIR POINT

POINT is one of
  ``data:K``       the data iterator blocks when asked for batch K (steps < K dispatched; a step runs);
  ``write:S``      orbax's write of ``data_state`` into step S's temporary directory blocks (mid-write);
  ``commit:S``     the write of ``commit_success.txt`` into step S's temporary directory blocks (everything is
                   written, the rename that commits it has not happened);
  ``retention:S``  after step S committed, deleting the step it replaces blocks (renamed, not yet removed).
On reaching it the process prints ``PAUSED POINT`` and sleeps. The hooks patch only this process.
"""

from __future__ import annotations

import os
import pathlib
import shutil
import sys
import time

from ftp1_jax.testing.toy_model import ToyDataConfig
from ftp1_jax.testing.toy_model import ToyIterator
from ftp1_jax.testing.toy_model import ToyModelConfig

TOTAL_STEPS = 6
MODEL = ToyModelConfig(action_dim=7, action_horizon=3, width=16)
OVERRIDES = {
    "model.action_dim": "7",
    "model.action_horizon": "3",
    "model.width": "16",
    "schedule.warmup_steps": "1",
    "num_train_steps": str(TOTAL_STEPS),
    # pinned, so that the longer runs of the full-disk tests share this run's schedule and compiled step
    "schedule.decay_steps": str(TOTAL_STEPS),
    "checkpoint.save_interval": "2",
    "optimizer.ema_decay": "0.9",
    "logging.log_interval": "1",
    "logging.progress_bar": "false",
}


def config(run_dir: pathlib.Path | str, **overrides: str):
    """The crash tests' toy config (6 steps, a checkpoint every 2, EMA on, max_to_keep 1)."""
    from ftp1_jax.training import config as _config

    merged = {**OVERRIDES, "checkpoint_dir": str(run_dir), **overrides}
    return _config.get_config(
        "ftp1_toy", merged, section_types={"model": ToyModelConfig, "data": ToyDataConfig}
    )


def data_factory(pause_at: int | None = None):
    """Toy batches; with `pause_at`, the iterator blocks (see `pause`) when asked for that batch."""

    class Pausing(ToyIterator):
        def __next__(self):
            if self.served == pause_at:
                pause(f"data:{pause_at}")
            return super().__next__()

    return lambda layout: Pausing(layout.local_batch_size, layout.num_local_devices, 0, cfg=MODEL)


def pause(point: str) -> None:
    print(f"PAUSED {point}", flush=True)
    while True:
        time.sleep(60)


def install_hooks(point: str) -> int | None:
    """Patch this process so it pauses at `point`; returns the data pause step, if that is the point."""
    kind, value = point.split(":")
    step = int(value)
    if kind == "data":
        return step
    from etils import epath

    from ftp1_jax.training import checkpoints

    if kind in ("write", "commit"):
        real_write = epath.Path.write_text
        tmp_dir = f"/{step}{checkpoints.TMP_MARKER}"

        def write_text(self, *args, **kwargs):
            path = str(self)
            target = checkpoints.COMMIT_FILE if kind == "commit" else "data_state"
            if tmp_dir in path and target in path:
                pause(point)
            return real_write(self, *args, **kwargs)

        epath.Path.write_text = write_text
    elif kind == "retention":
        real_rmtree = shutil.rmtree

        def rmtree(path, *args, **kwargs):
            if checkpoints.DELETING_MARKER in str(path):
                pause(point)
            return real_rmtree(path, *args, **kwargs)

        checkpoints.shutil.rmtree = rmtree
    else:
        raise SystemExit(f"unknown pause point {point!r}")
    return None


def main(argv: list[str]) -> int:
    run_dir, point = argv
    import jax

    # The test process's persistent compilation cache (tests/conftest.py), so the step compiles once in all.
    repo = pathlib.Path(__file__).resolve().parents[2]
    jax.config.update(
        "jax_compilation_cache_dir", os.environ.get("FTP1_JAX_CACHE_DIR", str(repo / ".jax_cache"))
    )
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    pause_at = install_hooks(point)
    from ftp1_jax.training import train

    train.main(config(run_dir), data_factory=data_factory(pause_at))
    print("FINISHED without pausing", flush=True)
    return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
