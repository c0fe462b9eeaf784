"""`coral train`: PPO with the stage-aware reward and the five-stage
curriculum on coral's batch environment.

A run directory holds::

    run.json                 what was trained (system, seed, map, budget, switches)
    config.toml              the configuration file used (as written: a tuned
                             variant names its ``base``)
    config.json              the configuration as read: base merged, --set applied
    progress.csv             one row per PPO update (learning curves, the update's KL)
    stage_evals/stage{k}_{mid|end}.jsonl   during-training stage evaluations
    checkpoints/step_{N}/    model.zip, vecnormalize.pkl, state.json
    final/                   the same at the end of the budget
    tb/                      TensorBoard logs

Every file is written atomically; `--resume` continues from the newest
checkpoint with the same global step, stage and normalization statistics.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

from coral.common import atomic
from coral._sim import ConfigError, default_config
from coral.common.provenance import provenance, world_hash
from coral.config import Config, as_dict, config_from_dict, load_config
from coral.training.curriculum import Curriculum
from coral.sim.maps import load_world
from coral.envs.actions import DEFAULT_ACTION_SPACE, get_action_space
from coral.envs.vec_env import ActionSpaceVecEnv, CoralVecEnv
from coral.systems import VAE_FILE, System, get_system
from coral.systems.models import MODEL_FILE, NORMALIZE_FILE
from coral.training.callbacks import STATE_FILE, CoralCallback, divergence, truncate_progress
from coral.training.resume import has_resume_state, load_resume_state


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


def env_config(cfg: Config, stage: dict[str, Any], system: System | str = "coral") -> dict[str, Any]:
    """The training env's config: the run's step limit, the stage's
    parameters, the run's traffic and what the system needs (LiDAR bins,
    camera, episode ends)."""
    if isinstance(system, str):
        system = get_system(system)
    out = {
        "mode": "train",
        "max_steps": cfg.train.episode_step_limit,
        "lidar": {"n_bins": system.lidar_bins(cfg)},
        "stage": stage,
        **system.model_env(cfg),
    }
    # Absent when empty, so that a static run's env config is what it was.
    if cfg.traffic:
        out["traffic"] = cfg.traffic
    return out


def _config_diff(a: Any, b: Any, prefix: str = "") -> str | None:
    """The first dotted key where two config dicts differ (None: equal)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k == "source" and not prefix:
                continue  # where the file was read from, not what it says
            d = _config_diff(a.get(k), b.get(k), f"{prefix}{k}.")
            if d is not None:
                return d
        return None
    return None if a == b else prefix.rstrip(".")


def _same_map(a: str, b: str) -> bool:
    """Map arguments naming the same map: equal, or .xodr paths to the same
    file name (the run may have been started from another directory or
    machine; the world hash in run.json is checked once it is loaded)."""
    if a.lower().endswith(".xodr") and b.lower().endswith(".xodr"):
        return Path(a).resolve() == Path(b).resolve() or Path(a).name == Path(b).name
    return a == b


def recorded_config(path: Path) -> dict[str, Any]:
    """A run's config.json; runs recorded before the vehicle model was a
    config key were trained on the kinematic car."""
    data: dict[str, Any] = json.loads(path.read_text())
    data.setdefault("vehicle", {"model": "kinematic"})
    return data


def check_resume(out: Path, run: RunSpec, cfg: Config, total: int, n_envs: int) -> None:
    """A resumed run must be the run in ``out``: the map, seed, system,
    parallel envs, budget and every config value must equal what it was
    started with (run.json, config.json), or the continued run and its
    records would disagree about what was trained. The error names the
    first setting that differs. A larger budget is refused too: the
    curriculum's stage boundaries scale with the budget, so extending it
    would move stages the run has already passed."""
    meta = json.loads((out / "run.json").read_text())
    recorded = {"map": meta.get("map_spec"), "seed": meta.get("seed"), "system": meta.get("system", "coral"),
                "n_envs": meta.get("n_envs"), "total_steps": meta.get("total_steps")}
    given = {"map": run.map, "seed": run.seed, "system": run.system, "n_envs": n_envs, "total_steps": total}
    flags = {"map": "--map", "seed": "--seed", "system": "--system", "n_envs": "--envs", "total_steps": "--steps"}
    for key, was in recorded.items():
        now = given[key]
        same = _same_map(str(now), str(was)) if key == "map" and was is not None else now == was
        if was is not None and not same:
            raise ConfigError(f"{out}: --resume with {key} = {now!r}, but the run was started with {was!r}; a resumed "
                              f"run takes its settings from the run (leave {flags[key]} out)")
    stored = out / "config.json"
    if stored.is_file():
        # Keys added after the run was recorded read as their defaults, the
        # behaviour from before they existed (config_from_dict fills them).
        was = as_dict(config_from_dict(recorded_config(stored), str(stored)))
        diff = _config_diff(was, as_dict(cfg))
        if diff is not None:
            raise ConfigError(f"{out}: --resume with a config that differs from the run's at {diff!r} "
                              f"({stored}); a resumed run takes its config from the run (leave --config and --set out)")


