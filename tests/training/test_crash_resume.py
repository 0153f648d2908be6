"""Training runs that survive SIGKILL at any point and a full disk: resume from the last complete checkpoint
equals an uninterrupted run bit for bit; a failed save stops the run and costs no earlier checkpoint."""

from __future__ import annotations

import errno
import json
import os
import selectors
import signal
import subprocess
import sys
import threading

import jax
import numpy as np
import pytest
import toy_run_driver as drv
from etils import epath

from ftp1_jax.training import checkpoints as _checkpoints
from ftp1_jax.training import init as _init
from ftp1_jax.training import sharding as _sharding
from ftp1_jax.training import train as _train

DRIVER = drv.__file__
# kill point -> the committed steps it may leave (data:5 can land while step 4's save is still in flight)
POINTS = {"data:5": (2, 4), "write:4": (2,), "commit:4": (2,)}


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("straight")
    out = _train.main(drv.config(run_dir), data_factory=drv.data_factory())
    return run_dir, out


def _like(cfg):
    return _init.create_state(cfg.model.create, cfg, _sharding.make_mesh(cfg.sharding))[1]


def _restore(run_dir, step):
    cfg = drv.config(run_dir)
    ck = _checkpoints.Checkpointer(run_dir / "checkpoints", cfg.checkpoint)
    try:
        return ck.restore(_like(cfg), step)
    finally:
        ck.close()


def _same_state(a, b) -> None:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


def _kill_all_at_their_points(tmp_path) -> dict[str, object]:
    """Start one driver per kill point (in parallel), SIGKILL each when it reports its pause point."""
    procs = {}
    for point in POINTS:
        run_dir = tmp_path / point.replace(":", "_")
        procs[point] = subprocess.Popen(
            [sys.executable, DRIVER, str(run_dir), point],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    dirs = {}
    try:
        for point, proc in procs.items():
            sel = selectors.DefaultSelector()
            sel.register(proc.stdout, selectors.EVENT_READ)
            line = proc.stdout.readline() if sel.select(timeout=240.0) else ""
            assert line.strip() == f"PAUSED {point}", (
                line,
                proc.poll(),
                proc.stderr.read() if proc.poll() else "",
            )
            proc.send_signal(signal.SIGKILL)
            proc.wait(30.0)
            assert proc.returncode == -signal.SIGKILL
            dirs[point] = tmp_path / point.replace(":", "_")
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            proc.stdout.close()
            proc.stderr.close()
    return dirs


@pytest.mark.slow
def test_sigkill_at_any_point_then_resume_equals_an_uninterrupted_run(straight, tmp_path):
    straight_dir, straight_out = straight
    straight_state, straight_data, _ = _restore(straight_dir, drv.TOTAL_STEPS)
    for point, run_dir in _kill_all_at_their_points(tmp_path).items():
        ckpt_dir = run_dir / "checkpoints"
        names = sorted(p.name for p in ckpt_dir.iterdir())
        committed = [n for n in names if n.isdigit() and (ckpt_dir / n / _checkpoints.COMMIT_FILE).is_file()]
        assert len(committed) == 1 and int(committed[0]) in POINTS[point], (point, names)
        latest = int(committed[0])
        if point.startswith(("write", "commit")):  # killed inside step 4's save: its temp dir is there
            assert any(n.startswith(f"4{_checkpoints.TMP_MARKER}") for n in names), names
            assert "4" not in names
        resumed = _train.main(drv.config(run_dir, resume="true"), data_factory=drv.data_factory())
        assert resumed["final_step"] == drv.TOTAL_STEPS
        assert [r["step"] for r in resumed["records"]] == list(range(latest + 1, drv.TOTAL_STEPS + 1)), point
        assert [r["loss"] for r in resumed["records"]] == [
            r["loss"] for r in straight_out["records"][latest:]
        ]
        state, data_state, _ = _restore(run_dir, drv.TOTAL_STEPS)
        _same_state(state, straight_state)
        assert data_state == straight_data == {"served": drv.TOTAL_STEPS, "seed": 0}
        assert sorted(p.name for p in ckpt_dir.iterdir()) == ["4", "6"], (
            point
        )  # leftovers gone; max_to_keep 2


def _fill_the_disk_at_step_4(monkeypatch, gate: threading.Event | None = None) -> None:
    """Make the write of step 4's data_state fail with ENOSPC (after `gate` is set, when one is given)."""
    real_write = epath.Path.write_text

    def no_space(self, *args, **kwargs):  # the disk fills up while step 4's data_state is written
        if f"/4{_checkpoints.TMP_MARKER}" in str(self) and "data_state" in str(self):
            if gate is not None:
                assert gate.wait(120.0), "the gate of step 4's failing write was never opened"
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self))
        return real_write(self, *args, **kwargs)

    monkeypatch.setattr(epath.Path, "write_text", no_space)


