"""Drive the reference autopilot on a batch of environments and aggregate
its episodes: the simulator's sanity check and the README's demo."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from coral._sim import BatchEnv, World

#: The paper's Stage-4 mission (100-150 m) under its evaluation-mode
#: termination (goal, collision, 600-step stuck, 5000-step timeout).
STAGE4_EVAL = {
    "mode": "eval",
    "stage": {
        "d_min_m": 100.0,
        "d_max_m": 150.0,
        "tolerances": {
            "sidewalk_steps": None,
            "off_road_steps": None,
            "off_route_steps": None,
            "opposite_lane_steps": None,
            "stuck_steps": None,
        },
        "off_route": {
            "margin_m": 1.0,
            "curvature_margin_m": 1.0,
            "junction_margin_m": 1.0,
            "patience_steps": 10,
            "immediate_lane_widths": 1.5,
        },
    },
}


@dataclass
class Tally:
    """Running totals over finished episodes."""

    episodes: list[dict[str, Any]] = field(default_factory=list)

    def add(self, summary: dict[str, Any]) -> None:
        self.episodes.append(summary)

    def table(self) -> dict[str, float]:
        n = len(self.episodes)
        steps = sum(e["steps"] for e in self.episodes)
        if n == 0:
            return {"episodes": 0}
        reasons: dict[str, int] = {}
        for e in self.episodes:
            reasons[e["reason"]] = reasons.get(e["reason"], 0) + 1
        return {
            "episodes": n,
            "success_pct": 100.0 * sum(e["success"] for e in self.episodes) / n,
            "collision_pct": 100.0 * sum(e["collision"] for e in self.episodes) / n,
            "off_route_pct": 100.0 * sum(e["off_route_steps"] for e in self.episodes) / max(steps, 1),
            "mean_lateral_m": sum(e["mean_lateral_m"] * e["steps"] for e in self.episodes) / max(steps, 1),
            "lane_invasion_pct": 100.0 * sum(e["lane_invasions"] for e in self.episodes) / max(steps, 1),
            "red_encounters": sum(e["red_encounters"] for e in self.episodes),
            "red_violations": sum(e["red_violations"] for e in self.episodes),
            "route_completion_pct": 100.0 * sum(e["route_completion"] for e in self.episodes) / n,
            **{f"ended_{k}": v for k, v in sorted(reasons.items())},
        }


def drive(
    world: World,
    episodes: int,
    n_envs: int = 16,
    seed: int = 0,
    config: dict[str, Any] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Tally:
    """Runs the autopilot until `episodes` episodes have finished.

    Episodes are the first `episodes` to finish, in env order within a step,
    so the result is deterministic for a given seed and env count.
    """
    env = BatchEnv(world, n_envs, json.dumps(config or STAGE4_EVAL), seed=seed)
    tally = Tally()
    while len(tally.episodes) < episodes:
        env.step(env.autopilot_actions())
        if env.done().any():
            for s in env.summaries():
                if s is not None and len(tally.episodes) < episodes:
                    tally.add(s)
            if progress:
                progress(len(tally.episodes), episodes)
    return tally


class Progress:
    """Progress on stderr: a live counter on a terminal, every 10 % otherwise."""

    def __init__(self, label: str = "episodes") -> None:
        self.label = label
        self.decile = -1

    def __call__(self, done: int, total: int) -> None:
        if sys.stderr.isatty():
            sys.stderr.write(f"\r  {self.label} {done}/{total}" + ("\n" if done >= total else ""))
        elif done * 10 // max(total, 1) > self.decile:
            self.decile = done * 10 // max(total, 1)
            sys.stderr.write(f"  {self.label} {done}/{total}\n")
        sys.stderr.flush()


def demo(preset: str, town_seed: int, episodes: int, n_envs: int, seed: int) -> dict[str, float]:
    t0 = time.perf_counter()
    world = World.town(preset, town_seed)
    info = world.info()
    print(f"town {info['name']}: {info['lanes']['driving']} driving lanes, {info['junctions']} junctions, "
          f"{info['traffic_lights']} traffic lights, {info['obstacles']} obstacles")
    print(f"reference autopilot, {episodes} Stage-4 episodes (100-150 m), {n_envs} envs")
    tally = drive(world, episodes, n_envs=n_envs, seed=seed, progress=Progress())
    table = tally.table()
    for k, v in table.items():
        print(f"  {k:22s} {v:.2f}" if isinstance(v, float) else f"  {k:22s} {v}")
    print(f"  wall time              {time.perf_counter() - t0:.1f} s")
    return table
