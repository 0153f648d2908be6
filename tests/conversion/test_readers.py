"""Torch-free readers: zip-pickle state_dicts and safetensors."""

from __future__ import annotations

import collections
import json
import pickle
import struct
import sys
import types
import zipfile
from unittest import mock

import ml_dtypes
import numpy as np
import pytest
from safetensors.numpy import load_file

from ftp1_jax.conversion.safetensors_io import load_safetensors
from ftp1_jax.conversion.safetensors_io import load_safetensors_metadata
from ftp1_jax.conversion.torch_pickle import load_state_dict

# ---- a tiny torch-format writer (no torch): fake torch modules only while pickling ----------------


class _Tensor:
    def __init__(self, key: str, storage_name: str, numel: int, offset: int, size: tuple, stride: tuple):
        self.key, self.storage_name, self.numel = key, storage_name, numel
        self.offset, self.size, self.stride = offset, size, stride


def _write_torch_zip(path, entries: dict[str, _Tensor], storages: dict[str, bytes], byteorder="little"):
    torch_mod = types.ModuleType("torch")
    utils_mod = types.ModuleType("torch._utils")

    def _rebuild_tensor_v2(*args):  # never called while writing
        raise AssertionError(args)

    _rebuild_tensor_v2.__module__ = "torch._utils"
    _rebuild_tensor_v2.__qualname__ = "_rebuild_tensor_v2"
    utils_mod._rebuild_tensor_v2 = _rebuild_tensor_v2
    storage_classes = {}
    for name in {t.storage_name for t in entries.values()}:
        cls = type(name, (), {"__module__": "torch"})
        setattr(torch_mod, name, cls)
        storage_classes[name] = cls
    torch_mod._utils = utils_mod

    class _Storage:
        def __init__(self, t):
            self.t = t

    class _Pickler(pickle.Pickler):
        def persistent_id(self, obj):
            if isinstance(obj, _Storage):
                t = obj.t
                return ("storage", storage_classes[t.storage_name], t.key, "cpu", t.numel)
            return None

        def reducer_override(self, obj):
            if isinstance(obj, _Tensor):
                return _rebuild_tensor_v2, (
                    _Storage(obj),
                    obj.offset,
                    obj.size,
                    obj.stride,
                    False,
                    collections.OrderedDict(),
                )
            return NotImplemented

    import io

    buf = io.BytesIO()
    with mock.patch.dict(sys.modules, {"torch": torch_mod, "torch._utils": utils_mod}):
        _Pickler(buf, protocol=2).dump(collections.OrderedDict(entries))
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", buf.getvalue())
        zf.writestr("archive/byteorder", byteorder)
        for key, raw in storages.items():
            zf.writestr(f"archive/data/{key}", raw)


def test_torch_pickle_reads_t3_fixture_files(shared_reference):
    fixture = shared_reference / "t3_fixtures" / "tiny_a"
    meta = json.loads((fixture / "fixture_meta.json").read_text())
    for rel, listing in meta["state_dicts"].items():
        sd = load_state_dict(fixture / rel)
        assert list(sd) == [e["key"] for e in listing]
        for e in listing:
            assert sd[e["key"]].shape == tuple(e["shape"])
            assert sd[e["key"]].dtype == np.float32
            assert sd[e["key"]].flags.c_contiguous
    trunk = load_state_dict(fixture / "checkpoint" / "trunk.pth")
    # LayerNorm weights were drawn as 1 + 0.2 N(0,1): mean near 1, clearly not constant
    assert abs(float(trunk["norm.weight"].mean()) - 1.0) < 0.1
    assert float(trunk["norm.weight"].std()) > 0.1