def resume_spec(out: Path, *, map: str | None = None, seed: int | None = None, system: str | None = None,
                n_envs: int | None = None, total_steps: int | None = None, config: Config | None = None,
                vae: Path | None = None, progress: bool = True) -> RunSpec:
    """The :class:`RunSpec` that resumes the run in ``out``: every setting
    not given (None) is the run's own (run.json, config.json); given ones
    are checked by :func:`check_resume` when training starts."""
    p = out / "run.json"
    if not p.is_file():
        raise FileNotFoundError(f"--resume: no run in {out} (no run.json)")
    meta = json.loads(p.read_text())
    if config is None:
        stored = out / "config.json"
        config = config_from_dict(recorded_config(stored), str(stored)) if stored.is_file() else load_config()
    return RunSpec(config=config, map=map if map is not None else str(meta["map_spec"]),
                   out=out, seed=seed if seed is not None else int(meta["seed"]),
                   total_steps=total_steps if total_steps is not None else meta.get("total_steps"),
                   n_envs=n_envs if n_envs is not None else meta.get("n_envs"), resume=True,
                   system=system if system is not None else str(meta.get("system", "coral")), progress=progress,
                   vae=vae)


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



class TrainingEnv(NamedTuple):
    """What :func:`training_env` builds."""

    reward: Any
    vec: CoralVecEnv
    observer: Any
    #: ``vec`` with the system's observations and action space, under SB3's
    #: episode monitor: what normalization (the caller's) wraps.
    env: VecMonitor


def training_env(cfg: Config, system: System, cur: Curriculum, world: Any, n_envs: int, step: int, seed: int,
                 vae: Any = None, threads: int | None = None) -> TrainingEnv:
    """The env PPO trains on at global ``step``: the system's reward at that
    step's stage and ``n_envs`` simulator envs with the stage's parameters,
    seeded ``seed``, seen through the system's observer and action space
    (training, and tools that replay a checkpoint's training episodes)."""
    reward = system.reward(cfg, 0)
    system.set_reward_stage(reward, cur, step)
    vec = CoralVecEnv(n_envs, reward_fn=reward, world=world, config=env_config(cfg, cur.sim_params(step), system),
                      seed=seed, threads=cfg.train.sim_threads if threads is None else threads, record=True)
    observer = system.observer(cfg, vec.layout, vae)
    acting: Any = system.observe(vec, observer)
    if cfg.ppo.action_space != DEFAULT_ACTION_SPACE:
        acting = ActionSpaceVecEnv(acting, get_action_space(cfg.ppo.action_space))
    return TrainingEnv(reward, vec, observer, VecMonitor(acting))


