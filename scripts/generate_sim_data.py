"""Write FTP-1-contract zarr episodes of the sim benchmark's scripted expert.

    python scripts/generate_sim_data.py --task insert_hole --sensor SimGelSight,SimWristFT --episodes 20 --out data/sim/insert_hole

writes ``<out>/<task>.zarr`` (a domain folder the data pipeline reads like any other). Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True)
    p.add_argument("--sensor", default="SimGelSight,SimWristFT", help="comma-separated sim sensor names")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--out", required=True, help="domain folder; the file is <out>/<task>.zarr")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--image-size", type=int, default=64, help="camera image side (FTP-1 stores 224; the loader resizes)"
    )
    p.add_argument(
        "--tactile-size", type=int, default=32, help="tactile image side (the loader resizes to 224)"
    )
    p.add_argument("--batch-size", type=int, default=8, help="environments simulated in parallel")
    p.add_argument("--image-codec", default="none", choices=["none", "jpegxl", "jpeg2k"])
    p.add_argument(
        "--calibration", default=None, help='JSON, e.g. \'{"SimWristFT": {"noise_std": 0.1, "gain": 1.0}}\''
    )
    p.add_argument("--cache-dir", default=os.environ.get("FTP1_JAX_CACHE_DIR", ".jax_cache"))
    a = p.parse_args(argv)

    import jax

    jax.config.update("jax_compilation_cache_dir", a.cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    from ftp1_jax import sim

    try:
        out = sim.generate(
            a.task,
            a.sensor,
            a.episodes,
            a.out,
            seed=a.seed,
            image_size=a.image_size,
            tactile_size=a.tactile_size,
            batch_size=min(a.batch_size, a.episodes),
            image_codec=a.image_codec,
            calibration=json.loads(a.calibration) if a.calibration else None,
        )
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
