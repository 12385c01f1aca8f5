//! Scene composition for the simulated cameras: the static lab (room, table, sync screen) is
//! ray-cast exactly through each lens model once per static camera pose and cached; every frame
//! copies the cache, rasterizes the deformed object (textured in template coordinates so the
//! pattern moves with the surface), fills the sync screen with the exposure-weighted blend of the
//! timecodes it showed, blends the transparent stick and adds sensor noise. Depth frames get
//! range-dependent noise and lose pixels at grazing incidence, at depth edges and outside the
//! range; the acrylic stick returns nothing.
//!
//! Clocks: exposure windows are LTC nanoseconds (`ltc_time_ns`).

use std::time::Instant;

use nalgebra::{Isometry3, Matrix3, Point3, Vector3};

use crate::camera::{Camera, DepthSensor, Intrinsics, default_rig};
use crate::clock::{FrameTiming, StreamKind};
use crate::error::SimError;
use crate::mesh::TriMesh;
use crate::raster::{
    Cull, NoiseField, ScreenVertex, Texture, fast_floor, mix64, rasterize_triangle, value_noise,
};
use crate::scene::{CameraId, SceneLayout, ScreenPlacement, TablePlane};
use crate::screen::{DisplayedTimecode, ScreenTexture, ShownValue, SyncScreenTiming};
use crate::world::{StickState, World, WorldState};

/// Pixel label: nothing hit.
pub const LABEL_NONE: u8 = 0;
/// Pixel label: lab floor.
pub const LABEL_FLOOR: u8 = 1;
/// Pixel label: lab wall.
pub const LABEL_WALL: u8 = 2;
/// Pixel label: lab ceiling.
pub const LABEL_CEILING: u8 = 3;
/// Pixel label: table top.
pub const LABEL_TABLE: u8 = 4;
/// Pixel label: the sync screen's display area.
pub const LABEL_SCREEN_DISPLAY: u8 = 5;
/// Pixel label: the sync screen's bezel or back.
pub const LABEL_SCREEN_FRAME: u8 = 6;
/// Pixel label: the deformable object.
pub const LABEL_OBJECT: u8 = 7;
/// Transient flag of table pixels already darkened by the object's shadow this frame.
const LABEL_SHADOWED: u8 = 0x40;
/// Flag or-ed into a depth view's label where the surface is seen at grazing incidence.
pub const LABEL_GRAZING: u8 = 0x80;

/// Width of the black bezel around the screen's display area, metres.
pub const SCREEN_BEZEL_M: f64 = 0.012;
/// Sub-samples per axis used to anti-alias the screen's digits (so 4 x 4 per pixel).
const SCREEN_SUBSAMPLES: usize = 4;
/// Width of the screen texture, texels.
const SCREEN_TEXTURE_WIDTH: usize = flexrec_schemas::sync_screen::TEXTURE_WIDTH;
/// Output DN of the screen's dark background.
pub const SCREEN_DARK_DN: f32 = 12.0;
/// Output DN of the screen's lit digits.
pub const SCREEN_BRIGHT_DN: f32 = 238.0;
/// Nearest depth at which geometry is rasterized, metres.
const NEAR_M: f64 = 0.01;
/// Half extent of the lab room around the origin, metres.
const ROOM_HALF_M: f32 = 2.6;
/// Ceiling height above the floor, metres.
const ROOM_HEIGHT_M: f32 = 2.9;
/// Rings along the stick mesh (so the part behind a D405's near plane is dropped in short pieces).
const STICK_RINGS: usize = 12;
/// Sides of the stick mesh.
const STICK_SIDES: usize = 20;

/// The stages of rendering one frame, timed when profiling is on
/// ([`LabRenderer::set_profiling`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RenderPhase {
    /// The world at mid-exposure (the deformed object mesh), by [`LabRenderer::capture`].
    World,
    /// Per-frame geometry: vertex normals, the flattened shadow, the stick mesh, the screen blend.
    Geometry,
    /// The static lab: restoring the cached background, or ray-casting it where the pose changed.
    Background,
    /// The object's shadow on the table.
    Shadow,
    /// Rasterizing and shading the object.
    Object,
    /// The sync screen's timecode blend.
    Screen,
    /// The transparent stick.
    Stick,
    /// Colour sensor noise.
    ColorNoise,
    /// The depth image: invalidation, flying pixels, range noise, millimetres.
    Depth,
    /// The on-board JPEG of the colour image ([`LabRenderer::capture_jpeg`]).
    Jpeg,
}

impl RenderPhase {
    /// Every phase, in render order.
    pub const ALL: [RenderPhase; 10] = [
        RenderPhase::World,
        RenderPhase::Geometry,
        RenderPhase::Background,
        RenderPhase::Shadow,
        RenderPhase::Object,
        RenderPhase::Screen,
        RenderPhase::Stick,
        RenderPhase::ColorNoise,
        RenderPhase::Depth,
        RenderPhase::Jpeg,
    ];

    /// Short name for tables.
    pub fn name(self) -> &'static str {
        match self {
            RenderPhase::World => "world",
            RenderPhase::Geometry => "geometry",
            RenderPhase::Background => "background",
            RenderPhase::Shadow => "shadow",
            RenderPhase::Object => "object",
            RenderPhase::Screen => "screen",
            RenderPhase::Stick => "stick",
            RenderPhase::ColorNoise => "noise",
            RenderPhase::Depth => "depth",
            RenderPhase::Jpeg => "jpeg",
        }
    }
}

/// Wall time spent per [`RenderPhase`] since profiling was switched on or last taken, ns.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PhaseTimes {
    /// Indexed like [`RenderPhase::ALL`].
    pub wall_ns: [u64; 10],
}

impl PhaseTimes {
    /// The time of one phase, ns.
    pub fn get(&self, phase: RenderPhase) -> u64 {
        self.wall_ns[phase as usize]
    }
    /// Adds `other` to these times.
    pub fn add(&mut self, other: &PhaseTimes) {
        for (a, b) in self.wall_ns.iter_mut().zip(other.wall_ns) {
            *a += b;
        }
    }
    /// Sum over the phases, ns.
    pub fn total_ns(&self) -> u64 {
        self.wall_ns.iter().sum()
    }
}

/// The running phase clock of a profiling renderer.
#[derive(Debug, Clone, Copy)]
struct Profiler {
    times: PhaseTimes,
    last: Instant,
}

/// Restarts the phase clock (the time before it is not attributed).
#[inline]
fn prof_start(p: &mut Option<Profiler>) {
    if let Some(p) = p {
        p.last = Instant::now();
    }
}

/// Attributes the time since the previous mark to `phase`.
#[inline]
fn prof_mark(p: &mut Option<Profiler>, phase: RenderPhase) {
    if let Some(p) = p {
        let now = Instant::now();
        p.times.wall_ns[phase as usize] += (now - p.last).as_nanos() as u64;
        p.last = now;
    }
}

/// Options of the renderer.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderConfig {
    seed: u64,
    color_noise_sigma_dn: f32,
    depth_noise: bool,
    object_albedo: [f32; 3],
    screen_timing: SyncScreenTiming,
}

impl Default for RenderConfig {
    fn default() -> Self {
        RenderConfig {
            seed: 0,
            color_noise_sigma_dn: 2.0,
            depth_noise: true,
            object_albedo: [0.80, 0.33, 0.07],
            screen_timing: SyncScreenTiming::default(),
        }
    }
}

/// Builder for [`RenderConfig`].
#[derive(Debug, Clone, Default)]
pub struct RenderConfigBuilder {
    config: RenderConfig,
}

impl RenderConfigBuilder {
    /// Seed of all sensor noise. Default 0.
    pub fn seed(mut self, seed: u64) -> Self {
        self.config.seed = seed;
        self
    }

    /// Standard deviation of the per-channel colour noise, digital numbers. Default 2.0.
    pub fn color_noise_sigma_dn(mut self, sigma: f32) -> Self {
        self.config.color_noise_sigma_dn = sigma;
        self
    }

    /// Whether depth images get the sensor's range-dependent noise. Default true.
    pub fn depth_noise(mut self, on: bool) -> Self {
        self.config.depth_noise = on;
        self
    }

    /// Linear RGB albedo of the object's light texture cells, each in 0..=1. Default
    /// `[0.80, 0.33, 0.07]` (orange foam).
    pub fn object_albedo(mut self, rgb: [f32; 3]) -> Self {
        self.config.object_albedo = rgb;
        self
    }

    /// Timing of the sync screen. Default [`SyncScreenTiming::default`] (240 Hz, 23.5 ms latency).
    pub fn screen_timing(mut self, timing: SyncScreenTiming) -> Self {
        self.config.screen_timing = timing;
        self
    }

    /// Validates and returns the options.
    pub fn build(self) -> Result<RenderConfig, SimError> {
        let c = &self.config;
        if !(0.0..=40.0).contains(&c.color_noise_sigma_dn) {
            return Err(SimError::InvalidConfig {
                field: "render color_noise_sigma_dn",
                value: c.color_noise_sigma_dn.to_string(),
                message: "must be in 0..=40 DN".to_string(),
            });
        }
        if c.object_albedo.iter().any(|v| !(0.0..=1.0).contains(v)) {
            return Err(SimError::InvalidConfig {
                field: "render object_albedo",
                value: format!("{:?}", c.object_albedo),
                message: "each channel must be in 0..=1".to_string(),
            });
        }
        Ok(self.config)
    }
}

impl RenderConfig {
    /// A builder starting from the defaults.
    pub fn builder() -> RenderConfigBuilder {
        RenderConfigBuilder::default()
    }

    /// The sync screen timing.
    pub fn screen_timing(&self) -> &SyncScreenTiming {
        &self.screen_timing
    }
}

/// One sample of the screen's display area seen by a pixel: the pixel and the texels its
/// sub-samples hit.
#[derive(Debug, Clone, Copy)]
struct ScreenPixel {
    pixel: u32,
    texels: [u32; SCREEN_SUBSAMPLES * SCREEN_SUBSAMPLES],
}

/// Linear light to 8-bit output (gamma 2.2) lookup.
#[derive(Debug, Clone)]
struct ToneCurve {
    lut: Vec<u8>,
    gain: Vec<u32>,
}

const TONE_STEPS: usize = 4096;
const TONE_MAX: f32 = 1.5;

impl ToneCurve {
    fn new() -> Self {
        let lut = (0..TONE_STEPS)
            .map(|i| {
                let lin = (i as f32 / (TONE_STEPS - 1) as f32 * TONE_MAX).min(1.0);
                (lin.powf(1.0 / 2.2) * 255.0).round() as u8
            })
            .collect();
        let gain = (0..TONE_STEPS)
            .map(|i| {
                let lin = i as f32 / (TONE_STEPS - 1) as f32 * TONE_MAX;
                (lin.powf(1.0 / 2.2) * 256.0).round() as u32
            })
            .collect();
        ToneCurve { lut, gain }
    }

    #[inline]
    fn map(&self, lin: f32) -> u8 {
        let i = (lin * ((TONE_STEPS - 1) as f32 / TONE_MAX)) as i32;
        self.lut[i.clamp(0, TONE_STEPS as i32 - 1) as usize]
    }

    /// The encoded gain of a linear light factor `lin` in 0..=1.5, as 8.8 fixed point: encoding
    /// is a power law, so `encode(albedo * lin) = encode(albedo) * encode(lin)`, and shading an
    /// encoded texel is one integer multiply per channel.
    #[inline]
    fn gain(&self, lin: f32) -> u32 {
        self.gain[Self::gain_index(lin)]
    }

    /// The index of [`ToneCurve::gain`]'s table for `lin`.
    #[inline(always)]
    fn gain_index(lin: f32) -> usize {
        let i = (lin * ((TONE_STEPS - 1) as f32 / TONE_MAX)) as i32;
        i.clamp(0, TONE_STEPS as i32 - 1) as usize
    }
}

/// Applies an 8.8 fixed-point gain to an encoded colour, saturating.
#[inline]
fn apply_gain(c: [u8; 3], gain: u32) -> [u8; 3] {
    c.map(|v| ((u32::from(v) * gain) >> 8).min(255) as u8)
}

/// Lights of the lab: ambient plus two directional lights (directions toward the lights, world).
const AMBIENT: f32 = 0.28;
/// Unit vectors: (0.26, -0.45, 0.85) and (-0.62, -0.25, 0.74) normalised.
const LIGHTS: [([f32; 3], f32); 2] = [
    ([0.260_97, -0.451_68, 0.853_16], 0.78),
    ([-0.621_71, -0.250_69, 0.742_04], 0.32),
];

fn normalize3(v: [f32; 3]) -> [f32; 3] {
    let n2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
    if n2 > 0.0 {
        let inv = 1.0 / n2.sqrt();
        [v[0] * inv, v[1] * inv, v[2] * inv]
    } else {
        v
    }
}

fn lambert(n: [f32; 3]) -> f32 {
    let mut s = AMBIENT;
    for (l, i) in LIGHTS {
        s += i * (n[0] * l[0] + n[1] * l[1] + n[2] * l[2]).max(0.0);
    }
    s
}

/// The room's textures: the table's wood, the floor's concrete, the walls' plaster.
#[derive(Debug)]
struct LabTextures {
    wood: Texture,
    concrete: Texture,
    plaster: Texture,
}

impl LabTextures {
    fn new(seed: u64) -> Self {
        // 512 x 512 texels of 2 mm: the table's wood repeats every 1.024 m. Planks 128 mm wide
        // along x with dark joints; growth-ring streaks along each plank, gently warped.
        let wood = Texture::from_fn(512, 512, |x, y| {
            let (fx, fy) = (x as f32, y as f32);
            let plank = y / 64;
            let in_plank = y % 64;
            let shift = (mix64(seed ^ plank as u64) % 512) as f32;
            let warp = value_noise(fx + shift, fy, 128.0, 4, seed ^ 1) * 10.0
                + value_noise(fx, fy, 32.0, 16, seed ^ 2) * 2.0;
            let rings = (fy + warp) * (96.0 / 512.0) + (plank as f32) * 0.37;
            let phase = rings - rings.floor();
            let ring = (1.0 - (2.0 * phase - 1.0).abs()).powi(4);
            let streak = value_noise(fx * 0.125 + shift, fy, 2.0, 256, seed ^ 3);
            let grain = value_noise(fx, fy, 2.0, 256, seed ^ 5);
            let tone = value_noise(fx + shift, fy, 256.0, 2, seed ^ 4);
            let t =
                (0.8 - 0.35 * ring - 0.15 * streak + 0.08 * grain - 0.25 * tone).clamp(0.0, 1.0);
            let joint = if in_plank == 0 { 0.45 } else { 1.0 };
            let light = [0.58, 0.40, 0.23];
            let dark = [0.36, 0.21, 0.10];
            [0, 1, 2].map(|k| (dark[k] + (light[k] - dark[k]) * t) * joint)
        });
        let concrete = Texture::from_fn(512, 512, |x, y| {
            let (fx, fy) = (x as f32, y as f32);
            let n = 0.6 * value_noise(fx, fy, 64.0, 8, seed ^ 4)
                + 0.3 * value_noise(fx, fy, 8.0, 64, seed ^ 5)
                + 0.1 * value_noise(fx, fy, 2.0, 256, seed ^ 6);
            let g = 0.22 + 0.12 * n;
            [g, g * 0.98, g * 0.95]
        });
        let plaster = Texture::from_fn(512, 512, |x, y| {
            let (fx, fy) = (x as f32, y as f32);
            let n = 0.7 * value_noise(fx, fy, 128.0, 4, seed ^ 7)
                + 0.3 * value_noise(fx, fy, 4.0, 128, seed ^ 8);
            let g = 0.92 + 0.08 * n;
            [0.55 * g, 0.58 * g, 0.60 * g]
        });
        let textures = LabTextures {
            wood,
            concrete,
            plaster,
        };
        debug_assert!(
            [&textures.wood, &textures.concrete, &textures.plaster]
                .iter()
                .all(|t| t.level_count() == MIP_LEVELS),
            "background_lanes unrolls the mip choice for {MIP_LEVELS} levels"
        );
        textures
    }
}

/// The textures of every renderer of this process, by seed, while one holds them.
static LAB_TEXTURES: SharedCache<u64, LabTextures> = std::sync::Mutex::new(Vec::new());
/// The sensor noise fields of every renderer of this process, by seed and colour sigma bits.
static NOISE_FIELDS: SharedCache<(u64, u32), NoiseField> = std::sync::Mutex::new(Vec::new());

/// Values that every renderer of the process shares (each device process renders its cameras
/// on threads of their own, each with a renderer, from the same seed): built by the first that
/// needs one, dropped with the last holder.
type SharedCache<K, T> = std::sync::Mutex<Vec<(K, std::sync::Weak<T>)>>;

/// The value of `key` in `cache`, made by `make` when no holder is left. The lock is held while
/// it is made, so threads that start together build it once.
fn shared<K: PartialEq + Copy, T>(
    cache: &SharedCache<K, T>,
    key: K,
    make: impl FnOnce() -> T,
) -> std::sync::Arc<T> {
    let mut entries = cache
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    entries.retain(|(_, w)| w.strong_count() > 0);
    if let Some(v) = entries
        .iter()
        .find(|(k, _)| *k == key)
        .and_then(|(_, w)| w.upgrade())
    {
        return v;
    }
    let v = std::sync::Arc::new(make());
    entries.push((key, std::sync::Arc::downgrade(&v)));
    v
}

