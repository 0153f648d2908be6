"""Bad samples met by the training iterator: a NaN or a corrupt chunk stops it naming dataset, key, episode and
step, or, under on_bad_sample="skip", is left out, its row refilled from the batch, and counted."""

from __future__ import annotations

import numpy as np
import pytest

from ftp1_jax.data.config import DataConfig
from ftp1_jax.data.config import DomainConfig
from ftp1_jax.data.errors import DataError
from ftp1_jax.data.generate import synthetic_episode
from ftp1_jax.data.pipeline import DomainBatchIterator
from ftp1_jax.data.pipeline import epoch_batches
from ftp1_jax.data.sample import SampleSpec
from ftp1_jax.data.source import DomainSource
from ftp1_jax.data.zarr_io import ZarrEpisodeWriter

SPEC = SampleSpec(action_horizon=4)


def _domain(tmp_path, *, nan_frame=None, chunk_steps=None):
    """One domain folder: a store with two 10-frame episodes (one F/T sensor, 16x16 camera)."""
    rng = np.random.default_rng(0)
    folder = tmp_path / "D"
    folder.mkdir()
    with ZarrEpisodeWriter(folder / "s.zarr", image_codec="none", chunk_steps=chunk_steps) as w:
        for e in range(2):
            ep = synthetic_episode(
                rng,
                10,
                sensors=[{"sensor": "ATI-Mini45", "group": "ft", "areas": [15]}],
                camera_size=(16, 16),
            )
            if nan_frame is not None and e == 1:
                ep["right_arm_joints"][nan_frame, 2] = np.nan
            w.add_episode(ep)
    return DomainSource(DomainConfig(name="D", path=str(folder)), SPEC, None, load_images=False)


def _bad_indices(src):
    bad = set()
    for i in range(len(src)):
        try:
            src[i]
        except DataError:
            bad.add(i)
    return bad


def _epoch(it):
    return [next(it)[0] for _ in range(it.steps_per_epoch)]


def test_nan_stops_the_iterator_naming_dataset_key_episode_and_step(tmp_path):
    src = _domain(tmp_path, nan_frame=6)
    it = DomainBatchIterator([src], batch_size=4, seed=0)
    with pytest.raises(DataError) as info:
        _epoch(it)
    msg = str(info.value)
    assert "non-finite values: dataset=D, file=" in msg and "key=right_arm_joints, episode=1, step=6" in msg
    assert "; while building sample " in msg and "dataset=D, file=" in msg and ", episode=1, step=" in msg


def test_corrupt_chunk_names_key_and_the_sample_location(tmp_path):
    src = _domain(tmp_path, chunk_steps=3)
    (tmp_path / "D" / "s.zarr" / "data" / "right_arm_joints" / "5.0").write_bytes(b"garbage")  # frames 15..17
    with pytest.raises(DataError) as info:
        src[15]  # episode 1, step 5
    msg = str(info.value)
    assert "undecodable chunk (blosc)" in msg and "frames 15..17, key=right_arm_joints" in msg
    assert msg.endswith("episode=1, step=5") and "while building sample 15 at dataset=D" in msg


def test_skip_leaves_bad_samples_out_refills_rows_and_counts_them(tmp_path):
    src = _domain(tmp_path, nan_frame=6)
    bad = _bad_indices(src)
    assert bad and len(bad) < len(src)  # the samples whose window reads frame 6 of episode 1
    it = DomainBatchIterator([src], batch_size=4, seed=0, on_bad_sample="skip")
    batches = _epoch(it)
    planned = [i for _, idx in epoch_batches([len(src)], 4, seed=0, epoch=0) for i in idx]
    assert it.skipped_samples == sum(i in bad for i in planned)
    for b in batches:
        assert b["state"].shape[0] == 4 and np.isfinite(b["actions"]).all()
        assert not set(b["data_index"].tolist()) & bad
    state = it.get_state()
    assert state["skipped"] == it.skipped_samples
    again = DomainBatchIterator([src], batch_size=4, seed=0, on_bad_sample="skip")
    again.set_state(state)
    assert again.skipped_samples == it.skipped_samples
    assert DataConfig(on_bad_sample="skip").on_bad_sample == "skip"
    with pytest.raises(ValueError, match="on_bad_sample must be 'raise' or 'skip', found 'ignore'"):
        DataConfig(on_bad_sample="ignore")


def test_a_batch_with_no_good_sample_is_an_error_even_when_skipping(tmp_path):
    src = _domain(tmp_path, nan_frame=6)
    bad = sorted(_bad_indices(src))
    it = DomainBatchIterator([src], batch_size=2, seed=0, on_bad_sample="skip")
    with pytest.raises(DataError, match=r"every sample of a batch is bad \(domain=D, indices=\["):
        it._loader([(0, bad[:2])])
