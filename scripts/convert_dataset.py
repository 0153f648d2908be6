#!/usr/bin/env python
"""Convert datasets into FTP-1's zarr contract.

    python scripts/convert_dataset.py lerobot-to-zarr SRC DST --mapping FILE [--image-codec jpegxl|jpeg2k|none]
                                                                [--actions-from-state]

SRC: a LeRobot dataset folder (codebase version v2.1 or v3.0: ``meta/info.json``, ``data/``, ``videos/``). DST: the
zarr store to write (``<domain folder>/<name>.zarr``; it must not exist). FILE: the LeRobot mapping JSON (which
features are the cameras, the state in a robot layout of ``configs/robots/``, the actions, the prompt and the
tactile groups; ``docs/data.md``, "LeRobot datasets"). FTP-1's contract has no action key (actions are future
states): a mapping with an action feature needs ``--actions-from-state`` to convert. Cameras are stored with
FTP-1's JPEG XL by default; ``--image-codec none`` keeps the decoded frames exactly.
"""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="kind", required=True)
    lr = sub.add_parser("lerobot-to-zarr", help="a LeRobot v2.1 / v3.0 dataset into one FTP-1 zarr store")
    lr.add_argument("src", help="LeRobot dataset folder")
    lr.add_argument("dst", help="zarr store to write (must not exist)")
    lr.add_argument("--mapping", required=True, help="LeRobot mapping JSON")
    lr.add_argument("--image-codec", default="jpegxl", choices=("jpegxl", "jpeg2k", "none"))
    lr.add_argument(
        "--actions-from-state",
        action="store_true",
        help="accept that the zarr store's actions are future states (FTP-1's rule) for a mapping with an action feature",
    )
    args = parser.parse_args(argv)

    from ftp1_jax.conversion.lerobot_to_zarr import convert_lerobot_to_zarr

    report = convert_lerobot_to_zarr(
        args.src,
        args.dst,
        args.mapping,
        image_codec=args.image_codec,
        actions_from_state=args.actions_from_state,
        progress=True,
    )
    print(f"wrote {report['episodes']} episodes, {report['frames']} frames to {args.dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
