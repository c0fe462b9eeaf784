//! Reference-line geometry of OpenDRIVE roads (2D; elevation is ignored).
//!
//! Every record is evaluated at a distance `ds` from its own start, in arc
//! length along the curve:
//!
//! * `line`: closed form.
//! * `arc`: closed form, `x = x0 + (sin(h0 + k ds) - sin h0) / k`, ...
//! * `spiral` (clothoid, curvature linear in s): heading is the closed-form
//!   quadratic `h0 + k0 ds + dk ds^2 / 2`; position is the integral of the unit
//!   tangent by composite 5-point Gauss-Legendre quadrature on steps short
//!   enough that the heading turns by at most 0.25 rad in each (error well
//!   below 1e-9 m on town-scale spirals), tabulated once per record so that
//!   a pose costs one short step from the nearest table entry.
//! * `poly3` (`v = a + b u + c u^2 + d u^3` in the record's local frame) and
//!   `paramPoly3` (`u(p)`, `v(p)` cubic in p, `pRange` `arcLength` or
//!   `normalized`): `ds` is converted to the curve parameter through a table
//!   of arc length (Gauss-Legendre per step) refined by Newton steps, so that
//!   `ds` is true arc length as OpenDRIVE defines s. For `paramPoly3` the
//!   curve's true arc length is scaled onto the record's `length` (the two
//!   agree for well-formed files), so the record ends where the curve ends.

/// A cubic polynomial record `a + b ds + c ds^2 + d ds^3`, `ds = s - s0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Cubic {
    pub s0: f64,
    pub a: f64,
    pub b: f64,
    pub c: f64,
    pub d: f64,
}

impl Cubic {
    #[inline]
    pub fn eval(&self, s: f64) -> f64 {
        let ds = s - self.s0;
        self.a + ds * (self.b + ds * (self.c + ds * self.d))
    }

    /// Whether the record is at most linear (exactly representable by linear
    /// interpolation between samples).
    pub fn is_linear(&self) -> bool {
        self.c == 0.0 && self.d == 0.0
    }
}

/// 5-point Gauss-Legendre nodes and weights on [-1, 1].
const GL_X: [f64; 5] = [
    0.0,
    -0.538_469_310_105_683_1,
    0.538_469_310_105_683_1,
    -0.906_179_845_938_664,
    0.906_179_845_938_664,
];
const GL_W: [f64; 5] = [
    0.568_888_888_888_888_9,
    0.478_628_670_499_366_5,
    0.478_628_670_499_366_5,
    0.236_926_885_056_189_1,
    0.236_926_885_056_189_1,
];

/// Integral of `f` over `[a, b]` by 5-point Gauss-Legendre.
#[inline]
fn gauss(a: f64, b: f64, f: impl Fn(f64) -> f64) -> f64 {
    let h = 0.5 * (b - a);
    let m = 0.5 * (a + b);
    let mut acc = 0.0;
    for k in 0..5 {
        acc += GL_W[k] * f(m + h * GL_X[k]);
    }
    acc * h
}

/// Most sub-intervals any single table may use (bounds the work a hostile
/// file can cause).
const MAX_STEPS: usize = 200_000;

/// Largest heading change a single arc or spiral may make, radians (about
/// 300 full turns; real roads turn by a few).
pub const MAX_TURN_RAD: f64 = 2000.0;

/// A `paramPoly3` whose true arc length differs from its `length` by more
/// than this fraction is malformed.
pub const PARAM_LENGTH_TOL: f64 = 0.1;

/// Arc-length table of a parametric curve: parameter values and the arc
/// length from the curve start at each.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ArcTable {
    p: Vec<f64>,
    s: Vec<f64>,
}

impl ArcTable {
    /// Tabulates `speed(p) = |dC/dp|` from 0 to `p_end` in `n` steps.
    fn build(p_end: f64, n: usize, speed: &impl Fn(f64) -> f64) -> ArcTable {
        let n = n.clamp(1, MAX_STEPS);
        let mut p = Vec::with_capacity(n + 1);
        let mut s = Vec::with_capacity(n + 1);
        p.push(0.0);
        s.push(0.0);
        let mut acc = 0.0;
        for i in 1..=n {
            let a = p_end * (i - 1) as f64 / n as f64;
            let b = p_end * i as f64 / n as f64;
            acc += gauss(a, b, speed);
            p.push(b);
            s.push(acc);
        }
        ArcTable { p, s }
    }

    pub fn total(&self) -> f64 {
        *self.s.last().unwrap()
    }

