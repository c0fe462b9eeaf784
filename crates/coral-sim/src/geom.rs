//! Planar geometry shared by the map, routing and sensors: vectors, angles and
//! polylines parameterised by arc length.

use serde::{Deserialize, Serialize};

/// A point or vector in the map plane, metres.
pub type Vec2 = nalgebra::Vector2<f64>;

/// Segments per box of [`Polyline::segment_boxes`].
pub const SEGMENT_BOX_LEN: usize = 16;

/// How far [`Polyline::segment_boxes`] grows each box, m: far more than
/// the rounding of a foot point at map coordinates (1e-12 m at 10 km).
const BOX_SLACK_M: f64 = 1e-6;

/// Wraps an angle to (-pi, pi].
#[inline]
pub fn wrap_angle(a: f64) -> f64 {
    let mut x = a % std::f64::consts::TAU;
    if x > std::f64::consts::PI {
        x -= std::f64::consts::TAU;
    } else if x <= -std::f64::consts::PI {
        x += std::f64::consts::TAU;
    }
    x
}

/// z-component of the 2D cross product `a x b`.
#[inline]
pub fn cross(a: &Vec2, b: &Vec2) -> f64 {
    a.x * b.y - a.y * b.x
}

/// Unit vector of heading `h` (radians, CCW from +x).
#[inline]
pub fn heading_vec(h: f64) -> Vec2 {
    Vec2::new(h.cos(), h.sin())
}

/// Left normal of a direction.
#[inline]
pub fn left_normal(d: &Vec2) -> Vec2 {
    Vec2::new(-d.y, d.x)
}

/// Expresses world point `p` in the frame of a body at `origin` with heading
/// `yaw`: x forward, y left.
#[inline]
pub fn to_local(p: &Vec2, origin: &Vec2, yaw: f64) -> Vec2 {
    let d = p - origin;
    let (s, c) = yaw.sin_cos();
    Vec2::new(c * d.x + s * d.y, -s * d.x + c * d.y)
}

/// The projection of a point onto a polyline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// Arc length of the foot point along the polyline, metres.
    pub s: f64,
    /// Signed lateral offset, positive to the left of the direction of travel.
    pub t: f64,
    /// Index of the segment holding the foot point.
    pub segment: usize,
    /// Squared distance from the point to its foot point.
    pub dist2: f64,
}

/// A polyline with cumulative arc length at each vertex.
///
/// At least two vertices, no two consecutive vertices closer than
/// [`Polyline::MIN_SEGMENT_M`]; the constructor enforces both.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "Vec<[f64; 2]>", into = "Vec<[f64; 2]>")]
pub struct Polyline {
    points: Vec<Vec2>,
    cum: Vec<f64>,
}

impl TryFrom<Vec<[f64; 2]>> for Polyline {
    type Error = String;
    fn try_from(v: Vec<[f64; 2]>) -> Result<Self, String> {
        Polyline::new(v.into_iter().map(|p| Vec2::new(p[0], p[1])).collect())
    }
}

impl From<Polyline> for Vec<[f64; 2]> {
    fn from(p: Polyline) -> Self {
        p.points.iter().map(|q| [q.x, q.y]).collect()
    }
}

impl Polyline {
    /// Consecutive vertices closer than this are merged.
    pub const MIN_SEGMENT_M: f64 = 1e-6;

    /// Builds a polyline; drops duplicate consecutive vertices and rejects
    /// non-finite coordinates or fewer than two distinct vertices.
    pub fn new(raw: Vec<Vec2>) -> Result<Self, String> {
        let mut points: Vec<Vec2> = Vec::with_capacity(raw.len());
        for (i, p) in raw.into_iter().enumerate() {
            if !p.x.is_finite() || !p.y.is_finite() {
                return Err(format!("vertex {i} is not finite ({}, {})", p.x, p.y));
            }
            match points.last() {
                Some(q) if (p - q).norm() < Self::MIN_SEGMENT_M => {}
                _ => points.push(p),
            }
        }
        if points.len() < 2 {
            return Err("a polyline needs at least two distinct vertices".into());
        }
        let mut cum = Vec::with_capacity(points.len());
        let mut acc = 0.0;
        cum.push(0.0);
        for w in points.windows(2) {
            acc += (w[1] - w[0]).norm();
            cum.push(acc);
        }
        Ok(Polyline { points, cum })
    }

