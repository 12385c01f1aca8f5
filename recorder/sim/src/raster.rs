//! A small z-buffered software rasterizer and the per-pixel sensor-noise fields.
//!
//! Hand-written: no maintained crate offers bounding-box/edge-function triangle rasterization that
//! lets the caller project vertices through its own lens model and shade fragments with its own
//! sensor model into caller-owned, reused buffers. The rasterizer works in `f32`, samples pixel
//! centres (integer pixel coordinates, OpenCV convention), applies a top-left fill rule so shared
//! edges are drawn once, and interpolates attributes perspective-correctly.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

/// A vertex after projection: pixel coordinates and inverse optical-axis depth (1/m).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ScreenVertex {
    /// Pixel column (0 = centre of the first column).
    pub x: f32,
    /// Pixel row (0 = centre of the first row).
    pub y: f32,
    /// `1 / z`, 1/m; must be positive (in front of the camera).
    pub inv_z: f32,
}

/// Which triangles to skip.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cull {
    /// Draw both sides.
    None,
    /// Skip triangles whose counter-clockwise (outside) face points away from the camera.
    Back,
}

/// Whether the triangle `v` (counter-clockwise seen from outside, camera optical frame) shows its
/// outside to the camera: in pixel coordinates (y down) such triangles have negative signed area.
pub fn is_front_facing(v: &[ScreenVertex; 3]) -> bool {
    signed_area2(v) < 0.0
}

fn signed_area2(v: &[ScreenVertex; 3]) -> f32 {
    (v[1].x - v[0].x) * (v[2].y - v[0].y) - (v[1].y - v[0].y) * (v[2].x - v[0].x)
}

/// Rasterizes one triangle into a `width x height` depth buffer of inverse depths (larger =
/// nearer; 0 = empty). For every covered pixel centre whose interpolated inverse depth exceeds the
/// buffer's, calls `frag(pixel_index, barycentrics, inv_z)` with perspective-correct barycentric
/// weights in the order of `v`, and stores the new inverse depth if `write_depth`. Triangles with a
/// vertex at or behind the camera (`inv_z <= 0`) are skipped; the caller clips or tessellates.
/// Returns the number of fragments that passed the depth test.
pub fn rasterize_triangle<F>(
    width: usize,
    height: usize,
    v: &[ScreenVertex; 3],
    cull: Cull,
    depth: &mut [f32],
    write_depth: bool,
    mut frag: F,
) -> usize
where
    F: FnMut(usize, [f32; 3], f32),
{
    debug_assert_eq!(depth.len(), width * height);
    if !(v[0].inv_z > 0.0 && v[1].inv_z > 0.0 && v[2].inv_z > 0.0) {
        return 0;
    }
    let area = signed_area2(v);
    if !area.is_finite() || area == 0.0 || (cull == Cull::Back && area > 0.0) {
        return 0;
    }
    // Order so the working triangle has positive area; `perm` maps working slots to `v` indices.
    let perm: [usize; 3] = if area > 0.0 { [0, 1, 2] } else { [0, 2, 1] };
    let a = v[perm[0]];
    let b = v[perm[1]];
    let c = v[perm[2]];
    let area = area.abs();

    let lim = 1.0e6f32;
    let min_x = (-fast_floor(-a.x.min(b.x).min(c.x).max(-lim))).max(0);
    let max_x = fast_floor(a.x.max(b.x).max(c.x).min(lim)).min(width as i32 - 1);
    let min_y = (-fast_floor(-a.y.min(b.y).min(c.y).max(-lim))).max(0);
    let max_y = fast_floor(a.y.max(b.y).max(c.y).min(lim)).min(height as i32 - 1);
    if min_x > max_x || min_y > max_y {
        return 0;
    }
    let (x0, x1, y0, y1) = (
        min_x as usize,
        max_x as usize,
        min_y as usize,
        max_y as usize,
    );

    // Edge functions E_pq(p) = (q.x - p.x) * (y - p.y) - (q.y - p.y) * (x - p.x); each is positive
    // inside. The weight of a vertex is the edge function of the opposite edge.
    struct Edge {
        dx: f32,
        dy: f32,
        ox: f32,
        oy: f32,
        top_left: bool,
    }
    let edge = |p: ScreenVertex, q: ScreenVertex| {
        let dx = q.x - p.x;
        let dy = q.y - p.y;
        Edge {
            dx,
            dy,
            ox: p.x,
            oy: p.y,
            top_left: dy > 0.0 || (dy == 0.0 && dx < 0.0),
        }
    };
    let e_bc = edge(b, c); // weight of a
    let e_ca = edge(c, a); // weight of b
    let e_ab = edge(a, b); // weight of c
    let inv_area = 1.0 / area;
    let iz = [a.inv_z, b.inv_z, c.inv_z];
    let inside = |w: f32, e: &Edge| w > 0.0 || (w == 0.0 && e.top_left);

    let mut passed = 0;
    for y in y0..=y1 {
        let fy = y as f32;
        let fx = x0 as f32;
        let at = |e: &Edge| e.dx * (fy - e.oy) - e.dy * (fx - e.ox);
        let mut w0 = at(&e_bc);
        let mut w1 = at(&e_ca);
        let mut w2 = at(&e_ab);
        let row = y * width;
        let mut entered = false;
        for x in x0..=x1 {
            if inside(w0, &e_bc) && inside(w1, &e_ca) && inside(w2, &e_ab) {
                entered = true;
                let l0 = w0 * inv_area;
                let l1 = w1 * inv_area;
                let l2 = 1.0 - l0 - l1;
                let inv_z = l0 * iz[0] + l1 * iz[1] + l2 * iz[2];
                let idx = row + x;
                if inv_z > depth[idx] {
                    if write_depth {
                        depth[idx] = inv_z;
                    }
                    let s = 1.0 / inv_z;
                    let pc = [l0 * iz[0] * s, l1 * iz[1] * s, l2 * iz[2] * s];
                    let mut out = [0.0f32; 3];
                    out[perm[0]] = pc[0];
                    out[perm[1]] = pc[1];
                    out[perm[2]] = pc[2];
                    frag(idx, out, inv_z);
                    passed += 1;
                }
            } else if entered {
                break; // triangles are convex: the row's span has ended
            }
            w0 -= e_bc.dy;
            w1 -= e_ca.dy;
            w2 -= e_ab.dy;
        }
    }
    passed
}