    /// Parameter at arc length `target` (clamped to the table), refined by
    /// Newton steps on the exact arc-length integral.
    fn param_at(&self, target: f64, speed: &impl Fn(f64) -> f64) -> f64 {
        let n = self.s.len() - 1;
        let t = target.clamp(0.0, self.total());
        let i = self.s.partition_point(|&x| x <= t).saturating_sub(1).min(n - 1);
        let (p0, p1, s0, s1) = (self.p[i], self.p[i + 1], self.s[i], self.s[i + 1]);
        let mut p = if s1 > s0 { p0 + (p1 - p0) * (t - s0) / (s1 - s0) } else { p0 };
        for _ in 0..3 {
            let v = speed(p);
            if v.is_nan() || v <= 1e-12 {
                break;
            }
            let err = s0 + gauss(p0, p, speed) - t;
            p = (p - err / v).clamp(p0, p1);
        }
        p
    }
}

/// The shape of one planView record.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Shape {
    Line,
    Arc { k: f64 },
    /// Curvature `k0 + dk * ds`; `table[i]` is the local position at
    /// `ds = i * step` (integrated once, so a pose costs one short step).
    Spiral { k0: f64, dk: f64, step: f64, table: Vec<(f64, f64)> },
    Poly3 { a: f64, b: f64, c: f64, d: f64, table: ArcTable },
    /// `scale` converts record arc length into the curve's true arc length.
    ParamPoly3 { u: [f64; 4], v: [f64; 4], table: ArcTable, scale: f64 },
}

/// One planView `<geometry>` record.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Geometry {
    pub s0: f64,
    pub x: f64,
    pub y: f64,
    pub hdg: f64,
    pub length: f64,
    pub shape: Shape,
}

#[inline]
fn cubic_val(c: &[f64; 4], p: f64) -> f64 {
    c[0] + p * (c[1] + p * (c[2] + p * c[3]))
}

#[inline]
fn cubic_der(c: &[f64; 4], p: f64) -> f64 {
    c[1] + p * (2.0 * c[2] + p * 3.0 * c[3])
}

/// Table resolution for poly3 / paramPoly3: ~0.25 m of curve per step.
fn table_steps(length: f64) -> usize {
    ((length / 0.25).ceil() as usize).max(16)
}

impl Geometry {
    pub fn line(s0: f64, x: f64, y: f64, hdg: f64, length: f64) -> Geometry {
        Geometry { s0, x, y, hdg, length, shape: Shape::Line }
    }

    pub fn arc(s0: f64, x: f64, y: f64, hdg: f64, length: f64, k: f64) -> Geometry {
        Geometry { s0, x, y, hdg, length, shape: Shape::Arc { k } }
    }

    /// The table step keeps the heading change per step at most 0.25 rad;
    /// the parser bounds `|curvature| * length` by [`MAX_TURN_RAD`] so the
    /// table stays small.
    pub fn spiral(s0: f64, x: f64, y: f64, hdg: f64, length: f64, k_start: f64, k_end: f64) -> Geometry {
        let dk = if length > 0.0 { (k_end - k_start) / length } else { 0.0 };
        let kmax = k_start.abs().max(k_end.abs());
        let step = if kmax > 0.0 { (0.25 / kmax).min(1.0) } else { 1.0 };
        let n = ((length / step).ceil() as usize).clamp(1, MAX_STEPS);
        let step = if length > 0.0 { length / n as f64 } else { 1.0 };
        let theta = |u: f64| u * (k_start + 0.5 * dk * u);
        let mut table = Vec::with_capacity(n + 1);
        let (mut lx, mut ly) = (0.0, 0.0);
        table.push((0.0, 0.0));
        for i in 0..n {
            let (a, b) = (i as f64 * step, (i + 1) as f64 * step);
            lx += gauss(a, b, |u| theta(u).cos());
            ly += gauss(a, b, |u| theta(u).sin());
            table.push((lx, ly));
        }
        Geometry { s0, x, y, hdg, length, shape: Shape::Spiral { k0: k_start, dk, step, table } }
    }

    pub fn poly3(s0: f64, x: f64, y: f64, hdg: f64, length: f64, abcd: [f64; 4]) -> Geometry {
        let [a, b, c, d] = abcd;
        // Arc length >= u, so the curve reaches `length` by u = length.
        let speed = move |u: f64| {
            let dv = b + u * (2.0 * c + u * 3.0 * d);
            (1.0 + dv * dv).sqrt()
        };
        let table = ArcTable::build(length, table_steps(length), &speed);
        Geometry { s0, x, y, hdg, length, shape: Shape::Poly3 { a, b, c, d, table } }
    }

