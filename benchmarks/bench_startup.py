"""Cold start: ``import lmdp``, the first ``lmdp solve paper`` and the first embedding of FrozenLake.

Every measurement starts a fresh process. "cold" uses an empty numba cache (a fresh install
that skipped the warm-up); "after install" uses the cache that ``python -m lmdp._warmup``
fills (``make run`` and ``make test`` run it after installing). Medians of ``--repeat`` runs.

Run: ``.venv/bin/python benchmarks/bench_startup.py [--repeat 3]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

LMDP = [sys.executable, "-m", "lmdp"]
EMBED = ("import gymnasium as gym, lmdp; "
         "lmdp.embed(lmdp.from_gymnasium(gym.make('FrozenLake-v1'), discount=0.99))")
TARGETS = {"import lmdp": 0.3, "first lmdp solve paper, after install": 1.5,
           "first embed of FrozenLake, after install": 3.0}


def timed(cmd: list[str], env: dict) -> float:
    t = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stderr}")
    return time.perf_counter() - t


def median(cmd: list[str], env: dict, repeat: int) -> float:
    return statistics.median(timed(cmd, env) for _ in range(repeat))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as cold, tempfile.TemporaryDirectory() as cache:
        env_cold = dict(os.environ, NUMBA_CACHE_DIR=cold)
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        rows.append(("import lmdp", median([sys.executable, "-c", "import lmdp"], env, args.repeat)))
        rows.append(("python -c 'import numpy, scipy.sparse' (floor)",
                     median([sys.executable, "-c", "import numpy, scipy.sparse"], env, args.repeat)))
        rows.append(("first lmdp solve paper, cold cache", timed(LMDP + ["solve", "paper"], env_cold)))
        rows.append(("first embed of FrozenLake, cold cache", timed([sys.executable, "-c", EMBED], env_cold)))
        rows.append(("python -m lmdp._warmup (the install step)", timed([sys.executable, "-m", "lmdp._warmup"], env)))
        rows.append(("first lmdp solve paper, after install", median(LMDP + ["solve", "paper"], env, args.repeat)))
        rows.append(("first embed of FrozenLake, after install", median([sys.executable, "-c", EMBED], env,
                                                                        args.repeat)))
    print(f"{'what':50s} {'seconds':>8s} {'target':>8s}")
    for what, sec in rows:
        target = TARGETS.get(what)
        mark = "" if target is None else ("  met" if sec <= target else "  MISSED")
        print(f"{what:50s} {sec:8.3f} {'' if target is None else f'{target:8.2f}'}{mark}")


if __name__ == "__main__":
    main()
