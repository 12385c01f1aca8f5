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
/// row-major `points.len() × k`. A cloud smaller than `k` repeats its nearest neighbours.
pub(crate) fn knn_graph(points: &[[f32; 3]], k: usize) -> Vec<u32> {
    let index = PointIndex::new(points);
    let mut out = Vec::with_capacity(points.len() * k);
    let mut row = Vec::with_capacity(k);
    for p in points {
        index.nearest_n(p, k, &mut row);
        for j in 0..k {
            out.push(row[j.min(row.len() - 1)]);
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
}