    /// `normalized`: p runs over [0, 1]; otherwise over [0, length].
    #[allow(clippy::too_many_arguments)]
    pub fn param_poly3(
        s0: f64, x: f64, y: f64, hdg: f64, length: f64, u: [f64; 4], v: [f64; 4], normalized: bool,
    ) -> Geometry {
        let p_end = if normalized { 1.0 } else { length };
        let speed = move |p: f64| cubic_der(&u, p).hypot(cubic_der(&v, p));
        let table = ArcTable::build(p_end, table_steps(length), &speed);
        let total = table.total();
        let scale = if length > 0.0 && total.is_finite() && total > 0.0 { total / length } else { 1.0 };
        Geometry { s0, x, y, hdg, length, shape: Shape::ParamPoly3 { u, v, table, scale } }
    }

    /// For `paramPoly3`: the curve's true arc length over the record's
    /// `length` (1 for the other shapes).
    pub fn length_ratio(&self) -> f64 {
        match &self.shape {
            Shape::ParamPoly3 { table, .. } if self.length > 0.0 => table.total() / self.length,
            _ => 1.0,
        }
    }

    /// Whether the record is a straight line (no curvature anywhere).
    pub fn is_straight(&self) -> bool {
        match &self.shape {
            Shape::Line => true,
            Shape::Arc { k } => *k == 0.0,
            Shape::Spiral { k0, dk, .. } => *k0 == 0.0 && *dk == 0.0,
            Shape::Poly3 { c, d, .. } => *c == 0.0 && *d == 0.0,
            Shape::ParamPoly3 { u, v, .. } => u[2] == 0.0 && u[3] == 0.0 && v[2] == 0.0 && v[3] == 0.0,
        }
    }

    /// Pose `(x, y, heading)` at `ds` from the record start (extrapolated
    /// past the end for line and arc; clamped for the others).
    pub fn pose(&self, ds: f64) -> (f64, f64, f64) {
        let (c0, s0) = (self.hdg.cos(), self.hdg.sin());
        match &self.shape {
            Shape::Line => (self.x + ds * c0, self.y + ds * s0, self.hdg),
            Shape::Arc { k } => {
                let k = *k;
                if k.abs() < 1e-12 {
                    return (self.x + ds * c0, self.y + ds * s0, self.hdg);
                }
                let h = self.hdg + k * ds;
                (self.x + (h.sin() - s0) / k, self.y - (h.cos() - c0) / k, h)
            }
            Shape::Spiral { k0, dk, step, table } => {
                let (k0, dk) = (*k0, *dk);
                let ds = ds.clamp(0.0, self.length.max(0.0));
                let theta = |u: f64| u * (k0 + 0.5 * dk * u);
                let i = ((ds / step) as usize).min(table.len() - 1);
                let a = i as f64 * step;
                let (mut lx, mut ly) = table[i];
                if ds > a {
                    lx += gauss(a, ds, |u| theta(u).cos());
                    ly += gauss(a, ds, |u| theta(u).sin());
                }
                (self.x + lx * c0 - ly * s0, self.y + lx * s0 + ly * c0, self.hdg + theta(ds))
            }
            Shape::Poly3 { a, b, c, d, table } => {
                let (b, c, d) = (*b, *c, *d);
                let speed = |u: f64| {
                    let dv = b + u * (2.0 * c + u * 3.0 * d);
                    (1.0 + dv * dv).sqrt()
                };
                let u = table.param_at(ds, &speed);
                let v = *a + u * (b + u * (c + u * d));
                let dv = b + u * (2.0 * c + u * 3.0 * d);
                (self.x + u * c0 - v * s0, self.y + u * s0 + v * c0, self.hdg + dv.atan())
            }
            Shape::ParamPoly3 { u, v, table, scale } => {
                let speed = |p: f64| cubic_der(u, p).hypot(cubic_der(v, p));
                let p = table.param_at(ds * scale, &speed);
                let (lu, lv) = (cubic_val(u, p), cubic_val(v, p));
                let (du, dv) = (cubic_der(u, p), cubic_der(v, p));
                let h = if du == 0.0 && dv == 0.0 { 0.0 } else { dv.atan2(du) };
                (self.x + lu * c0 - lv * s0, self.y + lu * s0 + lv * c0, self.hdg + h)
            }
        }
    }
}

/// A road's reference line: its planView records sorted by `s0`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct RefLine {
    pub geoms: Vec<Geometry>,
}

impl RefLine {
    /// Index of the record holding `s`.
    pub fn index_at(&self, s: f64) -> usize {
        self.geoms.partition_point(|g| g.s0 <= s).saturating_sub(1)
    }

