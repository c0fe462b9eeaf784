"""The semantic front camera from Python: classes, frames, errors, terminal frames."""

from __future__ import annotations

import json

import numpy as np
import pytest

import coral
from coral import BatchEnv, World
from coral.envs.vec_env import CoralVecEnv

from conftest import ProgressReward

CAMERA = {"camera": {"enabled": True}}
SHORT = {"stage": {"d_min_m": 10.0, "d_max_m": 20.0, "tolerances": {}, "off_route": {
    "margin_m": 1.0, "curvature_margin_m": 1.0, "junction_margin_m": 1.0,
    "patience_steps": 10, "immediate_lane_widths": 1.5}}}


def test_class_names_in_id_order() -> None:
    assert coral.CAMERA_CLASSES == tuple(coral.camera_classes())
    assert coral.CAMERA_CLASSES[:3] == ("sky", "road", "lane_marking")
    # "pedestrian" was added last, so the ids before it kept their values.
    assert coral.CAMERA_CLASSES[-2:] == ("vehicle", "pedestrian") and len(coral.CAMERA_CLASSES) == 12
    assert coral.CAMERA_CLASSES.index("vehicle") == 10


def test_a_vae_from_before_the_pedestrian_class_encodes_frames_without_one_and_names_it_otherwise() -> None:
    pytest.importorskip("torch")
    from coral.systems.camera import VaeEncoder
    from coral.vae import ConvVae

    old = ConvVae(coral.CAMERA_CLASSES[:11], 8, 80, 160)  # its 11 input channels
    enc = VaeEncoder(old)
    frames = np.full((2, 80, 160), coral.CAMERA_CLASSES.index("road"), dtype=np.uint8)
    assert enc(frames).shape == (2, 8)
    frames[1, 40, 80] = coral.CAMERA_CLASSES.index("pedestrian")
    with pytest.raises(coral.InputError, match="'pedestrian' \\(id 11\\).*pedestrians_per_km"):
        enc(frames)


def test_frames_have_the_configured_shape_and_dtype(world: World) -> None:
    env = BatchEnv(world, 3, json.dumps(CAMERA), seed=1)
    cam = env.camera()
    assert cam.shape == (3, 80, 160) and cam.dtype == np.uint8
    assert env.terminal_camera().shape == (3, 80, 160)
    assert cam.max() < len(coral.CAMERA_CLASSES)
    # No ground in the top row; road under the car (each env starts on a
    # driving lane).
    ground = [coral.CAMERA_CLASSES.index(c) for c in ("road", "lane_marking", "sidewalk", "ground", "terrain")]
    assert not np.isin(cam[:, 0, :], ground).any()
    assert np.all(np.isin(cam[:, 79, 80], ground[:2]))
    env.step(env.autopilot_actions())
    assert env.camera() is cam, "one array, overwritten in place"
    small = BatchEnv(world, 2, json.dumps({"camera": {"enabled": True, "width_px": 32, "height_px": 24}}))
    assert small.camera().shape == (2, 24, 32)


def test_disabled_camera_raises_config_error(world: World) -> None:
    env = BatchEnv(world, 2, seed=1)
    with pytest.raises(coral.ConfigError, match=r"camera is disabled; set config camera.enabled = true"):
        env.camera()
    with pytest.raises(coral.ConfigError, match="camera.enabled"):
        env.terminal_camera()


def test_bad_camera_config_names_the_field(world: World) -> None:
    for cfg, field in [({"width_px": 0}, "camera.width_px"), ({"hfov_deg": 200}, "camera.hfov_deg"),
                       ({"pitch_deg": 80}, "camera.pitch_deg")]:
        with pytest.raises(coral.ConfigError, match=field):
            BatchEnv(world, 1, json.dumps({"camera": cfg}))
        with pytest.raises(coral.ConfigError, match=field):
            world.render_camera(0.0, 0.0, 0.0, json.dumps(cfg))
    with pytest.raises(coral.ParseError, match="widht_px"):
        BatchEnv(world, 1, json.dumps({"camera": {"widht_px": 3}}))


def test_terminal_camera_holds_the_last_frame(world: World) -> None:
    env = BatchEnv(world, 4, json.dumps({**CAMERA, **SHORT}), seed=2)
    ended = 0
    for _ in range(400):
        poses = env.poses().copy()
        env.step(env.autopilot_actions())
        done = env.done()
        for i in np.flatnonzero(done):
            ended += 1
            term = env.terminal_camera()[i]
            # The episode's last pose is within one step of the pose before it.
            last = world.render_camera(*poses[i])
            assert (term == last).mean() > 0.5
            assert not np.array_equal(term, env.camera()[i]), "a new episode started"
        if ended >= 4:
            break
    assert ended >= 4


def test_render_camera_matches_the_batch(world: World) -> None:
    env = BatchEnv(world, 2, json.dumps(CAMERA), seed=5)
    for i, (x, y, yaw) in enumerate(env.poses()):
        frame = world.render_camera(float(x), float(y), float(yaw))
        assert frame.shape == (80, 160) and frame.dtype == np.uint8
        np.testing.assert_array_equal(frame, env.camera()[i])


def test_vec_env_passthroughs(world: World) -> None:
    venv = CoralVecEnv(2, reward_fn=ProgressReward(), world=world, config={**CAMERA, **SHORT}, seed=3)
    cam = venv.camera()
    assert cam.shape == (2, 80, 160)
    saw_done = False
    for _ in range(400):
        venv.step_async(venv.autopilot_actions())
        _, _, dones, _ = venv.step_wait()
        assert venv.camera() is cam, "one array, overwritten in place"
        if dones.any():
            saw_done = True
            assert venv.terminal_camera().shape == (2, 80, 160)
            break
    assert saw_done
    off = CoralVecEnv(1, reward_fn=ProgressReward(), world=world)
    with pytest.raises(coral.ConfigError, match="camera.enabled"):
        off.camera()


def test_single_env_camera_follows_the_returned_observation(world: World) -> None:
    from coral.envs.gym_env import CoralEnv

    env = CoralEnv(reward_fn=ProgressReward(), world=world, config={**CAMERA, **SHORT}, seed=4)
    env.reset(seed=4)
    x, y, yaw = env.sim.poses()[0]
    np.testing.assert_array_equal(env.camera(), world.render_camera(float(x), float(y), float(yaw)))
    for _ in range(600):
        x, y, yaw = env.sim.poses()[0]
        _, _, terminated, truncated, _ = env.step(env.sim.autopilot_actions()[0])
        if terminated or truncated:
            # The episode's last frame, not the next episode's first.
            assert (env.camera() == world.render_camera(float(x), float(y), float(yaw))).mean() > 0.5
            assert not np.array_equal(env.camera(), env.sim.camera()[0])
            break
    else:
        pytest.fail("no episode ended")
    env.reset()
    np.testing.assert_array_equal(env.camera(), env.sim.camera()[0])
    off = CoralEnv(reward_fn=ProgressReward(), world=world)
    off.reset()
    with pytest.raises(coral.ConfigError, match="camera.enabled"):
        off.camera()
    with pytest.raises(coral.InputError, match="numeric"):
        off.step(np.array(["a", "b", "c"]))
