"""Replays as pictures: an episode played with a policy on one env and
drawn frame by frame (PNG frames, GIF, MP4; ``coral render``), and whole-map
overviews. The drawing itself is :mod:`coral.envs.topdown`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import numpy.typing as npt
from PIL import Image, ImageDraw

from coral._sim import BatchEnv, World, default_config
from coral.common.atomic import atomic_path
from coral.envs.topdown import (_arr, _font, AGENT, Frame, GRASS, LIGHT, LIGHT_UNKNOWN, MapLayer, OBSTACLE,
                                OTHER_OBSTACLE, Painter, Replay, RGB, ROAD, ROUTE, _scale_bar, SIDEWALK, SS, TRAIL,
                                VEHICLE, View, WHITE, YELLOW)
from coral.evaluation.protocol import Policy, RandomPolicy, act, eval_config
from coral.sim.layout import ObservationLayout
from coral.sim.quantities import QUANTITY, REASONS

def record_episode(world: World, spec: str, policy: Policy, *, stage: Mapping[str, Any] | None = None,
                   config: Mapping[str, Any] | None = None, every: int = 1, seed: int = 0) -> Replay:
    """Replays ``spec`` with ``policy`` on a 1-env ``BatchEnv`` in evaluation
    mode; records a :class:`Frame` every ``every`` steps (and the first and
    last step), each with the other road users as they were then."""
    if every < 1:
        raise ValueError(f"every: {every} must be >= 1")
    observer = getattr(policy, "observer", None)
    cfg = eval_config(stage, {**getattr(policy, "env_config", {}), **dict(config or {})})
    full = json.loads(default_config())
    lidar_cfg = {**full["lidar"], **dict(cfg.get("lidar", {}))}
    env = BatchEnv(world, 1, json.dumps(cfg), seed=seed, threads=1, episodes=[spec])
    n_bins = int(lidar_cfg["n_bins"])
    lidar = ObservationLayout.for_env(cfg).stream("lidar") if n_bins > 0 else slice(0, 0)
    rng = RandomPolicy(seed) if policy == "random" else None
    doc = json.loads(spec)
    route = _arr([(w["x"], w["y"]) for w in doc["route"]["waypoints"]])

    def frame(step: int, obs: npt.NDArray[np.float32], reason: str | None) -> Frame:
        # At the end, the pose and traffic the episode ended with (the
        # env has gone idle or on to another episode).
        pose = env.terminal_poses()[0] if reason is not None else env.poses()[0]
        x, y, yaw = (float(v) for v in pose)
        q = env.quantities()[0]
        return Frame(step, x, y, yaw, float(q[QUANTITY["speed"]]) if step else 0.0,
                     np.asarray(obs[lidar], dtype=np.float64) * float(lidar_cfg["range_m"]),
                     list(env.light_states(0)), int(q[QUANTITY["light_state"]]) if step else 0,
                     float(q[QUANTITY["light_distance"]]) if step else -1.0, reason,
                     env.terminal_agent_poses(0) if reason is not None else env.agent_poses(0))

    frames = [frame(0, env.obs()[0], None)]
    trail = [env.poses()[0].copy()]
    step = 0
    summary: dict[str, Any] = {}
    while True:
        if policy == "autopilot":
            a = env.autopilot_actions()
        elif rng is not None:
            a = rng.actions([0])
        else:
            assert callable(policy)
            obs = observer(env) if observer is not None else env.obs()
            # Called as the evaluation calls it, so the replay is the evaluated episode.
            a = np.ascontiguousarray(act(policy, obs))
        env.step(a)
        step += 1
        trail.append(env.poses()[0].copy())
        if env.done()[0]:
            s = env.summaries()[0]
            summary = dict(s) if s is not None else {"reason": REASONS.get(int(env.reasons()[0]), "?")}
            frames.append(frame(step, env.terminal_obs()[0], str(summary["reason"])))
            break
        if step % every == 0:
            frames.append(frame(step, env.obs()[0], None))
    vehicle = {**full["vehicle"], **dict(cfg.get("vehicle", {}))}
    return Replay(world.name, route, float(cfg.get("goal_radius_m", full["goal_radius_m"])),
                  float(lidar_cfg["fov_deg"]), float(lidar_cfg["range_m"]), np.asarray(trail), frames, summary,
                  float(vehicle["length_m"]), float(vehicle["width_m"]))


# -- drawing frames -------------------------------------------------------------------------------



def _save_png(img: Image.Image, path: Path) -> None:
    with atomic_path(path, suffix=".png") as tmp:
        img.save(tmp, format="PNG", optimize=False, compress_level=6)


def render_episode(world: World, spec: str, policy: Policy, out: Path, *, stage: Mapping[str, Any] | None = None,
                   config: Mapping[str, Any] | None = None, every: int = 4, size_px: int = 640, view_m: float = 60.0,
                   overview: bool = False, gif: bool = False, mp4: bool = False, title: str = "", seed: int = 0,
                   quiet: bool = False) -> dict[str, Any]:
    """Replays one episode and writes ``out/frames/frame_NNNNN.png`` (NNNNN =
    the step), ``out/overview.png`` and optionally ``out/replay.gif`` and
    ``out/replay.mp4`` (played at real time: ``every`` steps of 50 ms per
    frame). Returns the frame count, termination reason, steps and files."""
    rp = record_episode(world, spec, policy, stage=stage, config=config, every=every, seed=seed)
    painter = Painter(world)
    frames_dir = out / "frames"
    frames_dir.mkdir(parents=True, exist_ok=True)
    for old in frames_dir.glob("frame_*.png"):
        old.unlink()
    files: list[Path] = []
    images: list[Image.Image] = []
    for k in range(len(rp.frames)):
        img = painter.frame(rp, k, size_px=size_px, view_m=view_m, overview=overview, title=title)
        p = frames_dir / f"frame_{rp.frames[k].step:05d}.png"
        _save_png(img, p)
        if gif or mp4:
            images.append(img)
        if not quiet and (k % 25 == 0 or k == len(rp.frames) - 1):
            print(f"  frame {k + 1}/{len(rp.frames)}", file=sys.stderr, flush=True)
    files.append(frames_dir)
    ov = out / "overview.png"
    _save_png(painter.overview(rp, size_px=max(size_px, 900), title=title), ov)
    files.append(ov)
    ms = int(round(every * 50))
    if gif:
        g = out / "replay.gif"
        palette = _gif_palette(images)
        pal = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
        with atomic_path(g, suffix=".gif") as tmp:
            pal[0].save(tmp, format="GIF", save_all=True, append_images=pal[1:], duration=ms, loop=0, optimize=False)
        files.append(g)
    if mp4:
        files.append(write_mp4(images, out / "replay.mp4", fps=1000.0 / ms))
    return {"frames": len(rp.frames), "reason": rp.summary.get("reason"), "steps": len(rp.trail) - 1,
            "summary": rp.summary, "files": files}


def _gif_palette(images: Sequence[Image.Image]) -> Image.Image:
    """One 256-colour palette for all GIF frames, from three frames and
    large swatches of the signal colours (so a few pixels of a green light
    keep their colour)."""
    sample = [images[0], images[len(images) // 2], images[-1]]
    w, h = sum(im.width for im in sample), max(im.height for im in sample)
    keys: list[RGB] = [*LIGHT.values(), VEHICLE, *(fill for _, fill, _ in AGENT.values()), ROUTE[:3], TRAIL, YELLOW,
                       WHITE, ROAD, SIDEWALK, GRASS]
    sw = max(8, w // len(keys))
    strip = Image.new("RGB", (max(w, sw * len(keys)), h + sw), (0, 0, 0))
    x = 0
    for im in sample:
        strip.paste(im.convert("RGB"), (x, 0))
        x += im.width
    d = ImageDraw.Draw(strip)
    for k, c in enumerate(keys):
        d.rectangle([k * sw, h, (k + 1) * sw, h + sw], fill=c)
    return strip.quantize(colors=256, method=Image.Quantize.MEDIANCUT)


def write_mp4(images: Sequence[Image.Image], path: Path, fps: float) -> Path:
    """H.264 MP4 of RGB frames (imageio-ffmpeg), written atomically."""
    import imageio.v2 as imageio

    with atomic_path(path, suffix=".mp4") as tmp:
        w = imageio.get_writer(str(tmp), format="FFMPEG", mode="I", fps=fps, codec="libx264", quality=7,
                               macro_block_size=16, pixelformat="yuv420p")
        try:
            for im in images:
                w.append_data(np.asarray(im.convert("RGB")))
        finally:
            w.close()
    return path


# -- the whole map ------------------------------------------------------------------------------


def render_map(world: World, path_png: str | Path, *, size_px: int = 2048, legend: bool = True) -> Path:
    """A top-down overview of the whole map (lanes, marks, junctions,
    obstacles by class, traffic lights with their stop lines in grey) as a
    PNG whose longer side is ``size_px`` pixels."""
    layer = MapLayer.of(world)
    x0, y0, x1, y1 = layer.bounds
    pad = 0.03 * max(x1 - x0, y1 - y0)
    x0, y0, x1, y1 = x0 - pad, y0 - pad, x1 + pad, y1 + pad
    ppm = size_px / max(x1 - x0, y1 - y0)
    view = View((x0 + x1) / 2, (y0 + y1) / 2, ppm, int(round((x1 - x0) * ppm)), int(round((y1 - y0) * ppm)))
    k = SS if max(view.width, view.height) * SS <= 4096 else 1
    big = view.scaled(k)
    img = Image.new("RGB", (big.width, big.height), GRASS)
    layer.draw(img, big, None)
    img = img.resize((view.width, view.height), Image.Resampling.LANCZOS)
    scale = max(size_px / 1024, 0.6)
    _scale_bar(img, view, scale)
    if legend:
        info = world.info()
        title = [world.name, f"{info['lanes'].get('driving', 0)} driving lanes", f"{info['junctions']} junctions",
                 f"{info['traffic_lights']} traffic lights"]
        img = _with_legend(img, title, layer.classes, scale)
    dest = Path(path_png)
    _save_png(img, dest)
    return dest


def _with_legend(img: Image.Image, lines: list[str], classes: dict[str, int], scale: float) -> Image.Image:
    """``img`` with a legend panel on its right."""
    font = _font(max(10, int(14 * scale)))
    probe = ImageDraw.Draw(img)
    lh = int(20 * scale)
    items: list[tuple[str, RGB]] = [("driving lane", ROAD), ("sidewalk", SIDEWALK), ("grass / off road", GRASS),
                                    ("traffic light, stop line", LIGHT_UNKNOWN)]
    items += [(f"{c} ({n})", OBSTACLE.get(c, OTHER_OBSTACLE)[0]) for c, n in sorted(classes.items())]
    marks: list[tuple[str, RGB]] = [("solid / broken mark", WHITE), ("double solid centre line", YELLOW)]
    pad = int(12 * scale)
    width = int(max([probe.textlength(t, font=font) for t in lines]
                    + [probe.textlength(t, font=font) + lh * 1.4 for t, _ in items + marks]) + 2 * pad)
    canvas = Image.new("RGB", (img.width + width, img.height), (255, 255, 255))
    canvas.paste(img, (0, 0))
    d = ImageDraw.Draw(canvas)
    x, y = img.width + pad, pad
    for t in lines:
        d.text((x, y), t, fill=(0, 0, 0), font=font)
        y += lh
    y += lh // 2
    for t, color in items:
        d.rectangle([x, y + 3 * scale, x + lh - 6 * scale, y + lh - 3 * scale], fill=color, outline=(0, 0, 0))
        d.text((x + lh * 1.4, y), t, fill=(0, 0, 0), font=font)
        y += lh
    y += lh // 2
    for t, color in marks:
        d.rectangle([x, y + 3 * scale, x + lh - 6 * scale, y + lh - 3 * scale], fill=ROAD)
        d.line([(x + 2, y + lh / 2), (x + lh - 6 * scale - 2, y + lh / 2)], fill=color, width=max(2, int(2 * scale)))
        d.text((x + lh * 1.4, y), t, fill=(0, 0, 0), font=font)
        y += lh
    return canvas
