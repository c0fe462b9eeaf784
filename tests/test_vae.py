"""The camera baselines' VAE (coral.vae): layer shapes, the loss, one-hot
encoding, training with early stopping, saved models, encoding, pictures,
frame collection and the `coral vae` commands.

Training tests use small synthetic class-id images (48 x 96 px) so that
they take seconds on two cores; the camera-size test checks shapes only.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import numpy.typing as npt
import pytest
import torch

from coral import BatchEnv, ConfigError, CoralError, InputError, World
from coral import vae
from coral.cli import main
from coral.vae import (
    ConvVae,
    DrivingNoise,
    EarlyStopping,
    FrameSet,
    NoisyAutopilot,
    VaeParams,
    camera_classes,
    collect_frames,
    encode,
    kl_divergence,
    load_frames,
    load_vae,
    one_hot,
    reconstruct,
    save_reconstruction_grid,
    train_vae,
    vae_loss,
)

CLASSES = camera_classes()
K = len(CLASSES)
H, W = 48, 96  # small test images: the smallest sizes are 46 x 46


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread() -> Iterator[None]:
    # Tiny batches gain nothing from a second thread, and the test machine
    # is shared.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def synthetic_frames(n: int, h: int = H, w: int = W, seed: int = 0) -> npt.NDArray[np.uint8]:
    """Road-scene-like class images: sky, buildings above a horizon, terrain,
    a road trapezoid with a centre marking, its position and the horizon
    varying per frame (so there is something to learn)."""
    c = {name: i for i, name in enumerate(CLASSES)}
    rng = np.random.default_rng(seed)
    horizon = rng.integers(h // 3, h // 2, n)[:, None, None]
    centre = rng.uniform(0.3, 0.7, n)[:, None, None] * w
    block = rng.integers(w // 8, w // 3, n)[:, None, None]
    ys = np.arange(h)[None, :, None]
    xs = np.arange(w)[None, None, :]
    below = ys >= horizon
    depth = np.clip((ys - horizon) / np.maximum(h - horizon, 1), 0, 1)
    road = below & (np.abs(xs - centre) < 2 + depth * w * 0.4)
    img = np.where(below, c["terrain"], c["sky"])
    img = np.where(~below & (xs < block) & (ys > horizon - h // 4), c["building"], img)
    img = np.where(road, c["road"], img)
    img = np.where(road & (np.abs(xs - centre) < 1 + depth), c["lane_marking"], img)
    return img.astype(np.uint8)


def rows(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(path.read_text().splitlines()))


def test_camera_classes_come_from_the_simulator(monkeypatch: pytest.MonkeyPatch) -> None:
    import coral
    from coral import _sim

    monkeypatch.delattr(coral, "CAMERA_CLASSES", raising=False)
    monkeypatch.delattr(_sim, "camera_classes", raising=False)
    assert camera_classes() == tuple(vae.PALETTE)
    monkeypatch.setattr(_sim, "camera_classes", lambda: ["sky", "road"], raising=False)
    assert camera_classes() == ("sky", "road")
    monkeypatch.setattr(coral, "CAMERA_CLASSES", ("a", "b", "c"), raising=False)
    assert camera_classes() == ("a", "b", "c")


# -- layers ------------------------------------------------------------------------


@pytest.mark.parametrize("latent", [64, 95])
def test_layer_shapes_at_the_camera_size(latent: int) -> None:
    m = ConvVae(CLASSES, latent)
    x = one_hot(torch.from_numpy(synthetic_frames(2, 80, 160)), K)
    assert x.shape == (2, K, 80, 160)
    assert m.encoder(x).shape == (2, 256, 3, 8)
    mu, logvar = m.encode_dist(x)
    assert mu.shape == logvar.shape == (2, latent)
    logits, mu2, _ = m(x)
    assert logits.shape == (2, K, 80, 160)
    assert torch.equal(mu, mu2)
    convs = [l for l in m.encoder if isinstance(l, torch.nn.Conv2d)]
    assert [l.out_channels for l in convs] == [32, 64, 128, 256]
    assert all(l.kernel_size == (4, 4) and l.stride == (2, 2) and l.padding == (0, 0) for l in convs)


@pytest.mark.parametrize("hw", [(46, 46), (48, 96), (81, 161), (80, 160)])
def test_decoder_output_matches_the_input_size(hw: tuple[int, int]) -> None:
    m = ConvVae(CLASSES, 4, *hw)
    assert m.decode(torch.zeros(1, 4)).shape == (1, K, *hw)


def test_too_small_images_are_rejected() -> None:
    with pytest.raises(ConfigError, match="too small"):
        ConvVae(CLASSES, 4, 45, 160)


# -- loss -------------------------------------------------------------------------


def test_kl_matches_the_closed_form_by_hand() -> None:
    mu = torch.tensor([[0.5, -1.0], [0.0, 2.0]])
    logvar = torch.tensor([[0.0, math.log(0.25)], [math.log(4.0), 0.0]])
    # -1/2 sum(1 + log s2 - mu^2 - s2), row by row:
    row0 = -0.5 * ((1 + 0 - 0.25 - 1) + (1 + math.log(0.25) - 1 - 0.25))
    row1 = -0.5 * ((1 + math.log(4.0) - 0 - 4) + (1 + 0 - 4 - 1))
    assert row0 == pytest.approx(0.943147, abs=1e-6) and row1 == pytest.approx(2.806853, abs=1e-6)
    assert kl_divergence(mu, logvar).tolist() == pytest.approx([row0, row1], abs=1e-6)
    assert float(kl_divergence(torch.zeros(3, 5), torch.zeros(3, 5)).abs().max()) == 0.0


def test_loss_is_summed_cross_entropy_plus_beta_kl() -> None:
    torch.manual_seed(0)
    logits = torch.randn(2, 3, 2, 2)
    targets = torch.tensor([[[0, 1], [2, 1]], [[2, 2], [0, 1]]], dtype=torch.uint8)
    mu = torch.tensor([[0.5, -1.0], [0.0, 2.0]])
    logvar = torch.tensor([[0.0, math.log(0.25)], [math.log(4.0), 0.0]])
    # Per image: -sum over pixels of log softmax(logits)[target]; mean over images.
    logp = torch.log_softmax(logits, dim=1)
    by_hand = np.mean([-sum(float(logp[n, int(targets[n, i, j]), i, j]) for i in range(2) for j in range(2))
                       for n in range(2)])
    terms = vae_loss(logits, targets, mu, logvar, beta=0.5)
    assert float(terms.recon) == pytest.approx(by_hand, rel=1e-6)
    assert float(terms.kl) == pytest.approx((0.943147 + 2.806853) / 2, abs=1e-5)
    assert float(terms.total) == pytest.approx(float(terms.recon) + 0.5 * float(terms.kl), rel=1e-6)


# -- one-hot ----------------------------------------------------------------------


def test_one_hot_round_trip() -> None:
    ids = torch.from_numpy(np.random.default_rng(1).integers(0, K, (3, 7, 9)).astype(np.uint8))
    x = one_hot(ids, K)
    assert x.shape == (3, K, 7, 9) and x.dtype == torch.float32
    assert torch.equal(x.sum(dim=1), torch.ones(3, 7, 9))
    assert torch.equal(x.argmax(dim=1).to(torch.uint8), ids)
    with pytest.raises(InputError, match=f"class id {K} out of range for {K} classes"):
        one_hot(torch.full((1, 2, 2), K, dtype=torch.uint8), K)


def test_frames_are_checked_before_use() -> None:
    m = ConvVae(CLASSES, 4, H, W)
    with pytest.raises(InputError, match=r"shape \(n, H, W\)"):
        encode(m, np.zeros((H, W), np.uint8))
    with pytest.raises(InputError, match="the model takes 96x48"):
        encode(m, np.zeros((1, 80, 160), np.uint8))
    with pytest.raises(InputError, match="integer class ids"):
        encode(m, np.zeros((1, H, W), np.float32))
    with pytest.raises(InputError, match=f"class ids 0..{K + 1}; valid ids are 0..{K - 1}"):
        encode(m, np.full((1, H, W), K + 1, np.uint8) * (np.arange(W) % 2).astype(np.uint8))


# -- parameters -------------------------------------------------------------------


def test_params_defaults_follow_carla_ppo() -> None:
    p = VaeParams()
    assert (p.latent_dim, p.beta, p.learning_rate, p.batch_size, p.val_fraction, p.patience_epochs) == (
        64, 1.0, 1e-4, 100, 0.1, 10)
    assert p.max_epochs >= p.patience_epochs and p.seed == 0 and p.hflip
    with pytest.raises(Exception):
        p.latent_dim = 95  # type: ignore[misc]


def test_params_from_dict() -> None:
    p = VaeParams.from_dict({"latent_dim": 95, "beta": 1, "max_epochs": 5})
    assert (p.latent_dim, p.max_epochs, p.patience_epochs) == (95, 5, 10)
    assert isinstance(p.beta, float)
    assert VaeParams.from_dict(p.to_dict()) == p
    with pytest.raises(ConfigError, match=r"vae: unknown key\(s\) latent; known keys: latent_dim"):
        VaeParams.from_dict({"latent": 64})
    with pytest.raises(ConfigError, match=r"train\.toml \[vae\]\.latent_dim = True: must be a positive integer"):
        VaeParams.from_dict({"latent_dim": True}, where="train.toml [vae]")
    with pytest.raises(ConfigError, match=r"vae\.val_fraction = 1\.0: must be a number strictly between"):
        VaeParams.from_dict({"val_fraction": 1.0})
    with pytest.raises(ConfigError, match=r"VaeParams\.learning_rate = 0"):
        VaeParams(learning_rate=0)


# -- training ---------------------------------------------------------------------


def test_early_stopping_counts_epochs_without_improvement() -> None:
    s = EarlyStopping(patience=2)
    seen = []
    for epoch, loss in enumerate([10.0, 8.0, 9.0, 7.5, 7.5, float("nan"), 1.0], start=1):
        seen.append(s.update(epoch, loss))
        if s.should_stop:
            break
    assert seen == [True, True, False, True, False, False]
    assert (s.best_epoch, s.best, s.bad_epochs) == (4, 7.5, 2)


def test_output_bias_starts_at_the_class_marginals() -> None:
    frames = synthetic_frames(10)
    m = ConvVae(CLASSES, 4, H, W)
    vae.init_output_bias(m, frames)
    freq = np.bincount(frames.ravel(), minlength=K) / frames.size
    logits = m.decoder[-1].bias.detach().numpy()
    p = np.exp(logits) / np.exp(logits).sum()
    assert np.allclose(p[freq > 0], freq[freq > 0], atol=1e-3)
    assert (p[freq == 0] < 1e-4).all()


TINY = dict(latent_dim=8, batch_size=16, max_epochs=2, patience_epochs=5, learning_rate=1e-3, seed=3)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, vae.TrainResult, npt.NDArray[np.uint8]]:
    frames = synthetic_frames(60)
    out = tmp_path_factory.mktemp("vae") / "run"
    res = train_vae(frames, VaeParams(**TINY), out, progress=False)
    return out, res, frames


def test_training_writes_model_and_log(tiny_run: tuple[Path, vae.TrainResult, npt.NDArray[np.uint8]]) -> None:
    out, res, _ = tiny_run
    assert res.model_path == out / "vae.pt" and res.model_path.is_file()
    log = rows(out / "train_log.csv")
    assert list(log[0]) == list(vae.LOG_COLUMNS)
    assert [int(r["epoch"]) for r in log] == [1, 2] and res.epochs == 2 and not res.stopped_early
    for r in log:
        for part in ("train", "val"):
            recon, kl, total = (float(r[f"{part}_{k}"]) for k in ("recon", "kl", "total"))
            assert total == pytest.approx(recon + kl, abs=1e-3)
        assert float(r["seconds"]) > 0
    val = [float(r["val_total"]) for r in log]
    assert val[1] < val[0], val
    assert res.best_epoch == 2 and [int(r["best"]) for r in log] == [1, 1]
    assert len(res.val_indices) == 6 and len(res.train_indices) == 54
    assert not set(res.val_indices) & set(res.train_indices)


def test_training_is_deterministic_for_a_seed(tmp_path: Path) -> None:
    frames = synthetic_frames(24, seed=5)
    params = VaeParams(**{**TINY, "max_epochs": 1})
    a = train_vae(frames, params, tmp_path / "a", progress=False)
    b = train_vae(frames, params, tmp_path / "b", progress=False)
    assert rows(a.log_path)[0]["val_total"] == rows(b.log_path)[0]["val_total"]
    ma, mb = load_vae(a.model_path), load_vae(b.model_path)
    for (k, va), vb in zip(ma.state_dict().items(), mb.state_dict().values()):
        assert torch.equal(va, vb), k


def test_early_stopping_keeps_the_best_epoch(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Scripted validation losses: best at epoch 2, then two epochs without
    improvement end the run (patience 2) long before max_epochs."""
    val = iter([10.0, 8.0, 9.0, 8.5, 1.0])
    monkeypatch.setattr(vae, "_train_epoch", lambda *a: {"recon": 1.0, "kl": 0.5, "total": 1.5})
    monkeypatch.setattr(vae, "_evaluate", lambda *a: {"recon": 0.0, "kl": 0.0, "total": next(val)})
    params = VaeParams(**{**TINY, "max_epochs": 50, "patience_epochs": 2})
    res = train_vae(synthetic_frames(12), params, tmp_path, progress=False)
    assert (res.epochs, res.best_epoch, res.best_val_loss, res.stopped_early) == (4, 2, 8.0, True)
    assert [int(r["best"]) for r in rows(res.log_path)] == [1, 1, 0, 0]
    saved = torch.load(res.model_path, weights_only=True)
    assert saved["epoch"] == 2 and saved["val_loss"] == 8.0


