"""Parity tools: run our implementation on a reference fixture folder and write our arrays.

    python -m ftp1_jax.tools.parity {openpi,ftp1,t3,data,lerobot} --fixture DIR --out PRED.npz

Each kind lives in its own module ``ftp1_jax.tools.parity_<kind>`` exposing
``run(fixture: pathlib.Path, out: pathlib.Path) -> dict[str, np.ndarray]``; it reads only the fixture's
inputs (never its reference outputs) and writes the arrays under the names the fixture README defines.
"""

from __future__ import annotations

import argparse
import importlib
import pathlib
import sys

KINDS = ("openpi", "ftp1", "t3", "data", "lerobot")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ftp1_jax.tools.parity", description=__doc__)
    parser.add_argument("kind", choices=KINDS, help="which fixture format the folder follows")
    parser.add_argument("--fixture", required=True, type=pathlib.Path, help="fixture folder")
    parser.add_argument("--out", required=True, type=pathlib.Path, help="where to write PRED.npz")
    parser.add_argument(
        "--given",
        type=pathlib.Path,
        default=None,
        help="openpi only: npz of the explicit noise/time inputs (see ftp1_jax.tools.parity_openpi.GIVEN_KEYS)",
    )
    parser.add_argument(
        "--strict-sensors",
        action="store_true",
        help="data only: a tactile sensor missing from configs/sensors/, or registered with another type or "
        "per-area shape, is an error (default: the data defines it, with one warning per dataset and sensor)",
    )
    args = parser.parse_args(argv)
    if not args.fixture.is_dir():
        parser.error(f"--fixture {args.fixture}: not a directory")
    if args.strict_sensors and args.kind != "data":
        parser.error("--strict-sensors applies to the data kind only")
    module = importlib.import_module(f"ftp1_jax.tools.parity_{args.kind}")
    kwargs = {"given": args.given} if args.given is not None else {}
    if args.strict_sensors:
        kwargs["strict_sensors"] = True
    arrays = module.run(args.fixture, args.out, **kwargs)
    print(f"wrote {len(arrays)} arrays to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
