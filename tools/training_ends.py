"""How a run's *training* episodes end at one of its checkpoints: plays the
training env of that step (its curriculum stage, route lengths, turn mix,
tolerances and training-only episode ends, the run's reward) with the
checkpoint's policy, sampling its actions as PPO does while it collects a
rollout, and counts the episode ends by reason, with their mean route
completion and mean summed reward terms. The stage evaluations and `coral
eval` play the deterministic policy under the evaluation-mode ends (goal,
collision, stuck, timeout), so they cannot show which way out of an episode
a collapsing policy has learned to take; this does.

    .venv/bin/python tools/training_ends.py --run RUN --checkpoint step_600064 [--steps 1500] [--deterministic]

RUN is a `coral train` output directory (run.json, config.json and
checkpoints/); the episodes are drawn from --seed (not the run's own
streams), over the run's number of envs.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class Ends:
    """What :func:`play` saw: the checkpoint's step and stage, and per end
    reason the episodes, their route completions and summed reward terms."""

    step: int
    stage: int
    n_envs: int
    count: Counter[str] = field(default_factory=Counter)
    completion: defaultdict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    terms: defaultdict[str, defaultdict[str, list[float]]] = field(
        default_factory=lambda: defaultdict(lambda: defaultdict(list)))


def play(run: Path, checkpoint: str, steps: int, seed: int = 12345, deterministic: bool = False) -> Ends:
    """Plays ``steps`` vector-env steps of the run's training env at the
    checkpoint's step with its policy; see the module doc."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from coral.config import config_from_dict
    from coral.sim.maps import load_world
    from coral.systems import get_system
    from coral.systems.models import MODEL_FILE, NORMALIZE_FILE
    from coral.training.curriculum import Curriculum
    from coral.training.train import training_env

    if steps < 1:
        raise SystemExit(f"--steps {steps}: must be >= 1")
    ckpt = run / "checkpoints" / checkpoint
    for need in (run / "run.json", run / "config.json", ckpt / "state.json", ckpt / MODEL_FILE):
        if not need.is_file():
            raise SystemExit(f"{need}: not found (--run a coral train directory, --checkpoint one of "
                             f"{sorted(p.name for p in (run / 'checkpoints').glob('step_*'))})")
    meta = json.loads((run / "run.json").read_text())
    cfg = config_from_dict(json.loads((run / "config.json").read_text()), str(run / "config.json"))
    step = int(json.loads((ckpt / "state.json").read_text())["global_step"])
    system = get_system(meta["system"])
    if system.needs_vae:
        raise SystemExit(f"{run}: system {system.name} needs its VAE; this tool plays the vector-state systems")
    cur = Curriculum.from_config(cfg, int(meta["total_steps"]), red_light_end=system.red_light_end(cfg))
    world = load_world(meta.get("map_spec") or meta["map"])
    n_envs = int(meta["n_envs"])
    torch.set_num_threads(1)
    env: Any = training_env(cfg, system, cur, world, n_envs, step, seed, threads=1).env
    if (ckpt / NORMALIZE_FILE).is_file():
        env = VecNormalize.load(str(ckpt / NORMALIZE_FILE), env)
        env.training = False
    model = PPO.load(ckpt / MODEL_FILE, env=env, device="cpu")
    out = Ends(step=step, stage=cur.stage_at(step), n_envs=n_envs)
    obs = env.reset()
    for _ in range(steps):
        act, _ = model.predict(obs, deterministic=deterministic)
        obs, _, _, infos = env.step(act)
        for info in infos:
            s = info.get("episode_summary")
            if s is None:
                continue
            out.count[s["reason"]] += 1
            out.completion[s["reason"]].append(float(s["route_completion"]))
            for name, v in info.get("reward_terms", {}).items():
                out.terms[s["reason"]][name].append(float(v))
    env.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="a coral train output directory")
    ap.add_argument("--checkpoint", required=True, help="a directory under RUN/checkpoints (e.g. step_600064)")
    ap.add_argument("--steps", type=int, default=1500, help="vector-env steps to play (default 1500)")
    ap.add_argument("--seed", type=int, default=12345, help="episode seed (default 12345)")
    ap.add_argument("--deterministic", action="store_true", help="play the policy's deterministic action")
    args = ap.parse_args()
    run = Path(args.run)
    e = play(run, args.checkpoint, args.steps, args.seed, args.deterministic)
    n = sum(e.count.values())
    print(f"{run.name} at {args.checkpoint} (step {e.step:,}, stage {e.stage}), "
          f"{'deterministic' if args.deterministic else 'sampled'} actions, {args.steps} x {e.n_envs} steps: "
          f"{n} episodes ended\n")
    if n == 0:
        return
    names = sorted({k for d in e.terms.values() for k in d})
    print("| end | episodes | share | route completion | " + " | ".join(f"sum {k}" for k in names) + " |")
    print("|:---|---:|---:|---:|" + "---:|" * len(names))
    for reason, k in e.count.most_common():
        cells = " | ".join(f"{np.mean(e.terms[reason][t]):.1f}" if e.terms[reason][t] else "-" for t in names)
        print(f"| {reason} | {k} | {100 * k / n:.0f} % | {np.mean(e.completion[reason]):.2f} | {cells} |")


if __name__ == "__main__":
    main()
