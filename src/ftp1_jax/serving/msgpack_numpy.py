"""msgpack encoding of numpy-bearing dicts, wire-compatible with openpi-client's ``msgpack_numpy``.

An ndarray travels as ``{b"__ndarray__": True, b"data": <C-order bytes>, b"dtype": <dtype.str>, b"shape":
<list>}`` and a numpy scalar as ``{b"__npgeneric__": True, b"data": <python value>, b"dtype": <dtype.str>}``
(the marker keys are msgpack *bin* values, as openpi sends them). Object, void and complex dtypes are
refused in both directions, so decoding never runs pickle or builds Python objects from a client's bytes.
Objects with ``__array__`` (e.g. ``jax.Array``) are sent as ndarrays.

Decoded arrays are zero-copy, read-only views of the received frame.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

_REFUSED_KINDS = "OVc"


class CodecError(ValueError):
    """A value cannot be encoded, or a frame is not a valid msgpack-numpy message."""


def _check_dtype(dtype: np.dtype, where: str) -> None:
    if dtype.kind in _REFUSED_KINDS:
        raise CodecError(f"{where}: dtype {dtype} (object/void/complex) is not allowed on the wire")


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype, "encode ndarray")
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype, "encode numpy scalar")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    if hasattr(obj, "__array__") and not isinstance(obj, str | bytes):
        return _encode(np.asarray(obj))
    raise CodecError(f"encode: cannot serialise a value of type {type(obj).__name__}")


def _decode_ndarray(obj: dict) -> np.ndarray:
    try:
        dtype = np.dtype(obj[b"dtype"])
        shape = tuple(int(d) for d in obj[b"shape"])
        data = obj[b"data"]
    except (KeyError, TypeError, ValueError) as exc:
        raise CodecError(f"decode ndarray: malformed header {_header(obj)} ({exc})") from exc
    _check_dtype(dtype, "decode ndarray")
    if not isinstance(data, bytes):
        raise CodecError(f"decode ndarray: expected bin data, found {type(data).__name__}")
    if any(d < 0 for d in shape):
        raise CodecError(f"decode ndarray: negative dimension in shape {shape}")
    expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if expected != len(data):
        raise CodecError(
            f"decode ndarray: shape {shape} and dtype {dtype} need {expected} bytes, found {len(data)}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _decode_generic(obj: dict) -> np.generic:
    try:
        dtype = np.dtype(obj[b"dtype"])
        data = obj[b"data"]
    except (KeyError, TypeError, ValueError) as exc:
        raise CodecError(f"decode numpy scalar: malformed header {_header(obj)} ({exc})") from exc
    _check_dtype(dtype, "decode numpy scalar")
    try:
        return dtype.type(data)
    except (TypeError, ValueError, OverflowError) as exc:
        raise CodecError(f"decode numpy scalar: {data!r:.80} is not a valid {dtype}") from exc


def _header(obj: dict) -> str:
    return repr({k: v for k, v in obj.items() if k != b"data"})[:200]


def _object_hook(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        return _decode_ndarray(obj)
    if b"__npgeneric__" in obj:
        return _decode_generic(obj)
    return obj


def packb(obj: Any) -> bytes:
    """Encode ``obj`` (dicts, lists, str, numbers, numpy arrays and scalars) as one msgpack frame."""
    try:
        return msgpack.packb(obj, default=_encode, use_bin_type=True)
    except CodecError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise CodecError(f"encode: {exc}") from exc


def unpackb(data: bytes) -> Any:
    """Decode one msgpack-numpy frame; raise ``CodecError`` if it is not valid msgpack or a bad array."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise CodecError(f"decode: expected bytes, found {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_object_hook, raw=False, strict_map_key=False)
    except CodecError:
        raise
    except (
        Exception
    ) as exc:  # msgpack raises several unrelated types (ExtraData, FormatError, ValueError, ...)
        detail = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        raise CodecError(f"decode: not a valid msgpack frame ({detail})") from exc