/// The static lab seen by the cameras.
#[derive(Debug, Clone)]
struct Environment {
    table: TablePlane,
    screen: ScreenPlacement,
    floor_z: f32,
    /// Rows of `screen_from_world` rotation.
    screen_rot: [[f32; 3]; 3],
    screen_center: [f32; 3],
    /// The room's textures, shared by every renderer of the process with the same seed.
    textures: std::sync::Arc<LabTextures>,
    /// Lambert factors of the plane surfaces: floor, ceiling, walls -x, +x, -y, +y, table, screen front.
    shade: [f32; 8],
    tex_w: usize,
    tex_h: usize,
}

/// Reciprocal distances from a ray origin to the planes along their axes: room walls x and y
/// (`[-, +]` side), floor and ceiling, the table top.
#[derive(Debug, Clone, Copy)]
struct PlaneInverses {
    x: [f32; 2],
    y: [f32; 2],
    z: [f32; 2],
    top: f32,
}

/// What a background ray hits.
#[derive(Debug, Clone, Copy)]
struct Hit {
    t: f32,
    /// `1 / t`.
    inv_t: f32,
    label: u8,
    normal: [f32; 3],
    point: [f32; 3],
    shade: f32,
}

impl Environment {
    fn new(table: TablePlane, screen: ScreenPlacement, seed: u64) -> Self {
        let textures = shared(&LAB_TEXTURES, seed, || LabTextures::new(seed));
        let rot = screen.pose.rotation.to_rotation_matrix();
        let m = rot.matrix().transpose();
        let screen_rot = [0, 1, 2].map(|r| [0, 1, 2].map(|c| m[(r, c)] as f32));
        let c = screen.pose.translation.vector;
        let facing = screen.facing_normal_world();
        let shade = [
            lambert([0.0, 0.0, 1.0]),
            lambert([0.0, 0.0, -1.0]),
            lambert([1.0, 0.0, 0.0]),
            lambert([-1.0, 0.0, 0.0]),
            lambert([0.0, 1.0, 0.0]),
            lambert([0.0, -1.0, 0.0]),
            lambert([0.0, 0.0, 1.0]),
            lambert([facing.x as f32, facing.y as f32, facing.z as f32]),
        ];
        let tex_w = SCREEN_TEXTURE_WIDTH;
        let tex_h =
            ((tex_w as f64 * screen.height_m / screen.width_m).round() as usize).clamp(16, 2048);
        Environment {
            table,
            screen,
            floor_z: (table.top_z_m - table.height_above_floor_m) as f32,
            screen_rot,
            screen_center: [c.x as f32, c.y as f32, c.z as f32],
            textures,
            shade,
            tex_w,
            tex_h,
        }
    }

    /// Screen-local coordinates of a world point.
    #[inline]
    fn to_screen(&self, p: [f32; 3]) -> [f32; 3] {
        let d = [
            p[0] - self.screen_center[0],
            p[1] - self.screen_center[1],
            p[2] - self.screen_center[2],
        ];
        let r = &self.screen_rot;
        [0, 1, 2].map(|i| r[i][0] * d[0] + r[i][1] * d[1] + r[i][2] * d[2])
    }

    /// Texel index of the display area at screen-local `(x, y)`, or `None` outside it.
    #[inline]
    fn display_texel(&self, x: f32, y: f32) -> Option<u32> {
        let u = (x / self.screen.width_m as f32 + 0.5) * self.tex_w as f32;
        let v = (y / self.screen.height_m as f32 + 0.5) * self.tex_h as f32;
        if u >= 0.0 && v >= 0.0 && (u as usize) < self.tex_w && (v as usize) < self.tex_h {
            Some((v as usize * self.tex_w + u as usize) as u32)
        } else {
            None
        }
    }

    /// The reciprocal distances from `o` to the room's planes and the table top along each
    /// axis, so that [`Environment::cast`] finds the nearest plane by multiplies alone.
    fn plane_inverses(&self, o: [f32; 3]) -> PlaneInverses {
        let floor_z = self.floor_z;
        let ceil_z = floor_z + ROOM_HEIGHT_M;
        PlaneInverses {
            x: [1.0 / (-ROOM_HALF_M - o[0]), 1.0 / (ROOM_HALF_M - o[0])],
            y: [1.0 / (-ROOM_HALF_M - o[1]), 1.0 / (ROOM_HALF_M - o[1])],
            z: [1.0 / (floor_z - o[2]), 1.0 / (ceil_z - o[2])],
            top: 1.0 / (self.table.top_z_m as f32 - o[2]),
        }
    }

    /// Casts a ray `o + t d` (t = optical-axis depth when `d` has unit camera z) from the origin
    /// `o` of `inv` ([`Environment::plane_inverses`]). Analytic: the room is a box and the table
    /// top a rectangle, so the nearest plane is the one of largest `1 / t = d_axis / (plane -
    /// o_axis)`, with no division per ray but the one that gives the hit point; only pixels near
    /// the screen (`test_screen`) test it.
    #[inline]
    fn cast(&self, o: [f32; 3], d: [f32; 3], inv: &PlaneInverses, test_screen: bool) -> Hit {
        // Exit of the room box: the largest inverse distance (behind the origin: negative).
        let pick = |v: f32, i: &[f32; 2], lo: usize| {
            if v > 0.0 {
                (v * i[1], lo + 1)
            } else {
                (v * i[0], lo)
            }
        };
        let (kx, lx) = pick(d[0], &inv.x, 2);
        let (ky, ly) = pick(d[1], &inv.y, 4);
        let (kz, lz) = pick(d[2], &inv.z, 0);
        let (mut k, mut surface) = (kx, lx);
        if ky > k {
            k = ky;
            surface = ly;
        }
        if kz > k {
            k = kz;
            surface = lz;
        }
        // Table top (seen from above): |o_xy + d_xy / kt| <= half size, times kt > 0.
        if d[2] < 0.0 && inv.top < 0.0 {
            let kt = d[2] * inv.top;
            if kt > k
                && (o[0] * kt + d[0]).abs() <= 0.5 * self.table.size_x_m as f32 * kt
                && (o[1] * kt + d[1]).abs() <= 0.5 * self.table.size_y_m as f32 * kt
            {
                k = kt;
                surface = 6;
            }
        }
        let mut t = 1.0 / k;
        let mut inv_t = k;
        const SURFACES: [(u8, [f32; 3]); 7] = [
            (LABEL_FLOOR, [0.0, 0.0, 1.0]),
            (LABEL_CEILING, [0.0, 0.0, -1.0]),
            (LABEL_WALL, [1.0, 0.0, 0.0]),
            (LABEL_WALL, [-1.0, 0.0, 0.0]),
            (LABEL_WALL, [0.0, 1.0, 0.0]),
            (LABEL_WALL, [0.0, -1.0, 0.0]),
            (LABEL_TABLE, [0.0, 0.0, 1.0]),
        ];
        let (mut label, mut normal) = SURFACES[surface];
        let mut shade = self.shade[surface];
        // Sync screen (a flat panel; the display faces local -z).
        let n = self.screen_rot[2];
        let denom = n[0] * d[0] + n[1] * d[1] + n[2] * d[2];
        if test_screen && denom.abs() > 1e-9 {
            let c = self.screen_center;
            let ts = (n[0] * (c[0] - o[0]) + n[1] * (c[1] - o[1]) + n[2] * (c[2] - o[2])) / denom;
            if ts > 0.0 && ts < t {
                let p = [o[0] + ts * d[0], o[1] + ts * d[1], o[2] + ts * d[2]];
                let l = self.to_screen(p);
                let hw = 0.5 * self.screen.width_m as f32;
                let hh = 0.5 * self.screen.height_m as f32;
                let b = SCREEN_BEZEL_M as f32;
                if l[0].abs() <= hw + b && l[1].abs() <= hh + b {
                    t = ts;
                    inv_t = 1.0 / ts;
                    let front = denom > 0.0;
                    label = if front && l[0].abs() <= hw && l[1].abs() <= hh {
                        LABEL_SCREEN_DISPLAY
                    } else {
                        LABEL_SCREEN_FRAME
                    };
                    normal = if front { [-n[0], -n[1], -n[2]] } else { n };
                    shade = if front { self.shade[7] } else { lambert(n) };
                }
            }
        }
        Hit {
            t,
            inv_t,
            label,
            normal,
            point: [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]],
            shade,
        }
    }

    /// Linear colour of a background hit (the display area gets its dark level; the frame fills it).
    #[inline]
    fn shade_hit(&self, h: &Hit, footprint_m: f32, tone: &ToneCurve) -> [u8; 3] {
        let p = h.point;
        let albedo = match h.label {
            LABEL_TABLE => {
                self.textures
                    .wood
                    .sample(p[0] * 500.0, p[1] * 500.0, footprint_m * 500.0)
            }
            LABEL_FLOOR => {
                self.textures
                    .concrete
                    .sample(p[0] * 250.0, p[1] * 250.0, footprint_m * 250.0)
            }
            LABEL_CEILING => [186, 186, 186],
            LABEL_WALL => {
                let along = if h.normal[0] != 0.0 { p[1] } else { p[0] };
                self.textures
                    .plaster
                    .sample(along * 200.0, p[2] * 200.0, footprint_m * 200.0)
            }
            LABEL_SCREEN_FRAME => [52, 52, 56],
            _ => [0, 0, 0],
        };
        // Overhead lamp pool over the table.
        let pool = if h.normal[2] > 0.5 {
            let r2 = p[0] * p[0] + p[1] * p[1];
            0.75 + 0.45 / (1.0 + r2 * (1.2 + 0.72 * r2))
        } else {
            1.0
        };
        apply_gain(albedo, tone.gain(h.shade * pool))
    }
}

/// Renders the static background of one view through its lens model into the given buffers and
/// lists the pixels that see the screen's display area: compiled for AVX2 where the processor
/// has it (the same arithmetic in wider registers, so the same pixels), else for the baseline.
#[allow(clippy::too_many_arguments)]
fn render_background(
    env: &Environment,
    tone: &ToneCurve,
    intr: &Intrinsics,
    world_from_cam: &Isometry3<f64>,
    grazing_cos: Option<f32>,
    color: Option<&mut [u8]>,
    inv_z: &mut [f32],
    label: &mut [u8],
    screen: &mut Vec<ScreenPixel>,
) {
    #[cfg(target_arch = "x86_64")]
    if crate::simd::avx2() {
        // SAFETY: `simd::avx2` found AVX2, the one feature `render_background_avx2` is
        // compiled for, on this processor.
        #[allow(unsafe_code)]
        unsafe {
            render_background_avx2(
                env,
                tone,
                intr,
                world_from_cam,
                grazing_cos,
                color,
                inv_z,
                label,
                screen,
            )
        };
        return;
    }
    render_background_impl(
        env,
        tone,
        intr,
        world_from_cam,
        grazing_cos,
        color,
        inv_z,
        label,
        screen,
        true,
    );
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
fn render_background_avx2(
    env: &Environment,
    tone: &ToneCurve,
    intr: &Intrinsics,
    world_from_cam: &Isometry3<f64>,
    grazing_cos: Option<f32>,
    color: Option<&mut [u8]>,
    inv_z: &mut [f32],
    label: &mut [u8],
    screen: &mut Vec<ScreenPixel>,
) {
    render_background_impl(
        env,
        tone,
        intr,
        world_from_cam,
        grazing_cos,
        color,
        inv_z,
        label,
        screen,
        true,
    );
}

/// Pixels of a background row computed together by [`background_lanes`].
const LANES: usize = 8;

/// Mip levels of the background textures (512 texels down to 4).
const MIP_LEVELS: usize = 8;

/// What [`background_lanes`] needs of a pinhole view: the ray origin and rotation, the
/// intrinsics, the room's plane inverses and the grazing threshold.
struct LaneView {
    o: [f32; 3],
    rm: [[f32; 3]; 3],
    cx: f32,
    cy: f32,
    inv_fx: f32,
    inv_fy: f32,
    pixel_angle: f32,
    planes: PlaneInverses,
    grazing_cos: Option<f32>,
}

/// The background of pixels `x0..x0 + n` (n <= [`LANES`]) of row `y` of a pinhole view (buffer
/// index `start` for `x0`), for pixels that cannot see the screen: [`Environment::cast`], the grazing test and
/// [`Environment::shade_hit`] written lane by lane without branches (the same operations in the
/// same order, so the same values), so that they vectorise; only the texel and tone lookups
/// are done per pixel.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn background_lanes(
    env: &Environment,
    v: &LaneView,
    y: usize,
    x0: usize,
    n: usize,
    start: usize,
    texels: &mut [TexelRef],
    inv_z: &mut [f32],
    label: &mut [u8],
) {
    // Surfaces as in `Environment::cast`: 0 floor, 1 ceiling, 2..=5 walls -x, +x, -y, +y,
    // 6 table. Every per-surface value is a select, not a table lookup, so that the loop
    // vectorises.
    let (o, rm, inv) = (v.o, &v.rm, &v.planes);
    let hx = 0.5 * env.table.size_x_m as f32;
    let hy = 0.5 * env.table.size_y_m as f32;
    let rc1 = (y as f32 - v.cy) * v.inv_fy;
    let sh = env.shade;
    let mut k_out = [0.0f32; LANES];
    let mut label_out = [0u8; LANES];
    let mut tex = [0u8; LANES];
    let mut level = [0u32; LANES];
    let mut tx = [0i32; LANES];
    let mut ty = [0i32; LANES];
    let mut gain = [0u32; LANES];
    let grazing = v.grazing_cos.unwrap_or(-1.0);
    for i in 0..LANES {
        let rc0 = ((x0 + i) as f32 - v.cx) * v.inv_fx;
        let d0 = rm[0][0] * rc0 + rm[0][1] * rc1 + rm[0][2];
        let d1 = rm[1][0] * rc0 + rm[1][1] * rc1 + rm[1][2];
        let d2 = rm[2][0] * rc0 + rm[2][1] * rc1 + rm[2][2];
        let kx = if d0 > 0.0 {
            d0 * inv.x[1]
        } else {
            d0 * inv.x[0]
        };
        let lx: u32 = if d0 > 0.0 { 3 } else { 2 };
        let ky = if d1 > 0.0 {
            d1 * inv.y[1]
        } else {
            d1 * inv.y[0]
        };
        let ly: u32 = if d1 > 0.0 { 5 } else { 4 };
        let kz = if d2 > 0.0 {
            d2 * inv.z[1]
        } else {
            d2 * inv.z[0]
        };
        let lz: u32 = if d2 > 0.0 { 1 } else { 0 };
        let mut k = kx;
        let mut s = lx;
        let y_wins = ky > k;
        k = if y_wins { ky } else { k };
        s = if y_wins { ly } else { s };
        let z_wins = kz > k;
        k = if z_wins { kz } else { k };
        s = if z_wins { lz } else { s };
        let kt = d2 * inv.top;
        let on_table = (d2 < 0.0)
            & (inv.top < 0.0)
            & (kt > k)
            & ((o[0] * kt + d0).abs() <= hx * kt)
            & ((o[1] * kt + d1).abs() <= hy * kt);
        k = if on_table { kt } else { k };
        s = if on_table { 6 } else { s };
        let t = 1.0 / k;
        // The surface's normal.
        let n0 = if s == 2 {
            1.0
        } else if s == 3 {
            -1.0
        } else {
            0.0f32
        };
        let n1 = if s == 4 {
            1.0
        } else if s == 5 {
            -1.0
        } else {
            0.0f32
        };
        let n2 = if s == 0 || s == 6 {
            1.0
        } else if s == 1 {
            -1.0
        } else {
            0.0f32
        };
        let mut l = if s == 0 {
            LABEL_FLOOR
        } else if s == 1 {
            LABEL_CEILING
        } else if s == 6 {
            LABEL_TABLE
        } else {
            LABEL_WALL
        };
        if v.grazing_cos.is_some() {
            let facing = -(n0 * d0 + n1 * d1 + n2 * d2);
            let len2 = d0 * d0 + d1 * d1 + d2 * d2;
            let graze = (facing <= 0.0) | (facing * facing < grazing * grazing * len2);
            l |= if graze { LABEL_GRAZING } else { 0 };
        }
        k_out[i] = k;
        label_out[i] = l;
        // Shading (`Environment::shade_hit`): the texture, its coordinates and mip level (the
        // footprint halved while it is at least two texels), and the light.
        let p = [o[0] + t * d0, o[1] + t * d1, o[2] + t * d2];
        let footprint = 1.5 * t * v.pixel_angle;
        // 0: wood (table), 1: concrete (floor), 2: plaster (walls), 3: the ceiling's grey.
        let id: u8 = if s == 6 {
            0
        } else if s == 0 {
            1
        } else if s == 1 {
            3
        } else {
            2
        };
        let scale = if s == 6 {
            500.0
        } else if s == 0 {
            250.0
        } else {
            200.0f32
        };
        let along = if n0 != 0.0 { p[1] } else { p[0] };
        let tu = if s == 6 || s == 0 { p[0] } else { along };
        let tv = if s == 6 || s == 0 { p[1] } else { p[2] };
        let (u, w, mut f) = (tu * scale, tv * scale, footprint * scale);
        let mut lv = 0u32;
        let mut sc = 1.0f32;
        for _ in 1..MIP_LEVELS {
            let down = f >= 2.0;
            f = if down { f * 0.5 } else { f };
            sc = if down { sc * 0.5 } else { sc };
            lv += u32::from(down);
        }
        let r2 = p[0] * p[0] + p[1] * p[1];
        let lamp = 0.75 + 0.45 / (1.0 + r2 * (1.2 + 0.72 * r2));
        let pool = if n2 > 0.5 { lamp } else { 1.0 };
        let shade = if s == 0 {
            sh[0]
        } else if s == 1 {
            sh[1]
        } else if s == 2 {
            sh[2]
        } else if s == 3 {
            sh[3]
        } else if s == 4 {
            sh[4]
        } else if s == 5 {
            sh[5]
        } else {
            sh[6]
        };
        let gi = ((shade * pool) * ((TONE_STEPS - 1) as f32 / TONE_MAX)) as i32;
        tex[i] = id;
        level[i] = lv;
        tx[i] = fast_floor(u * sc);
        ty[i] = fast_floor(w * sc);
        gain[i] = gi.clamp(0, TONE_STEPS as i32 - 1) as u32;
    }
    inv_z[start..start + n].copy_from_slice(&k_out[..n]);
    label[start..start + n].copy_from_slice(&label_out[..n]);
    for (i, r) in texels.iter_mut().take(n).enumerate() {
        *r = TexelRef {
            tex: tex[i],
            level: level[i] as u8,
            gain: gain[i] as u16,
            x: tx[i],
            y: ty[i],
        };
    }
}

