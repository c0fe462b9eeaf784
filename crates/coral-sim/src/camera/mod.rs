//! Semantic front camera: a pinhole camera on the ego vehicle rendering one
//! class id ([`SemanticClass`]) per pixel from the map, the static scene and
//! the other road users ([`crate::traffic`]).
//!
//! # Model
//!
//! The world is flat ground plus the scene's obstacles and the agents'
//! bodies, each a convex footprint extruded from the ground to its
//! `height_m` (curbs are not drawn: at 0.15 m they are part of the
//! ground). The camera sits `mount_forward_m` ahead of the vehicle's body centre along its heading,
//! `mount_height_m` above the ground, pitched by `pitch_deg` (CARLA's sign:
//! positive looks up), no roll. Pixels are square; the horizontal field of
//! view `hfov_deg` spans the image width, so the focal length is
//! `f = (width / 2) / tan(hfov / 2)` pixels and the vertical field of view
//! follows from the aspect ratio. Pixel (row v, column u) samples the ray
//! through its centre `(u + 0.5, v + 0.5)`; row 0 is the top, column 0 the
//! left of the image, and left in the world is left in the image. Frames are
//! row-major `height x width` bytes.
//!
//! # Rendering
//!
//! * **Ground.** A pixel whose ray points below the horizon hits the ground
//!   plane; the hit point's class comes from the world's semantic ground
//!   raster ([`raster::GroundRaster`], built once per world on first use).
//!   Along an image row the hit points are equally spaced on a line, so a
//!   row costs one raster lookup per pixel and no trigonometry.
//! * **Obstacles.** One query of the scene's BVH with the view wedge gives
//!   the candidates; for each, its footprint's bearing range gives the
//!   columns it may cover, and each of those columns casts an exact 2D ray
//!   (the closed forms of [`crate::scene`]) against it. A hit at horizontal
//!   distance `X` covers the rows between the projections of its foot (the
//!   ground) and its top (`height_m`). Per column the hits are painted
//!   nearest first and only on pixels no nearer obstacle took, so a low near
//!   obstacle does not hide the top of a tall far one; once the column is
//!   covered from the top row down to a hit's foot, everything farther is
//!   hidden and the column is done.
//! * **Agents** ([`crate::traffic::AgentBody`], [`Camera::render_with_agents`])
//!   are drawn exactly like obstacles, with the class of their kind
//!   ([`SemanticClass::of_agent`]): their column hits join the obstacles'
//!   in the same per-column depth order, so a building hides an NPC behind
//!   it and an NPC hides the building behind it. They are few (tens per
//!   env), so a distance cull replaces the BVH query. Ties in depth go to
//!   the obstacle (agent ids follow the obstacle ids). As for any obstacle
//!   a column shows a body's near face only: the roof of a body lower than
//!   the camera (an NPC car, 1.5 m, under the 1.7 m camera) is not drawn,
//!   which leaves ground in about one row above a car 8 m ahead.
//! * **Range.** `max_range_m` is a far plane: ground and obstacle points
//!   more than `max_range_m` ahead of the camera (horizontal distance along
//!   the heading, so that a whole image row is in or out) are not drawn and
//!   their pixels show sky, class 0, which therefore means "nothing within
//!   range". At the defaults only the first row below the horizon is that
//!   far (about 270 m).
//! * **Behind the camera** nothing is drawn: footprints are clipped to the
//!   half-plane in front of the camera before their columns are taken and
//!   rays run forward only.
//!
//! With a pitch, obstacles are drawn with vertical edges (each column's ray
//! is the horizontal direction of the pixel at the optical axis' row) and
//! their rows with the exact pitched projection; true pinhole verticals
//! converge slightly, by about 2 px at the image edge for 10 degrees at the
//! defaults. The ground is exact for any pitch. The ego vehicle itself is
//! not drawn.
//!
//! # Cost
//!
//! No allocation per frame once the per-column hit lists have grown to the
//! scene's (and the traffic's) density (`tests/camera_no_alloc.rs`).
//! `benches/camera.rs` on the 2-core development machine: 42 us per 160 x 80 frame on the default
//! town, 59 us on Town05, about half of it ground lookups; a batch step of
//! 64 envs with the camera 2.5 ms (26,000 frames/s). With the camera off,
//! nothing is built or rendered. Agents add a distance test each and, in
//! view, one ray per covered column: with 30 NPCs per env the camera's
//! share of a batch step was within the noise of the static one (measured
//! under load; see the `traffic_camera_*` cases).

