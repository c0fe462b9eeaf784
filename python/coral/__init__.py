"""coral: CORAL (curriculum-optimized reward adaptation for LiDAR-based
goal-directed urban driving) on a fast Rust driving simulator.

The package is laid out like the pipeline, each stage a subpackage that
imports only from the stages before it::

    _sim, config, common   the compiled core, typed config (configs/), helpers
    sim                    worlds, per-step quantities, observation layout
    rewards                the stage-aware reward and the baselines' rewards
    envs                   CoralEnv (gymnasium), CoralVecEnv (SB3), top-down view
    vae                    the camera baselines' frozen encoder
    systems                CORAL, E2E PPO, CuRLA-inspired PPO; saved models
    export                 trained policies to ONNX, and playing them
    evaluation             protocol, metrics, eval runs, stage evals, reports
    training               curriculum, PPO run and callback
    viz                    replays as pictures
    studies                whole studies from a study file, as resumable jobs (local pool, Ray)
    cli                    the `coral` command

This module re-exports the core's public names and the envs.
"""

import os as _os

from coral import _sim
from coral._sim import (
    DEFAULT_PRESET,
    N_QUANTITIES,
    BatchEnv,
    ConfigError,
    CoralError,
    EpisodeError,
    InputError,
    MapError,
    NoRouteError,
    ParseError,
    World,
    __version__,
    camera_classes,
    collision_kinds,
    default_config,
    derive_seed,
    observation_layout,
    quantity_names,
    termination_reasons,
    town_presets,
)

__all__ = [
    "CAMERA_CLASSES",
    "DEFAULT_PRESET",
    "N_QUANTITIES",
    "BatchEnv",
    "CoralEnv",
    "CoralVecEnv",
    "ObservationLayout",
    "RewardFn",
    "ConfigError",
    "CoralError",
    "EpisodeError",
    "InputError",
    "MapError",
    "NoRouteError",
    "ParseError",
    "World",
    "__version__",
    "camera_classes",
    "collision_kinds",
    "default_config",
    "derive_seed",
    "observation_layout",
    "quantity_names",
    "termination_reasons",
    "town_presets",
]

#: Names of the semantic camera's classes, indexed by the pixel values of
#: ``BatchEnv.camera()`` frames.
CAMERA_CLASSES: tuple[str, ...] = tuple(camera_classes())

from coral.envs import CoralEnv, register_envs
from coral.rewards.base import RewardFn
from coral.sim.layout import ObservationLayout

register_envs()

# coral 0.1's flat module paths (coral.env, coral.train, ...) keep working
# for one release, with a DeprecationWarning naming the new place.
from coral import _compat as _compat

_compat.install()

# Thread pools do not survive fork(): a child process must not wait on
# workers that only exist in its parent.
_os.register_at_fork(after_in_child=_sim._after_fork_in_child)


def __getattr__(name: str) -> object:
    # CoralVecEnv brings stable-baselines3 and torch: imported on first use.
    if name == "CoralVecEnv":
        from coral.envs.vec_env import CoralVecEnv

        return CoralVecEnv
    raise AttributeError(f"module 'coral' has no attribute {name!r}")
