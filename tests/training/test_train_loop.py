"""The train loop end to end on the toy model: loss falls, logs, 2+2 == 4 resume, non-finite stop, errors."""

from __future__ import annotations

import json
import pathlib
import struct
import subprocess
import sys

import jax
import numpy as np
import pytest

from ftp1_jax.data.errors import DataError
from ftp1_jax.testing.toy_model import ToyDataConfig
from ftp1_jax.testing.toy_model import ToyIterator
from ftp1_jax.testing.toy_model import ToyModelConfig
from ftp1_jax.training import checkpoints as _checkpoints
from ftp1_jax.training import config as _config
from ftp1_jax.training import domain_step as _domain_step
from ftp1_jax.training import metrics as _metrics
from ftp1_jax.training import train as _train

REPO_ROOT = pathlib.Path(__file__).resolve().parents[2]
SECTIONS = {"model": ToyModelConfig, "data": ToyDataConfig}
SMALL = {
    "model.action_dim": "7",
    "model.action_horizon": "3",
    "model.width": "16",
    "schedule.warmup_steps": "1",
}


def _cfg(run_dir, **overrides):
    base = {"checkpoint_dir": str(run_dir), "logging.progress_bar": "false"}
    return _config.get_config("ftp1_toy", {**base, **overrides}, section_types=SECTIONS)


def _small_data(model_cfg, crash_at=None, nan_at=None, bad_value=np.nan):
    def factory(layout):
        it = ToyIterator(
            layout.local_batch_size,
            layout.num_local_devices,
            0,
            cfg=model_cfg,
            nan_at=nan_at,
            bad_value=bad_value,
        )
        if crash_at is None:
            return it
        real_next = it.__next__

        class Crashing(ToyIterator):
            def __next__(self):
                if it.served == crash_at:
                    raise RuntimeError("simulated crash")
                return real_next()

        crashing = Crashing.__new__(Crashing)
        crashing.__dict__ = it.__dict__
        return crashing

    return factory


