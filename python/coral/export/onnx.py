"""``coral export``: a saved model as one self-describing ONNX graph.

The graph computes what :class:`coral.models.LoadedPolicy` computes:

1. (camera baselines) the frozen VAE's latent mean of the camera frame,
   one-hot encoded inside the graph from ``camera`` ``(n, H, W)`` uint8 class
   ids, joined to ``obs`` (the non-image part: auxiliary state, route block);
2. VecNormalize's observation normalization as ``normalize_obs`` does it:
   ``clip((obs - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)`` in
   float64, then float32;
3. the actor's deterministic action as ``predict(deterministic=True)``
   gives it: the Gaussian's mean clipped to the action box
   (stable-baselines3 clips, it does not squash; its export example leaves
   the clip out), or a bounded distribution's scaled to it
   (:func:`coral.systems.distributions.deterministic_box_actions`);
4. for a policy on another action space than the simulator's
   (``ppo.action_space``), the mapping to steer, throttle and brake
   (:mod:`coral.envs.actions`).

Everything needed to play the file is in its ``metadata_props`` (JSON
values, see :data:`coral.export.METADATA_KEYS`).

Exporting loads the model with ``PPO.load`` and ``vecnormalize.pkl``, which
unpickle: export only models you trust. The file written runs no Python.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, cast

import numpy as np

from coral.envs.actions import ACTION_SPACES, DEFAULT_ACTION_SPACE
from coral.export import (ACTION_NAMES, ACTION_OUTPUT, CAMERA_INPUT, FORMAT, OBS_INPUT, OBSERVATION_LAYOUT_VERSION,
                          require)

#: ONNX operator set of the exported graphs (onnxruntime >= 1.14 runs it).
OPSET = 17


def _actor_module(policy: Any, vae: Any | None) -> Any:
    """The torch module exported: (camera,) obs -> clipped mean actions."""
    import torch
    from torch import nn

    from coral.systems.distributions import action_box, deterministic_box_actions

    sb3 = policy.model.policy
    norm = policy.norm
    low, high = action_box(sb3)
    linear, folded = (torch.as_tensor(m) for m in policy.action_space.matrices())

    normalize = norm is not None and bool(norm.norm_obs)
    if normalize:
        # float64, as VecNormalize keeps its statistics and computes.
        mean = torch.as_tensor(np.asarray(norm.obs_rms.mean, dtype=np.float64))
        std = torch.as_tensor(np.sqrt(np.asarray(norm.obs_rms.var, dtype=np.float64) + float(norm.epsilon)))
        clip_obs = float(norm.clip_obs)
    classes = torch.arange(vae.n_classes if vae is not None else 0, dtype=torch.int64).view(1, -1, 1, 1)

    class Actor(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.sb3: Any = sb3
            self.vae: Any = vae

        def latent(self, camera: torch.Tensor) -> torch.Tensor:
            x = (camera.to(torch.int64).unsqueeze(1) == classes).to(torch.float32)
            out: torch.Tensor = self.vae.mu(self.vae.encoder(x).flatten(1))
            return out

        def act(self, obs: torch.Tensor) -> torch.Tensor:
            if normalize:
                obs = torch.clamp((obs.to(torch.float64) - mean) / std, -clip_obs, clip_obs).to(torch.float32)
            features = self.sb3.extract_features(obs, self.sb3.pi_features_extractor)
            a = deterministic_box_actions(self.sb3, self.sb3.mlp_extractor.forward_actor(features), low, high)
            if policy.action_space.name == DEFAULT_ACTION_SPACE:
                return a
            return a @ linear + torch.abs(a) @ folded

    class CameraActor(Actor):
        def forward(self, camera: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
            return self.act(torch.cat([self.latent(camera), obs], dim=1))

    class VectorActor(Actor):
        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            return self.act(obs)

    return (CameraActor if vae is not None else VectorActor)().eval()


def _metadata(policy: Any, model_dir: Path, bins: int) -> dict[str, Any]:
    """The metadata_props of the file, before JSON encoding."""
    from coral import __version__
    from coral.sim.layout import ObservationLayout
    from coral.common.atomic import file_sha256
    from coral.systems.models import MODEL_FILE

    layout = ObservationLayout.for_env({**policy.env_config, "lidar": {"n_bins": bins}})
    obs_ = policy.observer
    inputs: list[dict[str, Any]] = []
    camera = None
    parts: list[dict[str, Any]]
    if obs_ is None:
        parts = [{"name": "simulator", "offset": 0, "count": layout.dim}]
        inputs.append({"name": OBS_INPUT, "dtype": "float32", "shape": ["n", layout.dim]})
    else:
        vae = obs_.vae
        h, w = vae.image_hw
        camera = {"height_px": h, "width_px": w, "classes": list(vae.classes), "latent_dim": int(vae.latent_dim)}
        parts = [{"name": name, "count": 1} for name in obs_.aux]
        parts.append({"name": "route", "offset": obs_.route.start, "count": obs_.route.stop - obs_.route.start})
        inputs.append({"name": CAMERA_INPUT, "dtype": "uint8", "shape": ["n", h, w]})
        inputs.append({"name": OBS_INPUT, "dtype": "float32", "shape": ["n", obs_.dim - obs_.latent]})
    norm = policy.norm
    normalization: dict[str, Any] = {"kind": "none"}
    if norm is not None and norm.norm_obs:
        normalization = {"kind": "vecnormalize", "epsilon": float(norm.epsilon), "clip_obs": float(norm.clip_obs),
                         "baked_in": True}
    sim = ACTION_SPACES[DEFAULT_ACTION_SPACE]  # the graph's output, whatever the policy acts on
    scales = getattr(obs_, "scales", None)
    return {
        "coral.format": FORMAT,
        "coral.system": policy.system,
        "coral.observation_layout_version": OBSERVATION_LAYOUT_VERSION,
        # The simulator's vector (coral.observation_layout(lidar_bins)) and
        # which of its parts, in order, make the `obs` input.
        "coral.observation_layout": {"simulator": list(layout.fields), "obs": parts},
        "coral.lidar_bins": bins,
        "coral.env_config": {**policy.env_config, "lidar": {"n_bins": bins}},
        "coral.aux_scales": None if scales is None else dict(scales.__dict__),
        "coral.camera": camera,
        "coral.inputs": inputs,
        "coral.outputs": [{"name": ACTION_OUTPUT, "dtype": "float32", "shape": ["n", len(ACTION_NAMES)]}],
        "coral.action_box": {"names": list(ACTION_NAMES), "low": list(sim.low), "high": list(sim.high)},
        # The policy's own actions, mapped to the simulator's inside the graph.
        "coral.action_space": policy.action_space.name,
        "coral.obs_normalization": normalization,
        "coral.source": {"model_sha256": file_sha256(model_dir / MODEL_FILE), "coral_version": __version__},
    }


def export_onnx(model_dir: str | Path, out: str | Path, lidar_bins: int | None = None) -> dict[str, Any]:
    """Writes the deterministic policy of a saved model (run or checkpoint
    directory) to ``out`` as ONNX; returns the metadata written.

    ``lidar_bins``: the env's LiDAR bins where the model directory has no
    system.json (CORAL models saved before the baselines existed).

    Loads the model with ``PPO.load`` and unpickles ``vecnormalize.pkl``:
    that runs code stored in the files, so export only models you trust.
    """
    onnx = require("onnx")
    import io
    import warnings

    import torch

    from coral._sim import ConfigError
    from coral.systems.models import load_policy, resolve_model_dir

    d = resolve_model_dir(model_dir)
    policy = load_policy(d)
    bins = policy.lidar_bins if policy.lidar_bins is not None else lidar_bins
    if bins is None:
        raise ConfigError(f"{d}: no system.json says the model's LiDAR bins; pass them (--lidar-bins)")
    meta = _metadata(policy, d, bins)
    vae = policy.observer.vae if policy.observer is not None else None
    module = _actor_module(policy, vae)
    inputs = meta["coral.inputs"]
    dummy = tuple(torch.zeros([2, *spec["shape"][1:]], dtype=getattr(torch, spec["dtype"])) for spec in inputs)
    names = [spec["name"] for spec in inputs]
    buf = io.BytesIO()
    # The TorchScript exporter: the newer torch.export-based one needs
    # onnxscript, which coral does not depend on; its deprecation warning is
    # not the user's to act on.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(module, dummy, cast(Any, buf), input_names=names, output_names=[ACTION_OUTPUT],
                          dynamic_axes={k: {0: "n"} for k in (*names, ACTION_OUTPUT)}, opset_version=OPSET,
                          dynamo=False)
    graph = onnx.load_from_string(buf.getvalue())
    graph.doc_string = f"coral {policy.system} policy: {', '.join(names)} -> {ACTION_OUTPUT} ({', '.join(ACTION_NAMES)})"
    for key, value in meta.items():
        entry = graph.metadata_props.add()
        entry.key = key
        entry.value = json.dumps(value)
    onnx.checker.check_model(graph)
    from coral.common.atomic import write_bytes

    write_bytes(Path(out), graph.SerializeToString())
    return meta