/// Precomputed Gaussian noise shared by all cameras: a long `i8` field for colour (in digital
/// numbers) and a standard-normal `f32` field for depth. Each frame reads the fields from a
/// pseudo-random offset, so noise is i.i.d. within a frame, differs between frames and costs one
/// saturating add per channel (vectorised) instead of a Gaussian draw.
#[derive(Debug, Clone)]
pub struct NoiseField {
    color: Vec<i8>,
    normal: Vec<f32>,
}

/// Length of the colour noise field (4 MiB: longer than any image, so no pattern repeats within a
/// frame and none within an LZ4 window).
const COLOR_NOISE_LEN: usize = 1 << 22;
/// Length of the standard-normal depth noise field.
const NORMAL_NOISE_LEN: usize = 1 << 20;

impl NoiseField {
    /// Builds the fields from `seed`; colour noise has standard deviation `color_sigma_dn`.
    pub fn new(seed: u64, color_sigma_dn: f32) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x6e6f_6973_655f_6669);
        let color = (0..COLOR_NOISE_LEN)
            .map(|_| {
                let n: f32 = StandardNormal.sample(&mut rng);
                // Rounded half up without a libm call (the baseline target has no rounding
                // instruction).
                fast_floor(n * color_sigma_dn + 0.5).clamp(-127, 127) as i8
            })
            .collect();
        let normal = (0..NORMAL_NOISE_LEN)
            .map(|_| StandardNormal.sample(&mut rng))
            .collect();
        NoiseField { color, normal }
    }

    /// Writes `clean` plus colour noise (read from field offset `offset`, wrapping; saturating)
    /// into `out`, which must have the same length.
    pub fn add_color_noise(&self, clean: &[u8], out: &mut [u8], offset: u64) {
        #[cfg(target_arch = "x86_64")]
        if crate::simd::avx2() {
            // SAFETY: `simd::avx2` found AVX2, the one feature `add_color_noise_avx2` is
            // compiled for, on this processor.
            #[allow(unsafe_code)]
            unsafe {
                self.add_color_noise_avx2(clean, out, offset)
            };
            return;
        }
        self.add_color_noise_impl(clean, out, offset);
    }

    /// [`NoiseField::add_color_noise`] compiled for AVX2 (32 bytes at a time; the same bytes).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn add_color_noise_avx2(&self, clean: &[u8], out: &mut [u8], offset: u64) {
        self.add_color_noise_impl(clean, out, offset);
    }

    #[inline(always)]
    fn add_color_noise_impl(&self, clean: &[u8], out: &mut [u8], offset: u64) {
        debug_assert_eq!(clean.len(), out.len());
        let field = &self.color[..];
        let mut pos = (offset % field.len() as u64) as usize;
        let mut done = 0;
        while done < out.len() {
            let n = (field.len() - pos).min(out.len() - done);
            for ((o, &c), &e) in out[done..done + n]
                .iter_mut()
                .zip(&clean[done..done + n])
                .zip(&field[pos..pos + n])
            {
                *o = (i16::from(c) + i16::from(e)).clamp(0, 255) as u8;
            }
            done += n;
            pos = 0;
        }
    }

    /// Standard-normal samples `start..start + len` of the depth field (wrapping), as one or two
    /// slices.
    pub fn normals(&self, start: usize, len: usize) -> (&[f32], &[f32]) {
        let s = start & (NORMAL_NOISE_LEN - 1);
        let first = len.min(NORMAL_NOISE_LEN - s);
        (
            &self.normal[s..s + first],
            &self.normal[..(len - first).min(NORMAL_NOISE_LEN)],
        )
    }

    /// Standard-normal sample number `i` of the depth field (wrapping).
    #[inline]
    pub fn normal(&self, i: usize) -> f32 {
        self.normal[i & (NORMAL_NOISE_LEN - 1)]
    }
}

