"""Helpers shared by the benchmark scripts: medians, child processes with peak memory."""

from __future__ import annotations

import json
import resource
import statistics
import subprocess
import sys
import time


def median_time(fn, *, repeat: int = 5, warmup: int = 1) -> tuple[float, object]:
    """Median wall-clock seconds of ``fn()`` over ``repeat`` runs (after ``warmup`` runs) and its last result."""
    out = None
    for _ in range(warmup):
        out = fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def interleaved(fns: dict, rounds: int) -> dict:
    """Median seconds of each ``fns[name]()`` over ``rounds`` rounds, the functions taking turns (after one warm-up each)."""
    for f in fns.values():
        f()
    times: dict = {name: [] for name in fns}
    for _ in range(rounds):
        for name, f in fns.items():
            t = time.perf_counter()
            f()
            times[name].append(time.perf_counter() - t)
    return {name: statistics.median(v) for name, v in times.items()}


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far, in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_child(script: str, *args: str) -> dict:
    """Run ``script`` in a fresh interpreter (so its peak memory is its own); it prints one JSON line."""
    proc = subprocess.run([sys.executable, script, *args], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{script} {' '.join(args)} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])
