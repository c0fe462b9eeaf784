"""PPO training throughput for combinations of torch and simulator threads.

Runs 4,096 steps of PPO (the paper's hyperparameters, multi-stream policy,
16 envs) on the default town for each (torch threads, simulator threads)
pair and prints environment steps per second.

Run: .venv/bin/python benchmarks/train_threads.py
"""

from __future__ import annotations

import subprocess
import sys
import time

CHILD = r"""
import sys, time, torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize
from coral.config import load_config
from coral.policy import policy_kwargs
from coral.reward import StageAwareReward
from coral.vec_env import CoralVecEnv
torch_threads, sim_threads = int(sys.argv[1]), int(sys.argv[2])
torch.set_num_threads(torch_threads)
cfg = load_config()
p = cfg.ppo
vec = CoralVecEnv(16, reward_fn=StageAwareReward(cfg.reward), town="grid", threads=sim_threads,
                  config={"stage": cfg.stage[0]})
env = VecNormalize(VecMonitor(vec))
m = PPO("MlpPolicy", env, n_steps=p.n_steps // 16, batch_size=p.batch_size, n_epochs=p.n_epochs,
        policy_kwargs=policy_kwargs(cfg.policy, vec.layout), device="cpu", seed=0)
t = time.perf_counter()
m.learn(4096)
print(4096 / (time.perf_counter() - t))
"""


def main() -> None:
    print("| torch threads | simulator threads (0 = all cores) | PPO steps/s |")
    print("|---|---|---|")
    for torch_threads, sim_threads in ((1, 1), (2, 1), (1, 0), (2, 0)):
        out = subprocess.run([sys.executable, "-c", CHILD, str(torch_threads), str(sim_threads)],
                             check=True, capture_output=True, text=True).stdout.split()[-1]
        print(f"| {torch_threads} | {sim_threads} | {float(out):,.0f} |")
        time.sleep(1)


if __name__ == "__main__":
    main()
