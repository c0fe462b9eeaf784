"""What a system is: the :class:`System` interface every system of the
comparison implements, the :class:`Observer` that builds its policy
observations from the batch env, and what a saved model carries so that it
can be played again (``system.json``).

A system fixes what the policy sees, which reward it learns from, its
network and what the environment must provide (LiDAR bins, the camera,
extra terminations). Everything else — env, route planner, 26-value route
block, distance curriculum, termination tolerances, PPO hyperparameters,
budget, evaluation — is shared, so the per-stage table compares like with
like. Training, evaluation and the CLI ask a system object; none of them
branches on a system's name.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol


from coral._sim import ConfigError
from coral.envs.actions import DEFAULT_ACTION_SPACE
from coral.envs.observed import Observer
from coral.rewards.base import RewardFn
from coral.sim.layout import ObservationLayout

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv

if TYPE_CHECKING:
    from coral.config import Config

#: The file, next to model.zip, that says which system a model is and how
#: to build its observations.
SYSTEM_FILE = "system.json"
#: The frozen VAE, copied next to every saved model of a camera baseline.
VAE_FILE = "vae.pt"


class StageClock(Protocol):
    """Where the curriculum is at a global step (what
    :class:`coral.training.curriculum.Curriculum` answers)."""

    def stage_at(self, step: int) -> int: ...

    def reward_stage(self, step: int) -> int: ...

    def rule_ramp(self, step: int) -> float: ...


@dataclass
class ModelSystem:
    """What a saved model needs to be played: its system, observer (None:
    the simulator's vector as it is) and env config."""

    system: str
    lidar_bins: int | None
    env_config: dict[str, Any]
    observer: Observer | None
    #: What the policy's actions are (:mod:`coral.envs.actions`).
    action_space: str = DEFAULT_ACTION_SPACE


class System:
    """One system of the comparison. Subclasses set the class attributes and
    override what differs; the defaults are CORAL-like (the simulator's
    observation vector, no VAE)."""

    #: Name in run.json, system.json and ``coral train --system``.
    name: str = ""
    #: Row label in the paper's tables.
    display_name: str = ""
    #: Latent size of the frozen VAE it observes through (None: no VAE).
    latent_dim: int | None = None

    @property
    def needs_vae(self) -> bool:
        return self.latent_dim is not None

    # -- environment ------------------------------------------------------------

    def lidar_bins(self, cfg: Config) -> int:
        """LiDAR bins of the system's env."""
        return cfg.train.lidar_bins

    def env_config(self, cfg: Config) -> dict[str, Any]:
        """Env config keys the system adds to the shared ones."""
        return {}

    def model_env(self, cfg: Config) -> dict[str, Any]:
        """Every env key a model of this system is trained and played with:
        the shared vehicle model and :meth:`env_config`."""
        own = self.env_config(cfg)
        return {**own, "vehicle": {**cfg.vehicle.env(), **own.get("vehicle", {})}}

    def red_light_end(self, cfg: Config) -> bool:
        """Whether its training episodes end on a red light run (a system
        that does not see the lights cannot be asked to stop for them)."""
        return False

    # -- learning ---------------------------------------------------------------

    def reward(self, cfg: Config, stage: int) -> RewardFn:
        """The reward (a :class:`coral.rewards.base.RewardFn` with
        ``set_stage``, ``terms``, ``last_terms`` and ``finished_terms``)."""
        raise NotImplementedError

    def set_reward_stage(self, reward: Any, cur: StageClock, step: int) -> None:
        """Moves ``reward`` to the curriculum's state at ``step``."""
        reward.set_stage(cur.stage_at(step))

    def policy_kwargs(self, cfg: Config, layout: ObservationLayout) -> dict[str, Any]:
        """``policy_kwargs`` of ``PPO("MlpPolicy", ...)``."""
        raise NotImplementedError

    # -- observations -----------------------------------------------------------

    def check_vae(self, vae: Any, source: str | Path) -> None:
        """Refuses a VAE this system cannot observe through (``source``
        names it in the error)."""
        if not self.needs_vae:
            raise ConfigError(f"{source}: {self.name} observes no VAE")

    def observer(self, cfg: Config, layout: ObservationLayout, vae: Any | None) -> Observer:
        """The policy observations during training."""
        raise NotImplementedError

    def observe(self, vec: VecEnv, observer: Observer) -> VecEnv:
        """The VecEnv PPO trains on: ``vec`` with the observer's observations."""
        from coral.envs.vec_env import ObservedVecEnv

        return ObservedVecEnv(vec, observer)

    # -- saved models -----------------------------------------------------------

    def model_doc(self, cfg: Config) -> dict[str, Any]:
        """System-specific keys of ``system.json``."""
        return {}

    def write_model_files(self, dest: Path, cfg: Config, vae_path: Path | None) -> None:
        """``system.json`` (and the VAE) into a model directory being written."""
        doc: dict[str, Any] = {"system": self.name, "lidar_bins": self.lidar_bins(cfg),
                               "env_config": self.model_env(cfg), "action_space": cfg.ppo.action_space,
                               **self.model_doc(cfg)}
        if vae_path is not None:
            shutil.copyfile(vae_path, dest / VAE_FILE)
            doc["vae"] = VAE_FILE
        (dest / SYSTEM_FILE).write_text(json.dumps(doc, indent=2) + "\n")

    def played(self, model_dir: Path, doc: dict[str, Any]) -> ModelSystem:
        """How to play a model saved with ``system.json`` = ``doc``."""
        return ModelSystem(self.name, int(doc.get("lidar_bins", 64)), played_env(doc), None,
                           str(doc.get("action_space", DEFAULT_ACTION_SPACE)))

    def playing(self, cfg: Config, observer: Observer) -> ModelSystem:
        """How to play the policy being trained (stage evaluations)."""
        return ModelSystem(self.name, self.lidar_bins(cfg), self.model_env(cfg), observer, cfg.ppo.action_space)


#: The vehicle of models saved before ``system.json`` named one: they were
#: all trained on the kinematic car.
LEGACY_VEHICLE_MODEL = "kinematic"


def played_env(doc: dict[str, Any] | None) -> dict[str, Any]:
    """The env keys a saved model is played with (its ``system.json``'s,
    the vehicle model defaulting to :data:`LEGACY_VEHICLE_MODEL`)."""
    env = dict((doc or {}).get("env_config") or {})
    env["vehicle"] = {"model": LEGACY_VEHICLE_MODEL, **dict(env.get("vehicle") or {})}
    return env


def read_system_doc(model_dir: Path) -> dict[str, Any] | None:
    """``system.json`` of a model directory (None: a CORAL model saved
    before the baselines existed)."""
    p = model_dir / SYSTEM_FILE
    if not p.is_file():
        return None
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ConfigError(f"{p}: not JSON ({e.msg})") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{p}: expected a JSON object")
    return doc
