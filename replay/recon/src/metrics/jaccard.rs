//! The volumetric Jaccard index of two closed meshes by exact column integration on one shared
//! grid.
//!
//! Hand-written: no crate integrates two meshes on one grid. Voxelisers (and mesh booleans) give
//! one mesh's occupancy at a time, so two separate voxelisations would each carry their own
//! discretisation error into `V(A ∩ B)` and `V(A ∪ B)`; exact booleans (manifold) need
//! watertight, self-intersection-free inputs and are an order of magnitude slower than needed to
//! score a 30 fps stream. Here both meshes are cut by the same vertical lines, and along each
//! line the inside intervals are exact (the crossing heights of the triangles), so the only
//! error left is the midpoint rule across columns, shared by both meshes: identical meshes give
//! exactly 1, disjoint ones exactly 0.

use crate::error::{ReconError, Result};
use crate::mesh::{Aabb, Mesh};

/// Volumes of two meshes, of their intersection and of their union, integrated on one grid of
/// vertical columns. Cubic metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VolumeOverlap {
    /// `V(A)` on the grid.
    pub volume_a: f64,
    /// `V(B)` on the grid.
    pub volume_b: f64,
    /// `V(A ∩ B)`.
    pub intersection: f64,
    /// `V(A ∪ B)`.
    pub union: f64,
    /// Grid columns along x and y.
    pub columns: [usize; 2],
    /// Columns where a mesh's winding number did not come back to zero at the top (a hole in the
    /// surface or a dangling sheet); zero for closed meshes.
    pub open_columns: usize,
}

impl VolumeOverlap {
    /// The Jaccard index `V(A ∩ B) / V(A ∪ B)`, in `[0, 1]`.
    pub fn jaccard(&self) -> f64 {
        if self.union > 0.0 {
            self.intersection / self.union
        } else {
            0.0
        }
    }
}

/// The volumetric Jaccard index `J(A, B) = V(A ∩ B) / V(A ∪ B)` (the paper's eq. `jindex`),
/// dimensionless, in `[0, 1]`; see [`volume_overlap`] for the method and `resolution`.
pub fn jaccard_index(a: &Mesh, b: &Mesh, resolution: usize) -> Result<f64> {
    Ok(volume_overlap(a, b, resolution)?.jaccard())
}

/// The paper's deformation level `d_J = 1 - J(template, ground truth)`, both meshes in the world
/// frame (the template at its rest pose); dimensionless.
pub fn deformation_level(template: &Mesh, ground_truth: &Mesh, resolution: usize) -> Result<f64> {
    Ok(1.0 - jaccard_index(template, ground_truth, resolution)?)
}

/// Integrates `V(A)`, `V(B)`, `V(A ∩ B)` and `V(A ∪ B)` on one grid of vertical columns.
///
/// The grid covers the union of the two bounding boxes in x–y with square cells, `resolution`
/// of them along the box's longer horizontal side. Along the vertical line through each cell
/// centre, every triangle whose x–y projection covers the centre contributes a crossing: its
/// height there and the sign of its normal's z (entering the solid going up if the normal
/// points down). The crossings of each mesh, sorted by height, give its winding number along the
/// line; the solid is where it is positive, so overlapping shells and slightly non-manifold
/// meshes still integrate sensibly. Intersection and union lengths follow from the two winding
/// numbers; volumes are the lengths summed times the cell area.
///
/// Coverage uses a top-left fill rule with edge functions evaluated in a canonical vertex
/// order, so a centre on an edge or vertex shared by triangles is counted once, exactly.
///
/// Fails when `resolution` is zero or above 16384, or when both meshes enclose no volume.
pub fn volume_overlap(a: &Mesh, b: &Mesh, resolution: usize) -> Result<VolumeOverlap> {
    if !(1..=16_384).contains(&resolution) {
        return Err(ReconError::InvalidOption {
            name: "jaccard_resolution",
            value: resolution.to_string(),
            reason: "expected 1 ..= 16384 columns along the longer side".into(),
        });
    }
    let grid = Grid::new(&a.bounding_box().union(&b.bounding_box()), resolution);
    let mut crossings = Vec::with_capacity(4 * (a.triangles().len() + b.triangles().len()));
    grid.rasterise(a, 0, &mut crossings);
    grid.rasterise(b, 1, &mut crossings);
    let columns = grid.nx * grid.ny;
    let mut by_column = bucket_by_column(&crossings, columns);

    let (mut len_a, mut len_b, mut len_i, mut len_u) = (0.0, 0.0, 0.0, 0.0);
    let mut open_columns = 0;
    for c in 0..columns {
        let (start, end) = (by_column.offsets[c], by_column.offsets[c + 1]);
        if start == end {
            continue;
        }
        let column = &mut by_column.sorted[start..end];
        sort_by_height(column);
        let mut w = [0i32; 2];
        let mut prev = column[0].z;
        for x in column.iter() {
            let len = x.z - prev;
            let (ia, ib) = (w[0] > 0, w[1] > 0);
            if ia {
                len_a += len;
            }
            if ib {
                len_b += len;
            }
            if ia && ib {
                len_i += len;
            }
            if ia || ib {
                len_u += len;
            }
            w[x.mesh as usize] += i32::from(x.delta);
            prev = x.z;
        }
        if w != [0, 0] {
            open_columns += 1;
        }
    }
    let area = grid.cell * grid.cell;
    let overlap = VolumeOverlap {
        volume_a: len_a * area,
        volume_b: len_b * area,
        intersection: len_i * area,
        union: len_u * area,
        columns: [grid.nx, grid.ny],
        open_columns,
    };
    if open_columns > 0 {
        tracing::debug!(
            open_columns,
            a = a.name(),
            b = b.name(),
            "winding numbers not closed in some columns: open or non-manifold mesh"
        );
    }
    if overlap.union <= 0.0 {
        return Err(ReconError::Mesh {
            what: format!("{} and {}", a.name(), b.name()),
            reason: "enclose no volume (open, flat or inside-out meshes)".into(),
        });
    }
    Ok(overlap)
}

