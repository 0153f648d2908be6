"""Data mixtures as data: ``configs/data/<name>.json`` -> domain entries with sampling scales.

Mixture file::

    {"description": "...",
     "groups": {"Human": {"share": 0.2, "alpha": 0.4}, ...},          # optional: FTP-1's mixing rule
     "sources": [{"name": "FreeTacMan", "path": "FreeTacMan",          # path relative to DataConfig.root
                  "group": "GripperAndUMI", "embodiment": "...", "sensors": ["..."], "tactile_types": ["..."],
                  "sample_scale": 1.7 | null, "final_percentage": 3.1 | null,
                  "use_trajectory_ratio": 1.0, "norm_stats_domain_name": "...", "enabled": true,
                  "generate": {...}},                                  # optional: synthetic data spec
                 ...]}

A null ``sample_scale`` is computed with FTP-1's ``mix_datasets.py`` rule from the sources' step counts: the
target total is the sum of all steps; group g gets ``share_g / sum(shares)`` of it; inside a group source d
gets a fraction ``steps_d**alpha_g / sum(steps**alpha_g)``; scale = target steps / steps. ``expand_copies``
turns scales into FTP-1 entries: ``floor(scale)`` full copies plus one partial copy (ratio = remainder,
4 decimals; > 0.99 becomes a full copy, < 0.01 is dropped), all sharing the source's norm domain.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any

from ftp1_jax.data.config import DataConfig
from ftp1_jax.data.config import DomainConfig
from ftp1_jax.data.zarr_io import ZarrEpisodeReader
from ftp1_jax.shared.configs import config_dir

SOURCE_FIELDS = {
    "name",
    "path",
    "group",
    "embodiment",
    "sensors",
    "tactile_types",
    "sample_scale",
    "final_percentage",
    "use_trajectory_ratio",
    "norm_stats_domain_name",
    "enabled",
    "generate",
    "notes",
    "format",
    "mapping",
}


def load_mixture(name_or_path: str) -> dict[str, Any]:
    """Parse and check a mixture file (a name under ``configs/data/`` or a path)."""
    p = pathlib.Path(name_or_path)
    if not p.suffix:
        p = config_dir("data") / f"{name_or_path}.json"
    if not p.is_file():
        raise FileNotFoundError(f"mixture {name_or_path!r}: no file {p}")
    payload = json.loads(p.read_text())
    if "sources" not in payload or not isinstance(payload["sources"], list):
        raise ValueError(f"mixture {p}: needs a 'sources' list")
    groups = payload.get("groups", {})
    for i, s in enumerate(payload["sources"]):
        unknown = set(s) - SOURCE_FIELDS
        if unknown:
            raise ValueError(f"mixture {p}: sources[{i}] has unknown fields {sorted(unknown)}")
        if "name" not in s:
            raise ValueError(f"mixture {p}: sources[{i}] has no name")
        if s.get("sample_scale") is None and s.get("group") not in groups:
            raise ValueError(
                f"mixture {p}: source {s['name']!r} has no sample_scale and its group {s.get('group')!r} is not "
                f"in 'groups' {sorted(groups)}"
            )
    payload["_path"] = str(p)
    return payload


def ftp1_mix_scales(
    steps: Mapping[str, int], group_of: Mapping[str, str], groups: Mapping[str, Mapping]
) -> dict[str, float]:
    """FTP-1's ``mix_datasets.py`` scales: {source: target steps / steps} (rule in the module docstring)."""
    total = sum(steps.values())
    share_sum = sum(float(g["share"]) for g in groups.values())
    out: dict[str, float] = {}
    for gname, g in groups.items():
        members = [d for d in steps if group_of[d] == gname and steps[d] > 0]
        alpha = float(g["alpha"])
        weights = {d: (1.0 if alpha == 0 else float(steps[d]) ** alpha) for d in members}
        denom = sum(weights.values())
        for d in members:
            target = total * float(g["share"]) / share_sum * weights[d] / denom
            out[d] = target / steps[d]
    return out


def source_counts(folder: str | pathlib.Path, fmt: str = "zarr") -> tuple[int, int]:
    """(episodes, frames) over every ``*.zarr`` in a domain folder, or of a LeRobot dataset (metadata only)."""
    from ftp1_jax.data.source import list_zarr_files

    if fmt == "lerobot":
        from ftp1_jax.data.lerobot_format import LeRobotDataset

        ds = LeRobotDataset(folder)
        return ds.num_episodes, ds.num_frames

    readers = [ZarrEpisodeReader(f) for f in list_zarr_files(folder)]
    return sum(r.num_episodes for r in readers), sum(r.num_frames for r in readers)


def count_steps(folder: str | pathlib.Path, fmt: str = "zarr") -> int:
    """Total frames of every ``*.zarr`` in a domain folder, or of a LeRobot dataset (metadata only)."""
    return source_counts(folder, fmt)[1]


