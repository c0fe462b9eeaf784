"""Mean route speed of the successful episodes in evaluation directories:
route length covered over the episode's time (d0 x completion / (steps x
dt)), per evaluation directory and map.

    .venv/bin/python tools/route_speed.py results/paper/evals/coral-*-fixed
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

#: The simulator's step (s): the vehicle's dt_s of the default config.
DT_S = 0.05


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("evals", nargs="+", help="coral eval output directories")
    args = ap.parse_args()
    print("| evaluation | map | successes | route speed (m/s) |")
    print("|:---|:---|---:|---:|")
    for d in map(Path, args.evals):
        for f in sorted(d.glob("*/results.jsonl")):
            rows = [json.loads(x) for x in f.read_text().splitlines()]
            speeds = [r["d0_m"] * r["route_completion"] / (r["steps"] * DT_S) for r in rows if r["success"]]
            mean = f"{statistics.fmean(speeds):.1f}" if speeds else "–"
            print(f"| {d.name} | {f.parent.name} | {len(speeds)}/{len(rows)} | {mean} |")


if __name__ == "__main__":
    main()
