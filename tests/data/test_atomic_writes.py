"""Norm stats (and every file written through `atomic_write_text`) survive a write that fails half-way: the
previous file stays whole and no temporary file is left."""

from __future__ import annotations

import errno
import io
import json
import os

import pytest

from ftp1_jax.data.config import DataConfig
from ftp1_jax.data.config import DomainConfig
from ftp1_jax.data.generate import write_synthetic_dataset
from ftp1_jax.data.norm_stats import compute_norm_stats
from ftp1_jax.shared.files import atomic_write_text


class _HalfWriter:
    """A text file whose `write` writes half its data, then fails as a full disk does."""

    def __init__(self, f):
        self._f = f

    def write(self, text):
        self._f.write(text[: len(text) // 2])
        self._f.flush()
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()


@pytest.fixture
def disk_fills_up(monkeypatch):
    """From now on, every text file opened for writing fails half-way through its first write."""
    real_open = io.open

    def failing_open(file, mode="r", *args, **kwargs):
        f = real_open(file, mode, *args, **kwargs)
        return _HalfWriter(f) if "w" in mode and "b" not in mode else f

    return lambda: monkeypatch.setattr(io, "open", failing_open)


def test_atomic_write_keeps_the_old_file_when_the_write_fails(tmp_path, disk_fills_up):
    path = tmp_path / "sub" / "x.json"
    assert atomic_write_text(path, '{"a": 1}') == path and path.read_text() == '{"a": 1}'
    assert oct(path.stat().st_mode & 0o777) == "0o644"
    atomic_write_text(path, '{"a": 2}')
    disk_fills_up()
    with pytest.raises(OSError, match="No space left"):
        atomic_write_text(path, '{"a": 3, "b": [1, 2, 3]}')
    assert path.read_text() == '{"a": 2}'
    assert sorted(p.name for p in path.parent.iterdir()) == ["x.json"]


def test_norm_stats_survive_a_failed_rewrite(tmp_path, disk_fills_up):
    write_synthetic_dataset(
        tmp_path / "D" / "s.zarr",
        num_episodes=2,
        episode_lengths=[8, 9],
        sensors=[{"sensor": "ATI-Mini45", "group": "ft", "areas": [15]}],
        camera_size=(16, 16),
    )
    cfg = DataConfig(domains=(DomainConfig(name="D", path=str(tmp_path / "D")),), action_horizon=4)
    out = tmp_path / "stats"
    written = compute_norm_stats(cfg, out)
    before = {p.relative_to(out): p.read_text() for p in out.rglob("*") if p.is_file()}
    assert set(map(str, before)) == {
        "D/independent_norm_stats_all_t0_zscore.json",
        "share_norm_stats_all_t0_zscore.json",
        "tactile_input_config.json",
    }
    assert len(json.loads(written["D"].read_text())["params"]["state"]["std"]) == 120
    disk_fills_up()
    with pytest.raises(OSError, match="No space left"):
        compute_norm_stats(cfg, out)
    after = {p.relative_to(out): p.read_text() for p in out.rglob("*") if p.is_file()}
    assert after == before  # every file whole, no temporary file left
