"""`coral train`: PPO with the stage-aware reward and the five-stage
curriculum on coral's batch environment.

A run directory holds::

    run.json                 what was trained (system, seed, map, budget, switches)
    config.toml              the configuration file used (as written: a tuned
                             variant names its ``base``)
    config.json              the configuration as read: base merged, --set applied
    progress.csv             one row per PPO update (learning curves)
    stage_evals/stage{k}_{mid|end}.jsonl   during-training stage evaluations
    checkpoints/step_{N}/    model.zip, vecnormalize.pkl, state.json
    final/                   the same at the end of the budget
    tb/                      TensorBoard logs

Every file is written atomically; `--resume` continues from the newest
checkpoint with the same global step, stage and normalization statistics.
"""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

from coral import atomic
from coral._sim import ConfigError, World
from coral.config import Config, as_dict
from coral.curriculum import Curriculum
from coral.maps import load_world
from coral.models import MODEL_FILE, NORMALIZE_FILE, LoadedPolicy
from coral.policy import policy_kwargs
from coral.reward import EXTRA, StageAwareReward
from coral.systems import (LATENT, LatentObserver, ModelSystem, ObservedVecEnv, Observer, SimObserver, aux_scales,
                           VAE_FILE, baseline_policy_kwargs, check_system, env_extra, lidar_bins,
                           write_system_files)
from coral.vec_env import CoralVecEnv

STATE_FILE = "state.json"
PROGRESS_BASE = [
    "global_step", "stage", "episodes", "ep_rew_mean", "ep_len_mean", "success_rate", "collision_rate",
    "route_completion", "fps", "elapsed_s",
]


def progress_columns(terms: tuple[str, ...]) -> list[str]:
    """progress.csv's columns for a reward with these named terms."""
    return PROGRESS_BASE + [f"reward_{t}" for t in terms + EXTRA]


@dataclass
class RunSpec:
    """What to train, from the CLI."""

    config: Config
    map: str
    out: Path
    seed: int = 0
    total_steps: int | None = None
    n_envs: int | None = None
    resume: bool = False
    system: str = "coral"
    progress: bool = True
    #: The frozen VAE of a camera baseline (``coral vae train``'s vae.pt).
    vae: Path | None = None


def env_config(cfg: Config, stage: dict[str, Any], system: str = "coral") -> dict[str, Any]:
    return {
        "mode": "train",
        "max_steps": cfg.train.episode_step_limit,
        "lidar": {"n_bins": lidar_bins(system, cfg.train.lidar_bins)},
        "stage": stage,
        **env_extra(system, cfg),
    }


def make_reward(system: str, cfg: Config, stage: int) -> Any:
    """The system's reward function (a :class:`coral.env.RewardFn` with
    ``set_stage``, ``terms``, ``last_terms`` and ``finished_terms``)."""
    if system == "coral":
        return StageAwareReward(cfg.reward, stage)
    from coral.baseline_rewards import CuRLAReward, E2EReward

    if system == "e2e_ppo":
        return E2EReward(cfg.baselines.e2e, stage)
    return CuRLAReward(cfg.baselines.curla, stage)


def _latest_checkpoint(out: Path) -> Path | None:
    best: tuple[int, Path] | None = None
    for d in (out / "checkpoints").glob("step_*"):
        if (d / STATE_FILE).is_file() and (d / MODEL_FILE).is_file():
            step = json.loads((d / STATE_FILE).read_text())["global_step"]
            if best is None or step > best[0]:
                best = (step, d)
    fin = out / "final"
    if (fin / STATE_FILE).is_file():
        step = json.loads((fin / STATE_FILE).read_text())["global_step"]
        if best is None or step >= best[0]:
            best = (step, fin)
    return best[1] if best else None


