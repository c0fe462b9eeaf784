"""Replay pictures: recording, frames, GIF/MP4, whole-map overview."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from coral import World
from coral.cli import main
from coral.evaluation.protocol import evaluate, sample_episode_list, save_episode_list
from coral.envs.topdown import ROAD, VEHICLE
from coral.viz.replay import record_episode, render_map
from coral.envs.topdown import Painter


@pytest.fixture(scope="module")
def episode(world: World) -> str:
    return sample_episode_list(world, 1, 20.0, 40.0, seed=2)[0]


def test_record_matches_evaluation(world: World, episode: str) -> None:
    rp = record_episode(world, episode, "autopilot", every=10)
    want = evaluate("autopilot", world, [episode], n_envs=1)[0]
    assert rp.summary["steps"] == want["steps"] and rp.summary["reason"] == want["reason"] == "goal"
    assert len(rp.trail) == want["steps"] + 1
    steps = [f.step for f in rp.frames]
    assert steps[0] == 0 and steps[-1] == want["steps"] and all(s % 10 == 0 for s in steps[:-1])
    assert rp.frames[-1].reason == "goal" and rp.frames[0].reason is None
    f = rp.frames[1]
    assert f.lidar_m.shape == (64,) and np.all((f.lidar_m >= 0) & (f.lidar_m <= 30.0))
    assert len(f.lights) == len(world.geometry()["lights"]) and set(f.lights) <= {1, 2, 3}
    # The first frame is the start pose.
    start = json.loads(episode)["start"]
    assert (rp.frames[0].x, rp.frames[0].y) == pytest.approx((start["x"], start["y"]))


def test_frame_shows_vehicle_and_road(world: World, episode: str) -> None:
    rp = record_episode(world, episode, "autopilot", every=20, config={"lidar": {"n_bins": 16}})
    assert rp.frames[1].lidar_m.shape == (16,)
    img = Painter(world).frame(rp, 1, size_px=320)
    assert img.size == (320, 320) and img.mode == "RGB"
    px = np.asarray(img).reshape(-1, 3)
    # The vehicle's red and the road's grey are both on the picture.
    assert (np.abs(px - np.array(VEHICLE)).sum(axis=1) < 40).sum() > 50
    assert (np.abs(px - np.array(ROAD)).sum(axis=1) < 30).sum() > 1000
    # The vehicle is drawn at the centre of the vehicle-centred view.
    centre = np.asarray(img)[150:170, 150:170].reshape(-1, 3)
    assert (np.abs(centre - np.array(VEHICLE)).sum(axis=1) < 40).any()


def test_cli_render_frames_gif_mp4(tmp_path: Path, world: World, episode: str) -> None:
    lst = tmp_path / "l.jsonl"
    save_episode_list(lst, [episode, episode])
    out = tmp_path / "r"
    assert main(["render", "--episodes", str(lst), "--index", "1", "--autopilot", "--out", str(out), "--every", "25",
                 "--size", "200", "--gif", "--mp4", "--quiet"]) == 0
    frames = sorted((out / "frames").glob("frame_*.png"))
    steps = evaluate("autopilot", world, [episode], n_envs=1)[0]["steps"]
    assert len(frames) == len(range(0, steps, 25)) + (0 if steps % 25 == 0 else 1)
    assert frames[0].name == "frame_00000.png" and frames[-1].name == f"frame_{steps:05d}.png"
    for f in frames:
        with Image.open(f) as im:
            assert im.size == (200, 200)
    with Image.open(out / "replay.gif") as g:
        assert g.format == "GIF" and g.size == (200, 200) and g.n_frames == len(frames)
    with Image.open(out / "overview.png") as ov:
        assert ov.size == (900, 900)
    mp4 = out / "replay.mp4"
    assert mp4.stat().st_size > 1000 and mp4.read_bytes()[4:8] == b"ftyp"
    assert not [p for p in out.iterdir() if p.name.startswith(".")], "no temporary files left"


def test_cli_render_single_spec_and_errors(tmp_path: Path, episode: str, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "ep.json"
    spec.write_text(json.dumps(json.loads(episode), indent=1))
    out = tmp_path / "r"
    assert main(["render", "--episode", str(spec), "--random", "--out", str(out), "--every", "400", "--size", "128",
                 "--overview", "--quiet"]) == 0
    assert (out / "frames" / "frame_00000.png").is_file()
    assert main(["render", "--episodes", str(tmp_path / "none.jsonl"), "--autopilot", "--out", str(out)]) == 2
    assert "not found" in capsys.readouterr().err


def test_render_map(tmp_path: Path) -> None:
    p = render_map(World.town("compact", 0), tmp_path / "map.png", size_px=512)
    with Image.open(p) as im:
        assert im.format == "PNG" and im.height in (511, 512, 513) and im.width > 512  # map + legend panel


def test_map_layer_draws_every_shape() -> None:
    from coral.envs.topdown import OBSTACLE
    from coral.envs.topdown import MapLayer, View

    g = {
        "lanes": [{"type": "driving", "left": [(-20, 2), (20, 2)], "right": [(-20, -2), (20, -2)],
                   "left_mark": "doublesolid", "right_mark": "broken", "junction": None}],
        "junctions": [[(5, 5), (9, 5), (9, 9)]],
        "lights": [{"position": (0, -3), "stop_lines": [((0, 2), (0, -2))]}],
        "obstacles_json": json.dumps([
            {"shape": {"type": "polygon", "points": [[-10, 5], [-6, 5], [-6, 9], [-10, 9]]}, "height_m": 5,
             "class": "building"},
            {"shape": {"type": "circle", "center": [8, -6], "radius_m": 1.0}, "height_m": 5, "class": "tree"},
            {"shape": {"type": "box", "center": [-8, -6], "half_length_m": 1, "half_width_m": 1, "yaw_rad": 0.5},
             "height_m": 1, "class": "parked_vehicle"},
        ]),
    }
    layer = MapLayer.from_geometry(g)
    assert len(layer.obstacles) == 3 and layer.classes == {"building": 1, "tree": 1, "parked_vehicle": 1}
    img = Image.new("RGB", (200, 200), (0, 0, 0))
    view = View(0.0, 0.0, 5.0, 200, 200)
    layer.draw(img, view, [3])
    a = np.asarray(img)
    px = lambda x, y: tuple(a[int(100 - 5 * y), int(100 + 5 * x)])  # noqa: E731
    assert px(-8, 7) == OBSTACLE["building"][0] and px(8, -6) == OBSTACLE["tree"][0]
    assert px(-8, -6) == OBSTACLE["parked_vehicle"][0] and px(-15, 0) == ROAD
    assert px(0, 0.9) == (240, 40, 40), "the stop line takes its light's state (red)"


def test_frames_draw_the_traffic(world: World, episode: str) -> None:
    from coral.envs.topdown import AGENT, View

    rp = record_episode(world, episode, "autopilot", every=5, config={"traffic": {"vehicles_per_km": 30.0}})
    assert all(f.agents.shape[1] == 7 for f in rp.frames) and all(len(f.agents) > 0 for f in rp.frames)
    # The frames follow the traffic: NPCs move between frames.
    assert not np.array_equal(rp.frames[0].agents[:, :2], rp.frames[-1].agents[:, :2])
    painter, size, view_m = Painter(world), 320, 60.0
    fill = np.array(AGENT[1][1])
    seen = 0
    for k, f in enumerate(rp.frames):
        view = View(f.x, f.y, size / view_m, size, size)
        # NPC centres well inside the picture, clear of the ego and the HUD.
        inside = [(a, view.px(a[None, :2])[0]) for a in f.agents
                  if np.hypot(a[0] - f.x, a[1] - f.y) > 6.0]
        inside = [(a, (int(u), int(v))) for a, (u, v) in inside if 20 <= u < size - 20 and 90 <= v < size - 20]
        if not inside:
            continue
        img = np.asarray(painter.frame(rp, k, size_px=size, view_m=view_m)).astype(int)
        bare = rp.frames[k].agents
        rp.frames[k].agents = bare[:0]
        without = np.asarray(painter.frame(rp, k, size_px=size, view_m=view_m)).astype(int)
        rp.frames[k].agents = bare
        for a, (u, v) in inside:
            assert np.abs(img[v, u] - fill).sum() <= 6, f"frame {k}: NPC at {a[:2]} drawn at pixel {(u, v)}"
            assert np.abs(without[v, u] - fill).sum() > 60, "the colour is the NPC's, not the map's"
            seen += 1
    assert seen >= 3, f"only {seen} NPCs in view"


def test_cli_render_with_traffic(tmp_path: Path, episode: str, capsys: pytest.CaptureFixture[str]) -> None:
    from coral.envs.topdown import AGENT

    lst = tmp_path / "l.jsonl"
    save_episode_list(lst, [episode])
    out = tmp_path / "r"
    assert main(["render", "--episodes", str(lst), "--autopilot", "--traffic", "vehicles_per_km=40", "--out",
                 str(out), "--every", "20", "--size", "240", "--view-m", "80", "--quiet"]) == 0
    fill = np.array(AGENT[1][1])
    hits = 0
    for f in sorted((out / "frames").glob("frame_*.png")):
        with Image.open(f) as im:
            px = np.asarray(im.convert("RGB")).reshape(-1, 3).astype(int)
        hits += int((np.abs(px - fill).sum(axis=1) <= 6).sum())
    assert hits > 50
    capsys.readouterr()
    assert main(["render", "--episodes", str(lst), "--autopilot", "--traffic", "vehicles_per_kilometre=4",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--traffic vehicles_per_kilometre" in err and "vehicles_per_km" in err
