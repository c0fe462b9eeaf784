//! Uniform-grid spatial index over lane segments and junction areas.
//!
//! A grid beats a tree here: lane segments are short and evenly spread over
//! the map, so a fixed cell size gives a handful of candidates per query with
//! one division per axis and no traversal.

use crate::geom::Vec2;

/// An indexed item: segment `segment` of lane `lane`, or (with
/// `segment == u32::MAX`) the outline of junction `lane`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Entry {
    pub lane: u32,
    pub segment: u32,
}

impl Entry {
    pub const JUNCTION: u32 = u32::MAX;
}

#[derive(Debug, Clone)]
pub struct Grid {
    pub min: Vec2,
    pub cell_m: f64,
    pub nx: usize,
    pub ny: usize,
    /// CSR layout: entries of cell c are `items[starts[c]..starts[c + 1]]`.
    starts: Vec<u32>,
    items: Vec<Entry>,
}

impl Grid {
    /// Builds the grid from (entry, aabb min, aabb max) triples.
    pub fn build(min: Vec2, max: Vec2, cell_m: f64, boxes: &[(Entry, Vec2, Vec2)]) -> Grid {
        let nx = (((max.x - min.x) / cell_m).ceil() as usize).max(1);
        let ny = (((max.y - min.y) / cell_m).ceil() as usize).max(1);
        let mut counts = vec![0u32; nx * ny + 1];
        let range = |lo: &Vec2, hi: &Vec2| {
            let cx0 = (((lo.x - min.x) / cell_m).floor().max(0.0) as usize).min(nx - 1);
            let cy0 = (((lo.y - min.y) / cell_m).floor().max(0.0) as usize).min(ny - 1);
            let cx1 = (((hi.x - min.x) / cell_m).floor().max(0.0) as usize).min(nx - 1);
            let cy1 = (((hi.y - min.y) / cell_m).floor().max(0.0) as usize).min(ny - 1);
            (cx0, cy0, cx1, cy1)
        };
        for (_, lo, hi) in boxes {
            let (x0, y0, x1, y1) = range(lo, hi);
            for cy in y0..=y1 {
                for cx in x0..=x1 {
                    counts[cy * nx + cx + 1] += 1;
                }
            }
        }
        for c in 1..counts.len() {
            counts[c] += counts[c - 1];
        }
        let starts = counts.clone();
        let mut fill = counts;
        let mut items = vec![Entry { lane: 0, segment: 0 }; *starts.last().unwrap() as usize];
        for (e, lo, hi) in boxes {
            let (x0, y0, x1, y1) = range(lo, hi);
            for cy in y0..=y1 {
                for cx in x0..=x1 {
                    let c = cy * nx + cx;
                    items[fill[c] as usize] = *e;
                    fill[c] += 1;
                }
            }
        }
        Grid { min, cell_m, nx, ny, starts, items }
    }

    /// Candidates whose boxes overlap the cell holding `p` (empty outside).
    #[inline]
    pub fn candidates(&self, p: &Vec2) -> &[Entry] {
        let fx = (p.x - self.min.x) / self.cell_m;
        let fy = (p.y - self.min.y) / self.cell_m;
        if !(fx >= 0.0 && fy >= 0.0) {
            return &[];
        }
        // A point exactly on the far edge belongs to the last cell.
        let (cx, cy) = (fx as usize, fy as usize);
        if fx > self.nx as f64 || fy > self.ny as f64 {
            return &[];
        }
        let (cx, cy) = (cx.min(self.nx - 1), cy.min(self.ny - 1));
        let c = cy * self.nx + cx;
        &self.items[self.starts[c] as usize..self.starts[c + 1] as usize]
    }

    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
}
