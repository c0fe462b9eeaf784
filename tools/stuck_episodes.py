"""Where and why a policy's evaluation episodes end *stuck*: replays the
stuck episodes of a ``coral eval`` directory with the model and reports,
for each, where the car came to rest for good (the last time its speed fell
below 0.3 m/s): the light ahead and the distance to its stop line, whether
it stands in a junction, its lateral offset and heading error, the route
left, the nearest LiDAR return, and the mean throttle and brake while it
stood; and how it came there: its lateral offset when 10 m of route were
left and its mean steering command from then on (a car that drove the last
stretch in the neighbouring lane is about a lane width off at 10 m; one
that swerved at the end is near 0 there).

    .venv/bin/python tools/stuck_episodes.py --model RUN --eval EVAL_DIR [--map-label Town05] [--n 20]

EVAL_DIR is what ``coral eval --out`` wrote (``<map>/results.jsonl`` and
``<map>/episodes.jsonl``); the map is the one recorded in its eval.json.
"""

from __future__ import annotations

import argparse
import statistics
from collections import Counter

import numpy as np

import eval_replay
from coral.sim.layout import ObservationLayout
from coral.sim.quantities import QUANTITY

REST_MPS = 0.3
END_M = 10.0
LIGHTS = {0: "none", 1: "green", 2: "yellow", 3: "red"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    eval_replay.add_arguments(ap)
    ap.add_argument("--n", type=int, default=20, help="stuck episodes to replay at most (default 20)")
    args = ap.parse_args()

    replay = eval_replay.EvalReplay.from_args(args)
    rows = replay.rows
    stuck = [r for r in rows if r["reason"] == "stuck"][: args.n]
    if not stuck:
        print(f"{replay.where}: no stuck episodes in {len(rows)}")
        return
    policy, env, cfg = replay.env(stuck)
    n = len(stuck)
    lidar = ObservationLayout.for_env({**policy.env_config, "lidar": {"n_bins": policy.lidar_bins or 0}}).streams.get("lidar")
    names = ("speed", "light_state", "stop_line_distance", "in_junction", "lateral_deviation", "heading_error",
             "route_remaining", "in_stop_zone")
    col = {k: QUANTITY[k] for k in names}
    live = np.ones(n, dtype=bool)
    rest: list[dict[str, float] | None] = [None] * n
    acts: list[list[tuple[float, float]]] = [[] for _ in range(n)]
    #: Lateral offset when the route left first fell below END_M, and the
    #: steering commands from then on until the car came to rest.
    lat_end: list[float | None] = [None] * n
    steer_end: list[list[float]] = [[] for _ in range(n)]
    for _ in range(int(cfg.get("max_steps", 5000)) + 1):
        obs = policy.observer(env) if policy.observer is not None else env.obs()
        act = np.ascontiguousarray(policy(obs), dtype=np.float32)
        env.step(act)
        q = env.quantities()
        o = env.obs()
        for i in map(int, np.flatnonzero(live)):
            v = float(q[i, col["speed"]])
            if float(q[i, col["route_remaining"]]) < END_M:
                if lat_end[i] is None:
                    lat_end[i] = float(q[i, col["lateral_deviation"]])
                if rest[i] is None:
                    steer_end[i].append(float(np.clip(act[i, 0], -1, 1)))
            if v >= REST_MPS:
                rest[i] = None
                acts[i] = []
            elif rest[i] is None:
                at = {k: float(q[i, c]) for k, c in col.items()}
                if lidar is not None and lidar.stop > lidar.start:
                    at["lidar_min"] = float(o[i, lidar].min())
                rest[i] = at
            if rest[i] is not None:
                acts[i].append((float(np.clip(act[i, 1], 0, 1)), float(np.clip(act[i, 2], 0, 1))))
        live &= env.done() == 0
        if not live.any():
            break
    print(f"{n} stuck episodes of {len(rows)} ({replay.where}), where the car came to rest for good:\n")
    print("| episode | light | stop line (m) | junction | e_lat (m) | heading (rad) | route left (m) | LiDAR min | "
          f"throttle | brake | e_lat {END_M:.0f} m before the end (m) | mean steer from there |")
    print("|---:|:---|---:|:---|---:|---:|---:|---:|---:|---:|---:|---:|")
    kinds: Counter[str] = Counter()
    for r, s, a, le, se in zip(stuck, rest, acts, lat_end, steer_end):
        if s is None:
            print(f"| {r['index']} | (did not come to rest in the replay) |||||||||||")
            continue
        light = LIGHTS.get(int(s["light_state"]), "?")
        if light in ("red", "yellow") and 0 <= s["stop_line_distance"] < 25:
            kind = "at a red/yellow light"
        elif s["route_remaining"] > 0.95 * float(r["d0_m"]):
            kind = "at the start (never drove off)"
        elif s["route_remaining"] < 5.0:
            kind = "beside the goal (within 5 m of the route's end, not within the goal radius)"
        else:
            kind = "in a junction" if s["in_junction"] > 0.5 else "on a road"
        kinds[kind] += 1
        thr = statistics.fmean(x for x, _ in a) if a else float("nan")
        brk = statistics.fmean(y for _, y in a) if a else float("nan")
        print(f"| {r['index']} | {light} | {s['stop_line_distance']:.1f} | {'yes' if s['in_junction'] > 0.5 else 'no'} "
              f"| {s['lateral_deviation']:.2f} | {s['heading_error']:.2f} | {s['route_remaining']:.0f} | "
              f"{s.get('lidar_min', float('nan')):.3f} | {thr:.2f} | {brk:.2f} | "
              f"{'-' if le is None else f'{le:.2f}'} | {statistics.fmean(se) if se else float('nan'):.2f} |")
    print("\n" + "; ".join(f"{k}: {v}" for k, v in kinds.most_common()))


if __name__ == "__main__":
    main()
