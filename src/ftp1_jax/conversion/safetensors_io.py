"""Read ``.safetensors`` files into numpy without torch (bf16 -> float32 through ml_dtypes).

Format: 8-byte little-endian header length, a JSON header ``{name: {dtype, shape, data_offsets}}`` (plus an
optional ``__metadata__`` string map; ``safetensors.torch.save_model`` puts the names of tied weights it
dropped there, mapping each missing name to the kept one), then the raw little-endian tensor bytes.
"""

from __future__ import annotations

import json
import pathlib
import struct

import ml_dtypes
import numpy as np

_DTYPES: dict[str, np.dtype] = {
    "F64": np.dtype("<f8"),
    "F32": np.dtype("<f4"),
    "F16": np.dtype("<f2"),
    "BF16": np.dtype(ml_dtypes.bfloat16),
    "I64": np.dtype("<i8"),
    "I32": np.dtype("<i4"),
    "I16": np.dtype("<i2"),
    "I8": np.dtype("i1"),
    "U8": np.dtype("u1"),
    "BOOL": np.dtype("bool"),
}
_MAX_HEADER = 100 * 1024 * 1024


def read_safetensors_header(path: str | pathlib.Path) -> tuple[dict[str, dict], dict[str, str], int]:
    """Return (tensor entries {name: {dtype, shape, data_offsets}}, __metadata__ map, data start byte)."""
    path = pathlib.Path(path)
    with path.open("rb") as f:
        head = f.read(8)
        if len(head) != 8:
            raise ValueError(f"{path}: not a safetensors file (shorter than its 8-byte header length)")
        (n,) = struct.unpack("<Q", head)
        if n > _MAX_HEADER:
            raise ValueError(f"{path}: not a safetensors file (header length {n} bytes is implausible)")
        try:
            header = json.loads(f.read(n))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: safetensors header is not valid JSON ({e})") from e
    meta = header.pop("__metadata__", None) or {}
    return header, dict(meta), 8 + n


def load_safetensors_metadata(path: str | pathlib.Path) -> dict[str, str]:
    """The ``__metadata__`` map (e.g. tied name -> kept name); {} when absent."""
    return read_safetensors_header(path)[1]


def load_safetensors(
    path: str | pathlib.Path, *, upcast_bf16: bool = True, keys: set[str] | None = None
) -> dict[str, np.ndarray]:
    """All (or the given) tensors of ``path`` as numpy arrays, in file order.

    bf16 tensors become float32 when ``upcast_bf16`` (exact); other dtypes are kept.
    """
    path = pathlib.Path(path)
    header, _, start = read_safetensors_header(path)
    size = path.stat().st_size
    raw = np.memmap(path, dtype=np.uint8, mode="r") if size > 0 else np.zeros(0, np.uint8)
    out: dict[str, np.ndarray] = {}
    for name, entry in header.items():
        if keys is not None and name not in keys:
            continue
        code = entry.get("dtype")
        if code not in _DTYPES:
            raise ValueError(f"{path}: tensor {name!r} has unsupported dtype {code!r}")
        dtype = _DTYPES[code]
        shape = tuple(int(s) for s in entry["shape"])
        begin, end = (int(o) for o in entry["data_offsets"])
        count = int(np.prod(shape, dtype=np.int64))
        if end - begin != count * dtype.itemsize or start + end > size:
            raise ValueError(
                f"{path}: tensor {name!r} {code}{list(shape)} needs {count * dtype.itemsize} bytes, "
                f"header gives [{begin}, {end}) in a {size - start}-byte data section"
            )
        arr = np.frombuffer(raw[start + begin : start + end].tobytes(), dtype=dtype).reshape(shape)
        if upcast_bf16 and code == "BF16":
            arr = arr.astype(np.float32)
        out[name] = arr
    if keys is not None and (missing := sorted(keys - out.keys())):
        raise KeyError(f"{path}: tensors {missing} not found")
    return out