/// A background pixel's colour as [`background_lanes`] leaves it for the lookups: the texture
/// (0 wood, 1 concrete, 2 plaster, 3 the ceiling's grey), its level and texel, and the index of
/// the tone gain.
#[derive(Debug, Clone, Copy, Default)]
struct TexelRef {
    tex: u8,
    level: u8,
    gain: u16,
    x: i32,
    y: i32,
}

/// The colours of a span of pixels from their [`TexelRef`]s into `color` from pixel `start` on:
/// a loop of independent lookups, so the texture reads overlap.
#[inline(always)]
fn shade_texels(
    env: &Environment,
    tone: &ToneCurve,
    refs: &[TexelRef],
    start: usize,
    c: &mut [u8],
) {
    for (i, r) in refs.iter().enumerate() {
        let lv = usize::from(r.level);
        let albedo = match r.tex {
            0 => env.textures.wood.texel(lv, r.x, r.y),
            1 => env.textures.concrete.texel(lv, r.x, r.y),
            2 => env.textures.plaster.texel(lv, r.x, r.y),
            _ => [186, 186, 186],
        };
        let enc = apply_gain(albedo, tone.gain[usize::from(r.gain)]);
        let px = 3 * (start + i);
        c[px..px + 3].copy_from_slice(&enc);
    }
}

/// [`render_background`]'s body, compiled once per target.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn render_background_impl(
    env: &Environment,
    tone: &ToneCurve,
    intr: &Intrinsics,
    world_from_cam: &Isometry3<f64>,
    grazing_cos: Option<f32>,
    mut color: Option<&mut [u8]>,
    inv_z: &mut [f32],
    label: &mut [u8],
    screen: &mut Vec<ScreenPixel>,
    use_lanes: bool,
) {
    let (w, h) = (intr.width as usize, intr.height as usize);
    let pixel_angle = (1.0 / intr.fx.min(intr.fy)) as f32;
    let rot = world_from_cam.rotation.to_rotation_matrix();
    let r = rot.matrix();
    let rm = [0, 1, 2].map(|i| [0, 1, 2].map(|j| r[(i, j)] as f32));
    let t = world_from_cam.translation.vector;
    let o = [t.x as f32, t.y as f32, t.z as f32];
    let planes = env.plane_inverses(o);
    screen.clear();
    let pinhole = intr.distortion == crate::camera::Distortion::None;
    let (cx, cy, inv_fx, inv_fy) = (
        intr.cx as f32,
        intr.cy as f32,
        (1.0 / intr.fx) as f32,
        (1.0 / intr.fy) as f32,
    );
    let ray_of = |u: f64, v: f64| -> [f32; 3] {
        match intr.pixel_to_ray(u, v) {
            Some(r) => [r.x as f32, r.y as f32, 1.0],
            None => [0.0, 0.0, 1.0],
        }
    };
    // Pixels that can see the screen: the bounding box of its projected corners (bezel included,
    // with a margin for the lens model); all pixels if a corner is behind the camera.
    let (screen_rows, screen_cols) = {
        let cam_from_world = world_from_cam.inverse();
        let s = &env.screen;
        let (hw, hh) = (
            0.5 * s.width_m + SCREEN_BEZEL_M,
            0.5 * s.height_m + SCREEN_BEZEL_M,
        );
        let in_cam = [(-hw, -hh), (hw, -hh), (hw, hh), (-hw, hh)]
            .map(|(x, y)| cam_from_world * (s.pose * Point3::new(x, y, 0.0)));
        if in_cam.iter().all(|p| p.z <= 0.0) {
            // The panel is wholly behind the camera (as from an eye-in-hand D405 looking down
            // at the object): no ray reaches it.
            (0..0, 0..0)
        } else if pinhole {
            // The part of the panel in front of the camera (the quad clipped at z = 1 nm), whose
            // pinhole image is the hull of its corners' images. Only exact for a pinhole: a lens
            // model can fold far off-axis points back into view, and distorted cameras are the
            // fixed ones, whose background is rendered once.
            const Z_MIN_M: f64 = 1e-9;
            let mut clipped: Vec<Point3<f64>> = Vec::with_capacity(8);
            for (k, &a) in in_cam.iter().enumerate() {
                let b = in_cam[(k + 1) % 4];
                if a.z >= Z_MIN_M {
                    clipped.push(a);
                }
                if (a.z >= Z_MIN_M) != (b.z >= Z_MIN_M) {
                    let f = (Z_MIN_M - a.z) / (b.z - a.z);
                    clipped.push(a + (b - a) * f);
                }
            }
            let px: Vec<(f64, f64)> = clipped
                .iter()
                .map(|p| (intr.fx * p.x / p.z + intr.cx, intr.fy * p.y / p.z + intr.cy))
                .collect();
            let lo_x = px.iter().map(|p| p.0).fold(f64::MAX, f64::min) - 4.0;
            let hi_x = px.iter().map(|p| p.0).fold(f64::MIN, f64::max) + 4.0;
            let lo_y = px.iter().map(|p| p.1).fold(f64::MAX, f64::min) - 4.0;
            let hi_y = px.iter().map(|p| p.1).fold(f64::MIN, f64::max) + 4.0;
            let clamp = |v: f64, hi: usize| v.clamp(0.0, hi as f64) as usize;
            (
                clamp(lo_y, h)..clamp(hi_y + 1.0, h),
                clamp(lo_x, w)..clamp(hi_x + 1.0, w),
            )
        } else {
            (0..h, 0..w)
        }
    };
    let lanes = (pinhole && use_lanes).then_some(LaneView {
        o,
        rm,
        cx,
        cy,
        inv_fx,
        inv_fy,
        pixel_angle,
        planes,
        grazing_cos,
    });
    let mut row_texels = vec![TexelRef::default(); if lanes.is_some() { w } else { 0 }];
    for y in 0..h {
        // The row in up to three spans: pixels that cannot see the screen go by lanes (pinhole
        // views), those that may see it one by one.
        let (sx0, sx1) = if screen_rows.contains(&y) {
            (screen_cols.start, screen_cols.end.max(screen_cols.start))
        } else {
            (w, w)
        };
        let spans = if lanes.is_some() {
            [(0..sx0, false), (sx0..sx1, true), (sx1..w, false)]
        } else {
            [(0..w, true), (w..w, true), (w..w, true)]
        };
        for (span, one_by_one) in spans {
            if let (false, Some(lv)) = (one_by_one, &lanes) {
                let mut x = span.start;
                while x < span.end {
                    let n = (span.end - x).min(LANES);
                    background_lanes(
                        env,
                        lv,
                        y,
                        x,
                        n,
                        y * w + x,
                        &mut row_texels[x..x + n],
                        inv_z,
                        label,
                    );
                    x += n;
                }
                if let Some(c) = color.as_deref_mut() {
                    shade_texels(env, tone, &row_texels[span.clone()], y * w + span.start, c);
                }
                continue;
            }
            for x in span {
                let i = y * w + x;
                let rc = if pinhole {
                    [(x as f32 - cx) * inv_fx, (y as f32 - cy) * inv_fy, 1.0]
                } else {
                    ray_of(x as f64, y as f64)
                };
                let d = [
                    rm[0][0] * rc[0] + rm[0][1] * rc[1] + rm[0][2],
                    rm[1][0] * rc[0] + rm[1][1] * rc[1] + rm[1][2],
                    rm[2][0] * rc[0] + rm[2][1] * rc[1] + rm[2][2],
                ];
                let hit = env.cast(
                    o,
                    d,
                    &planes,
                    screen_rows.contains(&y) && screen_cols.contains(&x),
                );
                inv_z[i] = hit.inv_t;
                let mut l = hit.label;
                if let Some(min_cos) = grazing_cos {
                    // cos = -n.d / |d| < min_cos, without the square root (min_cos >= 0).
                    let facing =
                        -(hit.normal[0] * d[0] + hit.normal[1] * d[1] + hit.normal[2] * d[2]);
                    let len2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                    if facing <= 0.0 || facing * facing < min_cos * min_cos * len2 {
                        l |= LABEL_GRAZING;
                    }
                }
                label[i] = l;
                if let Some(c) = color.as_deref_mut() {
                    // Pixel footprint on the surface: depth x pixel angle, widened for obliquity.
                    let footprint = 1.5 * hit.t * pixel_angle;
                    let enc = env.shade_hit(&hit, footprint, tone);
                    c[3 * i..3 * i + 3].copy_from_slice(&enc);
                    if hit.label == LABEL_SCREEN_DISPLAY {
                        // Screen-local hit of the pixel centre and its derivatives along u and v
                        // (the pixel-to-screen map is smooth at pixel scale), then 4 x 4 sub-samples.
                        let local = |u: f64, v: f64| {
                            let rs = ray_of(u, v);
                            let ds =
                                [0, 1, 2].map(|a| rm[a][0] * rs[0] + rm[a][1] * rs[1] + rm[a][2]);
                            let n = env.screen_rot[2];
                            let c0 = env.screen_center;
                            let denom = n[0] * ds[0] + n[1] * ds[1] + n[2] * ds[2];
                            let ts = (n[0] * (c0[0] - o[0])
                                + n[1] * (c0[1] - o[1])
                                + n[2] * (c0[2] - o[2]))
                                / denom;
                            let lp = env.to_screen([0, 1, 2].map(|a| o[a] + ts * ds[a]));
                            [lp[0], lp[1]]
                        };
                        let (fx, fy) = (x as f64, y as f64);
                        let l0 = local(fx, fy);
                        let lu = local(fx + 1.0, fy);
                        let lv = local(fx, fy + 1.0);
                        let du = [lu[0] - l0[0], lu[1] - l0[1]];
                        let dv = [lv[0] - l0[0], lv[1] - l0[1]];
                        let hw = 0.4999 * env.screen.width_m as f32;
                        let hh = 0.4999 * env.screen.height_m as f32;
                        let mut texels = [0u32; SCREEN_SUBSAMPLES * SCREEN_SUBSAMPLES];
                        for (k, t) in texels.iter_mut().enumerate() {
                            let su = ((k % SCREEN_SUBSAMPLES) as f32 + 0.5)
                                / SCREEN_SUBSAMPLES as f32
                                - 0.5;
                            let sv = ((k / SCREEN_SUBSAMPLES) as f32 + 0.5)
                                / SCREEN_SUBSAMPLES as f32
                                - 0.5;
                            let px = (l0[0] + su * du[0] + sv * dv[0]).clamp(-hw, hw);
                            let py = (l0[1] + su * du[1] + sv * dv[1]).clamp(-hh, hh);
                            *t = env.display_texel(px, py).unwrap_or(0);
                        }
                        screen.push(ScreenPixel {
                            pixel: i as u32,
                            texels,
                        });
                    }
                }
            }
        }
    }
}

/// A pixel rectangle `[x0, x1) x [y0, y1)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Rect {
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
}

impl Rect {
    fn union(a: Option<Rect>, b: Rect) -> Rect {
        match a {
            None => b,
            Some(a) => Rect {
                x0: a.x0.min(b.x0),
                y0: a.y0.min(b.y0),
                x1: a.x1.max(b.x1),
                y1: a.y1.max(b.y1),
            },
        }
    }

    /// The bounding rectangle of the valid projected vertices, clamped to the image.
    fn of_vertices(v: &[ScreenVertex], w: usize, h: usize) -> Option<Rect> {
        let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
        for p in v.iter().filter(|p| p.inv_z > 0.0) {
            x0 = x0.min(p.x);
            y0 = y0.min(p.y);
            x1 = x1.max(p.x);
            y1 = y1.max(p.y);
        }
        if x0 > x1 {
            return None;
        }
        let clamp = |v: f32, hi: usize| {
            (fast_floor(v.clamp(-1.0, hi as f32 + 1.0)).max(0) as usize).min(hi)
        };
        let r = Rect {
            x0: clamp(x0 - 1.0, w),
            y0: clamp(y0 - 1.0, h),
            x1: clamp(x1 + 2.0, w),
            y1: clamp(y1 + 2.0, h),
        };
        (r.x0 < r.x1 && r.y0 < r.y1).then_some(r)
    }
}

/// One image stream rendered by the renderer (a colour stream, a depth stream, or both when they
/// share an imager as on the D405).
///
/// The background (everything but the object, the stick and the screen's content) is cached per
/// pose in `bg_*` (not for a camera on the move, whose every frame has another one); the working
/// buffers equal the cache except inside `dirty`, the rectangle the previous frame drew into,
/// which is restored before drawing the next frame.
#[derive(Debug)]
struct View {
    intr: Intrinsics,
    color_out: bool,
    depth: Option<DepthSensor>,
    /// `colour_optical_from_view_optical`: identity for colour views.
    color_from_view: Isometry3<f64>,
    cache_key: Option<(TablePlane, ScreenPlacement, Isometry3<f64>)>,
    /// The lab and pose of the previous frame (cached or not).
    last_key: Option<(TablePlane, ScreenPlacement, Isometry3<f64>)>,
    bg_color: Vec<u8>,
    bg_inv_z: Vec<f32>,
    bg_label: Vec<u8>,
    screen: Vec<ScreenPixel>,
    color: Vec<u8>,
    inv_z: Vec<f32>,
    label: Vec<u8>,
    dirty: Option<Rect>,
    out_color: Vec<u8>,
    depth_mm: Vec<u16>,
    /// Depth and labels of a shared view's depth exposure, kept while its colour exposure
    /// renders ([`LabRenderer::capture`] of one imager with two exposure windows).
    held_depth_mm: Vec<u16>,
    held_label: Vec<u8>,
    /// Whether this frame re-rendered the background (the pose changed).
    bg_fresh: bool,
    /// The background's valid depths (0: none) and their noise sigmas, for [`finalize_depth`];
    /// empty until needed, cleared when the background is re-rendered.
    bg_depth_z: Vec<f32>,
    bg_depth_sigma: Vec<f32>,
    projected: Vec<ScreenVertex>,
    /// Per pixel of a colour view, the object's triangle (index into the mesh) and the
    /// perspective-correct barycentrics of the fragment that won the depth test, for
    /// [`shade_object`]; sized on first use.
    frag_triangle: Vec<u32>,
    frag_weights: Vec<[f32; 3]>,
    /// The pixels [`shade_object`] shades this frame.
    object_pixels: Vec<u32>,
    world_from_view: Isometry3<f64>,
    /// For a colour view whose camera delivers JPEG ([`LabRenderer::capture_jpeg`]): the coded
    /// MCUs of its background and this frame's plan of the rows.
    jpeg: Option<Box<JpegRows>>,
}

/// Noise patterns a static MCU row of a JPEG camera's background draws from, one per frame at
/// random: each row's coded MCUs are kept for each pattern, so that a fixed camera's unchanged
/// background is coded once per pattern rather than once per frame. The probability that a
/// pixel of the background shows the same noise in two frames is 1 / 16; within a frame the
/// noise is as before (one field read at positions no other pixel of the frame reads, except
/// where two rows' patterns overlap in the field, at another pixel and channel).
pub const STATIC_NOISE_PATTERNS: u64 = 16;