/// `floor(x)` as an integer for |x| < 2^31, without a libm call (the baseline x86-64 target has
/// no rounding instruction). Out-of-range values saturate (wrapping at `i32::MIN`), NaN gives 0.
#[inline]
pub fn fast_floor(x: f32) -> i32 {
    let t = x as i32;
    t.wrapping_sub(i32::from(x < t as f32))
}

/// SplitMix64's output function: a well-mixed 64-bit hash of `x`.
pub use flexrec_base::rng::mix64;

/// A tiling RGB texture with a box-filtered mip chain, sampled nearest-texel at the level that
/// matches the pixel footprint (so distant surfaces do not alias). Texels are stored encoded
/// (gamma 1/2.2, 8 bit) so shading them needs only a gain per channel.
#[derive(Debug, Clone)]
pub struct Texture {
    /// Mip levels: width, height, and the encoded RGB texels (the fourth byte unused) in 4 x 4
    /// tiles of one cache line each, row-major tiles of row-major texels (see [`tiled`]), so a
    /// row of pixels that crosses the texture in any direction reads few lines.
    levels: Vec<(usize, usize, Vec<[u8; 4]>)>,
}

/// Index of texel `(x, y)` of a `w`-wide level in [`Texture`]'s tiled layout (`w` a power of two,
/// at least 4).
#[inline(always)]
fn tiled(x: usize, y: usize, w: usize) -> usize {
    (((y >> 2) * (w >> 2) + (x >> 2)) << 4) | ((y & 3) << 2) | (x & 3)
}

