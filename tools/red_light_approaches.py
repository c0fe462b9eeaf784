"""How a policy approaches red lights: every entry into a red light's stop
zone (the 20 m before its stop line, `in_stop_zone`), with the speed and
distance at entry, the lowest speed inside the zone, the mean throttle and
brake there, and whether the car crossed the line on red.

Plays the first N episodes of a list once each, one env per episode, in
evaluation mode (as `coral eval` does), and follows each env until its
episode ends. The README's "Red lights" figures come from it:

    .venv/bin/python tools/red_light_approaches.py --model RUN \
        --map ../shared/maps/carla/Town05.xodr \
        --episodes runs/eval-coral-Town05/Town05/episodes.jsonl --n 32
"""

from __future__ import annotations

import argparse
import json
import statistics
from dataclasses import dataclass, field

import numpy as np

from coral import BatchEnv
from coral.sim.quantities import QUANTITY
from coral.evaluation.protocol import eval_config, load_episode_list
from coral.sim.maps import load_world
from coral.systems.models import load_policy


@dataclass
class Entry:
    """One entry into a red light's stop zone, until the car leaves it."""

    speed: float
    distance: float
    lowest: float
    throttle: list[float] = field(default_factory=list)
    brake: list[float] = field(default_factory=list)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="run directory (its final/) or a directory holding model.zip")
    ap.add_argument("--map", required=True, help="map of the episodes (built-in town or .xodr)")
    ap.add_argument("--episodes", required=True, help="episode list (JSON Lines), e.g. from coral eval")
    ap.add_argument("--n", type=int, default=32, help="episodes to play from the start of the list (default 32)")
    ap.add_argument("--max-steps", type=int, default=5000, help="steps to play at most (default 5000)")
    args = ap.parse_args()

    policy = load_policy(args.model)
    world = load_world(args.map)
    eps = load_episode_list(args.episodes)[: args.n]
    n = len(eps)
    cfg = eval_config(None, getattr(policy, "env_config", {}))
    env = BatchEnv(world, n, json.dumps(cfg), seed=0, threads=1, episodes=eps)
    observer = getattr(policy, "observer", None)
    col = {k: QUANTITY[k] for k in ("in_stop_zone", "speed", "stop_line_distance", "red_violation")}
    live = np.ones(n, dtype=bool)
    inside = np.zeros(n, dtype=bool)
    entry: dict[int, Entry] = {}
    rows: list[tuple[int, Entry, bool]] = []
    for _ in range(args.max_steps):
        obs = observer(env, rows=list(range(n))) if observer is not None else env.obs()
        act = np.ascontiguousarray(np.asarray(policy(obs), dtype=np.float32))
        env.step(act)
        q = env.quantities()
        for i in map(int, np.flatnonzero(live)):
            zone = q[i, col["in_stop_zone"]] > 0.5
            v = float(q[i, col["speed"]])
            if zone and not inside[i]:
                entry[i] = Entry(v, float(q[i, col["stop_line_distance"]]), v)
            if zone:
                e = entry[i]
                e.lowest = min(e.lowest, v)
                # The simulator clamps actions to the box: report what it applied.
                e.throttle.append(float(np.clip(act[i, 1], 0, 1)))
                e.brake.append(float(np.clip(act[i, 2], 0, 1)))
            if inside[i] and not zone:
                e = entry.pop(i)
                rows.append((i, e, bool(q[i, col["red_violation"]] > 0.5)))
            inside[i] = zone
        live &= env.done() == 0
        if not live.any():
            break
    print("| env | entry speed (m/s) | entry distance (m) | lowest speed (m/s) | throttle | brake | steps | crossed on red |")
    print("|---:|---:|---:|---:|---:|---:|---:|:---|")
    for i, e, ran in rows:
        print(f"| {i} | {e.speed:.1f} | {e.distance:.1f} | {e.lowest:.1f} | {statistics.fmean(e.throttle):.2f} | "
              f"{statistics.fmean(e.brake):.2f} | {len(e.throttle)} | {'yes' if ran else 'no'} |")
    moving = [(e, ran) for _, e, ran in rows if e.speed > 1.0]
    if moving:
        sp = [e.speed for e, _ in moving]
        print(f"\n{len(rows)} zone entries in {n} episodes; {len(moving)} while moving (> 1 m/s): entry speed "
              f"median {statistics.median(sp):.1f} m/s (range {min(sp):.1f}-{max(sp):.1f}), "
              f"{sum(ran for _, ran in moving)} of them crossed the line on red")
    else:
        print(f"\n{len(rows)} zone entries in {n} episodes, none while moving")


if __name__ == "__main__":
    main()