/// One triangle crossing a column.
#[derive(Debug, Clone, Copy)]
struct Crossing {
    column: u32,
    z: f64,
    /// +1 entering the solid going up (normal pointing down), -1 leaving.
    delta: i8,
    /// 0 for `a`, 1 for `b`.
    mesh: u8,
}

struct Grid {
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
}

/// The edge function of the directed edge `p0 → p1`: twice the signed area of `(p0, p1, p)`,
/// set up from the lexicographically smaller end so that the edge seen from its two triangles
/// gives exactly opposite values, bit for bit.
#[derive(Debug, Clone, Copy)]
struct Edge {
    u: [f64; 2],
    d: [f64; 2],
    sign: f64,
    owned: bool,
}

impl Edge {
    #[inline]
    fn new(p0: [f64; 2], p1: [f64; 2]) -> Edge {
        let (u, v, sign) = if (p0[0], p0[1]) <= (p1[0], p1[1]) {
            (p0, p1, 1.0)
        } else {
            (p1, p0, -1.0)
        };
        Edge {
            u,
            d: [v[0] - u[0], v[1] - u[1]],
            sign,
            owned: owns_edge(p0, p1),
        }
    }

    #[inline]
    fn eval(&self, p: [f64; 2]) -> f64 {
        self.sign * (self.d[0] * (p[1] - self.u[1]) - self.d[1] * (p[0] - self.u[0]))
    }

    #[inline]
    fn covers(&self, e: f64) -> bool {
        e > 0.0 || (e == 0.0 && self.owned)
    }
}

/// Whether points exactly on the directed edge `p0 → p1` of a counter-clockwise triangle belong
/// to it; exactly one of an edge and its reverse is owned.
#[inline]
fn owns_edge(p0: [f64; 2], p1: [f64; 2]) -> bool {
    let (dx, dy) = (p1[0] - p0[0], p1[1] - p0[1]);
    dy < 0.0 || (dy == 0.0 && dx > 0.0)
}

impl Grid {
    fn new(bb: &Aabb, resolution: usize) -> Grid {
        let ext = bb.extent();
        let longer = ext.x.max(ext.y);
        // A degenerate footprint (a vertical sheet) still gets a valid grid.
        let cell = if longer > 0.0 {
            longer / resolution as f64
        } else {
            1.0
        };
        // Tolerant ceil: an extent that is a whole number of cells up to rounding gets exactly
        // that many, so boxes aligned with the grid stay aligned.
        let count = |e: f64| (((e / cell) - 1e-9).ceil() as usize).clamp(1, resolution);
        let (nx, ny) = (count(ext.x), count(ext.y));
        let c = bb.center();
        Grid {
            x0: c.x - 0.5 * nx as f64 * cell,
            y0: c.y - 0.5 * ny as f64 * cell,
            cell,
            nx,
            ny,
        }
    }

    /// Column-centre coordinate `i` along an axis starting at `origin`.
    #[inline]
    fn centre(origin: f64, cell: f64, i: usize) -> f64 {
        origin + (i as f64 + 0.5) * cell
    }

    /// The range of column indices whose centres lie in `[lo, hi]` along an axis.
    fn span(origin: f64, cell: f64, n: usize, lo: f64, hi: f64) -> Option<(usize, usize)> {
        let first = ((lo - origin) / cell - 0.5).ceil().max(0.0);
        let last = ((hi - origin) / cell - 0.5).floor().min(n as f64 - 1.0);
        (first <= last).then_some((first as usize, last as usize))
    }