impl Texture {
    /// A texture of `width x height` filled by `f(x, y)` with linear RGB in 0..=1. Both sizes must
    /// be powers of two (the renderer's textures are fixed at 512 or 1024).
    pub fn from_fn(
        width: usize,
        height: usize,
        mut f: impl FnMut(usize, usize) -> [f32; 3],
    ) -> Self {
        assert!(
            width.is_power_of_two() && height.is_power_of_two() && width >= 4 && height >= 4,
            "texture size {width}x{height} is not a power of two of at least 4"
        );
        let mut base = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                base.push(
                    f(x, y).map(|c| (c.clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8),
                );
            }
        }
        let mut rows = vec![(width, height, base)];
        while rows.len() < 8 {
            let (w, h, prev) = rows.last().expect("at least one level");
            let (w, h) = (*w, *h);
            if w < 8 || h < 8 {
                break;
            }
            let (nw, nh) = (w / 2, h / 2);
            let mut next = Vec::with_capacity(nw * nh);
            for y in 0..nh {
                for x in 0..nw {
                    let t = [
                        prev[2 * y * w + 2 * x],
                        prev[2 * y * w + 2 * x + 1],
                        prev[(2 * y + 1) * w + 2 * x],
                        prev[(2 * y + 1) * w + 2 * x + 1],
                    ];
                    next.push(
                        [0, 1, 2].map(|k| {
                            ((t.iter().map(|p| u32::from(p[k])).sum::<u32>() + 2) / 4) as u8
                        }),
                    );
                }
            }
            rows.push((nw, nh, next));
        }
        let levels = rows
            .into_iter()
            .map(|(w, h, texels)| {
                let mut t = vec![[0u8; 4]; w * h];
                for (i, c) in texels.iter().enumerate() {
                    t[tiled(i % w, i / w, w)] = [c[0], c[1], c[2], 0];
                }
                (w, h, t)
            })
            .collect();
        Texture { levels }
    }

    /// Width and height of level 0.
    pub fn size(&self) -> (usize, usize) {
        (self.levels[0].0, self.levels[0].1)
    }

    /// Number of mip levels.
    pub fn level_count(&self) -> usize {
        self.levels.len()
    }

    /// The texel at integer coordinates `(x, y)` of mip `level`, wrapping: what
    /// [`Texture::sample`] reads once it has chosen the level and floored the coordinates.
    #[inline(always)]
    pub fn texel(&self, level: usize, x: i32, y: i32) -> [u8; 3] {
        let (w, h, texels) = &self.levels[level];
        let t = texels[tiled((x as usize) & (w - 1), (y as usize) & (h - 1), *w)];
        [t[0], t[1], t[2]]
    }

    /// Nearest-texel sample at level-0 texel coordinates `(u, v)`, wrapping, from the mip level
    /// whose texels are about `footprint` level-0 texels wide. Returns the encoded texel.
    #[inline]
    pub fn sample(&self, u: f32, v: f32, footprint: f32) -> [u8; 3] {
        let mut level = 0usize;
        let mut f = footprint;
        while f >= 2.0 && level + 1 < self.levels.len() {
            f *= 0.5;
            level += 1;
        }
        let (w, h, texels) = &self.levels[level];
        // 2^-level, exact, without a division per sample.
        const SCALE: [f32; 8] = [
            1.0,
            0.5,
            0.25,
            0.125,
            0.0625,
            0.031_25,
            0.015_625,
            0.007_812_5,
        ];
        let scale = SCALE[level];
        // Power-of-two sizes wrap with a mask; `fast_floor` avoids a libm call.
        let x = (fast_floor(u * scale) as usize) & (w - 1);
        let y = (fast_floor(v * scale) as usize) & (h - 1);
        let t = texels[tiled(x, y, *w)];
        [t[0], t[1], t[2]]
    }
}