pub mod raster;

#[cfg(test)]
mod tests;

use serde::{Deserialize, Serialize};

use crate::geom::{heading_vec, left_normal, Vec2};
use crate::scene::{ObstacleClass, ObstacleShape, Seen};
use crate::traffic::{AgentBody, AgentKind};
use crate::world::World;
use crate::{Result, SimError};

/// Largest accepted image width or height, pixels.
pub const MAX_SIDE_PX: usize = 1024;

/// Semantic classes, with stable ids (the pixel values).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum SemanticClass {
    /// Above the horizon, or nothing within `max_range_m`.
    Sky = 0,
    /// Driving lanes and junction areas.
    Road = 1,
    /// Painted marks of driving lanes.
    LaneMarking = 2,
    Sidewalk = 3,
    /// Other paved ground: shoulders, parking, bike lanes, borders.
    Ground = 4,
    /// Everything off the paved surfaces.
    Terrain = 5,
    Building = 6,
    /// Walls and fences.
    Wall = 7,
    /// Poles and bollards.
    Pole = 8,
    /// Trees.
    Vegetation = 9,
    /// Parked vehicles and NPC vehicles ([`AgentKind::Vehicle`]).
    Vehicle = 10,
    /// Pedestrians ([`AgentKind::Pedestrian`]); last, so that the ids
    /// before it kept their values when it was added.
    Pedestrian = 11,
}

/// Class names indexed by id.
pub const CLASS_NAMES: [&str; 12] = [
    "sky", "road", "lane_marking", "sidewalk", "ground", "terrain", "building", "wall", "pole", "vegetation", "vehicle",
    "pedestrian",
];

impl SemanticClass {
    /// Every class in id order.
    pub const ALL: [SemanticClass; 12] = [
        SemanticClass::Sky,
        SemanticClass::Road,
        SemanticClass::LaneMarking,
        SemanticClass::Sidewalk,
        SemanticClass::Ground,
        SemanticClass::Terrain,
        SemanticClass::Building,
        SemanticClass::Wall,
        SemanticClass::Pole,
        SemanticClass::Vegetation,
        SemanticClass::Vehicle,
        SemanticClass::Pedestrian,
    ];

    pub fn name(self) -> &'static str {
        CLASS_NAMES[self as usize]
    }

    /// The class an obstacle is drawn with; `None` for curbs, which are not
    /// drawn.
    pub fn of_obstacle(c: ObstacleClass) -> Option<SemanticClass> {
        match c {
            ObstacleClass::Building => Some(SemanticClass::Building),
            ObstacleClass::Wall => Some(SemanticClass::Wall),
            ObstacleClass::Pole | ObstacleClass::Bollard => Some(SemanticClass::Pole),
            ObstacleClass::Tree => Some(SemanticClass::Vegetation),
            ObstacleClass::ParkedVehicle => Some(SemanticClass::Vehicle),
            ObstacleClass::Curb => None,
        }
    }

    /// The class an agent is drawn with. Exhaustive on purpose: a new agent
    /// kind must choose its class here, and a class is added with the kind
    /// that draws it.
    pub fn of_agent(k: AgentKind) -> SemanticClass {
        match k {
            AgentKind::Vehicle => SemanticClass::Vehicle,
            AgentKind::Pedestrian => SemanticClass::Pedestrian,
        }
    }
}

/// Camera parameters. Unknown keys are rejected; missing keys take their
/// defaults, which follow the public CuRLA code's front camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// Render a frame for every env and step; default false (the camera
    /// costs nothing when off).
    pub enabled: bool,
    /// Image width, pixels, 1 to 1024; default 160.
    pub width_px: usize,
    /// Image height, pixels, 1 to 1024; default 80.
    pub height_px: usize,
    /// Horizontal field of view, degrees, in (0, 160]; default 90.
    pub hfov_deg: f64,
    /// Camera position ahead of the vehicle's body centre along its heading,
    /// metres (negative: behind); default 1.6.
    pub mount_forward_m: f64,
    /// Camera height above the ground, metres, in (0, 100]; default 1.7.
    pub mount_height_m: f64,
    /// Pitch, degrees, in [-60, 60]: positive looks up, negative down (as
    /// CARLA's rotation); default 0.
    pub pitch_deg: f64,
    /// Far plane, metres ahead of the camera, in (0, 1000]: farther ground
    /// and obstacles are not drawn (sky); default 100.
    pub max_range_m: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            enabled: false,
            width_px: 160,
            height_px: 80,
            hfov_deg: 90.0,
            mount_forward_m: 1.6,
            mount_height_m: 1.7,
            pitch_deg: 0.0,
            max_range_m: 100.0,
        }
    }
}