/// The on-board JPEG encoder's memory of a fixed colour view ([`View::jpeg`]).
#[derive(Debug, Default)]
struct JpegRows {
    cache: crate::jpeg::McuCache,
    /// Per MCU row of the last frame: its cache slot (`row * STATIC_NOISE_PATTERNS +
    /// pattern`), `None` where the background was not the cached one.
    slots: Vec<Option<u32>>,
    /// Per MCU of the last frame: whether it may differ from its row's background (drawn into,
    /// the screen's content).
    dirty: Vec<bool>,
    /// The bounding rectangle of the screen's display pixels, whose content changes every frame.
    screen: Option<Rect>,
}

impl JpegRows {
    /// Plans the rows of a frame of a `w` x `h` view: static (slot and noise pattern per row,
    /// from `frame_key`) where `background_cached`, with the MCUs that meet `drawn` or the
    /// screen dirty; every row unplanned otherwise.
    fn plan(
        &mut self,
        w: usize,
        h: usize,
        background_cached: bool,
        drawn: Option<Rect>,
        frame_key: u64,
    ) {
        let (mcus, rows) = (w.div_ceil(16), h.div_ceil(8));
        self.slots.clear();
        self.dirty.clear();
        if !background_cached {
            self.slots.resize(rows, None);
            self.dirty.resize(rows * mcus, true);
            return;
        }
        let meets = |r: &Option<Rect>, row: usize, m: usize| {
            r.is_some_and(|r| {
                r.y0 < 8 * row + 8 && 8 * row < r.y1 && r.x0 < 16 * m + 16 && 16 * m < r.x1
            })
        };
        for row in 0..rows {
            let pattern =
                mix64(frame_key ^ ((row as u64) << 32) ^ 0x7061_7474) % STATIC_NOISE_PATTERNS;
            self.slots
                .push(Some((row as u64 * STATIC_NOISE_PATTERNS + pattern) as u32));
            for m in 0..mcus {
                self.dirty
                    .push(meets(&drawn, row, m) || meets(&self.screen, row, m));
            }
        }
    }

    /// The colour noise field offset of the pattern of slot `slot` of view `view` (the
    /// pattern's noise image, read at the pixel's position).
    fn pattern_offset(seed: u64, view: usize, slot: u32) -> u64 {
        let pattern = u64::from(slot) % STATIC_NOISE_PATTERNS;
        mix64(seed ^ 0x6a70_6567_7061_7474 ^ ((view as u64) << 40) ^ pattern)
    }
}

impl View {
    fn new(
        intr: Intrinsics,
        color_out: bool,
        depth: Option<DepthSensor>,
        color_from_view: Isometry3<f64>,
    ) -> Self {
        let n = intr.width as usize * intr.height as usize;
        let color_len = if color_out { 3 * n } else { 0 };
        View {
            intr,
            color_out,
            depth,
            color_from_view,
            cache_key: None,
            last_key: None,
            bg_color: vec![0; color_len],
            bg_inv_z: vec![0.0; n],
            bg_label: vec![0; n],
            screen: Vec::new(),
            color: vec![0; color_len],
            inv_z: vec![0.0; n],
            label: vec![0; n],
            dirty: None,
            out_color: vec![0; color_len],
            depth_mm: if depth.is_some() {
                vec![0; n]
            } else {
                Vec::new()
            },
            held_depth_mm: Vec::new(),
            held_label: Vec::new(),
            bg_fresh: true,
            bg_depth_z: Vec::new(),
            bg_depth_sigma: Vec::new(),
            projected: Vec::new(),
            frag_triangle: Vec::new(),
            frag_weights: Vec::new(),
            object_pixels: Vec::new(),
            world_from_view: Isometry3::identity(),
            jpeg: None,
        }
    }

    /// Grows the dirty rectangle by the bounding box of the vertices just projected.
    fn mark_dirty(&mut self) {
        let (w, h) = (self.intr.width as usize, self.intr.height as usize);
        if let Some(r) = Rect::of_vertices(&self.projected, w, h) {
            self.dirty = Some(Rect::union(self.dirty, r));
        }
    }
}

/// Per-camera bookkeeping: which views make up its streams.
#[derive(Debug)]
struct CameraSlot {
    camera: Camera,
    color_view: usize,
    depth_view: Option<usize>,
    blend: Vec<DisplayedTimecode>,
}

/// Reused per-frame geometry buffers.
#[derive(Debug, Default)]
struct Scratch {
    normals: Vec<[f32; 3]>,
    stick_vertices: Vec<Point3<f64>>,
    stick_normals: Vec<[f32; 3]>,
    stick_triangles: Vec<[u32; 3]>,
    /// The object flattened onto the table along the key light (planar projected shadow).
    shadow_vertices: Vec<Point3<f64>>,
    /// The triangles that cast it.
    shadow_triangles: Vec<[u32; 3]>,
}

/// Cache of screen textures by displayed value.
#[derive(Debug)]
struct ScreenTextureCache {
    entries: Vec<(ShownValue, u64, ScreenTexture)>,
    clock: u64,
}

impl ScreenTextureCache {
    fn get(&mut self, value: ShownValue, w: usize, h: usize) -> usize {
        self.clock += 1;
        if let Some(i) = self
            .entries
            .iter()
            .position(|e| e.0 == value && e.2.width == w && e.2.height == h)
        {
            self.entries[i].1 = self.clock;
            return i;
        }
        let slot = if self.entries.len() < 8 {
            self.entries
                .push((value, self.clock, ScreenTexture::new(w, h)));
            self.entries.len() - 1
        } else {
            let (i, _) = self
                .entries
                .iter()
                .enumerate()
                .min_by_key(|(_, e)| e.1)
                .expect("cache is not empty");
            if self.entries[i].2.width != w || self.entries[i].2.height != h {
                self.entries[i].2 = ScreenTexture::new(w, h);
            }
            i
        };
        self.entries[slot].0 = value;
        self.entries[slot].1 = self.clock;
        self.entries[slot].2.draw(&value);
        slot
    }
}

/// A rendered colour image, borrowed from the renderer until its next render call.
#[derive(Debug, Clone, Copy)]
pub struct ColorFrame<'a> {
    /// Intrinsics of the image.
    pub intrinsics: &'a Intrinsics,
    /// The image, rgb8, row-major, `width * height * 3` bytes.
    pub rgb8: &'a [u8],
    /// Ground-truth label per pixel (`LABEL_*`). For the D405, whose colour and depth share one
    /// imager, `LABEL_GRAZING` may be or-ed in: mask it off to compare labels.
    pub labels: &'a [u8],
    /// The colour optical frame in the world during the exposure.
    pub world_from_camera: Isometry3<f64>,
    /// Exposure start, LTC ns.
    pub exposure_start_ltc_ns: i64,
    /// Exposure end, LTC ns.
    pub exposure_end_ltc_ns: i64,
    /// The timecodes the sync screen showed during the exposure and their weights (the image
    /// shows exactly this blend).
    pub screen_blend: &'a [DisplayedTimecode],
}

/// A rendered depth image, borrowed from the renderer until its next render call.
#[derive(Debug, Clone, Copy)]
pub struct DepthFrame<'a> {
    /// Intrinsics of the image.
    pub intrinsics: &'a Intrinsics,
    /// Depth along the optical axis, millimetres, 0 = no return; row-major.
    pub depth_mm: &'a [u16],
    /// Ground-truth label per pixel (`LABEL_*`, with `LABEL_GRAZING` or-ed in).
    pub labels: &'a [u8],
    /// The depth optical frame in the world during the exposure.
    pub world_from_camera: Isometry3<f64>,
    /// Exposure start, LTC ns.
    pub exposure_start_ltc_ns: i64,
    /// Exposure end, LTC ns.
    pub exposure_end_ltc_ns: i64,
}

impl DepthFrame<'_> {
    /// The depth image as a `16UC1` message carries it: little-endian `u16`s, row-major.
    pub fn le_bytes(&self) -> Vec<u8> {
        let mut data = vec![0u8; 2 * self.depth_mm.len()];
        for (o, d) in data.chunks_exact_mut(2).zip(self.depth_mm) {
            o.copy_from_slice(&d.to_le_bytes());
        }
        data
    }
}

/// The streams of one camera rendered by one call.
#[derive(Debug, Clone, Copy)]
pub struct CameraFrame<'a> {
    /// Which camera.
    pub camera: CameraId,
    /// The colour image, if requested.
    pub color: Option<ColorFrame<'a>>,
    /// The depth image, if requested and the camera has depth.
    pub depth: Option<DepthFrame<'a>>,
}

/// The camera renderer for one session: owns the cameras, cached backgrounds and reused buffers.
#[derive(Debug)]
pub struct LabRenderer {
    config: RenderConfig,
    env: Environment,
    tone: ToneCurve,
    noise: std::sync::Arc<NoiseField>,
    slots: Vec<CameraSlot>,
    views: Vec<View>,
    /// Texture coordinates per object vertex: template (rest) positions, metres.
    object_uvw: Vec<[f32; 3]>,
    /// The template's triangles if it is a closed, consistently oriented surface (so its shadow
    /// is cast by the triangles that face the light alone), else empty.
    closed_triangles: Vec<[u32; 3]>,
    /// Shade the object per fragment as it is rasterized instead of once per pixel afterwards:
    /// the same pixels, slower; the reference the tests compare against.
    per_fragment_shading: bool,
    scratch: Scratch,
    textures: ScreenTextureCache,
    profile: Option<Profiler>,
}

impl LabRenderer {
    /// A renderer for `cameras` in `layout`. `object_template` is the undeformed object mesh in its
    /// template frame: its vertex positions are the texture coordinates, so every deformed mesh
    /// rendered later must have the same vertex count.
    pub fn new(
        cameras: Vec<Camera>,
        layout: &SceneLayout,
        object_template: &TriMesh,
        config: RenderConfig,
    ) -> Result<Self, SimError> {
        let mut slots = Vec::with_capacity(cameras.len());
        let mut views = Vec::new();
        for camera in cameras {
            camera.validate()?;
            if slots.iter().any(|s: &CameraSlot| s.camera.id == camera.id) {
                return Err(SimError::InvalidConfig {
                    field: "render cameras",
                    value: camera.id.as_str().to_string(),
                    message: "camera listed twice".to_string(),
                });
            }
            let color_view = views.len();
            let shared = camera.depth.as_ref().is_some_and(|d| {
                d.intrinsics == camera.color && d.color_from_depth == Isometry3::identity()
            });
            let depth_view = match camera.depth {
                Some(d) if shared => {
                    views.push(View::new(
                        camera.color,
                        true,
                        Some(d),
                        Isometry3::identity(),
                    ));
                    Some(color_view)
                }
                Some(d) => {
                    views.push(View::new(camera.color, true, None, Isometry3::identity()));
                    views.push(View::new(d.intrinsics, false, Some(d), d.color_from_depth));
                    Some(color_view + 1)
                }
                None => {
                    views.push(View::new(camera.color, true, None, Isometry3::identity()));
                    None
                }
            };
            slots.push(CameraSlot {
                camera,
                color_view,
                depth_view,
                blend: Vec::with_capacity(8),
            });
        }
        let object_uvw = object_template
            .vertices
            .iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect();
        Ok(LabRenderer {
            noise: shared(
                &NOISE_FIELDS,
                (config.seed, config.color_noise_sigma_dn.to_bits()),
                || NoiseField::new(config.seed, config.color_noise_sigma_dn),
            ),
            env: Environment::new(layout.table, layout.screen, config.seed),
            tone: ToneCurve::new(),
            config,
            slots,
            views,
            object_uvw,
            closed_triangles: if object_template.is_closed_manifold() {
                object_template.triangles.clone()
            } else {
                Vec::new()
            },
            per_fragment_shading: false,
            scratch: Scratch::default(),
            textures: ScreenTextureCache {
                entries: Vec::new(),
                clock: 0,
            },
            profile: None,
        })
    }

    /// The default six-camera rig rendering a simulated session: the session's layout and object
    /// template, and the exposures of its clock model.
    pub fn for_world(world: &World, config: RenderConfig) -> Result<Self, SimError> {
        let clocks = &world.config().clocks;
        let mut rig = default_rig(world.layout())?;
        for camera in &mut rig {
            let exposure = match camera.id {
                c if c.is_kinect() => clocks.kinect_color_exposure_ns,
                c if c.is_d405() => clocks.d405_exposure_ns,
                _ => clocks.mvs_exposure_ns,
            };
            camera.exposure_ns = u64::try_from(exposure).map_err(|_| SimError::InvalidConfig {
                field: "clocks exposure_ns",
                value: exposure.to_string(),
                message: format!("negative exposure for {}", camera.id.as_str()),
            })?;
        }
        Self::new(rig, world.layout(), world.template(), config)
    }

    /// The cameras, in the order given to [`LabRenderer::new`].
    pub fn cameras(&self) -> impl Iterator<Item = &Camera> {
        self.slots.iter().map(|s| &s.camera)
    }

    /// One camera by id.
    pub fn camera(&self, id: CameraId) -> Option<&Camera> {
        self.slots
            .iter()
            .find(|s| s.camera.id == id)
            .map(|s| &s.camera)
    }

    /// The renderer's options.
    pub fn config(&self) -> &RenderConfig {
        &self.config
    }

    /// Times every render call's phases ([`RenderPhase`]) from now on, or stops. Default off.
    pub fn set_profiling(&mut self, on: bool) {
        self.profile = on.then(|| Profiler {
            times: PhaseTimes::default(),
            last: Instant::now(),
        });
    }

    /// The phase times accumulated since profiling was switched on or last taken (all zero when
    /// profiling is off), and restarts the count.
    pub fn take_profile(&mut self) -> PhaseTimes {
        match &mut self.profile {
            Some(p) => std::mem::take(&mut p.times),
            None => PhaseTimes::default(),
        }
    }

