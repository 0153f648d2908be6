"""Read a PyTorch ``torch.save`` state_dict (zip + pickle format) into numpy WITHOUT importing torch.

A zip checkpoint holds ``<root>/data.pkl`` (the pickle), ``<root>/data/<key>`` (one raw little-endian
storage per key) and optionally ``<root>/byteorder``. The pickle names tensors through
``torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)`` with storages given as persistent
ids ``("storage", <torch.XStorage>, key, location, numel)``. A restricted unpickler allows only those
names (plus ``collections.OrderedDict``) and builds numpy arrays from the raw bytes with the dtype,
shape, strides and offset of each tensor. Legacy (non-zip) files fall back to
``torch.load(weights_only=True)`` when torch is importable.
"""

from __future__ import annotations

import collections
import io
import pathlib
import pickle
import zipfile
from typing import Any

import ml_dtypes
import numpy as np

_STORAGE_DTYPES: dict[str, np.dtype] = {
    "DoubleStorage": np.dtype("<f8"),
    "FloatStorage": np.dtype("<f4"),
    "HalfStorage": np.dtype("<f2"),
    "BFloat16Storage": np.dtype(ml_dtypes.bfloat16),
    "LongStorage": np.dtype("<i8"),
    "IntStorage": np.dtype("<i4"),
    "ShortStorage": np.dtype("<i2"),
    "CharStorage": np.dtype("i1"),
    "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("bool"),
}

_INSTALL_HINT = "install torch with `pip install 'ftp1_jax[torch]'`"


class _StorageType:
    def __init__(self, name: str):
        self.name = name
        self.dtype = _STORAGE_DTYPES[name]


class _Storage:
    def __init__(self, data: np.ndarray):
        self.data = data


def _rebuild_tensor(storage: _Storage, offset: int, size: tuple, stride: tuple, *_: Any) -> np.ndarray:
    data = storage.data
    shape = tuple(int(s) for s in size)
    if not shape:
        return np.array(data[offset], copy=True)
    need = offset + sum((s - 1) * st for s, st in zip(shape, stride)) + 1 if all(shape) else 0
    if need > data.size:
        raise ValueError(
            f"tensor of size {shape} stride {stride} offset {offset} overruns its storage ({data.size})"
        )
    item = data.dtype.itemsize
    view = np.lib.stride_tricks.as_strided(
        data[offset:], shape=shape, strides=tuple(int(st) * item for st in stride), writeable=False
    )
    return np.array(view, copy=True)


def _rebuild_parameter(data: np.ndarray, *_: Any) -> np.ndarray:
    return data


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that only resolves the torch tensor-rebuild / storage names and ``OrderedDict``."""

    def __init__(self, fp, zf: zipfile.ZipFile, root: str, byteorder: str, where: str):
        super().__init__(fp)
        self._zf, self._root, self._byteorder, self._where = zf, root, byteorder, where
        self._cache: dict[str, np.ndarray] = {}

    def find_class(self, module: str, name: str):
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild_tensor
        if module == "torch._utils" and name == "_rebuild_parameter":
            return _rebuild_parameter
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        raise pickle.UnpicklingError(
            f"{self._where}: refusing to load {module}.{name}: only plain state_dicts of tensors are "
            f"supported without torch ({_INSTALL_HINT} and use torch.load for anything else)"
        )

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"):
            raise pickle.UnpicklingError(f"{self._where}: unsupported persistent id {pid!r}")
        storage_type, key, _location, numel = pid[1], str(pid[2]), pid[3], int(pid[4])
        if not isinstance(storage_type, _StorageType):
            raise pickle.UnpicklingError(f"{self._where}: unsupported storage type {storage_type!r}")
        if key not in self._cache:
            raw = self._zf.read(f"{self._root}/data/{key}")
            dtype = storage_type.dtype
            if self._byteorder == "big" and dtype.itemsize > 1:
                dtype = dtype.newbyteorder(">")
            if len(raw) < numel * dtype.itemsize:
                raise ValueError(
                    f"{self._where}: storage {key} has {len(raw)} bytes, needs {numel * dtype.itemsize} "
                    f"({numel} x {storage_type.name})"
                )
            arr = np.frombuffer(raw, dtype=dtype, count=numel)
            self._cache[key] = arr.astype(arr.dtype.newbyteorder("=")) if self._byteorder == "big" else arr
        return _Storage(self._cache[key])


def _torch_load_fallback(path: pathlib.Path) -> dict[str, np.ndarray]:
    try:
        import torch
    except ImportError as e:
        raise ImportError(
            f"{path}: not a zip-format PyTorch checkpoint; reading legacy torch pickles needs torch: "
            f"{_INSTALL_HINT}"
        ) from e
    sd = torch.load(path, map_location="cpu", weights_only=True)
    out = {}
    for k, v in sd.items():
        if not isinstance(v, torch.Tensor):
            raise ValueError(f"{path}: entry {k!r} is a {type(v).__name__}, expected a tensor")
        v = v.detach().cpu()
        out[k] = v.float().numpy() if v.dtype == torch.bfloat16 else v.numpy()
    return out


def load_state_dict(path: str | pathlib.Path, *, upcast_bf16: bool = True) -> dict[str, np.ndarray]:
    """``torch.save(module.state_dict())`` file -> {key: np.ndarray} (C-contiguous copies, file order).

    bf16 tensors become float32 when ``upcast_bf16``. The pickle must be one flat mapping of tensors
    (no wrapper dict); anything else raises with the path and the offending entry.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"PyTorch checkpoint {path} does not exist")
    if not zipfile.is_zipfile(path):
        return _torch_load_fallback(path)
    with zipfile.ZipFile(path) as zf:
        pkls = [n for n in zf.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pkls) != 1:
            raise ValueError(f"{path}: expected one <root>/data.pkl in the zip, found {pkls}")
        root = pkls[0].split("/")[0]
        names = set(zf.namelist())
        byteorder = (
            zf.read(f"{root}/byteorder").decode().strip() if f"{root}/byteorder" in names else "little"
        )
        if byteorder not in ("little", "big"):
            raise ValueError(f"{path}: unknown byteorder {byteorder!r}")
        obj = _RestrictedUnpickler(io.BytesIO(zf.read(pkls[0])), zf, root, byteorder, str(path)).load()
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: expected a state_dict mapping, found {type(obj).__name__}")
    out: dict[str, np.ndarray] = {}
    for k, v in obj.items():
        if not isinstance(v, np.ndarray):
            raise ValueError(f"{path}: entry {k!r} is a {type(v).__name__}, expected a tensor")
        out[str(k)] = v.astype(np.float32) if (upcast_bf16 and v.dtype == ml_dtypes.bfloat16) else v
    return out
