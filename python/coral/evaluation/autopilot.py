"""Drive the reference autopilot on a batch of environments and aggregate
its episodes: the simulator's sanity check and the README's demo."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from coral._sim import BatchEnv, World, benchmark_traffic, default_config
from coral.evaluation.protocol import eval_config
from coral.evaluation.metrics import summarize
from coral.common.progress import Progress

def __getattr__(name: str) -> Any:
    """``STAGE4_EVAL``: the paper's Stage-4 mission (100-150 m) under its
    evaluation-mode termination (goal, collision, 600-step stuck, 5000-step
    timeout), with the Stage-4 off-route criterion of ``configs/coral.toml``
    (read when first used; see :func:`coral.evaluation.protocol.eval_config`)."""
    if name == "STAGE4_EVAL":
        return eval_config()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


#: The traffic the autopilot is checked in, coral-traffic v1's densities:
#: the fields of the simulator's ``TrafficConfig::benchmark()`` (the table
#: ``crates/coral-sim/tests/autopilot.rs`` checks the autopilot in) that
#: differ from the defaults, read from it so the two cannot drift apart:
#: 10 NPC vehicles per km of driving lane, 20 parked per km of kerb (where the
#: map has kerb lanes: Town05, Town07), a stalled vehicle on the route in 30 %
#: of episodes, 10 pedestrians per km of sidewalk, each crossing mid-block
#: 0.1 times a minute.
_DEFAULT_TRAFFIC: dict[str, Any] = json.loads(default_config())["traffic"]
TRAFFIC_CHECK: dict[str, float] = {
    k: v for k, v in json.loads(benchmark_traffic()).items() if v != _DEFAULT_TRAFFIC[k]
}


def traffic_check_config() -> dict[str, Any]:
    """The Stage-4 evaluation config with :data:`TRAFFIC_CHECK` as its
    ``traffic`` table: ``drive(world, n, config=traffic_check_config())``."""
    return eval_config(extra={"traffic": dict(TRAFFIC_CHECK)})


@dataclass
class Tally:
    """Finished episode summaries, in the order they finished."""

    episodes: list[dict[str, Any]] = field(default_factory=list)

    def add(self, summary: dict[str, Any]) -> None:
        self.episodes.append(summary)

    def table(self) -> dict[str, Any]:
        """The paper's metrics over the episodes (:func:`coral.evaluation.metrics.summarize`)."""
        return summarize(self.episodes)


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
    env = BatchEnv(world, n_envs, json.dumps(config or eval_config()), seed=seed)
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


def demo(preset: str, town_seed: int, episodes: int, n_envs: int, seed: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    world = World.town(preset, town_seed)
    info = world.info()
    print(f"town {info['name']}: {info['lanes']['driving']} driving lanes, {info['junctions']} junctions, "
          f"{info['traffic_lights']} traffic lights, {info['obstacles']} obstacles")
    print(f"reference autopilot, {episodes} Stage-4 episodes (100-150 m), {n_envs} envs")
    tally = drive(world, episodes, n_envs=n_envs, seed=seed, progress=Progress("autopilot", quiet=False))
    table = tally.table()
    for k, v in table.items():
        if k == "ended":
            v = ", ".join(f"{r} {c}" for r, c in v.items() if c) or "none"
        elif v is None:
            v = "- (undefined)"
        print(f"  {k:22s} {v:.2f}" if isinstance(v, float) else f"  {k:22s} {v}")
    print(f"  wall time              {time.perf_counter() - t0:.1f} s")
    return table
