"""The PPO callback of `coral train`: curriculum stages, during-training
stage evaluations, checkpoints, progress output and ``progress.csv``."""

from __future__ import annotations

import csv
import io
import json
import math
import sys
import time
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecNormalize

from coral._sim import CoralError, World
from coral.common import atomic
from coral.config import Config
from coral.envs.vec_env import CoralVecEnv
from coral.rewards.stage_aware import EXTRA
from coral.systems import Observer, System
from coral.systems.models import MODEL_FILE, NORMALIZE_FILE, LoadedPolicy
from coral.training.curriculum import Curriculum
from coral.training.resume import save_resume_state

if TYPE_CHECKING:
    from coral.training.train import RunSpec

STATE_FILE = "state.json"
PROGRESS_BASE = [
    "global_step", "stage", "episodes", "ep_rew_mean", "ep_len_mean", "success_rate", "collision_rate",
    "route_completion", "fps", "elapsed_s",
]


class TrainingDiverged(CoralError):
    """The policy's parameters stopped being finite numbers."""


def divergence(policy: Any, out: Path, step: int) -> TrainingDiverged | None:
    """The error to raise if an update left any of the policy's parameters
    not finite (naming the run, the step and the parameters), else None."""
    import torch

    bad = [name for name, p in policy.named_parameters() if not bool(torch.isfinite(p).all())]
    if not bad:
        return None
    shown = ", ".join(bad[:4]) + (f" and {len(bad) - 4} more" if len(bad) > 4 else "")
    return TrainingDiverged(f"{out}: training diverged by step {step:,}: the policy's {shown} hold NaN or "
                            f"infinite values; its checkpoints up to step {step:,} are kept in "
                            f"{out / 'checkpoints'}, none is written after this")


#: How far the PPO update before a progress row's rollout moved the policy
#: (stable-baselines3's train/ values; empty before the process's first
#: update, so also in the first row after a resume): the
#: signs of an unstable learner, kept with the run's small files, which do
#: not include its TensorBoard log.
UPDATE_COLUMNS = ["approx_kl", "clip_fraction", "entropy_loss"]

#: An update's approximate KL divergence above which training warns: PPO's
#: clipped steps are meant to stay at a few hundredths (issue 18: the
#: squashed Gaussian stops driving after updates of KL 25-108).
FAR_UPDATE_KL = 1.0


def progress_columns(terms: tuple[str, ...]) -> list[str]:
    """progress.csv's columns for a reward with these named terms."""
    return PROGRESS_BASE + [f"reward_{t}" for t in terms + EXTRA] + UPDATE_COLUMNS



