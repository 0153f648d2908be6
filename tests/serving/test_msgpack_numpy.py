"""The msgpack-numpy codec: exact round trips, openpi's wire layout, refusal of unsafe dtypes and bad frames."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from ftp1_jax.serving.msgpack_numpy import CodecError
from ftp1_jax.serving.msgpack_numpy import packb
from ftp1_jax.serving.msgpack_numpy import unpackb

DTYPES = [
    "uint8",
    "int8",
    "int16",
    "int32",
    "int64",
    "uint16",
    "uint32",
    "float16",
    "float32",
    "float64",
    "bool",
]


@pytest.mark.parametrize("dtype", DTYPES)
def test_ndarray_round_trip_is_bit_exact(dtype: str) -> None:
    rng = np.random.default_rng(3)
    arr = (rng.standard_normal((3, 5, 2)) * 100).astype(dtype)
    out = unpackb(packb({"x": arr}))["x"]
    assert out.dtype == arr.dtype and out.shape == (3, 5, 2)
    assert out.tobytes() == arr.tobytes()


def test_nested_structure_scalars_strings_and_non_contiguous() -> None:
    base = np.arange(24, dtype=np.float32).reshape(4, 6)
    obj = {
        "a": {"b": base[:, ::2], "c": [np.int64(7), "text", 1.5, None]},
        "s": np.array(["GelSightMini", "DIGIT"]),
        "empty": np.zeros((0, 3), np.uint8),
        "flag": np.bool_(True),
    }
    out = unpackb(packb(obj))
    np.testing.assert_array_equal(out["a"]["b"], base[:, ::2])
    assert out["a"]["c"][0] == 7 and type(out["a"]["c"][0]) is np.int64
    assert out["a"]["c"][1:] == ["text", 1.5, None]
    assert out["s"].tolist() == ["GelSightMini", "DIGIT"]
    assert out["empty"].shape == (0, 3) and out["empty"].dtype == np.uint8
    assert type(out["flag"]) is np.bool_ and bool(out["flag"])


def test_wire_layout_matches_openpi() -> None:
    arr = np.arange(6, dtype=np.int16).reshape(2, 3)
    raw = msgpack.unpackb(packb({"x": arr, "g": np.float32(2.5)}))
    assert raw["x"] == {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": "<i2", b"shape": [2, 3]}
    assert raw["g"] == {b"__npgeneric__": True, b"data": 2.5, b"dtype": "<f4"}


def test_decodes_a_frame_built_the_openpi_way() -> None:
    arr = np.linspace(0, 1, 10, dtype=np.float64).reshape(5, 2)
    frame = msgpack.packb(
        {"state": {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": (5, 2)}},
        use_bin_type=True,
    )
    np.testing.assert_array_equal(unpackb(frame)["state"], arr)


@pytest.mark.parametrize(
    "value",
    [
        np.zeros(2, np.complex64),
        np.array([object()], dtype=object),
        np.zeros(2, dtype="V4"),
        np.complex128(1j),
    ],
)
def test_refuses_object_void_complex_on_encode(value: object) -> None:
    with pytest.raises(CodecError, match="not allowed on the wire"):
        packb({"x": value})


@pytest.mark.parametrize("dtype", ["|O", "<c8", "|V4"])
def test_refuses_object_void_complex_on_decode(dtype: str) -> None:
    frame = msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": dtype, b"shape": [1]})
    with pytest.raises(CodecError, match="not allowed on the wire"):
        unpackb(frame)


def test_rejects_size_mismatch_garbage_and_unknown_types() -> None:
    short = msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]})
    with pytest.raises(CodecError, match="need 8 bytes, found 7"):
        unpackb(short)
    with pytest.raises(CodecError, match="not a valid msgpack frame"):
        unpackb(b"\xc1\xc1\xc1")
    with pytest.raises(CodecError, match="not a valid msgpack frame"):
        unpackb(packb({"a": 1}) + b"\x01")  # trailing bytes
    with pytest.raises(CodecError, match="cannot serialise a value of type set"):
        packb({"x": {1, 2}})