impl CameraConfig {
    /// Checks every field (also when disabled, so that a typo fails early);
    /// the error names the field and its value.
    pub fn validate(&self) -> Result<()> {
        for (field, v) in [("camera.width_px", self.width_px), ("camera.height_px", self.height_px)] {
            if v == 0 || v > MAX_SIDE_PX {
                return Err(SimError::config(field, v, format!("must be in 1..={MAX_SIDE_PX} pixels")));
            }
        }
        let check = |field: &str, v: f64, ok: bool, what: &str| -> Result<()> {
            if v.is_finite() && ok {
                Ok(())
            } else {
                Err(SimError::config(field, v, what))
            }
        };
        let c = self;
        check("camera.hfov_deg", c.hfov_deg, c.hfov_deg > 0.0 && c.hfov_deg <= 160.0, "must be in (0, 160] degrees")?;
        check("camera.mount_forward_m", c.mount_forward_m, c.mount_forward_m.abs() <= 100.0, "must be finite, within 100 m")?;
        check(
            "camera.mount_height_m",
            c.mount_height_m,
            c.mount_height_m > 0.0 && c.mount_height_m <= 100.0,
            "must be in (0, 100] metres (above the ground)",
        )?;
        check("camera.pitch_deg", c.pitch_deg, c.pitch_deg.abs() <= 60.0, "must be in [-60, 60] degrees")?;
        check(
            "camera.max_range_m",
            c.max_range_m,
            c.max_range_m > 0.0 && c.max_range_m <= 1000.0,
            "must be in (0, 1000] metres",
        )?;
        Ok(())
    }

    /// Bytes of one frame.
    pub fn frame_len(&self) -> usize {
        self.width_px * self.height_px
    }
}

/// Marks pixels not yet drawn while a frame is rendered.
const UNSET: u8 = u8::MAX;
/// Obstacle points closer than this ahead of the camera are drawn as if at
/// this distance (the camera is inside or touching the obstacle), metres.
const NEAR_M: f64 = 0.05;
/// Footprints are clipped to `x >= CLIP_M` ahead of the camera before their
/// bearings are taken: just in front of the camera's vertical plane, so that
/// nothing behind it is drawn and slopes `y / x` stay finite.
const CLIP_M: f64 = 1e-9;

/// An obstacle hit in one column.
#[derive(Debug, Clone, Copy)]
struct Hit {
    /// Horizontal distance ahead of the camera, metres.
    x_m: f64,
    height_m: f64,
    id: u32,
    class: u8,
}

/// One image row's ground ray: the hit point is `forward_m` ahead of the
/// camera and `lateral_per_tan * a` to its left for a column of horizontal
/// image-plane offset `a` (see [`Camera::col_a`]).
#[derive(Debug, Clone, Copy)]
enum RowRay {
    /// Above the horizon or beyond the far plane.
    Sky,
    Ground { forward_m: f64, lateral_per_tan: f64 },
}

/// A camera with its per-configuration tables and per-frame scratch space.
/// One per env: rendering needs `&mut self` for the scratch.
#[derive(Debug, Clone)]
pub struct Camera {
    cfg: CameraConfig,
    w: usize,
    h: usize,
    /// Focal length, pixels.
    f: f64,
    cy: f64,
    sin_p: f64,
    cos_p: f64,
    /// Per column: the pixel centre's horizontal image-plane offset
    /// `(cx - (u + 0.5)) / f`, left positive.
    col_a: Vec<f64>,
    /// Per column: unit horizontal direction of its obstacle ray in the
    /// camera's (forward, left) frame.
    col_dir: Vec<(f64, f64)>,
    rows: Vec<RowRay>,
    /// Tangent of the half-angle the columns' obstacle rays span.
    wedge_tan: f64,
    // Scratch.
    candidates: Vec<u32>,
    col_hits: Vec<Vec<Hit>>,
    world_dirs: Vec<Vec2>,
}