    pub fn points(&self) -> &[Vec2] {
        &self.points
    }

    /// Cumulative arc length at each vertex (first is 0).
    pub fn cum_lengths(&self) -> &[f64] {
        &self.cum
    }

    pub fn length(&self) -> f64 {
        *self.cum.last().unwrap()
    }

    pub fn first(&self) -> Vec2 {
        self.points[0]
    }

    pub fn last(&self) -> Vec2 {
        *self.points.last().unwrap()
    }

    /// Segment index containing arc length `s` (clamped to the polyline).
    pub fn segment_at(&self, s: f64) -> usize {
        let n = self.points.len() - 1;
        // partition_point returns the first vertex with cum > s.
        let i = self.cum.partition_point(|&c| c <= s);
        i.saturating_sub(1).min(n - 1)
    }

    /// [`Polyline::segment_at`] for an `s` that is likely still on segment
    /// `hint` (a walker's last one): checked first, the binary search only
    /// when it misses. Same index in every case.
    #[inline]
    pub fn segment_near(&self, s: f64, hint: usize) -> usize {
        let n = self.points.len() - 1;
        // segment_at's answer is the last i < n with cum[i] <= s (0 below
        // the start); a hint that satisfies that is it.
        if hint < n && self.cum[hint] <= s && (hint + 1 == n || s < self.cum[hint + 1]) {
            return hint;
        }
        self.segment_at(s)
    }

    /// Point at arc length `s`, clamped to [0, length].
    pub fn point_at(&self, s: f64) -> Vec2 {
        self.point_on_segment(s, self.segment_at(s))
    }

    /// [`Polyline::point_at`] with its segment `i = segment_at(s)` known.
    #[inline]
    pub fn point_on_segment(&self, s: f64, i: usize) -> Vec2 {
        let (a, b) = (self.points[i], self.points[i + 1]);
        let len = self.cum[i + 1] - self.cum[i];
        let u = ((s - self.cum[i]) / len).clamp(0.0, 1.0);
        a + (b - a) * u
    }

    /// Heading (radians) of the segment at arc length `s`.
    pub fn heading_at(&self, s: f64) -> f64 {
        self.segment_heading(self.segment_at(s))
    }

    /// Heading (radians) of segment `i`.
    #[inline]
    pub fn segment_heading(&self, i: usize) -> f64 {
        let d = self.points[i + 1] - self.points[i];
        d.y.atan2(d.x)
    }

    /// Unit direction of segment `i`.
    pub fn segment_dir(&self, i: usize) -> Vec2 {
        let d = self.points[i + 1] - self.points[i];
        d / (self.cum[i + 1] - self.cum[i])
    }

    /// Point at (s, t): arc length `s`, lateral offset `t` (left positive).
    pub fn frame_to_world(&self, s: f64, t: f64) -> Vec2 {
        let i = self.segment_at(s);
        self.point_at(s) + left_normal(&self.segment_dir(i)) * t
    }

    /// Projects `p` onto segment `i`, clamping to the segment.
    #[inline]
    pub fn project_on_segment(&self, p: &Vec2, i: usize) -> Projection {
        let a = self.points[i];
        let len = self.cum[i + 1] - self.cum[i];
        let d = (self.points[i + 1] - a) / len;
        let ap = p - a;
        let u = ap.dot(&d).clamp(0.0, len);
        let foot = a + d * u;
        let dist2 = (p - foot).norm_squared();
        // The sign comes from the segment's own side; at the clamped ends the
        // lateral distance is the Euclidean one so that |t| = distance.
        let side = cross(&d, &ap);
        let t = dist2.sqrt().copysign(if side == 0.0 { 1.0 } else { side });
        Projection { s: self.cum[i] + u, t, segment: i, dist2 }
    }

    /// Nearest projection of `p` onto the whole polyline (linear scan).
    pub fn project(&self, p: &Vec2) -> Projection {
        self.project_range(p, 0, self.points.len() - 1)
    }