def test_training_refuses_to_overwrite_a_run(tiny_run: tuple[Path, vae.TrainResult, npt.NDArray[np.uint8]]) -> None:
    out, _, frames = tiny_run
    with pytest.raises(FileExistsError, match="already holds a VAE run"):
        train_vae(frames, VaeParams(**TINY), out, progress=False)


# -- saved models, encoding, pictures ----------------------------------------------


def test_load_and_encode(tiny_run: tuple[Path, vae.TrainResult, npt.NDArray[np.uint8]]) -> None:
    out, _, frames = tiny_run
    m = load_vae(out)  # the directory or the file
    assert not m.training and not any(p.requires_grad for p in m.parameters())
    assert m.classes == CLASSES and m.image_hw == (H, W) and m.params == VaeParams(**TINY)
    z = encode(m, frames)
    assert z.shape == (60, 8) and z.dtype == np.float32 and np.isfinite(z).all()
    assert np.array_equal(z, encode(m, frames))
    assert np.allclose(z, encode(m, frames, batch_size=7), atol=1e-5)
    with torch.inference_mode():
        mu, _ = m.encode_dist(one_hot(torch.from_numpy(frames[:4]), K))
    assert np.allclose(z[:4], mu.numpy(), atol=1e-6)
    # Different scenes, different codes.
    assert np.abs(z[0] - z[1]).max() > 1e-4
    rec = reconstruct(m, frames[:5])
    assert rec.shape == (5, H, W) and rec.dtype == np.uint8 and int(rec.max()) < K


