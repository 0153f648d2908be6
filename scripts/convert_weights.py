#!/usr/bin/env python
"""Convert foreign checkpoints into ftp1_jax Orbax checkpoints (pure pytree conversion, no torch needed).

    python scripts/convert_weights.py openpi SRC DST [--config pi05_base | --fixture-config CONFIG.json]
    python scripts/convert_weights.py openpi SRC DST --target ftp1_released|ftp1_paper   # pi0.5 init of FTP-1
    python scripts/convert_weights.py ftp1   SRC DST [--sizes tiny_overrides.json]
    python scripts/convert_weights.py t3     SRC DST

SRC: openpi: a checkpoint folder holding ``params/`` (released or training style); ftp1: a released FTP-1 step
folder (model.safetensors, hpt_tokenizer/, model_config.json, ...); t3: a folder with ``encoders/*.pth`` and
``trunk.pth``. DST gets ``params/`` (and, where the source has them, norm stats and the model config as assets).
Prints what was loaded, skipped and freshly initialised.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys


def _openpi(args: argparse.Namespace) -> int:
    from ftp1_jax.conversion import openpi as conv
    from ftp1_jax.models.config import get_model_config

    if args.target:
        from ftp1_jax.conversion import ftp1_init

        report = ftp1_init.convert_openpi_to_ftp1(
            args.src, args.dst, get_model_config(args.target), seed=args.seed
        )
    else:
        if args.fixture_config:
            from ftp1_jax.tools.parity_openpi import model_config_from_fixture

            cfg = model_config_from_fixture(json.loads(pathlib.Path(args.fixture_config).read_text()))
        else:
            cfg = get_model_config(args.config)
        report = conv.convert_openpi_checkpoint(args.src, args.dst, cfg)
    print(report.summary())
    print(f"wrote {pathlib.Path(args.dst) / 'params'}")
    return 0


def _ftp1(args: argparse.Namespace) -> int:
    from ftp1_jax.conversion import ftp1 as conv

    report = conv.convert_ftp1_checkpoint(args.src, args.dst, sizes=args.sizes)
    print(report.summary())
    print(f"wrote {pathlib.Path(args.dst) / 'params'}")
    return 0


def _t3(args: argparse.Namespace) -> int:
    from ftp1_jax.conversion import t3

    report = t3.main_convert(pathlib.Path(args.src), pathlib.Path(args.dst))
    print(report.summary() if hasattr(report, "summary") else report)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="kind", required=True)
    p = sub.add_parser("openpi", help="openpi pi0 / pi0.5 params/ checkpoint")
    p.add_argument("src", type=pathlib.Path)
    p.add_argument("dst", type=pathlib.Path)
    p.add_argument(
        "--config", default="pi05_base", help="model preset in configs/models/ (default pi05_base)"
    )
    p.add_argument("--fixture-config", help="an openpi fixture's config.json describing the geometry")
    p.add_argument(
        "--target", help="an FTP-1 preset (ftp1_released, ftp1_paper): pi0.5 initialisation of FTP-1"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the fresh initialisation (with --target)")
    p.set_defaults(fn=_openpi)
    p = sub.add_parser("ftp1", help="FTP-1's released PyTorch checkpoint (safetensors)")
    p.add_argument("src", type=pathlib.Path)
    p.add_argument("dst", type=pathlib.Path)
    p.add_argument(
        "--sizes", type=pathlib.Path, help="a sizes file for variant names (e.g. tiny_overrides.json)"
    )
    p.set_defaults(fn=_ftp1)
    p = sub.add_parser("t3", help="T3 encoders/<sensor>.pth and trunk.pth")
    p.add_argument("src", type=pathlib.Path)
    p.add_argument("dst", type=pathlib.Path)
    p.set_defaults(fn=_t3)
    args = parser.parse_args(argv)
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
