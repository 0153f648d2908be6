"""Compute per-domain normalisation statistics for a data config, in FTP-1's JSON format.

    python scripts/compute_norm_stats.py --config NAME [--out DIR]          # a training config's [data]
    python scripts/compute_norm_stats.py --data-config data.json|data.toml [--out DIR]

Writes ``<out>/<norm_domain>/independent_norm_stats_all_t0_<zscore|quantile>.json`` and
``<out>/share_norm_stats_all_t0_<type>.json``; ``--out`` defaults to the data config's ``norm_stats_dir``.
Streams over the frames (memory stays flat); ``--norm-type quantile`` overrides the config's norm type.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import pathlib
import sys


def _data_config_from_training(name: str):
    if importlib.util.find_spec("ftp1_jax.training.config") is None:
        raise SystemExit("--config needs ftp1_jax.training.config; use --data-config PATH instead")
    from ftp1_jax.training.config import get_config

    return get_config(name).data


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", help="training config name (its [data] table is used)")
    src.add_argument("--data-config", type=pathlib.Path, help="JSON or TOML file holding a DataConfig dict")
    parser.add_argument(
        "--out", type=pathlib.Path, default=None, help="output folder (default: norm_stats_dir)"
    )
    parser.add_argument("--norm-type", choices=("zscore", "quantile"), default=None)
    parser.add_argument("--sample-ratio", type=float, default=1.0, help="use every round(1/r)-th frame")
    parser.add_argument("--reservoir", type=int, default=100_000, help="rows kept per key in quantile mode")
    args = parser.parse_args(argv)

    from ftp1_jax.data.config import DataConfig
    from ftp1_jax.data.norm_stats import compute_norm_stats

    cfg = _data_config_from_training(args.config) if args.config else DataConfig.load(args.data_config)
    if args.norm_type:
        cfg = dataclasses.replace(cfg, norm_type=args.norm_type)
    out = args.out or (pathlib.Path(cfg.norm_stats_dir) if cfg.norm_stats_dir else None)
    if out is None:
        parser.error("no --out and the data config has no norm_stats_dir")
    written = compute_norm_stats(
        cfg, out, sample_ratio=args.sample_ratio, reservoir=args.reservoir, progress=True
    )
    for dom, path in written.items():
        print(f"{dom}: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
