//! A coarse occupancy grid for placing obstacles.
//!
//! Each cell holds bit flags. Marking is conservative: a shape is marked on
//! every cell whose centre lies within the shape grown by [`Raster::PAD`],
//! and a query looks at every cell whose centre lies within the queried shape
//! grown by `PAD`. Since every point of the plane is within `PAD` of its
//! cell's centre, a query that finds no flag proves the two shapes disjoint,
//! whatever the cell size.

use crate::geom::Vec2;

pub(super) struct Raster {
    min: Vec2,
    nx: usize,
    ny: usize,
    bits: Vec<u8>,
}

/// An axis-aligned span of cells in one row: (row, first column, last column).
type Span = (usize, usize, usize);

impl Raster {
    pub const CELL_M: f64 = 0.5;
    /// Half the cell diagonal, plus a hair for rounding.
    pub const PAD: f64 = Self::CELL_M * std::f64::consts::FRAC_1_SQRT_2 + 1e-3;

    pub fn new(min: Vec2, max: Vec2) -> Raster {
        let nx = ((max.x - min.x) / Self::CELL_M).ceil().max(1.0) as usize;
        let ny = ((max.y - min.y) / Self::CELL_M).ceil().max(1.0) as usize;
        Raster { min, nx, ny, bits: vec![0; nx * ny] }
    }

    /// Rows of cells whose centres lie in [lo, hi] in y, with the x interval
    /// `span_x(y)` of the shape on each; cells outside the grid are reported
    /// through `outside`.
    fn spans(&self, lo_y: f64, hi_y: f64, span_x: impl Fn(f64) -> Option<(f64, f64)>, mut f: impl FnMut(Span), outside: &mut bool) {
        let c = Self::CELL_M;
        let row0 = ((lo_y - self.min.y) / c - 0.5).ceil();
        let row1 = ((hi_y - self.min.y) / c - 0.5).floor();
        if row0 < 0.0 || row1 >= self.ny as f64 {
            *outside = true;
        }
        let (row0, row1) = (row0.max(0.0) as usize, row1.min(self.ny as f64 - 1.0));
        if row1 < 0.0 {
            return;
        }
        for row in row0..=row1 as usize {
            let y = self.min.y + (row as f64 + 0.5) * c;
            let Some((x0, x1)) = span_x(y) else { continue };
            let col0 = ((x0 - self.min.x) / c - 0.5).ceil();
            let col1 = ((x1 - self.min.x) / c - 0.5).floor();
            if col0 < 0.0 || col1 >= self.nx as f64 {
                *outside = true;
            }
            let (col0, col1) = (col0.max(0.0), col1.min(self.nx as f64 - 1.0));
            if col1 >= col0 {
                f((row, col0 as usize, col1 as usize));
            }
        }
    }

    fn set(&mut self, spans: Vec<Span>, bit: u8) {
        for (row, c0, c1) in spans {
            for v in &mut self.bits[row * self.nx + c0..=row * self.nx + c1] {
                *v |= bit;
            }
        }
    }

    fn any(&self, spans: &[Span], mask: u8) -> bool {
        spans.iter().any(|&(row, c0, c1)| self.bits[row * self.nx + c0..=row * self.nx + c1].iter().any(|v| v & mask != 0))
    }

    /// Marks the points within `r + PAD` of segment ab.
    pub fn mark_capsule(&mut self, a: Vec2, b: Vec2, r: f64, bit: u8) {
        let spans = self.capsule_spans(a, b, r + Self::PAD, &mut false);
        self.set(spans, bit);
    }

    /// Whether a flag of `mask` lies within `r + PAD` of `c` (true also when
    /// the disc leaves the grid).
    pub fn disc_hits(&self, c: Vec2, r: f64, mask: u8) -> bool {
        let mut outside = false;
        let spans = self.capsule_spans(c, c, r + Self::PAD, &mut outside);
        outside || self.any(&spans, mask)
    }

    /// Marks the points within `r + PAD` of a convex polygon.
    pub fn mark_convex(&mut self, poly: &[Vec2], r: f64, bit: u8) {
        let spans = self.convex_spans(poly, r + Self::PAD, &mut false);
        self.set(spans, bit);
    }

    /// Whether a flag of `mask` lies within `r + PAD` of a convex polygon
    /// (true also when it leaves the grid).
    pub fn convex_hits(&self, poly: &[Vec2], r: f64, mask: u8) -> bool {
        let mut outside = false;
        let spans = self.convex_spans(poly, r + Self::PAD, &mut outside);
        outside || self.any(&spans, mask)
    }

