"""Where a policy's lateral deviation (e_lat) comes from: replays episodes
of a ``coral eval`` directory with the model and splits the per-step
|lateral deviation| that e_lat averages by where the car was: in a junction
or on a road, and on a road by the route's curvature (straight, gentle,
curved) and by speed. For each part it gives the share of the steps, the
mean |e_lat|, its share of the whole (so the parts' contributions add up to
the episode mean e_lat), the mean *signed* offset (a policy that keeps to
one side of the centreline has a large signed mean; one that weaves around
it has a small one) and how often the offset changes sign per 100 steps (a
weave). The autopilot's e_lat is 0.02-0.07 m in every town (README,
Reference autopilot), so what is left is the policy's.

    .venv/bin/python tools/lateral_profile.py --model RUN --eval EVAL_DIR [--map-label Town05] [--n 100]

EVAL_DIR is what ``coral eval --out`` wrote (``<map>/results.jsonl`` and
``<map>/episodes.jsonl``); the map is the one recorded in its eval.json.
Only the steps of episodes that reach the goal count (a failed episode's
last steps, off the route, would swamp the rest); pass ``--all`` to count
every episode.
"""

from __future__ import annotations

import argparse

import numpy as np

import eval_replay
from coral.sim.quantities import QUANTITY

#: Road steps by |curvature| (1/m): straight below 0.01 (radius > 100 m),
#: gentle up to 0.05 (radius 20-100 m), curved above.
CURVATURE_EDGES = (0.01, 0.05)
#: Road steps by speed (m/s).
SPEED_EDGES = (2.0, 5.0)


def _row(name: str, lat: np.ndarray, mask: np.ndarray, seg: np.ndarray, total: float) -> str:
    """One table row: the steps in ``mask``; ``seg`` numbers each step's
    episode so that sign changes are counted within episodes only."""
    n = int(mask.sum())
    if n == 0:
        return f"| {name} | 0 | - | - | - | - | - |"
    a = np.abs(lat[mask])
    idx = np.flatnonzero(mask)
    # A sign change between consecutive steps of one episode, both in mask.
    consec = (np.diff(idx) == 1) & (seg[idx[1:]] == seg[idx[:-1]])
    flips = int((np.sign(lat[idx[1:]]) != np.sign(lat[idx[:-1]]))[consec].sum())
    pairs = max(int(consec.sum()), 1)
    return (f"| {name} | {n} ({100 * n / lat.size:.0f} %) | {a.mean():.3f} | {np.median(a):.3f} | "
            f"{a.sum() / lat.size:.3f} ({100 * a.sum() / max(total, 1e-12):.0f} %) | "
            f"{lat[mask].mean():+.3f} | {100 * flips / pairs:.1f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    eval_replay.add_arguments(ap)
    ap.add_argument("--n", type=int, default=100, help="episodes to replay, the eval's first (default 100)")
    ap.add_argument("--all", action="store_true", help="count the steps of every episode, not only goals")
    args = ap.parse_args()
    if args.n < 1:
        raise SystemExit(f"--n {args.n}: must be >= 1")

    replay = eval_replay.EvalReplay.from_args(args)
    rows = replay.rows[: args.n]
    policy, env, cfg = replay.env(rows)
    n = len(rows)
    names = ("lateral_deviation", "in_junction", "curvature", "speed", "steer")
    col = {k: QUANTITY[k] for k in names}
    per_ep: list[list[np.ndarray]] = [[] for _ in range(n)]
    live = np.ones(n, dtype=bool)
    reasons = [""] * n
    for _ in range(int(cfg.get("max_steps", 5000)) + 1):
        obs = policy.observer(env) if policy.observer is not None else env.obs()
        act = np.ascontiguousarray(policy(obs), dtype=np.float32)
        env.step(act)
        q = env.quantities()
        done = env.done()
        ended = env.summaries() if done.any() else []
        for i in map(int, np.flatnonzero(live)):
            per_ep[i].append(np.array([q[i, col[k]] for k in names], dtype=np.float64))
            if done[i] != 0:
                s = ended[i]
                reasons[i] = str(s["reason"]) if s is not None else "?"
        live &= done == 0
        if not live.any():
            break
    keep = [i for i in range(n) if args.all or reasons[i] == "goal"]
    if not keep:
        raise SystemExit(f"{replay.where}: none of the {n} replayed episodes reached the goal (pass --all)")
    data = np.concatenate([np.stack(per_ep[i]) for i in keep])
    seg = np.concatenate([np.full(len(per_ep[i]), i) for i in keep])
    lat, junc, curv, speed = data[:, 0], data[:, 1] > 0.5, np.abs(data[:, 2]), data[:, 3]
    total = float(np.abs(lat).sum())
    print(f"{replay.where}: {len(keep)} of {n} replayed episodes counted "
          f"({'all' if args.all else 'those reaching the goal'}), {lat.size} steps; "
          f"step-mean |e_lat| {np.abs(lat).mean():.3f} m\n")
    print("| steps | count (share) | mean abs e_lat (m) | median (m) | contribution (m, share) | signed mean (m) | "
          "sign changes / 100 steps |")
    print("|:---|---:|---:|---:|---:|---:|---:|")
    print(_row("all", lat, np.ones_like(junc), seg, total))
    print(_row("in a junction", lat, junc, seg, total))
    road = ~junc
    print(_row("on a road", lat, road, seg, total))
    c0, c1 = CURVATURE_EDGES
    print(_row(f"road, straight (|k| < {c0})", lat, road & (curv < c0), seg, total))
    print(_row(f"road, gentle ({c0} <= |k| < {c1})", lat, road & (curv >= c0) & (curv < c1), seg, total))
    print(_row(f"road, curved (|k| >= {c1})", lat, road & (curv >= c1), seg, total))
    s0, s1 = SPEED_EDGES
    print(_row(f"road, v < {s0} m/s", lat, road & (speed < s0), seg, total))
    print(_row(f"road, {s0} <= v < {s1} m/s", lat, road & (speed >= s0) & (speed < s1), seg, total))
    print(_row(f"road, v >= {s1} m/s", lat, road & (speed >= s1), seg, total))
    steer = data[:, 4]
    same = seg[1:] == seg[:-1]
    print(f"\nsteering command: mean |steer| {np.abs(steer).mean():.3f}, mean |change| per step "
          f"{np.abs(np.diff(steer))[same].mean():.3f} (on a road: "
          f"{np.abs(np.diff(steer))[same & road[1:] & road[:-1]].mean():.3f})")


if __name__ == "__main__":
    main()
