"""One domain as a random-access source of model-ready samples (a Grain ``RandomAccessDataSource``).

``DomainSource(domain, spec, stats)`` indexes the frames of a domain folder the way FTP-1 does: ``*.zarr``
children in ``os.listdir`` order, the first ``int(n_episodes * use_trajectory_ratio)`` episodes of each file,
every frame of each (minus frames where both ``lefthand_used`` and ``righthand_used`` are false, when both
keys exist). A LeRobot domain (``DomainConfig.format = "lerobot"``) is one LeRobot dataset behind the same store
API (``data.lerobot.LeRobotEpisodeReader``), indexed the same way. ``source[i]`` reads frame ``i`` (``data.sample.read_example``), applies the domain's input
transforms (``source.transforms``, ``data.transforms.make_transforms``: the same the policy applies) and returns
the model sample (see ``to_model_sample`` for its keys).
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Callable
from collections.abc import Sequence
from typing import Any

import numpy as np

from ftp1_jax.data.config import DomainConfig
from ftp1_jax.data.errors import DataError
from ftp1_jax.data.errors import where
from ftp1_jax.data.normalize import NormStats
from ftp1_jax.data.sample import SampleSpec
from ftp1_jax.data.sample import read_example
from ftp1_jax.data.sample import sample_transforms
from ftp1_jax.data.transforms import apply
from ftp1_jax.data.transforms import make_transforms
from ftp1_jax.data.zarr_io import ZarrEpisodeReader


def list_zarr_files(folder: str | os.PathLike) -> list[pathlib.Path]:
    """Direct children ending in ``.zarr``, in ``os.listdir`` order (as FTP-1; not sorted)."""
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise DataError(f"domain folder does not exist: {folder}")
    files = [folder / n for n in os.listdir(folder) if n.endswith(".zarr")]
    if not files:
        raise DataError(f"domain folder holds no *.zarr: {folder}")
    return files


def to_model_sample(example: dict, *, domain: str, domain_id: int, norm_domain: str) -> dict:
    """A transformed example (``data.transforms``) -> the flat dict handed to the model (one sample; a batch
    stacks these along a new axis 0):

    - ``state`` (T_s, 120) float32 normalised; ``state_mask`` (T_s,) bool
    - ``actions`` (H, 120) float32 normalised; ``action_mask`` (H, 120) float32 (1 = supervised) (training)
    - ``images/<cam>_<i>`` (h, w, 3) uint8; ``image_masks/<cam>_<i>`` bool
    - ``tactile/<key>`` (T_t, N, *D) float32 normalised; ``tactile_area/<key>`` (N,) int32 (0..47);
      ``tactile_present/<key>`` bool; ``tactile_sensor/<key>``, ``tactile_type/<key>`` str
    - ``prompt`` str; ``domain`` str; ``domain_id`` int32; ``norm_domain`` str

    With ``tactile_images_on_device``, image-type tactile entries stay uint8 (T_t, N, 224, 224, 3) and come
    with ``tactile_affine/<key>`` (2, C) float32 [scale; offset] and ``tactile_clip/<key>`` float32: the
    model computes ``clip(x * scale + offset, -clip, clip)`` (equal to host normalisation up to float32
    rounding, ~1e-6). The policy builds its model inputs from the same dict.
    """
    out = {k: v for k, v in example.items() if k != "action_real_horizon"}
    out["state"] = np.asarray(example["state"], np.float32)
    out["state_mask"] = np.ones(np.shape(example["state"])[0], dtype=bool)
    for k in ("actions", "action_mask"):
        if k in example:
            out[k] = np.asarray(example[k], np.float32)
    for k, v in example.items():
        if k.startswith("images/"):
            out[f"image_masks/{k.split('/', 1)[1]}"] = np.True_
        elif k.startswith("tactile/"):
            out[k] = v if v.dtype == np.uint8 else np.asarray(v, np.float32)
            out[f"tactile_present/{k.split('/', 1)[1]}"] = np.True_
    out.update(domain=domain, domain_id=np.int32(domain_id), norm_domain=norm_domain)
    return out


def open_domain(domain: DomainConfig, *, cache_chunks: int = 4) -> tuple[list[pathlib.Path], list[Any]]:
    """(files, readers) of a domain: one ``ZarrEpisodeReader`` per ``*.zarr`` child, or for a LeRobot domain
    (``format = "lerobot"``) one ``LeRobotEpisodeReader`` of the dataset folder (the same store API)."""
    if domain.format == "lerobot":
        from ftp1_jax.data.lerobot import LeRobotEpisodeReader

        root = pathlib.Path(domain.path)
        if not root.is_dir():
            raise DataError(f"domain folder does not exist: {root}")
        return [root], [LeRobotEpisodeReader(root, domain.mapping_path())]
    files = list_zarr_files(domain.path)
    return files, [ZarrEpisodeReader(f, cache_chunks=cache_chunks) for f in files]


class DomainSource:
    """Random access to the samples of one domain entry; ``len`` = number of indexed frames."""

    def __init__(
        self,
        domain: DomainConfig,
        spec: SampleSpec,
        stats: Sequence[NormStats] | None,
        *,
        domain_id: int = 0,
        episodes: Sequence[int] | None = None,
        load_images: bool = True,
        tactile_images_on_device: bool = False,
        cache_chunks: int = 4,
    ):
        self.domain = domain
        self.tactile_images_on_device = tactile_images_on_device
        self.spec = spec
        self.stats = list(stats) if stats is not None else None
        self.domain_id = domain_id
        self.load_images = load_images
        self.files, self.readers = open_domain(domain, cache_chunks=cache_chunks)
        rows = []  # (file, episode, step, counter)
        counter = 0
        keep_set = set(episodes) if episodes is not None else None
        for fi, r in enumerate(self.readers):
            n_keep = int(r.num_episodes * domain.use_trajectory_ratio)
            both = "lefthand_used" in r and "righthand_used" in r
            for e in range(n_keep):
                if keep_set is None or counter in keep_set:
                    length = r.episode_length(e)
                    steps = np.arange(length)
                    if both:
                        used = r.read("lefthand_used", e, slice(None)).astype(bool) | r.read(
                            "righthand_used", e, slice(None)
                        ).astype(bool)
                        steps = steps[used]
                    rows.append(
                        np.stack(
                            [
                                np.full_like(steps, fi),
                                np.full_like(steps, e),
                                steps,
                                np.full_like(steps, counter),
                            ],
                            1,
                        )
                    )
                counter += 1
        self.num_episodes = counter
        self.transforms = make_transforms(
            domain=domain.name,
            image_size=spec.image_size,
            tactile_image_size=spec.tactile_image_size,
            use_domain_condition=spec.use_domain_condition,
            stats=self.stats,
            tactile_images_on_device=tactile_images_on_device,
        )
        self.raw_transforms = sample_transforms(spec, domain.name)  # ``transforms`` without ``Normalize``
        self.index = np.concatenate(rows, 0) if rows else np.zeros((0, 4), dtype=np.int64)

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def locate(self, i: int) -> tuple[int, int, int]:
        """(file index, episode in file, step in episode) of sample ``i``."""
        if not 0 <= i < len(self):
            raise IndexError(f"domain {self.domain.name}: index {i} outside [0, {len(self)})")
        fi, e, s, _ = self.index[i]
        return int(fi), int(e), int(s)

    def raw(self, i: int) -> dict[str, Any]:
        """The un-normalised FTP-1 sample of frame ``i``: the flat example of ``read_example`` through
        ``sample_transforms`` (keys and shapes in ``data.sample``); a ``DataError`` gets where the sample is."""
        return self._located(self._raw, i)

    def __getitem__(self, i: int) -> dict:
        """The model sample of frame ``i``; a ``DataError`` gets the sample's dataset, file, episode, step."""
        return self._located(self._sample, i)

    def _located(self, build: Callable[[int], dict[str, Any]], i: int) -> dict[str, Any]:
        """``build(i)``; a ``DataError`` it raises gets sample ``i``'s dataset, file, episode and step."""
        i = int(i)
        try:
            return build(i)
        except DataError as err:
            fi, e, s = self.locate(i)
            raise DataError(
                f"{err}; while building sample {i} at "
                f"{where(dataset=self.domain.name, path=self.files[fi], episode=e, step=s)}"
            ) from err

    def _example(self, i: int) -> dict[str, Any]:
        fi, e, s = self.locate(i)
        return read_example(
            self.readers[fi], e, s, self.spec, dataset=self.domain.name, load_images=self.load_images
        )

    def _raw(self, i: int) -> dict[str, Any]:
        return apply(self.raw_transforms.inputs, self._example(i))

    def _sample(self, i: int) -> dict:
        out = to_model_sample(
            apply(self.transforms.inputs, self._example(i)),
            domain=self.domain.name,
            domain_id=self.domain_id,
            norm_domain=self.domain.norm_domain,
        )
        out["data_index"] = np.int64(i)
        return out
