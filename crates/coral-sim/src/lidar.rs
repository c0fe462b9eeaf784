//! Polar LiDAR histogram: the paper's 64-bin range observation.
//!
//! The field of view (by default the forward 180 degrees, -90..+90 degrees
//! about the heading) is split uniformly into `n_bins` sectors. Each bin holds
//! the distance to the nearest obstacle surface inside its sector, divided by
//! the range (30 m by default): 1.0 means nothing within range, 0.0 an
//! obstacle touching the sensor.
//!
//! **Bin order:** bin 0 is the rightmost sector (starting at `-fov/2`, i.e.
//! clockwise from the heading), the last bin the leftmost (ending at
//! `+fov/2`); angles grow counter-clockwise like yaw.
//!
//! # Exact sector minima
//!
//! A sampling LiDAR (one ray per bin) misses a 0.3 m pole at 25 m whenever it
//! falls between two rays; this one computes the sector minimum exactly.
//!
//! Let `W_i` be the closed wedge of sector `i` with apex at the sensor and
//! `O` a convex obstacle not containing the sensor. The wanted value is
//! `min |x|` over `x` in `O ∩ W_i`. If the wedge angle is at most 180 degrees,
//! `W_i` is convex, so `O ∩ W_i` is convex, and `|x|` is convex with a unique
//! minimiser `p*` over `O` (the closest point of `O`). Either
//!
//! * `p*` lies in `W_i`: then it is also the minimiser over `O ∩ W_i`; or
//! * it does not: then the minimiser `q` over `O ∩ W_i` lies on the boundary
//!   of `W_i`. (If `q` were interior to `W_i`, then near `q` the set
//!   `O ∩ W_i` equals `O`, so `q` would be a local, hence by convexity
//!   global, minimiser over `O`, i.e. `q = p*`, a contradiction.) The
//!   boundary of `W_i` is its two boundary rays, and the nearest point of
//!   `O` on a ray is where the ray enters `O`.
//!
//! Taking the minimum over all obstacles,
//!
//! ```text
//! bin_i = min( hit(boundary ray i), hit(boundary ray i+1),
//!              |p*_O| for every obstacle O whose p*_O has its bearing in sector i )
//! ```
//!
//! clipped to the range and divided by it, where `hit(ray)` is the first hit
//! of that ray against the whole scene. An obstacle containing (or touching)
//! the sensor gives 0 in every bin, since the apex belongs to every wedge.
//! Bins wider than 180 degrees (only `n_bins` = 1 with `fov_deg` > 180) are
//! split internally into convex sub-sectors and reduced by `min`.
//!
//! # Cost
//!
//! Candidates come from one BVH query with the bounding box of the field of
//! view's disc sector. Boundary rays are not cast through the whole scene:
//! for each candidate the rays that hit it form one contiguous run of
//! boundary indices around the bearing of `p*` (the directions in which a
//! convex obstacle is seen within range form one interval of less than 180
//! degrees, and it contains that bearing). So each candidate costs one
//! closest-point query, one `atan2`, and a ray test per boundary ray it
//! covers plus the two misses that end the walk. The union over candidates
//! of the rays' hits is exactly the scene's first hit per boundary ray,
//! because any obstacle a ray hits within range intersects the field of view
//! and is a candidate. Trigonometry per scan: one `sin_cos` of the yaw and
//! one `atan2` per candidate in range; no allocation.

use serde::{Deserialize, Serialize};

use crate::geom::Vec2;
use crate::scene::{Scene, Seen};
use crate::traffic::AgentBody;
use crate::{Result, SimError};

/// Largest accepted `n_bins`; far beyond any useful observation size, it only
/// guards against absurd allocations from a typo.
pub const MAX_BINS: usize = 65_536;

/// LiDAR histogram parameters. Unknown keys are rejected; missing keys take
/// their defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LidarConfig {
    /// Number of sectors (bins), default 64. 0 disables the LiDAR: `scan`
    /// writes nothing. Any count from 1 to [`MAX_BINS`] is allowed.
    pub n_bins: usize,
    /// Total field of view, degrees, centred on the heading; default 180,
    /// must be in (0, 360].
    pub fov_deg: f64,
    /// Maximum range, metres; distances are normalised by it. Default 30.
    pub range_m: f64,
    /// Sensor position forward of the vehicle body centre along the heading,
    /// metres (negative: behind the centre). Default 0.0, i.e. the sensor is
    /// at the position passed to [`Lidar::scan`].
    pub mount_x_m: f64,
    /// Obstacles lower than this (metres) are invisible; default 0.3 so that
    /// curbs (0.15 m) are not seen.
    pub min_height_m: f64,
}

impl Default for LidarConfig {
    fn default() -> Self {
        LidarConfig { n_bins: 64, fov_deg: 180.0, range_m: 30.0, mount_x_m: 0.0, min_height_m: 0.3 }
    }
}

impl LidarConfig {
    /// Checks every field; the error names the field and its value.
    pub fn validate(&self) -> Result<()> {
        if self.n_bins > MAX_BINS {
            return Err(SimError::config("lidar.n_bins", self.n_bins, format!("must be at most {MAX_BINS}")));
        }
        if !(self.fov_deg.is_finite() && self.fov_deg > 0.0 && self.fov_deg <= 360.0) {
            return Err(SimError::config("lidar.fov_deg", self.fov_deg, "must be in (0, 360] degrees"));
        }
        if !(self.range_m.is_finite() && self.range_m > 0.0) {
            return Err(SimError::config("lidar.range_m", self.range_m, "must be positive and finite (metres)"));
        }
        if !self.mount_x_m.is_finite() {
            return Err(SimError::config("lidar.mount_x_m", self.mount_x_m, "must be finite (metres)"));
        }
        if !(self.min_height_m.is_finite() && self.min_height_m >= 0.0) {
            return Err(SimError::config(
                "lidar.min_height_m",
                self.min_height_m,
                "must be non-negative and finite (metres)",
            ));
        }
        Ok(())
    }
}