    fn capsule_spans(&self, a: Vec2, b: Vec2, r: f64, outside: &mut bool) -> Vec<Span> {
        let mut spans = Vec::new();
        let d = b - a;
        let len = d.norm();
        let dir = if len > 1e-12 { d / len } else { Vec2::new(1.0, 0.0) };
        let disc = move |c: Vec2, y: f64| {
            let dy = y - c.y;
            (dy.abs() <= r).then(|| {
                let h = (r * r - dy * dy).sqrt();
                (c.x - h, c.x + h)
            })
        };
        let span_x = |y: f64| {
            // The capsule is the union of the two end discs and the band
            // |cross(dir, p - a)| <= r, 0 <= dir.(p - a) <= len; on a row each
            // piece is an interval and, the capsule being convex, so is their
            // union.
            let mut lo = f64::INFINITY;
            let mut hi = f64::NEG_INFINITY;
            for iv in [disc(a, y), disc(b, y), band(a, dir, len, r, y)].into_iter().flatten() {
                lo = lo.min(iv.0);
                hi = hi.max(iv.1);
            }
            (lo <= hi).then_some((lo, hi))
        };
        self.spans(a.y.min(b.y) - r, a.y.max(b.y) + r, span_x, |s| spans.push(s), outside);
        spans
    }

    fn convex_spans(&self, poly: &[Vec2], r: f64, outside: &mut bool) -> Vec<Span> {
        let mut spans = Vec::new();
        let n = poly.len();
        let span_x = |y: f64| {
            // The grown polygon is the union of the polygon and a capsule
            // around each edge; all convex pieces of one convex set.
            let mut lo = f64::INFINITY;
            let mut hi = f64::NEG_INFINITY;
            let mut take = |iv: (f64, f64)| {
                lo = lo.min(iv.0);
                hi = hi.max(iv.1);
            };
            for i in 0..n {
                let (a, b) = (poly[i], poly[(i + 1) % n]);
                // Where the row crosses this edge (the polygon's own span).
                if (a.y - y) * (b.y - y) <= 0.0 && a.y != b.y {
                    let x = a.x + (b.x - a.x) * (y - a.y) / (b.y - a.y);
                    take((x, x));
                }
                let d = b - a;
                let len = d.norm();
                if len > 1e-12 {
                    if let Some(iv) = band(a, d / len, len, r, y) {
                        take(iv);
                    }
                }
                let dy = y - a.y;
                if dy.abs() <= r {
                    let h = (r * r - dy * dy).sqrt();
                    take((a.x - h, a.x + h));
                }
            }
            (lo <= hi).then_some((lo, hi))
        };
        let lo_y = poly.iter().map(|p| p.y).fold(f64::INFINITY, f64::min) - r;
        let hi_y = poly.iter().map(|p| p.y).fold(f64::NEG_INFINITY, f64::max) + r;
        self.spans(lo_y, hi_y, span_x, |s| spans.push(s), outside);
        spans
    }
}

/// The x interval of row y inside the band |cross(dir, p - a)| <= r,
/// 0 <= dir.(p - a) <= len.
fn band(a: Vec2, dir: Vec2, len: f64, r: f64, y: f64) -> Option<(f64, f64)> {
    let dy = y - a.y;
    let mut lo = f64::NEG_INFINITY;
    let mut hi = f64::INFINITY;
    // Along: dir.x * (x - a.x) + dir.y * dy in [0, len].
    // Across: dir.x * dy - dir.y * (x - a.x) in [-r, r].
    for (slope, offset, min, max) in [(dir.x, dir.y * dy, 0.0, len), (-dir.y, dir.x * dy, -r, r)] {
        if slope.abs() < 1e-12 {
            if offset < min || offset > max {
                return None;
            }
            continue;
        }
        let (u, v) = ((min - offset) / slope, (max - offset) / slope);
        lo = lo.max(u.min(v));
        hi = hi.min(u.max(v));
    }
    (lo <= hi).then(|| (a.x + lo, a.x + hi))
}

/// Corners of a box, counter-clockwise.
pub(super) fn box_corners(center: Vec2, half_length: f64, half_width: f64, yaw: f64) -> [Vec2; 4] {
    let (s, c) = yaw.sin_cos();
    let (u, v) = (Vec2::new(c, s) * half_length, Vec2::new(-s, c) * half_width);
    [center - u - v, center + u - v, center + u + v, center - u + v]
}
