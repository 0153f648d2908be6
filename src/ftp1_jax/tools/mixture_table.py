"""The pretraining mixture as a table: per source its data, sampling scale and final share.

    python -m ftp1_jax.tools.mixture_table --mixture ftp1_26_sources --root /data/FTP-1-Dataset
        [--skip-missing] [--write configs/data/ftp1_26_sources_pinned.json] [--json]

For a mixture file (``configs/data/<name>.json``, format in ``ftp1_jax.data.mixture``) and the folder that
holds its sources, prints one row per enabled source, grouped as the file groups them: group, source,
embodiment, sensors and types, episodes and steps on disk, the sample scale (``pinned`` when the file sets
it, else ``computed`` by FTP-1's ``mix_datasets.py`` rule), the number of loader entries it expands to
(full copies plus a partial one), its final steps (steps x scale) and its final percentage of all final
steps, as FTP-1's own preview table defines them.

``--write`` saves a copy of the mixture with every ``sample_scale`` and ``final_percentage`` filled in, so
that a run on the same data, or one whose data is not all on disk, reuses the exact mixture.
``--skip-missing`` drops sources whose folder is absent (FTP-1's script counts them as 0 steps and drops
them too); without it an absent folder is an error naming the source and the path.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from collections.abc import Mapping
from typing import Any

from ftp1_jax.data.config import DomainConfig
from ftp1_jax.data.errors import DataError
from ftp1_jax.data.mixture import expand_copies
from ftp1_jax.data.mixture import load_mixture
from ftp1_jax.data.mixture import source_counts
from ftp1_jax.data.mixture import source_scales


def mixture_table(
    mix: Mapping[str, Any], root: str | pathlib.Path, *, skip_missing: bool = False
) -> list[dict[str, Any]]:
    """One row per enabled source present under ``root``: counts, scale, entries, final steps and share (%).

    Scales come from ``ftp1_jax.data.mixture.source_scales``, as the loader's do (pinned where the file sets a
    number, else FTP-1's rule over the sources present); ``final_percentage`` = 100 x steps x scale / sum of those.
    """
    root = pathlib.Path(root)
    sources = [s for s in mix["sources"] if s.get("enabled", True)]
    counts: dict[str, tuple[int, int]] = {}
    for s in sources:
        folder = root / s.get("path", s["name"])
        if not folder.is_dir():
            if skip_missing:
                continue
            raise DataError(
                f"mixture source {s['name']!r}: folder {folder} does not exist "
                "(pass --skip-missing to drop absent sources, as FTP-1's mix_datasets.py does)"
            )
        counts[s["name"]] = source_counts(folder, s.get("format", "zarr"))
    present = [s for s in sources if s["name"] in counts]
    groups = mix.get("groups", {})
    scales = source_scales(present, {name: c[1] for name, c in counts.items()}, groups)
    rows = []
    for s in present:
        episodes, steps = counts[s["name"]]
        pinned = s.get("sample_scale")
        scale = scales[s["name"]]
        entries = expand_copies([DomainConfig(s["name"], str(root), sample_scale=scale)])
        rows.append(
            {
                "group": s.get("group", ""),
                "name": s["name"],
                "embodiment": s.get("embodiment", ""),
                "sensors": list(s.get("sensors", [])),
                "tactile_types": list(s.get("tactile_types", [])),
                "episodes": episodes,
                "steps": steps,
                "sample_scale": scale,
                "scale_from": "pinned" if pinned is not None else "computed",
                "entries": len(entries),
                "final_steps": steps * scale,
            }
        )
    total = sum(r["final_steps"] for r in rows)
    for r in rows:
        r["final_percentage"] = 100.0 * r["final_steps"] / total if total > 0 else 0.0
    order = {g: i for i, g in enumerate(groups)}
    rows.sort(key=lambda r: (order.get(r["group"], len(order)), -r["final_steps"]))
    return rows


def pinned_mixture(mix: Mapping[str, Any], rows: list[dict[str, Any]]) -> dict[str, Any]:
    """A copy of ``mix`` with ``sample_scale`` (6 decimals) and ``final_percentage`` (2) from ``rows``."""
    by_name = {r["name"]: r for r in rows}
    out = json.loads(json.dumps({k: v for k, v in mix.items() if k != "_path"}))
    for s in out["sources"]:
        row = by_name.get(s["name"])
        if row is not None:
            s["sample_scale"] = round(row["sample_scale"], 6)
            s["final_percentage"] = round(row["final_percentage"], 2)
    return out


def format_table(rows: list[dict[str, Any]]) -> str:
    """The rows as an aligned text table with a total line."""
    head = (
        f"{'group':<14} {'source':<30} {'sensors':<28} {'episodes':>9} {'steps':>11} "
        f"{'scale':>7} {'from':<8} {'entries':>7} {'final steps':>12} {'final %':>8}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        sensors = ",".join(f"{n}:{t}" for n, t in zip(r["sensors"], r["tactile_types"], strict=False))
        lines.append(
            f"{r['group']:<14} {r['name']:<30} {sensors[:28]:<28} {r['episodes']:>9} {r['steps']:>11} "
            f"{r['sample_scale']:>7.3f} {r['scale_from']:<8} {r['entries']:>7} "
            f"{r['final_steps']:>12.0f} {r['final_percentage']:>7.2f}%"
        )
    lines.append("-" * len(head))
    lines.append(
        f"{'total':<14} {len(rows):>2} sources{'':<48} "
        f"{sum(r['steps'] for r in rows):>11} {'':<25}{sum(r['final_steps'] for r in rows):>12.0f}"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m ftp1_jax.tools.mixture_table",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--mixture", required=True, help="a name in configs/data/ or a JSON path")
    parser.add_argument("--root", required=True, help="folder holding the sources' folders")
    parser.add_argument("--skip-missing", action="store_true")
    parser.add_argument("--write", type=pathlib.Path, default=None, help="save the pinned mixture here")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON instead")
    args = parser.parse_args(argv)
    mix = load_mixture(args.mixture)
    try:
        rows = mixture_table(mix, args.root, skip_missing=args.skip_missing)
    except DataError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(rows, indent=1) if args.json else format_table(rows))
    if args.write is not None:
        tmp = args.write.with_name(args.write.name + ".tmp")
        tmp.write_text(json.dumps(pinned_mixture(mix, rows), indent=2) + "\n")
        tmp.replace(args.write)
        print(f"wrote {args.write}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