/// Slack added to the candidate query box, metres: the BVH works in `f32`.
const QUERY_MARGIN_M: f64 = 1e-3;

/// An exact polar LiDAR histogram; see the [module docs](self) for the method.
///
/// Holds precomputed sector boundary directions and scratch buffers, so one
/// `Lidar` per environment (or per thread) scans without allocating.
#[derive(Debug, Clone)]
pub struct Lidar {
    config: LidarConfig,
    /// Convex sub-sectors per bin: 1 unless a bin is wider than 180 degrees.
    sub: usize,
    /// Total sub-sectors, `n_bins * sub`.
    n_sub: usize,
    /// The field of view is the whole circle: boundary `n_sub` is boundary 0.
    full_circle: bool,
    /// Half the field of view, radians.
    half_fov: f64,
    /// Sub-sector width, radians.
    sub_width: f64,
    /// `cos(half_fov)`: a sensor-frame unit vector is in the field of view iff
    /// its x component is at least this.
    cos_half_fov: f64,
    /// Unit boundary directions in the sensor frame (x forward, y left),
    /// rightmost first: `n_sub + 1` of them, or `n_sub` for a full circle.
    boundary_local: Vec<Vec2>,
    /// Scratch: the same directions in the world frame for the current scan.
    boundary_world: Vec<Vec2>,
    /// Scratch: first hit (metres) of each boundary ray, `INFINITY` if none.
    ray_hits: Vec<f64>,
    /// Scratch: nearest closest point (metres) with its bearing in each
    /// sub-sector, `INFINITY` if none.
    sub_min: Vec<f64>,
    /// Scratch: candidate obstacle ids from the BVH.
    candidates: Vec<u32>,
}

impl Lidar {
    /// Validates `config` and precomputes the sector boundaries.
    pub fn new(config: LidarConfig) -> Result<Lidar> {
        config.validate()?;
        let fov = config.fov_deg.to_radians();
        let full_circle = config.fov_deg >= 360.0;
        let n = config.n_bins;
        let sub = if n == 0 { 1 } else { (fov / n as f64 / std::f64::consts::PI - 1e-12).ceil().max(1.0) as usize };
        let n_sub = n * sub;
        let half_fov = 0.5 * fov;
        let sub_width = if n_sub == 0 { fov } else { fov / n_sub as f64 };
        let n_boundaries = if n_sub == 0 {
            0
        } else if full_circle {
            n_sub
        } else {
            n_sub + 1
        };
        let boundary_local: Vec<Vec2> = (0..n_boundaries)
            .map(|j| {
                let a = -half_fov + j as f64 * sub_width;
                Vec2::new(a.cos(), a.sin())
            })
            .collect();
        Ok(Lidar {
            config,
            sub,
            n_sub,
            full_circle,
            half_fov,
            sub_width,
            cos_half_fov: half_fov.cos(),
            boundary_world: boundary_local.clone(),
            boundary_local,
            ray_hits: vec![f64::INFINITY; n_boundaries],
            sub_min: vec![f64::INFINITY; n_sub],
            candidates: Vec::with_capacity(256),
        })
    }

    pub fn config(&self) -> &LidarConfig {
        &self.config
    }

    /// Scans `scene` from a vehicle whose body centre is at `position`
    /// (metres) with heading `yaw_rad`; the sensor sits
    /// [`LidarConfig::mount_x_m`] ahead of it.
    ///
    /// Writes `n_bins` values in [0, 1] into `out`: bin 0 is the rightmost
    /// sector (at `-fov/2`), the last bin the leftmost (at `+fov/2`). Each is
    /// the exact nearest obstacle distance in its sector (obstacles at least
    /// `min_height_m` tall) over the range; 1.0 when nothing is in range.
    /// Errors if `out.len() != n_bins` or the pose is not finite. Does not
    /// allocate once the candidate buffer has grown to the scene's density.
    pub fn scan(&mut self, scene: &Scene, position: Vec2, yaw_rad: f64, out: &mut [f32]) -> Result<()> {
        self.scan_with_agents(scene, &[], position, yaw_rad, out)
    }

    /// [`Lidar::scan`] with the bodies of dynamic agents (vehicles as
    /// oriented boxes, pedestrians as circles) seen like obstacles: each is one more convex
    /// candidate of the same exact sector minimum. Agents are few (tens), so
    /// they skip the BVH: a bounding-circle test against the range culls
    /// those out of reach.
    pub fn scan_with_agents(
        &mut self,
        scene: &Scene,
        agents: &[AgentBody],
        position: Vec2,
        yaw_rad: f64,
        out: &mut [f32],
    ) -> Result<()> {
        let n = self.config.n_bins;
        if out.len() != n {
            return Err(SimError::input(format!("lidar output has {} slots but n_bins = {n}", out.len())));
        }
        if n == 0 {
            return Ok(());
        }
        if !(position.x.is_finite() && position.y.is_finite() && yaw_rad.is_finite()) {
            return Err(SimError::input(format!(
                "lidar pose is not finite: position ({}, {}), yaw {yaw_rad}",
                position.x, position.y
            )));
        }
        let range = self.config.range_m;
        let min_h = self.config.min_height_m;
        let (s, c) = yaw_rad.sin_cos();
        let sensor = position + Vec2::new(c, s) * self.config.mount_x_m;

        for (w, l) in self.boundary_world.iter_mut().zip(&self.boundary_local) {
            *w = Vec2::new(c * l.x - s * l.y, s * l.x + c * l.y);
        }
        self.ray_hits.fill(f64::INFINITY);
        self.sub_min.fill(f64::INFINITY);

        let (lo, hi) = self.view_bounds(sensor, c, s);
        self.candidates.clear();
        scene.query_aabb(lo, hi, &mut self.candidates);

        for k in 0..self.candidates.len() {
            let id = self.candidates[k];
            if scene.height(id) < min_h {
                continue;
            }
            if !self.add(scene.geom(id).seen_from(sensor), c, s) {
                // The sensor is inside (or on) this obstacle.
                out.fill(0.0);
                return Ok(());
            }
        }
        for a in agents {
            if a.height_m < min_h {
                continue;
            }
            // Two exact culls before the bounding-circle test: hl + hw is at
            // least the circle's radius (so a centre beyond `range + hl +
            // hw` fails the test below without its hypot), and a body
            // outside the view's box (the one the scene is queried with;
            // behind a 180-degree sensor, say) meets no ray.
            let d2 = (a.center - sensor).norm_squared();
            let loose = a.half_length_m + a.half_width_m;
            let far = range + loose;
            if d2 >= far * far
                || a.center.x + loose < lo.x
                || a.center.x - loose > hi.x
                || a.center.y + loose < lo.y
                || a.center.y - loose > hi.y
            {
                continue;
            }
            let reach = range + a.half_length_m.hypot(a.half_width_m);
            if d2 >= reach * reach {
                continue;
            }
            let g = a.geom();
            if !self.add(g.seen_from(sensor), c, s) {
                out.fill(0.0);
                return Ok(());
            }
        }

        let inv_range = 1.0 / range;
        let nb = self.boundary_world.len();
        let hits = &self.ray_hits;
        for (i, o) in out.iter_mut().enumerate() {
            let mut v = range;
            for q in i * self.sub..(i + 1) * self.sub {
                // Left boundary of sub-sector q; only a full circle wraps.
                let left = if q + 1 < nb { hits[q + 1] } else { hits[0] };
                v = v.min(self.sub_min[q]).min(hits[q]).min(left);
            }
            *o = (v * inv_range) as f32;
        }
        Ok(())
    }