impl Camera {
    pub fn new(cfg: CameraConfig) -> Result<Camera> {
        cfg.validate()?;
        let (w, h) = (cfg.width_px, cfg.height_px);
        let cx = w as f64 / 2.0;
        let cy = h as f64 / 2.0;
        let f = cx / (cfg.hfov_deg.to_radians() / 2.0).tan();
        let (sin_p, cos_p) = cfg.pitch_deg.to_radians().sin_cos();
        let col_a: Vec<f64> = (0..w).map(|u| (cx - (u as f64 + 0.5)) / f).collect();
        let col_dir = col_a
            .iter()
            .map(|a| {
                let s = a / cos_p;
                let n = (1.0 + s * s).sqrt();
                (1.0 / n, s / n)
            })
            .collect();
        let zc = cfg.mount_height_m;
        let rows = (0..h)
            .map(|v| {
                // Ray through the row's centre: optical axis plus b times the
                // image's up axis, in (forward, up) of the vehicle frame.
                let b = (cy - (v as f64 + 0.5)) / f;
                let fwd = cos_p - b * sin_p;
                let up = sin_p + b * cos_p;
                if up >= -1e-12 {
                    return RowRay::Sky;
                }
                let t = zc / -up;
                if t * fwd > cfg.max_range_m {
                    return RowRay::Sky;
                }
                RowRay::Ground { forward_m: t * fwd, lateral_per_tan: t }
            })
            .collect();
        Ok(Camera {
            cfg,
            w,
            h,
            f,
            cy,
            sin_p,
            cos_p,
            col_a,
            col_dir,
            rows,
            wedge_tan: cx / (f * cos_p),
            candidates: Vec::new(),
            col_hits: vec![Vec::new(); w],
            world_dirs: vec![Vec2::zeros(); w],
        })
    }

    pub fn config(&self) -> &CameraConfig {
        &self.cfg
    }

    pub fn width(&self) -> usize {
        self.w
    }

    pub fn height(&self) -> usize {
        self.h
    }

    /// Renders the view of a vehicle whose body centre is at `position` with
    /// heading `yaw_rad` into `out` (`height x width` class ids, row-major),
    /// in the static world (no agents).
    pub fn render(&mut self, world: &World, position: Vec2, yaw_rad: f64, out: &mut [u8]) -> Result<()> {
        self.render_with_agents(world, &[], position, yaw_rad, out)
    }

    /// [`Camera::render`] with the other road users `agents` drawn too (the
    /// ego's own body is not among them).
    pub fn render_with_agents(
        &mut self,
        world: &World,
        agents: &[AgentBody],
        position: Vec2,
        yaw_rad: f64,
        out: &mut [u8],
    ) -> Result<()> {
        if out.len() != self.w * self.h {
            return Err(SimError::input(format!(
                "camera buffer has {} bytes, expected {} ({} x {})",
                out.len(),
                self.w * self.h,
                self.h,
                self.w
            )));
        }
        if !(position.x.is_finite() && position.y.is_finite() && yaw_rad.is_finite()) {
            return Err(SimError::input(format!(
                "camera pose is not finite: ({}, {}, {yaw_rad})",
                position.x, position.y
            )));
        }
        let fwd = heading_vec(yaw_rad);
        let left = left_normal(&fwd);
        let cam = position + fwd * self.cfg.mount_forward_m;
        out.fill(UNSET);
        self.draw_obstacles(world, agents, cam, fwd, left, out);
        self.draw_ground(world, cam, fwd, left, out);
        Ok(())
    }

    /// Fills every pixel not yet drawn with its ground class, or sky.
    fn draw_ground(&self, world: &World, cam: Vec2, fwd: Vec2, left: Vec2, out: &mut [u8]) {
        let raster = world.ground_raster();
        let k = raster.inv_cell();
        let a0 = self.col_a[0];
        for (v, row) in self.rows.iter().enumerate() {
            let px = &mut out[v * self.w..(v + 1) * self.w];
            match *row {
                RowRay::Sky => {
                    for p in px.iter_mut().filter(|p| **p == UNSET) {
                        *p = SemanticClass::Sky as u8;
                    }
                }
                RowRay::Ground { forward_m, lateral_per_tan } => {
                    // Column u's hit point: cam + fwd X + left t a_u with
                    // a_u = a_0 - u / f, i.e. linear in u.
                    let p0 = cam + fwd * forward_m + left * (lateral_per_tan * a0);
                    let (gx0, gy0) = raster.to_cell(p0);
                    let step = left * (-lateral_per_tan / self.f * k);
                    let (ex, ey) = (gx0 + step.x * self.w as f64, gy0 + step.y * self.w as f64);
                    let fixed = [gx0, gy0, ex, ey].iter().all(|&g| raster::GroundRaster::fixed_ok(g));
                    if fixed {
                        // Integer steps along the row: no float conversion per pixel.
                        let one = raster::FIXED_ONE;
                        let (mut gx, mut gy) = ((gx0 * one) as i64, (gy0 * one) as i64);
                        let (dx, dy) = ((step.x * one) as i64, (step.y * one) as i64);
                        for p in px.iter_mut() {
                            if *p == UNSET {
                                *p = raster.class_at_fixed(gx, gy);
                            }
                            gx += dx;
                            gy += dy;
                        }
                    } else {
                        for (u, p) in px.iter_mut().enumerate() {
                            if *p == UNSET {
                                let uf = u as f64;
                                *p = raster.class_at_cell(gx0 + step.x * uf, gy0 + step.y * uf);
                            }
                        }
                    }
                }
            }
        }
    }