class CoralCallback(BaseCallback):
    """Curriculum stages, stage evaluations, checkpoints, progress."""

    def __init__(self, run: RunSpec, cur: Curriculum, reward: Any, vec: CoralVecEnv,
                 norm: VecNormalize | None, world: World, observer: Observer) -> None:
        super().__init__()
        self.run = run
        self.cfg = run.config
        self.cur = cur
        self.reward = reward
        self.vec = vec
        self.norm = norm
        self.world = world
        self.observer = observer
        self.lidar = lidar_bins(run.system, self.cfg.train.lidar_bins)
        self.system_env = env_extra(run.system, self.cfg)
        self.columns = progress_columns(tuple(reward.terms))
        self.stage = -1
        self.sim_stage = -1
        self.recent: deque[dict[str, Any]] = deque(maxlen=100)
        self.episodes = 0
        self.term_sums = {t: 0.0 for t in tuple(reward.terms) + EXTRA}
        self.term_steps = 0
        self.t0 = time.perf_counter()
        self.last_print = 0.0
        self.start_step = 0
        self.next_checkpoint = 0
        # (trigger step, stage, "mid" | "end") of every stage evaluation.
        self.evals = sorted(
            [(cur.midpoint(k), k, "mid") for k in range(len(cur.starts))]
            + [(cur.window(k)[1], k, "end") for k in range(len(cur.starts))]
        )

    # -- helpers -------------------------------------------------------------

    def apply_stage(self, step: int) -> None:
        k = self.cur.stage_at(step)
        if self.run.system == "coral":
            self.reward.set_stage(self.cur.reward_stage(step), self.cur.rule_ramp(step))
        else:
            # The baselines' rewards know stages only as curriculum time
            # (CuRLA's collision fold); no reward schedule to switch off.
            self.reward.set_stage(k)
        sk = self.cur.sim_stage(step)
        if sk != self.sim_stage:
            self.vec.set_stage(self.cur.sim_params(step))
            self.sim_stage = sk
        if k != self.stage and self.stage >= 0:
            self.save_checkpoint(step, reason=f"start of stage {k}")
        self.stage = k

    def stage_eval(self, k: int, when: str, step: int) -> None:
        from coral.stage_evals import record_stage_eval, stage_eval_path

        if stage_eval_path(self.run.out, k, when).exists():
            return
        # The policy's observation size, and the run's step limit as timeout.
        extra = {"lidar": {"n_bins": self.lidar}, "max_steps": self.cfg.train.episode_step_limit}
        n = stage_eval_episodes(self.cfg, self.cur.total_steps)
        if n == 0:
            return
        # The policy being trained, played as a saved one would be.
        system = ModelSystem(self.run.system, self.lidar, self.system_env,
                             None if self.run.system == "coral" else self.observer)
        policy = LoadedPolicy(self.model, self.norm, system)
        rows = record_stage_eval(self.run.out, policy, self.world, k, when, self.cur.stage_params[k], step,
                                 n=n, seed=self.run.seed, config=extra, n_envs=min(n, 16))
        ok = sum(r["success"] for r in rows)
        self.say(f"stage {k} {when} evaluation at step {step:,}: {ok}/{len(rows)} goals")

    def save_checkpoint(self, step: int, reason: str, final: bool = False) -> Path:
        dest = self.run.out / ("final" if final else f"checkpoints/step_{step}")
        with atomic.directory(dest) as tmp:
            self.model.save(tmp / MODEL_FILE)
            if self.norm is not None:
                self.norm.save(str(tmp / NORMALIZE_FILE))
            state = {"global_step": step, "stage": self.cur.stage_at(min(step, self.cur.total_steps - 1)),
                     "reason": reason, "seed": self.run.seed, "n_envs": self.vec.num_envs}
            (tmp / STATE_FILE).write_text(json.dumps(state, indent=2))
            write_system_files(tmp, self.run.system, self.lidar, self.system_env,
                               aux_scales(self.run.system, self.cfg), self.run.vae)
        return dest

    def say(self, msg: str) -> None:
        if self.run.progress:
            sys.stderr.write(f"\n[coral] {msg}\n" if sys.stderr.isatty() else f"[coral] {msg}\n")
            sys.stderr.flush()

    def print_progress(self, step: int, force: bool = False) -> None:
        now = time.perf_counter()
        if not self.run.progress or (not force and now - self.last_print < 5.0):
            return
        self.last_print = now
        rate = (step - self.start_step) / max(now - self.t0, 1e-9)
        # No success rate before the first episode ends (not "nan%").
        succ = f"{np.mean([e['success'] for e in self.recent]) * 100:.0f}%" if self.recent else "-"
        line = (f"step {step:,}/{self.cur.total_steps:,}  stage {self.stage}  {rate:,.0f} steps/s  "
                f"success {succ} (last {len(self.recent)})  episodes {self.episodes}")
        if sys.stderr.isatty():
            sys.stderr.write("\r[coral] " + line + "   ")
        else:
            sys.stderr.write("[coral] " + line + "\n")
        sys.stderr.flush()

    # -- SB3 hooks -----------------------------------------------------------

    def _on_training_start(self) -> None:
        self.start_step = self.num_timesteps
        self.t0 = time.perf_counter()
        every = self.cfg.train.checkpoint_every_steps
        self.next_checkpoint = (self.num_timesteps // every + 1) * every if every > 0 else 1 << 62
        self.apply_stage(self.num_timesteps)

    def _on_step(self) -> bool:
        step = self.num_timesteps
        for info in self.locals.get("infos", []):
            s = info.get("episode_summary")
            if s is not None:
                self.recent.append(s)
                self.episodes += 1
        terms = self.reward.last_terms
        if terms:
            for t in self.term_sums:
                self.term_sums[t] += float(np.sum(terms[t]))
            self.term_steps += len(terms["total"])
        while self.evals and self.evals[0][0] <= step and self.evals[0][0] < self.cur.total_steps:
            _, k, when = self.evals.pop(0)
            self.stage_eval(k, when, step)
        if self.cur.stage_at(step) != self.stage or self.stage == 2:
            self.apply_stage(step)
        if step >= self.next_checkpoint:
            self.save_checkpoint(step, reason="interval")
            self.next_checkpoint += self.cfg.train.checkpoint_every_steps
        self.print_progress(step)
        return True

    def _on_rollout_end(self) -> None:
        step = self.num_timesteps
        n = max(self.term_steps, 1)
        means = {t: self.term_sums[t] / n for t in self.term_sums}
        for t, v in means.items():
            self.logger.record(f"reward/{t}", v)
        recent = list(self.recent)
        succ = float(np.mean([e["success"] for e in recent])) if recent else float("nan")
        coll = float(np.mean([e["collision"] for e in recent])) if recent else float("nan")
        comp = float(np.mean([e["route_completion"] for e in recent])) if recent else float("nan")
        self.logger.record("coral/stage", self.stage)
        self.logger.record("coral/success_rate", succ)
        self.logger.record("coral/collision_rate", coll)
        ep_buf = list(self.model.ep_info_buffer or [])
        elapsed = time.perf_counter() - self.t0
        row = {
            "global_step": step, "stage": self.stage, "episodes": self.episodes,
            "ep_rew_mean": float(np.mean([e["r"] for e in ep_buf])) if ep_buf else float("nan"),
            "ep_len_mean": float(np.mean([e["l"] for e in ep_buf])) if ep_buf else float("nan"),
            "success_rate": succ, "collision_rate": coll, "route_completion": comp,
            "fps": (step - self.start_step) / max(elapsed, 1e-9), "elapsed_s": elapsed,
            **{f"reward_{t}": v for t, v in means.items()},
        }
        append_progress(self.run.out / "progress.csv", row, self.columns)
        self.term_sums = {t: 0.0 for t in self.term_sums}
        self.term_steps = 0

    def _on_training_end(self) -> None:
        step = self.num_timesteps
        for _, k, when in list(self.evals):
            self.stage_eval(k, when, step)
        self.evals.clear()
        self.save_checkpoint(step, reason="end of budget", final=True)
        self.print_progress(step, force=True)


#: Fewest episodes a scaled-down stage evaluation plays.
MIN_STAGE_EVAL_EPISODES = 2


def stage_eval_episodes(cfg: Config, total_steps: int) -> int:
    """Episodes per stage evaluation: ``train.stage_eval_episodes`` (the
    paper's 10) for a run of the full budget or longer, and in proportion
    for a shorter one (but at least 2, so that a stage's cell still pools
    4), so that a short run spends its time on training rather than on ten
    fixed-size evaluations; 0 turns them off."""
    n = cfg.train.stage_eval_episodes
    budget = cfg.curriculum.budget_steps
    if n == 0 or total_steps >= budget:
        return n
    return min(n, max(MIN_STAGE_EVAL_EPISODES, math.ceil(n * total_steps / budget)))


def append_progress(path: Path, row: dict[str, Any], columns: list[str]) -> None:
    """Adds a row to progress.csv (rewritten atomically)."""
    text = path.read_text() if path.exists() else ""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns)
    if not text:
        w.writeheader()
    w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    atomic.write_text(path, text + buf.getvalue())