def test_torch_pickle_strides_offsets_and_dtypes(tmp_path):
    base = np.arange(24, dtype=np.float32)
    bf = np.array([1.5, -2.0, 3.25, 0.0], dtype=ml_dtypes.bfloat16)
    ints = np.array([7, -3, 2**40], dtype=np.int64)
    entries = {
        # (3, 4) transposed view of a (4, 3) block starting at element 2
        "w_t": _Tensor("0", "FloatStorage", 24, 2, (3, 4), (1, 3)),
        "w": _Tensor("0", "FloatStorage", 24, 0, (2, 3), (3, 1)),
        "half": _Tensor("1", "BFloat16Storage", 4, 1, (3,), (1,)),
        "ids": _Tensor("2", "LongStorage", 3, 0, (3,), (1,)),
        "scalar": _Tensor("0", "FloatStorage", 24, 5, (), ()),
    }
    storages = {"0": base.tobytes(), "1": bf.tobytes(), "2": ints.tobytes()}
    path = tmp_path / "sd.pth"
    _write_torch_zip(path, entries, storages)
    sd = load_state_dict(path)
    np.testing.assert_array_equal(sd["w_t"], base[2:14].reshape(4, 3).T)
    np.testing.assert_array_equal(sd["w"], base[:6].reshape(2, 3))
    assert sd["half"].dtype == np.float32
    np.testing.assert_array_equal(sd["half"], np.array([-2.0, 3.25, 0.0], np.float32))
    assert sd["ids"].dtype == np.int64 and sd["ids"].tolist() == [7, -3, 2**40]
    assert sd["scalar"].shape == () and float(sd["scalar"]) == 5.0
    kept = load_state_dict(path, upcast_bf16=False)
    assert kept["half"].dtype == ml_dtypes.bfloat16


def test_torch_pickle_big_endian(tmp_path):
    base = np.arange(6, dtype=">f4")
    path = tmp_path / "be.pth"
    _write_torch_zip(
        path, {"x": _Tensor("0", "FloatStorage", 6, 0, (2, 3), (3, 1))}, {"0": base.tobytes()}, "big"
    )
    np.testing.assert_array_equal(load_state_dict(path)["x"], np.arange(6, dtype=np.float32).reshape(2, 3))


def test_torch_pickle_refuses_other_globals(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    path = tmp_path / "evil.pth"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", pickle.dumps({"x": Evil()}, protocol=2))
    with pytest.raises(pickle.UnpicklingError, match=r"refusing to load (__builtin__|builtins)\.print"):
        load_state_dict(path)


def test_torch_pickle_legacy_file_without_torch_says_how_to_install(tmp_path):
    path = tmp_path / "legacy.pth"
    path.write_bytes(pickle.dumps({"x": 1}))  # not a zip archive
    with (
        mock.patch.dict(sys.modules, {"torch": None}),
        pytest.raises(ImportError, match=r"ftp1_jax\[torch\]"),
    ):
        load_state_dict(path)


def test_safetensors_matches_reference_reader(shared_reference):
    path = shared_reference / "ftp1_fixtures" / "tiny_a" / "checkpoint" / "model.safetensors"
    ours, ref = load_safetensors(path), load_file(path)
    assert set(ours) == set(ref)
    for k in ref:
        assert ours[k].dtype == ref[k].dtype and ours[k].shape == ref[k].shape
        np.testing.assert_array_equal(ours[k], ref[k])
    meta = load_safetensors_metadata(path)
    tied = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
    assert meta[tied] == "paligemma_with_expert.paligemma.lm_head.weight"
    assert tied not in ours


def _write_safetensors(path, tensors: dict[str, tuple[str, np.ndarray]], metadata=None):
    header, blobs, off = {}, [], 0
    for name, (code, arr) in tensors.items():
        raw = arr.tobytes()
        header[name] = {"dtype": code, "shape": list(arr.shape), "data_offsets": [off, off + len(raw)]}
        blobs.append(raw)
        off += len(raw)
    if metadata:
        header["__metadata__"] = metadata
    h = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def test_safetensors_bf16_upcast_and_errors(tmp_path):
    bf = np.array([[1.0, -0.5], [3.0, 1e-3]], dtype=ml_dtypes.bfloat16)
    path = tmp_path / "a.safetensors"
    _write_safetensors(path, {"w": ("BF16", bf), "i": ("I32", np.array([1, 2], np.int32))}, {"k": "v"})
    out = load_safetensors(path)
    assert out["w"].dtype == np.float32
    np.testing.assert_array_equal(out["w"], bf.astype(np.float32))
    assert out["i"].tolist() == [1, 2]
    assert load_safetensors(path, upcast_bf16=False)["w"].dtype == ml_dtypes.bfloat16
    assert load_safetensors_metadata(path) == {"k": "v"}
    with pytest.raises(KeyError, match="nope"):
        load_safetensors(path, keys={"w", "nope"})
    bad = tmp_path / "bad.safetensors"
    _write_safetensors(bad, {"w": ("F32", np.zeros(3, np.float32))})
    raw = bad.read_bytes().replace(b'"shape": [3]', b'"shape": [4]')
    bad.write_bytes(raw)
    with pytest.raises(ValueError, match=r"tensor 'w' F32\[4\] needs 16 bytes"):
        load_safetensors(bad)
