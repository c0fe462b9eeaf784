"""The variational autoencoder of the two camera baselines (E2E PPO and the
CuRLA-inspired PPO): a front semantic camera image in, a latent mean out.

The architecture is the convolutional VAE of the public CuRLA / Carla-ppo
code (bitsauce/Carla-ppo, ``vae/models.py``): four stride-2, kernel-4,
valid-padding convolutions with 32, 64, 128 and 256 filters and ReLU; dense
layers for the mean mu and the log-variance log sigma^2 of a diagonal
Gaussian posterior; a dense layer back to the last feature map and four
mirrored transposed convolutions (no activation on the last); loss =
reconstruction + beta * KL with beta = 1; Adam at 1e-4, batches of 100,
early stopping on a 10 % validation split; random left-right flips of the
training images. The latent size is a parameter: 64 for the CuRLA-inspired
baseline, 95 for E2E PPO. The RL baselines use the mean mu of a frozen,
trained model (:func:`encode`), as Carla-ppo's ``encode`` does.

Where this differs from Carla-ppo, and why:

* **Class ids, not RGB.** Our camera returns one class id per pixel
  (``coral.CAMERA_CLASSES``), not a colour-coded RGB image. The VAE input is
  the one-hot encoding of the K classes as K channels, and the
  reconstruction term is the per-pixel categorical cross-entropy (softmax
  over the K output channels) summed over pixels: the likelihood that
  matches a class label. Carla-ppo fed RGB images in [0, 1] and used a
  per-pixel sigmoid cross-entropy (or squared error) summed over pixels and
  channels. Both terms are summed per image and averaged over the batch, so
  the KL term keeps the weight it had there (nats per image).
* **Decoder sizes.** Valid convolutions take 80 x 160 (H x W) to 39 x 79,
  18 x 38, 8 x 18 and 3 x 8. The decoder mirrors that chain exactly: each
  transposed convolution (kernel 4, stride 2) gets the ``output_padding``
  (0 or 1 per axis) that restores the size its mirrored convolution saw, so
  the output is exactly 80 x 160 with no crop or resize, and any input of at
  least 46 x 46 pixels works (tests use small images). Carla-ppo reached
  80 x 160 with a kernel-5 third transposed convolution instead; the
  difference is 16 vs 25 taps in that one layer.
* **Validation.** Carla-ppo's early stopping compared the validation loss
  measured *before* each epoch with sampled latents, and kept its newest
  checkpoint. Here the validation loss is measured after each epoch with the
  same latent noise every epoch (common random numbers, so epochs are
  compared on the model and not on the noise draw), and the best epoch's
  model is the one saved. Carla-ppo also dropped each epoch's last partial
  batch; here it is used.
* **Output bias.** The last transposed convolution's bias starts at the
  log class frequencies of the training frames (centred), so the untrained
  decoder already predicts the class marginals (on synthetic road scenes
  16.4k nats per 80 x 160 image at the start, against 30.2k with a zero
  bias, which after 36 Adam steps at 1e-4 was still at 24.7k): on our CPU
  every step spent learning the marginals costs about two seconds.
  Carla-ppo started from zero biases.
* **KL tolerance.** Carla-ppo's class has a "free bits" floor on the KL
  (``kl_tolerance``) but its training script sets it to 0; there is none here.

Data: :func:`collect_frames` drives the reference autopilot with a steering
offset (Ornstein-Uhlenbeck noise) and varied speed caps so that off-centre
and off-heading views are present, records every k-th step of each env, and
saves a compressed ``.npz`` (:class:`FrameSet`).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import sys
import time
import zipfile
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from torch import nn

from coral import _sim
from coral._sim import BatchEnv, ConfigError, CoralError, InputError, World, default_config
from coral.common.atomic import atomic_path, write_text

#: Camera image size the baselines use (Carla-ppo's camera, 160 x 80).
IMAGE_HEIGHT_PX = 80
IMAGE_WIDTH_PX = 160

#: Encoder filters per convolution; the decoder mirrors them.
ENCODER_CHANNELS = (32, 64, 128, 256)
KERNEL = 4
STRIDE = 2

#: Files a training run writes in its output directory.
MODEL_FILE = "vae.pt"
LOG_FILE = "train_log.csv"
#: The last epoch's model, optimizer, noise and early-stopping state, for
#: ``train_vae(..., resume=True)``.
STATE_FILE = "train_state.pt"
STATE_FORMAT = "coral-vae-train-state/1"
#: Tag inside ``vae.pt``, bumped when its layout changes.
MODEL_FORMAT = "coral-vae/1"
#: Tag inside a frame set's metadata.
FRAMES_FORMAT = "coral-camera-frames/1"

#: CityScapes-like colour of each camera class, by name: the one place these
#: colours live (reconstruction grids, frame previews). The keys follow the
#: camera's class order; a class missing here gets a generated colour.
PALETTE: dict[str, tuple[int, int, int]] = {
    "sky": (70, 130, 180),
    "road": (128, 64, 128),
    "lane_marking": (157, 234, 50),
    "sidewalk": (244, 35, 232),
    "ground": (81, 0, 81),
    "terrain": (152, 251, 152),
    "building": (70, 70, 70),
    "wall": (102, 102, 156),
    "pole": (153, 153, 153),
    "vegetation": (107, 142, 35),
    "vehicle": (0, 0, 142),
    "pedestrian": (220, 20, 60),
}

#: Space between tiles of a picture grid, pixels (white).
GRID_GAP_PX = 2


def camera_classes() -> tuple[str, ...]:
    """The camera's class names in id order: ``coral.CAMERA_CLASSES`` (the
    compiled simulator's ``camera_classes()``). A simulator built without
    the camera has none; then the names of :data:`PALETTE` stand in (they
    follow the camera's class order), so that synthetic test frames line up
    with real ones."""
    import coral

    # Looked up by name: the camera is newer than some builds of the
    # compiled module.
    names = getattr(coral, "CAMERA_CLASSES", None)
    if names is None and hasattr(_sim, "camera_classes"):
        names = getattr(_sim, "camera_classes")()
    return tuple(str(c) for c in names) if names is not None else tuple(PALETTE)


# -- parameters -------------------------------------------------------------------


@dataclass(frozen=True)
class VaeParams:
    """Training settings of the VAE (the ``[vae]`` table of a config)."""

    #: Latent size: 64 for the CuRLA-inspired baseline, 95 for E2E PPO.
    latent_dim: int = 64
    #: Weight of the KL term (Carla-ppo: 1).
    beta: float = 1.0
    #: Adam step size (Carla-ppo: 1e-4).
    learning_rate: float = 1e-4
    #: Frames per gradient step (Carla-ppo: 100).
    batch_size: int = 100
    #: Share of the frames held out for validation and early stopping (Carla-ppo: 0.1).
    val_fraction: float = 0.1
    #: Stop after this many epochs without a better validation loss (Carla-ppo: 10).
    patience_epochs: int = 10
    #: Hard cap on epochs. Carla-ppo had none (early stopping only). On the
    #: 2-core machines we measured, an epoch over 10,000 frames takes 80-180 s
    #: with both cores free and 140-300 s on one (``benchmarks/vae_speed.py``;
    #: the CPU model makes the difference), so 100 epochs (9,000 Adam steps)
    #: bound a run to 2-8 hours.
    max_epochs: int = 100
    #: Seeds the split, the initial weights, the batch order, the flips and
    #: the latent noise.
    seed: int = 0
    #: Random left-right flips of training images (Carla-ppo's augmentation).
    hflip: bool = True

    def __post_init__(self) -> None:
        _check_params(self.to_dict(), "VaeParams")
        for f in ("beta", "learning_rate", "val_fraction"):
            object.__setattr__(self, f, float(getattr(self, f)))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "vae") -> VaeParams:
        """Parameters from a mapping (a TOML table); keys left out keep their
        defaults, unknown keys and wrong types raise :class:`coral.ConfigError`
        naming ``where`` (the table) and the key."""
        if not isinstance(d, Mapping):
            raise ConfigError(f"{where}: expected a table of VAE settings, got {type(d).__name__}")
        known = [f.name for f in fields(cls)]
        unknown = sorted(str(k) for k in d if k not in known)
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; known keys: {', '.join(known)}")
        merged = {**asdict(cls()), **d}
        _check_params(merged, where)
        return cls(**merged)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _check_params(v: Mapping[str, Any], where: str) -> None:
    def fail(key: str, need: str) -> None:
        raise ConfigError(f"{where}.{key} = {v[key]!r}: {need}")

    def is_int(x: Any) -> bool:
        return isinstance(x, int) and not isinstance(x, bool)

    def is_num(x: Any) -> bool:
        return is_int(x) or (isinstance(x, float) and math.isfinite(x))

    for key in ("latent_dim", "batch_size", "patience_epochs", "max_epochs"):
        if not is_int(v[key]) or v[key] < 1:
            fail(key, "must be a positive integer")
    if not is_int(v["seed"]) or v["seed"] < 0:
        fail("seed", "must be a non-negative integer")
    if not is_num(v["beta"]) or v["beta"] < 0:
        fail("beta", "must be a number >= 0")
    if not is_num(v["learning_rate"]) or v["learning_rate"] <= 0:
        fail("learning_rate", "must be a number > 0")
    if not is_num(v["val_fraction"]) or not 0 < v["val_fraction"] < 1:
        fail("val_fraction", "must be a number strictly between 0 and 1")
    if not isinstance(v["hflip"], bool):
        fail("hflip", "must be true or false")


# -- the model --------------------------------------------------------------------


def _conv_out(n: int) -> int:
    """Output length of a valid-padding convolution (kernel 4, stride 2)."""
    return (n - KERNEL) // STRIDE + 1


class ConvVae(nn.Module):
    """Carla-ppo's convolutional VAE over one-hot class images.

    Input ``(n, K, H, W)`` float one-hot images (:func:`one_hot`), K =
    ``len(classes)``; the decoder returns ``(n, K, H, W)`` class logits.
    """

    #: Training settings, where the model came from :func:`train_vae` or
    #: :func:`load_vae`.
    params: VaeParams | None

    def __init__(self, classes: Sequence[str], latent_dim: int,
                 height_px: int = IMAGE_HEIGHT_PX, width_px: int = IMAGE_WIDTH_PX) -> None:
        super().__init__()
        if len(classes) < 2:
            raise ConfigError(f"VAE classes {list(classes)!r}: need at least 2 classes")
        if latent_dim < 1:
            raise ConfigError(f"VAE latent_dim = {latent_dim}: must be a positive integer")
        self.classes = tuple(str(c) for c in classes)
        self.latent_dim = int(latent_dim)
        self.image_hw = (int(height_px), int(width_px))
        self.params = None
        # Feature-map sizes down the encoder: the decoder restores each.
        sizes = [self.image_hw]
        for _ in ENCODER_CHANNELS:
            h, w = sizes[-1]
            sizes.append((_conv_out(h), _conv_out(w)))
        if min(sizes[-1]) < 1:
            raise ConfigError(f"VAE image {width_px}x{height_px} px (WxH): too small for four kernel-4 stride-2 "
                              "convolutions; need at least 46 px each way")
        chans = (len(self.classes), *ENCODER_CHANNELS)
        enc: list[nn.Module] = []
        for cin, cout in zip(chans[:-1], chans[1:]):
            enc += [nn.Conv2d(cin, cout, KERNEL, STRIDE), nn.ReLU()]
        self.encoder = nn.Sequential(*enc)
        self.feature_shape = (chans[-1], *sizes[-1])
        n_feat = math.prod(self.feature_shape)
        self.mu = nn.Linear(n_feat, self.latent_dim)
        self.logvar = nn.Linear(n_feat, self.latent_dim)
        # Carla-ppo: a linear dense layer, then the transposed convolutions.
        self.expand = nn.Linear(self.latent_dim, n_feat)
        dec: list[nn.Module] = []
        for i in reversed(range(len(ENCODER_CHANNELS))):
            (hi, wi), (ho, wo) = sizes[i + 1], sizes[i]
            pad = (ho - ((hi - 1) * STRIDE + KERNEL), wo - ((wi - 1) * STRIDE + KERNEL))
            dec.append(nn.ConvTranspose2d(chans[i + 1], chans[i], KERNEL, STRIDE, output_padding=pad))
            if i > 0:
                dec.append(nn.ReLU())
        self.decoder = nn.Sequential(*dec)
        # Channels-last weights, matching the layout of one_hot's images.
        self.to(memory_format=torch.channels_last)

    @property
    def n_classes(self) -> int:
        return len(self.classes)

    def encode_dist(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-variance of the posterior, each ``(n, latent_dim)``."""
        h = self.encoder(x).flatten(1)
        return self.mu(h), self.logvar(h)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Class logits ``(n, K, H, W)`` of latents ``(n, latent_dim)``."""
        return self.decoder(self.expand(z).view(-1, *self.feature_shape))

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(logits, mu, logvar) with a latent sampled by reparameterization."""
        mu, logvar = self.encode_dist(x)
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        return self.decode(mu + torch.exp(0.5 * logvar) * eps), mu, logvar


def one_hot(ids: torch.Tensor, n_classes: int) -> torch.Tensor:
    """``(n, H, W)`` integer class ids -> ``(n, K, H, W)`` float32 one-hot."""
    if ids.ndim != 3:
        raise InputError(f"class-id images must have shape (n, H, W), got {tuple(ids.shape)}")
    if ids.numel() and int(ids.max()) >= n_classes:
        raise InputError(f"class id {int(ids.max())} out of range for {n_classes} classes")
    # Built channels-last (N, H, W, K in memory) and returned as an (N, K,
    # H, W) view: oneDNN's CPU convolutions run markedly faster in that
    # layout (about 1.3x per training step here), and the model's weights
    # use it too (ConvVae.__init__).
    x = torch.zeros((ids.shape[0], ids.shape[1], ids.shape[2], n_classes), dtype=torch.float32)
    return x.scatter_(3, ids.unsqueeze(3).long(), 1.0).permute(0, 3, 1, 2)


class LossTerms(NamedTuple):
    """Batch means of the per-image loss terms (nats per image)."""

    recon: torch.Tensor
    kl: torch.Tensor
    total: torch.Tensor


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, sigma^2) || N(0, 1)) per row: -1/2 sum(1 + log sigma^2 - mu^2 - sigma^2)."""
    return -0.5 * torch.sum(1.0 + logvar - mu.pow(2) - logvar.exp(), dim=1)


def vae_loss(logits: torch.Tensor, targets: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor,
             beta: float) -> LossTerms:
    """Reconstruction (categorical cross-entropy summed over pixels) +
    beta * KL, each summed per image and averaged over the batch.
    ``targets`` are ``(n, H, W)`` class ids."""
    recon = F.cross_entropy(logits, targets.long(), reduction="none").sum(dim=(1, 2)).mean()
    kl = kl_divergence(mu, logvar).mean()
    return LossTerms(recon, kl, recon + beta * kl)


# -- frame sets -------------------------------------------------------------------


@dataclass
class FrameSet:
    """Camera frames ``(n, H, W)`` uint8 class ids with what made them."""

    frames: npt.NDArray[np.uint8]
    classes: tuple[str, ...]
    #: town, seed, camera config, driving noise, ... (JSON-serialisable).
    meta: dict[str, Any] = field(default_factory=dict)
    #: Per-frame columns (env, step, speed_mps, lateral_deviation_m, ...).
    per_frame: dict[str, npt.NDArray[Any]] = field(default_factory=dict)

    def save(self, path: str | Path) -> Path:
        """Writes a compressed ``.npz`` atomically (no pickles inside)."""
        p = Path(path)
        if p.suffix != ".npz":
            raise ConfigError(f"{p}: frame sets are .npz files")
        arrays: dict[str, Any] = {
            "frames": np.ascontiguousarray(self.frames, dtype=np.uint8),
            "classes": np.array(self.classes, dtype=np.str_),
            "meta_json": np.array(json.dumps({"format": FRAMES_FORMAT, **self.meta})),
        }
        for k, v in self.per_frame.items():
            arrays[f"frame_{k}"] = np.asarray(v)
        with atomic_path(p, suffix=".npz") as tmp:
            np.savez_compressed(tmp, **arrays)
        return p


def load_frames(path: str | Path) -> FrameSet:
    """Reads a frame set written by :meth:`FrameSet.save` / :func:`collect_frames`."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: frame set not found")
    try:
        with np.load(p, allow_pickle=False) as z:
            missing = [k for k in ("frames", "classes", "meta_json") if k not in z.files]
            if missing:
                raise CoralError(f"{p}: not a coral frame set (missing {', '.join(missing)})")
            frames = z["frames"]
            classes = tuple(str(c) for c in z["classes"])
            meta = json.loads(str(z["meta_json"]))
            per_frame = {k[len("frame_"):]: z[k] for k in z.files if k.startswith("frame_")}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise CoralError(f"{p}: not a readable .npz frame set ({type(e).__name__}: {e})") from None
    if meta.get("format") != FRAMES_FORMAT:
        raise CoralError(f"{p}: frame set format {meta.get('format')!r}, expected {FRAMES_FORMAT!r}")
    if frames.dtype != np.uint8 or frames.ndim != 3:
        raise CoralError(f"{p}: frames must be (n, H, W) uint8, got {frames.shape} {frames.dtype}")
    return FrameSet(frames, classes, meta, per_frame)