    /// Nearest projection of `p` onto segments `lo..hi` (clamped to the
    /// polyline). Used to track a moving point along a route cheaply.
    pub fn project_range(&self, p: &Vec2, lo: usize, hi: usize) -> Projection {
        let n = self.points.len() - 1;
        let hi = hi.min(n).max(1);
        let lo = lo.min(hi - 1);
        // The scan compares squared distances only; the one winner gets
        // its lateral coordinate (a square root) after.
        let (mut best, mut best_d2) = (lo, self.segment_dist2(p, lo));
        for i in lo + 1..hi {
            let d2 = self.segment_dist2(p, i);
            if d2 < best_d2 {
                (best, best_d2) = (i, d2);
            }
        }
        self.project_on_segment(p, best)
    }

    /// Squared distance from `p` to segment `i`: the arithmetic of
    /// `project_on_segment`, so the same segment wins with the same bits.
    #[inline]
    fn segment_dist2(&self, p: &Vec2, i: usize) -> f64 {
        let a = self.points[i];
        let len = self.cum[i + 1] - self.cum[i];
        let d = (self.points[i + 1] - a) / len;
        let u = (p - a).dot(&d).clamp(0.0, len);
        (p - (a + d * u)).norm_squared()
    }

    /// Boxes (min, max) of the segments in runs of [`SEGMENT_BOX_LEN`], for
    /// [`Polyline::project_boxed`]. Each is grown by a micrometre: a foot
    /// point computed with rounding lies inside its segment's box.
    pub fn segment_boxes(&self) -> Vec<(Vec2, Vec2)> {
        let n = self.points.len() - 1;
        (0..n)
            .step_by(SEGMENT_BOX_LEN)
            .map(|i0| {
                let pts = &self.points[i0..=(i0 + SEGMENT_BOX_LEN).min(n)];
                let (lo, hi) = pts.iter().fold((pts[0], pts[0]), |(lo, hi), q| (lo.inf(q), hi.sup(q)));
                (lo - Vec2::repeat(BOX_SLACK_M), hi + Vec2::repeat(BOX_SLACK_M))
            })
            .collect()
    }

    /// [`Polyline::project`], bit for bit, for long polylines: the run of
    /// segments whose box (`boxes`, from [`Polyline::segment_boxes`]) is
    /// nearest `p` gives a first bound, and every run whose box lies farther
    /// than the nearest segment so far is skipped. The winner is
    /// `project`'s: the nearest segment, the first of equals.
    pub fn project_boxed(&self, p: &Vec2, boxes: &[(Vec2, Vec2)]) -> Projection {
        let n = self.points.len() - 1;
        debug_assert_eq!(boxes.len(), n.div_ceil(SEGMENT_BOX_LEN));
        let box_d2 = |(lo, hi): &(Vec2, Vec2)| {
            let dx = (lo.x - p.x).max(p.x - hi.x).max(0.0);
            let dy = (lo.y - p.y).max(p.y - hi.y).max(0.0);
            dx * dx + dy * dy
        };
        let run = |k: usize| k * SEGMENT_BOX_LEN..((k + 1) * SEGMENT_BOX_LEN).min(n);
        let mut first = 0;
        let mut first_d2 = f64::INFINITY;
        for (k, b) in boxes.iter().enumerate() {
            let d2 = box_d2(b);
            if d2 < first_d2 {
                (first, first_d2) = (k, d2);
            }
        }
        let (mut best, mut best_d2) = (usize::MAX, f64::INFINITY);
        let scan = |k: usize, best: &mut usize, best_d2: &mut f64| {
            for i in run(k) {
                let d2 = self.segment_dist2(p, i);
                if d2 < *best_d2 || (d2 == *best_d2 && i < *best) {
                    (*best, *best_d2) = (i, d2);
                }
            }
        };
        scan(first, &mut best, &mut best_d2);
        for (k, b) in boxes.iter().enumerate() {
            if k != first && box_d2(b) <= best_d2 {
                scan(k, &mut best, &mut best_d2);
            }
        }
        self.project_on_segment(p, best)
    }

