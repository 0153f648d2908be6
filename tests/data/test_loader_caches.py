"""The loader's speed-ups (decoded-chunk buffer reuse, cached uint8 normalisation tables, cached tactile
affines, whole-axis normalisation fast path) change no output and stay bounded."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from ftp1_jax.data import normalize as norm_mod
from ftp1_jax.data.codecs import BLOSC_DISK
from ftp1_jax.data.codecs import get_codec
from ftp1_jax.data.config import DomainConfig
from ftp1_jax.data.errors import DataError
from ftp1_jax.data.generate import write_synthetic_dataset
from ftp1_jax.data.norm_stats import StatsAccumulator
from ftp1_jax.data.normalize import NormStats
from ftp1_jax.data.normalize import normalize_array
from ftp1_jax.data.sample import SampleSpec
from ftp1_jax.data.source import DomainSource
from ftp1_jax.data.zarr_io import ZarrEpisodeReader

SPEC = SampleSpec(action_horizon=8)


def _domain(root, tactile_size):
    store = root / "D" / "data.zarr"
    write_synthetic_dataset(
        store,
        num_episodes=2,
        episode_lengths=[15, 12],
        seed=3,
        image_codec="none",
        cameras=("camera_main_rgb",),
        camera_size=(24, 24),
        arms=("right",),
        hand="gripper",
        tactile_image_size=tactile_size,
        sensors=[
            {"sensor": "GelSightMini", "group": "gripper", "areas": [0, 1]},
            {"sensor": "ATI-Mini45", "group": "wristft", "areas": [15]},
        ],
    )
    dom = DomainConfig("D", str(store.parent))
    plain = DomainSource(dom, SPEC, None, load_images=False)
    acc = StatsAccumulator()
    for i in range(len(plain)):
        acc.add(plain.raw(i))
    return dom, [acc.finalize(), NormStats.empty()]


def _assert_same(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for k in a:
        if isinstance(a[k], str):
            assert a[k] == b[k], k
        else:
            x, y = np.asarray(a[k]), np.asarray(b[k])
            assert x.dtype == y.dtype and x.shape == y.shape, k
            assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), k


@pytest.mark.parametrize("tactile_size", [(224, 224), (40, 40)])
@pytest.mark.parametrize("on_device", [False, True])
def test_cached_reader_gives_identical_samples(tmp_path, tactile_size, on_device):
    dom, stats = _domain(tmp_path, tactile_size)
    src = DomainSource(dom, SPEC, stats, tactile_images_on_device=on_device)
    rng = np.random.default_rng(0)
    order = np.concatenate([rng.permutation(len(src)) for _ in range(3)])  # many evictions and reuses
    kept = []
    for n, i in enumerate(order):
        got = src[int(i)]
        kept.append((int(i), got, copy.deepcopy(got)))
        if n % 9 == 0:  # a fresh source (empty caches) builds the same sample
            _assert_same(got, DomainSource(dom, SPEC, stats, tactile_images_on_device=on_device)[int(i)])
    for _, got, snapshot in kept:  # recycled decode buffers never alias a sample handed out earlier
        _assert_same(got, snapshot)
    reader = src.readers[0]
    for arr in reader._arrays.values():
        assert len(arr._cache) <= arr._cache_size
        assert len(arr._spares) <= 1
    assert len(src.transforms.inputs[-1].affine_cache) == (1 if on_device else 0)


def test_read_range_is_fresh_and_unaffected_by_buffer_reuse(tmp_path):
    _domain(tmp_path, (224, 224))
    reader = ZarrEpisodeReader(next((tmp_path / "D").glob("*.zarr")), cache_chunks=1)
    key = "right_tactile_data_gripper"
    first = reader.read_range(key, 0, 1)
    want = first.copy()
    first[...] = 0  # the caller owns what it gets
    np.testing.assert_array_equal(reader.read_range(key, 0, 1), want)
    again = reader.read_range(key, 0, 1)
    for f in range(reader.num_frames - 1, 0, -1):  # evict and reuse the chunk buffers many times
        reader.read_range(key, f, f + 1)
    assert reader._array(key)._spares  # buffers were recycled
    np.testing.assert_array_equal(again, want)
    np.testing.assert_array_equal(reader.read_range(key, 0, reader.num_frames)[:1], want)


def test_wrong_size_blosc_chunk_is_rejected_not_filled(tmp_path):
    _domain(tmp_path, (224, 224))
    path = next((tmp_path / "D").glob("*.zarr"))
    reader = ZarrEpisodeReader(path, cache_chunks=1)
    key = "right_tactile_data_gripper"
    arr = reader._array(key)
    for f in range(reader.num_frames):
        reader.read_range(key, f, f + 1)  # leaves a spare buffer of a full chunk
    short = np.zeros((arr.chunks[0] - 1, *arr.chunks[1:]), dtype=arr.dtype)
    arr.chunk_file(1).write_bytes(bytes(get_codec(BLOSC_DISK).encode(short)))
    with pytest.raises(DataError, match="undecodable chunk"):
        reader.read_range(key, arr.chunks[0], arr.chunks[0] + 1)


@pytest.mark.parametrize("norm_type", ["zscore", "quantile"])
@pytest.mark.parametrize("preprocess", [None, "div255_mul2_minus1"])
@pytest.mark.parametrize(
    "shape",
    [
        (2, 3, 40, 40, 3),  # small: byte-wise table gather
        (1, 2, 224, 224, 3),  # byte-pair gather (3 pair positions)
        (3, 150, 150, 1),  # byte-pair gather, one channel
        (2, 130, 130, 2),  # one pair position
        (1, 2, 91, 91, 4),  # two pair positions
        (1, 1, 255, 257, 3),  # odd size: byte-wise
    ],
)
def test_uint8_table_normalisation_is_bitwise_direct(norm_type, preprocess, shape):
    rng = np.random.default_rng(1)
    c = shape[-1]
    x = rng.integers(0, 256, size=shape, dtype=np.uint8)
    x[..., 0] = np.arange(x[..., 0].size).reshape(x.shape[:-1]) % 256  # every value of channel 0
    if norm_type == "zscore":
        params = {"mean": rng.normal(0, 1, c), "std": np.r_[1e-9, rng.uniform(0.2, 2.0, c - 1)]}
    else:
        params = {"q01": rng.normal(-1, 0.1, c), "q99": rng.normal(1, 0.1, c)}
    if preprocess:
        params["input_preprocess"] = preprocess
    want = norm_mod._direct(x, params, norm_type, np.float32)
    for view in (x, x[::-1]):  # contiguous and not
        for _ in range(2):  # the second call uses the cached tables
            got = normalize_array(view, params, norm_type)
            assert got.dtype == want.dtype and got.shape == view.shape
            assert np.array_equal(got, want if view is x else want[::-1])
    # A different parameter value must not hit the same table.
    other = {k: (v + 0.5 if isinstance(v, np.ndarray) else v) for k, v in params.items()}
    assert np.array_equal(
        normalize_array(x, other, norm_type), norm_mod._direct(x, other, norm_type, np.float32)
    )


def test_uint8_table_caches_are_bounded():
    x = np.zeros((300, 300, 1), dtype=np.uint8)
    for n in range(norm_mod._LUT_CACHE_SIZE + 20):
        normalize_array(x, {"mean": np.array([float(n)]), "std": np.array([1.0])}, "zscore")
    assert len(norm_mod._LUT_CACHE) <= norm_mod._LUT_CACHE_SIZE
    assert 0 < len(norm_mod._PAIR_CACHE) <= norm_mod._PAIR_CACHE_SIZE


@pytest.mark.parametrize("dtype", [np.uint8, np.float32, np.float64])
def test_whole_axis_fast_path_equals_gather_scatter(dtype):
    rng = np.random.default_rng(2)
    arr = (rng.random((4, 2, 70, 70, 3)) * 255).astype(dtype)
    params = {"mean": rng.normal(100, 10, 3), "std": rng.uniform(20, 40, 3)}
    got = norm_mod._apply_one(arr, params, [0, 1, 2], 3, "zscore", False, "x", "test")
    # The general path: gather the dims, normalise, scatter into a copy.
    new = normalize_array(arr[..., [0, 1, 2]], params, "zscore")
    want = arr.astype(arr.dtype if arr.dtype.kind == "f" else new.dtype, copy=True)
    want[..., [0, 1, 2]] = new
    assert got.dtype == want.dtype and np.array_equal(got, want)
    assert not np.shares_memory(got, arr)


def test_chunk_paths_with_braces_in_the_folder_name(tmp_path):
    path = tmp_path / "odd {0} {name}" / "x.zarr"
    write_synthetic_dataset(
        path,
        num_episodes=1,
        episode_lengths=[5],
        arms=("right",),
        hand="gripper",
        sensors=[{"sensor": "ATI-Mini45", "group": "wristft", "areas": [15]}],
    )
    reader = ZarrEpisodeReader(path)
    for key in reader.keys:
        assert reader._array(key)._name_fmt.format(0) == str(reader._array(key).chunk_file(0))
        assert len(reader.read_range(key, 0, 5)) == 5


def test_cache_chunks_decodes_each_chunk_once_and_changes_no_value(tmp_path, monkeypatch):
    """``DataConfig.cache_chunks``: a reader sized for every chunk decodes each once over two passes at random
    order; the samples equal those of the default reader, and a bad value is refused."""
    from ftp1_jax.data import zarr_io
    from ftp1_jax.data.config import DataConfig

    dom, stats = _domain(tmp_path, (16, 16))
    decodes = []
    real = zarr_io._ZarrArray._decode_general

    def counting(self, raw):
        decodes.append(self.path.name)
        return real(self, raw)

    monkeypatch.setattr(zarr_io._ZarrArray, "_decode_general", counting)
    monkeypatch.setattr(zarr_io._ZarrArray, "_decode_blosc_into", lambda self, raw: None)
    small = DomainSource(dom, SPEC, stats)
    big = DomainSource(dom, SPEC, stats, cache_chunks=256)
    order = np.random.default_rng(0).permutation(len(big))
    decodes.clear()
    for _ in range(2):
        for i in order:
            _assert_same(big[int(i)], small[int(i)])
    n_big = sum(len(r._arrays[k]._cache) for r in big.readers for k in r._arrays)
    # every chunk the big reader touched is still cached, so the second pass decoded nothing for it
    assert n_big > 0 and all(len(a._cache) <= 256 for r in big.readers for a in r._arrays.values())
    first_pass = len(decodes)
    decodes.clear()
    for i in order:
        big[int(i)]
    assert decodes == [] and first_pass > 0
    with pytest.raises(ValueError, match=r"cache_chunks must be an int >= 1, found 0"):
        DataConfig(cache_chunks=0)
