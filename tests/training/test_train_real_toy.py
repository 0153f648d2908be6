"""The real toy config end to end: generated data, the real tiny FTP-1, the train loop; the loss falls."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow  # a subprocess that generates the toy data and trains 12 steps on 8 devices

REPO = pathlib.Path(__file__).resolve().parents[2]


def test_scripts_train_ftp1_toy_loss_falls(tmp_path):
    run = tmp_path / "run"
    cmd = [
        sys.executable,
        "scripts/train.py",
        "--config=ftp1_toy",
        f"--checkpoint_dir={run}",
        "--num_train_steps=12",  # the config's 10 warmup steps and 2 of decay
        "--logging.log_interval=3",
        "--checkpoint.save_interval=12",
    ]
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in records]
    assert len(losses) == 4 and all(x == x for x in losses)
    assert losses[-1] < 0.8 * losses[0], losses
    assert (run / "export").is_dir()
