"""Loading trained policies as plain functions from observations to actions."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np
import numpy.typing as npt

from coral.envs.actions import DEFAULT_ACTION_SPACE, get_action_space
from coral.systems.base import ModelSystem, played_env, read_system_doc

#: Maps a batch of observations (n, obs_dim) to deterministic actions (n, 3).
PolicyFn = Callable[[npt.NDArray[np.float32]], npt.NDArray[np.float32]]

MODEL_FILE = "model.zip"
NORMALIZE_FILE = "vecnormalize.pkl"


def resolve_model_dir(path: str | Path) -> Path:
    """A run directory (its `final/` model), or a directory holding
    `model.zip` (a checkpoint)."""
    p = Path(path)
    for cand in (p, p / "final"):
        if (cand / MODEL_FILE).is_file():
            return cand
    raise FileNotFoundError(f"no {MODEL_FILE} in {p} or {p / 'final'}")


class LoadedPolicy:
    """A saved model's deterministic policy, with its observation
    normalization applied (as during training).

    Calling it maps observations ``(n, obs_dim)`` to the simulator's actions
    ``(n, 3)`` (through the model's action space, ``ppo.action_space``).
    ``observer`` builds those observations from a batch env (``None``: the
    simulator's vector, CORAL) and ``env_config`` holds the env keys the
    model's system needs (see :mod:`coral.systems`); :func:`coral.evaluation.protocol.
    evaluate` and ``coral render`` use both.
    """

    def __init__(self, model: Any, norm: Any, system: Any) -> None:
        self.model = model
        self.norm = norm
        self.system: str = system.system
        self.observer = system.observer
        self.lidar_bins: int | None = system.lidar_bins
        self.env_config: dict[str, Any] = dict(system.env_config)
        #: The policy's actions, mapped to the simulator's by ``__call__``.
        self.action_space = get_action_space(system.action_space)
        if system.lidar_bins is not None:
            self.env_config["lidar"] = {"n_bins": system.lidar_bins}

    def __call__(self, obs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        o = self.norm.normalize_obs(obs) if self.norm is not None else obs
        actions, _ = self.model.predict(o, deterministic=True)
        a = np.asarray(actions, dtype=np.float32)
        return a if self.action_space.name == DEFAULT_ACTION_SPACE else self.action_space.to_sim(a)


def load_policy(path: str | Path, device: str = "cpu") -> LoadedPolicy:
    """The deterministic policy of a saved model (a run directory or a
    checkpoint directory).

    Security: ``PPO.load`` and ``vecnormalize.pkl`` unpickle, and unpickling
    runs whatever code the files hold; load only models you trust. A policy
    exported by ``coral export`` plays without pickle
    (:func:`coral.export.runtime.load_onnx_policy`)."""
    import pickle

    from stable_baselines3 import PPO

    d = resolve_model_dir(path)
    model = PPO.load(d / MODEL_FILE, device=device)
    norm = None
    if (d / NORMALIZE_FILE).is_file():
        with open(d / NORMALIZE_FILE, "rb") as f:
            norm = pickle.load(f)
        norm.training = False
    return LoadedPolicy(model, norm, load_model_system(d))


def load_model_system(model_dir: Path) -> ModelSystem:
    """How to play the model in ``model_dir``, from its ``system.json`` (a
    directory without one holds a CORAL model saved before the baselines
    existed)."""
    from coral.systems import get_system

    doc = read_system_doc(model_dir)
    if doc is None:
        return ModelSystem("coral", None, played_env(None), None)
    return get_system(str(doc.get("system"))).played(model_dir, doc)