    /// Folds one convex candidate seen from the sensor (heading `(c, s)`)
    /// into the scratch minima; false when the sensor is inside it.
    #[inline]
    fn add(&mut self, seen: Seen<'_>, c: f64, s: f64) -> bool {
        let range = self.config.range_m;
        let Some((q, d)) = seen.nearest() else {
            return false;
        };
        if d >= range {
            return true;
        }
        let nb = self.boundary_world.len();
        let bearing = (-s * q.x + c * q.y).atan2(c * q.x + s * q.y);
        let u = (bearing + self.half_fov) / self.sub_width;
        let walk = Walk { seen, dirs: &self.boundary_world, range, wrap: self.full_circle };
        if self.full_circle || (0.0..=self.n_sub as f64).contains(&u) {
            let k = (u.max(0.0) as usize).min(self.n_sub - 1);
            if d < self.sub_min[k] {
                self.sub_min[k] = d;
            }
            walk.run(&mut self.ray_hits, k, false);
            walk.run(&mut self.ray_hits, if k + 1 < nb { k + 1 } else { 0 }, true);
        } else {
            // Closest point outside the field of view: the obstacle can
            // only reach into it across its two edges.
            walk.run(&mut self.ray_hits, 0, true);
            walk.run(&mut self.ray_hits, nb - 1, false);
        }
        true
    }

    /// Bounding box of the field of view's disc sector (radius = range) with
    /// apex `sensor` and heading `(c, s)`: the apex, the two edge endpoints,
    /// and each axis extreme of the circle that lies inside the field of view.
    fn view_bounds(&self, sensor: Vec2, c: f64, s: f64) -> (Vec2, Vec2) {
        let r = self.config.range_m + QUERY_MARGIN_M;
        let mut lo = sensor - Vec2::repeat(QUERY_MARGIN_M);
        let mut hi = sensor + Vec2::repeat(QUERY_MARGIN_M);
        let mut add = |p: Vec2| {
            lo = lo.inf(&p);
            hi = hi.sup(&p);
        };
        if let (Some(first), Some(last)) = (self.boundary_world.first(), self.boundary_world.last()) {
            add(sensor + first * r);
            add(sensor + last * r);
        }
        // Sensor-frame x component of the world axes +x, +y, -x, -y.
        let tol = self.cos_half_fov - 1e-9;
        for (fwd, axis) in [(c, Vec2::x()), (s, Vec2::y()), (-c, -Vec2::x()), (-s, -Vec2::y())] {
            if fwd >= tol {
                add(sensor + axis * r);
            }
        }
        (lo, hi)
    }
}

/// Walks boundary rays outward from one index while they keep hitting one
/// obstacle, recording each hit distance.
struct Walk<'a> {
    seen: Seen<'a>,
    dirs: &'a [Vec2],
    range: f64,
    /// Indices wrap around (full-circle field of view).
    wrap: bool,
}

