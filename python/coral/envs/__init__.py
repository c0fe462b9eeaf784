"""Environments over the Rust batch env: :class:`CoralEnv` (a
``gymnasium.Env``, registered as ``coral/Grid-v1`` ...) and
:class:`CoralVecEnv` (a stable-baselines3 ``VecEnv`` of N envs stepped in
Rust, what PPO trains on; imported when first used, so that ``import coral``
does not import stable-baselines3 and torch); :mod:`coral.envs.topdown`
draws them."""

from typing import Any

from coral.envs.gym_env import CoralEnv, register_envs

__all__ = ["CoralEnv", "CoralVecEnv", "register_envs"]


def __getattr__(name: str) -> Any:
    if name == "CoralVecEnv":
        from coral.envs.vec_env import CoralVecEnv

        return CoralVecEnv
    raise AttributeError(f"module 'coral.envs' has no attribute {name!r}")