def test_load_rejects_missing_and_foreign_files(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="VAE model not found"):
        load_vae(tmp_path / "nothing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(CoralError, match="junk.pt: not a readable VAE model"):
        load_vae(tmp_path / "junk.pt")
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(CoralError, match="not a coral VAE model"):
        load_vae(tmp_path / "other.pt")


def test_reconstruction_grid(tiny_run: tuple[Path, vae.TrainResult, npt.NDArray[np.uint8]], tmp_path: Path) -> None:
    from PIL import Image

    out, _, frames = tiny_run
    m = load_vae(out)
    gap = vae.GRID_GAP_PX
    p = save_reconstruction_grid(m, frames, tmp_path / "grid.png", n=8)
    img = np.asarray(Image.open(p).convert("RGB"))
    assert img.shape == (2 * H + gap, 8 * W + 7 * gap, 3)
    lut = vae.palette(CLASSES)
    assert np.array_equal(img[:H, :W], lut[frames[0]])
    assert np.array_equal(img[:H, 3 * (W + gap):3 * (W + gap) + W], lut[frames[3]])
    assert np.array_equal(img[H + gap:, :W], lut[reconstruct(m, frames[:1])[0]])
    p3 = save_reconstruction_grid(m, frames[:3], tmp_path / "grid3.png")
    assert Image.open(p3).size == (3 * W + 2 * gap, 2 * H + gap)


def test_palette_is_fixed_and_covers_every_class() -> None:
    lut = vae.palette(CLASSES)
    assert lut.shape == (K, 3) and len({tuple(c) for c in lut}) == K
    assert tuple(lut[CLASSES.index("road")]) == (128, 64, 128)
    assert vae.palette(["road", "unheard_of"]).shape == (2, 3)


def test_frame_set_round_trip(tmp_path: Path) -> None:
    fs = FrameSet(synthetic_frames(5), CLASSES, {"town": "grid-0", "seed": 1},
                  {"speed_mps": np.arange(5, dtype=np.float32)})
    fs.save(tmp_path / "f.npz")
    back = load_frames(tmp_path / "f.npz")
    assert np.array_equal(back.frames, fs.frames) and back.classes == CLASSES
    assert back.meta["town"] == "grid-0" and back.meta["format"] == vae.FRAMES_FORMAT
    assert np.array_equal(back.per_frame["speed_mps"], fs.per_frame["speed_mps"])
    with pytest.raises(FileNotFoundError):
        load_frames(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(CoralError, match="junk.npz: not a readable .npz frame set"):
        load_frames(tmp_path / "junk.npz")
    np.savez(tmp_path / "bad.npz", x=np.zeros(3))
    with pytest.raises(CoralError, match="not a coral frame set"):
        load_frames(tmp_path / "bad.npz")


# -- data collection --------------------------------------------------------------


def test_noise_process_has_the_drawn_spread() -> None:
    """The OU offset's stationary spread is the drawn level; the speed cap
    cuts the throttle and brakes only above it."""
    n, dt = 400, 0.05
    ap = NoisyAutopilot(n, dt, np.random.default_rng(0),
                        DrivingNoise(steer_std=(0.2, 0.2), speed_cap_mps=(5.0, 5.0)))
    zeros = np.zeros((n, 3), np.float32)
    steer = []
    for k in range(400):
        speed = np.where(np.arange(n) % 2 == 0, 7.0, 3.0).astype(np.float32)
        a = ap.actions(zeros + np.array([0, 0.5, 0], np.float32), speed)
        if k >= 100:  # past the start-up from zero offset (5 correlation times)
            steer.append(a[:, 0])
    assert np.std(np.concatenate(steer)) == pytest.approx(0.2, rel=0.1)
    assert (a[0::2, 1] == 0).all() and np.allclose(a[0::2, 2], 2.0 / 8.0)
    assert (a[1::2, 1] == 0.5).all() and (a[1::2, 2] == 0).all()


def test_noisy_autopilot_drives_off_centre_at_varied_speeds(world: World) -> None:
    """On the real simulator: the noise spreads the lateral deviation well
    beyond the clean autopilot's and the caps spread the speeds."""
    from coral.sim.quantities import QUANTITY

    def drive(noise: DrivingNoise | None) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        env = BatchEnv(world, 8, "{}", seed=4, threads=1)
        ap = NoisyAutopilot(8, 0.05, np.random.default_rng(4), noise) if noise else None
        lat, speed = [], []
        for k in range(600):
            a = env.autopilot_actions().copy()
            env.step(ap.actions(a, env.quantities()[:, QUANTITY["speed"]]) if ap else a)
            if ap is not None and env.done().any():
                ap.episodes_ended(env.done() != 0)
            if k >= 100:
                lat.append(np.abs(env.quantities()[:, QUANTITY["lateral_deviation"]]))
                speed.append(env.quantities()[:, QUANTITY["speed"]].copy())
        return np.concatenate(lat), np.concatenate(speed)

    lat0, _ = drive(None)
    lat, speed = drive(DrivingNoise())
    assert np.percentile(lat, 90) > 2 * np.percentile(lat0, 90) and np.percentile(lat, 90) > 0.3
    assert np.percentile(speed, 10) < 4.0 and np.percentile(speed, 90) > 6.0


class FakeCameraEnv:
    """A real BatchEnv with a stand-in camera (class ids from the pose), for
    testing the collection loop before the simulator has a camera."""

    def __init__(self, world: World, n_envs: int, config: str = "{}", seed: int = 0, threads: int = 0) -> None:
        cfg = json.loads(config)
        self.cam = cfg.pop("camera")
        self.inner = BatchEnv(world, n_envs, json.dumps(cfg), seed=seed, threads=threads)
        self.calls = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def camera(self) -> npt.NDArray[np.uint8]:
        self.calls += 1
        h, w = self.cam["height_px"], self.cam["width_px"]
        p = self.inner.poses()
        rows_ = np.arange(h)[None, :, None]
        horizon = (h // 2 + 4 * np.sin(p[:, 2]))[:, None, None]
        img = np.where(rows_ < horizon, 0, 1) + (np.floor(np.abs(p[:, 0]))[:, None, None] % 2) * (rows_ >= horizon)
        return np.broadcast_to(img, (len(p), h, w)).astype(np.uint8)


def test_collection_loop_with_a_stand_in_camera(world: World, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(vae, "BatchEnv", FakeCameraEnv)
    kw: dict[str, Any] = dict(n_envs=4, every_steps=5, threads=1, progress=False)
    fs = collect_frames(world, 50, 2, tmp_path / "frames.npz", **kw)
    assert fs.frames.shape == (50, 80, 160) and fs.frames.dtype == np.uint8
    back = load_frames(tmp_path / "frames.npz")
    assert np.array_equal(back.frames, fs.frames) and back.classes == CLASSES
    assert back.meta["town"] == "grid-0" and back.meta["seed"] == 2 and back.meta["camera"]["width_px"] == 160
    pf = back.per_frame
    assert all(len(v) == 50 for v in pf.values())
    # Every k-th step at most, and only after moving min_move_m, per env and episode.
    for e in range(4):
        for ep in np.unique(pf["episode"][pf["env"] == e]):
            sel = (pf["env"] == e) & (pf["episode"] == ep)
            assert (np.diff(pf["step"][sel]) >= 5).all()
            assert (np.hypot(np.diff(pf["x_m"][sel]), np.diff(pf["y_m"][sel])) >= 1.0 - 1e-9).all()
    again = collect_frames(world, 50, 2, None, **kw)
    assert np.array_equal(again.frames, fs.frames)
    assert np.array_equal(again.per_frame["steer_offset"], pf["steer_offset"])
    other = collect_frames(world, 50, 3, None, **kw)
    assert not np.array_equal(other.per_frame["x_m"], pf["x_m"])
    with pytest.raises(FileExistsError):
        collect_frames(world, 50, 2, tmp_path / "frames.npz", **kw)


def test_collection_without_a_camera_says_so(world: World, monkeypatch: pytest.MonkeyPatch) -> None:
    class NoCamera:
        pass

    monkeypatch.setattr(vae, "BatchEnv", NoCamera)
    with pytest.raises(CoralError, match="no camera"):
        collect_frames(world, 10, 0, None, progress=False)


def test_collection_on_the_simulator_camera(world: World, tmp_path: Path) -> None:
    if not hasattr(BatchEnv, "camera"):
        pytest.skip("simulator built without camera")
    import coral

    fs = collect_frames(world, 48, 0, tmp_path / "frames.npz", n_envs=4, every_steps=20, threads=1,
                        progress=False)
    assert fs.frames.shape == (48, 80, 160) and fs.frames.dtype == np.uint8
    assert fs.classes == tuple(getattr(coral, "CAMERA_CLASSES", None) or coral._sim.camera_classes()) == CLASSES
    assert int(fs.frames.max()) < K
    road = CLASSES.index("road")
    assert np.mean([(f == road).any() for f in fs.frames]) > 0.5
    again = collect_frames(world, 48, 0, None, n_envs=4, every_steps=20, threads=1, progress=False)
    assert np.array_equal(again.frames, fs.frames)


# -- command line -----------------------------------------------------------------


def test_cli_train(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    FrameSet(synthetic_frames(30), CLASSES, {"town": "synthetic"}).save(tmp_path / "frames.npz")
    out = tmp_path / "vae"
    argv = ["vae", "train", "--data", str(tmp_path / "frames.npz"), "--latent", "6", "--out", str(out),
            "--max-epochs", "1", "--batch-size", "10", "--set", "learning_rate=1e-3", "--threads", "1", "--quiet"]
    assert main(argv) == 0
    assert "best epoch 1 of 1" in capsys.readouterr().out
    assert {p.name for p in out.iterdir()} >= {"vae.pt", "train_log.csv", "recon.png"}
    assert load_vae(out).latent_dim == 6
    assert main(argv) == 2
    assert "already holds a VAE run" in capsys.readouterr().err
    assert main([*argv, "--force", "--set", "latent=3"]) == 2
    assert "unknown key(s) latent" in capsys.readouterr().err
    # --resume keeps the run's settings (latent 6, batch 10, lr 1e-3) and
    # takes a new epoch limit.
    base = ["vae", "train", "--data", str(tmp_path / "frames.npz"), "--out", str(out), "--threads", "1", "--quiet"]
    assert main([*base, "--resume", "--max-epochs", "2"]) == 0
    assert "best epoch" in capsys.readouterr().out and len(rows(out / "train_log.csv")) == 2
    assert main([*base, "--resume", "--latent", "5"]) == 2
    assert "latent_dim = 6; only max_epochs may change" in capsys.readouterr().err
    assert main([*base, "--resume", "--force"]) == 2
    assert "pick one" in capsys.readouterr().err


def test_cli_collect(tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    if not hasattr(BatchEnv, "camera"):
        monkeypatch.setattr(vae, "BatchEnv", FakeCameraEnv)
    out = tmp_path / "data"
    assert main(["vae", "collect", "--map", "compact", "--frames", "40", "--envs", "4", "--every", "5",
                 "--threads", "1", "--out", str(out), "--quiet"]) == 0
    assert "40 frames of 160x80 px from compact-0" in capsys.readouterr().out
    assert load_frames(out / "frames.npz").frames.shape == (40, 80, 160)
    assert (out / "frames.png").is_file()


def test_cli_help_states_the_params_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["vae", "train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    p = VaeParams()
    for stated in (f"default {p.latent_dim},", f"(default {p.max_epochs})", f"(default {p.patience_epochs})",
                   f"(default {p.batch_size})", f"(default {p.seed})", f"{p.val_fraction:.0%} validation"):
        assert stated.replace("%", " %") in text, stated


def test_a_resumed_run_goes_on_exactly_as_an_uninterrupted_one(tmp_path: Path) -> None:
    frames = synthetic_frames(40, seed=7)
    params = VaeParams(**{**TINY, "max_epochs": 4})
    whole = train_vae(frames, params, tmp_path / "whole", progress=False)
    train_vae(frames, VaeParams(**{**TINY, "max_epochs": 2}), tmp_path / "cut", progress=False)
    assert [int(r["epoch"]) for r in rows(tmp_path / "cut" / "train_log.csv")] == [1, 2]
    with pytest.raises(FileExistsError, match="--resume it"):
        train_vae(frames, params, tmp_path / "cut", progress=False)
    resumed = train_vae(frames, params, tmp_path / "cut", progress=False, resume=True)
    assert (resumed.epochs, resumed.best_epoch, resumed.best_val_loss) == (whole.epochs, whole.best_epoch,
                                                                          whole.best_val_loss)
    strip = [{k: v for k, v in r.items() if k != "seconds"} for r in rows(whole.log_path)]
    assert [{k: v for k, v in r.items() if k != "seconds"} for r in rows(resumed.log_path)] == strip
    ma, mb = load_vae(whole.model_path), load_vae(resumed.model_path)
    for (k, va), vb in zip(ma.state_dict().items(), mb.state_dict().values()):
        assert torch.equal(va, vb), k
    # Nothing left to do: resuming a finished run returns it unchanged.
    again = train_vae(frames, params, tmp_path / "cut", progress=False, resume=True)
    assert again.epochs == 4 and len(rows(again.log_path)) == 4


def test_resume_refuses_other_settings_frames_or_no_state(tmp_path: Path) -> None:
    frames = synthetic_frames(20, seed=8)
    train_vae(frames, VaeParams(**{**TINY, "max_epochs": 1}), tmp_path / "run", progress=False)
    with pytest.raises(ConfigError, match=r"latent_dim = 8; only max_epochs may change"):
        train_vae(frames, VaeParams(**{**TINY, "latent_dim": 4}), tmp_path / "run", progress=False, resume=True)
    with pytest.raises(InputError, match="not the ones the run was trained on"):
        train_vae(synthetic_frames(20, seed=9), VaeParams(**TINY), tmp_path / "run", progress=False, resume=True)
    with pytest.raises(FileNotFoundError, match="no VAE training state"):
        train_vae(frames, VaeParams(**TINY), tmp_path / "none", progress=False, resume=True)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "train_state.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="not a VAE training state"):
        train_vae(frames, VaeParams(**TINY), tmp_path / "bad", progress=False, resume=True)
