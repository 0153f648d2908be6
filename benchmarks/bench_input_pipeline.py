"""The training iterator's throughput by number of Grain worker processes (``data.num_workers``).

    python benchmarks/bench_input_pipeline.py [--workers 0,2,4] [--batch 16] [--batches 40] [--rounds 3]
    python benchmarks/bench_input_pipeline.py --config ftp1_toy_sim --domain DIR --stats DIR   # a sim dataset

Without ``--domain`` the data is the toy mixture (``toy_sim``), generated into a temporary folder with its norm
stats, at the config's sample spec. For each worker count the iterator is built, ``--warmup`` batches are drawn
(the workers start, the chunk caches fill), then ``--rounds`` rounds of ``--batches`` batches are timed; the
figure is the median round's samples/s, and ``speedup`` is that over the in-process iterator's (0 workers). The
example building is Python and holds the GIL, so threads do not scale it; processes do, up to the cores left
beside the training process. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import statistics
import tempfile
import time


def _data_config(args: argparse.Namespace, tmp: pathlib.Path):
    from ftp1_jax.data.config import DomainConfig
    from ftp1_jax.data.mixture import resolve_domains
    from ftp1_jax.data.norm_stats import compute_norm_stats
    from ftp1_jax.training.config import get_config

    data = get_config(args.config).data
    if args.domain:
        domain = DomainConfig(name=args.domain_name, path=str(pathlib.Path(args.domain).resolve()))
        return dataclasses.replace(data, mixture="", domains=(domain,), norm_stats_dir=args.stats)
    data = dataclasses.replace(
        data, mixture="toy_sim", domains=(), root=str(tmp / "gen"), norm_stats_dir=str(tmp / "stats")
    )
    resolve_domains(data)  # generates the toy data
    compute_norm_stats(data, data.norm_stats_dir)
    return data


def measure(data, workers: int, args: argparse.Namespace) -> dict:
    """{workers, samples_per_s (median round), rounds}: ``args.batches`` batches a round after the warmup."""
    from ftp1_jax.data.pipeline import make_domain_batch_iterator

    it = make_domain_batch_iterator(
        dataclasses.replace(data, num_workers=workers), batch_size=args.batch, seed=0
    )
    for _ in range(args.warmup):
        next(it)
    rounds = []
    for _ in range(args.rounds):
        t0 = time.perf_counter()
        for _ in range(args.batches):
            next(it)
        rounds.append(args.batches * args.batch / (time.perf_counter() - t0))
    it.close()
    return {"workers": workers, "samples_per_s": round(statistics.median(rounds), 1), "rounds": rounds}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="ftp1_toy", help="training config whose data spec is used")
    p.add_argument("--domain", default="", help="a zarr dataset folder (default: generate the toy mixture)")
    p.add_argument("--domain-name", default="Sim_lift_can", help="its domain name, as in the norm stats")
    p.add_argument("--stats", default="", help="the norm stats folder of --domain")
    p.add_argument(
        "--workers", default="0,2", help="comma-separated worker counts; 0 (in process) is the base"
    )
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--batches", type=int, default=40, help="timed batches a round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--warmup", type=int, default=20)
    args = p.parse_args(argv)
    if args.domain and not args.stats:
        p.error("--domain needs --stats (the folder norm stats were computed into)")
    counts = sorted({0, *(int(w) for w in args.workers.split(","))})
    with tempfile.TemporaryDirectory() as tmp:
        data = _data_config(args, pathlib.Path(tmp))
        rows = [measure(data, w, args) for w in counts]
    base = rows[0]["samples_per_s"]
    for r in rows:
        r["speedup"] = round(r["samples_per_s"] / base, 2)
    out = {
        "config": args.config,
        "data": args.domain or "toy_sim (generated)",
        "batch": args.batch,
        "rows": rows,
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