/// Smooth value noise in [0, 1] on a lattice of spacing `period` (in texels) that repeats every
/// `wrap_cells` lattice cells (so a texture of `period * wrap_cells` texels tiles seamlessly);
/// `seed` selects the lattice values.
pub fn value_noise(x: f32, y: f32, period: f32, wrap_cells: i64, seed: u64) -> f32 {
    let gx = x / period;
    let gy = y / period;
    let ix = gx.floor();
    let iy = gy.floor();
    let tx = gx - ix;
    let ty = gy - iy;
    let sx = tx * tx * (3.0 - 2.0 * tx);
    let sy = ty * ty * (3.0 - 2.0 * ty);
    let lattice = |i: f32, j: f32| {
        let i = (i as i64).rem_euclid(wrap_cells) as u64;
        let j = (j as i64).rem_euclid(wrap_cells) as u64;
        let h = mix64(seed ^ (i << 32) ^ j);
        (h >> 40) as f32 / (1u64 << 24) as f32
    };
    let a = lattice(ix, iy);
    let b = lattice(ix + 1.0, iy);
    let c = lattice(ix, iy + 1.0);
    let d = lattice(ix + 1.0, iy + 1.0);
    let top = a + (b - a) * sx;
    let bot = c + (d - c) * sx;
    top + (bot - top) * sy
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_avx2_colour_noise_adds_the_same_bytes_as_the_baseline() {
        if !crate::simd::present_or_skip(
            crate::simd::avx2,
            "AVX2",
            "the_avx2_colour_noise_adds_the_same_bytes_as_the_baseline",
        ) {
            return;
        }
        let field = NoiseField::new(3, 2.5);
        // Saturation at both ends, a length that is no multiple of 32 and offsets that wrap.
        let clean: Vec<u8> = (0..100_003u32)
            .map(|i| [0, 1, 128, 254, 255][i as usize % 5] ^ (i % 7) as u8)
            .collect();
        for offset in [0u64, 1, 12_345, COLOR_NOISE_LEN as u64 - 5, u64::MAX / 3] {
            let mut dispatched = vec![0u8; clean.len()];
            field.add_color_noise(&clean, &mut dispatched, offset);
            let mut baseline = vec![0u8; clean.len()];
            crate::simd::baseline(|| field.add_color_noise(&clean, &mut baseline, offset));
            assert!(dispatched == baseline, "offset {offset}");
            assert!(dispatched != clean, "offset {offset}: no noise added");
        }
    }

    fn v(x: f32, y: f32, z: f32) -> ScreenVertex {
        ScreenVertex {
            x,
            y,
            inv_z: 1.0 / z,
        }
    }

    #[test]
    fn two_triangles_sharing_an_edge_cover_each_pixel_once() {
        let (w, h) = (32, 24);
        let mut depth = vec![0.0f32; w * h];
        let mut count = vec![0u8; w * h];
        // A square split along its diagonal, both halves front-facing (negative area).
        let q = [
            v(2.3, 3.1, 1.0),
            v(20.7, 3.1, 1.0),
            v(20.7, 19.6, 1.0),
            v(2.3, 19.6, 1.0),
        ];
        for tri in [[q[0], q[2], q[1]], [q[0], q[3], q[2]]] {
            assert!(is_front_facing(&tri));
            rasterize_triangle(w, h, &tri, Cull::Back, &mut depth, false, |i, _, _| {
                count[i] += 1
            });
        }
        let covered: usize = count.iter().filter(|&&c| c > 0).count();
        assert!(count.iter().all(|&c| c <= 1), "a pixel was drawn twice");
        // Pixel centres with x in 3..=20 and y in 4..=19: 18 x 16.
        assert_eq!(covered, 18 * 16);
    }

    #[test]
    fn back_faces_are_culled_and_depth_test_keeps_nearest() {
        let (w, h) = (16, 16);
        let mut depth = vec![0.0f32; w * h];
        let back = [v(1.0, 1.0, 1.0), v(14.0, 1.0, 1.0), v(1.0, 14.0, 1.0)];
        assert!(!is_front_facing(&back));
        assert_eq!(
            rasterize_triangle(w, h, &back, Cull::Back, &mut depth, true, |_, _, _| {}),
            0
        );
        let near = [v(1.0, 1.0, 1.0), v(1.0, 14.0, 1.0), v(14.0, 1.0, 1.0)];
        let far = [v(1.0, 1.0, 2.0), v(1.0, 14.0, 2.0), v(14.0, 1.0, 2.0)];
        let n = rasterize_triangle(w, h, &near, Cull::Back, &mut depth, true, |_, _, _| {});
        assert!(n > 50);
        assert_eq!(
            rasterize_triangle(w, h, &far, Cull::Back, &mut depth, true, |_, _, _| {}),
            0
        );
        assert!((depth[3 * w + 3] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn barycentrics_are_perspective_correct() {
        // A triangle whose vertices are at different depths: interpolating 1/z linearly and the
        // barycentrics with 1/z must reproduce the 3D point's depth.
        let (w, h) = (64, 64);
        let mut depth = vec![0.0f32; w * h];
        let z = [1.0f32, 2.0, 4.0];
        let tri = [v(5.0, 5.0, z[0]), v(5.0, 60.0, z[1]), v(60.0, 5.0, z[2])];
        let mut max_err = 0.0f32;
        rasterize_triangle(w, h, &tri, Cull::None, &mut depth, true, |_, b, inv_z| {
            let zi = b[0] * z[0] + b[1] * z[1] + b[2] * z[2];
            max_err = max_err.max((zi - 1.0 / inv_z).abs());
            assert!((b[0] + b[1] + b[2] - 1.0).abs() < 1e-5);
        });
        assert!(max_err < 1e-4, "max depth error {max_err}");
    }

    #[test]
    fn colour_noise_has_the_requested_sigma() {
        let field = NoiseField::new(7, 2.0);
        let clean = vec![128u8; 200_000];
        let mut buf = vec![0u8; clean.len()];
        field.add_color_noise(&clean, &mut buf, (1 << 22) - 1000);
        let mean = buf.iter().map(|&b| f64::from(b)).sum::<f64>() / buf.len() as f64;
        let var = buf
            .iter()
            .map(|&b| (f64::from(b) - mean).powi(2))
            .sum::<f64>()
            / buf.len() as f64;
        assert!((mean - 128.0).abs() < 0.05, "mean {mean}");
        // Rounding to integers adds 1/12 to the variance.
        assert!(
            (var.sqrt() - (4.0f64 + 1.0 / 12.0).sqrt()).abs() < 0.05,
            "sigma {}",
            var.sqrt()
        );
    }
}
