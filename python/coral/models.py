"""Loading trained policies as plain functions from observations to actions."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import numpy.typing as npt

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


def load_policy(path: str | Path, device: str = "cpu") -> PolicyFn:
    """The deterministic policy of a saved model, with its observation
    normalization applied (as during training)."""
    import pickle

    from stable_baselines3 import PPO

    d = resolve_model_dir(path)
    model = PPO.load(d / MODEL_FILE, device=device)
    norm = None
    if (d / NORMALIZE_FILE).is_file():
        with open(d / NORMALIZE_FILE, "rb") as f:
            norm = pickle.load(f)
        norm.training = False

    def policy(obs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        o = norm.normalize_obs(obs) if norm is not None else obs
        actions, _ = model.predict(o, deterministic=True)
        return np.asarray(actions, dtype=np.float32)

    return policy
