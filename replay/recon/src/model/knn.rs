//! Nearest-neighbour helpers over 3-D points (a thin layer over `kiddo`).

use std::num::NonZero;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// A static kd-tree over points; items are the points' indices.
pub(crate) struct PointIndex {
    tree: Option<ImmutableKdTree<f32, 3>>,
    len: usize,
}

impl std::fmt::Debug for PointIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PointIndex")
            .field("len", &self.len)
            .finish()
    }
}

impl PointIndex {
    /// Indexes `points` (which may be empty: every query then answers `None`/nothing).
    pub fn new(points: &[[f32; 3]]) -> Self {
        let tree = if points.is_empty() {
            None
        } else {
            ImmutableKdTree::new_from_slice(points).ok()
        };
        Self {
            tree,
            len: points.len(),
        }
    }

    /// Index and squared distance of the nearest point.
    pub fn nearest(&self, q: &[f32; 3]) -> Option<(u32, f32)> {
        let tree = self.tree.as_ref()?;
        let r = tree
            .query(q)
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        Some((r.item, r.distance))
    }

    /// The `n` nearest points (fewer if the index is smaller), nearest first.
    pub fn nearest_n(&self, q: &[f32; 3], n: usize, out: &mut Vec<u32>) {
        out.clear();
        let (Some(tree), Some(n)) = (self.tree.as_ref(), NonZero::new(n.min(self.len))) else {
            return;
        };
        out.extend(
            tree.query(q)
                .nearest_n::<SquaredEuclidean<f32>>(n)
                .execute()
                .into_iter()
                .map(|r| r.item),
        );
    }
}

/// The k-NN graph of a cloud: `k` neighbour indices per point (the point itself included),
/// row-major `points.len() × k`, nearest first (ties by index). A cloud smaller than `k`
/// repeats its farthest neighbour. Exact: a uniform grid (about `k/2` points per occupied
/// cell for a surface-like cloud) searched in growing shells of cells until the `k`-th best
/// distance is inside the searched region.
pub(crate) fn knn_graph(points: &[[f32; 3]], k: usize) -> Vec<u32> {
    let n = points.len();
    if n == 0 || k == 0 {
        return Vec::new();
    }
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points {
        for d in 0..3 {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    let extent = (0..3)
        .map(|d| hi[d] - lo[d])
        .fold(0.0f32, f32::max)
        .max(1e-12);
    // For a surface-like cloud the k-th neighbour lies about extent·sqrt(k/n) away: with cells
    // a bit larger than that, one shell of 27 cells usually settles a query.
    let g = ((n as f32 / k as f32).sqrt() / 1.2).ceil().clamp(1.0, 64.0) as usize;
    let h = extent / g as f32;
    let dims = [0, 1, 2].map(|d| (((hi[d] - lo[d]) / h) as usize + 1).min(g + 1));
    let cell_of = |p: &[f32; 3]| -> [usize; 3] {
        [0, 1, 2].map(|d| (((p[d] - lo[d]) / h) as usize).min(dims[d] - 1))
    };
    let flat = |c: [usize; 3]| (c[0] * dims[1] + c[1]) * dims[2] + c[2];
    // Counting sort of the points by cell.
    let ncells = dims[0] * dims[1] * dims[2];
    let mut start = vec![0u32; ncells + 1];
    let cells: Vec<usize> = points.iter().map(|p| flat(cell_of(p))).collect();
    for &c in &cells {
        start[c + 1] += 1;
    }
    for i in 0..ncells {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    let mut order = vec![0u32; n];
    for (i, &c) in cells.iter().enumerate() {
        order[fill[c] as usize] = i as u32;
        fill[c] += 1;
    }
    let kk = k.min(n);
    let mut out = Vec::with_capacity(n * k);
    let mut cand: Vec<(f32, u32)> = Vec::with_capacity(256);
    for p in points {
        cand.clear();
        let c = cell_of(p);
        let mut r = 0usize;
        loop {
            // Add the cells of the shell at Chebyshev distance r.
            let rng = |d: usize| c[d].saturating_sub(r)..=(c[d] + r).min(dims[d] - 1);
            for x in rng(0) {
                for y in rng(1) {
                    let on_shell_xy = x.abs_diff(c[0]) == r || y.abs_diff(c[1]) == r;
                    for z in rng(2) {
                        if !on_shell_xy && z.abs_diff(c[2]) != r {
                            continue;
                        }
                        let cell = flat([x, y, z]);
                        for &j in &order[start[cell] as usize..start[cell + 1] as usize] {
                            let q = points[j as usize];
                            let d2 = (p[0] - q[0]).powi(2)
                                + (p[1] - q[1]).powi(2)
                                + (p[2] - q[2]).powi(2);
                            cand.push((d2, j));
                        }
                    }
                }
            }
            // Every point not yet seen is farther than r·h from p.
            let covered = r as f32 * h;
            if cand.len() >= kk {
                let by = |a: &(f32, u32), b: &(f32, u32)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
                cand.select_nth_unstable_by(kk - 1, by);
                cand.truncate(kk);
                if cand[kk - 1].0 <= covered * covered || r > g {
                    cand.sort_unstable_by(by);
                    break;
                }
            } else if r > g {
                break;
            }
            r += 1;
        }
        for j in 0..k {
            out.push(cand[j.min(cand.len() - 1)].1);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn knn_graph_includes_self_and_nearest() {
        let pts: Vec<[f32; 3]> = (0..10).map(|i| [i as f32, 0.0, 0.0]).collect();
        let g = knn_graph(&pts, 3);
        assert_eq!(g.len(), 30);
        // Point 5: itself, then 4 and 6 in some order.
        let mut row = g[15..18].to_vec();
        row.sort();
        assert_eq!(row, vec![4, 5, 6]);
        let small = knn_graph(&pts[..2], 4);
        assert_eq!(small.len(), 8);
        assert!(small.iter().all(|&i| i < 2));
    }

    #[test]
    fn grid_knn_equals_brute_force() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        // A surface-like cloud (a sphere) plus a few outliers.
        let mut pts: Vec<[f32; 3]> = (0..700)
            .map(|_| {
                let v = [0, 1, 2].map(|_| rng.random_range(-1.0f32..1.0));
                let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-3);
                v.map(|c| 0.4 * c / n)
            })
            .collect();
        pts.push([3.0, 3.0, 3.0]);
        pts.push([-2.0, 0.0, 0.0]);
        let k = 16;
        let g = knn_graph(&pts, k);
        for (i, p) in pts.iter().enumerate() {
            let mut all: Vec<(f32, u32)> = pts
                .iter()
                .enumerate()
                .map(|(j, q)| (crate::model::geom::dist2(*p, *q), j as u32))
                .collect();
            all.sort_by(|a, b| a.partial_cmp(b).unwrap());
            let want: Vec<u32> = all[..k].iter().map(|e| e.1).collect();
            assert_eq!(&g[i * k..(i + 1) * k], &want[..], "point {i}");
        }
    }
}