    /// Renders all streams of `camera` (colour, and depth where it has one) observing `world`,
    /// with exposures of the camera's `exposure_ns` starting at `exposure_start_ltc_ns`. Suits
    /// the D405, whose colour and depth come from one imager at one instant.
    pub fn render(
        &mut self,
        camera: CameraId,
        world: &WorldState,
        exposure_start_ltc_ns: i64,
    ) -> Result<CameraFrame<'_>, SimError> {
        let exposure_ns = self
            .camera(camera)
            .ok_or_else(|| SimError::UnknownCamera(camera.as_str().to_string()))?
            .exposure_ns as i64;
        self.render_streams(
            camera,
            true,
            true,
            world,
            exposure_start_ltc_ns,
            exposure_start_ltc_ns + exposure_ns,
        )
    }

    /// Renders one stream of `camera` observing `world` (which the caller samples at the
    /// exposure's middle) for the exposure window `[exposure_start_ltc_ns, exposure_end_ltc_ns)`.
    /// The other stream of the returned frame is `None`.
    pub fn render_stream(
        &mut self,
        camera: CameraId,
        stream: StreamKind,
        world: &WorldState,
        exposure_start_ltc_ns: i64,
        exposure_end_ltc_ns: i64,
    ) -> Result<CameraFrame<'_>, SimError> {
        let color = stream == StreamKind::Color;
        self.render_streams(
            camera,
            color,
            !color,
            world,
            exposure_start_ltc_ns,
            exposure_end_ltc_ns,
        )
    }

    fn render_streams(
        &mut self,
        camera: CameraId,
        want_color: bool,
        want_depth: bool,
        world: &WorldState,
        exposure_start_ltc_ns: i64,
        exposure_end: i64,
    ) -> Result<CameraFrame<'_>, SimError> {
        let (slot, world_from_color) = self.render_views(
            camera,
            want_color,
            want_depth,
            world,
            exposure_start_ltc_ns,
            exposure_end,
        )?;
        let window = (exposure_start_ltc_ns, exposure_end);
        Ok(self.frame_of(
            slot,
            want_color.then_some(window),
            want_depth.then_some(window),
            world_from_color,
        ))
    }

    /// The frame of slot `slot` from the views' current buffers: colour if `color` (its exposure
    /// window) is given, depth if `depth` is and the camera has depth.
    fn frame_of(
        &self,
        slot: usize,
        color: Option<(i64, i64)>,
        depth: Option<(i64, i64)>,
        world_from_color: Isometry3<f64>,
    ) -> CameraFrame<'_> {
        let slot = &self.slots[slot];
        let color = color.map(|(start, end)| {
            let v = &self.views[slot.color_view];
            ColorFrame {
                intrinsics: &v.intr,
                rgb8: &v.out_color,
                labels: &v.label,
                world_from_camera: world_from_color,
                exposure_start_ltc_ns: start,
                exposure_end_ltc_ns: end,
                screen_blend: &slot.blend,
            }
        });
        let depth = slot.depth_view.zip(depth).map(|(d, (start, end))| {
            let v = &self.views[d];
            DepthFrame {
                intrinsics: &v.intr,
                depth_mm: &v.depth_mm,
                labels: &v.label,
                world_from_camera: v.world_from_view,
                exposure_start_ltc_ns: start,
                exposure_end_ltc_ns: end,
            }
        });
        CameraFrame {
            camera: slot.camera.id,
            color,
            depth,
        }
    }

    /// Renders the requested streams of `camera` into its views; returns the camera's slot and
    /// its colour optical frame in the world.
    fn render_views(
        &mut self,
        camera: CameraId,
        want_color: bool,
        want_depth: bool,
        world: &WorldState,
        exposure_start_ltc_ns: i64,
        exposure_end: i64,
    ) -> Result<(usize, Isometry3<f64>), SimError> {
        let slot_index = self
            .slots
            .iter()
            .position(|s| s.camera.id == camera)
            .ok_or_else(|| SimError::UnknownCamera(camera.as_str().to_string()))?;
        if want_depth && !want_color && self.slots[slot_index].depth_view.is_none() {
            return Err(SimError::InvalidConfig {
                field: "render stream",
                value: format!("{}/depth", camera.as_str()),
                message: "this camera has no depth stream".to_string(),
            });
        }
        if world.object_mesh_world.vertices.len() != self.object_uvw.len() {
            return Err(SimError::Mesh {
                name: "object_mesh_world".to_string(),
                message: format!(
                    "has {} vertices, the renderer's object template has {}",
                    world.object_mesh_world.vertices.len(),
                    self.object_uvw.len()
                ),
            });
        }
        if let Some(t) = world
            .object_mesh_world
            .triangles
            .iter()
            .flatten()
            .find(|&&i| i as usize >= self.object_uvw.len())
        {
            return Err(SimError::Mesh {
                name: "object_mesh_world".to_string(),
                message: format!(
                    "triangle index {t} out of range ({} vertices)",
                    self.object_uvw.len()
                ),
            });
        }
        let ee = match (
            &world.robot,
            self.slots[slot_index].camera.mount.is_moving(),
        ) {
            (Some(r), _) => r.ee_pose,
            (None, false) => Isometry3::identity(),
            (None, true) => {
                return Err(SimError::InvalidConfig {
                    field: "render world.robot",
                    value: "None".to_string(),
                    message: format!(
                        "camera {} rides on the end effector but the world has no robot",
                        camera.as_str()
                    ),
                });
            }
        };
        prof_start(&mut self.profile);
        if world.table != self.env.table || world.screen != self.env.screen {
            self.env = Environment::new(world.table, world.screen, self.config.seed);
        }
        {
            let slot = &mut self.slots[slot_index];
            self.config.screen_timing.exposure_blend_into(
                exposure_start_ltc_ns,
                exposure_end,
                &mut slot.blend,
            )?;
        }
        // Normals, the shadow and the stick only shade colour: a depth-only pass (a Kinect's
        // depth exposure) needs none of them.
        let colour_pass = {
            let slot = &self.slots[slot_index];
            want_color || (want_depth && slot.depth_view == Some(slot.color_view))
        };
        if colour_pass {
            compute_vertex_normals(&world.object_mesh_world, &mut self.scratch.normals);
            let closed = !self.closed_triangles.is_empty()
                && world.object_mesh_world.triangles == self.closed_triangles;
            flatten_shadow(
                &world.object_mesh_world,
                world.table.top_z_m,
                closed,
                &mut self.scratch.shadow_triangles,
                &mut self.scratch.shadow_vertices,
            );
            if let Some(robot) = &world.robot {
                build_stick(&robot.stick, &mut self.scratch);
            } else {
                self.scratch.stick_vertices.clear();
                self.scratch.stick_triangles.clear();
            }
        }
        let world_from_color = self.slots[slot_index].camera.world_from_color(&ee);
        let frame_key = mix64(
            self.config.seed ^ mix64((slot_index as u64) << 56 ^ exposure_start_ltc_ns as u64),
        );

        let color_view = self.slots[slot_index].color_view;
        let depth_view = self.slots[slot_index].depth_view;
        let shared = depth_view == Some(color_view);
        let view_ids = [
            (want_color || (shared && want_depth)).then_some(color_view),
            depth_view.filter(|&d| want_depth && d != color_view),
        ];
        for (k, vid) in view_ids.iter().enumerate() {
            let Some(vid) = *vid else { continue };
            let view = &mut self.views[vid];
            view.world_from_view = world_from_color * view.color_from_view;
            prof_mark(&mut self.profile, RenderPhase::Geometry);
            prepare_background(&self.env, &self.tone, view);
            prof_mark(&mut self.profile, RenderPhase::Background);
            if view.color_out {
                cast_shadow(view, &self.scratch);
                prof_mark(&mut self.profile, RenderPhase::Shadow);
            }
            rasterize_object(
                view,
                world,
                &self.object_uvw,
                &self.scratch,
                &self.tone,
                self.config.object_albedo,
                self.per_fragment_shading,
            );
            prof_mark(&mut self.profile, RenderPhase::Object);
            if view.color_out {
                let slot = &self.slots[slot_index];
                fill_screen(
                    view,
                    &slot.blend,
                    &mut self.textures,
                    self.env.tex_w,
                    self.env.tex_h,
                );
                prof_mark(&mut self.profile, RenderPhase::Screen);
                blend_stick(view, &self.scratch);
                prof_mark(&mut self.profile, RenderPhase::Stick);
                let offset = mix64(frame_key ^ 0xc0);
                match view.jpeg.as_mut() {
                    None => self
                        .noise
                        .add_color_noise(&view.color, &mut view.out_color, offset),
                    Some(j) => {
                        // Row by row: a row of the cached background draws one of the static
                        // patterns, any other the frame's noise, at the pixel's position.
                        let (w, h) = (view.intr.width as usize, view.intr.height as usize);
                        j.plan(w, h, view.cache_key.is_some(), view.dirty, frame_key);
                        for (row, slot) in j.slots.iter().enumerate() {
                            let a = 3 * w * 8 * row;
                            let b = (3 * w * (8 * row + 8)).min(3 * w * h);
                            let base = match slot {
                                Some(s) => JpegRows::pattern_offset(self.config.seed, vid, *s),
                                None => offset,
                            };
                            self.noise.add_color_noise(
                                &view.color[a..b],
                                &mut view.out_color[a..b],
                                base.wrapping_add(a as u64),
                            );
                        }
                    }
                }
                prof_mark(&mut self.profile, RenderPhase::ColorNoise);
            }
            if let Some(d) = view.depth {
                finalize_depth(
                    view,
                    &d,
                    &self.noise,
                    self.config.depth_noise,
                    mix64(frame_key ^ 0xde ^ k as u64),
                );
                prof_mark(&mut self.profile, RenderPhase::Depth);
            }
        }
        Ok((slot_index, world_from_color))
    }

    /// Frame `index` of `camera` as its device captures it in `world`: colour over the colour
    /// exposure, depth (where the camera has it) over the depth exposure, each of the world at
    /// its own mid-exposure. Returns the frame, both timings and the world at the colour
    /// mid-exposure.
    pub fn capture(
        &mut self,
        world: &World,
        camera: CameraId,
        index: u64,
    ) -> Result<Capture<'_>, SimError> {
        let parts = self.capture_views(world, camera, index)?;
        Ok(self.capture_of(parts))
    }

    /// [`LabRenderer::capture`] with the colour image also coded as the camera's on-board
    /// encoder delivers it, into `jpeg` (appended): the bytes
    /// [`crate::camera::encode_onboard_jpeg`] writes for the frame's colour image. From the
    /// first call on, the camera's colour view keeps the coded MCUs of its background (a fixed
    /// camera's) and copies them where a frame's pixels are the background's: each row of the
    /// background then shows one of [`STATIC_NOISE_PATTERNS`] noise patterns, drawn per frame,
    /// instead of noise of its own, which is what makes its coded MCUs recur.
    pub fn capture_jpeg(
        &mut self,
        world: &World,
        camera: CameraId,
        index: u64,
        jpeg: &mut Vec<u8>,
    ) -> Result<Capture<'_>, SimError> {
        let slot = self
            .slots
            .iter()
            .position(|s| s.camera.id == camera)
            .ok_or_else(|| SimError::UnknownCamera(camera.as_str().to_string()))?;
        let cv = self.slots[slot].color_view;
        if self.views[cv].jpeg.is_none() {
            // The background is cast again (and the screen's pixels found with it).
            self.views[cv].jpeg = Some(Box::default());
            self.views[cv].cache_key = None;
            self.views[cv].last_key = None;
        }
        let parts = self.capture_views(world, camera, index)?;
        prof_start(&mut self.profile);
        let view = &mut self.views[cv];
        let (w, h) = (view.intr.width, view.intr.height);
        let rows = view.jpeg.as_deref_mut().expect("set above");
        crate::jpeg::encode_rgb_422_cached(
            &view.out_color,
            w,
            h,
            crate::camera::ONBOARD_JPEG_QUALITY,
            jpeg,
            &crate::jpeg::RowPlan {
                slots: &rows.slots,
                dirty: &rows.dirty,
            },
            &mut rows.cache,
        )?;
        prof_mark(&mut self.profile, RenderPhase::Jpeg);
        Ok(self.capture_of(parts))
    }

    /// The on-board encoder's work for `camera` since the last call ([`LabRenderer::capture_jpeg`]),
    /// and the bytes of coded MCUs it keeps; `None` before the camera's first JPEG.
    pub fn take_jpeg_counts(
        &mut self,
        camera: CameraId,
    ) -> Option<(crate::jpeg::McuCacheCounts, usize)> {
        let slot = self.slots.iter().position(|s| s.camera.id == camera)?;
        let rows = self.views[self.slots[slot].color_view]
            .jpeg
            .as_deref_mut()?;
        Some((rows.cache.take_counts(), rows.cache.kept_bytes()))
    }

    /// Renders the views of frame `index` of `camera` ([`LabRenderer::capture`]).
    fn capture_views(
        &mut self,
        world: &World,
        camera: CameraId,
        index: u64,
    ) -> Result<CaptureParts, SimError> {
        let has_depth = self
            .camera(camera)
            .ok_or_else(|| SimError::UnknownCamera(camera.as_str().to_string()))?
            .depth
            .is_some();
        let color_timing = world.frame_timing(camera, StreamKind::Color, index)?;
        prof_start(&mut self.profile);
        let state = world.state_at(color_timing.mid_exposure_ltc_ns);
        prof_mark(&mut self.profile, RenderPhase::World);
        let window = |t: &FrameTiming| (t.exposure_start_ltc_ns, t.exposure_end_ltc_ns);
        let cw = window(&color_timing);
        let depth_timing = if has_depth {
            Some(world.frame_timing(camera, StreamKind::Depth, index)?)
        } else {
            None
        };
        let slot = self
            .slots
            .iter()
            .position(|s| s.camera.id == camera)
            .ok_or_else(|| SimError::UnknownCamera(camera.as_str().to_string()))?;
        let shared = self.slots[slot].depth_view == Some(self.slots[slot].color_view);
        let same_instant = depth_timing.is_some_and(|d| {
            window(&d) == cw && d.mid_exposure_ltc_ns == color_timing.mid_exposure_ltc_ns
        });
        let mut held = false;
        let world_from_color = match depth_timing {
            // One imager, one exposure (the D405): one render makes both images.
            Some(_) if shared && same_instant => {
                self.render_views(camera, true, true, &state, cw.0, cw.1)?.1
            }
            Some(dt) => {
                prof_start(&mut self.profile);
                let depth_state = world.state_at(dt.mid_exposure_ltc_ns);
                prof_mark(&mut self.profile, RenderPhase::World);
                let dw = window(&dt);
                if shared {
                    // One imager, two exposures: depth first, kept aside while colour renders.
                    self.render_views(camera, false, true, &depth_state, dw.0, dw.1)?;
                    let v = &mut self.views[self.slots[slot].color_view];
                    v.held_depth_mm.clone_from(&v.depth_mm);
                    v.held_label.clone_from(&v.label);
                    held = true;
                    self.render_views(camera, true, false, &state, cw.0, cw.1)?
                        .1
                } else {
                    let w = self
                        .render_views(camera, true, false, &state, cw.0, cw.1)?
                        .1;
                    self.render_views(camera, false, true, &depth_state, dw.0, dw.1)?;
                    w
                }
            }
            None => {
                self.render_views(camera, true, false, &state, cw.0, cw.1)?
                    .1
            }
        };
        Ok(CaptureParts {
            slot,
            color_window: cw,
            world_from_color,
            held,
            color_timing,
            depth_timing,
            state,
        })
    }

    /// The capture of rendered views.
    fn capture_of(&self, parts: CaptureParts) -> Capture<'_> {
        let window = |t: &FrameTiming| (t.exposure_start_ltc_ns, t.exposure_end_ltc_ns);
        let slot = parts.slot;
        let mut frame = self.frame_of(
            slot,
            Some(parts.color_window),
            parts.depth_timing.as_ref().map(window),
            parts.world_from_color,
        );
        if parts.held
            && let Some(d) = frame.depth.as_mut()
        {
            let v = &self.views[self.slots[slot].color_view];
            d.depth_mm = &v.held_depth_mm;
            d.labels = &v.held_label;
        }
        Capture {
            frame,
            color_timing: parts.color_timing,
            depth_timing: parts.depth_timing,
            state: parts.state,
        }
    }
}

/// What [`LabRenderer::capture_views`] rendered.
struct CaptureParts {
    slot: usize,
    color_window: (i64, i64),
    world_from_color: Isometry3<f64>,
    /// Whether the depth image is the held one (one imager, two exposures).
    held: bool,
    color_timing: FrameTiming,
    depth_timing: Option<FrameTiming>,
    state: WorldState,
}

/// One frame of a camera as its device captures it ([`LabRenderer::capture`]).
#[derive(Debug, Clone)]
pub struct Capture<'a> {
    /// The images (colour always; depth where the camera has it).
    pub frame: CameraFrame<'a>,
    /// Timing of the colour image.
    pub color_timing: FrameTiming,
    /// Timing of the depth image, where the camera has depth.
    pub depth_timing: Option<FrameTiming>,
    /// The world at the colour mid-exposure.
    pub state: WorldState,
}

/// Brings the view's working buffers back to its background: re-rendering the cached background
/// when the pose or the lab changed (every frame for a moving D405, never for a fixed camera), or
/// else restoring only the rectangle the previous frame drew into.
fn prepare_background(env: &Environment, tone: &ToneCurve, view: &mut View) {
    let grazing = view.depth.map(|d| d.min_incidence_cos as f32);
    let w = view.intr.width as usize;
    let key = (env.table, env.screen, view.world_from_view);
    let previous = view.last_key.replace(key);
    if view.cache_key.as_ref() != Some(&key) {
        view.bg_fresh = true;
        view.bg_depth_z.clear();
        view.bg_depth_sigma.clear();
        view.dirty = None;
        // Moving (an eye-in-hand D405 as the robot goes): the next frame sees another
        // background, so this one is not kept; it goes straight into the working buffers. The
        // first frame, or a camera that has stopped, keeps it for the frames that follow.
        let moving = previous.is_some_and(|p| p != key);
        let View {
            color,
            inv_z,
            label,
            bg_color,
            bg_inv_z,
            bg_label,
            screen,
            color_out,
            intr,
            world_from_view,
            ..
        } = view;
        let (c, z, l) = if moving {
            (color, inv_z, label)
        } else {
            (bg_color, bg_inv_z, bg_label)
        };
        render_background(
            env,
            tone,
            intr,
            world_from_view,
            grazing,
            color_out.then_some(&mut c[..]),
            z,
            l,
            screen,
        );
        if let Some(j) = view.jpeg.as_mut() {
            j.cache.clear();
            j.screen = view.screen.iter().fold(None, |r, p| {
                let (x, y) = (p.pixel as usize % w, p.pixel as usize / w);
                Some(Rect::union(
                    r,
                    Rect {
                        x0: x,
                        y0: y,
                        x1: x + 1,
                        y1: y + 1,
                    },
                ))
            });
        }
        if moving {
            view.cache_key = None;
            return;
        }
        view.cache_key = Some(key);
        if view.color_out {
            view.color.copy_from_slice(&view.bg_color);
        }
        view.inv_z.copy_from_slice(&view.bg_inv_z);
        view.label.copy_from_slice(&view.bg_label);
        return;
    }
    view.bg_fresh = false;
    if let Some(r) = view.dirty.take() {
        for y in r.y0..r.y1 {
            let (a, b) = (y * w + r.x0, y * w + r.x1);
            view.inv_z[a..b].copy_from_slice(&view.bg_inv_z[a..b]);
            view.label[a..b].copy_from_slice(&view.bg_label[a..b]);
            if view.color_out {
                view.color[3 * a..3 * b].copy_from_slice(&view.bg_color[3 * a..3 * b]);
            }
        }
    }
}

/// Area-weighted vertex normals into a reused buffer.
fn compute_vertex_normals(mesh: &TriMesh, out: &mut Vec<[f32; 3]>) {
    out.clear();
    out.resize(mesh.vertices.len(), [0.0; 3]);
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| mesh.vertices[i as usize]);
        let n = (b - a).cross(&(c - a));
        for &i in t {
            let o = &mut out[i as usize];
            o[0] += n.x as f32;
            o[1] += n.y as f32;
            o[2] += n.z as f32;
        }
    }
    for n in out.iter_mut() {
        *n = normalize3(*n);
    }
}

