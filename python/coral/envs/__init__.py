"""Environments over the Rust batch env: :class:`CoralEnv` (a
``gymnasium.Env``, registered as ``coral/Grid-v1`` ...) and
:class:`CoralVecEnv` (a stable-baselines3 ``VecEnv`` of N envs stepped in
Rust, what PPO trains on); :mod:`coral.envs.topdown` draws them."""

from coral.envs.gym_env import CoralEnv, register_envs
from coral.envs.vec_env import CoralVecEnv

__all__ = ["CoralEnv", "CoralVecEnv", "register_envs"]
