"""Playing an exported policy with onnxruntime: no pickle, no torch, no
stable-baselines3.

:func:`load_onnx_policy` reads a file written by ``coral export``, checks
its metadata against the graph and the running simulator, and returns an
:class:`OnnxPolicy`, which :func:`coral.evaluate.evaluate` (``coral eval
--onnx``) plays like a :class:`coral.systems.models.LoadedPolicy`.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from coral._sim import ConfigError
from coral.export import ACTION_NAMES, ACTION_OUTPUT, CAMERA_INPUT, FORMAT, OBS_INPUT, OBSERVATION_LAYOUT_VERSION, require

F32 = npt.NDArray[np.float32]


class OnnxPolicyError(ConfigError):
    """An exported policy file that cannot be played: unreadable, or its
    metadata missing, malformed or not matching the graph or simulator."""


class FramePassThrough:
    """A :class:`coral.systems.camera.FrameEncoder` that hands the frame on: its
    class ids, row-major, as float32 (exact for ids < 2**24), so the graph
    that holds the VAE encoder gets the frame and the non-image part from
    one observation row."""

    def __init__(self, height_px: int, width_px: int) -> None:
        self.hw = (height_px, width_px)
        self.dim = height_px * width_px

    def __call__(self, frames: npt.NDArray[np.uint8]) -> F32:
        return np.asarray(frames, dtype=np.float32).reshape(len(frames), self.dim)


def _meta_value(path: Path, meta: dict[str, str], key: str, kind: type | tuple[type, ...]) -> Any:
    if key not in meta:
        raise OnnxPolicyError(f"{path}: metadata lacks {key!r}; is it a file written by `coral export`?")
    try:
        value = json.loads(meta[key])
    except json.JSONDecodeError as e:
        raise OnnxPolicyError(f"{path}: metadata {key!r} is not JSON ({e.msg})") from None
    if not isinstance(value, kind):
        raise OnnxPolicyError(f"{path}: metadata {key!r} is a {type(value).__name__}, expected "
                              f"{kind.__name__ if isinstance(kind, type) else ' or '.join(k.__name__ for k in kind)}")
    return value


def _check_io(path: Path, what: str, declared: list[Any], actual: list[Any]) -> list[dict[str, Any]]:
    """The metadata's inputs or outputs, checked against the graph's."""
    ort_types = {"float32": "tensor(float)", "uint8": "tensor(uint8)"}
    names = [d.get("name") if isinstance(d, dict) else None for d in declared]
    if names != [a.name for a in actual]:
        raise OnnxPolicyError(f"{path}: metadata 'coral.{what}' names {names}, the graph has {[a.name for a in actual]}")
    for d, a in zip(declared, actual):
        shape = d.get("shape")
        if ort_types.get(d.get("dtype")) != a.type or not isinstance(shape, list) or len(shape) != len(a.shape) or \
                any(isinstance(s, int) and s != g for s, g in zip(shape[1:], a.shape[1:])):
            raise OnnxPolicyError(f"{path}: metadata 'coral.{what}' says {d['name']} is {d.get('dtype')} "
                                  f"{shape}, the graph has {a.type} {a.shape}")
    return [dict(d) for d in declared]


class OnnxPolicy:
    """An exported deterministic policy (see :mod:`coral.export.onnx`).

    Calling it maps observations ``(n, obs_dim)`` to actions ``(n, 3)``, as
    :class:`coral.systems.models.LoadedPolicy` does; ``observer`` builds them from a
    batch env and ``env_config`` holds the env keys the policy needs. For a
    camera baseline a row is [the camera frame's class ids (H*W, float32),
    the non-image part]; :meth:`act` takes the graph's inputs directly.
    """

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        ort = require("onnxruntime")
        from coral.systems import REGISTRY, AuxScales, CameraSystem, LatentObserver, Observer
        from coral.sim.layout import ObservationLayout

        self.path = p = Path(path)
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            raise FileNotFoundError(f"{p}: exported policy not found") from None
        self.sha256 = hashlib.sha256(data).hexdigest()
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own types for unreadable or invalid graphs
            raise OnnxPolicyError(f"{p}: not a readable ONNX model ({type(e).__name__}: {e})") from None
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        fmt = _meta_value(p, meta, "coral.format", str)
        if fmt != FORMAT:
            raise OnnxPolicyError(f"{p}: metadata 'coral.format' is {fmt!r}, expected {FORMAT!r}")
        self.meta: dict[str, Any] = {"coral.format": fmt}
        self.system: str = _meta_value(p, meta, "coral.system", str)
        system = REGISTRY.get(self.system)
        if system is None:
            raise OnnxPolicyError(f"{p}: metadata 'coral.system' is {self.system!r}, expected one of "
                                  f"{', '.join(REGISTRY)}")
        version = _meta_value(p, meta, "coral.observation_layout_version", int)
        if version != OBSERVATION_LAYOUT_VERSION:
            raise OnnxPolicyError(f"{p}: observation layout version {version}; this coral plays version "
                                  f"{OBSERVATION_LAYOUT_VERSION}")
        bins = _meta_value(p, meta, "coral.lidar_bins", int)
        self.lidar_bins: int | None = bins
        layout = _meta_value(p, meta, "coral.observation_layout", dict)
        self.env_config: dict[str, Any] = _meta_value(p, meta, "coral.env_config", dict)
        if layout.get("simulator") != list(ObservationLayout.for_env({**self.env_config, "lidar": {"n_bins": bins}}).fields):
            raise OnnxPolicyError(f"{p}: metadata 'coral.observation_layout' differs from this simulator's "
                                  f"observation layout for {bins} LiDAR bins and the observation options of "
                                  f"'coral.env_config' (coral.ObservationLayout.for_env)")
        box = _meta_value(p, meta, "coral.action_box", dict)
        if box.get("names") != list(ACTION_NAMES) or len(box.get("low") or []) != 3 or len(box.get("high") or []) != 3:
            raise OnnxPolicyError(f"{p}: metadata 'coral.action_box' must give names {list(ACTION_NAMES)} and three "
                                  f"low and high values, got {box}")
        self.inputs = _check_io(p, "inputs", _meta_value(p, meta, "coral.inputs", list), self.session.get_inputs())
        self.outputs = _check_io(p, "outputs", _meta_value(p, meta, "coral.outputs", list), self.session.get_outputs())
        if [o["name"] for o in self.outputs] != [ACTION_OUTPUT]:
            raise OnnxPolicyError(f"{p}: metadata 'coral.outputs' must be the one output {ACTION_OUTPUT!r}")
        self.camera: dict[str, Any] | None = None
        self.observer: Observer | None = None
        self._pass: FramePassThrough | None = None
        if not isinstance(system, CameraSystem):
            expected = [OBS_INPUT]
        else:
            expected = [CAMERA_INPUT, OBS_INPUT]
            cam = _meta_value(p, meta, "coral.camera", dict)
            try:
                self._pass = FramePassThrough(int(cam["height_px"]), int(cam["width_px"]))
                self.n_classes = len(cam["classes"])
            except (KeyError, TypeError, ValueError):
                raise OnnxPolicyError(f"{p}: metadata 'coral.camera' needs height_px, width_px and classes, "
                                      f"got {cam}") from None
            self.camera = cam
            raw = _meta_value(p, meta, "coral.aux_scales", (dict, type(None)))
            try:
                scales = AuxScales(**raw) if raw is not None else None
            except TypeError:
                raise OnnxPolicyError(f"{p}: metadata 'coral.aux_scales' {raw} does not name speed_mps, "
                                      "lane_offset_m and lane_heading_deg") from None
            try:
                self.observer = LatentObserver(self.system, system.aux, None, ObservationLayout.for_bins(bins),
                                               scales, encoder=self._pass)
            except ConfigError as e:
                raise OnnxPolicyError(f"{p}: {e}") from None
        if [i["name"] for i in self.inputs] != expected:
            raise OnnxPolicyError(f"{p}: a {self.system} policy takes inputs {expected}, metadata 'coral.inputs' "
                                  f"names {[i['name'] for i in self.inputs]}")
        self.obs_dim = int(self.inputs[-1]["shape"][1])
        if self.observer is not None and self.observer.dim - self.observer.latent != self.obs_dim:
            raise OnnxPolicyError(f"{p}: input {OBS_INPUT!r} has {self.obs_dim} values; the {self.system} observer "
                                  f"builds {self.observer.dim - self.observer.latent}")
        for key in meta:
            if key.startswith("coral."):
                self.meta[key] = json.loads(meta[key])

    def act(self, obs: F32, camera: npt.NDArray[np.uint8] | None = None) -> F32:
        """Actions ``(n, 3)`` of the graph's inputs: ``obs`` (CORAL: the
        simulator's vector; a baseline: the non-image part) and, for a
        camera baseline, ``camera`` ``(n, H, W)`` class ids."""
        feed: dict[str, Any] = {OBS_INPUT: np.ascontiguousarray(obs, dtype=np.float32)}
        if self._pass is not None:
            if camera is None:
                raise ConfigError(f"{self.path}: a {self.system} policy needs the camera frame")
            ids = np.asarray(camera)
            if ids.ndim != 3 or ids.shape[1:] != self._pass.hw:
                raise ConfigError(f"{self.path}: camera frames must have shape (n, {self._pass.hw[0]}, "
                                  f"{self._pass.hw[1]}), got {ids.shape}")
            if ids.size and (ids.min() < 0 or ids.max() >= self.n_classes):
                raise ConfigError(f"{self.path}: camera class ids {ids.min()}..{ids.max()}; valid ids are "
                                  f"0..{self.n_classes - 1}")
            feed[CAMERA_INPUT] = np.ascontiguousarray(ids, dtype=np.uint8)
        if feed[OBS_INPUT].ndim != 2 or feed[OBS_INPUT].shape[1] != self.obs_dim:
            raise ConfigError(f"{self.path}: {OBS_INPUT!r} must have shape (n, {self.obs_dim}), "
                              f"got {feed[OBS_INPUT].shape}")
        (actions,) = self.session.run([ACTION_OUTPUT], feed)
        return np.asarray(actions, dtype=np.float32)

    def __call__(self, obs: F32) -> F32:
        if self._pass is None:
            return self.act(obs)
        k = self._pass.dim
        frames = obs[:, :k].astype(np.uint8).reshape(len(obs), *self._pass.hw)
        return self.act(obs[:, k:], frames)


def load_onnx_policy(path: str | Path, threads: int = 1) -> OnnxPolicy:
    """The exported policy in ``path`` (``coral export``), on onnxruntime's
    CPU provider with ``threads`` intra-op threads (0: onnxruntime's
    default). Loads no pickle and imports neither torch nor
    stable-baselines3."""
    return OnnxPolicy(path, threads)
