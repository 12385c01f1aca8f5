//! A uniform cell grid over points or triangles, for the metrics' batched exact queries.
//!
//! Hand-written because the general-purpose indexes cost too much per query for this workload.
//! Measured with callgrind on 10 000 + 10 000 samples and 5 120 triangles: `kiddo` spends about
//! 2 400 instructions per nearest-neighbour query and 4 500 per radius query, the `parry3d-f64`
//! BVH about 3 500 per closest point, which put `evaluate` of a realistic prediction at ~46 ms
//! of CPU — over the 33 ms of a 30 fps frame. The metrics' queries are special: every query
//! point lies on or near a surface sampled uniformly at a known spacing, so a grid whose cells
//! are about that spacing finds the answer in the query's cell and its neighbours, with O(1)
//! cell lookups and no tree descent; building it is a counting sort. The search stays exact
//! (rings of cells are visited until the distance to the unvisited region exceeds the best
//! found). On the same workload `evaluate` now runs ~94 M instructions instead of ~190 M
//! (~25 ms of CPU instead of 46 on the loaded 2-core development machine). [`crate::spatial`]'s
//! `MeshIndex` and `PointIndex` stay the general-purpose indexes.

use nalgebra::Point3;

use crate::mesh::Aabb;

/// Items (points, or triangles by their boxes) bucketed into the cubic cells of a box.
#[derive(Debug, Clone)]
pub(crate) struct CellGrid {
    origin: Point3<f64>,
    cell: f64,
    dims: [usize; 3],
    /// `starts[c] .. starts[c + 1]` index `items` for cell `c`.
    starts: Vec<u32>,
    items: Vec<u32>,
}

/// At most this many cells in a grid (the cell grows past the asked size if needed).
const MAX_CELLS: usize = 1 << 21;

impl CellGrid {
    /// Buckets `n` items, item `i` covering the box `bounds(i)`, into cells of about `cell`
    /// (metres) over `extent`.
    pub(crate) fn new(
        extent: &Aabb,
        cell: f64,
        n: usize,
        bounds: impl Fn(usize) -> (Point3<f64>, Point3<f64>),
    ) -> CellGrid {
        let size = extent.extent();
        let mut cell = if cell.is_finite() && cell > 0.0 {
            cell
        } else {
            size.max().max(1e-9)
        };
        let dims_for = |h: f64| size.map(|s| ((s / h).floor() as usize + 1).min(1 << 20));
        let mut d = dims_for(cell);
        while d.x * d.y * d.z > MAX_CELLS {
            cell *= 1.25;
            d = dims_for(cell);
        }
        // Items far larger than a cell (a few huge triangles among small ones) would fill many
        // cells each: coarsen until the entries stay within a budget.
        let budget = 16 * n + (1 << 20);
        loop {
            let probe = CellGrid {
                origin: extent.min,
                cell,
                dims: [d.x, d.y, d.z],
                starts: Vec::new(),
                items: Vec::new(),
            };
            let entries: usize = (0..n)
                .map(|i| {
                    let (lo, hi) = bounds(i);
                    let (a, b) = probe.cell_range(&lo, &hi);
                    (0..3).map(|k| b[k] - a[k] + 1).product::<usize>()
                })
                .sum();
            if entries <= budget || d.x * d.y * d.z == 1 {
                break;
            }
            cell *= 1.5;
            d = dims_for(cell);
        }
        let mut grid = CellGrid {
            origin: extent.min,
            cell,
            dims: [d.x, d.y, d.z],
            starts: vec![0; d.x * d.y * d.z + 1],
            items: Vec::new(),
        };
        for i in 0..n {
            let (lo, hi) = bounds(i);
            let (a, b) = grid.cell_range(&lo, &hi);
            for z in a[2]..=b[2] {
                for y in a[1]..=b[1] {
                    for x in a[0]..=b[0] {
                        let c = grid.index([x, y, z]);
                        grid.starts[c + 1] += 1;
                    }
                }
            }
        }
        for c in 0..grid.starts.len() - 1 {
            grid.starts[c + 1] += grid.starts[c];
        }
        let mut next = grid.starts.clone();
        grid.items = vec![0; *grid.starts.last().unwrap_or(&0) as usize];
        for i in 0..n {
            let (lo, hi) = bounds(i);
            let (a, b) = grid.cell_range(&lo, &hi);
            for z in a[2]..=b[2] {
                for y in a[1]..=b[1] {
                    for x in a[0]..=b[0] {
                        let c = grid.index([x, y, z]);
                        grid.items[next[c] as usize] = i as u32;
                        next[c] += 1;
                    }
                }
            }
        }
        grid
    }

