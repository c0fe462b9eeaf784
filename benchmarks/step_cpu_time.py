"""CPU time of one BatchEnv.step, for comparing builds on a machine whose
cores other jobs share (wall time then measures the neighbours as much as
the code): N envs on a built-in town, one thread, constant actions, best of
5 x 500 steps of process CPU time.

    .venv/bin/python benchmarks/step_cpu_time.py [--town grid] [--n 64]

Run it alternately with two builds (two virtual environments) and compare.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import coral
from coral import BatchEnv, World


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--town", default="grid")
    ap.add_argument("--n", type=int, default=64)
    args = ap.parse_args()
    env = BatchEnv(World.town(args.town, 0), args.n, json.dumps(json.loads(coral.default_config())), seed=0,
                   threads=1)
    a = np.tile(np.array([0.05, 0.5, 0.0], dtype=np.float32), (args.n, 1))
    for _ in range(200):
        env.step(a)
    best = float("inf")
    for _ in range(5):
        t = time.process_time()
        for _ in range(500):
            env.step(a)
        best = min(best, (time.process_time() - t) / 500)
    print(f"{coral.__file__}: {best * 1e6:.1f} µs of CPU per batch step ({args.town}, N = {args.n}, one thread)")


if __name__ == "__main__":
    main()
