"""Top-down pictures of coral's world (Pillow): the map layer, a frame of
one vehicle with its route, trail, LiDAR sectors and HUD (:class:`Painter`),
and :class:`LiveView`, which draws live envs (``render_mode``).

What a frame shows (world axes: +x right, +y up; north-up, centred on the
vehicle, ``view_m`` metres wide):
* driving lanes dark grey, sidewalks light grey, grass elsewhere;
  junction outlines as thin light lines;
* lane marks: solid white, broken white dashed (3 m on, 6 m off), double
  solid yellow;
* obstacles by class (buildings tan, trees green, poles black, curbs grey,
  walls brown-grey, bollards orange, parked vehicles blue, others purple; shapes circle / box / polygon from
  ``World.geometry()["obstacles_json"]``);
* traffic-light stop lines coloured by the light's state (green / yellow /
  red) with the light's post;
* the route polyline (blue) and the goal (3 m circle), the vehicle's trail
  (orange), its footprint (4.8 m x 2.1 m box at the pose, red, with a white
  windscreen bar at the front);
* the other road users (``BatchEnv.agent_poses``, recorded per frame):
  vehicles as boxes of their size coloured by kind (:data:`AGENT`: NPC
  vehicles magenta), with the ego's white windscreen bar at their front for
  the heading; pedestrians as orange circles of their 0.6 m diameter
  (:data:`CIRCLE_AGENTS`);
* LiDAR sectors: the 180 degree forward field of view split into the
  histogram's bins (bin 0 rightmost), each drawn out to its measured
  distance (range 30 m; faint where nothing is in range);
* a HUD: step and time, speed, the light ahead, the termination reason.

Frames are drawn at twice the size and downsampled, for smooth edges.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import numpy.typing as npt
from PIL import Image, ImageDraw, ImageFont

from coral._sim import BatchEnv, World, default_config
from coral.sim.layout import ObservationLayout
from coral.sim.quantities import QUANTITY, REASONS

Array = npt.NDArray[np.float64]
RGB = tuple[int, int, int]
RGBA = tuple[int, int, int, int]

# -- palette ---------------------------------------------------------------------

GRASS: RGB = (186, 201, 166)
ROAD: RGB = (72, 72, 76)
SIDEWALK: RGB = (208, 206, 200)
JUNCTION_EDGE: RGB = (150, 150, 156)
WHITE: RGB = (245, 245, 245)
YELLOW: RGB = (250, 200, 30)
ROUTE: RGBA = (30, 110, 255, 170)
TRAIL: RGB = (255, 130, 20)
VEHICLE: RGB = (225, 40, 50)
LIDAR_HIT: RGBA = (0, 215, 255, 60)
LIDAR_FREE: RGBA = (0, 215, 255, 16)
LIDAR_EDGE: RGBA = (0, 140, 200, 170)
LIGHT: dict[int, RGB] = {1: (40, 200, 70), 2: (255, 210, 0), 3: (240, 40, 40)}
LIGHT_UNKNOWN: RGB = (120, 120, 120)
LIGHT_NAMES = {0: "none", 1: "green", 2: "yellow", 3: "red"}
#: Obstacle class -> (fill, outline).
OBSTACLE: dict[str, tuple[RGB, RGB]] = {
    "building": ((196, 164, 132), (130, 100, 75)),
    "tree": ((58, 125, 68), (30, 80, 40)),
    "pole": ((25, 25, 25), (0, 0, 0)),
    "curb": ((165, 165, 160), (165, 165, 160)),
    "wall": ((120, 105, 95), (70, 60, 55)),
    "bollard": ((240, 150, 30), (60, 40, 10)),
    "parked_vehicle": ((70, 110, 170), (30, 50, 90)),
}
OTHER_OBSTACLE: tuple[RGB, RGB] = ((130, 90, 180), (80, 50, 120))
#: Agent kind code (``agent_poses`` column 6) -> (name, fill, outline).
#: Magenta: nothing on the map or the HUD uses it, and it is far from the
#: ego's red and the parked vehicles' blue.
AGENT: dict[int, tuple[str, RGB, RGB]] = {1: ("vehicle", (215, 60, 190), (90, 20, 80)),
                                         2: ("pedestrian", (255, 140, 0), (110, 50, 0))}

#: Agent kind codes drawn as a circle of diameter ``length`` (= ``width``).
CIRCLE_AGENTS = frozenset({2})
OTHER_AGENT: tuple[str, RGB, RGB] = ("other", (130, 90, 180), (80, 50, 120))
#: Columns of an ``agent_poses`` row.
AGENT_COLUMNS = ("x", "y", "yaw", "length", "width", "speed", "kind")

#: Supersampling factor (frames drawn this many times larger, then reduced).
SS = 2


# -- geometry helpers ------------------------------------------------------------------


def _arr(pts: Sequence[Sequence[float]]) -> Array:
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)


def _bbox(a: Array, pad: float = 0.0) -> tuple[float, float, float, float]:
    return (float(a[:, 0].min()) - pad, float(a[:, 1].min()) - pad, float(a[:, 0].max()) + pad,
            float(a[:, 1].max()) + pad)


def _offset(pts: Array, d: float) -> Array:
    """The polyline shifted ``d`` metres to its left."""
    if len(pts) < 2:
        return pts.copy()
    t = np.gradient(pts, axis=0)
    n = np.linalg.norm(t, axis=1, keepdims=True)
    n[n == 0] = 1.0
    t /= n
    return pts + d * np.stack([-t[:, 1], t[:, 0]], axis=1)


def _dashes(pts: Array, on_m: float = 3.0, off_m: float = 6.0) -> list[Array]:
    """Pieces of a polyline for a broken line: ``on_m`` drawn, ``off_m`` gap."""
    if len(pts) < 2:
        return []
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(s[-1])
    out = []
    a = 0.0
    while a < total:
        b = min(a + on_m, total)
        inner = (s > a) & (s < b)
        piece = np.vstack([_interp(pts, s, a), pts[inner], _interp(pts, s, b)])
        out.append(piece)
        a += on_m + off_m
    return out


def _interp(pts: Array, s: Array, at: float) -> Array:
    return np.array([np.interp(at, s, pts[:, 0]), np.interp(at, s, pts[:, 1])])[None, :]


def _box(cx: float, cy: float, half_l: float, half_w: float, yaw: float) -> Array:
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[half_l, half_w], [-half_l, half_w], [-half_l, -half_w], [half_l, -half_w]])
    rot = np.array([[c, -s], [s, c]])
    return corners @ rot.T + np.array([cx, cy])


@dataclass
class View:
    """World -> pixel transform: ``center`` (m) at the image centre,
    ``px_per_m`` pixels per metre, image ``width`` x ``height`` pixels."""

    cx: float
    cy: float
    px_per_m: float
    width: int
    height: int

    def px(self, pts: Array) -> list[tuple[float, float]]:
        x = (pts[:, 0] - self.cx) * self.px_per_m + self.width / 2
        y = (self.cy - pts[:, 1]) * self.px_per_m + self.height / 2
        return list(zip(x.tolist(), y.tolist()))

    def w(self, metres: float, min_px: int = 1) -> int:
        return max(min_px, int(round(metres * self.px_per_m)))

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        hw, hh = self.width / 2 / self.px_per_m, self.height / 2 / self.px_per_m
        return (self.cx - hw, self.cy - hh, self.cx + hw, self.cy + hh)

    def scaled(self, k: int) -> View:
        return View(self.cx, self.cy, self.px_per_m * k, self.width * k, self.height * k)


def _visible(boxes: Array, view: View) -> npt.NDArray[np.intp]:
    x0, y0, x1, y1 = view.bounds
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.intp)
    m = (boxes[:, 2] >= x0) & (boxes[:, 0] <= x1) & (boxes[:, 3] >= y0) & (boxes[:, 1] <= y1)
    return np.flatnonzero(m)


# -- the static map ------------------------------------------------------------------------


@dataclass
class _Shape:
    kind: str  # "poly" | "circle"
    pts: Array  # polygon vertices, or [[cx, cy]]
    radius: float
    fill: RGB
    outline: RGB


@dataclass
class MapLayer:
    """A world's drawable geometry in world coordinates, with bounding boxes
    for culling. Build once per world (:meth:`of`)."""

    lanes: list[tuple[Array, RGB]] = field(default_factory=list)
    lane_boxes: Array = field(default_factory=lambda: np.zeros((0, 4)))
    junctions: list[Array] = field(default_factory=list)
    junction_boxes: Array = field(default_factory=lambda: np.zeros((0, 4)))
    marks: list[tuple[Array, RGB, float]] = field(default_factory=list)
    mark_boxes: Array = field(default_factory=lambda: np.zeros((0, 4)))
    obstacles: list[_Shape] = field(default_factory=list)
    obstacle_boxes: Array = field(default_factory=lambda: np.zeros((0, 4)))
    lights: list[tuple[Array, list[Array]]] = field(default_factory=list)
    bounds: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0)
    classes: dict[str, int] = field(default_factory=dict)

    @classmethod
    def of(cls, world: World) -> MapLayer:
        return cls.from_geometry(world.geometry())

    @classmethod
    def from_geometry(cls, g: Mapping[str, Any]) -> MapLayer:
        """From ``World.geometry()``'s dict (lanes, junctions, lights,
        obstacles_json)."""
        me = cls()
        boxes = []
        seen_marks: set[tuple[Any, ...]] = set()
        marks: list[tuple[Array, RGB, float]] = []
        # Sidewalks first, so driving lanes (and junction connectors) cover them.
        for lane in sorted(g["lanes"], key=lambda ln: ln["type"] == "driving"):
            left, right = _arr(lane["left"]), _arr(lane["right"])
            if len(left) < 2:
                continue
            poly = np.vstack([left, right[::-1]])
            color = ROAD if lane["type"] == "driving" else SIDEWALK if lane["type"] == "sidewalk" else (150, 160, 140)
            me.lanes.append((poly, color))
            boxes.append(_bbox(poly))
            if lane["type"] != "driving" or lane["junction"] is not None:
                continue
            for side, pts in (("left_mark", left), ("right_mark", right)):
                key = (lane[side], tuple(np.round(pts[0], 2)), tuple(np.round(pts[-1], 2)))
                rkey = (lane[side], tuple(np.round(pts[-1], 2)), tuple(np.round(pts[0], 2)))
                if key in seen_marks or rkey in seen_marks:
                    continue
                seen_marks.add(key)
                marks += _mark_lines(str(lane[side]), pts)
        me.lane_boxes = np.asarray(boxes).reshape(-1, 4)
        me.marks = marks
        me.mark_boxes = np.asarray([_bbox(p, w) for p, _, w in marks]).reshape(-1, 4)
        me.junctions = [_arr(j) for j in g["junctions"] if len(j) >= 3]
        me.junction_boxes = np.asarray([_bbox(j) for j in me.junctions]).reshape(-1, 4)
        obs_boxes = []
        # Curbs under everything else.
        for o in sorted(json.loads(g["obstacles_json"]), key=lambda o: o.get("class") != "curb"):
            cls_name = str(o.get("class", "other"))
            me.classes[cls_name] = me.classes.get(cls_name, 0) + 1
            fill, outline = OBSTACLE.get(cls_name, OTHER_OBSTACLE)
            sh = o["shape"]
            if sh["type"] == "circle":
                c = _arr([sh["center"]])
                r = float(sh["radius_m"])
                me.obstacles.append(_Shape("circle", c, r, fill, outline))
                obs_boxes.append(_bbox(c, r))
            elif sh["type"] == "box":
                cx, cy = sh["center"]
                poly = _box(cx, cy, sh["half_length_m"], sh["half_width_m"], sh["yaw_rad"])
                me.obstacles.append(_Shape("poly", poly, 0.0, fill, outline))
                obs_boxes.append(_bbox(poly))
            elif sh["type"] == "polygon":
                poly = _arr(sh["points"])
                if len(poly) >= 3:
                    me.obstacles.append(_Shape("poly", poly, 0.0, fill, outline))
                    obs_boxes.append(_bbox(poly))
        me.obstacle_boxes = np.asarray(obs_boxes).reshape(-1, 4)
        for light in g["lights"]:
            me.lights.append((_arr([light["position"]]), [_arr(s) for s in light["stop_lines"]]))
        allpts = np.vstack([p for p, _ in me.lanes]) if me.lanes else np.zeros((1, 2))
        me.bounds = _bbox(allpts)
        return me

    def draw(self, img: Image.Image, view: View, light_states: Sequence[int] | None, lights: bool = True) -> None:
        """Draws the map into ``img``, with the traffic lights and their stop
        lines in ``light_states`` (None: grey) unless ``lights`` is False."""
        d = ImageDraw.Draw(img)
        for i in _visible(self.lane_boxes, view):
            poly, color = self.lanes[i]
            d.polygon(view.px(poly), fill=color)
        for i in _visible(self.junction_boxes, view):
            d.line(view.px(np.vstack([self.junctions[i], self.junctions[i][:1]])), fill=JUNCTION_EDGE,
                   width=view.w(0.12))
        for i in _visible(self.mark_boxes, view):
            pts, color, width = self.marks[i]
            d.line(view.px(pts), fill=color, width=view.w(width))
        for i in _visible(self.obstacle_boxes, view):
            o = self.obstacles[i]
            if o.kind == "circle":
                (x, y), = view.px(o.pts)
                r = max(o.radius * view.px_per_m, 1.5)
                d.ellipse([x - r, y - r, x + r, y + r], fill=o.fill, outline=o.outline, width=max(1, int(r / 5)))
            else:
                d.polygon(view.px(o.pts), fill=o.fill, outline=o.outline)
        if lights:
            self.draw_lights(img, view, light_states)

    def draw_lights(self, img: Image.Image, view: View, light_states: Sequence[int] | None) -> None:
        """Stop lines and light posts coloured by state (1 green, 2 yellow,
        3 red; grey when unknown)."""
        d = ImageDraw.Draw(img)
        x0, y0, x1, y1 = view.bounds
        for k, (pos, stops) in enumerate(self.lights):
            state = light_states[k] if light_states is not None and k < len(light_states) else 0
            color = LIGHT.get(state, LIGHT_UNKNOWN)
            for s in stops:
                if s[:, 0].max() < x0 or s[:, 0].min() > x1 or s[:, 1].max() < y0 or s[:, 1].min() > y1:
                    continue
                d.line(view.px(s), fill=color, width=view.w(0.45, 2))
            (px, py), = view.px(pos)
            r = max(0.5 * view.px_per_m, 2.5)
            if -r <= px <= view.width + r and -r <= py <= view.height + r:
                d.ellipse([px - r, py - r, px + r, py + r], fill=color, outline=(0, 0, 0), width=max(1, int(r / 3)))


def _mark_lines(kind: str, pts: Array) -> list[tuple[Array, RGB, float]]:
    """The painted lines of one lane boundary: (polyline, colour, width m)."""
    k = kind.lower().replace("_", "")
    if k in ("none", "", "curb", "grass", "edge"):
        return []
    if k in ("doublesolid", "solidsolid"):
        return [(_offset(pts, 0.12), YELLOW, 0.12), (_offset(pts, -0.12), YELLOW, 0.12)]
    if k in ("solidbroken", "brokensolid"):
        return [(_offset(pts, 0.12), YELLOW, 0.12)] + [(p, YELLOW, 0.12) for p in _dashes(_offset(pts, -0.12))]
    if "broken" in k or "dash" in k:
        return [(p, WHITE, 0.15) for p in _dashes(pts)]
    return [(pts, WHITE, 0.15)]


# -- recording a replay ---------------------------------------------------------------------


@dataclass
class Frame:
    """The state of one step (units: m, rad, m/s)."""

    step: int
    x: float
    y: float
    yaw: float
    speed_mps: float
    lidar_m: Array
    lights: list[int]
    light_ahead: int
    light_distance_m: float
    reason: str | None = None
    #: The other road users, ``(n, 7)`` rows of :data:`AGENT_COLUMNS`.
    agents: Array = field(default_factory=lambda: np.zeros((0, len(AGENT_COLUMNS))))


@dataclass
class Replay:
    """An episode played with a policy: every step's pose (``trail``,
    (steps + 1, 3): x, y, yaw) and the recorded frames."""

    world_name: str
    route: Array
    goal_radius_m: float
    lidar_fov_deg: float
    lidar_range_m: float
    trail: Array
    frames: list[Frame]
    summary: dict[str, Any]
    vehicle_length_m: float = 4.8
    vehicle_width_m: float = 2.1



def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        return ImageFont.load_default()


def _overlay_polys(img: Image.Image, polys: list[tuple[list[tuple[float, float]], RGBA, RGBA | None]]) -> Image.Image:
    layer = Image.new("RGBA", img.size, (0, 0, 0, 0))
    d = ImageDraw.Draw(layer)
    for pts, fill, outline in polys:
        d.polygon(pts, fill=fill, outline=outline)
    return Image.alpha_composite(img.convert("RGBA"), layer)


def _draw_dynamic(img: Image.Image, view: View, rp: Replay, upto: int, f: Frame, lidar: bool = True,
                  layer: MapLayer | None = None) -> Image.Image:
    """LiDAR sectors, traffic lights, route, trail and the vehicle of frame ``f``."""
    img = img.convert("RGBA")
    if lidar and len(f.lidar_m):
        n = len(f.lidar_m)
        fov = math.radians(rp.lidar_fov_deg)
        polys: list[tuple[list[tuple[float, float]], RGBA, RGBA | None]] = []
        for i, dist in enumerate(f.lidar_m):
            a0 = f.yaw - fov / 2 + i * fov / n
            a1 = a0 + fov / n
            angles = np.linspace(a0, a1, max(2, int(math.degrees(a1 - a0) / 2) + 2))
            arc = np.stack([f.x + dist * np.cos(angles), f.y + dist * np.sin(angles)], axis=1)
            pts = view.px(np.vstack([[f.x, f.y], arc]))
            hit = dist < rp.lidar_range_m - 1e-6
            polys.append((pts, LIDAR_HIT if hit else LIDAR_FREE, LIDAR_EDGE if hit else None))
        img = _overlay_polys(img, polys)
    if layer is not None:
        layer.draw_lights(img, view, f.lights)
    over = Image.new("RGBA", img.size, (0, 0, 0, 0))
    d = ImageDraw.Draw(over)
    if len(rp.route) >= 2:
        d.line(view.px(rp.route), fill=ROUTE, width=view.w(0.6, 4 * SS), joint="curve")
    gx, gy = view.px(rp.route[-1:])[0]
    r = rp.goal_radius_m * view.px_per_m
    d.ellipse([gx - r, gy - r, gx + r, gy + r], outline=ROUTE[:3] + (255,), width=view.w(0.25, 2))
    sx, sy = view.px(rp.route[:1])[0]
    rs = max(0.8 * view.px_per_m, 3)
    d.rectangle([sx - rs, sy - rs, sx + rs, sy + rs], outline=ROUTE[:3] + (255,), width=view.w(0.2, 2))
    img = Image.alpha_composite(img.convert("RGBA"), over)
    d = ImageDraw.Draw(img)
    tr = rp.trail[: upto + 1, :2]
    if len(tr) >= 2:
        d.line(view.px(tr), fill=TRAIL, width=view.w(0.3, 2 * SS), joint="curve")
    x0, y0, x1, y1 = view.bounds
    for x, y, yaw, length, width, _, kind in f.agents:
        r = 0.5 * math.hypot(length, width)
        if x + r < x0 or x - r > x1 or y + r < y0 or y - r > y1:
            continue
        _, fill, outline = AGENT.get(int(kind), OTHER_AGENT)
        if int(kind) in CIRCLE_AGENTS:
            cx, cy = view.px(np.array([[x, y]]))[0]
            rr = max(0.5 * float(length) * view.px_per_m, 1.5)
            d.ellipse([cx - rr, cy - rr, cx + rr, cy + rr], fill=fill, outline=outline, width=max(1, view.w(0.05)))
        else:
            _draw_car(d, view, float(x), float(y), float(yaw), float(length), float(width), fill, outline)
    _draw_car(d, view, f.x, f.y, f.yaw, rp.vehicle_length_m, rp.vehicle_width_m, VEHICLE, (20, 20, 20))
    return img


def _draw_car(d: ImageDraw.ImageDraw, view: View, x: float, y: float, yaw: float, length_m: float, width_m: float,
              fill: RGB, outline: RGB) -> None:
    """A box with a white windscreen bar across its front half (the heading)."""
    body = _box(x, y, length_m / 2, width_m / 2, yaw)
    d.polygon(view.px(body), fill=fill, outline=outline, width=max(1, view.w(0.08)))
    c, s = math.cos(yaw), math.sin(yaw)
    # The ego's bar (1.1 m ahead, 1.6 m wide on its 4.8 x 2.1 m body), scaled.
    ahead, half = 1.1 * length_m / 4.8, 0.8 * width_m / 2.1
    ws = np.array([[x + ahead * c - half * s, y + ahead * s + half * c], [x + ahead * c + half * s, y + ahead * s - half * c]])
    d.line(view.px(ws), fill=WHITE, width=view.w(0.35, 2))


def _hud(img: Image.Image, lines: list[str], scale: float) -> None:
    d = ImageDraw.Draw(img, "RGBA")
    font = _font(max(10, int(13 * scale)))
    pad = int(6 * scale)
    widths = [d.textlength(t, font=font) for t in lines]
    lh = int(17 * scale)
    d.rectangle([0, 0, int(max(widths) + 2 * pad), len(lines) * lh + 2 * pad], fill=(0, 0, 0, 165))
    for k, t in enumerate(lines):
        d.text((pad, pad + k * lh), t, fill=(255, 255, 255, 255), font=font)


def _scale_bar(img: Image.Image, view: View, scale: float) -> None:
    d = ImageDraw.Draw(img, "RGBA")
    span = max(view.width / view.px_per_m / 5, 1.0)
    nice = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000]
    m = max(v for v in nice if v <= span) if span >= 1 else 1
    length = m * view.px_per_m
    x0, y0 = int(10 * scale), view.height - int(16 * scale)
    d.rectangle([x0 - 4, y0 - int(16 * scale), x0 + length + 4 + 30 * scale, y0 + 6], fill=(255, 255, 255, 170))
    d.line([(x0, y0), (x0 + length, y0)], fill=(0, 0, 0, 255), width=max(2, int(2 * scale)))
    for x in (x0, x0 + length):
        d.line([(x, y0 - 4 * scale), (x, y0 + 3)], fill=(0, 0, 0, 255), width=max(1, int(scale)))
    d.text((x0 + length + 4, y0 - 13 * scale), f"{m} m", fill=(0, 0, 0, 255), font=_font(max(9, int(11 * scale))))


class Painter:
    """Draws frames of one replay on one world."""

    def __init__(self, world: World, layer: MapLayer | None = None) -> None:
        self.layer = layer or MapLayer.of(world)

    def frame(self, rp: Replay, k: int, *, size_px: int = 640, view_m: float = 60.0,
              overview: bool = False, title: str = "") -> Image.Image:
        """Frame ``k`` of ``rp`` as an RGB image of ``size_px`` squared."""
        f = rp.frames[k]
        view = self._overview_view(rp, size_px) if overview else View(f.x, f.y, size_px / view_m, size_px, size_px)
        return self._draw(rp, f, view, title, step_index=f.step)

    def overview(self, rp: Replay, *, size_px: int = 900, title: str = "") -> Image.Image:
        """The whole route with the complete trajectory and the final pose."""
        return self._draw(rp, rp.frames[-1], self._overview_view(rp, size_px), title, step_index=len(rp.trail) - 1,
                          lidar=False)

    def _overview_view(self, rp: Replay, size_px: int) -> View:
        pts = np.vstack([rp.route, rp.trail[:, :2]])
        x0, y0, x1, y1 = _bbox(pts, 25.0)
        span = max(x1 - x0, y1 - y0)
        return View((x0 + x1) / 2, (y0 + y1) / 2, size_px / span, size_px, size_px)

    def _draw(self, rp: Replay, f: Frame, view: View, title: str, step_index: int, lidar: bool = True) -> Image.Image:
        k = SS if view.width * SS <= 4096 else 1
        big = view.scaled(k)
        img = Image.new("RGB", (big.width, big.height), GRASS)
        self.layer.draw(img, big, f.lights, lights=False)
        out = _draw_dynamic(img, big, rp, step_index, f, lidar=lidar, layer=self.layer)
        out = out.convert("RGB").resize((view.width, view.height), Image.Resampling.LANCZOS)
        scale = view.width / 640
        light = LIGHT_NAMES.get(f.light_ahead, "?")
        if f.light_ahead and f.light_distance_m >= 0:
            light += f" in {f.light_distance_m:.0f} m"
        end = f.reason or ("running" if f is not rp.frames[-1] else rp.summary.get("reason", "?"))
        lines = ([title] if title else []) + [
            f"step {f.step}  t = {f.step * 0.05:.2f} s",
            f"speed {f.speed_mps:.1f} m/s ({f.speed_mps * 3.6:.0f} km/h)",
            f"light ahead: {light}",
            f"episode: {end}",
        ]
        _hud(out, lines, max(scale, 0.6))
        _scale_bar(out, view, max(scale, 0.6))
        return out


class LiveView:
    """Top-down frames of live envs of a ``BatchEnv`` (``render_mode``
    ``"rgb_array"`` / ``"human"`` of :class:`coral.envs.CoralEnv` and
    :class:`coral.envs.CoralVecEnv`): what :class:`Painter` draws for a
    replay, built step by step from the simulator's state. Each env keeps
    its episode's trail; after a step that ended an episode its frame is
    that episode's last one (the pose and observation it ended with), as
    the observation returned is.

    :param config: the env config (JSON) the envs were built with (LiDAR,
        vehicle size, goal radius).
    """

    def __init__(self, world: World, config: str, n_envs: int, *, size_px: int = 480, view_m: float = 60.0) -> None:
        if size_px < 64:
            raise ValueError(f"render size {size_px} px: must be >= 64")
        full = json.loads(default_config())
        cfg = json.loads(config)
        self.lidar = {**full["lidar"], **dict(cfg.get("lidar", {}))}
        self.vehicle = {**full["vehicle"], **dict(cfg.get("vehicle", {}))}
        self.goal_radius_m = float(cfg.get("goal_radius_m", full["goal_radius_m"]))
        n_bins = int(self.lidar["n_bins"])
        self.lidar_slice = ObservationLayout.for_env(cfg).stream("lidar") if n_bins > 0 else slice(0, 0)
        self.world_name = world.name
        self.painter = Painter(world)
        self.size_px = size_px
        self.view_m = view_m
        self.routes: list[Array] = [np.zeros((1, 2))] * n_envs
        self.trails: list[list[Array]] = [[] for _ in range(n_envs)]
        self.frames: list[Frame | None] = [None] * n_envs
        self.ended = [False] * n_envs
        self._figure: Any = None

    def _frame(self, sim: BatchEnv, i: int, pose: Array, obs: npt.NDArray[np.float32], step: int,
               reason: str | None, agents: Array) -> Frame:
        q = sim.quantities()[i]
        return Frame(step, float(pose[0]), float(pose[1]), float(pose[2]), float(q[QUANTITY["speed"]]) if step else 0.0,
                     np.asarray(obs[self.lidar_slice], dtype=np.float64) * float(self.lidar["range_m"]),
                     list(sim.light_states(i)), int(q[QUANTITY["light_state"]]) if step else 0,
                     float(q[QUANTITY["light_distance"]]) if step else -1.0, reason, agents)

    def start(self, sim: BatchEnv, i: int) -> None:
        """Env ``i`` is at the start of its current episode."""
        spec = sim.episode(i)
        if spec is not None:
            wps = json.loads(spec)["route"]["waypoints"]
            self.routes[i] = _arr([(w["x"], w["y"]) for w in wps])
        pose = sim.poses()[i].copy()
        self.trails[i] = [pose]
        self.frames[i] = self._frame(sim, i, pose, sim.obs()[i], 0, None, sim.agent_poses(i))
        self.ended[i] = False

    def record(self, sim: BatchEnv, i: int, *, ended: bool) -> None:
        """Env ``i`` has stepped; ``ended``: its episode ended on this step."""
        if self.ended[i]:
            # The step after an episode's end belongs to the next one.
            self.start(sim, i)
        if ended and sim.done()[i]:
            pose = sim.terminal_poses()[i].copy()
            s = sim.summaries()[i]
            reason = str(s["reason"]) if s is not None else REASONS.get(int(sim.reasons()[i]), "?")
            obs = sim.terminal_obs()[i]
            agents = sim.terminal_agent_poses(i)
        else:
            pose, reason, obs, agents = sim.poses()[i].copy(), None, sim.obs()[i], sim.agent_poses(i)
        self.trails[i].append(pose)
        self.frames[i] = self._frame(sim, i, pose, obs, len(self.trails[i]) - 1, reason, agents)
        self.ended[i] = bool(ended and sim.done()[i])

    def image(self, i: int) -> npt.NDArray[np.uint8]:
        """Env ``i``'s current frame, ``(size_px, size_px, 3)`` uint8."""
        f = self.frames[i]
        if f is None:
            raise RuntimeError(f"env {i} has no frame yet: call start() first")
        rp = Replay(self.world_name, self.routes[i], self.goal_radius_m, float(self.lidar["fov_deg"]),
                    float(self.lidar["range_m"]), np.asarray(self.trails[i]), [f], {},
                    float(self.vehicle["length_m"]), float(self.vehicle["width_m"]))
        img = self.painter.frame(rp, 0, size_px=self.size_px, view_m=self.view_m)
        return np.asarray(img, dtype=np.uint8)

    def show(self, frame: npt.NDArray[np.uint8]) -> None:
        """Shows ``frame`` in a window (render_mode "human")."""
        import matplotlib.pyplot as plt

        if self._figure is None:
            plt.ion()
            self._figure = plt.figure("coral")
            self._axes_image = self._figure.add_subplot().imshow(frame)
            self._figure.axes[0].set_axis_off()
        else:
            self._axes_image.set_data(frame)
        plt.pause(0.001)

    def close(self) -> None:
        if self._figure is not None:
            import matplotlib.pyplot as plt

            plt.close(self._figure)
            self._figure = None
