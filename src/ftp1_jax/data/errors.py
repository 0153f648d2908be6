"""The one exception type of the data pipeline: every message names where the bad input is."""

from __future__ import annotations


class DataError(ValueError):
    """Bad input data; the message names dataset/file, key, episode and step where known."""


def where(
    path: object = None,
    key: str | None = None,
    episode: int | None = None,
    step: object = None,
    dataset: str | None = None,
) -> str:
    """Format a location as ``dataset=..., file=..., key=..., episode=..., step=...`` (known parts only)."""
    parts = []
    if dataset is not None:
        parts.append(f"dataset={dataset}")
    if path is not None:
        parts.append(f"file={path}")
    if key is not None:
        parts.append(f"key={key}")
    if episode is not None:
        parts.append(f"episode={episode}")
    if step is not None:
        parts.append(f"step={step}")
    return ", ".join(parts)
