"""scripts/train.py as a user types it: a bare `--resume` continues a run exactly; `--help` lists the configs.

The script's own `run(argv)` is called in process with the toy model and data sections (the real tiny FTP-1 is
covered by test_train_real_toy.py), so three short runs cost seconds.
"""

from __future__ import annotations

import importlib.util
import json
import pathlib

import jax
import numpy as np
import pytest

from ftp1_jax.training import checkpoints as _checkpoints
from ftp1_jax.training import config as _config
from ftp1_jax.training import init as _init
from ftp1_jax.training import sharding as _sharding

REPO = pathlib.Path(__file__).resolve().parents[2]
# decay_steps is pinned so that the 2-step run and the 4-step run share one learning-rate schedule.
COMMON = [
    "--config=ftp1_toy",
    "--model.width=16",
    "--schedule.warmup_steps=1",
    "--schedule.decay_steps=4",
    "--checkpoint.save_interval=2",
    "--optimizer.ema_decay=0.9",
    "--logging.log_interval=1",
    "--logging.progress_bar=false",
]


def _script():
    spec = importlib.util.spec_from_file_location("train_script_under_test", REPO / "scripts" / "train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def toy_sections(monkeypatch):
    """The script's default sections become the toy model and data of ``ftp1_jax.testing.toy_model``."""
    monkeypatch.setattr(
        _config,
        "SECTION_TYPES",
        {
            "model": "ftp1_jax.testing.toy_model:ToyModelConfig",
            "data": "ftp1_jax.testing.toy_model:ToyDataConfig",
        },
    )


def _metrics(run_dir: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_bare_resume_flag_continues_a_run_bit_for_bit(tmp_path, toy_sections, capsys):
    train = _script()
    a, b = tmp_path / "a", tmp_path / "b"
    assert train.run([*COMMON, f"--checkpoint_dir={a}", "--num_train_steps=4"]) == 0
    assert train.run([*COMMON, f"--checkpoint_dir={b}", "--num_train_steps=2"]) == 0
    capsys.readouterr()
    assert train.run([*COMMON, f"--checkpoint_dir={b}", "--num_train_steps=4"]) == 2
    assert "pass --resume to continue it" in capsys.readouterr().err
    assert train.run([*COMMON, f"--checkpoint_dir={b}", "--num_train_steps=4", "--resume"]) == 0

    cfg = _config.parse_cli([*COMMON, f"--checkpoint_dir={a}", "--num_train_steps=4"])
    like = _init.create_state(cfg.model.create, cfg, _sharding.make_mesh(cfg.sharding))[1]
    ck_a = _checkpoints.Checkpointer(a / "checkpoints", cfg.checkpoint)
    ck_b = _checkpoints.Checkpointer(b / "checkpoints", cfg.checkpoint)
    assert ck_a.all_steps() == ck_b.all_steps() == [2, 4]
    state_a, data_a, _ = ck_a.restore(like, 4)
    state_b, data_b, _ = ck_b.restore(like, 4)
    ck_a.close()
    ck_b.close()
    assert data_a == data_b == {"served": 4, "seed": 0}
    leaves_a, leaves_b = jax.tree.leaves(state_a), jax.tree.leaves(state_b)
    assert len(leaves_a) == len(leaves_b) > 0
    for x, y in zip(leaves_a, leaves_b, strict=True):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
    losses_a = {r["step"]: r["loss"] for r in _metrics(a)}
    losses_b = {r["step"]: r["loss"] for r in _metrics(b)}
    assert sorted(losses_a) == sorted(losses_b) == [1, 2, 3, 4]
    assert losses_a == losses_b


def test_help_lists_the_configs(capsys):
    assert _script().run(["--help"]) == 0
    out = capsys.readouterr().out
    assert "--resume" in out and "ftp1_toy" in out.split("configs:")[-1]