/// The stick as a tessellated open cylinder with a cap at the tip, world frame.
fn build_stick(stick: &StickState, s: &mut Scratch) {
    s.stick_vertices.clear();
    s.stick_normals.clear();
    s.stick_triangles.clear();
    let axis = stick.tip_world - stick.base_world;
    let len = axis.norm();
    if len <= 0.0 {
        return;
    }
    let z = axis / len;
    let helper = if z.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let x = z.cross(&helper).normalize();
    let y = z.cross(&x);
    for ring in 0..=STICK_RINGS {
        let c = stick.base_world + axis * (ring as f64 / STICK_RINGS as f64);
        for side in 0..STICK_SIDES {
            let a = side as f64 / STICK_SIDES as f64 * std::f64::consts::TAU;
            let n = x * a.cos() + y * a.sin();
            s.stick_vertices.push(c + n * stick.radius_m);
            s.stick_normals.push([n.x as f32, n.y as f32, n.z as f32]);
        }
    }
    let idx = |ring: usize, side: usize| (ring * STICK_SIDES + side % STICK_SIDES) as u32;
    for ring in 0..STICK_RINGS {
        for side in 0..STICK_SIDES {
            let (a, b) = (idx(ring, side), idx(ring, side + 1));
            let (c, d) = (idx(ring + 1, side), idx(ring + 1, side + 1));
            // Counter-clockwise seen from outside (normal = radial).
            s.stick_triangles.push([a, b, d]);
            s.stick_triangles.push([a, d, c]);
        }
    }
    let tip_center = s.stick_vertices.len() as u32;
    s.stick_vertices.push(stick.tip_world);
    s.stick_normals.push([z.x as f32, z.y as f32, z.z as f32]);
    for side in 0..STICK_SIDES {
        s.stick_triangles.push([
            idx(STICK_RINGS, side),
            idx(STICK_RINGS, side + 1),
            tip_center,
        ]);
    }
}

/// Projects the object's vertices onto the table plane along the key light (1 mm above it) and
/// lists the triangles that cast the shadow (those facing the light, for a closed surface).
fn flatten_shadow(
    mesh: &TriMesh,
    table_z: f64,
    closed: bool,
    triangles: &mut Vec<[u32; 3]>,
    out: &mut Vec<Point3<f64>>,
) {
    let l = LIGHTS[0].0;
    let l = Vector3::new(f64::from(l[0]), f64::from(l[1]), f64::from(l[2]));
    out.clear();
    out.extend(mesh.vertices.iter().map(|p| {
        let h = (p.z - table_z).max(0.0);
        let q = p - l * (h / l.z);
        Point3::new(q.x, q.y, table_z + 0.001)
    }));
    // Every ray of the key light through a closed surface enters it through a triangle that
    // faces the light, so those triangles alone cover the shadow (about half the triangles).
    triangles.clear();
    triangles.extend(mesh.triangles.iter().copied().filter(|t| {
        if !closed {
            return true;
        }
        let [a, b, c] = t.map(|i| mesh.vertices[i as usize]);
        (b - a).cross(&(c - a)).dot(&l) > 0.0
    }));
}

/// Darkens the table where the object blocks the key light (each pixel once; on the table only).
fn cast_shadow(view: &mut View, scratch: &Scratch) {
    let mut projected = std::mem::take(&mut view.projected);
    project_points(view, &scratch.shadow_vertices, &mut projected);
    view.projected = projected;
    view.mark_dirty();
    let projected = std::mem::take(&mut view.projected);
    let (w, h) = (view.intr.width as usize, view.intr.height as usize);
    // Key light blocked: the remaining light is ambient plus the fill light.
    let keep = (AMBIENT + LIGHTS[1].1 * LIGHTS[1].0[2])
        / (AMBIENT + LIGHTS[1].1 * LIGHTS[1].0[2] + LIGHTS[0].1 * LIGHTS[0].0[2]);
    // Output DN are gamma-encoded (2.2), so the linear ratio applies to DN as its 1/2.2 power.
    let keep = (keep.powf(1.0 / 2.2) * 256.0) as u16;
    let rect = Rect::of_vertices(&projected, w, h);
    let View {
        color,
        inv_z,
        label,
        ..
    } = view;
    for tri in &scratch.shadow_triangles {
        let v = tri.map(|i| projected[i as usize]);
        rasterize_triangle(w, h, &v, Cull::None, inv_z, false, |idx, _, _| {
            if label[idx] & !LABEL_GRAZING == LABEL_TABLE {
                label[idx] |= LABEL_SHADOWED;
                for c in &mut color[3 * idx..3 * idx + 3] {
                    *c = ((u16::from(*c) * keep) >> 8) as u8;
                }
            }
        });
    }
    if let Some(r) = rect {
        for y in r.y0..r.y1 {
            for l in &mut label[y * w + r.x0..y * w + r.x1] {
                if *l & LABEL_SHADOWED != 0 {
                    *l &= !LABEL_SHADOWED;
                }
            }
        }
    }
    view.projected = projected;
}

/// Camera-from-world as an `f32` rotation and translation.
fn cam_from_world_f32(world_from_cam: &Isometry3<f64>) -> ([[f32; 3]; 3], [f32; 3]) {
    let inv = world_from_cam.inverse();
    let m: Matrix3<f64> = *inv.rotation.to_rotation_matrix().matrix();
    let t = inv.translation.vector;
    (
        [0, 1, 2].map(|i| [0, 1, 2].map(|j| m[(i, j)] as f32)),
        [t.x as f32, t.y as f32, t.z as f32],
    )
}

/// Projects world points into the view (through its lens model) into `out`.
fn project_points(view: &View, points: &[Point3<f64>], out: &mut Vec<ScreenVertex>) {
    let inv = view.world_from_view.inverse();
    out.clear();
    for p in points {
        let pc = inv * p;
        if pc.z <= NEAR_M {
            out.push(ScreenVertex {
                x: 0.0,
                y: 0.0,
                inv_z: -1.0,
            });
            continue;
        }
        match view.intr.project(&pc) {
            Some(px) => out.push(ScreenVertex {
                x: px.x as f32,
                y: px.y as f32,
                inv_z: (1.0 / pc.z) as f32,
            }),
            None => out.push(ScreenVertex {
                x: 0.0,
                y: 0.0,
                inv_z: -1.0,
            }),
        }
    }
}

/// Rasterizes the object into the view: colour (shaded, textured) and labels with grazing flags.
fn rasterize_object(
    view: &mut View,
    world: &WorldState,
    uvw: &[[f32; 3]],
    scratch: &Scratch,
    tone: &ToneCurve,
    albedo: [f32; 3],
    per_fragment: bool,
) {
    let mesh = &world.object_mesh_world;
    let mut projected = std::mem::take(&mut view.projected);
    project_points(view, &mesh.vertices, &mut projected);
    view.projected = projected;
    view.mark_dirty();
    let projected = std::mem::take(&mut view.projected);
    let (w, h) = (view.intr.width as usize, view.intr.height as usize);
    let (rot, trans) = cam_from_world_f32(&view.world_from_view);
    let min_cos = view.depth.map(|d| d.min_incidence_cos as f32);
    let color_out = view.color_out;
    if color_out && view.frag_triangle.len() != w * h {
        view.frag_triangle = vec![0; w * h];
        view.frag_weights = vec![[0.0; 3]; w * h];
    }
    let normals = &scratch.normals;
    // The two cell albedos, encoded: the light cells and the darker cells' greener tint.
    let albedo_enc = [[1.0, 1.1, 1.0], [1.0, 0.9, 1.0]]
        .map(|m: [f32; 3]| [0, 1, 2].map(|c| tone.map((albedo[c] * m[c]).min(1.0))));
    let View {
        color,
        inv_z,
        label,
        frag_triangle,
        frag_weights,
        ..
    } = view;
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let [i0, i1, i2] = tri.map(|i| i as usize);
        let v = [projected[i0], projected[i1], projected[i2]];
        let mut tri_label = LABEL_OBJECT;
        if let Some(min_cos) = min_cos {
            let p = [i0, i1, i2].map(|i| {
                let q = mesh.vertices[i];
                let q = [q.x as f32, q.y as f32, q.z as f32];
                [0, 1, 2].map(|r| rot[r][0] * q[0] + rot[r][1] * q[1] + rot[r][2] * q[2] + trans[r])
            });
            let e1 = [p[1][0] - p[0][0], p[1][1] - p[0][1], p[1][2] - p[0][2]];
            let e2 = [p[2][0] - p[0][0], p[2][1] - p[0][1], p[2][2] - p[0][2]];
            let n = normalize3([
                e1[1] * e2[2] - e1[2] * e2[1],
                e1[2] * e2[0] - e1[0] * e2[2],
                e1[0] * e2[1] - e1[1] * e2[0],
            ]);
            let c = normalize3([0, 1, 2].map(|k| (p[0][k] + p[1][k] + p[2][k]) / 3.0));
            let cos = -(n[0] * c[0] + n[1] * c[1] + n[2] * c[2]);
            if cos < min_cos {
                tri_label |= LABEL_GRAZING;
            }
        }
        // Colour is shaded once per pixel afterwards, from the fragment that won (or, as the
        // tests' reference, per fragment as it arrives).
        if color_out && per_fragment {
            let (n0, n1, n2) = (normals[i0], normals[i1], normals[i2]);
            let (t0, t1, t2) = (uvw[i0], uvw[i1], uvw[i2]);
            rasterize_triangle(w, h, &v, Cull::Back, inv_z, true, |idx, b, _| {
                label[idx] = tri_label;
                let n = normalize3([0, 1, 2].map(|k| b[0] * n0[k] + b[1] * n1[k] + b[2] * n2[k]));
                let t = [0, 1, 2].map(|k| b[0] * t0[k] + b[1] * t1[k] + b[2] * t2[k]);
                let (parity, k) = object_texture(t);
                let enc = apply_gain(albedo_enc[parity], tone.gain(k * lambert(n)));
                color[3 * idx..3 * idx + 3].copy_from_slice(&enc);
            });
        } else if color_out {
            rasterize_triangle(w, h, &v, Cull::Back, inv_z, true, |idx, b, _| {
                label[idx] = tri_label;
                frag_triangle[idx] = t as u32;
                frag_weights[idx] = b;
            });
        } else {
            rasterize_triangle(w, h, &v, Cull::Back, inv_z, true, |idx, _, _| {
                label[idx] = tri_label;
            });
        }
    }
    if color_out && !per_fragment {
        // The object's pixels: inside its projection's box, labelled as the object.
        view.object_pixels.clear();
        if let Some(r) = Rect::of_vertices(&projected, w, h) {
            for y in r.y0..r.y1 {
                for x in r.x0..r.x1 {
                    let i = y * w + x;
                    if view.label[i] & !LABEL_GRAZING == LABEL_OBJECT {
                        view.object_pixels.push(i as u32);
                    }
                }
            }
        }
        // The two cell albedos, encoded: the light cells and the darker cells' greener tint.
        let albedo_enc = [[1.0, 1.1, 1.0], [1.0, 0.9, 1.0]]
            .map(|m: [f32; 3]| [0, 1, 2].map(|c| tone.map((albedo[c] * m[c]).min(1.0))));
        shade_object(
            view,
            &mesh.triangles,
            &scratch.normals,
            uvw,
            tone,
            &albedo_enc,
        );
    }
    view.projected = projected;
}

