//! A fast first question for the pedestrian and vehicle checks that look
//! at every other agent each step: is any of these points near at all?

use crate::geom::Vec2;

/// Rounding allowance of the f32 pass, m: f32 offsets over a town (a few
/// km) round by under a millimetre, so 10 cm can only admit more points.
const MARGIN_M: f64 = 0.1;

/// Lanes of one pass of [`NearPoints::any_within`]: the coordinate lists
/// are padded to a multiple of it, so the pass has no scalar tail (which
/// cost as much as the vector part at 20-31 points).
const CHUNK: usize = 8;

/// Points laid out as f32 offsets from the first one, x and y apart, so
/// that [`NearPoints::any_within`] is one pass the compiler vectorizes
/// (four f32 lanes, two vectors per chunk of [`CHUNK`] points). It only ever says "maybe" for a point the exact test
/// might pass: callers run their exact test after a `true`, so what they
/// decide is unchanged. The offsets keep f32 precise where a map sits at
/// large georeferenced coordinates.
#[derive(Debug, Clone, Default)]
pub(crate) struct NearPoints {
    origin: Vec2,
    x: Vec<f32>,
    y: Vec<f32>,
}

impl NearPoints {
    pub(crate) fn reserve(&mut self, n: usize) {
        let n = n.div_ceil(CHUNK) * CHUNK;
        for v in [&mut self.x, &mut self.y] {
            v.reserve(n.saturating_sub(v.capacity()));
        }
    }

    pub(crate) fn clear(&mut self) {
        self.x.clear();
        self.y.clear();
    }

    /// Replaces the points.
    pub(crate) fn set(&mut self, points: impl Iterator<Item = Vec2> + Clone) {
        self.clear();
        let o = points.clone().next().unwrap_or_else(Vec2::zeros);
        self.origin = o;
        self.x.extend(points.clone().map(|p| (p.x - o.x) as f32));
        self.y.extend(points.map(|p| (p.y - o.y) as f32));
        // NaN padding: every comparison with it is false, whatever `r`.
        let padded = self.x.len().div_ceil(CHUNK) * CHUNK;
        self.x.resize(padded, f32::NAN);
        self.y.resize(padded, f32::NAN);
    }

    /// Whether any point may lie within `r_m` of `p` (every one that does
    /// is reported; a few slightly farther may be).
    pub(crate) fn any_within(&self, p: Vec2, r_m: f64) -> bool {
        let r = r_m + MARGIN_M;
        let r2 = (r * r) as f32;
        let (px, py) = ((p.x - self.origin.x) as f32, (p.y - self.origin.y) as f32);
        let mut hit = false;
        for (xs, ys) in self.x.chunks_exact(CHUNK).zip(self.y.chunks_exact(CHUNK)) {
            for k in 0..CHUNK {
                let (dx, dy) = (px - xs[k], py - ys[k]);
                hit |= dx * dx + dy * dy <= r2;
            }
        }
        hit
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reports_every_point_within_reach_and_none_far() {
        // Far from the origin, as a georeferenced map would be.
        let base = Vec2::new(512_345.0, 5_412_345.0);
        let pts: Vec<Vec2> = (0..13).map(|k| base + Vec2::new(37.0 * k as f64, -11.0 * k as f64)).collect();
        let mut near = NearPoints::default();
        near.set(pts.iter().copied());
        for (k, q) in pts.iter().enumerate() {
            let p = *q + Vec2::new(3.0, 4.0); // 5 m from point k
            assert!(near.any_within(p, 5.0), "point {k} at exactly 5 m");
            assert!(near.any_within(p, 5.000_001), "point {k} inside");
            assert!(!near.any_within(p, 4.8), "point {k}: nothing within 4.8 m + margin");
        }
        // 13 points: the last five share a chunk with three pads, which no
        // radius reaches, not even an infinite one.
        assert!(near.any_within(base, f64::INFINITY));
        near.set(pts[..1].iter().copied());
        assert!(!near.any_within(pts[12], 100.0), "a pad is never near");
        near.set(std::iter::empty());
        assert!(!near.any_within(base, 1e9));
        assert!(!near.any_within(base, f64::INFINITY));
    }
}
