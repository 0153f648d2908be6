"""Codec registration and the compressor configurations FTP-1 writes.

FTP-1 registers imagecodecs' numcodecs codecs (``imagecodecs_jpegxl``, ``imagecodecs_jpeg2k``, ...) when its
dataset module is imported; upstream ``imagecodecs.numcodecs.register_codecs()`` registers the same ids with
identical decoders.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import numcodecs

# numcodecs Blosc, zstd, clevel 5, BITSHUFFLE: FTP-1's ``compressors="disk"`` (used by every parser).
BLOSC_DISK: dict[str, Any] = {"id": "blosc", "cname": "zstd", "clevel": 5, "shuffle": 2, "blocksize": 0}
# FTP-1's default for a key missing from a compressor dict.
BLOSC_DEFAULT: dict[str, Any] = {"id": "blosc", "cname": "lz4", "clevel": 5, "shuffle": 0, "blocksize": 0}
# FTP-1's get_default_image_compressor(): JPEG XL effort 3, distance 0.3 (lossy), decodingspeed 1.
# The key set is what FTP-1's .zarray holds; "lossless": False matters (imagecodecs' default is lossless).
JPEGXL: dict[str, Any] = {
    "id": "imagecodecs_jpegxl",
    "level": None,
    "effort": 3,
    "distance": 0.3,
    "lossless": False,
    "decodingspeed": 1,
    "photometric": None,
    "planar": None,
    "usecontainer": None,
    "index": None,
    "keeporientation": None,
    "numthreads": None,
}
# Its fallback when libjxl is missing: JPEG 2000 level 50 (lossy).
JPEG2K: dict[str, Any] = {"id": "imagecodecs_jpeg2k", "level": 50}

IMAGE_CODECS: dict[str, dict[str, Any] | None] = {"jpegxl": JPEGXL, "jpeg2k": JPEG2K, "none": None}

# imagecodecs ids of image codecs that have a lossy mode and are lossless only when the config says so.
_LOSSLESS_ONLY_IF_FLAGGED = frozenset(
    {
        "imagecodecs_jpeg",
        "imagecodecs_avif",
        "imagecodecs_heif",
        "imagecodecs_jpegxr",
        "imagecodecs_jpegxs",
        "imagecodecs_webp",
    }
)


def is_lossy_image_codec(config: Mapping[str, Any] | None) -> bool:
    """Whether a ``.zarray`` compressor/filter config is a lossy image codec.

    A lossy stream is not bit-stable across CPUs: its decoder (libjxl, OpenJPEG, libjpeg, ...) picks SIMD
    code paths at run time, so a decoded uint8 pixel may differ by one step between machines (e.g. with and
    without AVX-512). Lossless streams decode to the encoded bytes everywhere. The rules follow imagecodecs'
    numcodecs classes: JPEG XL is lossy only with ``"lossless": false`` (its default is lossless); JPEG 2000
    is lossy with a ``level`` (a compression rate) or ``"reversible": false``; JPEG, AVIF, HEIF, JPEG XR,
    JPEG XS and WebP count as lossy unless ``"lossless": true`` (an option of JPEG and WebP only).
    Everything else (Blosc, zlib, numcodecs' filters, ...) decodes to the same values on every CPU and is
    not flagged.
    """
    if not config:
        return False
    codec_id = str(config.get("id", ""))
    if codec_id == "imagecodecs_jpegxl":
        return config.get("lossless") is False
    if codec_id == "imagecodecs_jpeg2k":
        return bool(config.get("level")) or config.get("reversible") is False
    if codec_id in _LOSSLESS_ONLY_IF_FLAGGED:
        return config.get("lossless") is not True
    return False


@functools.cache
def register_image_codecs() -> None:
    """Register imagecodecs' numcodecs ids (idempotent)."""
    import imagecodecs.numcodecs

    imagecodecs.numcodecs.register_codecs(verbose=False)


@functools.lru_cache(maxsize=256)
def _codec_from_items(items: tuple) -> numcodecs.abc.Codec:
    return numcodecs.get_codec(dict(items))


def get_codec(config: dict[str, Any]) -> numcodecs.abc.Codec:
    """A numcodecs codec for a ``.zarray`` compressor/filter config (imagecodecs ids included)."""
    if str(config.get("id", "")).startswith("imagecodecs_"):
        register_image_codecs()
    return _codec_from_items(tuple(sorted((k, _freeze(v)) for k, v in config.items())))


def _freeze(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    if isinstance(value, dict):
        raise TypeError("nested dict in a codec config is not supported")
    return value