    fn rasterise(&self, mesh: &Mesh, tag: u8, out: &mut Vec<Crossing>) {
        for t in 0..mesh.triangles().len() {
            let [a, b, c] = mesh.triangle_points(t);
            let area2 = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
            if area2 == 0.0 {
                continue; // Vertical or degenerate: its neighbours close the column.
            }
            // Counter-clockwise in x–y for the coverage test; the normal's z sign gives delta.
            let (delta, [p, q, r]) = if area2 > 0.0 {
                (-1i8, [a, b, c])
            } else {
                (1i8, [a, c, b])
            };
            let (p2, q2, r2) = ([p.x, p.y], [q.x, q.y], [r.x, r.y]);
            // Opposite p, q, r: their values are the barycentric weights of p, q, r.
            let (ep, eq, er) = (Edge::new(q2, r2), Edge::new(r2, p2), Edge::new(p2, q2));
            let (lo_x, hi_x) = (p.x.min(q.x).min(r.x), p.x.max(q.x).max(r.x));
            let (lo_y, hi_y) = (p.y.min(q.y).min(r.y), p.y.max(q.y).max(r.y));
            let Some((i0, i1)) = Self::span(self.x0, self.cell, self.nx, lo_x, hi_x) else {
                continue;
            };
            let Some((j0, j1)) = Self::span(self.y0, self.cell, self.ny, lo_y, hi_y) else {
                continue;
            };
            for j in j0..=j1 {
                let y = Self::centre(self.y0, self.cell, j);
                for i in i0..=i1 {
                    let s = [Self::centre(self.x0, self.cell, i), y];
                    let wp = ep.eval(s);
                    if !ep.covers(wp) {
                        continue;
                    }
                    let wq = eq.eval(s);
                    if !eq.covers(wq) {
                        continue;
                    }
                    let wr = er.eval(s);
                    if er.covers(wr) {
                        let sum = wp + wq + wr;
                        let z = (wp * p.z + wq * q.z + wr * r.z) / sum;
                        out.push(Crossing {
                            column: (j * self.nx + i) as u32,
                            z,
                            delta,
                            mesh: tag,
                        });
                    }
                }
            }
        }
    }
}

/// Sorts a column's crossings by height: insertion sort, as columns hold a handful.
#[inline]
fn sort_by_height(column: &mut [Crossing]) {
    if column.len() > 16 {
        column.sort_unstable_by(|x, y| x.z.total_cmp(&y.z));
        return;
    }
    for i in 1..column.len() {
        let x = column[i];
        let mut j = i;
        while j > 0 && column[j - 1].z > x.z {
            column[j] = column[j - 1];
            j -= 1;
        }
        column[j] = x;
    }
}

struct Buckets {
    /// `offsets[c] .. offsets[c + 1]` index `sorted` for column `c`.
    offsets: Vec<usize>,
    sorted: Vec<Crossing>,
}

/// Counting sort of the crossings by column.
fn bucket_by_column(crossings: &[Crossing], columns: usize) -> Buckets {
    let mut offsets = vec![0usize; columns + 1];
    for x in crossings {
        offsets[x.column as usize + 1] += 1;
    }
    for c in 0..columns {
        offsets[c + 1] += offsets[c];
    }
    let mut next = offsets.clone();
    let mut sorted = vec![
        Crossing {
            column: 0,
            z: 0.0,
            delta: 0,
            mesh: 0,
        };
        crossings.len()
    ];
    for x in crossings {
        let slot = &mut next[x.column as usize];
        sorted[*slot] = *x;
        *slot += 1;
    }
    Buckets { offsets, sorted }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shared_edges_are_counted_once() {
        // A square footprint on a grid whose centres lie exactly on the faces' diagonals: the
        // fill rule must count every column once per face, so the volume is exact.
        let a = Mesh::cuboid([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], "cube").unwrap();
        for res in [1, 2, 3, 4, 7, 8, 64] {
            let o = volume_overlap(&a, &a, res).unwrap();
            assert_eq!(o.open_columns, 0, "resolution {res}");
            assert!((o.volume_a - 1.0).abs() < 1e-12, "resolution {res}: {o:?}");
            assert_eq!(o.jaccard(), 1.0, "resolution {res}");
        }
    }

    #[test]
    fn inside_out_and_flat_meshes() {
        let a = Mesh::cuboid([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], "cube").unwrap();
        let (v, t) = a.clone().into_parts();
        let flipped =
            Mesh::new(v, t.iter().map(|&[i, j, k]| [i, k, j]).collect(), "flipped").unwrap();
        let o = volume_overlap(&a, &flipped, 16).unwrap();
        assert_eq!(o.volume_b, 0.0, "{o:?}");
        assert_eq!(o.jaccard(), 0.0);
        let e = volume_overlap(&flipped, &flipped, 16)
            .unwrap_err()
            .to_string();
        assert!(e.contains("flipped") && e.contains("no volume"), "{e}");
        assert!(volume_overlap(&a, &a, 0).is_err());
    }
}