impl Walk<'_> {
    #[inline]
    fn run(&self, hits: &mut [f64], start: usize, up: bool) {
        let nb = self.dirs.len();
        let mut j = start;
        for _ in 0..nb {
            match self.seen.ray(self.dirs[j], self.range) {
                Some(t) => {
                    if t < hits[j] {
                        hits[j] = t;
                    }
                }
                None => return,
            }
            j = if up {
                if j + 1 < nb {
                    j + 1
                } else if self.wrap {
                    0
                } else {
                    return;
                }
            } else if j > 0 {
                j - 1
            } else if self.wrap {
                nb - 1
            } else {
                return;
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::tests::{boxed, circle, random_scene, TestRng};
    use crate::scene::{Obstacle, ObstacleClass, ObstacleShape};

    const R: f64 = 30.0;

    fn lidar(n: usize) -> Lidar {
        Lidar::new(LidarConfig { n_bins: n, ..Default::default() }).unwrap()
    }

    fn scan(l: &mut Lidar, scene: &Scene, pos: Vec2, yaw: f64) -> Vec<f32> {
        let mut out = vec![-1.0; l.config().n_bins];
        l.scan(scene, pos, yaw, &mut out).unwrap();
        out
    }

    /// Sensor-frame boundary angle `j` of an `n`-bin 180-degree LiDAR, radians.
    fn boundary_angle(n: usize, j: f64) -> f64 {
        -std::f64::consts::FRAC_PI_2 + j * std::f64::consts::PI / n as f64
    }

    fn polar(d: f64, a: f64) -> Vec2 {
        Vec2::new(d * a.cos(), d * a.sin())
    }

    fn assert_only(out: &[f32], bins: &[(usize, f64)]) {
        for (i, &v) in out.iter().enumerate() {
            let want = bins.iter().find(|b| b.0 == i).map_or(1.0, |b| b.1);
            assert!((v as f64 - want).abs() < 1e-6, "bin {i}: {v} != {want}\nall: {out:?}");
        }
    }

    #[test]
    fn defaults_and_validation() {
        let c = LidarConfig::default();
        assert_eq!((c.n_bins, c.fov_deg, c.range_m, c.mount_x_m, c.min_height_m), (64, 180.0, 30.0, 0.0, 0.3));
        c.validate().unwrap();
        let bad = |f: &dyn Fn(&mut LidarConfig), field: &str| {
            let mut c = LidarConfig::default();
            f(&mut c);
            let e = Lidar::new(c).unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        };
        bad(&|c| c.fov_deg = 0.0, "lidar.fov_deg = 0");
        bad(&|c| c.fov_deg = 360.5, "lidar.fov_deg = 360.5");
        bad(&|c| c.fov_deg = f64::NAN, "lidar.fov_deg = NaN");
        bad(&|c| c.range_m = -1.0, "lidar.range_m = -1");
        bad(&|c| c.range_m = f64::INFINITY, "lidar.range_m = inf");
        bad(&|c| c.mount_x_m = f64::NAN, "lidar.mount_x_m");
        bad(&|c| c.min_height_m = -0.1, "lidar.min_height_m = -0.1");
        bad(&|c| c.n_bins = MAX_BINS + 1, "lidar.n_bins = 65537");
        // Serde: defaults fill in, unknown keys are rejected.
        let c: LidarConfig = serde_json::from_str(r#"{"n_bins": 32}"#).unwrap();
        assert_eq!(c, LidarConfig { n_bins: 32, ..Default::default() });
        assert!(serde_json::from_str::<LidarConfig>(r#"{"n_bin": 32}"#).is_err());
    }

    #[test]
    fn output_length_and_disabled_lidar() {
        let scene = Scene::new(vec![circle(10.0, 0.0, 1.0)]).unwrap();
        let mut l = lidar(64);
        let mut short = vec![0.0f32; 63];
        let e = l.scan(&scene, Vec2::zeros(), 0.0, &mut short).unwrap_err().to_string();
        assert!(e.contains("63") && e.contains("64"), "{e}");
        let mut out = vec![0.0f32; 64];
        assert!(l.scan(&scene, Vec2::new(f64::NAN, 0.0), 0.0, &mut out).is_err());
        assert!(l.scan(&scene, Vec2::zeros(), f64::INFINITY, &mut out).is_err());
        let mut off = lidar(0);
        off.scan(&scene, Vec2::zeros(), 0.0, &mut []).unwrap();
        assert!(off.scan(&scene, Vec2::zeros(), 0.0, &mut out).is_err());
    }

    #[test]
    fn empty_scene_reads_all_ones() {
        let out = scan(&mut lidar(64), &Scene::empty(), Vec2::new(3.0, 4.0), 1.0);
        assert_only(&out, &[]);
    }

    #[test]
    fn thin_pole_between_ray_angles_is_seen() {
        // Sector 40 of 64: place the pole a quarter of a sector from its right
        // boundary, i.e. between the boundary direction and the sector centre,
        // where neither a boundary-ray nor a centre-ray sampler would look.
        let n = 64;
        let a = boundary_angle(n, 40.25);
        let scene = Scene::new(vec![circle(polar(25.0, a).x, polar(25.0, a).y, 0.15)]).unwrap();
        // Sanity: rays along the boundaries and the centre all miss it.
        for j in [40.0, 40.5, 41.0] {
            let d = polar(1.0, boundary_angle(n, j));
            assert_eq!(scene.cast_ray(Vec2::zeros(), d, R, 0.0), None, "ray {j} should miss");
        }
        let out = scan(&mut lidar(n), &scene, Vec2::zeros(), 0.0);
        assert_only(&out, &[(40, 24.85 / R)]);
    }

    #[test]
    fn range_limit() {
        // Closest surface at 30.01 m: invisible. At 29.99 m: seen.
        let far = Scene::new(vec![circle(30.51, 0.0, 0.5)]).unwrap();
        assert_only(&scan(&mut lidar(64), &far, Vec2::zeros(), 0.0), &[]);
        let near = Scene::new(vec![circle(30.49, 0.0, 0.5)]).unwrap();
        // Straight ahead is the boundary between bins 31 and 32.
        assert_only(&scan(&mut lidar(64), &near, Vec2::zeros(), 0.0), &[(31, 29.99 / R), (32, 29.99 / R)]);
        // A wide building whose face (x = 35) is beyond range everywhere.
        let wall = Scene::new(vec![boxed(40.0, 0.0, 5.0, 50.0, 0.0)]).unwrap();
        assert_only(&scan(&mut lidar(64), &wall, Vec2::zeros(), 0.0), &[]);
    }

    #[test]
    fn obstacles_behind_are_invisible() {
        let scene = Scene::new(vec![
            circle(-10.0, 0.0, 1.0),
            circle(-5.0, 8.0, 1.0),
            boxed(-0.6, -10.0, 0.5, 3.0, 0.0), // x in [-1.1, -0.1]: just behind the side
        ])
        .unwrap();
        assert_only(&scan(&mut lidar(64), &scene, Vec2::zeros(), 0.0), &[]);
        // Turn around and they are seen.
        let out = scan(&mut lidar(64), &scene, Vec2::zeros(), std::f64::consts::PI);
        assert!(out.iter().any(|&v| v < 1.0));
    }

    #[test]
    fn obstacle_reaching_in_from_behind_shows_at_the_edge() {
        // A big disc behind-right: its closest point (bearing about -117 deg)
        // is outside the field of view, but it reaches x in [0, 1] ahead of
        // the sensor. Every bin's minimum then lies on a boundary ray; check
        // against the closed-form ray/circle entry distance.
        let (cx, cy, r) = (-3.0f64, -6.0f64, 4.0f64);
        let scene = Scene::new(vec![circle(cx, cy, r)]).unwrap();
        let n = 64;
        let out = scan(&mut lidar(n), &scene, Vec2::zeros(), 0.0);
        let entry = |a: f64| {
            // |t (cos a, sin a) - c|^2 = r^2, smaller root.
            let b = a.cos() * cx + a.sin() * cy;
            let disc = b * b - (cx * cx + cy * cy - r * r);
            if disc >= 0.0 && b > 0.0 {
                b - disc.sqrt()
            } else {
                f64::INFINITY
            }
        };
        let mut seen = 0;
        for (i, &v) in out.iter().enumerate() {
            let want = entry(boundary_angle(n, i as f64)).min(entry(boundary_angle(n, i as f64 + 1.0))).min(R) / R;
            assert!((v as f64 - want).abs() < 1e-6, "bin {i}: {v} vs {want}");
            seen += (want < 1.0) as usize;
        }
        // Ray 0 (straight right) enters at y = -6 + sqrt(7).
        assert!((out[0] as f64 - (6.0 - 7f64.sqrt()) / R).abs() < 1e-6);
        assert!(seen >= 3, "{out:?}");
    }

    #[test]
    fn wall_straddling_two_sectors_shows_in_both_exactly() {
        // Wall face at x = 10 (box x in [10, 10.2]) around the boundary ray
        // between sectors 42 and 43 (angle b > 0), y within +-0.2 m of where
        // that ray crosses x = 10.
        let n = 64;
        let b = boundary_angle(n, 43.0);
        let yb = 10.0 * b.tan();
        let scene = Scene::new(vec![boxed(10.1, yb, 0.1, 0.2, 0.0)]).unwrap();
        let out = scan(&mut lidar(n), &scene, Vec2::zeros(), 0.0);
        // Left sector 43: distance grows with y, so the minimum is on its
        // right boundary ray: 10 / cos(b).
        // Right sector 42: the box's global closest point, the corner
        // (10, yb - 0.2).
        let left = 10.0 / b.cos();
        let right = (100.0 + (yb - 0.2) * (yb - 0.2)).sqrt();
        assert!(boundary_angle(n, 42.0) < (yb - 0.2).atan2(10.0));
        assert!(boundary_angle(n, 44.0) > (yb + 0.2).atan2(10.0));
        assert_only(&out, &[(42, right / R), (43, left / R)]);
    }

    #[test]
    fn yaw_rotation_moves_the_bin() {
        let n = 64;
        let w = std::f64::consts::PI / n as f64;
        let a = boundary_angle(n, 50.5);
        let p = polar(12.0, a);
        let scene = Scene::new(vec![circle(p.x, p.y, 0.2)]).unwrap();
        let mut l = lidar(n);
        assert_only(&scan(&mut l, &scene, Vec2::zeros(), 0.0), &[(50, 11.8 / R)]);
        // Turning left by 3 sectors moves the pole 3 bins to the right.
        assert_only(&scan(&mut l, &scene, Vec2::zeros(), 3.0 * w), &[(47, 11.8 / R)]);
        assert_only(&scan(&mut l, &scene, Vec2::zeros(), -5.0 * w), &[(55, 11.8 / R)]);
        // Same relative geometry anywhere in the map.
        let (yaw, o) = (2.0, Vec2::new(100.0, -40.0));
        let q = o + polar(12.0, a + yaw);
        let moved = Scene::new(vec![circle(q.x, q.y, 0.2)]).unwrap();
        assert_only(&scan(&mut l, &moved, o, yaw), &[(50, 11.8 / R)]);
    }

    #[test]
    fn bin_counts() {
        // Pole at 25 m, radius 0.15, at the centre of sector 78 of 128 (so a
        // quarter sector from the boundaries of 64 bins, well inside for 32
        // and 7): about 20.4 deg left of the heading.
        let a = (78.5 * 180.0 / 128.0 - 90.0f64).to_radians();
        let p = polar(25.0, a);
        let scene = Scene::new(vec![circle(p.x, p.y, 0.15)]).unwrap();
        for n in [32usize, 64, 128, 7, 1] {
            let out = scan(&mut lidar(n), &scene, Vec2::zeros(), 0.0);
            let k = ((a + std::f64::consts::FRAC_PI_2) / (std::f64::consts::PI / n as f64)) as usize;
            assert_only(&out, &[(k, 24.85 / R)]);
        }
        // One bin: the nearest thing in the whole field of view.
        let two = Scene::new(vec![circle(p.x, p.y, 0.15), circle(0.0, -8.0, 1.0)]).unwrap();
        assert_only(&scan(&mut lidar(1), &two, Vec2::zeros(), 0.0), &[(0, 7.0 / R)]);
        // One bin behind: nothing.
        let behind = Scene::new(vec![circle(-5.0, 0.0, 1.0)]).unwrap();
        assert_only(&scan(&mut lidar(1), &behind, Vec2::zeros(), 0.0), &[]);
    }

    #[test]
    fn wide_fields_of_view() {
        // Full circle, one bin (split internally into two half-planes).
        let full = |n| Lidar::new(LidarConfig { n_bins: n, fov_deg: 360.0, ..Default::default() }).unwrap();
        let behind = Scene::new(vec![circle(-5.0, 0.0, 1.0)]).unwrap();
        assert_only(&scan(&mut full(1), &behind, Vec2::zeros(), 0.0), &[(0, 4.0 / R)]);
        // Full circle, 4 bins: [-180,-90), [-90,0), [0,90), [90,180]. The pole
        // straight behind straddles the wrap-around boundary: bins 0 and 3.
        assert_only(&scan(&mut full(4), &behind, Vec2::zeros(), 0.0), &[(0, 4.0 / R), (3, 4.0 / R)]);
        // 270 deg, one bin of 270 deg: a pole at 120 deg left is seen, one at
        // 150 deg is not.
        let l270 = Lidar::new(LidarConfig { n_bins: 1, fov_deg: 270.0, ..Default::default() });
        let mut l270 = l270.unwrap();
        let p = polar(10.0, 120f64.to_radians());
        let s = Scene::new(vec![circle(p.x, p.y, 0.5)]).unwrap();
        assert_only(&scan(&mut l270, &s, Vec2::zeros(), 0.0), &[(0, 9.5 / R)]);
        let p = polar(10.0, 150f64.to_radians());
        let s = Scene::new(vec![circle(p.x, p.y, 0.5)]).unwrap();
        assert_only(&scan(&mut l270, &s, Vec2::zeros(), 0.0), &[]);
    }

    #[test]
    fn mount_offset() {
        let scene = Scene::new(vec![circle(10.0, 0.2, 0.15), circle(1.0, -3.0, 0.5)]).unwrap();
        let mut l = Lidar::new(LidarConfig { mount_x_m: 2.0, ..Default::default() }).unwrap();
        let out = scan(&mut l, &scene, Vec2::zeros(), 0.0);
        // Pole seen from (2, 0): distance sqrt(64 + 0.04) - 0.15, 1.4 deg left.
        let d = (64.0f64 + 0.04).sqrt() - 0.15;
        // The second pole is at x = 1 < 2: behind the sensor (its closest
        // point is (1.16, -2.53), bearing about -108 deg).
        assert_only(&out, &[(32, d / R)]);
        // Mount offset follows the heading.
        let out = scan(&mut l, &scene, Vec2::new(12.0, 0.3), std::f64::consts::PI);
        // Sensor at (10, 0.3): inside the pole (0.1 m from its centre).
        assert!(out.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn sensor_inside_an_obstacle_reads_zero_unless_too_low() {
        let bld = Scene::new(vec![boxed(0.0, 0.0, 5.0, 5.0, 0.2)]).unwrap();
        assert!(scan(&mut lidar(64), &bld, Vec2::new(1.0, 1.0), 0.3).iter().all(|&v| v == 0.0));
        let curb = Obstacle {
            shape: ObstacleShape::Box { center: [0.0, 0.0], half_length_m: 5.0, half_width_m: 5.0, yaw_rad: 0.0 },
            height_m: 0.15,
            class: ObstacleClass::Curb,
        };
        let s = Scene::new(vec![curb, circle(10.0, 0.0, 0.1)]).unwrap();
        let out = scan(&mut lidar(64), &s, Vec2::new(1.0, 0.0), 0.0);
        assert_only(&out, &[(31, 8.9 / R), (32, 8.9 / R)]);
        // With min_height 0 the curb is seen (from inside).
        let mut l = Lidar::new(LidarConfig { min_height_m: 0.0, ..Default::default() }).unwrap();
        assert!(scan(&mut l, &s, Vec2::new(1.0, 0.0), 0.0).iter().all(|&v| v == 0.0));
    }

    fn npc(x: f64, y: f64, yaw: f64) -> AgentBody {
        AgentBody {
            kind: crate::traffic::AgentKind::Vehicle,
            center: Vec2::new(x, y),
            yaw_rad: yaw,
            dir: Vec2::new(yaw.cos(), yaw.sin()),
            half_length_m: 2.4,
            half_width_m: 1.05,
            height_m: crate::traffic::VEHICLE_HEIGHT_M,
            speed_mps: 0.0,
        }
    }

    /// The agent as a static obstacle of the same shape: a pedestrian's
    /// circle, a vehicle's box.
    fn as_obstacle(a: &AgentBody) -> Obstacle {
        if a.is_circle() {
            return Obstacle {
                shape: ObstacleShape::Circle { center: [a.center.x, a.center.y], radius_m: a.half_length_m },
                height_m: a.height_m,
                class: ObstacleClass::Pole,
            };
        }
        Obstacle {
            shape: ObstacleShape::Box {
                center: [a.center.x, a.center.y],
                half_length_m: a.half_length_m,
                half_width_m: a.half_width_m,
                yaw_rad: a.yaw_rad,
            },
            height_m: a.height_m,
            class: ObstacleClass::ParkedVehicle,
        }
    }

    #[test]
    fn npc_between_two_ray_angles_is_seen() {
        // 16 bins of 11.25 degrees: a car seen head-on at 28 m (2.1 m wide,
        // 4.3 degrees) a quarter sector from sector 10's right boundary,
        // where neither the boundary rays nor the centre ray pass.
        let n = 16;
        let a = boundary_angle(n, 10.25);
        let c = polar(28.0 + 2.4, a);
        let car = npc(c.x, c.y, a);
        for j in [10.0, 10.5, 11.0] {
            let d = polar(1.0, boundary_angle(n, j));
            let scene = Scene::new(vec![as_obstacle(&car)]).unwrap();
            assert_eq!(scene.cast_ray(Vec2::zeros(), d, R, 0.0), None, "ray {j} should miss");
        }
        let mut l = lidar(n);
        let mut out = vec![0.0f32; n];
        l.scan_with_agents(&Scene::empty(), &[car], Vec2::zeros(), 0.0, &mut out).unwrap();
        // The nearest point is the middle of the rear bumper, 28 m away.
        assert_only(&out, &[(10, 28.0 / R)]);
        // Out of range, or too low for the sensor's height filter: unseen.
        let far = npc(polar(31.0 + 2.4, a).x, polar(31.0 + 2.4, a).y, a);
        l.scan_with_agents(&Scene::empty(), &[far], Vec2::zeros(), 0.0, &mut out).unwrap();
        assert_only(&out, &[]);
        let low = AgentBody { height_m: 0.2, ..car };
        l.scan_with_agents(&Scene::empty(), &[low], Vec2::zeros(), 0.0, &mut out).unwrap();
        assert_only(&out, &[]);
    }

    #[test]
    fn agents_scan_like_the_same_boxes_in_the_scene_and_below_dense_rays() {
        // Random static scenes with random NPC boxes: scanning the boxes as
        // agents gives exactly what scanning them as scene obstacles gives,
        // and agrees with a dense-ray reference like the static scan.
        let mut rng = TestRng::new(77);
        let mut non_trivial = 0;
        for seed in 1..6u64 {
            let statics = random_scene(seed, 30, 35.0);
            let agents: Vec<AgentBody> = (0..20)
                .map(|_| npc(rng.range(-30.0, 30.0), rng.range(-30.0, 30.0), rng.range(-3.2, 3.2)))
                .collect();
            let mut merged = statics.clone();
            merged.extend(agents.iter().map(as_obstacle));
            let (scene, both) = (Scene::new(statics).unwrap(), Scene::new(merged).unwrap());
            let cfg = LidarConfig::default();
            let mut l = Lidar::new(cfg).unwrap();
            for _ in 0..6 {
                let (pos, yaw) = loop {
                    let p = Vec2::new(rng.range(-30.0, 30.0), rng.range(-30.0, 30.0));
                    if both.distance_to(p, 0.5, cfg.min_height_m).is_none() {
                        break (p, rng.range(-3.2, 3.2));
                    }
                };
                let mut with_agents = vec![0.0f32; 64];
                l.scan_with_agents(&scene, &agents, pos, yaw, &mut with_agents).unwrap();
                let as_scene = scan(&mut l, &both, pos, yaw);
                assert_eq!(with_agents, as_scene, "seed {seed} at {pos:?}");
                let dense = dense_reference(&both, &cfg, pos, yaw, 20_000 / 64);
                for (i, (&e, &d)) in with_agents.iter().zip(&dense).enumerate() {
                    assert!((e as f64) <= d + 1e-6, "bin {i}: exact {e} > dense {d}");
                    assert!(d - (e as f64) < 0.02, "bin {i}: exact {e} vs dense {d}");
                    non_trivial += (e < 1.0) as usize;
                }
            }
        }
        assert!(non_trivial > 300, "{non_trivial} bins saw something");
    }

    fn ped(x: f64, y: f64) -> AgentBody {
        use crate::traffic::pedestrian::{PEDESTRIAN_HEIGHT_M, PEDESTRIAN_RADIUS_M};
        AgentBody {
            kind: crate::traffic::AgentKind::Pedestrian,
            center: Vec2::new(x, y),
            yaw_rad: 0.0,
            dir: Vec2::x(),
            half_length_m: PEDESTRIAN_RADIUS_M,
            half_width_m: PEDESTRIAN_RADIUS_M,
            height_m: PEDESTRIAN_HEIGHT_M,
            speed_mps: 1.3,
        }
    }

    #[test]
    fn pedestrian_between_two_ray_angles_is_seen() {
        // 16 bins of 11.25 degrees: a 0.6 m pedestrian at 25 m spans 1.4
        // degrees; placed mid-sector 6 it is between every boundary and
        // centre ray, and its nearest point (24.7 m) is what the bin reads.
        let n = 16;
        let a = boundary_angle(n, 6.3);
        let c = polar(25.0, a);
        let p = ped(c.x, c.y);
        let scene = Scene::new(vec![as_obstacle(&p)]).unwrap();
        for j in [6.0, 6.5, 7.0] {
            let d = polar(1.0, boundary_angle(n, j));
            assert_eq!(scene.cast_ray(Vec2::zeros(), d, R, 0.0), None, "ray {j} should miss");
        }
        let mut l = lidar(n);
        let mut out = vec![0.0f32; n];
        l.scan_with_agents(&Scene::empty(), &[p], Vec2::zeros(), 0.0, &mut out).unwrap();
        assert_only(&out, &[(6, (24.7 / R) as f32 as f64)]);
        // Its circle, not its square: seen 45 degrees off its walking
        // direction, the square's corner would be 0.12 m nearer (9.58 m).
        let c = polar(10.0, std::f64::consts::FRAC_PI_4);
        let p = ped(c.x, c.y);
        l.scan_with_agents(&Scene::empty(), &[p], Vec2::zeros(), 0.0, &mut out).unwrap();
        let seen = out.iter().fold(1.0f32, |m, &v| m.min(v)) as f64 * R;
        assert!((seen - 9.7).abs() < 1e-4, "nearest {seen} m");
    }

    #[test]
    fn pedestrians_and_vehicles_scan_like_the_same_shapes_in_the_scene_and_below_dense_rays() {
        // As above with pedestrians among the agents: circles as agents give
        // exactly what the same circles as scene obstacles give, and agree
        // with dense rays (which do hit 0.3 m circles at 20,000 rays per
        // 180 degrees: 0.28 mm apart at 30 m).
        let mut rng = TestRng::new(78);
        let mut seen_ped = 0;
        for seed in 1..6u64 {
            let statics = random_scene(seed, 20, 35.0);
            let mut agents: Vec<AgentBody> = (0..8)
                .map(|_| npc(rng.range(-30.0, 30.0), rng.range(-30.0, 30.0), rng.range(-3.2, 3.2)))
                .collect();
            agents.extend((0..40).map(|_| ped(rng.range(-30.0, 30.0), rng.range(-30.0, 30.0))));
            let mut merged = statics.clone();
            merged.extend(agents.iter().map(as_obstacle));
            let (scene, both) = (Scene::new(statics.clone()).unwrap(), Scene::new(merged).unwrap());
            let mut peds_only = statics;
            peds_only.extend(agents.iter().filter(|a| !a.is_circle()).map(as_obstacle));
            let no_peds = Scene::new(peds_only).unwrap();
            let cfg = LidarConfig::default();
            let mut l = Lidar::new(cfg).unwrap();
            for _ in 0..6 {
                let (pos, yaw) = loop {
                    let p = Vec2::new(rng.range(-30.0, 30.0), rng.range(-30.0, 30.0));
                    if both.distance_to(p, 0.5, cfg.min_height_m).is_none() {
                        break (p, rng.range(-3.2, 3.2));
                    }
                };
                let mut with_agents = vec![0.0f32; 64];
                l.scan_with_agents(&scene, &agents, pos, yaw, &mut with_agents).unwrap();
                assert_eq!(with_agents, scan(&mut l, &both, pos, yaw), "seed {seed} at {pos:?}");
                let without = scan(&mut l, &no_peds, pos, yaw);
                seen_ped += with_agents.iter().zip(&without).filter(|(a, b)| a < b).count();
                let dense = dense_reference(&both, &cfg, pos, yaw, 20_000 / 64);
                for (i, (&e, &d)) in with_agents.iter().zip(&dense).enumerate() {
                    assert!((e as f64) <= d + 1e-6, "bin {i}: exact {e} > dense {d}");
                    assert!(d - (e as f64) < 0.02, "bin {i}: exact {e} vs dense {d}");
                }
            }
        }
        assert!(seen_ped > 50, "pedestrians nearest in only {seen_ped} bins");
    }

    /// Dense-ray reference: `rays_per_bin` rays per sector including both
    /// boundary directions, min per sector.
    fn dense_reference(scene: &Scene, cfg: &LidarConfig, pos: Vec2, yaw: f64, rays_per_bin: usize) -> Vec<f64> {
        let n = cfg.n_bins;
        let fov = cfg.fov_deg.to_radians();
        let sensor = pos + Vec2::new(yaw.cos(), yaw.sin()) * cfg.mount_x_m;
        (0..n)
            .map(|i| {
                let mut best = cfg.range_m;
                for k in 0..=rays_per_bin {
                    let a = -0.5 * fov + (i as f64 + k as f64 / rays_per_bin as f64) * fov / n as f64;
                    let d = Vec2::new((a + yaw).cos(), (a + yaw).sin());
                    if let Some((t, _)) = scene.cast_ray(sensor, d, cfg.range_m, cfg.min_height_m) {
                        best = best.min(t);
                    }
                }
                best / cfg.range_m
            })
            .collect()
    }

    #[test]
    fn exact_scan_agrees_with_dense_rays_on_random_scenes() {
        let mut rng = TestRng::new(2024);
        let mut compared = 0;
        let mut non_trivial = 0;
        let mut worst = 0.0f64;
        let mut refined = 0;
        for (seed, n_bins, fov_deg, mount) in
            [(1u64, 64usize, 180.0, 0.0), (2, 64, 180.0, 1.5), (3, 7, 180.0, 0.0), (4, 16, 360.0, 0.0), (5, 5, 250.0, -1.0)]
        {
            let mut obstacles = random_scene(seed, 50, 35.0);
            for (k, o) in obstacles.iter_mut().enumerate() {
                // A few too-low ones to exercise the height filter.
                if k % 9 == 0 {
                    o.height_m = 0.15;
                }
            }
            let scene = Scene::new(obstacles).unwrap();
            let cfg = LidarConfig { n_bins, fov_deg, mount_x_m: mount, ..Default::default() };
            let mut l = Lidar::new(cfg).unwrap();
            let rays_per_bin = 20_000usize.div_ceil(n_bins);
            for _ in 0..6 {
                // Random poses outside any obstacle (so the result is not all 0).
                let (pos, yaw) = loop {
                    let p = Vec2::new(rng.range(-30.0, 30.0), rng.range(-30.0, 30.0));
                    let yaw = rng.range(-3.2, 3.2);
                    let sensor = p + Vec2::new(yaw.cos(), yaw.sin()) * mount;
                    if scene.distance_to(sensor, 0.5, cfg.min_height_m).is_none() {
                        break (p, yaw);
                    }
                };
                let exact = scan(&mut l, &scene, pos, yaw);
                let dense = dense_reference(&scene, &cfg, pos, yaw, rays_per_bin);
                for (i, (&e, &d)) in exact.iter().zip(&dense).enumerate() {
                    compared += 1;
                    if e < 1.0 {
                        non_trivial += 1;
                    }
                    // The exact value is a true minimum over the sector, so it
                    // can only be below the sampled one, and only by what the
                    // ray spacing can hide (stationary minimum: second order).
                    assert!((e as f64) <= d + 1e-6, "seed {seed} bin {i}: exact {e} > dense {d}");
                    // Ray spacing (rad) times a generous geometric factor for
                    // minima at sharp polygon corners.
                    let spacing = fov_deg.to_radians() / (n_bins * rays_per_bin) as f64;
                    let gap = d - e as f64;
                    worst = worst.max(gap);
                    if gap > 2.0 * spacing {
                        // Large gaps must come from under-sampling: 50 times
                        // denser rays in that bin close most of it.
                        let fine = dense_reference(&scene, &cfg, pos, yaw, rays_per_bin * 50)[i];
                        refined += 1;
                        eprintln!("seed {seed} bin {i}: gap {gap:.2e}, refined gap {:.2e}", fine - e as f64);
                        assert!(fine - (e as f64) < 0.1 * gap + 1e-6, "bin {i}: refined {fine} vs exact {e}");
                    }
                    assert!(gap < 20.0 * spacing, "seed {seed} bin {i}: exact {e} vs dense {d}");
                }
            }
        }
        assert!(non_trivial * 3 > compared, "{non_trivial} of {compared} bins saw something");
        eprintln!("dense-vs-exact: worst gap {worst:.2e} (normalised) over {compared} bins, {refined} refined");
    }
}