class CoralCallback(BaseCallback):
    """Curriculum stages, stage evaluations, checkpoints, progress."""

    def __init__(self, run: RunSpec, system: System, cur: Curriculum, reward: Any, vec: CoralVecEnv,
                 norm: VecNormalize | None, world: World, observer: Observer) -> None:
        super().__init__()
        self.run = run
        self.system = system
        self.cfg = run.config
        self.cur = cur
        self.reward = reward
        self.vec = vec
        self.norm = norm
        self.world = world
        self.observer = observer
        self.lidar = system.lidar_bins(self.cfg)
        self.columns = progress_columns(tuple(reward.terms))
        self.stage = -1
        self.sim_stage = -1
        self.recent: deque[dict[str, Any]] = deque(maxlen=100)
        self.episodes = 0
        self.term_sums = {t: 0.0 for t in tuple(reward.terms) + EXTRA}
        self.term_steps = 0
        #: The last stage in which training warned of a far update.
        self.far_update_stage = -1
        self.t0 = time.perf_counter()
        self.last_print = 0.0
        self.start_step = 0
        self.next_checkpoint = 0
        #: Why a checkpoint is due at the next rollout boundary (None: none).
        self.pending_checkpoint: str | None = None
        # (trigger step, stage, "mid" | "end") of every stage evaluation.
        self.evals = sorted(
            [(cur.midpoint(k), k, "mid") for k in range(len(cur.starts))]
            + [(cur.window(k)[1], k, "end") for k in range(len(cur.starts))]
        )

    # -- helpers -------------------------------------------------------------

    def apply_stage(self, step: int) -> None:
        k = self.cur.stage_at(step)
        self.system.set_reward_stage(self.reward, self.cur, step)
        sk = self.cur.sim_stage(step)
        if sk != self.sim_stage:
            self.vec.set_stage(self.cur.sim_params(step))
            self.sim_stage = sk
        if k != self.stage and self.stage >= 0:
            self.pending_checkpoint = f"start of stage {k}"
        self.stage = k

    def stage_eval(self, k: int, when: str, step: int) -> None:
        from coral.evaluation.stage_evals import record_stage_eval, stage_eval_path

        if stage_eval_path(self.run.out, k, when).exists():
            return
        # The policy's observation size, and the run's step limit as timeout.
        extra: dict[str, Any] = {"lidar": {"n_bins": self.lidar}, "max_steps": self.cfg.train.episode_step_limit}
        # The traffic the stage trains in (a stage's own densities win over
        # the run's table, as in training).
        traffic = {key: v for key, v in self.cfg.traffic.items() if key not in self.cur.stage_params[k]}
        if traffic:
            extra["traffic"] = traffic
        n = stage_eval_episodes(self.cfg, self.cur.total_steps)
        if n == 0:
            return
        # The policy being trained, played as a saved one would be.
        policy = LoadedPolicy(self.model, self.norm, self.system.playing(self.cfg, self.observer))
        rows = record_stage_eval(self.run.out, policy, self.world, k, when, self.cur.stage_params[k], step,
                                 n=n, seed=self.run.seed, config=extra, n_envs=min(n, 16))
        ok = sum(r["success"] for r in rows)
        self.say(f"stage {k} {when} evaluation at step {step:,}: {ok}/{len(rows)} goals")

    def save_checkpoint(self, step: int, reason: str, final: bool = False) -> Path:
        """A checkpoint directory. Saved at a rollout boundary (the last
        update done, the next rollout not begun), it also holds what an
        exact resume needs (:mod:`coral.training.resume`)."""
        dest = self.run.out / ("final" if final else f"checkpoints/step_{step}")
        with atomic.directory(dest) as tmp:
            self.model.save(tmp / MODEL_FILE)
            if self.norm is not None:
                self.norm.save(str(tmp / NORMALIZE_FILE))
            if not final:
                save_resume_state(tmp, self.model, self.vec, self.reward, self.norm)
            state = {"global_step": step, "stage": self.cur.stage_at(min(step, self.cur.total_steps - 1)),
                     "reason": reason, "seed": self.run.seed, "n_envs": self.vec.num_envs}
            (tmp / STATE_FILE).write_text(json.dumps(state, indent=2))
            self.system.write_model_files(tmp, self.cfg, self.run.vae)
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
        floor = self.cfg.train.stage_eval_min_steps
        if self.cfg.train.stage_eval_episodes and stage_eval_episodes(self.cfg, self.cur.total_steps) == 0:
            self.say(f"no stage evaluations: {self.cur.total_steps:,} steps is under train.stage_eval_min_steps "
                     f"({floor:,}; --set train.stage_eval_min_steps=0 keeps them)")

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
            self.pending_checkpoint = self.pending_checkpoint or "interval"
            self.next_checkpoint += self.cfg.train.checkpoint_every_steps
        self.print_progress(step)
        return True

    def _on_rollout_start(self) -> None:
        # Checkpoints are written here, between an update and the next
        # rollout, where the rollout buffer is empty: the state to save is
        # the model, the RNGs, the normalizer and the envs, all of which an
        # exact resume restores. An update that left a parameter not finite
        # stops training here, before anything is saved from it.
        diverged = divergence(self.model.policy, self.run.out, self.num_timesteps)
        if diverged is not None:
            raise diverged
        if self.pending_checkpoint is not None:
            self.save_checkpoint(self.num_timesteps, reason=self.pending_checkpoint)
            self.pending_checkpoint = None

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
        # SB3 records an update's train/ values and dumps them after the next
        # rollout: here they are the last update's.
        logged = self.logger.name_to_value
        update = {c: float(logged[f"train/{c}"]) for c in UPDATE_COLUMNS if f"train/{c}" in logged}
        kl = update.get("approx_kl", 0.0)
        if kl > FAR_UPDATE_KL and self.far_update_stage != self.stage:
            self.far_update_stage = self.stage
            self.say(f"step {step:,} (stage {self.stage}): the last PPO update moved the policy far (approximate "
                     f"KL {kl:.3g}, clip fraction {update.get('clip_fraction', float('nan')):.2f}); a learner "
                     "this unstable can stop driving for good (ppo.target_kl limits it); progress.csv logs "
                     "every update's")
        ep_buf = list(self.model.ep_info_buffer or [])
        elapsed = time.perf_counter() - self.t0
        row = {
            "global_step": step, "stage": self.stage, "episodes": self.episodes,
            "ep_rew_mean": float(np.mean([e["r"] for e in ep_buf])) if ep_buf else float("nan"),
            "ep_len_mean": float(np.mean([e["l"] for e in ep_buf])) if ep_buf else float("nan"),
            "success_rate": succ, "collision_rate": coll, "route_completion": comp,
            "fps": (step - self.start_step) / max(elapsed, 1e-9), "elapsed_s": elapsed,
            **{f"reward_{t}": v for t, v in means.items()},
            **update,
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
    fixed-size evaluations; none for a run shorter than
    ``train.stage_eval_min_steps``; 0 turns them off."""
    n = cfg.train.stage_eval_episodes
    budget = cfg.curriculum.budget_steps
    if total_steps < cfg.train.stage_eval_min_steps:
        return 0
    if n == 0 or total_steps >= budget:
        return n
    return min(n, max(MIN_STAGE_EVAL_EPISODES, math.ceil(n * total_steps / budget)))


def append_progress(path: Path, row: dict[str, Any], columns: list[str]) -> None:
    """Adds a row to progress.csv (rewritten atomically). A file begun with
    other columns (a run resumed by a newer version) keeps its own: the row
    fills those it has, and a value without a column is dropped."""
    text = path.read_text() if path.exists() else ""
    buf = io.StringIO()
    if text:
        columns = next(csv.reader([text.splitlines()[0]]))
    w = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore", restval="")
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