def _crc32c(data: bytes) -> int:
    """Bitwise CRC-32C (Castagnoli), independent of google_crc32c."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def _read_varint(buf, i):
    shift = value = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return value, i


def _fields(buf):
    i, out = 0, []
    while i < len(buf):
        key, i = _read_varint(buf, i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _read_varint(buf, i)
        elif wire == 1:
            value, i = buf[i : i + 8], i + 8
        elif wire == 5:
            value, i = buf[i : i + 4], i + 4
        else:
            n, i = _read_varint(buf, i)
            value, i = buf[i : i + n], i + n
        out.append((field, value))
    return out


def _read_events(path):
    data, i, events = path.read_bytes(), 0, []
    mask = lambda c: (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF  # noqa: E731
    while i < len(data):
        (n,) = struct.unpack("<Q", data[i : i + 8])
        assert struct.unpack("<I", data[i + 8 : i + 12])[0] == mask(_crc32c(data[i : i + 8]))
        payload = data[i + 12 : i + 12 + n]
        assert struct.unpack("<I", data[i + 12 + n : i + 16 + n])[0] == mask(_crc32c(payload))
        i += 16 + n
        ev = dict(_fields(payload))
        scalars = {}
        if 5 in ev:
            for field, value in _fields(ev[5]):
                assert field == 1
                v = dict(_fields(value))
                scalars[v[1].decode()] = struct.unpack("<f", v[2])[0]
        events.append((ev.get(2, 0), ev.get(3), scalars))
    return events


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    """`scripts/train.py --config=ftp1_toy` as a function: the default model and data factories."""
    run_dir = tmp_path_factory.mktemp("toy")
    out = _train.main(_cfg(run_dir, num_train_steps="40", **{"checkpoint.save_interval": "20"}))
    return run_dir, out


def test_toy_loss_falls_and_run_dir_is_complete(toy_run):
    run_dir, out = toy_run
    records = out["records"]
    assert out["final_step"] == 40 and [r["step"] for r in records] == [10, 20, 30, 40]
    assert records[-1]["loss"] < 0.8 * records[0]["loss"]
    lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert lines == records
    assert set(lines[0]) == {"step", "loss", "domain_loss", "grad_norm", "lr", "samples_per_sec"}
    assert set(lines[0]["domain_loss"]) == {"gripper_gel", "hand_taxel", "umi_gel_ft"}
    assert all(r["samples_per_sec"] > 0 and r["grad_norm"] > 0 for r in lines)
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit()) == ["20", "40"]
    params, assets = _checkpoints.load_exported_params(run_dir / "export")
    assert assets["config"]["name"] == "ftp1_toy" and assets["norm_stats"] == {
        "toy": {"mean": [0.0], "std": [1.0]}
    }
    assert "tactile" in params


def test_tensorboard_events_parse_back(toy_run):
    run_dir, out = toy_run
    (path,) = (run_dir / "tensorboard").glob("events.out.tfevents.*")
    events = _read_events(path)
    assert events[0][1] == b"brain.Event:2"
    scalars = {step: s for step, _, s in events[1:]}
    assert sorted(scalars) == [r["step"] for r in out["records"]]
    last = out["records"][-1]
    assert scalars[40]["train/loss"] == pytest.approx(last["loss"], rel=1e-6)
    assert scalars[40]["train/domain_loss/hand_taxel"] == pytest.approx(
        last["domain_loss"]["hand_taxel"], rel=1e-6
    )
    assert scalars[40]["train/lr"] == pytest.approx(last["lr"], rel=1e-6)


def test_skipped_samples_are_logged_with_the_metrics(tmp_path):
    model = ToyModelConfig(action_dim=7, action_horizon=3, width=16)

    class Skipping(ToyIterator):  # as the data pipeline under data.on_bad_sample="skip"
        skipped_samples = 0

        def __next__(self):
            self.skipped_samples += self.served % 2
            return super().__next__()

    cfg = _cfg(
        tmp_path / "skip",
        **SMALL,
        num_train_steps="4",
        **{"logging.log_interval": "2", "checkpoint.save_interval": "4"},
    )
    out = _train.main(
        cfg,
        data_factory=lambda layout: Skipping(layout.local_batch_size, layout.num_local_devices, 0, cfg=model),
    )
    assert [(r["step"], r["skipped_samples"]) for r in out["records"]] == [(2, 1), (4, 2)]
    lines = [json.loads(x) for x in (tmp_path / "skip" / "metrics.jsonl").read_text().splitlines()]
    assert [x["skipped_samples"] for x in lines] == [1, 2]


def test_resume_two_plus_two_equals_four_bit_for_bit(tmp_path):
    model = ToyModelConfig(action_dim=7, action_horizon=3, width=16)
    common = {
        **SMALL,
        "num_train_steps": "4",
        "checkpoint.save_interval": "2",
        "optimizer.ema_decay": "0.9",
        "logging.log_interval": "1",
    }
    straight = _train.main(_cfg(tmp_path / "a", **common), data_factory=_small_data(model))
    with pytest.raises(RuntimeError, match="simulated crash"):
        _train.main(_cfg(tmp_path / "b", **common), data_factory=_small_data(model, crash_at=2))
    assert (
        _checkpoints.Checkpointer(tmp_path / "b" / "checkpoints", _cfg(tmp_path).checkpoint).latest_step()
        == 2
    )
    resumed = _train.main(_cfg(tmp_path / "b", **common, resume="true"), data_factory=_small_data(model))
    assert straight["final_step"] == resumed["final_step"] == 4
    cfg = _cfg(tmp_path / "a", **common)
    like_dir = tmp_path / "a" / "checkpoints"
    a = _checkpoints.Checkpointer(like_dir, cfg.checkpoint)
    b = _checkpoints.Checkpointer(tmp_path / "b" / "checkpoints", cfg.checkpoint)
    state_like = _like_state(cfg)
    sa, da, _ = a.restore(state_like, 4)
    sb, db, _ = b.restore(state_like, 4)
    assert da == db == {"served": 4, "seed": 0}
    for x, y in zip(jax.tree.leaves(sa), jax.tree.leaves(sb), strict=True):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
    assert [r["loss"] for r in straight["records"][2:]] == [r["loss"] for r in resumed["records"]]
    assert [r["step"] for r in resumed["records"]] == [3, 4]
    a.close()
    b.close()


def _like_state(cfg):
    from ftp1_jax.training import init as _init
    from ftp1_jax.training import sharding as _sharding

    return _init.create_state(cfg.model.create, cfg, _sharding.make_mesh(cfg.sharding))[1]


def test_nan_in_a_batch_stops_before_training_on_it(tmp_path):
    model = ToyModelConfig(action_dim=7, action_horizon=3, width=16)
    cfg = _cfg(tmp_path / "nan", **SMALL, num_train_steps="6", **{"checkpoint.save_interval": "2"})
    with pytest.raises(
        DataError,
        match=r"bad data at train step 3: step 3: batch\['state'\] has non-finite values in rows \[0\] "
        r"\(local devices \[0\], domain\(s\) \['gripper_gel'\]\)\. Stopped before training on it\. "
        r"Last good checkpoint: step 2",
    ):
        _train.main(cfg, data_factory=_small_data(model, nan_at=3))
    ck = _checkpoints.Checkpointer(tmp_path / "nan" / "checkpoints", cfg.checkpoint)
    assert ck.all_steps() == [2]
    ck.close()


def test_non_finite_loss_stops_naming_step_and_domain(tmp_path):
    model = ToyModelConfig(action_dim=7, action_horizon=3, width=16)
    cfg = _cfg(tmp_path / "nan", **SMALL, num_train_steps="6", **{"checkpoint.save_interval": "2"})

    def loss_fn(m, rng, batch):  # finite data, but the loss of step 3's first device is NaN
        flag = jax.numpy.any(batch["state"] > 1e3)
        return _domain_step.default_loss(m, rng, batch) + jax.numpy.where(flag, jax.numpy.nan, 0.0)

    with pytest.raises(
        _metrics.NonFiniteLossError, match=r"step 3 on domain\(s\) gripper_gel .*Last good checkpoint: step 2"
    ):
        _train.main(cfg, data_factory=_small_data(model, nan_at=3, bad_value=1e4), loss_fn=loss_fn)
    ck = _checkpoints.Checkpointer(tmp_path / "nan" / "checkpoints", cfg.checkpoint)
    assert ck.all_steps() == [2]
    state, data_state, _ = ck.restore(_like_state(cfg))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state.params))
    assert data_state["served"] == 2
    ck.close()


def test_existing_run_needs_resume_or_overwrite(toy_run):
    run_dir, _ = toy_run
    with pytest.raises(FileExistsError, match=r"--resume.*--overwrite"):
        _train.main(_cfg(run_dir, num_train_steps="40"))


def test_full_size_config_without_files_stops_at_once(tmp_path):
    cfg = _config.get_config("ftp1_pretrain", {"checkpoint_dir": str(tmp_path / "p")}, section_types=SECTIONS)
    with pytest.raises(_train.MissingPathError) as err:
        _train.main(cfg)
    msg = str(err.value)
    assert "--init.pi05_checkpoint=checkpoints/pi05_base/params  (not found)" in msg
    assert "--data.root=data/ftp1  (not found)" in msg and "--config=ftp1_toy" in msg
    assert "--model.tokenizer_path=checkpoints/paligemma_tokenizer.model  (not found)" in msg
    assert not (tmp_path / "p").exists()
    fine = _config.get_config("ftp1_finetune", section_types=SECTIONS)
    assert _train.required_paths(fine) == {
        "init.ftp1_checkpoint": "runs/ftp1_pretrain/default/export",
        "model.tokenizer_path": "checkpoints/paligemma_tokenizer.model",
        "data.root": "data/univtac",
    }


def test_cli_reports_config_errors():
    proc = subprocess.run(
        [sys.executable, str(REPO_ROOT / "scripts" / "train.py"), "--config=ftp1_tyo"],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
        timeout=120,
    )
    assert proc.returncode == 2 and "Did you mean 'ftp1_toy'" in proc.stderr


def test_batch_layout_errors_name_the_problem():
    from ftp1_jax.training import data_iface as _data

    layout = _data.BatchLayout(
        num_devices=2, num_local_devices=2, local_batch_size=2, process_index=0, process_count=1, seed=0
    )
    good = {"domain_id": np.array([1, 1, 0, 0], np.int32), "x": np.zeros((4, 3))}
    assert _data.check_batch(good, layout, 0).tolist() == [1, 0]
    with pytest.raises(ValueError, match=r"local devices \[1\] got rows from several domains \[0, 2\]"):
        _data.check_batch({**good, "domain_id": np.array([1, 1, 0, 2], np.int32)}, layout, 5)
    with pytest.raises(ValueError, match=r"batch\['x'\] has shape \(3, 3\); expected leading dim 4"):
        _data.check_batch({**good, "x": np.zeros((3, 3))}, layout, 5)
    with pytest.raises(KeyError, match="no 'domain_id'"):
        _data.check_batch({"x": np.zeros((4, 3))}, layout, 5)


class _RecordingEvaluator:
    """An evaluator (``training.eval_iface``) that reads the export it is given and scores it by a parameter sum."""

    def __init__(self, config, domain_names):
        self.domain_names = list(domain_names)
        self.seen: list[tuple[int, pathlib.Path, dict]] = []

    def __call__(self, step, export_dir):
        params, assets = _checkpoints.load_exported_params(export_dir)
        self.seen.append((step, pathlib.Path(export_dir), params))
        assert assets["config"]["name"] == "ftp1_toy"
        return {"toy": {"success_rate": step / 10, "episodes": 1}}


def test_evaluator_is_injected_and_gets_the_trainers_export(tmp_path):
    """The trainer exports the weights to ``eval/<step>``, calls the injected evaluator with that path, logs its
    results, and deletes the export after; the last evaluation reads exactly the final export's weights."""
    made = []

    def factory(config, names):
        made.append(_RecordingEvaluator(config, names))
        return made[-1]

    cfg = _cfg(tmp_path / "run", num_train_steps="4", **{**SMALL, "eval.every": "3"})
    out = _train.main(cfg, data_factory=_small_data(cfg.model), evaluator_factory=factory)
    (ev,) = made
    assert [s for s, _, _ in ev.seen] == [3, 4]
    assert [p.name for _, p, _ in ev.seen] == ["3", "4"] and all(
        p.parent.name == "eval" for _, p, _ in ev.seen
    )
    assert not any(p.exists() for _, p, _ in ev.seen)  # eval.keep_exports is false
    assert out["evals"] == [{"step": 3, "eval": {"toy": {"success_rate": 0.3, "episodes": 1}}},
                            {"step": 4, "eval": {"toy": {"success_rate": 0.4, "episodes": 1}}}]  # fmt: skip
    final, _ = _checkpoints.load_exported_params(tmp_path / "run" / "export")
    last = ev.seen[-1][2]
    assert jax.tree.structure(final) == jax.tree.structure(last)
    for a, b in zip(jax.tree.leaves(final), jax.tree.leaves(last)):
        np.testing.assert_array_equal(a, b)
    first = ev.seen[0][2]
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(last)))
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [x for x in lines if "eval" in x] == out["evals"]


def test_eval_every_without_an_evaluator_stops_at_once(tmp_path):
    cfg = _cfg(tmp_path / "run", num_train_steps="4", **{**SMALL, "eval.every": "2"})
    with pytest.raises(ValueError, match=r"eval.every=2 but train.main got no evaluator_factory"):
        _train.main(cfg, data_factory=_small_data(cfg.model))
    assert not (tmp_path / "run").exists()


def test_evaluator_results_are_checked(tmp_path):
    cfg = _cfg(tmp_path / "run", num_train_steps="2", **{**SMALL, "eval.every": "2"})
    with pytest.raises(TypeError, match=r"eval at step 2: task 'toy' has no numeric 'success_rate'"):
        _train.main(
            cfg,
            data_factory=_small_data(cfg.model),
            evaluator_factory=lambda c, n: lambda step, path: {"toy": {"rate": 1.0}},
        )