    /// Polyline offset laterally by `offset(s)` (left positive) at every vertex,
    /// using the mitre direction at interior vertices.
    pub fn offset(&self, offset: impl Fn(f64) -> f64) -> Polyline {
        let n = self.points.len();
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            let normal = if i == 0 {
                left_normal(&self.segment_dir(0))
            } else if i == n - 1 {
                left_normal(&self.segment_dir(n - 2))
            } else {
                let a = left_normal(&self.segment_dir(i - 1));
                let b = left_normal(&self.segment_dir(i));
                let m = a + b;
                let mn = m.norm();
                if mn < 1e-9 {
                    a
                } else {
                    // Mitre length grows as 1/cos(half angle); cap it so that
                    // hairpins do not explode.
                    let m = m / mn;
                    let c = m.dot(&a).max(0.25);
                    m / c
                }
            };
            out.push(self.points[i] + normal * offset(self.cum[i]));
        }
        Polyline::new(out).unwrap_or_else(|_| self.clone())
    }

    /// Curvature (1/m, left positive) at arc length `s`: the heading change
    /// between the segments `half_window` metres before and after, over the
    /// distance between their midpoints (dividing by the window itself would
    /// oscillate with how many vertices the window happens to cross).
    pub fn curvature_at(&self, s: f64, half_window: f64) -> f64 {
        let i0 = self.segment_at((s - half_window).max(0.0));
        let i1 = self.segment_at((s + half_window).min(self.length()));
        if i0 == i1 {
            return 0.0;
        }
        let mid = |i: usize| 0.5 * (self.cum[i] + self.cum[i + 1]);
        let h = |i: usize| {
            let d = self.points[i + 1] - self.points[i];
            d.y.atan2(d.x)
        };
        let mut turn = 0.0;
        for i in i0..i1 {
            turn += wrap_angle(h(i + 1) - h(i));
        }
        turn / (mid(i1) - mid(i0))
    }

    /// Resamples at a fixed spacing (last point always included).
    pub fn resample(&self, spacing: f64) -> Vec<(f64, Vec2)> {
        let len = self.length();
        let n = (len / spacing).ceil().max(1.0) as usize;
        let mut v: Vec<(f64, Vec2)> = (0..n).map(|k| {
            let s = k as f64 * spacing;
            (s, self.point_at(s))
        }).collect();
        v.push((len, self.last()));
        v
    }

    /// Reversed copy.
    pub fn reversed(&self) -> Polyline {
        let mut p = self.points.clone();
        p.reverse();
        Polyline::new(p).expect("reversing a valid polyline is valid")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn l_shape() -> Polyline {
        Polyline::new(vec![Vec2::new(0.0, 0.0), Vec2::new(10.0, 0.0), Vec2::new(10.0, 5.0)]).unwrap()
    }

    #[test]
    fn project_boxed_is_project_bit_for_bit() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        // Far from the origin (as georeferenced maps are), winding back on
        // itself (a spiral: many segments near one point), a zigzag whose
        // last box is partly filled, and one two-point line; the vertices
        // as probes give exact ties between neighbouring segments.
        let base = Vec2::new(3_512.25, -1_204.5);
        let spiral: Vec<Vec2> = (0..203).map(|k| {
            let a = 0.11 * k as f64;
            base + Vec2::new(a.cos(), a.sin()) * (2.0 + 0.05 * k as f64)
        }).collect();
        let zigzag: Vec<Vec2> = (0..37).map(|k| base + Vec2::new(k as f64, if k % 2 == 0 { 0.0 } else { 0.7 })).collect();
        let lines = [Polyline::new(spiral).unwrap(), Polyline::new(zigzag).unwrap(),
                     Polyline::new(vec![base, base + Vec2::new(4.0, 3.0)]).unwrap(), l_shape()];
        for line in &lines {
            let boxes = line.segment_boxes();
            assert_eq!(boxes.len(), (line.points().len() - 1).div_ceil(SEGMENT_BOX_LEN));
            let mut probes: Vec<Vec2> = line.points().to_vec();
            probes.extend((0..2000).map(|_| base + Vec2::new(60.0 * rng.random::<f64>() - 20.0, 40.0 * rng.random::<f64>() - 20.0)));
            for p in &probes {
                let (a, b) = (line.project(p), line.project_boxed(p, &boxes));
                assert_eq!((a.s.to_bits(), a.t.to_bits(), a.segment, a.dist2.to_bits()),
                           (b.s.to_bits(), b.t.to_bits(), b.segment, b.dist2.to_bits()), "at {p:?}");
            }
        }
    }

    #[test]
    fn arc_length_is_sum_of_segments() {
        let p = l_shape();
        assert_eq!(p.cum_lengths(), &[0.0, 10.0, 15.0]);
        assert_eq!(p.length(), 15.0);
    }

    #[test]
    fn duplicates_dropped_and_degenerate_rejected() {
        let p = Polyline::new(vec![Vec2::new(0.0, 0.0), Vec2::new(0.0, 0.0), Vec2::new(1.0, 0.0)]).unwrap();
        assert_eq!(p.points().len(), 2);
        assert!(Polyline::new(vec![Vec2::new(1.0, 1.0)]).is_err());
        assert!(Polyline::new(vec![Vec2::new(1.0, 1.0), Vec2::new(1.0, 1.0)]).is_err());
        let e = Polyline::new(vec![Vec2::new(0.0, 0.0), Vec2::new(f64::NAN, 0.0)]).unwrap_err();
        assert!(e.contains("vertex 1"), "{e}");
    }

    #[test]
    fn point_at_and_heading() {
        let p = l_shape();
        assert!((p.point_at(12.0) - Vec2::new(10.0, 2.0)).norm() < 1e-12);
        assert!((p.point_at(-3.0) - Vec2::new(0.0, 0.0)).norm() < 1e-12);
        assert!((p.point_at(99.0) - Vec2::new(10.0, 5.0)).norm() < 1e-12);
        assert!((p.heading_at(12.0) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn projection_round_trips_through_frame() {
        let p = Polyline::new((0..50).map(|k| {
            let a = k as f64 * 0.05;
            Vec2::new(20.0 * a.cos(), 20.0 * a.sin())
        }).collect()).unwrap();
        for &(s, t) in &[(1.3, 0.5), (10.4, -1.2), (30.6, 1.7), (45.2, 0.0)] {
            let w = p.frame_to_world(s, t);
            let q = p.project(&w);
            assert!((q.s - s).abs() < 1e-9, "s {s} -> {}", q.s);
            assert!((q.t - t).abs() < 1e-9, "t {t} -> {}", q.t);
        }
    }

    #[test]
    fn projection_sign_is_left_positive() {
        let p = l_shape();
        let q = p.project(&Vec2::new(5.0, 2.0));
        assert!((q.s - 5.0).abs() < 1e-12 && (q.t - 2.0).abs() < 1e-12);
        let q = p.project(&Vec2::new(5.0, -1.0));
        assert!((q.t + 1.0).abs() < 1e-12);
    }

    #[test]
    fn curvature_of_circle() {
        let r = 25.0;
        let p = Polyline::new((0..200).map(|k| {
            let a = k as f64 * 0.01;
            Vec2::new(r * a.cos(), r * a.sin())
        }).collect()).unwrap();
        let k = p.curvature_at(20.0, 4.0);
        assert!((k - 1.0 / r).abs() < 1e-3, "{k}");
    }

    #[test]
    fn wrap_angle_range() {
        for a in [-10.0, -3.2, 0.0, 3.2, 7.0, std::f64::consts::PI] {
            let w = wrap_angle(a);
            assert!(w > -std::f64::consts::PI - 1e-12 && w <= std::f64::consts::PI + 1e-12);
            assert!(((w - a) / std::f64::consts::TAU).round() * std::f64::consts::TAU - (w - a) < 1e-9);
        }
    }

    #[test]
    fn local_frame() {
        let o = Vec2::new(1.0, 1.0);
        let l = to_local(&Vec2::new(1.0, 3.0), &o, std::f64::consts::FRAC_PI_2);
        assert!((l - Vec2::new(2.0, 0.0)).norm() < 1e-12);
    }
}
