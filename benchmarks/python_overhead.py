"""How much the Python VecEnv adds over the raw Rust batch step.

Times `BatchEnv.step` (the compiled module alone) and `CoralVecEnv.step`
(the stable-baselines3 VecEnv: action checks, reward callable, observation
copy, infos) on the default town with the autopilot driving; the autopilot's
actions are computed outside the timed region. The last column is the time
`CoralVecEnv.step` spends outside its Rust call, measured in the same loop.
Each is measured with rayon's pool (threads 0) and with one stepping thread
(threads 1, what `coral train` uses): the pool's idle workers fall asleep
between calls that Python work separates, which the back-to-back raw step
does not see (the second table).

Run: .venv/bin/python benchmarks/python_overhead.py
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from coral import DEFAULT_PRESET, BatchEnv, World
from coral.sim.quantities import QUANTITY
from coral.envs.vec_env import CoralVecEnv


def progress_reward(q: np.ndarray, done: np.ndarray, reasons: np.ndarray) -> np.ndarray:
    return q[:, QUANTITY["progress"]]


progress_reward.reset = lambda n: None  # type: ignore[attr-defined]


def time_raw(world: World, n: int, steps: int, threads: int) -> float:
    env = BatchEnv(world, n, seed=1, threads=threads)
    total = 0.0
    for _ in range(steps):
        a = env.autopilot_actions().copy()
        t = time.perf_counter()
        env.step(a)
        total += time.perf_counter() - t
    return total / steps


class _TimedSim:
    """Delegates to the BatchEnv and accumulates the time of its step."""

    def __init__(self, sim: BatchEnv) -> None:
        self.sim = sim
        self.step_s = 0.0

    def step(self, actions: np.ndarray) -> int:
        t = time.perf_counter()
        ended = self.sim.step(actions)
        self.step_s += time.perf_counter() - t
        return ended

    def __getattr__(self, name: str) -> object:
        return getattr(self.sim, name)


def time_vec(world: World, n: int, steps: int, threads: int) -> tuple[float, float]:
    """(mean CoralVecEnv.step time, mean time of that spent outside Rust)."""
    env = CoralVecEnv(n, reward_fn=progress_reward, world=world, seed=1, threads=threads)  # type: ignore[arg-type]
    env.reset()
    timed = _TimedSim(env.sim)
    env.sim = timed  # type: ignore[assignment]
    total = 0.0
    for _ in range(steps):
        a = env.autopilot_actions()
        t = time.perf_counter()
        env.step(a)
        total += time.perf_counter() - t
    return total / steps, (total - timed.step_s) / steps


def time_raw_with_gap(world: World, n: int, steps: int, threads: int, gap_us: float) -> float:
    """Raw step time when `gap_us` of busy Python work precedes each call."""
    env = BatchEnv(world, n, seed=1, threads=threads)
    total = 0.0
    for _ in range(steps):
        a = env.autopilot_actions().copy()
        end = time.perf_counter() + gap_us * 1e-6
        while time.perf_counter() < end:
            pass
        t = time.perf_counter()
        env.step(a)
        total += time.perf_counter() - t
    return total / steps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", default="0,1", help="simulator threads to measure (0 = rayon pool on all cores)")
    args = p.parse_args()
    world = World.town(DEFAULT_PRESET, 0)
    print("| threads | N | raw BatchEnv.step | CoralVecEnv.step | end to end | Python code in VecEnv.step |")
    print("|---|---|---|---|---|---|")
    for threads in (int(t) for t in args.threads.split(",")):
        for n in (16, 64, 256):
            raw = min(time_raw(world, n, args.steps, threads) for _ in range(args.repeats))
            vec, py = min((time_vec(world, n, args.steps, threads) for _ in range(args.repeats)), key=lambda x: x[0])
            print(f"| {threads} | {n} | {raw * 1e6:.0f} µs ({n / raw / 1e3:.0f}k steps/s) | {vec * 1e6:.0f} µs "
                  f"({n / vec / 1e3:.0f}k steps/s) | {100 * (vec - raw) / raw:+.1f} % | "
                  f"{py * 1e6:.1f} µs ({100 * py / raw:.1f} % of the raw step) |")
    print()
    print("Raw step at N = 64 after a gap of busy Python work (threads: 0 = rayon pool on all cores):")
    print("| threads | no gap | 30 µs gap | 100 µs gap |")
    print("|---|---|---|---|")
    for threads in (0, 1):
        t = [time_raw_with_gap(world, 64, args.steps, threads, g) for g in (0, 30, 100)]
        print(f"| {threads} | " + " | ".join(f"{x * 1e6:.0f} µs" for x in t) + " |")


if __name__ == "__main__":
    main()
