"""What the two camera baselines share: a frozen VAE's latent of the
semantic front camera, auxiliary vehicle state and the 26-value route block
as the observation ("Baseline methods"); separate policy and value MLPs;
an env with the camera, no LiDAR histogram, and no traffic-rule values
(the observation takes only the route stream of the simulator's vector).

An observer turns the batch env's current arrays into policy observations.
For an env whose episode just ended, the simulator has already started the
next one: its camera frame, telemetry and route block are those of the new
start state, but the quantity row (lane offset, lane heading error) is the
finished step's. The start state lies on the route's first waypoint, on
its lane's centreline and along it, so the lane values of a fresh episode
are 0 (checked by tests/test_systems.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, Sequence

import numpy as np
import numpy.typing as npt

from coral._sim import BatchEnv, ConfigError, InputError
from coral.common.batches import in_fixed_batches
from coral.sim.layout import ObservationLayout
from coral.sim.quantities import QUANTITY
from coral.envs.observed import F32
from coral.systems.base import VAE_FILE, ModelSystem, Observer, System

if TYPE_CHECKING:
    from coral.config import Config

#: Auxiliary state a camera observer can append, by name.
AUX_FIELDS = ("steer", "throttle", "speed_mps", "speed_norm", "lane_offset_norm", "lane_heading_norm")
#: The ones that need :class:`AuxScales`.
NORMALIZED = ("speed_norm", "lane_offset_norm", "lane_heading_norm")


@dataclass(frozen=True)
class AuxScales:
    """Normalizers of the E2E auxiliary state (the reward's own limits, so
    1.0 is where the reward reaches 0)."""

    speed_mps: float
    lane_offset_m: float
    lane_heading_deg: float


class FrameEncoder(Protocol):
    """The image part of a camera baseline's observation: ``(n, H, W)``
    class-id frames -> ``(n, dim)`` float32."""

    dim: int

    def __call__(self, frames: npt.NDArray[np.uint8]) -> F32: ...


class VaeEncoder:
    """The frozen VAE's latent mean (the baselines' observation)."""

    def __init__(self, vae: Any) -> None:
        from coral.vae import encode

        self.vae = vae
        self._encode = encode
        self.dim = int(vae.latent_dim)

    def __call__(self, frames: npt.NDArray[np.uint8]) -> F32:
        k = len(self.vae.classes)
        if frames.size and int(frames.max()) >= k:
            # A VAE trained before a class was added (``pedestrian``, id 11)
            # has one input channel per class it knew: it still encodes
            # frames without the new class (old VAEs load and run as they
            # did), but cannot encode one that shows it.
            from coral.vae import camera_classes

            names = camera_classes()
            c = int(frames.max())
            name = names[c] if c < len(names) else f"id {c}"
            raise InputError(f"the camera shows class {name!r} (id {c}), which this VAE does not know: it was trained on "
                             f"{k} classes {list(self.vae.classes)}; retrain it on frames with that class "
                             f"(or turn off what draws it, e.g. traffic.pedestrians_per_km = 0)")
        # In batches of one size, so that a frame's latent is the same in
        # every batch it is encoded in (see in_fixed_batches).
        return in_fixed_batches(lambda f: self._encode(self.vae, f), frames)


class LatentObserver:
    """A camera baseline: [VAE mean of the camera frame, auxiliary vehicle
    state, route block].

    ``encoder`` replaces the VAE for the image part (``vae`` may then be
    None): :mod:`coral.export.runtime` passes the frames themselves to an
    ONNX graph that holds the encoder, with the rest built here as in
    training.
    """

    def __init__(self, system: str, aux: Sequence[str], vae: Any, layout: ObservationLayout,
                 scales: AuxScales | None = None, encoder: FrameEncoder | None = None) -> None:
        if layout.n_lidar != 0:
            raise ConfigError(f"{system}: the baselines run without LiDAR (lidar.n_bins 0), got {layout.n_lidar}")
        unknown = sorted(set(aux) - set(AUX_FIELDS))
        if unknown:
            raise ConfigError(f"{system}: unknown auxiliary state {unknown[0]!r}; known: {', '.join(AUX_FIELDS)}")
        if any(a in NORMALIZED for a in aux) and scales is None:
            raise ConfigError(f"{system} needs the auxiliary-state normalizers (AuxScales)")
        self.system = system
        self.vae = vae
        self.encoder: FrameEncoder = encoder if encoder is not None else VaeEncoder(vae)
        self.aux = tuple(aux)
        self.scales = scales
        self.route = layout.stream("route")
        self.speed = layout.field("speed").start
        self.steer = layout.field("steer").start
        self.throttle = layout.field("throttle").start
        self.speed_scale = float(next(f["scale"] for f in layout.fields if f["name"] == "speed"))
        self.latent = self.encoder.dim
        self.dim = self.latent + len(self.aux) + (self.route.stop - self.route.start)

    def __call__(self, sim: BatchEnv, rows: Sequence[int] | None = None, terminal: bool = False) -> F32:
        idx = np.arange(sim.n_envs) if rows is None else np.asarray(list(rows), dtype=np.int64)
        frames = sim.terminal_camera() if terminal else sim.camera()
        obs = sim.terminal_obs() if terminal else sim.obs()
        q = sim.quantities()
        out = np.empty((len(idx), self.dim), dtype=np.float32)
        if len(idx) == 0:
            return out
        out[:, : self.latent] = self.encoder(frames[idx])
        o = obs[idx]
        speed = o[:, self.speed] * self.speed_scale
        lane_off = q[idx, QUANTITY["lane_offset"]].astype(np.float32)
        lane_head = q[idx, QUANTITY["lane_heading_error"]].astype(np.float32)
        if not terminal:
            # A fresh episode's first state: on its lane's centre, along it.
            fresh = sim.done()[idx] != 0
            lane_off = np.where(fresh, 0.0, lane_off)
            lane_head = np.where(fresh, 0.0, lane_head)
        cols: dict[str, npt.NDArray[Any]] = {"steer": o[:, self.steer], "throttle": o[:, self.throttle],
                                              "speed_mps": speed}
        if self.scales is not None:
            s = self.scales
            cols["speed_norm"] = speed / s.speed_mps
            cols["lane_offset_norm"] = lane_off / s.lane_offset_m
            cols["lane_heading_norm"] = np.degrees(lane_head) / s.lane_heading_deg
        for j, name in enumerate(self.aux):
            out[:, self.latent + j] = cols[name]
        out[:, self.latent + len(self.aux):] = o[:, self.route]
        return out


class CameraSystem(System):
    """A camera baseline. Subclasses set ``name``, ``display_name``,
    ``latent_dim`` and ``aux`` and give their reward and episode ends."""

    #: Auxiliary vehicle state, in observation order (names in AUX_FIELDS).
    aux: tuple[str, ...] = ()

    def lidar_bins(self, cfg: Config) -> int:
        return 0

    def env_config(self, cfg: Config) -> dict[str, Any]:
        return {"camera": {"enabled": True}, **self.episode_ends(cfg)}

    def episode_ends(self, cfg: Config) -> dict[str, Any]:
        """The baseline's own termination keys (its original's)."""
        return {}

    def aux_scales(self, cfg: Config) -> AuxScales | None:
        return None

    def policy_kwargs(self, cfg: Config, layout: ObservationLayout) -> dict[str, Any]:
        """Separate policy and value MLPs (500 -> 300, ReLU), as in the
        baselines' originals."""
        from torch import nn

        net = list(cfg.baselines.net_arch)
        return {"net_arch": {"pi": net, "vf": net}, "activation_fn": nn.ReLU}

    def check_vae(self, vae: Any, source: str | Path) -> None:
        if int(vae.latent_dim) != self.latent_dim:
            raise ConfigError(f"--vae {source}: latent size {vae.latent_dim}, {self.name} uses {self.latent_dim}")

    def observer(self, cfg: Config, layout: ObservationLayout, vae: Any | None) -> Observer:
        if vae is None:
            raise ConfigError(f"{self.name} needs its frozen VAE (latent {self.latent_dim})")
        return LatentObserver(self.name, self.aux, vae, layout, self.aux_scales(cfg))

    def model_doc(self, cfg: Config) -> dict[str, Any]:
        scales = self.aux_scales(cfg)
        return {"aux_scales": None if scales is None else scales.__dict__}

    def played(self, model_dir: Path, doc: dict[str, Any]) -> ModelSystem:
        from coral.vae import load_vae

        base = super().played(model_dir, doc)
        vae_file = model_dir / str(doc.get("vae", VAE_FILE))
        if not vae_file.is_file():
            raise FileNotFoundError(f"{vae_file}: the {self.name} model's VAE is missing")
        scales = AuxScales(**doc["aux_scales"]) if doc.get("aux_scales") else None
        layout = ObservationLayout.for_bins(base.lidar_bins or 0)
        base.observer = LatentObserver(self.name, self.aux, load_vae(vae_file), layout, scales)
        return base