/// Shades the object's pixels of a colour view (`View::object_pixels`) from the fragments
/// [`rasterize_object`] kept: interpolated normal and template position, the surface texture and
/// the lights, as one fragment each, lane by lane so that it vectorises (compiled for AVX2 where
/// the processor has it; the same operations, so the same pixels).
fn shade_object(
    view: &mut View,
    triangles: &[[u32; 3]],
    normals: &[[f32; 3]],
    uvw: &[[f32; 3]],
    tone: &ToneCurve,
    albedo_enc: &[[u8; 3]; 2],
) {
    #[cfg(target_arch = "x86_64")]
    if crate::simd::avx2() {
        // SAFETY: `simd::avx2` found AVX2, the one feature `shade_object_avx2` is compiled
        // for, on this processor.
        #[allow(unsafe_code)]
        unsafe {
            shade_object_avx2(view, triangles, normals, uvw, tone, albedo_enc)
        };
        return;
    }
    shade_object_impl(view, triangles, normals, uvw, tone, albedo_enc);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn shade_object_avx2(
    view: &mut View,
    triangles: &[[u32; 3]],
    normals: &[[f32; 3]],
    uvw: &[[f32; 3]],
    tone: &ToneCurve,
    albedo_enc: &[[u8; 3]; 2],
) {
    shade_object_impl(view, triangles, normals, uvw, tone, albedo_enc);
}

#[inline(always)]
fn shade_object_impl(
    view: &mut View,
    triangles: &[[u32; 3]],
    normals: &[[f32; 3]],
    uvw: &[[f32; 3]],
    tone: &ToneCurve,
    albedo_enc: &[[u8; 3]; 2],
) {
    let View {
        color,
        frag_triangle,
        frag_weights,
        object_pixels,
        ..
    } = view;
    for chunk in object_pixels.chunks(LANES) {
        // Gather: the interpolated normal and template position of each pixel's fragment.
        let mut n = [[0.0f32; LANES]; 3];
        let mut t = [[0.0f32; LANES]; 3];
        for (i, &p) in chunk.iter().enumerate() {
            let p = p as usize;
            let [i0, i1, i2] = triangles[frag_triangle[p] as usize].map(|i| i as usize);
            let b = frag_weights[p];
            let (n0, n1, n2) = (normals[i0], normals[i1], normals[i2]);
            let (t0, t1, t2) = (uvw[i0], uvw[i1], uvw[i2]);
            for k in 0..3 {
                n[k][i] = b[0] * n0[k] + b[1] * n1[k] + b[2] * n2[k];
                t[k][i] = b[0] * t0[k] + b[1] * t1[k] + b[2] * t2[k];
            }
        }
        let mut parity = [0usize; LANES];
        let mut gain = [0usize; LANES];
        for i in 0..LANES {
            let nn = normalize3([n[0][i], n[1][i], n[2][i]]);
            let (par, k) = object_texture([t[0][i], t[1][i], t[2][i]]);
            parity[i] = par;
            gain[i] = ToneCurve::gain_index(k * lambert(nn));
        }
        for (i, &p) in chunk.iter().enumerate() {
            let enc = apply_gain(albedo_enc[parity[i]], tone.gain[gain[i]]);
            let p = 3 * p as usize;
            color[p..p + 3].copy_from_slice(&enc);
        }
    }
}

/// Procedural surface texture in template coordinates (metres): a 22 mm 3D checker of the albedo
/// and a darker, greener shade, each cell tinted slightly, with thin dark seams between cells.
/// Returns the cell parity (which of the two albedos) and the linear brightness factor.
#[inline]
fn object_texture(t: [f32; 3]) -> (usize, f32) {
    const INV_CELL: f32 = 1.0 / 0.022;
    let g = [t[0] * INV_CELL, t[1] * INV_CELL, t[2] * INV_CELL];
    let ci = [fast_floor(g[0]), fast_floor(g[1]), fast_floor(g[2])];
    let parity = ((ci[0] + ci[1] + ci[2]) & 1) as usize;
    let h = mix64(
        ((ci[0] as i64 as u64) << 42)
            ^ ((ci[1] as i64 as u64 & 0x1f_ffff) << 21)
            ^ (ci[2] as i64 as u64 & 0x1f_ffff),
    );
    let tint = 0.85 + 0.15 * ((h >> 40) as f32 / (1u64 << 24) as f32);
    let f = [
        g[0] - ci[0] as f32,
        g[1] - ci[1] as f32,
        g[2] - ci[2] as f32,
    ];
    let edge = f.iter().map(|&v| v.min(1.0 - v)).fold(1.0f32, f32::min);
    let seam = if edge < 0.05 { 0.55 } else { 1.0 };
    let k = if parity == 0 { 1.0 } else { 0.45 } * tint * seam;
    (parity, k)
}

/// Paints the sync screen's display area with the exposure-weighted blend of the shown values,
/// where the object does not cover it.
fn fill_screen(
    view: &mut View,
    blend: &[DisplayedTimecode],
    cache: &mut ScreenTextureCache,
    tex_w: usize,
    tex_h: usize,
) {
    if view.screen.is_empty() {
        return;
    }
    // Up to 8 blended textures (an exposure shorter than 8 refreshes); weights beyond that are
    // folded into the last one kept.
    let mut slots = [(0usize, 0.0f32); 8];
    let mut n = 0;
    for d in blend {
        if n < slots.len() {
            slots[n] = (cache.get(d.shown(), tex_w, tex_h), d.weight as f32);
            n += 1;
        } else {
            slots[n - 1].1 += d.weight as f32;
        }
    }
    let scale = 1.0 / (255.0 * (SCREEN_SUBSAMPLES * SCREEN_SUBSAMPLES) as f32);
    for sp in &view.screen {
        let idx = sp.pixel as usize;
        if view.label[idx] & !LABEL_GRAZING != LABEL_SCREEN_DISPLAY {
            continue;
        }
        let mut lum = 0.0f32;
        for &(tex, w) in &slots[..n] {
            let texels = &cache.entries[tex].2.texels;
            let sum: u32 = sp
                .texels
                .iter()
                .map(|&t| u32::from(texels[t as usize]))
                .sum();
            lum += w * sum as f32 * scale;
        }
        let dn = SCREEN_DARK_DN + lum * (SCREEN_BRIGHT_DN - SCREEN_DARK_DN);
        let v = (dn + 0.5).clamp(0.0, 255.0) as u8;
        view.color[3 * idx] = v;
        view.color[3 * idx + 1] = v;
        view.color[3 * idx + 2] = v;
    }
}

/// Blends the transparent acrylic stick over the colour image: faint in its middle, brighter
/// toward its silhouette (Fresnel), hidden where the object is in front. Writes no depth.
fn blend_stick(view: &mut View, scratch: &Scratch) {
    if scratch.stick_triangles.is_empty() {
        return;
    }
    let mut projected = std::mem::take(&mut view.projected);
    project_points(view, &scratch.stick_vertices, &mut projected);
    view.projected = projected;
    view.mark_dirty();
    let projected = std::mem::take(&mut view.projected);
    let eye = view.world_from_view.translation.vector;
    let (w, h) = (view.intr.width as usize, view.intr.height as usize);
    let View { color, inv_z, .. } = view;
    for tri in &scratch.stick_triangles {
        let [i0, i1, i2] = tri.map(|i| i as usize);
        let v = [projected[i0], projected[i1], projected[i2]];
        let cos = [i0, i1, i2].map(|i| {
            let p = scratch.stick_vertices[i];
            let d = normalize3([
                (eye.x - p.x) as f32,
                (eye.y - p.y) as f32,
                (eye.z - p.z) as f32,
            ]);
            let n = scratch.stick_normals[i];
            (n[0] * d[0] + n[1] * d[1] + n[2] * d[2]).abs()
        });
        rasterize_triangle(w, h, &v, Cull::Back, inv_z, false, |idx, b, _| {
            let c = (b[0] * cos[0] + b[1] * cos[1] + b[2] * cos[2]).clamp(0.0, 1.0);
            let rim = (1.0 - c).powi(3);
            let alpha = 0.06 + 0.5 * rim;
            let tint = [225.0, 235.0, 240.0];
            for k in 0..3 {
                let o = f32::from(color[3 * idx + k]);
                color[3 * idx + k] = (o + (tint[k] - o) * alpha + 0.5) as u8;
            }
        });
    }
    view.projected = projected;
}

/// Turns the view's inverse-depth buffer into the sensor's depth image: invalid at grazing
/// incidence, at depth edges and outside the range; range-dependent Gaussian noise; millimetres.
fn finalize_depth(
    view: &mut View,
    d: &DepthSensor,
    noise: &NoiseField,
    with_noise: bool,
    key: u64,
) {
    let (w, h) = (view.intr.width as usize, view.intr.height as usize);
    let (s0, s2) = (d.noise_sigma_0_m as f32, d.noise_sigma_z2_per_m as f32);
    let offset = (key >> 11) as usize;
    let model = DepthModel::of(d);
    // Where the background was not re-rendered, everything outside the rectangle drawn into
    // this frame (widened by the pixel whose flying-pixel test sees into it) is the background,
    // whose valid depths and noise sigmas are worked out once: those pixels only get fresh
    // noise. Bit for bit what the per-pixel model gives.
    let fast = if view.bg_fresh {
        None
    } else {
        if view.bg_depth_z.len() != w * h {
            let (mut z_out, mut sig_out) = (vec![0.0f32; w * h], vec![0.0f32; w * h]);
            for y in 0..h {
                for x in 0..w {
                    let i = y * w + x;
                    if let Some(z) = model.valid_z(&view.bg_inv_z, &view.bg_label, w, h, x, y) {
                        z_out[i] = z;
                        sig_out[i] = s0 + s2 * z * z;
                    }
                }
            }
            view.bg_depth_z = z_out;
            view.bg_depth_sigma = sig_out;
        }
        Some(view.dirty.map(|r| Rect {
            x0: r.x0.saturating_sub(1),
            y0: r.y0.saturating_sub(1),
            x1: (r.x1 + 1).min(w),
            y1: (r.y1 + 1).min(h),
        }))
    };
    let inv_z = &view.inv_z;
    let label = &view.label;
    let out = &mut view.depth_mm;
    let noise_at = |i: usize| {
        if with_noise {
            noise.normal(offset.wrapping_add(i))
        } else {
            0.0
        }
    };
    let mut row_normals = vec![0.0f32; w];
    let mut full = |out: &mut [u16], y: usize, xs: std::ops::Range<usize>| {
        let pixel = |out: &mut [u16], x: usize| {
            let i = y * w + x;
            out[i] = match model.valid_z(inv_z, label, w, h, x, y) {
                Some(z) => depth_mm(z, s0 + s2 * z * z, noise_at(i), with_noise),
                None => 0,
            };
        };
        // Inside the image (every pixel has four neighbours) lane by lane, at the borders
        // one by one.
        let inner = xs.start.max(1)..xs.end.min(w - 1);
        if y == 0 || y + 1 == h || inner.is_empty() {
            xs.for_each(|x| pixel(out, x));
            return;
        }
        (xs.start..inner.start).for_each(|x| pixel(out, x));
        let (a, n) = (y * w + inner.start, inner.len());
        let normals = &mut row_normals[..n];
        if with_noise {
            let (n0, n1) = noise.normals(offset.wrapping_add(a), n);
            normals[..n0.len()].copy_from_slice(n0);
            normals[n0.len()..].copy_from_slice(n1);
        } else {
            normals.fill(0.0);
        }
        depth_lanes(
            &model,
            (s0, s2, with_noise),
            [
                &inv_z[a - w..a - w + n],
                &inv_z[a - 1..a - 1 + n],
                &inv_z[a..a + n],
                &inv_z[a + 1..a + 1 + n],
                &inv_z[a + w..a + w + n],
            ],
            &label[a..a + n],
            normals,
            &mut out[a..a + n],
        );
        (inner.end..xs.end).for_each(|x| pixel(out, x));
    };
    match fast {
        None => {
            for y in 0..h {
                full(out, y, 0..w);
            }
        }
        Some(rect) => {
            let (bz, bs) = (&view.bg_depth_z, &view.bg_depth_sigma);
            let cached = |out: &mut [u16], y: usize, xs: std::ops::Range<usize>| {
                let (a, b) = (y * w + xs.start, y * w + xs.end);
                if !with_noise {
                    for (o, &z) in out[a..b].iter_mut().zip(&bz[a..b]) {
                        *o = if z > 0.0 {
                            depth_mm(z, 0.0, 0.0, false)
                        } else {
                            0
                        };
                    }
                    return;
                }
                let (n0, n1) = noise.normals(offset.wrapping_add(a), b - a);
                let split = a + n0.len();
                for (run, normals) in [(a..split, n0), (split..b, n1)] {
                    for (((o, &z), &sigma), &n) in out[run.clone()]
                        .iter_mut()
                        .zip(&bz[run.clone()])
                        .zip(&bs[run])
                        .zip(normals)
                    {
                        *o = if z > 0.0 {
                            depth_mm(z, sigma, n, true)
                        } else {
                            0
                        };
                    }
                }
            };
            for y in 0..h {
                match rect {
                    Some(r) if (r.y0..r.y1).contains(&y) => {
                        cached(out, y, 0..r.x0);
                        full(out, y, r.x0..r.x1);
                        cached(out, y, r.x1..w);
                    }
                    _ => cached(out, y, 0..w),
                }
            }
        }
    }
}

/// Depths of a run of pixels inside the image (each with four neighbours) by the per-pixel model
/// ([`DepthModel::valid_z`], [`depth_mm`]): compiled for AVX2 where the processor has it (the
/// same arithmetic in wider registers, so the same values), else for the baseline.
/// `rows` are the inverse depths above, left of, at, right of and below the run's pixels.
fn depth_lanes(
    model: &DepthModel,
    noise: (f32, f32, bool),
    rows: [&[f32]; 5],
    label: &[u8],
    normals: &[f32],
    out: &mut [u16],
) {
    #[cfg(target_arch = "x86_64")]
    if crate::simd::avx2() {
        // SAFETY: `simd::avx2` found AVX2, the one feature `depth_lanes_avx2` is compiled for,
        // on this processor.
        #[allow(unsafe_code)]
        unsafe {
            depth_lanes_avx2(model, noise, rows, label, normals, out)
        };
        return;
    }
    depth_lanes_impl(model, noise, rows, label, normals, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn depth_lanes_avx2(
    model: &DepthModel,
    noise: (f32, f32, bool),
    rows: [&[f32]; 5],
    label: &[u8],
    normals: &[f32],
    out: &mut [u16],
) {
    depth_lanes_impl(model, noise, rows, label, normals, out);
}

/// [`depth_lanes`]: every condition of [`DepthModel::valid_z`] evaluated for every pixel and
/// combined without branches, the depth computed for all and kept where they hold.
#[inline(always)]
fn depth_lanes_impl(
    model: &DepthModel,
    (s0, s2, with_noise): (f32, f32, bool),
    [up, left, here, right, down]: [&[f32]; 5],
    label: &[u8],
    normals: &[f32],
    out: &mut [u16],
) {
    let n = out.len();
    let (up, left, here, right, down) = (&up[..n], &left[..n], &here[..n], &right[..n], &down[..n]);
    let (label, normals) = (&label[..n], &normals[..n]);
    for x in 0..n {
        let iz = here[x];
        let jumps = |nb: f32| (iz - nb).abs() > model.jump * nb;
        let edge = jumps(left[x]) | jumps(right[x]) | jumps(up[x]) | jumps(down[x]);
        let z = 1.0 / iz;
        let valid = (label[x] & LABEL_GRAZING == 0)
            & (iz > 0.0)
            & (z >= model.min_z)
            & (z <= model.max_z)
            & !edge;
        let mm = depth_mm(z, s0 + s2 * z * z, normals[x], with_noise);
        out[x] = if valid { mm } else { 0 };
    }
}

/// A depth sensor's invalidation rules: range, grazing incidence, flying pixels.
#[derive(Debug, Clone, Copy)]
struct DepthModel {
    min_z: f32,
    max_z: f32,
    jump: f32,
}

impl DepthModel {
    fn of(d: &DepthSensor) -> Self {
        DepthModel {
            min_z: d.min_range_m as f32,
            max_z: d.max_range_m as f32,
            jump: d.edge_jump_fraction as f32,
        }
    }

    /// The depth of pixel `(x, y)` of an inverse-depth image, `None` where the sensor returns
    /// nothing: no surface, grazing incidence, out of range, or a depth edge.
    #[inline(always)]
    fn valid_z(
        &self,
        inv_z: &[f32],
        label: &[u8],
        w: usize,
        h: usize,
        x: usize,
        y: usize,
    ) -> Option<f32> {
        let i = y * w + x;
        let iz = inv_z[i];
        if label[i] & LABEL_GRAZING != 0 || iz <= 0.0 {
            return None;
        }
        let z = 1.0 / iz;
        if !(self.min_z..=self.max_z).contains(&z) {
            return None;
        }
        // Flying-pixel filter: a 4-neighbour n whose depth jumps by more than `jump * z`;
        // |1/a - 1/b| > jump / b  <=>  |b - a| > jump * a  for inverse depths a (n), b (here).
        let jumps = |n: usize| (iz - inv_z[n]).abs() > self.jump * inv_z[n];
        let edge = (x > 0 && jumps(i - 1))
            || (x + 1 < w && jumps(i + 1))
            || (y > 0 && jumps(i - w))
            || (y + 1 < h && jumps(i + w));
        (!edge).then_some(z)
    }
}

/// A valid depth `z` with its noise (`sigma` times a standard-normal sample), millimetres.
#[inline(always)]
fn depth_mm(z: f32, sigma: f32, normal: f32, with_noise: bool) -> u16 {
    let zn = if with_noise { z + sigma * normal } else { z };
    (zn * 1000.0 + 0.5).clamp(1.0, 65535.0) as u16
}

/// Achieved render rate of one camera.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraRenderRate {
    /// Which camera.
    pub camera: CameraId,
    /// Frames rendered (all streams of the camera per frame).
    pub frames: usize,
    /// Wall time spent rendering them, seconds.
    pub seconds: f64,
    /// CPU time of the rendering thread spent on them, seconds, where the OS reports it (Linux
    /// `/proc/thread-self/schedstat`); unlike wall time it does not count time lost to other
    /// processes on a loaded machine.
    pub cpu_seconds: Option<f64>,
    /// Achieved frames per wall-clock second.
    pub frames_per_s: f64,
    /// The rate the device streams at, Hz.
    pub required_hz: f64,
    /// `frames_per_s / required_hz` (>= 1: keeps up on one core).
    pub ratio: f64,
    /// The same ratio from CPU time, if available.
    pub cpu_ratio: Option<f64>,
}

/// Result of [`bench_render`].
#[derive(Debug, Clone, PartialEq)]
pub struct RenderBench {
    /// Per camera.
    pub cameras: Vec<CameraRenderRate>,
    /// Real-time ratio of all cameras together on one core (wall time):
    /// `1 / sum(required_hz / frames_per_s)` (>= 1: the whole rig renders in real time).
    pub all_cameras_ratio: f64,
    /// The same from CPU time, if available.
    pub all_cameras_cpu_ratio: Option<f64>,
}

/// Renders `frames_per_camera` frames of every camera of `renderer`, cycling through `worlds`
/// (world `k` observed by every camera's frame `k`, exposures starting at the world's LTC time),
/// and reports the achieved rates. The first frame of each camera (which builds its cached
/// background) is rendered before timing starts.
pub fn bench_render(
    renderer: &mut LabRenderer,
    worlds: &[WorldState],
    frames_per_camera: usize,
) -> Result<RenderBench, SimError> {
    if worlds.is_empty() || frames_per_camera == 0 {
        return Err(SimError::InvalidConfig {
            field: "bench_render",
            value: format!("{} worlds, {frames_per_camera} frames", worlds.len()),
            message: "needs at least one world state and one frame".to_string(),
        });
    }
    let ids: Vec<(CameraId, f64)> = renderer
        .cameras()
        .map(|c| (c.id, c.frame_rate_hz))
        .collect();
    for (id, _) in &ids {
        renderer.render(*id, &worlds[0], worlds[0].ltc_time_ns)?;
    }
    let mut seconds = vec![0.0f64; ids.len()];
    let mut cpu_ns = vec![Some(0u64); ids.len()];
    for k in 0..frames_per_camera {
        let world = &worlds[k % worlds.len()];
        for (j, (id, _)) in ids.iter().enumerate() {
            let cpu_start = flexrec_base::cpu::thread_cpu_ns();
            let start = Instant::now();
            let frame = renderer.render(*id, world, world.ltc_time_ns)?;
            std::hint::black_box(frame.color.map(|c| c.rgb8[0]));
            seconds[j] += start.elapsed().as_secs_f64();
            cpu_ns[j] = match (cpu_ns[j], cpu_start, flexrec_base::cpu::thread_cpu_ns()) {
                (Some(acc), Some(a), Some(b)) => Some(acc + b.saturating_sub(a)),
                _ => None,
            };
        }
    }
    let cameras: Vec<CameraRenderRate> = ids
        .iter()
        .zip(seconds.iter().zip(&cpu_ns))
        .map(|(&(camera, required_hz), (&s, &cpu))| {
            let frames_per_s = frames_per_camera as f64 / s.max(1e-12);
            let cpu_seconds = cpu.map(|ns| ns as f64 * 1e-9);
            CameraRenderRate {
                camera,
                frames: frames_per_camera,
                seconds: s,
                cpu_seconds,
                frames_per_s,
                required_hz,
                ratio: frames_per_s / required_hz,
                cpu_ratio: cpu_seconds
                    .map(|c| frames_per_camera as f64 / c.max(1e-12) / required_hz),
            }
        })
        .collect();
    let load: f64 = cameras.iter().map(|c| 1.0 / c.ratio).sum();
    let cpu_load: Option<f64> = cameras.iter().map(|c| c.cpu_ratio.map(|r| 1.0 / r)).sum();
    Ok(RenderBench {
        cameras,
        all_cameras_ratio: 1.0 / load,
        all_cameras_cpu_ratio: cpu_load.map(|l| 1.0 / l),
    })
}

/// [`bench_render`] on a simulated session: the default rig, `frames_per_camera` world states
/// spread evenly over the protocol (so the D405s move with the robot), exposures from the
/// session's clock model.
pub fn bench_world(
    world: &World,
    config: RenderConfig,
    frames_per_camera: usize,
) -> Result<RenderBench, SimError> {
    let mut renderer = LabRenderer::for_world(world, config)?;
    let start = world.protocol_start_ltc_ns();
    let span_ns = (world.protocol_duration_s() * 1e9) as i64;
    let n = frames_per_camera.max(1) as i64;
    let states: Vec<WorldState> = (0..n)
        .map(|k| world.state_at(start + span_ns * k / n))
        .collect();
    bench_render(&mut renderer, &states, frames_per_camera)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{capture_system_intrinsics, d405_depth_sensor, d405_intrinsics};
    use crate::scene::look_at_opencv;

    /// A rendered background: colour, inverse depth, labels and the number of screen pixels.
    type Background = (Vec<u8>, Vec<f32>, Vec<u8>, usize);

    /// Renders the background of `intr` at `world_from_cam` as the renderer does (by lanes) and
    /// pixel by pixel.
    fn both_ways(
        env: &Environment,
        intr: &Intrinsics,
        world_from_cam: &Isometry3<f64>,
        grazing: Option<f32>,
    ) -> [Background; 2] {
        let tone = ToneCurve::new();
        let n = intr.width as usize * intr.height as usize;
        [true, false].map(|lanes| {
            let (mut color, mut inv_z, mut label) = (vec![0u8; 3 * n], vec![0f32; n], vec![0u8; n]);
            let mut screen = Vec::new();
            if lanes {
                // As the renderer calls it: compiled for AVX2 where the processor has it.
                render_background(
                    env,
                    &tone,
                    intr,
                    world_from_cam,
                    grazing,
                    Some(&mut color),
                    &mut inv_z,
                    &mut label,
                    &mut screen,
                );
            } else {
                render_background_impl(
                    env,
                    &tone,
                    intr,
                    world_from_cam,
                    grazing,
                    Some(&mut color),
                    &mut inv_z,
                    &mut label,
                    &mut screen,
                    false,
                );
            }
            (color, inv_z, label, screen.len())
        })
    }

    #[test]
    fn the_background_by_lanes_equals_the_background_pixel_by_pixel() {
        let layout = SceneLayout::default();
        let env = Environment::new(layout.table, layout.screen, 11);
        let d405 = d405_intrinsics();
        let grazing = Some(d405_depth_sensor().min_incidence_cos as f32);
        let top = layout.table.top_z_m;
        // Eye-in-hand views around the object (table, floor, walls, the table's edge), a view
        // up at the ceiling, and a capture-system camera that sees the screen (its rows mix
        // lanes and pixel-by-pixel spans).
        let views = [
            (
                Point3::new(0.0, -0.35, top + 0.12),
                Point3::new(0.0, 0.0, top),
            ),
            (
                Point3::new(0.3, -0.2, top + 0.4),
                Point3::new(-0.2, 0.1, top),
            ),
            (
                Point3::new(-0.1, -0.5, top + 0.05),
                Point3::new(0.1, 0.6, top + 0.2),
            ),
            (
                Point3::new(0.9, 0.4, top + 0.3),
                Point3::new(1.6, 0.9, top - 0.4),
            ),
            (
                Point3::new(0.0, 0.0, top + 0.5),
                Point3::new(0.2, 0.1, top + 3.0),
            ),
        ];
        // In front of the panel (the display faces local -z), looking along its face: half of
        // it behind the camera.
        let sp = layout.screen.pose;
        let beside = sp * Point3::new(0.0, 0.0, -0.15);
        let along = sp * Point3::new(1.0, 0.0, -0.15);
        // Corners of the display in front of a camera at `pose`.
        let in_front = |pose: &Isometry3<f64>| {
            let c = pose.inverse();
            let s = &layout.screen;
            [(-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)]
                .iter()
                .filter(|(x, y)| {
                    (c * (s.pose * Point3::new(x * s.width_m, y * s.height_m, 0.0))).z > 0.0
                })
                .count()
        };
        let (mut compared, mut saw_screen) = (0, false);
        for (eye, target) in views {
            let pose = look_at_opencv(eye, target);
            let [a, b] = both_ways(&env, &d405, &pose, grazing);
            assert!(
                a == b,
                "lanes differ from pixels for the view from {eye} to {target}"
            );
            compared += 1;
        }
        let pose = look_at_opencv(beside, along);
        assert!(
            (1..=3).contains(&in_front(&pose)),
            "the view is to see part of the panel"
        );
        let [a, b] = both_ways(&env, &d405, &pose, grazing);
        assert!(a == b, "lanes differ from pixels beside the panel");
        assert!(
            a.3 > 0,
            "the view beside the panel sees none of its display"
        );
        for hint in &layout.cameras {
            let intr = capture_system_intrinsics();
            let [a, b] = both_ways(&env, &intr, &hint.world_from_camera, None);
            assert!(a == b, "lanes differ from pixels for {:?}", hint.camera);
            saw_screen |= a.3 > 0;
            compared += 1;
        }
        assert!(compared >= 10);
        assert!(saw_screen, "no view saw the screen's display");
    }

    #[test]
    fn a_closed_object_casts_the_same_shadow_from_its_light_facing_triangles_alone() {
        use crate::world::WorldConfig;
        let mut differing = 0usize;
        let mut total = 0usize;
        for object in ["sponge", "foam_dice"] {
            let world = World::new(WorldConfig::new(object)).unwrap();
            let mut culled = LabRenderer::for_world(&world, RenderConfig::default()).unwrap();
            assert!(
                !culled.closed_triangles.is_empty(),
                "{object}: the template is not closed"
            );
            let mut full = LabRenderer::for_world(&world, RenderConfig::default()).unwrap();
            full.closed_triangles.clear();
            for index in [0u64, 60, 110] {
                for id in CameraId::ALL {
                    let a = culled.capture(&world, id, index).unwrap();
                    let a = a.frame.color.unwrap();
                    let (rgb, labels) = (a.rgb8.to_vec(), a.labels.to_vec());
                    let b = full.capture(&world, id, index).unwrap();
                    let b = b.frame.color.unwrap();
                    assert!(
                        labels == b.labels,
                        "{object} {id} frame {index}: labels differ"
                    );
                    differing += rgb.iter().zip(b.rgb8).filter(|(x, y)| x != y).count();
                    total += rgb.len();
                }
            }
        }
        assert_eq!(differing, 0, "of {total} colour bytes");
    }

    #[test]
    fn the_object_shaded_once_per_pixel_equals_the_object_shaded_per_fragment() {
        use crate::world::WorldConfig;
        let mut object_pixels = 0usize;
        for object in ["sponge", "foam_dice"] {
            let world = World::new(WorldConfig::new(object)).unwrap();
            let mut deferred = LabRenderer::for_world(&world, RenderConfig::default()).unwrap();
            let mut reference = LabRenderer::for_world(&world, RenderConfig::default()).unwrap();
            reference.per_fragment_shading = true;
            for index in [0u64, 60, 110] {
                for id in CameraId::ALL {
                    let a = deferred.capture(&world, id, index).unwrap();
                    let a = a.frame.color.unwrap();
                    let (rgb, labels) = (a.rgb8.to_vec(), a.labels.to_vec());
                    let b = reference.capture(&world, id, index).unwrap();
                    let b = b.frame.color.unwrap();
                    assert!(
                        labels == b.labels,
                        "{object} {id} frame {index}: labels differ"
                    );
                    assert!(rgb == b.rgb8, "{object} {id} frame {index}: colour differs");
                    object_pixels += labels
                        .iter()
                        .filter(|&&l| l & !LABEL_GRAZING == LABEL_OBJECT)
                        .count();
                }
            }
        }
        assert!(
            object_pixels > 100_000,
            "{object_pixels} object pixels compared"
        );
    }

    #[test]
    fn depth_images_equal_the_depth_model_pixel_by_pixel() {
        use crate::world::WorldConfig;
        let world = World::new(WorldConfig::new("sponge")).unwrap();
        let config = RenderConfig::builder().depth_noise(false).build().unwrap();
        let mut r = LabRenderer::for_world(&world, config).unwrap();
        let mut valid = 0usize;
        for index in [0u64, 50, 100] {
            for id in CameraId::ALL.into_iter().filter(|id| id.has_depth()) {
                let cap = r.capture(&world, id, index).unwrap();
                let got = cap.frame.depth.unwrap().depth_mm.to_vec();
                let slot = r.slots.iter().find(|s| s.camera.id == id).unwrap();
                let view = &r.views[slot.depth_view.unwrap()];
                let model = DepthModel::of(&view.depth.unwrap());
                let (w, h) = (view.intr.width as usize, view.intr.height as usize);
                for y in 0..h {
                    for x in 0..w {
                        let want = model
                            .valid_z(&view.inv_z, &view.label, w, h, x, y)
                            .map_or(0, |z| depth_mm(z, 0.0, 0.0, false));
                        assert_eq!(got[y * w + x], want, "{id} frame {index} pixel ({x}, {y})");
                        valid += usize::from(want > 0);
                    }
                }
            }
        }
        assert!(valid > 1_000_000, "{valid} valid depths compared");
    }

    /// The JPEG cameras' frames through [`LabRenderer::capture_jpeg`] over a poke: each JPEG is
    /// byte for byte the plain encoder's of the frame's colour image (so the row plan is true to
    /// the pixels), and once the coded background is warm most MCUs are copied.
    #[test]
    fn capture_jpeg_writes_the_plain_encoders_bytes_and_reuses_the_background() {
        use crate::world::WorldConfig;
        let world = World::new(WorldConfig::new("sponge")).unwrap();
        let mut r = LabRenderer::for_world(&world, RenderConfig::default()).unwrap();
        let start = world.frame_count(CameraId::Kinect0) / 3;
        for id in [CameraId::Kinect0, CameraId::Mvs1] {
            let mut jpeg = Vec::new();
            let mut late = crate::jpeg::McuCacheCounts::default();
            for index in start..start + 80 {
                jpeg.clear();
                let cap = r.capture_jpeg(&world, id, index, &mut jpeg).unwrap();
                let color = cap.frame.color.unwrap();
                let mut plain = Vec::new();
                crate::camera::encode_onboard_jpeg(
                    color.rgb8,
                    color.intrinsics.width,
                    color.intrinsics.height,
                    &mut plain,
                )
                .unwrap();
                assert!(jpeg == plain, "{id} frame {index}: the JPEG differs");
                let (counts, _) = r.take_jpeg_counts(id).unwrap();
                if index >= start + 60 {
                    late.coded += counts.coded;
                    late.copied += counts.copied;
                }
            }
            let share = late.copied as f64 / (late.copied + late.coded) as f64;
            eprintln!("{id}: {:.1}% of the MCUs copied once warm", 100.0 * share);
            assert!(share > 0.6, "{id}: {:.1}% copied", 100.0 * share);
        }
    }

    /// Colour noise statistics of a fixed JPEG camera over consecutive frames: the static
    /// patterns of [`LabRenderer::capture_jpeg`] against fresh noise every frame
    /// ([`LabRenderer::capture`]). Per pixel and channel the noise has the same mean and sigma,
    /// neighbours stay uncorrelated, and a pixel's noise in consecutive frames correlates by
    /// about the chance that its row draws the same pattern (1 / 16) instead of not at all.
    #[test]
    fn static_noise_patterns_keep_the_noise_statistics_within_bounds() {
        use crate::world::WorldConfig;
        let world = World::new(WorldConfig::new("sponge")).unwrap();
        let id = CameraId::Mvs0;
        let start = world.frame_count(id) / 3;
        let frames = 24u64;
        let stats = |patterns: bool| {
            let mut r = LabRenderer::for_world(&world, RenderConfig::default()).unwrap();
            let cv = r
                .slots
                .iter()
                .find(|s| s.camera.id == id)
                .unwrap()
                .color_view;
            let mut jpeg = Vec::new();
            // Noise per sample, NaN where the clean value is near the ends (clamped noise).
            let mut noise: Vec<Vec<f32>> = Vec::new();
            for index in start..start + frames {
                if patterns {
                    r.capture_jpeg(&world, id, index, &mut jpeg).unwrap();
                } else {
                    r.capture(&world, id, index).unwrap();
                }
                let v = &r.views[cv];
                noise.push(
                    v.color
                        .iter()
                        .zip(&v.out_color)
                        .map(|(&c, &o)| {
                            if (16..240).contains(&c) {
                                f32::from(o) - f32::from(c)
                            } else {
                                f32::NAN
                            }
                        })
                        .collect(),
                );
            }
            let w3 = 3 * r.views[cv].intr.width as usize;
            let corr = |pairs: &mut dyn Iterator<Item = (f32, f32)>| {
                let (mut n, mut sab, mut saa, mut sbb) = (0f64, 0f64, 0f64, 0f64);
                for (a, b) in pairs.filter(|(a, b)| a.is_finite() && b.is_finite()) {
                    let (a, b) = (f64::from(a), f64::from(b));
                    n += 1.0;
                    sab += a * b;
                    saa += a * a;
                    sbb += b * b;
                }
                sab / (saa * sbb).sqrt().max(1e-12) * (n / n.max(1.0))
            };
            let all: Vec<f64> = noise
                .iter()
                .flatten()
                .filter(|v| v.is_finite())
                .map(|&v| f64::from(v))
                .collect();
            let mean = all.iter().sum::<f64>() / all.len() as f64;
            let sigma =
                (all.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / all.len() as f64).sqrt();
            let horizontal = corr(
                &mut noise
                    .iter()
                    .flat_map(|f| f.iter().zip(&f[3..]).map(|(&a, &b)| (a, b))),
            );
            let vertical = corr(
                &mut noise
                    .iter()
                    .flat_map(|f| f.iter().zip(&f[w3..]).map(|(&a, &b)| (a, b))),
            );
            let temporal = corr(
                &mut noise
                    .windows(2)
                    .flat_map(|p| p[0].iter().zip(&p[1]).map(|(&a, &b)| (a, b))),
            );
            (mean, sigma, horizontal, vertical, temporal)
        };
        let old = stats(false);
        let new = stats(true);
        eprintln!(
            "fresh noise: mean {:.4} sigma {:.4} corr x {:.4} y {:.4} t {:.4}",
            old.0, old.1, old.2, old.3, old.4
        );
        eprintln!(
            "patterns:    mean {:.4} sigma {:.4} corr x {:.4} y {:.4} t {:.4}",
            new.0, new.1, new.2, new.3, new.4
        );
        assert!(
            (new.0 - old.0).abs() < 0.02,
            "mean {} against {}",
            new.0,
            old.0
        );
        assert!(
            (new.1 - old.1).abs() < 0.02,
            "sigma {} against {}",
            new.1,
            old.1
        );
        for (what, n, o) in [("horizontal", new.2, old.2), ("vertical", new.3, old.3)] {
            assert!(
                n.abs() < 0.01 && o.abs() < 0.01,
                "{what} correlation {n} against {o}"
            );
        }
        assert!(
            old.4.abs() < 0.01,
            "fresh noise correlates in time: {}",
            old.4
        );
        let chance = 1.0 / STATIC_NOISE_PATTERNS as f64;
        assert!(
            (0.5 * chance..chance + 0.02).contains(&new.4),
            "temporal correlation {} against the chance of a repeated pattern {chance}",
            new.4
        );
    }

    /// The depth rows by lanes (both builds) give the per-pixel model's depths, noise included,
    /// on rendered frames of every depth camera.
    #[test]
    fn depth_by_lanes_equals_the_depth_model_with_noise() {
        use crate::world::WorldConfig;
        let world = World::new(WorldConfig::new("sponge")).unwrap();
        let mut r = LabRenderer::for_world(&world, RenderConfig::default()).unwrap();
        let mut compared = 0usize;
        for id in CameraId::ALL.into_iter().filter(|id| id.has_depth()) {
            r.capture(&world, id, 60).unwrap();
            let slot = r.slots.iter().find(|s| s.camera.id == id).unwrap();
            let view = &r.views[slot.depth_view.unwrap()];
            let d = view.depth.unwrap();
            let model = DepthModel::of(&d);
            let (s0, s2) = (d.noise_sigma_0_m as f32, d.noise_sigma_z2_per_m as f32);
            let (w, h) = (view.intr.width as usize, view.intr.height as usize);
            for y in 1..h - 1 {
                let (a, n) = (y * w + 1, w - 2);
                let normals: Vec<f32> = (a..a + n).map(|i| r.noise.normal(i * 7)).collect();
                let want: Vec<u16> = (1..w - 1)
                    .map(|x| {
                        model
                            .valid_z(&view.inv_z, &view.label, w, h, x, y)
                            .map_or(0, |z| depth_mm(z, s0 + s2 * z * z, normals[x - 1], true))
                    })
                    .collect();
                let rows = [
                    &view.inv_z[a - w..a - w + n],
                    &view.inv_z[a - 1..a - 1 + n],
                    &view.inv_z[a..a + n],
                    &view.inv_z[a + 1..a + 1 + n],
                    &view.inv_z[a + w..a + w + n],
                ];
                let mut got = vec![0u16; n];
                depth_lanes(
                    &model,
                    (s0, s2, true),
                    rows,
                    &view.label[a..a + n],
                    &normals,
                    &mut got,
                );
                assert!(got == want, "{id} row {y}: lanes differ from the model");
                let mut base = vec![0u16; n];
                crate::simd::baseline(|| {
                    depth_lanes(
                        &model,
                        (s0, s2, true),
                        rows,
                        &view.label[a..a + n],
                        &normals,
                        &mut base,
                    )
                });
                assert!(
                    base == want,
                    "{id} row {y}: the baseline build differs from the model"
                );
                compared += want.iter().filter(|&&v| v > 0).count();
            }
        }
        assert!(compared > 500_000, "{compared} valid depths compared");
    }
}