    /// Paints every obstacle and agent pixel; leaves the others [`UNSET`].
    fn draw_obstacles(
        &mut self,
        world: &World,
        agents: &[AgentBody],
        cam: Vec2,
        fwd: Vec2,
        left: Vec2,
        out: &mut [u8],
    ) {
        let scene = &world.scene;
        let range = self.cfg.max_range_m;
        let far = cam + fwd * range;
        let half = left * (range * self.wedge_tan);
        // The view wedge, counter-clockwise: camera, far right, far left.
        self.candidates.clear();
        scene.query_convex(&[cam, far - half, far + half], &mut self.candidates);
        for (d, &(cf, cl)) in self.world_dirs.iter_mut().zip(&self.col_dir) {
            *d = fwd * cf + left * cl;
        }
        for hits in &mut self.col_hits {
            hits.clear();
        }
        let to_cam = |p: Vec2| {
            let q = p - cam;
            (q.dot(&fwd), q.dot(&left))
        };
        for k in 0..self.candidates.len() {
            let id = self.candidates[k];
            let o = &scene.obstacles()[id as usize];
            let Some(class) = SemanticClass::of_obstacle(o.class) else { continue };
            // Bearing range of a conservative outline in front of the camera.
            let mut span = SlopeSpan::new();
            match &o.shape {
                ObstacleShape::Circle { center, radius_m: r } => {
                    let (x, y) = to_cam(Vec2::new(center[0], center[1]));
                    span.outline(&[(x - r, y - r), (x + r, y - r), (x + r, y + r), (x - r, y + r)]);
                }
                ObstacleShape::Box { center, half_length_m, half_width_m, yaw_rad } => {
                    let c = Vec2::new(center[0], center[1]);
                    let u = heading_vec(*yaw_rad);
                    let (a, b) = (u * *half_length_m, left_normal(&u) * *half_width_m);
                    span.outline(&[to_cam(c + a + b), to_cam(c - a + b), to_cam(c - a - b), to_cam(c + a - b)]);
                }
                ObstacleShape::Polygon { points } => {
                    let n = points.len();
                    for k in 0..n {
                        let (p, q) = (points[k], points[(k + 1) % n]);
                        span.edge(to_cam(Vec2::new(p[0], p[1])), to_cam(Vec2::new(q[0], q[1])));
                    }
                }
            }
            self.add_hits(&span, scene.geom(id).seen_from(cam), scene.height(id), id, class);
        }
        // Agent ids follow the obstacles' (the depth sort's tie-break).
        let first_agent = scene.obstacles().len() as u32;
        for (k, a) in agents.iter().enumerate() {
            let reach = range + a.half_length_m.hypot(a.half_width_m);
            if (a.center - cam).norm_squared() > reach * reach {
                continue;
            }
            let (u, w) = (a.dir * a.half_length_m, left_normal(&a.dir) * a.half_width_m);
            let c = a.center;
            let mut span = SlopeSpan::new();
            span.outline(&[to_cam(c + u + w), to_cam(c - u + w), to_cam(c - u - w), to_cam(c + u - w)]);
            // A circle's outline is the square about it: conservative.
            let geom = a.geom();
            self.add_hits(&span, geom.seen_from(cam), a.height_m, first_agent + k as u32, SemanticClass::of_agent(a.kind));
        }
        for u in 0..self.w {
            let mut hits = std::mem::take(&mut self.col_hits[u]);
            hits.sort_unstable_by(|a, b| a.x_m.total_cmp(&b.x_m).then(a.id.cmp(&b.id)));
            // Rows 0..covered are all drawn.
            let mut covered = 0usize;
            for hit in &hits {
                let Some((r0, r1)) = self.rows_of(hit.x_m.max(NEAR_M), hit.height_m) else { continue };
                if r1 < covered {
                    // Its foot is hidden, and farther feet lie higher still.
                    break;
                }
                for r in r0..=r1 {
                    let p = &mut out[r * self.w + u];
                    if *p == UNSET {
                        *p = hit.class;
                    }
                }
                if r0 <= covered {
                    covered = r1 + 1;
                }
                if covered >= self.h {
                    break;
                }
            }
            self.col_hits[u] = hits;
        }
    }