def source_scales(
    sources: Sequence[Mapping[str, Any]], steps: Mapping[str, int], groups: Mapping[str, Mapping]
) -> dict[str, float]:
    """{source: sample scale}: the number a source pins, else FTP-1's rule over the grouped sources in ``steps``
    (a source with neither gets 0)."""
    grouped = {
        s["name"]: steps[s["name"]] for s in sources if s.get("group") in groups and s["name"] in steps
    }
    group_of = {s["name"]: s["group"] for s in sources if s["name"] in grouped}
    computed = ftp1_mix_scales(grouped, group_of, groups) if grouped else {}
    return {
        s["name"]: float(s["sample_scale"])
        if s.get("sample_scale") is not None
        else computed.get(s["name"], 0.0)
        for s in sources
    }


def mixture_domains(mix: Mapping[str, Any], root: str | pathlib.Path) -> list[DomainConfig]:
    """Enabled sources as domains (paths under ``root``), with scales filled in."""
    root = pathlib.Path(root)
    sources = [s for s in mix["sources"] if s.get("enabled", True)]
    groups = mix.get("groups", {})
    steps: dict[str, int] = {}
    if any(s.get("sample_scale") is None for s in sources):  # step counts are only needed to compute scales
        steps = {
            s["name"]: count_steps(root / s.get("path", s["name"]), s.get("format", "zarr"))
            for s in sources
            if s.get("group") in groups
        }
    scales = source_scales(sources, steps, groups)
    return [
        DomainConfig(
            name=s["name"],
            path=str(root / s.get("path", s["name"])),
            use_trajectory_ratio=float(s.get("use_trajectory_ratio", 1.0)),
            norm_stats_domain_name=s.get("norm_stats_domain_name", "") or s["name"],
            sample_scale=scales[s["name"]],
            embodiment=s.get("embodiment", ""),
            format=s.get("format", "zarr"),
            mapping=s.get("mapping", ""),
        )
        for s in sources
    ]


def expand_copies(domains: Sequence[DomainConfig]) -> list[DomainConfig]:
    """FTP-1 entries from scaled domains (scale 1 keeps the domain as it is)."""
    out: list[DomainConfig] = []
    for d in domains:
        if d.sample_scale == 1.0:
            out.append(d)
            continue
        full = int(d.sample_scale)
        rem = d.sample_scale - full
        if rem > 0.99:
            full, rem = full + 1, 0.0
        for i in range(full):
            out.append(_copy(d, f"{d.name}_copy{i}", d.use_trajectory_ratio))
        if rem >= 0.01:
            name = f"{d.name}_copy{full}_partial" if full else f"{d.name}_partial"
            out.append(_copy(d, name, round(rem, 4) * d.use_trajectory_ratio))
    return out


def _copy(d: DomainConfig, name: str, ratio: float) -> DomainConfig:
    return dataclasses.replace(
        d, name=name, use_trajectory_ratio=ratio, norm_stats_domain_name=d.norm_domain, sample_scale=1.0
    )


def resolve_domains(cfg: DataConfig, *, expand: bool = True) -> list[DomainConfig]:
    """The domain entries of a data config, in order (copies expanded unless ``expand=False``)."""
    if cfg.domains:
        root = pathlib.Path(cfg.root) if cfg.root else None
        doms = [
            d
            if (root is None or pathlib.Path(d.path).is_absolute())
            else DomainConfig(**{**d.__dict__, "path": str(root / d.path)})
            for d in cfg.domains
            if d.enabled
        ]
    elif cfg.dataset_config:
        doms = read_ftp1_dataset_config(cfg.dataset_config)
    elif cfg.mixture:
        mix = load_mixture(cfg.mixture)
        root = cfg.root
        if not root or not pathlib.Path(root).exists():
            if any("generate" in s for s in mix["sources"]):
                from ftp1_jax.data.generate import materialize_mixture

                root = str(materialize_mixture(mix, root or None))
            elif not root:
                raise ValueError(
                    f"DataConfig.root is empty and mixture {cfg.mixture!r} has no generate specs"
                )
        doms = mixture_domains(mix, root)
    else:
        raise ValueError("DataConfig names no domains: set mixture, dataset_config or domains")
    return expand_copies(doms) if expand else doms


def read_ftp1_dataset_config(path: str | pathlib.Path) -> list[DomainConfig]:
    """Enabled entries of an FTP-1 dataset-config JSON, in file order (paths made absolute)."""
    path = pathlib.Path(path)
    payload = json.loads(path.read_text())
    if "datasets" not in payload:
        raise ValueError(f"{path}: an FTP-1 dataset config needs a 'datasets' list")
    default_ratio = float(payload.get("default_use_trajectory_ratio", 1.0))
    out = []
    for i, e in enumerate(payload["datasets"]):
        if not e.get("enabled", True):
            continue
        if "path" not in e:
            raise ValueError(f"{path}: datasets[{i}] has no 'path'")
        p = pathlib.Path(e["path"])
        p = p if p.is_absolute() else (path.parent / p)
        name = e.get("name") or p.name
        out.append(
            DomainConfig(
                name=name,
                path=str(p),
                use_trajectory_ratio=float(e.get("use_trajectory_ratio", default_ratio)),
                norm_stats_domain_name=e.get("norm_stats_domain_name") or name,
            )
        )
    return out