def _check_frames(frames: npt.ArrayLike, n_classes: int, image_hw: tuple[int, int] | None,
                  what: str = "frames") -> npt.NDArray[np.uint8]:
    """Validated ``(n, H, W)`` uint8 class ids, C-contiguous and writable
    (``torch.from_numpy`` shares their memory)."""
    a = np.asarray(frames)
    if a.ndim != 3:
        raise InputError(f"{what} must have shape (n, H, W), got {a.shape}")
    if image_hw is not None and a.shape[1:] != image_hw:
        raise InputError(f"{what} are {a.shape[2]}x{a.shape[1]} px (WxH); the model takes "
                         f"{image_hw[1]}x{image_hw[0]}")
    if not np.issubdtype(a.dtype, np.integer):
        raise InputError(f"{what} must be integer class ids, got dtype {a.dtype}")
    if a.size:
        lo, hi = int(a.min()), int(a.max())
        if lo < 0 or hi >= n_classes:
            raise InputError(f"{what} hold class ids {lo}..{hi}; valid ids are 0..{n_classes - 1}")
    out = np.ascontiguousarray(a, dtype=np.uint8)
    return out if out.flags.writeable else out.copy()


# -- data collection --------------------------------------------------------------


@dataclass(frozen=True)
class DrivingNoise:
    """How :class:`NoisyAutopilot` perturbs the reference autopilot.

    Each env draws a steering-noise level and a speed cap, holds them for a
    random time, then draws again (and at every new episode), so the data
    mixes clean and strongly perturbed driving at several speeds.
    """

    #: Stationary standard deviation of the Ornstein-Uhlenbeck steer offset
    #: (steer units, 1 = full lock), drawn uniformly from this range. At the
    #: autopilot's 7 m lookahead an offset of 0.1 holds the car about 0.5 m
    #: off the lane centre before pure pursuit balances it. Measured over
    #: 16 envs x 6250 steps on grid and Town05: |lateral deviation| 90th /
    #: 99th percentile 0.9-1.0 / 2.2-2.5 m and heading error 99th percentile
    #: 21 deg, against 0.1 / 0.4 m and 14-17 deg for the clean autopilot,
    #: with a collision in about 1 of 25 episodes. An upper end of 0.6
    #: doubles the tail but ends one episode in four in a collision.
    steer_std: tuple[float, float] = (0.0, 0.4)
    #: Correlation time of the steer offset, s.
    steer_tau_s: float = 1.0
    #: Speed cap, m/s, drawn uniformly; the autopilot cruises at 8 m/s, so a
    #: cap above that leaves its speed alone.
    speed_cap_mps: tuple[float, float] = (2.0, 9.0)
    #: How long a draw holds, s (uniform).
    hold_s: tuple[float, float] = (5.0, 15.0)

    def __post_init__(self) -> None:
        for name in ("steer_std", "speed_cap_mps", "hold_s"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ConfigError(f"DrivingNoise.{name} = {(lo, hi)!r}: need 0 <= low <= high")
        if not self.steer_tau_s > 0:
            raise ConfigError(f"DrivingNoise.steer_tau_s = {self.steer_tau_s!r}: must be > 0")


class NoisyAutopilot:
    """The reference autopilot with a steering offset and a speed cap per env.

    The offset is an Ornstein-Uhlenbeck process (exact discretisation, so
    its stationary spread does not depend on the time step) added to the
    autopilot's steer; the autopilot's pure pursuit steers back, so the car
    drifts off the lane centre and heading and returns, which is what the
    camera needs to see. Speed variety comes from a cap: above it the
    throttle is cut and a proportional brake applied. (Scaling the throttle,
    the simpler idea, mostly stretches the acceleration phases: the
    autopilot's speed controller makes up for the lost gain, so on the grid
    town its 90th-percentile speed only fell from 8.0 to 7.8 m/s at half
    throttle and 6.9 m/s at a quarter. A cap sets the speed itself, over the
    whole range, for as long as it holds.) All draws come from ``rng`` in a
    fixed order, so a seed fixes the driving.
    """

    def __init__(self, n_envs: int, dt_s: float, rng: np.random.Generator, noise: DrivingNoise = DrivingNoise(),
                 brake_decel_mps2: float = 8.0) -> None:
        self.noise, self.rng = noise, rng
        self.keep = math.exp(-dt_s / noise.steer_tau_s)
        self.dt_s, self.brake_decel_mps2 = dt_s, brake_decel_mps2
        self.offset = np.zeros(n_envs)
        self.std = np.zeros(n_envs)
        self.cap_mps = np.zeros(n_envs)
        self.hold_steps = np.zeros(n_envs, dtype=np.int64)
        self._draw(np.ones(n_envs, dtype=bool))

    def _draw(self, mask: npt.NDArray[np.bool_]) -> None:
        k = int(mask.sum())
        if k == 0:
            return
        nz = self.noise
        self.std[mask] = self.rng.uniform(*nz.steer_std, k)
        self.cap_mps[mask] = self.rng.uniform(*nz.speed_cap_mps, k)
        lo, hi = (max(1, round(s / self.dt_s)) for s in nz.hold_s)
        self.hold_steps[mask] = self.rng.integers(lo, hi + 1, k)

    def actions(self, autopilot: npt.NDArray[np.float32], speed_mps: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """This step's (n, 3) actions from the autopilot's and the speeds."""
        self.offset = self.keep * self.offset + self.std * math.sqrt(1 - self.keep**2) * self.rng.standard_normal(
            len(self.offset))
        act = np.array(autopilot, dtype=np.float32)
        act[:, 0] = np.clip(act[:, 0] + self.offset, -1.0, 1.0)
        over = speed_mps > self.cap_mps
        if over.any():
            # A P-controller on the excess speed (1/s), as a brake fraction.
            brake = np.clip((speed_mps[over] - self.cap_mps[over]) / self.brake_decel_mps2, 0.0, 1.0)
            act[over, 1] = 0.0
            act[over, 2] = np.maximum(act[over, 2], brake)
        self.hold_steps -= 1
        self._draw(self.hold_steps <= 0)
        return act

    def episodes_ended(self, mask: npt.NDArray[np.bool_]) -> None:
        """New episodes start in the envs of ``mask``: fresh draws, no offset."""
        self.offset[mask] = 0.0
        self._draw(mask)


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


def collect_frames(
    world_or_town: World | str,
    n_frames: int,
    seed: int,
    out_path: str | Path | None,
    *,
    n_envs: int = 16,
    every_steps: int = 10,
    min_move_m: float = 1.0,
    noise: DrivingNoise = DrivingNoise(),
    camera: Mapping[str, Any] | None = None,
    config: Mapping[str, Any] | None = None,
    threads: int = 0,
    overwrite: bool = False,
    progress: bool = True,
) -> FrameSet:
    """Drives :class:`NoisyAutopilot` on ``n_envs`` envs of a town (a
    :class:`coral.World`, a preset name, ``name:seed`` or a .xodr path) and
    records ``n_frames`` semantic camera frames; saves them to ``out_path``
    (a ``.npz``, written atomically) unless it is None.

    An env's frame is recorded at most every ``every_steps`` steps (10 =
    0.5 s at 20 Hz) and only once the car has moved ``min_move_m`` since that
    env's last frame, so a car waiting at a red light does not fill the set
    with copies; never on the step an episode ends. Frames are taken in env
    order within a step, so the result depends only on the arguments.
    ``camera`` adds camera settings to ``{"enabled": true, "width_px": 160,
    "height_px": 80}``; ``config`` is the rest of the env config (default:
    training mode, no tolerance terminations, 100-150 m routes).
    """
    if n_frames < 1 or n_envs < 1 or every_steps < 1:
        raise ConfigError(f"collect_frames: n_frames = {n_frames}, n_envs = {n_envs}, every_steps = {every_steps}: "
                          "each must be >= 1")
    out = Path(out_path) if out_path is not None else None
    if out is not None and out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; choose another output or overwrite it (--force)")
    if not hasattr(BatchEnv, "camera"):
        raise CoralError("the compiled simulator (coral._sim) has no camera (BatchEnv.camera); rebuild it from a "
                         "source tree with the semantic camera")
    if isinstance(world_or_town, str):
        from coral.sim.maps import load_world

        world, map_spec = load_world(world_or_town), world_or_town
    else:
        world, map_spec = world_or_town, world_or_town.name
    cam = {"enabled": True, "width_px": IMAGE_WIDTH_PX, "height_px": IMAGE_HEIGHT_PX, **(camera or {})}
    cfg = _merge(dict(config or {}), {"camera": cam})
    defaults = json.loads(default_config())
    vehicle = _merge(defaults["vehicle"], cfg.get("vehicle", {}))
    # The whole camera config (field of view, mount, range) goes into the
    # metadata, so a frame set says how its images were taken.
    cam = _merge(defaults.get("camera", {}), cam)
    env = BatchEnv(world, n_envs, json.dumps(cfg), seed=seed, threads=threads)
    # Looked up by name: the camera is newer than some builds of the
    # compiled module and their type stub (checked above).
    camera_images: Callable[[], npt.NDArray[np.uint8]] = getattr(env, "camera")
    classes = camera_classes()
    rng = np.random.default_rng(seed)
    driver = NoisyAutopilot(n_envs, float(vehicle["dt_s"]), rng, noise, float(vehicle["max_brake_decel_mps2"]))

    from coral.sim.quantities import QUANTITY

    q_speed, q_lat, q_head = QUANTITY["speed"], QUANTITY["lateral_deviation"], QUANTITY["heading_error"]
    frames: list[npt.NDArray[np.uint8]] = []
    cols: dict[str, list[npt.NDArray[Any]]] = {k: [] for k in (
        "env", "episode", "step", "x_m", "y_m", "yaw_rad", "speed_mps", "lateral_deviation_m", "heading_error_rad",
        "steer_offset")}
    episode = np.zeros(n_envs, dtype=np.int64)
    since = np.zeros(n_envs, dtype=np.int64)
    last_xy = np.full((n_envs, 2), np.inf)
    # A generous bound: a run that records nothing for this long is broken
    # (cars that no longer move and no episode limit to end it), not slow.
    max_steps = 50 * every_steps * (n_frames // n_envs + 1) + 20_000
    n, step, t0, decile = 0, 0, time.perf_counter(), -1
    while n < n_frames:
        if step >= max_steps:
            raise CoralError(f"collect_frames: only {n} of {n_frames} frames after {step} steps; the cars are not "
                             f"moving {min_move_m} m between frames")
        quantities = env.quantities()
        env.step(driver.actions(env.autopilot_actions(), quantities[:, q_speed]))
        step += 1
        since += 1
        done = env.done() != 0
        poses = env.poses()
        xy = poses[:, :2]
        moved = np.hypot(*(xy - last_xy).T) >= min_move_m
        take = np.flatnonzero(~done & (since >= every_steps) & moved)[: n_frames - n]
        if len(take):
            img = camera_images()
            if img.shape[1:] != (cam["height_px"], cam["width_px"]) or img.dtype != np.uint8:
                raise CoralError(f"camera returned {img.shape} {img.dtype}, expected (n, {cam['height_px']}, "
                                 f"{cam['width_px']}) uint8")
            frames.append(np.array(img[take], dtype=np.uint8))
            q = env.quantities()
            for k, v in (("env", take), ("episode", episode[take]), ("step", q[take, QUANTITY["episode_step"]]),
                         ("x_m", poses[take, 0]), ("y_m", poses[take, 1]), ("yaw_rad", poses[take, 2]),
                         ("speed_mps", q[take, q_speed]), ("lateral_deviation_m", q[take, q_lat]),
                         ("heading_error_rad", q[take, q_head]), ("steer_offset", driver.offset[take])):
                cols[k].append(np.array(v))
            since[take] = 0
            last_xy[take] = xy[take]
            n += len(take)
        if done.any():
            driver.episodes_ended(done)
            episode[done] += 1
            since[done] = 0
            last_xy[done] = np.inf
        if progress and n * 10 // n_frames > decile:
            decile = n * 10 // n_frames
            print(f"  vae collect: {n}/{n_frames} frames, {step} steps, {time.perf_counter() - t0:.1f} s",
                  file=sys.stderr, flush=True)
    all_frames = np.concatenate(frames)
    if int(all_frames.max()) >= len(classes):
        raise CoralError(f"camera class id {int(all_frames.max())} beyond its {len(classes)} classes {classes}")
    per_frame: dict[str, npt.NDArray[Any]] = {
        "env": np.concatenate(cols["env"]).astype(np.int16),
        "episode": np.concatenate(cols["episode"]).astype(np.int32),
        "step": np.concatenate(cols["step"]).astype(np.int32),
        "x_m": np.concatenate(cols["x_m"]), "y_m": np.concatenate(cols["y_m"]),
        **{k: np.concatenate(cols[k]).astype(np.float32)
           for k in ("yaw_rad", "speed_mps", "lateral_deviation_m", "heading_error_rad", "steer_offset")},
    }
    meta = {
        "town": world.name, "map_spec": map_spec, "seed": seed, "n_envs": n_envs, "every_steps": every_steps,
        "min_move_m": min_move_m, "batch_steps": step, "camera": cam, "noise": asdict(noise),
        "env_config": {k: v for k, v in cfg.items() if k != "camera"},
    }
    fs = FrameSet(all_frames, classes, meta, per_frame)
    if out is not None:
        fs.save(out)
    return fs


# -- training ---------------------------------------------------------------------


@dataclass
class EarlyStopping:
    """Stops after ``patience`` epochs in a row without a lower validation
    loss; a non-finite loss never counts as an improvement."""

    patience: int
    best: float = math.inf
    best_epoch: int | None = None
    bad_epochs: int = 0

    def update(self, epoch: int, loss: float) -> bool:
        """Records an epoch's loss; True when it is the best so far."""
        if math.isfinite(loss) and loss < self.best:
            self.best, self.best_epoch, self.bad_epochs = loss, epoch, 0
            return True
        self.bad_epochs += 1
        return False

    @property
    def should_stop(self) -> bool:
        return self.bad_epochs >= self.patience


@dataclass
class TrainResult:
    model_path: Path
    log_path: Path
    best_epoch: int
    best_val_loss: float
    epochs: int
    stopped_early: bool
    train_indices: npt.NDArray[np.int64]
    val_indices: npt.NDArray[np.int64]


#: Columns of ``train_log.csv``; losses in nats per image.
LOG_COLUMNS = ("epoch", "train_recon", "train_kl", "train_total", "val_recon", "val_kl", "val_total", "seconds",
               "best")


def split_indices(n: int, val_fraction: float, seed: int) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Seeded (train, validation) split of ``n`` frames, each sorted."""
    n_val = max(1, round(n * val_fraction))
    if n - n_val < 1:
        raise InputError(f"{n} frames: too few to hold out {val_fraction:.0%} for validation and still train")
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_val:]).astype(np.int64), np.sort(perm[:n_val]).astype(np.int64)


def _train_epoch(model: ConvVae, opt: torch.optim.Optimizer, data: torch.Tensor, idx: npt.NDArray[np.int64],
                 params: VaeParams, gen: torch.Generator, epoch: int) -> dict[str, float]:
    model.train()
    order = torch.from_numpy(idx)[torch.randperm(len(idx), generator=gen)]
    sums = {"recon": 0.0, "kl": 0.0, "total": 0.0}
    for b, start in enumerate(range(0, len(order), params.batch_size)):
        ids = data[order[start:start + params.batch_size]]
        if params.hflip:
            flip = torch.rand(len(ids), generator=gen) < 0.5
            ids = torch.where(flip[:, None, None], ids.flip(-1), ids)
        logits, mu, logvar = model(one_hot(ids, model.n_classes), generator=gen)
        terms = vae_loss(logits, ids, mu, logvar, params.beta)
        if not torch.isfinite(terms.total):
            raise CoralError(f"VAE training diverged: loss {terms.total.item()} at epoch {epoch}, batch {b}; "
                                     f"try a lower learning_rate (now {params.learning_rate})")
        opt.zero_grad(set_to_none=True)
        terms.total.backward()
        opt.step()
        for k, v in zip(sums, terms):
            sums[k] += float(v.detach()) * len(ids)
    return {k: v / len(idx) for k, v in sums.items()}


def _evaluate(model: ConvVae, data: torch.Tensor, idx: npt.NDArray[np.int64], params: VaeParams) -> dict[str, float]:
    """Mean loss terms over ``idx`` with latents sampled from the same noise
    every call (a generator seeded from ``params.seed``)."""
    model.eval()
    gen = torch.Generator().manual_seed(params.seed + 1)
    sums = {"recon": 0.0, "kl": 0.0, "total": 0.0}
    with torch.inference_mode():
        for start in range(0, len(idx), params.batch_size):
            ids = data[torch.from_numpy(idx[start:start + params.batch_size])]
            logits, mu, logvar = model(one_hot(ids, model.n_classes), generator=gen)
            for k, v in zip(sums, vae_loss(logits, ids, mu, logvar, params.beta)):
                sums[k] += float(v) * len(ids)
    return {k: v / len(idx) for k, v in sums.items()}


def init_output_bias(model: ConvVae, frames: npt.NDArray[np.uint8]) -> None:
    """Sets the decoder's output bias to the centred log frequencies of the
    classes in ``frames`` (add-one smoothed, so an absent class gets a
    finite, low logit)."""
    counts = np.bincount(frames.ravel(), minlength=model.n_classes)[: model.n_classes].astype(np.float64)
    logf = np.log((counts + 1.0) / (counts.sum() + model.n_classes))
    last = model.decoder[-1]
    assert isinstance(last, nn.ConvTranspose2d) and last.bias is not None
    with torch.no_grad():
        last.bias.copy_(torch.from_numpy(logf - logf.mean()))


def _write_log(path: Path, rows: list[dict[str, Any]]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=LOG_COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_text(path, buf.getvalue())


def train_vae(frames: FrameSet | npt.ArrayLike, params: VaeParams, out_dir: str | Path, progress: bool = True, *,
              classes: Sequence[str] | None = None, overwrite: bool = False, resume: bool = False) -> TrainResult:
    """Trains a VAE on ``(n, H, W)`` uint8 class-id frames (or a
    :class:`FrameSet`, whose class names it uses; else ``classes``, default
    :func:`camera_classes`) and writes to ``out_dir``:

    * ``vae.pt``: the best epoch's model (lowest validation loss), replaced
      atomically at each improvement (:func:`load_vae` reads it);
    * ``train_log.csv``: one row per epoch (:data:`LOG_COLUMNS`), rewritten
      atomically after each.

    * ``train_state.pt``: the last epoch's model, optimizer, noise generator,
      early-stopping state and log, rewritten atomically after each.

    Stops after ``params.patience_epochs`` epochs without improvement or at
    ``params.max_epochs``; prints one line per epoch to stderr when
    ``progress``. Refuses an ``out_dir`` that already holds a run unless
    ``overwrite``, or ``resume``: then it continues that run after its last
    finished epoch, exactly as an uninterrupted run would have gone on, and
    ``params`` must equal the run's own but for ``max_epochs``. Uses
    torch's current thread count.
    """
    if isinstance(frames, FrameSet):
        classes, frames = frames.classes, frames.frames
    names = tuple(classes) if classes is not None else camera_classes()
    ids = _check_frames(frames, len(names), None)
    out = Path(out_dir)
    model_path, log_path, state_path = out / MODEL_FILE, out / LOG_FILE, out / STATE_FILE
    if overwrite and resume:
        raise ConfigError("train_vae: overwrite and resume exclude each other")
    if not overwrite and not resume:
        for p in (model_path, log_path, state_path):
            if p.exists():
                raise FileExistsError(f"{p} exists: {out} already holds a VAE run; choose another --out, "
                                      "--resume it or --force")
    digest = frames_digest(ids)
    state = _load_state(state_path, params, digest, names) if resume else None
    train_idx, val_idx = split_indices(len(ids), params.val_fraction, params.seed)
    # Initial weights from the seed without disturbing the caller's global RNG.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(params.seed)
        model = ConvVae(names, params.latent_dim, ids.shape[1], ids.shape[2])
    model.params = params
    init_output_bias(model, ids[train_idx])
    opt = torch.optim.Adam(model.parameters(), lr=params.learning_rate)
    gen = torch.Generator().manual_seed(params.seed)
    data = torch.from_numpy(ids)
    stopper = EarlyStopping(params.patience_epochs)
    rows: list[dict[str, Any]] = []
    epoch = 0
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        gen.set_state(state["generator"])
        stopper = EarlyStopping(**state["stopper"])
        rows, epoch = list(state["rows"]), int(state["epoch"])
    if progress:
        print(f"  vae train: {len(train_idx)} training and {len(val_idx)} validation frames of "
              f"{ids.shape[2]}x{ids.shape[1]} px, {len(names)} classes, latent {params.latent_dim}, "
              f"{torch.get_num_threads()} threads" + (f"; resuming after epoch {epoch}" if state else ""),
              file=sys.stderr, flush=True)
    for epoch in range(epoch + 1, params.max_epochs + 1):
        if stopper.should_stop:
            break
        t0 = time.perf_counter()
        tr = _train_epoch(model, opt, data, train_idx, params, gen, epoch)
        va = _evaluate(model, data, val_idx, params)
        best = stopper.update(epoch, va["total"])
        if best:
            save_vae(model, model_path, params, epoch=epoch, val_loss=va["total"])
        seconds = time.perf_counter() - t0
        rows.append({"epoch": epoch, **{f"train_{k}": f"{v:.4f}" for k, v in tr.items()},
                     **{f"val_{k}": f"{v:.4f}" for k, v in va.items()}, "seconds": f"{seconds:.2f}",
                     "best": int(best)})
        _write_log(log_path, rows)
        _save_state(state_path, params=params, digest=digest, names=names, epoch=epoch, model=model, opt=opt,
                    gen=gen, stopper=stopper, rows=rows)
        if progress:
            print(f"  vae epoch {epoch}/{params.max_epochs}: train {tr['total']:.1f} (recon {tr['recon']:.1f}, "
                  f"kl {tr['kl']:.1f})  val {va['total']:.1f} (recon {va['recon']:.1f}, kl {va['kl']:.1f})  "
                  f"{seconds:.1f} s" + ("  best" if best else f"  ({stopper.bad_epochs}/{stopper.patience})"),
                  file=sys.stderr, flush=True)
        if stopper.should_stop:
            break
    if stopper.best_epoch is None:
        raise CoralError(f"VAE training: no finite validation loss in {epoch} epochs; nothing saved")
    return TrainResult(model_path, log_path, stopper.best_epoch, stopper.best, len(rows), stopper.should_stop,
                       train_idx, val_idx)


def frames_digest(ids: npt.NDArray[np.uint8]) -> str:
    """SHA-256 of a frame array's shape and bytes: what a resumed run must
    train on again."""
    h = hashlib.sha256(repr(ids.shape).encode())
    h.update(np.ascontiguousarray(ids).data)
    return h.hexdigest()


def _save_state(path: Path, *, params: VaeParams, digest: str, names: Sequence[str], epoch: int, model: ConvVae,
                opt: torch.optim.Optimizer, gen: torch.Generator, stopper: EarlyStopping,
                rows: list[dict[str, Any]]) -> None:
    ck = {"format": STATE_FORMAT, "params": params.to_dict(), "frames_sha256": digest, "classes": list(names),
          "epoch": epoch, "model": model.state_dict(), "optimizer": opt.state_dict(), "generator": gen.get_state(),
          "stopper": asdict(stopper), "rows": rows}
    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(ck, tmp)


def resumable_params(out_dir: str | Path) -> VaeParams:
    """The settings of the run in ``out_dir``, for resuming it."""
    path = Path(out_dir) / STATE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no VAE training state to resume in {path.parent}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        return VaeParams.from_dict(state["params"], where=str(path))
    except ConfigError:
        raise
    except Exception as e:
        raise ConfigError(f"{path}: not a VAE training state ({type(e).__name__}: {e})") from None


def _load_state(path: Path, params: VaeParams, digest: str, names: Sequence[str]) -> dict[str, Any]:
    """The saved training state, checked against what the resumed run is
    given: the same settings (``max_epochs`` aside), frames and classes."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no VAE training state to resume in {path.parent}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated or foreign file: say which file
        raise ConfigError(f"{path}: not a VAE training state ({type(e).__name__}: {e})") from None
    fmt = state.get("format") if isinstance(state, dict) else None
    if fmt != STATE_FORMAT:
        raise ConfigError(f"{path}: not a VAE training state (format {fmt!r}, expected {STATE_FORMAT!r})")
    was, now = dict(state["params"]), params.to_dict()
    differ = sorted(k for k in now if k != "max_epochs" and was.get(k) != now[k])
    if differ:
        raise ConfigError(f"{path}: the run being resumed has " + ", ".join(f"{k} = {was.get(k)!r}" for k in differ)
                          + "; only max_epochs may change on --resume")
    if state["frames_sha256"] != digest:
        raise InputError(f"{path}: these frames are not the ones the run was trained on (SHA-256 differs)")
    if list(state["classes"]) != list(names):
        raise InputError(f"{path}: the run's classes {state['classes']} differ from the frames' {list(names)}")
    return state


# -- saved models -----------------------------------------------------------------


def save_vae(model: ConvVae, path: str | Path, params: VaeParams | None = None, **info: Any) -> Path:
    """Writes the model (state dict, params, class names, image size and any
    JSON-like ``info``) atomically."""
    params = params or model.params or VaeParams(latent_dim=model.latent_dim)
    if params.latent_dim != model.latent_dim:
        raise ConfigError(f"save_vae: params.latent_dim = {params.latent_dim} but the model's is {model.latent_dim}")
    ck = {"format": MODEL_FORMAT, "state_dict": model.state_dict(), "params": params.to_dict(),
          "classes": list(model.classes), "height_px": model.image_hw[0], "width_px": model.image_hw[1], **info}
    p = Path(path)
    with atomic_path(p, suffix=".pt") as tmp:
        torch.save(ck, tmp)
    return p


def load_vae(path: str | Path) -> ConvVae:
    """A model saved by :func:`train_vae`, frozen (eval mode, no gradients)
    on the CPU; ``path`` is ``vae.pt`` or its directory."""
    p = Path(path)
    if p.is_dir():
        p = p / MODEL_FILE
    if not p.is_file():
        raise FileNotFoundError(f"{p}: VAE model not found")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for a damaged or foreign file
        raise CoralError(f"{p}: not a readable VAE model ({type(e).__name__}: {e})") from None
    if not isinstance(ck, dict) or ck.get("format") != MODEL_FORMAT:
        got = ck.get("format") if isinstance(ck, dict) else type(ck).__name__
        raise CoralError(f"{p}: not a coral VAE model (format {got!r}, expected {MODEL_FORMAT!r})")
    missing = [k for k in ("state_dict", "params", "classes", "height_px", "width_px") if k not in ck]
    if missing:
        raise CoralError(f"{p}: VAE model lacks {', '.join(missing)}")
    params = VaeParams.from_dict(ck["params"], where=f"{p}: params")
    model = ConvVae(ck["classes"], params.latent_dim, int(ck["height_px"]), int(ck["width_px"]))
    try:
        model.load_state_dict(ck["state_dict"])
    except RuntimeError as e:
        raise CoralError(f"{p}: weights do not fit the model they describe ({e})") from None
    model.params = params
    model.eval()
    model.requires_grad_(False)
    return model


# -- using a trained model --------------------------------------------------------


def encode(model: ConvVae, frames: npt.ArrayLike, batch_size: int = 256) -> npt.NDArray[np.float32]:
    """Latent means ``(n, latent_dim)`` float32 of ``(n, H, W)`` class-id
    frames: the observation the RL baselines use. Runs in batches under
    ``torch.inference_mode``."""
    ids = _check_frames(frames, model.n_classes, model.image_hw)
    out = np.empty((len(ids), model.latent_dim), dtype=np.float32)
    was_training = model.training
    model.eval()
    with torch.inference_mode():
        for s in range(0, len(ids), batch_size):
            mu, _ = model.encode_dist(one_hot(torch.from_numpy(ids[s:s + batch_size]), model.n_classes))
            out[s:s + batch_size] = mu.numpy()
    model.train(was_training)
    return out


def reconstruct(model: ConvVae, frames: npt.ArrayLike, batch_size: int = 64) -> npt.NDArray[np.uint8]:
    """Most likely class per pixel of the decoded latent means, ``(n, H, W)``."""
    ids = _check_frames(frames, model.n_classes, model.image_hw)
    out = np.empty_like(ids)
    was_training = model.training
    model.eval()
    with torch.inference_mode():
        for s in range(0, len(ids), batch_size):
            mu, _ = model.encode_dist(one_hot(torch.from_numpy(ids[s:s + batch_size]), model.n_classes))
            out[s:s + batch_size] = model.decode(mu).argmax(dim=1).to(torch.uint8).numpy()
    model.train(was_training)
    return out


def palette(classes: Sequence[str]) -> npt.NDArray[np.uint8]:
    """``(K, 3)`` RGB colours of the classes (:data:`PALETTE`; a name not in
    it gets a colour spread around the hue circle from its id)."""
    import colorsys

    lut = np.empty((len(classes), 3), dtype=np.uint8)
    for i, name in enumerate(classes):
        if name in PALETTE:
            lut[i] = PALETTE[name]
        else:
            r, g, b = colorsys.hsv_to_rgb((i * 0.618034) % 1.0, 0.8, 0.9)
            lut[i] = (round(r * 255), round(g * 255), round(b * 255))
    return lut


def colorize(ids: npt.NDArray[np.integer[Any]], classes: Sequence[str]) -> npt.NDArray[np.uint8]:
    """Class-id image(s) ``(..., H, W)`` -> RGB ``(..., H, W, 3)``."""
    return palette(classes)[np.asarray(ids)]


def _save_tiles(rows: list[list[npt.NDArray[np.uint8]]], path: str | Path) -> Path:
    """Writes RGB tiles of one size as a PNG grid, ``GRID_GAP_PX`` apart."""
    from PIL import Image

    h, w = rows[0][0].shape[:2]
    n_cols = max(len(r) for r in rows)
    canvas = np.full((len(rows) * (h + GRID_GAP_PX) - GRID_GAP_PX, n_cols * (w + GRID_GAP_PX) - GRID_GAP_PX, 3), 255,
                     dtype=np.uint8)
    for i, row in enumerate(rows):
        for j, tile in enumerate(row):
            y, x = i * (h + GRID_GAP_PX), j * (w + GRID_GAP_PX)
            canvas[y:y + h, x:x + w] = tile
    p = Path(path)
    with atomic_path(p, suffix=".png") as tmp:
        Image.fromarray(canvas).save(tmp, format="PNG")
    return p


def save_reconstruction_grid(model: ConvVae, frames: npt.ArrayLike, path: str | Path, n: int = 8) -> Path:
    """PNG of the first ``n`` frames (top row, palette colours) above their
    reconstructions (argmax class of the decoded mean, bottom row): ``2 H +
    gap`` by ``n W + (n - 1) gap`` pixels, gap = :data:`GRID_GAP_PX`."""
    ids = _check_frames(frames, model.n_classes, model.image_hw)[:n]
    if len(ids) == 0:
        raise InputError("save_reconstruction_grid: no frames given")
    lut = palette(model.classes)
    rec = reconstruct(model, ids)
    return _save_tiles([list(lut[ids]), list(lut[rec])], path)


def save_frame_grid(frames: npt.ArrayLike, classes: Sequence[str], path: str | Path, n: int = 16,
                    columns: int = 8) -> Path:
    """PNG of ``n`` frames spread evenly over the set, ``columns`` per row."""
    ids = _check_frames(frames, len(classes), None)
    if len(ids) == 0:
        raise InputError("save_frame_grid: no frames given")
    pick = np.unique(np.linspace(0, len(ids) - 1, min(n, len(ids))).round().astype(np.int64))
    tiles = list(palette(classes)[ids[pick]])
    return _save_tiles([tiles[i:i + columns] for i in range(0, len(tiles), columns)], path)