def truncate_progress(path: Path, step: int) -> None:
    """Drops progress rows after `step` (work redone after a resume)."""
    if not path.exists():
        return
    reader = csv.DictReader(path.read_text().splitlines())
    rows = list(reader)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(reader.fieldnames or PROGRESS_BASE))
    w.writeheader()
    for r in rows:
        if int(r["global_step"]) <= step:
            w.writerow(r)
    atomic.write_text(path, buf.getvalue())


def train(run: RunSpec) -> Path:
    """Trains (or resumes) one run; returns the final model directory."""
    cfg = run.config
    out = run.out
    system = check_system(run.system)
    total = run.total_steps or cfg.train.total_steps
    n_envs = run.n_envs or cfg.train.n_envs
    if cfg.ppo.n_steps % n_envs:
        raise ConfigError(f"--envs {n_envs} must divide the {cfg.ppo.n_steps} steps per PPO update")
    ckpt = _latest_checkpoint(out) if run.resume else None
    if run.resume and ckpt is None:
        raise FileNotFoundError(f"--resume: no checkpoint in {out}")
    if not run.resume and (out / "run.json").exists():
        raise FileExistsError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    if ckpt is not None:
        prev = json.loads((out / "run.json").read_text()).get("system", "coral")
        if prev != system:
            raise ConfigError(f"{out}: a run of system {prev!r}; resuming it as --system {system} is not possible")
        if system != "coral" and run.vae is None and (ckpt / VAE_FILE).is_file():
            run.vae = ckpt / VAE_FILE
    if system != "coral" and run.vae is None:
        raise ConfigError(f"--system {system} needs --vae (a vae.pt from `coral vae train --latent {LATENT[system]}`)")
    if system == "coral" and run.vae is not None:
        raise ConfigError("--vae is for the camera baselines (e2e_ppo, curla_ppo), not for coral")
    # The red-light end is CORAL's: the baselines do not see the lights.
    cur = Curriculum.from_config(cfg, total, red_light_end=system == "coral" and cfg.train.red_light_end)

    world = load_world(run.map)
    start_step = 0
    if ckpt is not None:
        state = json.loads((ckpt / STATE_FILE).read_text())
        start_step = int(state["global_step"])
        if start_step >= total:
            print(f"[coral] {out} is complete ({start_step:,} of {total:,} steps)", file=sys.stderr)
            return out / "final"
    reward = make_reward(system, cfg, cur.reward_stage(start_step) if system == "coral" else cur.stage_at(start_step))
    # A resumed run draws fresh episodes: its streams start from seed + step.
    vec = CoralVecEnv(n_envs, reward_fn=reward, world=world,
                      config=env_config(cfg, cur.sim_params(start_step), system),
                      seed=run.seed + start_step, threads=cfg.train.sim_threads)
    observer: Observer
    if system == "coral":
        observer = SimObserver(vec.layout)
        monitored = VecMonitor(vec)
    else:
        from coral.vae import load_vae

        assert run.vae is not None
        vae = load_vae(run.vae)
        if int(vae.latent_dim) != LATENT[system]:
            raise ConfigError(f"--vae {run.vae}: latent size {vae.latent_dim}, {system} uses {LATENT[system]}")
        observer = LatentObserver(system, vae, vec.layout, aux_scales(system, cfg))
        monitored = VecMonitor(ObservedVecEnv(vec, observer))
    norm: VecNormalize | None
    if ckpt is not None and (ckpt / NORMALIZE_FILE).is_file():
        norm = VecNormalize.load(str(ckpt / NORMALIZE_FILE), monitored)
        norm.training = True
        env: Any = norm
    elif cfg.ppo.normalize_obs or cfg.ppo.normalize_reward:
        norm = VecNormalize(monitored, norm_obs=cfg.ppo.normalize_obs, norm_reward=cfg.ppo.normalize_reward,
                            gamma=cfg.ppo.gamma)
        env = norm
    else:
        norm, env = None, monitored

    tb = str(out / "tb")
    if ckpt is not None:
        model = PPO.load(ckpt / MODEL_FILE, env=env, device="cpu", tensorboard_log=tb)
        truncate_progress(out / "progress.csv", start_step)
        print(f"[coral] resuming {out} at step {start_step:,} (stage {cur.stage_at(start_step)})", file=sys.stderr)
    else:
        out.mkdir(parents=True, exist_ok=True)
        p = cfg.ppo
        model = PPO(
            "MlpPolicy", env, learning_rate=p.learning_rate, n_steps=p.n_steps // n_envs, batch_size=p.batch_size,
            n_epochs=p.n_epochs, gamma=p.gamma, gae_lambda=p.gae_lambda, clip_range=p.clip_range,
            ent_coef=p.ent_coef, vf_coef=p.vf_coef, max_grad_norm=p.max_grad_norm,
            policy_kwargs={**(policy_kwargs(cfg.policy, vec.layout) if system == "coral" else baseline_policy_kwargs(cfg)),
                           "log_std_init": p.log_std_init},
            tensorboard_log=tb, seed=run.seed, device="cpu",
            verbose=0,
        )
        meta = {
            "system": run.system, "seed": run.seed, "map": world.name, "map_spec": run.map, "total_steps": total,
            "n_envs": n_envs, "reward_schedule": cfg.curriculum.reward_schedule,
            "distance_schedule": cfg.curriculum.distance_schedule, "lidar_bins": lidar_bins(system, cfg.train.lidar_bins),
            "config": cfg.source, "stage_starts": list(cur.starts),
            "vae": str(run.vae) if run.vae is not None else None,
        }
        atomic.write_text(out / "run.json", json.dumps(meta, indent=2) + "\n")
        if Path(cfg.source).is_file():
            shutil.copyfile(cfg.source, out / "config.toml")
        atomic.write_text(out / "config.json", json.dumps(as_dict(cfg), indent=2) + "\n")
    cb = CoralCallback(run, cur, reward, vec, norm, world, observer)
    model.learn(total_timesteps=total - model.num_timesteps, callback=cb, reset_num_timesteps=False,
                tb_log_name="ppo")
    return out / "final"
