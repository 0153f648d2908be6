"""The data configuration: which domains, how samples are cut, how they are normalised.

``DataConfig`` is a frozen dataclass built from a plain dict (``DataConfig.from_dict``), so a training TOML
embeds it as its ``[data]`` table, e.g.::

    [data]
    mixture = "ftp1_26_sources"   # configs/data/<mixture>.json (sources, scales, sensors)
    root = "data/ftp1"            # folder holding one sub-folder per source
    action_horizon = 32
    norm_stats_dir = "assets/ftp1/ftp1_pretrain"

Domains come from exactly one of: ``domains`` (explicit ``[[data.domains]]`` tables), ``dataset_config``
(an FTP-1 ``--dataset_config_path`` JSON, read as it is; relative paths resolve against its folder), or
``mixture`` (a file under ``configs/data/``). See ``docs/data.md``.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import tomllib
from collections.abc import Mapping
from typing import Any

from ftp1_jax.data.sample import SampleSpec

DOMAIN_FORMATS = ("zarr", "lerobot")


@dataclasses.dataclass(frozen=True)
class DomainConfig:
    """One domain (an FTP-1 dataset-config entry): a folder of ``*.zarr`` files, or (``format = "lerobot"``) a
    LeRobot dataset folder read through the LeRobot ``mapping`` JSON (``data/lerobot.py``; a relative mapping path
    is looked up beside the dataset first, then from the working directory).

    ``sample_scale`` multiplies how often the domain is sampled (FTP-1 writes it as repeated entries; the
    pipeline expands it the same way: ``floor(scale)`` full copies plus one partial copy keeping the first
    ``int(n_episodes * frac)`` episodes of each file).
    """

    name: str
    path: str
    use_trajectory_ratio: float = 1.0
    norm_stats_domain_name: str = ""
    sample_scale: float = 1.0
    embodiment: str = ""
    enabled: bool = True
    format: str = "zarr"  # "zarr" (FTP-1's contract) or "lerobot" (a LeRobot v2.1 / v3.0 dataset)
    mapping: str = ""  # format "lerobot": the mapping JSON (which features are cameras, state, actions, ...)

    def __post_init__(self) -> None:
        if self.format not in DOMAIN_FORMATS:
            raise ValueError(
                f"domain {self.name!r}: format must be one of {DOMAIN_FORMATS}, found {self.format!r}"
            )
        if (self.format == "lerobot") != bool(self.mapping):
            raise ValueError(
                f"domain {self.name!r}: a LeRobot domain (format 'lerobot') needs a mapping file and a zarr one takes "
                f"none, found format {self.format!r} and mapping {self.mapping!r}"
            )
        if not 0.0 < self.use_trajectory_ratio <= 1.0:
            raise ValueError(
                f"domain {self.name!r}: use_trajectory_ratio must be in (0, 1], found {self.use_trajectory_ratio}"
            )
        if self.sample_scale < 0:
            raise ValueError(f"domain {self.name!r}: sample_scale must be >= 0, found {self.sample_scale}")

    @property
    def norm_domain(self) -> str:
        return self.norm_stats_domain_name or self.name

    def mapping_path(self) -> pathlib.Path:
        """The LeRobot mapping file: absolute as given, else beside the dataset when there, else as given."""
        p = pathlib.Path(self.mapping)
        if not p.is_absolute() and (pathlib.Path(self.path) / p).is_file():
            return pathlib.Path(self.path) / p
        return p


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Everything the data pipeline needs; see the module docstring for how domains are named."""

    mixture: str = ""
    root: str = ""
    dataset_config: str = ""
    domains: tuple[DomainConfig, ...] = ()
    action_horizon: int = 32
    action_down_sample_steps: int = 1
    state_history: tuple[int, ...] = ()
    image_history: tuple[int, ...] = ()
    tactile_history: tuple[int, ...] = ()
    proprioception_pose_rep: str = "relative"
    action_pose_rep: str = "relative"
    proprioception_joint_rep: str = "abs"
    action_joint_rep: str = "mix"
    image_size: tuple[int, int] = (224, 224)
    tactile_image_size: tuple[int, int] = (224, 224)  # image tactile areas are resized to this (FTP-1: 224)
    use_domain_condition: bool = False
    strict_sensors: bool = False  # True: unregistered / mismatched tactile sensors are errors (SampleSpec)
    norm_type: str = "zscore"
    norm_mode: str = "all"
    norm_time_dim: bool = False
    norm_stats_dir: str = ""
    val_ratio: float = 0.0
    seed: int = 42
    tactile_images_on_device: bool = True
    num_read_threads: int = 0
    # >0: that many Grain worker processes build the batches (each its own interpreter: the example building
    # is Python and holds the GIL, so threads do not scale it). 0: in the training process.
    num_workers: int = 0
    # decoded time-chunks kept per zarr array and reader (an LRU). The default suits streaming large data;
    # a small dataset sampled at random (the sim quickstart) decodes each chunk once with a few hundred.
    cache_chunks: int = 4
    prefetch: int = 2
    on_bad_sample: str = "raise"  # "raise": a DataError stops training; "skip": drop it, count it

    def __post_init__(self) -> None:
        doms = tuple(d if isinstance(d, DomainConfig) else DomainConfig(**d) for d in self.domains)
        object.__setattr__(self, "domains", doms)
        for name in ("state_history", "image_history", "tactile_history", "image_size", "tactile_image_size"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        if self.norm_type not in ("zscore", "quantile"):
            raise ValueError(f"DataConfig.norm_type must be 'zscore' or 'quantile', found {self.norm_type!r}")
        if self.norm_mode not in ("all", "joint", "none"):
            raise ValueError(
                f"DataConfig.norm_mode must be 'all', 'joint' or 'none', found {self.norm_mode!r}"
            )
        for name in ("num_read_threads", "num_workers"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"DataConfig.{name} must be an int >= 0, found {value!r}")
        if not isinstance(self.cache_chunks, int) or self.cache_chunks < 1:
            raise ValueError(f"DataConfig.cache_chunks must be an int >= 1, found {self.cache_chunks!r}")
        if self.on_bad_sample not in ("raise", "skip"):
            raise ValueError(
                f"DataConfig.on_bad_sample must be 'raise' or 'skip', found {self.on_bad_sample!r}"
            )
        if self.val_ratio != 0.0:
            raise ValueError(
                f"DataConfig.val_ratio={self.val_ratio}: train/val splits are not implemented yet (every frame is "
                "used for training, as FTP-1 does with val_ratio 0)"
            )
        sources = sum(bool(x) for x in (self.mixture, self.dataset_config, self.domains))
        if sources > 1:
            raise ValueError("DataConfig: give only one of mixture, dataset_config, domains")
        self.sample_spec()  # validates the representation fields

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DataConfig:
        """Build from a plain dict (a TOML ``[data]`` table or JSON); unknown keys are an error."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"DataConfig: unknown fields {unknown}; known: {sorted(known)}")
        kw = dict(d)
        if "domains" in kw:
            kw["domains"] = tuple(
                x if isinstance(x, DomainConfig) else DomainConfig(**dict(x)) for x in kw["domains"]
            )
        return cls(**kw)

    @classmethod
    def load(cls, path: str | pathlib.Path) -> DataConfig:
        """From a JSON or TOML file holding the same dict (a TOML file may nest it under ``[data]``)."""
        path = pathlib.Path(path)
        text = path.read_text()
        payload = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
        if "data" in payload and isinstance(payload["data"], dict):
            payload = payload["data"]
        return cls.from_dict(payload)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["domains"] = [dataclasses.asdict(x) for x in self.domains]
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}

    def sample_spec(self) -> SampleSpec:
        return SampleSpec(
            action_horizon=self.action_horizon,
            action_down_sample_steps=self.action_down_sample_steps,
            proprioception_pose_rep=self.proprioception_pose_rep,
            action_pose_rep=self.action_pose_rep,
            proprioception_joint_rep=self.proprioception_joint_rep,
            action_joint_rep=self.action_joint_rep,
            state_history=self.state_history,
            image_history=self.image_history,
            tactile_history=self.tactile_history,
            use_domain_condition=self.use_domain_condition,
            image_size=self.image_size,
            tactile_image_size=self.tactile_image_size,
            strict_sensors=self.strict_sensors,
        )