    /// Casts the rays of the columns a footprint's bearing span `span` may
    /// cover against its exact shape `seen` and records the hits.
    fn add_hits(&mut self, span: &SlopeSpan, seen: Seen<'_>, height_m: f64, id: u32, class: SemanticClass) {
        let range = self.cfg.max_range_m;
        let Some((s_min, s_max, x_min)) = span.finish() else { return };
        if x_min > range {
            return;
        }
        let wf = self.f * self.cos_p;
        let cx = self.w as f64 / 2.0;
        // Columns whose pixel-centre bearing lies in [s_min, s_max].
        let u0 = (cx - s_max * wf - 0.5).ceil().max(0.0);
        let u1 = (cx - s_min * wf - 0.5).floor().min(self.w as f64 - 1.0);
        if u1 < u0 {
            return;
        }
        for u in u0 as usize..=u1 as usize {
            let cf = self.col_dir[u].0;
            if let Some(t) = seen.ray(self.world_dirs[u], range / cf) {
                self.col_hits[u].push(Hit { x_m: t * cf, height_m, id, class: class as u8 });
            }
        }
    }

    /// Rows (inclusive) covered by a vertical segment from the ground to
    /// `height_m`, `x_m` ahead of the camera; `None` if none is.
    #[inline]
    fn rows_of(&self, x_m: f64, height_m: f64) -> Option<(usize, usize)> {
        let zc = self.cfg.mount_height_m;
        let (z_foot, z_top) = (-zc, height_m - zc);
        let (sp, cp) = (self.sin_p, self.cos_p);
        // Only points in front of the image plane (x_c = X cos p + z sin p
        // > 0) project; an end behind it projects past the image edge.
        let x_c = |z: f64| x_m * cp + z * sp;
        const EPS: f64 = 1e-9;
        if x_c(z_foot) <= EPS && x_c(z_top) <= EPS {
            return None;
        }
        let v = |z: f64| self.cy - self.f * (-x_m * sp + z * cp) / x_c(z);
        let v_top = if x_c(z_top) > EPS { v(z_top) } else { f64::NEG_INFINITY };
        let v_bot = if x_c(z_foot) > EPS { v(z_foot) } else { f64::INFINITY };
        let r0 = (v_top - 0.5).ceil().max(0.0);
        let r1 = (v_bot - 0.5).floor().min(self.h as f64 - 1.0);
        (r1 >= r0).then_some((r0 as usize, r1 as usize))
    }
}

/// Range of slopes `y / x` (left over forward, camera frame) and least `x`
/// of a convex outline clipped to `x >= CLIP_M`.
struct SlopeSpan {
    lo: f64,
    hi: f64,
    x_min: f64,
    any: bool,
}

impl SlopeSpan {
    fn new() -> Self {
        SlopeSpan { lo: f64::INFINITY, hi: f64::NEG_INFINITY, x_min: f64::INFINITY, any: false }
    }

    fn point(&mut self, (x, y): (f64, f64)) {
        let s = y / x;
        self.lo = self.lo.min(s);
        self.hi = self.hi.max(s);
        self.x_min = self.x_min.min(x);
        self.any = true;
    }

    /// One edge of the outline: its start if in front, and its crossing of
    /// the clipping line (the clipped outline's vertices are exactly these).
    fn edge(&mut self, a: (f64, f64), b: (f64, f64)) {
        if a.0 >= CLIP_M {
            self.point(a);
        }
        if (a.0 < CLIP_M) != (b.0 < CLIP_M) {
            let t = (CLIP_M - a.0) / (b.0 - a.0);
            self.point((CLIP_M, a.1 + t * (b.1 - a.1)));
        }
    }

    fn outline(&mut self, pts: &[(f64, f64)]) {
        for k in 0..pts.len() {
            self.edge(pts[k], pts[(k + 1) % pts.len()]);
        }
    }

    fn finish(&self) -> Option<(f64, f64, f64)> {
        self.any.then_some((self.lo, self.hi, self.x_min))
    }
}