    /// Pose `(x, y, heading)` at road coordinate `s`.
    pub fn pose(&self, s: f64) -> (f64, f64, f64) {
        let g = &self.geoms[self.index_at(s)];
        g.pose((s - g.s0).max(0.0))
    }

    /// End of the last record.
    pub fn end(&self) -> f64 {
        self.geoms.last().map_or(0.0, |g| g.s0 + g.length)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    /// Brute-force integration of a heading function with the midpoint rule.
    fn integrate(len: f64, n: usize, heading: impl Fn(f64) -> f64) -> (f64, f64) {
        let h = len / n as f64;
        let (mut x, mut y) = (0.0, 0.0);
        for i in 0..n {
            let u = (i as f64 + 0.5) * h;
            x += heading(u).cos() * h;
            y += heading(u).sin() * h;
        }
        (x, y)
    }

    #[test]
    fn line_endpoint_and_heading() {
        let g = Geometry::line(0.0, 1.0, 2.0, 0.5, 10.0);
        let (x, y, h) = g.pose(10.0);
        assert!(close(x, 1.0 + 10.0 * 0.5f64.cos(), 1e-12));
        assert!(close(y, 2.0 + 10.0 * 0.5f64.sin(), 1e-12));
        assert_eq!(h, 0.5);
        assert!(g.is_straight());
    }

    #[test]
    fn arc_closed_form() {
        // Quarter circle of radius 20 turning left from heading 0 at origin.
        let r = 20.0;
        let len = r * PI / 2.0;
        let g = Geometry::arc(0.0, 0.0, 0.0, 0.0, len, 1.0 / r);
        let (x, y, h) = g.pose(len);
        assert!(close(x, r, 1e-9) && close(y, r, 1e-9), "({x}, {y})");
        assert!(close(h, PI / 2.0, 1e-12));
        // Right turn (negative curvature), other heading.
        let g = Geometry::arc(0.0, 5.0, 5.0, PI / 2.0, len, -1.0 / r);
        let (x, y, h) = g.pose(len);
        assert!(close(x, 5.0 + r, 1e-9) && close(y, 5.0 + r, 1e-9), "({x}, {y})");
        assert!(close(h, 0.0, 1e-12));
        // Every point is at distance r from the centre.
        let g = Geometry::arc(0.0, 3.0, -1.0, 0.3, 50.0, 1.0 / r);
        let centre = (3.0 - r * 0.3f64.sin(), -1.0 + r * 0.3f64.cos());
        for k in 0..=10 {
            let (x, y, _) = g.pose(5.0 * k as f64);
            assert!(close((x - centre.0).hypot(y - centre.1), r, 1e-9));
        }
    }

    #[test]
    fn spiral_matches_numerical_integration() {
        let (k0, k1, len) = (0.01, 0.08, 60.0);
        let g = Geometry::spiral(0.0, 10.0, -4.0, 0.7, len, k0, k1);
        let dk = (k1 - k0) / len;
        let heading = |u: f64| 0.7 + k0 * u + 0.5 * dk * u * u;
        let (lx, ly) = integrate(len, 2_000_000, heading);
        let (x, y, h) = g.pose(len);
        assert!(close(x, 10.0 + lx, 1e-6) && close(y, -4.0 + ly, 1e-6), "({x}, {y}) vs ({}, {})", 10.0 + lx, -4.0 + ly);
        assert!(close(h, heading(len), 1e-12));
        // Curvature is linear in s: finite-difference heading derivative.
        for &s in &[5.0, 20.0, 35.0, 55.0] {
            let e = 1e-4;
            let k = (g.pose(s + e).2 - g.pose(s - e).2) / (2.0 * e);
            assert!(close(k, k0 + dk * s, 1e-8), "k({s}) = {k}");
        }
        // A spiral from zero curvature, and a decreasing one.
        let g = Geometry::spiral(0.0, 0.0, 0.0, 0.0, 30.0, 0.0, -0.05);
        let (lx, ly) = integrate(30.0, 1_000_000, |u| -0.5 * (0.05 / 30.0) * u * u);
        let (x, y, _) = g.pose(30.0);
        assert!(close(x, lx, 1e-6) && close(y, ly, 1e-6));
        // Position is continuous and the curve has unit speed.
        let mut prev = g.pose(0.0);
        for k in 1..=300 {
            let p = g.pose(k as f64 * 0.1);
            let d = (p.0 - prev.0).hypot(p.1 - prev.1);
            assert!(close(d, 0.1, 1e-6), "step {k}: {d}");
            prev = p;
        }
    }

    #[test]
    fn poly3_arc_length_and_shape() {
        // v = 0.01 u^2 (a parabola); check the point lies on it and that s is
        // arc length.
        let g = Geometry::poly3(0.0, 0.0, 0.0, 0.0, 40.0, [0.0, 0.0, 0.01, 0.0]);
        let mut prev = g.pose(0.0);
        for k in 1..=400 {
            let p = g.pose(k as f64 * 0.1);
            assert!(close(p.1, 0.01 * p.0 * p.0, 1e-9), "off the curve at {k}");
            let d = (p.0 - prev.0).hypot(p.1 - prev.1);
            assert!(close(d, 0.1, 1e-5), "step {k}: {d}");
            assert!(close(p.2, (0.02 * p.0).atan(), 1e-9));
            prev = p;
        }
        // Rotated and offset by `a`.
        let g = Geometry::poly3(0.0, 1.0, 1.0, PI / 2.0, 10.0, [0.5, 0.0, 0.0, 0.0]);
        let (x, y, h) = g.pose(10.0);
        assert!(close(x, 0.5, 1e-9) && close(y, 11.0, 1e-9) && close(h, PI / 2.0, 1e-12), "({x},{y},{h})");
    }

    #[test]
    fn param_poly3_both_ranges() {
        // A straight line u = p, v = 0 (arcLength), then the same curve normalized.
        let len = 25.0;
        let g = Geometry::param_poly3(0.0, 2.0, 3.0, 0.0, len, [0.0, 1.0, 0.0, 0.0], [0.0; 4], false);
        let (x, y, h) = g.pose(len);
        assert!(close(x, 27.0, 1e-9) && close(y, 3.0, 1e-12) && close(h, 0.0, 1e-12));
        let g = Geometry::param_poly3(0.0, 2.0, 3.0, 0.0, len, [0.0, len, 0.0, 0.0], [0.0; 4], true);
        let (x, y, _) = g.pose(12.5);
        assert!(close(x, 14.5, 1e-9) && close(y, 3.0, 1e-12));
        // A quarter circle approximated by a cubic Bezier of radius 10; the
        // same curve in both parameterisations gives the same points at the
        // same s, and the end point is exact.
        let r = 10.0;
        let kk = 0.552_284_749_8 * r;
        // Bezier (0,0),(kk,0),(r,r-kk),(r,r) in power basis on p in [0,1].
        let bu = [0.0, 3.0 * kk, 3.0 * (r - 2.0 * kk), 3.0 * kk - 2.0 * r];
        let bv = [0.0, 0.0, 3.0 * (r - kk), 3.0 * kk - 2.0 * r];
        let len = r * PI / 2.0; // close to the true length
        let gn = Geometry::param_poly3(0.0, 0.0, 0.0, 0.0, len, bu, bv, true);
        let (x, y, h) = gn.pose(len);
        assert!(close(x, r, 1e-9) && close(y, r, 1e-9), "({x}, {y})");
        assert!(close(h, PI / 2.0, 1e-9));
        // arcLength range: p in [0, len]; rescale the coefficients.
        let sc = |c: [f64; 4]| [c[0], c[1] / len, c[2] / (len * len), c[3] / (len * len * len)];
        let ga = Geometry::param_poly3(0.0, 0.0, 0.0, 0.0, len, sc(bu), sc(bv), false);
        for k in 0..=20 {
            let s = len * k as f64 / 20.0;
            let (a, b) = (gn.pose(s), ga.pose(s));
            assert!(close(a.0, b.0, 1e-7) && close(a.1, b.1, 1e-7), "s = {s}");
        }
        // Unit speed in s.
        let mut prev = gn.pose(0.0);
        for k in 1..=100 {
            let p = gn.pose(len * k as f64 / 100.0);
            let d = (p.0 - prev.0).hypot(p.1 - prev.1);
            assert!(close(d, len / 100.0, 1e-4), "{d}");
            prev = p;
        }
    }

    #[test]
    fn refline_selects_records() {
        let rl = RefLine { geoms: vec![Geometry::line(0.0, 0.0, 0.0, 0.0, 10.0), Geometry::arc(10.0, 10.0, 0.0, 0.0, 10.0, 0.1)] };
        let (x, y, _) = rl.pose(5.0);
        assert!(close(x, 5.0, 1e-12) && close(y, 0.0, 1e-12));
        let (x, y, h) = rl.pose(20.0);
        assert!(close(h, 1.0, 1e-12));
        assert!(close(x, 10.0 + 1.0f64.sin() / 0.1, 1e-9) && close(y, (1.0 - 1.0f64.cos()) / 0.1, 1e-9));
        assert_eq!(rl.end(), 20.0);
    }
}