def train(run: RunSpec) -> Path:
    """Trains (or resumes) one run; returns the final model directory."""
    cfg = run.config
    out = run.out
    system = get_system(run.system)
    total = run.total_steps if run.total_steps is not None else cfg.train.total_steps
    if total < 1:
        raise ConfigError(f"total steps {total}: must be >= 1")
    n_envs = run.n_envs or cfg.train.n_envs
    if cfg.ppo.n_steps % n_envs:
        raise ConfigError(f"--envs {n_envs} must divide the {cfg.ppo.n_steps} steps per PPO update")
    ckpt = _latest_checkpoint(out) if run.resume else None
    if run.resume and ckpt is None:
        raise FileNotFoundError(f"--resume: no checkpoint in {out}")
    if not run.resume and (out / "run.json").exists():
        raise FileExistsError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    if ckpt is not None:
        check_resume(out, run, cfg, total, n_envs)
        if system.needs_vae and run.vae is None and (ckpt / VAE_FILE).is_file():
            run.vae = ckpt / VAE_FILE
    if system.needs_vae and run.vae is None:
        raise ConfigError(f"--system {system.name} needs --vae (a vae.pt from `coral vae train --latent "
                          f"{system.latent_dim}`)")
    if not system.needs_vae and run.vae is not None:
        raise ConfigError(f"--vae is for the camera baselines (e2e_ppo, curla_ppo), not for {system.name}")
    cur = Curriculum.from_config(cfg, total, red_light_end=system.red_light_end(cfg))

    world = load_world(run.map)
    if ckpt is not None:
        was = json.loads((out / "run.json").read_text()).get("provenance", {}).get("world_sha256")
        if was is not None and was != world_hash(world):
            raise ConfigError(f"{out}: --resume on map {run.map!r}, whose lanes or scene differ from the map the run "
                              "was started on (world_sha256 in run.json)")
    start_step = 0
    if ckpt is not None:
        state = json.loads((ckpt / STATE_FILE).read_text())
        start_step = int(state["global_step"])
        if start_step >= total:
            print(f"[coral] {out} is complete ({start_step:,} of {total:,} steps)", file=sys.stderr)
            return out / "final"
    # A checkpoint with the envs' state resumes exactly (its streams go on
    # where they were); an older one draws fresh episodes from seed + step.
    exact = ckpt is not None and has_resume_state(ckpt)
    vae = None
    if system.needs_vae:
        from coral.vae import load_vae

        assert run.vae is not None
        vae = load_vae(run.vae)
        system.check_vae(vae, run.vae)
    reward, vec, observer, monitored = training_env(cfg, system, cur, world, n_envs, start_step,
                                                    run.seed if ckpt is None or exact else run.seed + start_step, vae)
    norm: VecNormalize | None
    if ckpt is not None and (ckpt / NORMALIZE_FILE).is_file():
        norm = VecNormalize.load(str(ckpt / NORMALIZE_FILE), monitored)
        norm.training = True
        env: Any = norm
    elif cfg.ppo.normalize_obs or cfg.ppo.normalize_reward:
        norm = VecNormalize(monitored, norm_obs=cfg.ppo.normalize_obs, norm_reward=cfg.ppo.normalize_reward,
                            gamma=cfg.ppo.gamma, clip_reward=cfg.ppo.clip_reward)
        env = norm
    else:
        norm, env = None, monitored

    tb = str(out / "tb")
    if ckpt is not None:
        model = PPO.load(ckpt / MODEL_FILE, env=env, device="cpu", tensorboard_log=tb)
        if exact:
            load_resume_state(ckpt, model, vec, reward, norm)
        truncate_progress(out / "progress.csv", start_step)
        print(f"[coral] resuming {out} at step {start_step:,} (stage {cur.stage_at(start_step)})", file=sys.stderr)
    else:
        out.mkdir(parents=True, exist_ok=True)
        p = cfg.ppo
        policy: Any = "MlpPolicy"
        dist_kwargs: dict[str, Any] = {}
        if p.action_dist != "gaussian":
            from coral.systems.distributions import CoralPolicy

            policy, dist_kwargs = CoralPolicy, {"action_dist": p.action_dist}
            if p.action_dist == "squashed_gaussian":
                dist_kwargs["squash_bound"] = p.squash_bound
        model = PPO(
            policy, env, learning_rate=p.learning_rate, n_steps=p.n_steps // n_envs, batch_size=p.batch_size,
            n_epochs=p.n_epochs, gamma=p.gamma, gae_lambda=p.gae_lambda, clip_range=p.clip_range,
            ent_coef=p.ent_coef, vf_coef=p.vf_coef, max_grad_norm=p.max_grad_norm,
            target_kl=None if math.isinf(p.target_kl) else p.target_kl,
            policy_kwargs={**system.policy_kwargs(cfg, vec.layout), "log_std_init": p.log_std_init,
                           **dist_kwargs},
            tensorboard_log=tb, seed=run.seed, device="cpu",
            verbose=0,
        )
        meta = {
            "system": run.system, "seed": run.seed, "map": world.name, "map_spec": run.map, "total_steps": total,
            "n_envs": n_envs, "reward_schedule": cfg.curriculum.reward_schedule,
            "distance_schedule": cfg.curriculum.distance_schedule, "lidar_bins": system.lidar_bins(cfg),
            "vehicle_model": cfg.vehicle.model,
            "config": cfg.source, "stage_starts": list(cur.starts),
            "vae": str(run.vae) if run.vae is not None else None,
            "provenance": provenance(world, sim_threads=cfg.train.sim_threads),
        }
        atomic.write_text(out / "run.json", json.dumps(meta, indent=2) + "\n")
        if Path(cfg.source).is_file():
            shutil.copyfile(cfg.source, out / "config.toml")
        atomic.write_text(out / "config.json", json.dumps(as_dict(cfg), indent=2) + "\n")
    cb: Any = CoralCallback(run, system, cur, reward, vec, norm, world, observer)
    if cfg.ppo.exploration_prior > 0:
        from stable_baselines3.common.callbacks import CallbackList

        from coral.training.exploration import ExplorationPrior

        dt = float(cfg.vehicle.env().get("dt_s", json.loads(default_config())["vehicle"]["dt_s"]))
        # First in the list: its phase runs before the checkpoint written at the same rollout start.
        cb = CallbackList([ExplorationPrior(cfg.ppo.exploration_prior, max(1, round(cfg.ppo.exploration_prior_s / dt)),
                                            get_action_space(cfg.ppo.action_space), cfg.ppo.n_epochs,
                                            cfg.ppo.batch_size, cfg.ppo.max_grad_norm, out), cb])
    try:
        model.learn(total_timesteps=total - model.num_timesteps, callback=cb, reset_num_timesteps=False,
                    tb_log_name="ppo")
    except ValueError as e:
        # A NaN reaching a torch distribution mid-update raises its argument
        # check's ValueError: say what happened instead.
        diverged = divergence(model.policy, out, model.num_timesteps)
        if diverged is None:
            raise
        raise diverged from e
    return out / "final"
