//! Uniform-grid spatial index over lane segments and junction areas.
//!
//! A grid beats a tree here: lane segments are short and evenly spread over
//! the map, so a fixed cell size gives a handful of candidates per query with
//! one division per axis and no traversal. Each cell also holds its items'
//! boxes, so that a query skips the items whose box misses the point
//! without touching their lanes (scattered over the heap: the point tests
//! were bound by those cache misses).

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

/// Widening of the stored boxes, m: they are f32 offsets from the grid's
/// corner, which round by under a millimetre over any map up to 100 km
/// across, so the widened box holds every point its exact box holds.
const BOX_MARGIN_M: f64 = 0.1;

/// An entry in a cell, with its box (offsets from the grid's `min`, widened
/// by [`BOX_MARGIN_M`]).
#[derive(Debug, Clone, Copy)]
struct Item {
    entry: Entry,
    lo: [f32; 2],
    hi: [f32; 2],
}

#[derive(Debug, Clone)]
pub struct Grid {
    pub min: Vec2,
    pub cell_m: f64,
    pub nx: usize,
    pub ny: usize,
    /// CSR layout: entries of cell c are `items[starts[c]..starts[c + 1]]`.
    starts: Vec<u32>,
    items: Vec<Item>,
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
        let blank = Item { entry: Entry { lane: 0, segment: 0 }, lo: [0.0; 2], hi: [0.0; 2] };
        let mut items = vec![blank; *starts.last().unwrap() as usize];
        for (e, lo, hi) in boxes {
            let (x0, y0, x1, y1) = range(lo, hi);
            let item = Item {
                entry: *e,
                lo: [(lo.x - min.x - BOX_MARGIN_M) as f32, (lo.y - min.y - BOX_MARGIN_M) as f32],
                hi: [(hi.x - min.x + BOX_MARGIN_M) as f32, (hi.y - min.y + BOX_MARGIN_M) as f32],
            };
            for cy in y0..=y1 {
                for cx in x0..=x1 {
                    let c = cy * nx + cx;
                    items[fill[c] as usize] = item;
                    fill[c] += 1;
                }
            }
        }
        Grid { min, cell_m, nx, ny, starts, items }
    }

    /// Candidates whose boxes (widened a little) hold `p`, in the cell's
    /// order (nothing outside the grid).
    #[inline]
    pub fn candidates(&self, p: &Vec2) -> impl Iterator<Item = &Entry> + '_ {
        let (dx, dy) = (p.x - self.min.x, p.y - self.min.y);
        let (qx, qy) = (dx as f32, dy as f32);
        self.cell(dx, dy).iter().filter(move |it| qx >= it.lo[0] && qx <= it.hi[0] && qy >= it.lo[1] && qy <= it.hi[1]).map(|it| &it.entry)
    }

    /// The items of the cell holding the point `(dx, dy)` from `min`.
    fn cell(&self, dx: f64, dy: f64) -> &[Item] {
        let fx = dx / self.cell_m;
        let fy = dy / self.cell_m;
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
