"""Convert a LeRobot dataset (v2.1 / v3.0) into FTP-1's zarr contract, through a LeRobot mapping.

``convert_lerobot_to_zarr(src, dst, mapping)`` writes one zarr v2 store ``dst`` (FTP-1's layout,
``data.zarr_io.ZarrEpisodeWriter``) holding every episode of ``src`` under the FTP-1 keys the mapping gives
(``data.lerobot.LeRobotEpisodeReader``: cameras, arm / hand / supplementary joints with ``*_hand_joints_idx``,
``sub_task_instruction``, tactile groups with their area, sensor and type keys). The zarr reader and FTP-1's own
``ZarrDataset`` then read it; put it in a domain folder (``<folder>/<name>.zarr``).

FTP-1's contract has no action key: actions are the future states. A mapping whose actions come from a LeRobot
action feature therefore cannot be written faithfully; that is an error unless ``actions_from_state=True``
accepts that the converted store trains on future states instead.
"""

from __future__ import annotations

import os
import pathlib

from ftp1_jax.data.lerobot import LeRobotEpisodeReader
from ftp1_jax.data.lerobot import LeRobotMapping
from ftp1_jax.data.zarr_io import ZarrEpisodeWriter

STRING_WIDTH = 100  # fixed width of the store's string arrays (FTP-1 pads its first episode to 100 as well)


def convert_lerobot_to_zarr(
    src: str | os.PathLike,
    dst: str | os.PathLike,
    mapping: LeRobotMapping | str | os.PathLike,
    *,
    image_codec: str = "jpegxl",
    actions_from_state: bool = False,
    progress: bool = False,
) -> dict[str, int]:
    """Write ``dst`` from ``src``; returns ``{"episodes": E, "frames": N}``. ``image_codec`` as
    ``ZarrEpisodeWriter`` (``"none"`` keeps the decoded camera frames exactly)."""
    dst = pathlib.Path(dst)
    if dst.exists():
        raise FileExistsError(f"destination exists (the converter writes a new store): {dst}")
    reader = LeRobotEpisodeReader(src, mapping)
    if reader.mapping.action_feature is not None and not actions_from_state:
        raise ValueError(
            f"mapping {reader.mapping.source} takes actions from the LeRobot feature "
            f"{reader.mapping.action_feature!r}, but FTP-1's zarr contract has no action key (its actions are the "
            "future states); pass --actions-from-state to convert anyway, or train on the LeRobot domain directly"
        )
    string_keys = [k for k in reader.keys if reader.dtype(k).kind == "U"]
    texts = [
        *reader.dataset.tasks.values(),
        reader.mapping.prompt or "",
        *(g.sensor for g in reader.mapping.tactile),
    ]
    width = max(STRING_WIDTH, *(len(t) for t in texts))  # every string of any episode fits the first's width
    frames = 0
    try:
        with ZarrEpisodeWriter(dst, image_codec=image_codec) as writer:
            for e in range(reader.num_episodes):
                lo, hi = reader.episode_bounds(e)
                data = {k: reader.read_range(k, lo, hi) for k in reader.keys}
                for k in string_keys:
                    data[k] = data[k].astype(f"<U{width}")
                writer.add_episode(data)
                frames += hi - lo
                if progress:
                    print(f"episode {e + 1}/{reader.num_episodes}: {hi - lo} frames", flush=True)
    finally:
        reader.close()
    return {"episodes": reader.num_episodes, "frames": frames}
