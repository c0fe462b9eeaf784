"""Exact resume: what a checkpoint holds besides model.zip and
vecnormalize.pkl so that a run killed at any moment and resumed from its
newest checkpoint ends exactly where the uninterrupted run ends.

Checkpoints are taken at rollout boundaries (the update done, the next
rollout not begun; the rollout buffer is empty there), so the state is:

* every env: its stream position, its current episode and the actions
  applied since it began, from which the simulator rebuilds the exact state
  by replaying them (deterministic; no simulator state is serialized), with
  the curriculum stages in force during the episode;
* the reward's per-env counters (idle steps, previous action, ...);
* VecNormalize's per-env discounted returns (its pickle leaves them out);
* PPO's last observation and episode-start flags;
* the torch, numpy and Python RNG states (PPO's action sampling and
  minibatch shuffling).

``resume.json`` holds the JSON part, ``resume.npz`` the arrays; a
checkpoint without them (written before this existed) resumes with fresh
episodes, as before.
"""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

import numpy as np

from coral.rewards.base import load_reward_state, reward_state

RESUME_JSON = "resume.json"
RESUME_NPZ = "resume.npz"
FORMAT = 1


def save_resume_state(dest: Path, model: Any, vec: Any, reward: Any, norm: Any) -> None:
    """Writes resume.json and resume.npz into a checkpoint being written."""
    import torch

    snap = vec.snapshot()
    arrays: dict[str, np.ndarray] = {f"actions/{i}": a for i, a in enumerate(snap["actions"])}
    arrays.update({f"reward/{k}": v for k, v in reward_state(reward).items()})
    arrays["ppo/last_obs"] = np.asarray(model._last_obs)
    arrays["ppo/last_episode_starts"] = np.asarray(model._last_episode_starts)
    if norm is not None:
        arrays["norm/returns"] = np.asarray(norm.returns)
    arrays["rng/torch"] = torch.get_rng_state().numpy()
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    arrays["rng/numpy_keys"] = np.asarray(keys)
    doc = {
        "format": FORMAT,
        "started": snap["started"],
        "episodes": snap["episodes"],
        "stages": snap["stages"],
        "numpy_rng": {"kind": kind, "pos": int(pos), "has_gauss": int(has_gauss), "gauss": float(gauss)},
        "python_rng": _jsonable(random.getstate()),
    }
    np.savez(dest / RESUME_NPZ, **arrays)  # type: ignore[arg-type]  # keys are array names
    (dest / RESUME_JSON).write_text(json.dumps(doc) + "\n")


def has_resume_state(ckpt: Path) -> bool:
    return (ckpt / RESUME_JSON).is_file() and (ckpt / RESUME_NPZ).is_file()


def load_resume_state(ckpt: Path, model: Any, vec: Any, reward: Any, norm: Any) -> None:
    """Puts back what :func:`save_resume_state` wrote; call after the model
    is loaded (loading reseeds the RNGs) and right before learning goes on."""
    import torch

    doc = json.loads((ckpt / RESUME_JSON).read_text())
    if doc.get("format") != FORMAT:
        raise ValueError(f"{ckpt / RESUME_JSON}: format {doc.get('format')!r}, this coral reads {FORMAT}")
    with np.load(ckpt / RESUME_NPZ) as z:
        arrays = {k: z[k] for k in z.files}
    n = len(doc["started"])
    vec.restore({"started": doc["started"], "episodes": doc["episodes"], "stages": doc["stages"],
                 "actions": [arrays[f"actions/{i}"] for i in range(n)]})
    load_reward_state(reward, {k.removeprefix("reward/"): v for k, v in arrays.items() if k.startswith("reward/")})
    model._last_obs = arrays["ppo/last_obs"]
    model._last_episode_starts = arrays["ppo/last_episode_starts"]
    if norm is not None and "norm/returns" in arrays:
        norm.returns = arrays["norm/returns"]
    torch.set_rng_state(torch.from_numpy(arrays["rng/torch"]))
    r = doc["numpy_rng"]
    np.random.set_state((r["kind"], arrays["rng/numpy_keys"], r["pos"], r["has_gauss"], r["gauss"]))
    random.setstate(_tuples(doc["python_rng"]))


def _jsonable(x: Any) -> Any:
    return [_jsonable(v) for v in x] if isinstance(x, (tuple, list)) else x


def _tuples(x: Any) -> Any:
    return tuple(_tuples(v) for v in x) if isinstance(x, list) else x
