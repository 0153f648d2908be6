"""MetricsLogger on the libraries: metrics.jsonl, one tensorboardX event of scalars per interval, a tqdm bar."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from tensorboardX.crc32c import crc32c
from tensorboardX.proto.event_pb2 import Event

from ftp1_jax.training.config import LoggingConfig
from ftp1_jax.training.metrics import MetricsLogger


def _masked(crc: int) -> int:
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _events(path) -> list[Event]:
    """The TFRecord-framed events of one file, each record's two CRCs checked."""
    data, i, out = path.read_bytes(), 0, []
    while i < len(data):
        (n,) = struct.unpack("<Q", data[i : i + 8])
        assert struct.unpack("<I", data[i + 8 : i + 12])[0] == _masked(crc32c(data[i : i + 8]))
        payload = data[i + 12 : i + 12 + n]
        assert struct.unpack("<I", data[i + 12 + n : i + 16 + n])[0] == _masked(crc32c(payload))
        out.append(Event.FromString(payload))
        i += 16 + n
    return out


def test_metrics_reach_jsonl_tensorboard_and_the_progress_bar(tmp_path, capsys):
    cfg = LoggingConfig(log_interval=2, tensorboard=True, progress_bar=True)
    logger = MetricsLogger(tmp_path, cfg, start=0, total=4, config_dict={})
    names = ["gel", "taxel"]
    for loss in (1.0, 3.0):
        logger.add(loss, 0.5, 1e-3, np.array([loss, loss + 1]), np.array([0, 1]), names, samples=4)
    record = logger.flush(2, extra={"skipped_samples": 1})
    evaluation = logger.log_eval(2, {"lift": {"success_rate": 0.25, "ci95": [0.1, 0.4]}})
    logger.close()

    assert record["step"] == 2 and record["loss"] == 2.0 and record["lr"] == 1e-3
    assert record["domain_loss"] == {"gel": 2.0, "taxel": 3.0} and record["skipped_samples"] == 1
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert lines == [record, evaluation] and evaluation == {
        "step": 2,
        "eval": {"lift": {"success_rate": 0.25, "ci95": [0.1, 0.4]}},
    }

    (path,) = (tmp_path / "tensorboard").glob("events.out.tfevents.*")
    header, train, ev = _events(path)
    assert header.file_version == "brain.Event:2"
    assert (train.step, ev.step) == (2, 2)
    scalars = {v.tag: v.simple_value for v in train.summary.value}
    assert sorted(scalars) == [
        "train/domain_loss/gel",
        "train/domain_loss/taxel",
        "train/grad_norm",
        "train/loss",
        "train/lr",
        "train/samples_per_sec",
        "train/skipped_samples",
    ]
    assert scalars["train/loss"] == 2.0 and scalars["train/domain_loss/taxel"] == 3.0
    assert scalars["train/lr"] == pytest.approx(1e-3) and scalars["train/skipped_samples"] == 1.0
    assert [(v.tag, v.simple_value) for v in ev.summary.value] == [("eval/lift/success_rate", 0.25)]

    err = capsys.readouterr().err
    assert "2/4" in err and "loss 2.0000 gnorm 0.500 lr 1.00e-03" in err


def test_nothing_is_written_where_logging_is_off(tmp_path, capsys):
    cfg = LoggingConfig(tensorboard=False, progress_bar=False)
    logger = MetricsLogger(tmp_path, cfg, start=0, total=2, config_dict={})
    assert logger.flush(1) is None  # no step recorded yet
    logger.add(1.0, 0.5, 1e-3, np.array([1.0]), np.array([0]), None, samples=1)
    assert logger.flush(1)["domain_loss"] == {"domain_0": 1.0}
    logger.close()
    assert not (tmp_path / "tensorboard").exists() and capsys.readouterr().err == ""