    #[inline]
    fn index(&self, [x, y, z]: [usize; 3]) -> usize {
        (z * self.dims[1] + y) * self.dims[0] + x
    }

    /// The cell holding `p`, clamped into the grid.
    #[inline]
    fn cell_of(&self, p: &Point3<f64>) -> [usize; 3] {
        let r = (p - self.origin) / self.cell;
        [0, 1, 2].map(|a| (r[a].max(0.0) as usize).min(self.dims[a] - 1))
    }

    /// The cells overlapping the box `lo ..= hi`, clamped into the grid.
    #[inline]
    fn cell_range(&self, lo: &Point3<f64>, hi: &Point3<f64>) -> ([usize; 3], [usize; 3]) {
        (self.cell_of(lo), self.cell_of(hi))
    }

    #[inline]
    fn items_of(&self, c: usize) -> &[u32] {
        &self.items[self.starts[c] as usize..self.starts[c + 1] as usize]
    }

    /// Calls `f` with every item in a cell overlapping the box `lo ..= hi` (an item spanning
    /// several such cells comes once per cell).
    #[inline]
    pub(crate) fn for_each_in_box(
        &self,
        lo: &Point3<f64>,
        hi: &Point3<f64>,
        mut f: impl FnMut(u32),
    ) {
        let (a, b) = self.cell_range(lo, hi);
        for z in a[2]..=b[2] {
            for y in a[1]..=b[1] {
                let row = self.index([0, y, z]);
                let (s, e) = (self.starts[row + a[0]], self.starts[row + b[0] + 1]);
                for &i in &self.items[s as usize..e as usize] {
                    f(i);
                }
            }
        }
    }

    /// Visits the cells around `p` in rings of growing Chebyshev radius, calling
    /// `f(state, item)` with every item of ring `k` and then `done(state, lower)` with a lower
    /// bound of the Euclidean (and so of the L1) distance from `p` to every item not visited
    /// yet; stops when `done` returns true or the rings cover the grid.
    pub(crate) fn rings<S>(
        &self,
        p: &Point3<f64>,
        state: &mut S,
        mut f: impl FnMut(&mut S, u32),
        done: impl Fn(&S, f64) -> bool,
    ) {
        let c = self.cell_of(p);
        let max_k = (0..3)
            .map(|a| c[a].max(self.dims[a] - 1 - c[a]))
            .max()
            .unwrap_or(0);
        for k in 0..=max_k {
            let lo = [0, 1, 2].map(|a| c[a].saturating_sub(k));
            let hi = [0, 1, 2].map(|a| (c[a] + k).min(self.dims[a] - 1));
            for z in lo[2]..=hi[2] {
                let ez = z + k == c[2] || z == c[2] + k;
                for y in lo[1]..=hi[1] {
                    let ey = ez || y + k == c[1] || y == c[1] + k;
                    let row = self.index([0, y, z]);
                    if ey {
                        let (s, e) = (self.starts[row + lo[0]], self.starts[row + hi[0] + 1]);
                        for &i in &self.items[s as usize..e as usize] {
                            f(state, i);
                        }
                    } else {
                        // Only the two x ends of this row are on the ring.
                        if c[0] >= k {
                            for &i in self.items_of(row + c[0] - k) {
                                f(state, i);
                            }
                        }
                        if k > 0 && c[0] + k < self.dims[0] {
                            for &i in self.items_of(row + c[0] + k) {
                                f(state, i);
                            }
                        }
                    }
                }
            }
            // Distance from p to the outside of the visited block; a side at the grid's edge
            // has nothing beyond it.
            let mut lower = f64::INFINITY;
            for a in 0..3 {
                if lo[a] > 0 {
                    lower = lower.min(p[a] - (self.origin[a] + lo[a] as f64 * self.cell));
                }
                if hi[a] + 1 < self.dims[a] {
                    lower = lower.min(self.origin[a] + (hi[a] + 1) as f64 * self.cell - p[a]);
                }
            }
            if lower == f64::INFINITY || done(state, lower.max(0.0)) {
                return;
            }
        }
    }
}

/// Squared distance from `p` to the box `lo ..= hi` (zero inside).
#[inline]
pub(crate) fn box_distance_squared(p: &Point3<f64>, lo: &Point3<f64>, hi: &Point3<f64>) -> f64 {
    let mut d2 = 0.0;
    for a in 0..3 {
        let d = (lo[a] - p[a]).max(p[a] - hi[a]).max(0.0);
        d2 += d * d;
    }
    d2
}
