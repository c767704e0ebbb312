"""Benchmark of the SUMO source: one simulated hour of ``grid``, opening, iterating.

Prints: seconds to simulate + convert one hour of the grid network (one split, in shards run in
parallel), samples produced, samples/s; the ``load_dataset`` open time; resident memory while
iterating 100k samples in batches (the dataset is looped when it has fewer).

    .venv/bin/python bench/data_sumo.py [--minutes 60] [--network grid] [--jobs N] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

import trajbackdoor
from trajbackdoor.data.sources import sumo


def rss_mib() -> tuple[float, float]:
    """(resident set, anonymous resident memory) of this process in MiB, from /proc."""
    fields = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "RssAnon"):
            fields[key] = float(value.split()[0]) / 1024
    return fields.get("VmRSS", float("nan")), fields.get("RssAnon", float("nan"))


def _cpu_s() -> float:
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--network", default="grid")
    parser.add_argument("--jobs", type=int, default=None)
    parser.add_argument("--iterate", type=int, default=100_000)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--keep", type=Path, default=None, help="keep the dataset here")
    args = parser.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench-sumo-"))
    out = args.keep or tmp / "ds"
    marks: dict[str, float] = {}

    def progress(step: str, done: float, total: float) -> None:
        if done == total:
            marks[step] = time.perf_counter()

    print(f"cpus: {os.cpu_count()}  load average: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    start = time.perf_counter()
    cpu0 = _cpu_s()
    sumo.simulate_dataset(out, args.network, {"train": args.minutes}, seed=0, progress=progress, jobs=args.jobs)
    total_s = time.perf_counter() - start
    cpu_s = _cpu_s() - cpu0
    ds = trajbackdoor.load_dataset(str(out))
    runs = ds.info["source"]["runs"]
    print(f"network {args.network}: {args.minutes:g} simulated minutes in {len(runs)} run(s) of "
          f"{runs[0]['minutes']:g} min (+{ds.info['source']['warmup_s']:g} s warm-up each), "
          f"physics step {ds.info['source']['step_length_s']} s")  # fmt: skip
    print(f"simulate + convert + write: {total_s:.1f} s   (map ready at {marks.get('map', start) - start:.1f} s, "
          f"last run simulated at {marks.get('simulate', start) - start:.1f} s)")  # fmt: skip
    print(f"CPU time (this process + SUMO subprocesses): {cpu_s:.1f} s (2 idle cores: wall >= {cpu_s / 2:.1f} s)")
    print(f"samples: {len(ds)}   samples/s: {len(ds) / total_s:.0f}   skipped: {ds.info['skipped'] or 'none'}")
    print(f"SUMO teleports: {[r['sumo_statistics'].get('teleports', {}).get('total') for r in runs]}")
    size_mb = sum(f.stat().st_size for f in Path(out).rglob("*") if f.is_file()) / 1e6
    print(f"dataset size: {size_mb:.0f} MB")

    del ds
    start = time.perf_counter()
    ds = trajbackdoor.load_dataset(str(out))
    print(f"load_dataset open: {1000 * (time.perf_counter() - start):.1f} ms")

    rss0, anon0 = rss_mib()
    peak_rss, peak_anon = rss0, anon0
    n = len(ds)
    seen = 0
    checksum = 0.0
    start = time.perf_counter()
    while seen < args.iterate:
        for lo in range(0, n, args.batch):
            batch = ds.take(np.arange(lo, min(lo + args.batch, n)))
            checksum += float(batch["hist_xy"][:, 0, 0, 0].sum())
            seen += len(batch["hist_xy"])
            rss, anon = rss_mib()
            peak_rss, peak_anon = max(peak_rss, rss), max(peak_anon, anon)
            if seen >= args.iterate:
                break
    iterate_s = time.perf_counter() - start
    print(f"iterate {seen} samples (batch {args.batch}): {iterate_s:.1f} s ({seen / iterate_s:.0f} samples/s); "
          f"RSS before {rss0:.0f} MiB, peak {peak_rss:.0f} MiB (anonymous: {anon0:.0f} -> peak {peak_anon:.0f} MiB; "
          f"the rest is the page cache of the memory-mapped arrays)")  # fmt: skip
    if args.keep is None:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
