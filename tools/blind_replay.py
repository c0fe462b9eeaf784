"""What a CORAL policy's LiDAR histogram does to its evaluation: replays the
episodes of a ``coral eval`` directory with the model, the histogram
replaced by a blind one (every bin 1.0: nothing within the 30 m range), and
sets each episode's end beside the one the evaluation recorded.

In the static world the LiDAR sees only the scene (buildings, poles,
kerbside objects), and a route never leads into it, so a policy that drives
on where it stood still when blind was stopped by what the scene looks like
near the road, not by anything in its way. ``coral probe run --kind lidar``
asks the same question one step at a time (the action with the histogram
changed, along the played trajectory); this tool plays whole episodes
blind, so it shows where they end.

    .venv/bin/python tools/blind_replay.py --model RUN --eval EVAL_DIR [--map-label Town07] [--reason stuck]
    .venv/bin/python tools/blind_replay.py ... --played   # replay as played: must give the recorded ends

EVAL_DIR is what ``coral eval --out`` wrote (``<map>/results.jsonl`` and
``<map>/episodes.jsonl``); the map is the one recorded in its eval.json.
Every episode is replayed unless ``--reason`` picks the recorded ends to
replay (``goal``, ``stuck``, ``collision``, ...).
"""

from __future__ import annotations

import argparse
from collections import Counter
from typing import Any

import numpy as np

import eval_replay
from coral.sim.layout import ObservationLayout


def play(replay: eval_replay.EvalReplay, rows: list[dict[str, Any]], blind: bool) -> list[str]:
    """Each row's episode played again, its LiDAR stream set to 1.0 on
    every step when ``blind``; the end reasons, in the order of ``rows``."""
    policy, env, cfg = replay.env(rows)
    if policy.observer is not None:
        raise SystemExit(f"{replay.model}: a {policy.system} model sees camera images, not the LiDAR histogram")
    lidar = ObservationLayout.for_env({**policy.env_config, "lidar": {"n_bins": policy.lidar_bins or 0}}).streams.get("lidar")
    if blind and lidar is None:
        raise SystemExit(f"{replay.model}: the model observes no LiDAR (0 bins); there is nothing to blind")
    n = len(rows)
    live = np.ones(n, dtype=bool)
    reasons = [""] * n
    for _ in range(int(cfg.get("max_steps", 5000)) + 1):
        obs = env.obs()
        if blind:
            obs = obs.copy()
            obs[:, lidar] = 1.0
        env.step(np.ascontiguousarray(policy(obs), dtype=np.float32))
        done = env.done()
        if done.any():
            ended = env.summaries()
            for i in map(int, np.flatnonzero(live & (done != 0))):
                s = ended[i]
                reasons[i] = str(s["reason"]) if s is not None else "?"
        live &= done == 0
        if not live.any():
            break
    return reasons


def table(recorded: list[str], replayed: list[str], label: str) -> str:
    """Markdown: per recorded end, how many episodes end how when replayed."""
    ends = sorted(set(recorded) | set(replayed), key=lambda r: (r != "goal", r))
    lines = [f"| recorded end | episodes | {' | '.join(f'{label}: {e}' for e in ends)} |",
             "|:---|---:|" + "---:|" * len(ends)]
    for r in sorted(set(recorded), key=lambda r: (r != "goal", r)):
        c = Counter(b for a, b in zip(recorded, replayed) if a == r)
        lines.append(f"| {r} | {sum(c.values())} | {' | '.join(str(c.get(e, 0)) for e in ends)} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    eval_replay.add_arguments(ap)
    ap.add_argument("--reason", default=None, help="replay only the episodes that ended so (default: all)")
    ap.add_argument("--played", action="store_true", help="replay as played (a check: gives the recorded ends)")
    args = ap.parse_args()

    replay = eval_replay.EvalReplay.from_args(args)
    rows = [r for r in replay.rows if args.reason is None or r["reason"] == args.reason]
    if not rows:
        found = ", ".join(sorted({str(r["reason"]) for r in replay.rows}))
        raise SystemExit(f"{replay.where}: no episode ended {args.reason!r} (ends found: {found})")
    recorded = [str(r["reason"]) for r in rows]
    replayed = play(replay, rows, blind=not args.played)
    label = "played" if args.played else "blind"
    goals = (recorded.count("goal"), replayed.count("goal"))
    print(f"{replay.where}: {len(rows)} episodes replayed {'as played' if args.played else 'blind'}; "
          f"reach the goal {goals[0]} as recorded, {goals[1]} {label}\n")
    print(table(recorded, replayed, label))


if __name__ == "__main__":
    main()