def _logged_steps(run_dir) -> list[int]:
    return [json.loads(line)["step"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


# Steps past the next checkpoint (6), so that training on past it without a checkpoint would show.
LONGER = {"checkpoint.max_to_keep": "1", "num_train_steps": str(drv.TOTAL_STEPS + 4)}


def test_full_disk_stops_the_run_and_keeps_the_previous_checkpoint(straight, tmp_path, monkeypatch):
    straight_dir, straight_out = straight
    _fill_the_disk_at_step_4(monkeypatch)
    run_dir = tmp_path / "full"
    keep_one = {"checkpoint.max_to_keep": "1"}
    with pytest.raises(_checkpoints.CheckpointSaveError) as info:
        _train.main(drv.config(run_dir, **LONGER), data_factory=drv.data_factory())
    msg = str(info.value)
    assert info.value.errno == errno.ENOSPC
    assert f"saving checkpoint step 4 to {run_dir / 'checkpoints' / '4'} failed: no space left" in msg
    assert "data_state" in msg  # the file being written
    cfg = drv.config(run_dir, **keep_one)
    nbytes = _checkpoints.state_nbytes(_like(cfg))
    needed = int(msg.split("It needs about ")[1].split(" bytes")[0])
    assert nbytes < needed < nbytes + 20_000  # the arrays plus the JSON items
    assert "The previous checkpoint, step 2, is intact" in msg and "--resume=true" in msg
    monkeypatch.undo()
    ck = _checkpoints.Checkpointer(run_dir / "checkpoints", cfg.checkpoint)
    assert ck.all_steps() == [2]  # with max_to_keep=1 orbax's own retention would have deleted it
    ck.close()
    _, data_state, _ = _restore(run_dir, 2)
    logged = _logged_steps(run_dir)
    # The promise (docs/training.md): the failed save of step 4 is raised at the first step that finds it
    # finished, and at the latest by the next checkpoint step's save (6), which waits for it. How many of
    # steps 5 and 6 ran before that depends on how fast the background write fails, so only the bound holds
    # here; the next test makes the failure late on purpose.
    print(f"steps logged before the failed save of step 4 stopped the run: {logged}")
    assert logged[:4] == [1, 2, 3, 4] and logged == list(range(1, len(logged) + 1)), logged
    assert len(logged) <= 6, f"trained on past the next checkpoint step 6 without a checkpoint: {logged}"
    resumed = _train.main(drv.config(run_dir, resume="true", **keep_one), data_factory=drv.data_factory())
    assert [r["loss"] for r in resumed["records"]] == [r["loss"] for r in straight_out["records"][2:]]
    assert data_state == {"served": 2, "seed": 0}
    _same_state(_restore(run_dir, 6)[0], _restore(straight_dir, 6)[0])


def test_a_save_that_fails_late_is_raised_by_the_next_checkpoint_step(tmp_path, monkeypatch):
    """Step 4's write fails only once step 6's save has begun (so steps 5 and 6 certainly ran): the save of
    step 6 waits for it and raises its error before writing anything, so no step past 6 trains."""
    gate = threading.Event()
    real_save = _checkpoints.Checkpointer.save

    def save(self, state, *args, **kwargs):
        if int(state.step) == 6:
            gate.set()  # step 4's background write may fail now; this save waits for it first
        return real_save(self, state, *args, **kwargs)

    _fill_the_disk_at_step_4(monkeypatch, gate)
    monkeypatch.setattr(_checkpoints.Checkpointer, "save", save)
    run_dir = tmp_path / "late"
    with pytest.raises(
        _checkpoints.CheckpointSaveError, match=r"saving checkpoint step 4 to .* no space left"
    ):
        _train.main(drv.config(run_dir, **LONGER), data_factory=drv.data_factory())
    assert gate.is_set()
    assert _logged_steps(run_dir) == [1, 2, 3, 4, 5, 6]
    assert _checkpoints.committed_steps(run_dir / "checkpoints") == [2]
