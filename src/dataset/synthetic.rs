//! A deterministic synthetic scene in the 7-Scenes layout, so the whole pipeline runs on a
//! machine without any dataset: a furnished, textured room ray-cast on the CPU with the 7-Scenes
//! intrinsics (585, 320, 240) along smooth hand-held-like loops.
//!
//! World frame: metres, z up, the room spans x in [-3, 3], y in [-2.5, 2.5], z in [0, 2.8].
//! Camera frame as in 7-Scenes (x right, y down, z forward); poses are camera-to-world.

use std::f64::consts::TAU;
use std::io::Write;
use std::path::{Path, PathBuf};

use image::{ImageEncoder, RgbImage};
use rand::{Rng, SeedableRng, rngs::StdRng};
use rayon::prelude::*;

use crate::pose::{Pose, PoseError, matrix_from_quaternion, quaternion_from_matrix};

/// 7-Scenes' colour camera: focal length and principal point in pixels.
pub const INTRINSICS: Intrinsics = Intrinsics {
    fx: 585.0,
    fy: 585.0,
    cx: 320.0,
    cy: 240.0,
};

/// Pinhole intrinsics, pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Focal length along x.
    pub fx: f64,
    /// Focal length along y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
}

impl Intrinsics {
    /// The 7-Scenes camera for a `width` x `height` image: focal length scaled with the width
    /// (so a smaller render sees the same view), principal point at the centre.
    pub fn for_size(width: u32, height: u32) -> Self {
        let s = width as f64 / 640.0;
        Self {
            fx: INTRINSICS.fx * s,
            fy: INTRINSICS.fy * s,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
        }
    }

    /// Pixel coordinates (continuous; pixel `(u, v)` covers `[u, u+1) x [v, v+1)`) of a point in
    /// the camera frame, or `None` behind the camera.
    pub fn project(&self, p: [f64; 3]) -> Option<(f64, f64)> {
        (p[2] > 1e-9).then(|| {
            (
                self.fx * p[0] / p[2] + self.cx,
                self.fy * p[1] / p[2] + self.cy,
            )
        })
    }
}

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneConfig {
    /// Seed of the room's layout, textures and trajectories.
    pub seed: u64,
    /// Sequences listed in `TrainSplit.txt`.
    pub train_sequences: usize,
    /// Sequences listed in `TestSplit.txt` (numbered after the training ones).
    pub test_sequences: usize,
    /// Frames per sequence.
    pub frames: usize,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

impl Default for SceneConfig {
    fn default() -> Self {
        Self {
            seed: 7,
            train_sequences: 4,
            test_sequences: 1,
            frames: 100,
            width: 640,
            height: 480,
        }
    }
}

/// Why a scene could not be written.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// Writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Encoding a PNG failed.
    #[error("{path}: {source}")]
    Encode {
        /// The file.
        path: PathBuf,
        /// The encoder's error.
        source: image::ImageError,
    },
    /// A generated pose was not a rigid transform (a bug in the trajectory).
    #[error("generated pose: {0}")]
    Pose(#[from] PoseError),
    /// The configuration cannot make a scene.
    #[error("{0}")]
    Config(String),
}

type V3 = [f64; 3];

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn normalize(a: V3) -> V3 {
    scale(a, 1.0 / dot(a, a).sqrt())
}

/// Hash of integer lattice coordinates to [0, 1): the basis of every texture, so textures are
/// functions of position and seed alone.
fn hash(x: i64, y: i64, seed: u64) -> f64 {
    let mut h = seed
        ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    h ^= h >> 31;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 29;
    h = h.wrapping_mul(0x94D0_49BB_1331_11EB);
    h ^= h >> 32;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth value noise in [0, 1).
fn noise(u: f64, v: f64, seed: u64) -> f64 {
    let (x0, y0) = (u.floor(), v.floor());
    let (fx, fy) = (u - x0, v - y0);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (x, y) = (x0 as i64, y0 as i64);
    let a = hash(x, y, seed) + sx * (hash(x + 1, y, seed) - hash(x, y, seed));
    let b = hash(x, y + 1, seed) + sx * (hash(x + 1, y + 1, seed) - hash(x, y + 1, seed));
    a + sy * (b - a)
}

/// Three octaves of value noise in [0, 1).
fn fbm(u: f64, v: f64, seed: u64) -> f64 {
    (noise(u, v, seed) * 4.0
        + noise(u * 2.1, v * 2.1, seed + 1) * 2.0
        + noise(u * 4.3, v * 4.3, seed + 2))
        / 7.0
}

fn mix(a: V3, b: V3, t: f64) -> V3 {
    add(scale(a, 1.0 - t), scale(b, t))
}

/// A surface pattern over its own (u, v) coordinates in metres.
#[derive(Debug, Clone, PartialEq)]
enum Texture {
    /// Square tiles of two colours with grout lines.
    Tiles { size: f64, a: V3, b: V3, grout: V3 },
    /// Parallel stripes at an angle, slightly mottled.
    Stripes {
        period: f64,
        angle: f64,
        a: V3,
        b: V3,
    },
    /// Staggered bricks with mortar.
    Bricks {
        w: f64,
        h: f64,
        brick: V3,
        mortar: V3,
    },
    /// Blotchy noise between two colours.
    Blotches { scale: f64, a: V3, b: V3 },
    /// Wood grain: noisy rings.
    Wood { freq: f64, a: V3, b: V3 },
    /// Concentric rings around a centre (a poster).
    Rings {
        centre: (f64, f64),
        period: f64,
        a: V3,
        b: V3,
    },
    /// Coloured rectangles on a light ground (a poster).
    Blocks {
        seed: u64,
        cell: f64,
        palette: [V3; 4],
    },
    /// A checkerboard (a poster).
    Checker { size: f64, a: V3, b: V3 },
}

impl Texture {
    fn colour(&self, u: f64, v: f64, seed: u64) -> V3 {
        match *self {
            Texture::Tiles { size, a, b, grout } => {
                let (fu, fv) = ((u / size).rem_euclid(1.0), (v / size).rem_euclid(1.0));
                let edge = 0.04;
                if fu < edge || fv < edge {
                    return grout;
                }
                let parity = ((u / size).floor() as i64 + (v / size).floor() as i64).rem_euclid(2);
                let base = if parity == 0 { a } else { b };
                scale(base, 0.85 + 0.3 * fbm(u * 6.0, v * 6.0, seed))
            }
            Texture::Stripes {
                period,
                angle,
                a,
                b,
            } => {
                let s = (u * angle.cos() + v * angle.sin()) / period;
                let t = 0.5 + 0.5 * (s * TAU).sin();
                scale(mix(a, b, t), 0.9 + 0.2 * fbm(u * 3.0, v * 3.0, seed))
            }
            Texture::Bricks {
                w,
                h,
                brick,
                mortar,
            } => {
                let row = (v / h).floor();
                let offset = if (row as i64).rem_euclid(2) == 0 {
                    0.0
                } else {
                    0.5 * w
                };
                let (fu, fv) = (((u + offset) / w).rem_euclid(1.0), (v / h).rem_euclid(1.0));
                if fu < 0.03 || fv < 0.08 {
                    return mortar;
                }
                let id = ((u + offset) / w).floor() as i64;
                let shade = 0.75 + 0.35 * hash(id, row as i64, seed);
                scale(brick, shade * (0.9 + 0.2 * fbm(u * 8.0, v * 8.0, seed)))
            }
            Texture::Blotches { scale: s, a, b } => {
                let t = fbm(u / s, v / s, seed);
                mix(a, b, ((t - 0.3) * 2.5).clamp(0.0, 1.0))
            }
            Texture::Wood { freq, a, b } => {
                let r = (u * freq + 3.0 * fbm(u * 0.8, v * 4.0, seed)).sin();
                mix(a, b, 0.5 + 0.5 * r)
            }
            Texture::Rings {
                centre,
                period,
                a,
                b,
            } => {
                let d = ((u - centre.0).powi(2) + (v - centre.1).powi(2)).sqrt();
                if ((d / period).floor() as i64).rem_euclid(2) == 0 {
                    a
                } else {
                    b
                }
            }
            Texture::Blocks {
                seed: s,
                cell,
                palette,
            } => {
                let (cu, cv) = ((u / cell).floor() as i64, (v / cell).floor() as i64);
                let pick = hash(cu / 2, cv, s);
                if pick < 0.45 {
                    [0.92, 0.9, 0.85]
                } else {
                    palette[((pick - 0.45) / 0.55 * 4.0).min(3.0) as usize]
                }
            }
            Texture::Checker { size, a, b } => {
                if ((u / size).floor() as i64 + (v / size).floor() as i64).rem_euclid(2) == 0 {
                    a
                } else {
                    b
                }
            }
        }
    }
}

/// An axis-aligned box with a texture; `inside` boxes are seen from within (the room).
#[derive(Debug, Clone, PartialEq)]
struct Block {
    min: V3,
    max: V3,
    texture: Texture,
    /// Texture of the top face (floor for the room), if different.
    top: Option<Texture>,
    /// Texture of the bottom face (ceiling for the room), if different.
    bottom: Option<Texture>,
}

/// A ray-surface hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the (unit) ray, metres.
    pub t: f64,
    /// The world point hit.
    pub point: [f64; 3],
    normal: V3,
    object: usize,
    axis: usize,
    upper: bool,
}

/// A small unlit sphere of a flat colour: a fiducial the geometry tests look for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Marker {
    /// Centre, world frame.
    pub centre: [f64; 3],
    /// Radius, metres.
    pub radius: f64,
    /// Colour, sRGB.
    pub colour: [u8; 3],
}

/// A furnished room: walls, floor and ceiling, boxes standing on the floor, posters on walls.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    seed: u64,
    room: Block,
    objects: Vec<Block>,
    light: V3,
    /// Fiducial spheres drawn on top of everything (none in a generated scene).
    pub markers: Vec<Marker>,
}

fn palette_colour(rng: &mut StdRng) -> V3 {
    [
        rng.random_range(0.1..0.95),
        rng.random_range(0.1..0.95),
        rng.random_range(0.1..0.95),
    ]
}

impl Scene {
    /// The room for `seed`: the same seed gives the same room, texture for texture.
    pub fn new(seed: u64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let (lo, hi) = ([-3.0, -2.5, 0.0], [3.0, 2.5, 2.8]);
        let room = Block {
            min: lo,
            max: hi,
            texture: Texture::Bricks {
                w: 0.25,
                h: 0.08,
                brick: [0.62, 0.32, 0.22],
                mortar: [0.8, 0.78, 0.74],
            },
            top: Some(Texture::Blotches {
                scale: 0.6,
                a: [0.93, 0.93, 0.9],
                b: [0.75, 0.77, 0.8],
            }),
            bottom: Some(Texture::Tiles {
                size: 0.4,
                a: [0.55, 0.5, 0.45],
                b: [0.3, 0.28, 0.26],
                grout: [0.85, 0.85, 0.8],
            }),
        };
        let mut objects = Vec::new();
        // Wall panels (big, thin boxes against each wall) so every wall looks different.
        let panels = [
            Texture::Stripes {
                period: 0.18,
                angle: 0.3,
                a: [0.85, 0.8, 0.55],
                b: [0.35, 0.5, 0.6],
            },
            Texture::Blotches {
                scale: 0.25,
                a: [0.3, 0.55, 0.35],
                b: [0.85, 0.85, 0.75],
            },
            Texture::Wood {
                freq: 22.0,
                a: [0.55, 0.38, 0.2],
                b: [0.35, 0.22, 0.1],
            },
        ];
        let thin = 0.02;
        let panel = |min: V3, max: V3, texture: Texture| Block {
            min,
            max,
            texture,
            top: None,
            bottom: None,
        };
        objects.push(panel(
            [-3.0, -2.0, 0.3],
            [-3.0 + thin, 1.2, 2.3],
            panels[0].clone(),
        ));
        objects.push(panel(
            [-1.0, 2.5 - thin, 0.0],
            [2.6, 2.5, 1.9],
            panels[1].clone(),
        ));
        objects.push(panel(
            [3.0 - thin, -2.2, 0.6],
            [3.0, 0.8, 2.5],
            panels[2].clone(),
        ));
        // Posters: smaller, high-contrast patterns at seeded places on the walls.
        for wall in 0..4 {
            for _ in 0..2 {
                let (w, h) = (rng.random_range(0.5..0.9), rng.random_range(0.5..0.9));
                let z = rng.random_range(0.9..2.5 - h);
                let along = rng.random_range(-1.8..1.8 - w);
                let texture = match rng.random_range(0..3) {
                    0 => Texture::Rings {
                        centre: (rng.random_range(-1.0..1.0), rng.random_range(0.0..2.0)),
                        period: rng.random_range(0.03..0.08),
                        a: palette_colour(&mut rng),
                        b: palette_colour(&mut rng),
                    },
                    1 => Texture::Blocks {
                        seed: rng.random(),
                        cell: rng.random_range(0.06..0.15),
                        palette: [
                            palette_colour(&mut rng),
                            palette_colour(&mut rng),
                            palette_colour(&mut rng),
                            [0.05, 0.05, 0.05],
                        ],
                    },
                    _ => Texture::Checker {
                        size: rng.random_range(0.04..0.1),
                        a: palette_colour(&mut rng),
                        b: [0.05, 0.05, 0.08],
                    },
                };
                let d = 0.03;
                let (min, max) = match wall {
                    0 => ([-3.0, along, z], [-3.0 + d, along + w, z + h]),
                    1 => ([3.0 - d, along, z], [3.0, along + w, z + h]),
                    2 => ([along, -2.5, z], [along + w, -2.5 + d, z + h]),
                    _ => ([along, 2.5 - d, z], [along + w, 2.5, z + h]),
                };
                objects.push(panel(min, max, texture));
            }
        }
        // Furniture: boxes standing on the floor near the walls, leaving the centre free.
        let spots = [
            ([-2.7, -2.2], [1.2, 0.6]),
            ([1.6, -2.3], [1.0, 0.5]),
            ([2.2, 1.4], [0.6, 0.9]),
            ([-2.6, 1.3], [0.7, 0.8]),
            ([-0.6, 1.9], [0.9, 0.45]),
        ];
        for (corner, size) in spots {
            let height = rng.random_range(0.4..1.3);
            let texture = match rng.random_range(0..3) {
                0 => Texture::Wood {
                    freq: rng.random_range(15.0..35.0),
                    a: palette_colour(&mut rng),
                    b: scale(palette_colour(&mut rng), 0.5),
                },
                1 => Texture::Stripes {
                    period: rng.random_range(0.05..0.2),
                    angle: rng.random_range(0.0..3.0),
                    a: palette_colour(&mut rng),
                    b: palette_colour(&mut rng),
                },
                _ => Texture::Blotches {
                    scale: rng.random_range(0.05..0.2),
                    a: palette_colour(&mut rng),
                    b: palette_colour(&mut rng),
                },
            };
            let top = Texture::Tiles {
                size: rng.random_range(0.1..0.3),
                a: palette_colour(&mut rng),
                b: palette_colour(&mut rng),
                grout: [0.1, 0.1, 0.1],
            };
            objects.push(Block {
                min: [corner[0], corner[1], 0.0],
                max: [corner[0] + size[0], corner[1] + size[1], height],
                texture,
                top: Some(top),
                bottom: None,
            });
        }
        Self {
            seed,
            room,
            objects,
            light: [0.4, -0.3, 2.6],
            markers: Vec::new(),
        }
    }

    /// The nearest surface along the ray `origin + t * dir` (`dir` of unit length).
    pub fn cast(&self, origin: [f64; 3], dir: [f64; 3]) -> Option<Hit> {
        let inv = [1.0 / dir[0], 1.0 / dir[1], 1.0 / dir[2]];
        // The room is seen from inside: the ray leaves it through the nearest of its exit planes.
        let mut best: Option<Hit> = None;
        for axis in 0..3 {
            let (plane, upper) = if dir[axis] > 0.0 {
                (self.room.max[axis], true)
            } else {
                (self.room.min[axis], false)
            };
            let t = (plane - origin[axis]) * inv[axis];
            if t > 1e-9 && best.is_none_or(|b| t < b.t) {
                let mut normal = [0.0; 3];
                normal[axis] = if upper { -1.0 } else { 1.0 };
                best = Some(Hit {
                    t,
                    point: add(origin, scale(dir, t)),
                    normal,
                    object: 0,
                    axis,
                    upper,
                });
            }
        }
        for (i, b) in self.objects.iter().enumerate() {
            // Slab test; the entering face is the axis whose near plane was crossed last.
            let (mut t_near, mut t_far, mut axis) = (f64::NEG_INFINITY, f64::INFINITY, 0);
            for a in 0..3 {
                let (t0, t1) = (
                    (b.min[a] - origin[a]) * inv[a],
                    (b.max[a] - origin[a]) * inv[a],
                );
                let (lo, hi) = if t0 < t1 { (t0, t1) } else { (t1, t0) };
                if lo > t_near {
                    t_near = lo;
                    axis = a;
                }
                t_far = t_far.min(hi);
            }
            if t_near <= t_far && t_near > 1e-9 && best.is_none_or(|h| t_near < h.t) {
                let upper = dir[axis] < 0.0;
                let mut normal = [0.0; 3];
                normal[axis] = if upper { 1.0 } else { -1.0 };
                best = Some(Hit {
                    t: t_near,
                    point: add(origin, scale(dir, t_near)),
                    normal,
                    object: i + 1,
                    axis,
                    upper,
                });
            }
        }
        best
    }

    /// Linear RGB of a hit: the surface's texture lit by one point light and ambient light.
    fn shade(&self, hit: &Hit) -> V3 {
        let block = if hit.object == 0 {
            &self.room
        } else {
            &self.objects[hit.object - 1]
        };
        // Room: "upper" on z is the ceiling; for a box it is the top face.
        let room = hit.object == 0;
        let texture = match (hit.axis, hit.upper, room) {
            (2, true, true) | (2, false, false) => block.bottom.as_ref().or(block.top.as_ref()),
            (2, false, true) | (2, true, false) => block.top.as_ref(),
            _ => None,
        }
        .unwrap_or(&block.texture);
        // Texture coordinates: the two world axes spanning the face.
        let p = hit.point;
        let (u, v) = match hit.axis {
            0 => (p[1], p[2]),
            1 => (p[0], p[2]),
            _ => (p[0], p[1]),
        };
        let seed = self.seed.wrapping_add(hit.object as u64 * 7919);
        let albedo = texture.colour(u, v, seed);
        let to_light = sub(self.light, p);
        let d2 = dot(to_light, to_light);
        let lambert = dot(hit.normal, normalize(to_light)).max(0.0);
        let light = 0.3 + 0.9 * lambert * (6.0 / (6.0 + d2));
        scale(albedo, light)
    }

    /// Renders the view of a camera at `pose` (camera-to-world) with intrinsics `k`.
    pub fn render(&self, pose: &Pose, k: &Intrinsics, width: u32, height: u32) -> RgbImage {
        self.render_with_depth(pose, k, width, height).0
    }

    /// [`Scene::render`] and the depth of every pixel: the distance along the camera's z axis
    /// to the surface the pixel's ray hits first, metres (the exact depth a registered depth
    /// camera would measure).
    pub fn render_with_depth(
        &self,
        pose: &Pose,
        k: &Intrinsics,
        width: u32,
        height: u32,
    ) -> (RgbImage, Vec<f32>) {
        let r = matrix_from_quaternion(&pose.rotation);
        let origin = pose.position;
        let mut pixels = vec![0u8; width as usize * height as usize * 3];
        let mut depth = vec![0f32; width as usize * height as usize];
        pixels
            .par_chunks_mut(width as usize * 3)
            .zip(depth.par_chunks_mut(width as usize))
            .enumerate()
            .for_each(|(y, (row, depth_row))| {
                for x in 0..width as usize {
                    let c = [
                        (x as f64 + 0.5 - k.cx) / k.fx,
                        (y as f64 + 0.5 - k.cy) / k.fy,
                        1.0,
                    ];
                    let len = (c[0] * c[0] + c[1] * c[1] + 1.0).sqrt();
                    let dir = normalize([
                        r[0][0] * c[0] + r[0][1] * c[1] + r[0][2] * c[2],
                        r[1][0] * c[0] + r[1][1] * c[1] + r[1][2] * c[2],
                        r[2][0] * c[0] + r[2][1] * c[1] + r[2][2] * c[2],
                    ]);
                    let (rgb, t) = self.pixel(origin, dir);
                    row[x * 3..x * 3 + 3].copy_from_slice(&rgb);
                    // t along the unit ray; its z component in the camera is 1 / len of it.
                    depth_row[x] = if t.is_finite() { (t / len) as f32 } else { 0.0 };
                }
            });
        let image = RgbImage::from_raw(width, height, pixels)
            .unwrap_or_else(|| RgbImage::new(width, height));
        (image, depth)
    }

    /// The colour of the ray's first surface and its distance along the ray (infinite when it
    /// hits nothing).
    fn pixel(&self, origin: V3, dir: V3) -> ([u8; 3], f64) {
        let hit = self.cast(origin, dir);
        let surface_t = hit.map_or(f64::INFINITY, |h| h.t);
        for m in &self.markers {
            let oc = sub(origin, m.centre);
            let b = dot(oc, dir);
            let disc = b * b - (dot(oc, oc) - m.radius * m.radius);
            if disc >= 0.0 {
                let t = -b - disc.sqrt();
                if t > 0.0 && t < surface_t {
                    return (m.colour, t);
                }
            }
        }
        let linear = hit.map_or([0.0; 3], |h| self.shade(&h));
        // sRGB-like encoding, so mid-tones look like a camera's, not a linear render's.
        let rgb = linear.map(|c| (c.clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8);
        (rgb, surface_t)
    }
}

/// Seeded smooth wobble: a sum of three sines of the frame parameter.
struct Wobble([(f64, f64, f64); 3]);

impl Wobble {
    fn new(rng: &mut StdRng, amplitude: f64) -> Self {
        Self(std::array::from_fn(|i| {
            (
                amplitude / (i + 1) as f64,
                rng.random_range(1.0..3.0) * (i + 1) as f64,
                rng.random_range(0.0..TAU),
            )
        }))
    }
    fn at(&self, s: f64) -> f64 {
        self.0
            .iter()
            .map(|&(a, f, p)| a * (f * s * TAU + p).sin())
            .sum()
    }
}

/// The camera-to-world poses of sequence `index` (every sequence a loop around the room, looking
/// outwards at the walls, with its own hand-held wobble).
pub fn trajectory(seed: u64, index: usize, frames: usize) -> Result<Vec<Pose>, PoseError> {
    let mut rng = StdRng::seed_from_u64(seed ^ (0x5EED_0000 + index as u64));
    let (rx, ry) = (rng.random_range(1.1..1.5), rng.random_range(0.8..1.1));
    let start = rng.random_range(0.0..TAU);
    let direction = if index.is_multiple_of(2) { 1.0 } else { -1.0 };
    let (wx, wy, wz) = (
        Wobble::new(&mut rng, 0.12),
        Wobble::new(&mut rng, 0.12),
        Wobble::new(&mut rng, 0.08),
    );
    let (yaw, pitch, roll) = (
        Wobble::new(&mut rng, 0.35),
        Wobble::new(&mut rng, 0.12),
        Wobble::new(&mut rng, 0.05),
    );
    let height = rng.random_range(1.3..1.6);
    (0..frames)
        .map(|i| {
            let s = i as f64 / frames as f64;
            let theta = start + direction * TAU * s;
            let position = [
                rx * theta.cos() + wx.at(s),
                ry * theta.sin() + wy.at(s),
                height + wz.at(s),
            ];
            // Look outwards from the loop, turned by the wobble.
            let heading = theta + yaw.at(s);
            let tilt = -0.1 + pitch.at(s);
            let forward = [
                heading.cos() * tilt.cos(),
                heading.sin() * tilt.cos(),
                tilt.sin(),
            ];
            let right = normalize(cross(forward, [0.0, 0.0, 1.0]));
            let down = cross(forward, right);
            let (c, sn) = (roll.at(s).cos(), roll.at(s).sin());
            let (right, down) = (
                add(scale(right, c), scale(down, sn)),
                sub(scale(down, c), scale(right, sn)),
            );
            // Columns of camera-to-world rotation: the camera's x (right), y (down), z (forward).
            let r = [
                [right[0], down[0], forward[0]],
                [right[1], down[1], forward[1]],
                [right[2], down[2], forward[2]],
            ];
            Pose::new(position, quaternion_from_matrix(&r))
        })
        .collect()
}

/// Writes the scene for `config` under `dir` in the 7-Scenes layout (`seq-NN/frame-NNNNNN.color.png`
/// and `.pose.txt`, `TrainSplit.txt`, `TestSplit.txt`), calling `progress` after each frame.
/// Returns the number of frames written.
pub fn write(
    dir: &Path,
    config: &SceneConfig,
    progress: impl Fn() + Sync,
) -> Result<usize, SceneError> {
    if config.frames == 0 || config.train_sequences == 0 || config.test_sequences == 0 {
        return Err(SceneError::Config(
            "a scene needs at least one frame, one training and one test sequence".into(),
        ));
    }
    if config.width < 16 || config.height < 16 {
        return Err(SceneError::Config("images must be at least 16x16".into()));
    }
    let scene = Scene::new(config.seed);
    let k = Intrinsics::for_size(config.width, config.height);
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| SceneError::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let sequences = config.train_sequences + config.test_sequences;
    let mut written = 0;
    for seq in 0..sequences {
        let seq_dir = dir.join(format!("seq-{:02}", seq + 1));
        std::fs::create_dir_all(&seq_dir).map_err(io(&seq_dir))?;
        let poses = trajectory(config.seed, seq, config.frames)?;
        // Frames in parallel (each render is itself parallel over rows, which rayon nests).
        poses
            .par_iter()
            .enumerate()
            .map(|(i, pose)| {
                let base = seq_dir.join(format!("frame-{i:06}"));
                let (image, depth) = scene.render_with_depth(pose, &k, config.width, config.height);
                let depth_png = base.with_extension("depth.png");
                write_depth(&depth_png, &depth, config.width, config.height)?;
                let png = base.with_extension("color.png");
                let file = std::fs::File::create(&png).map_err(io(&png))?;
                image::codecs::png::PngEncoder::new_with_quality(
                    std::io::BufWriter::new(file),
                    image::codecs::png::CompressionType::Fast,
                    image::codecs::png::FilterType::Adaptive,
                )
                .write_image(
                    image.as_raw(),
                    config.width,
                    config.height,
                    image::ExtendedColorType::Rgb8,
                )
                .map_err(|source| SceneError::Encode {
                    path: png.clone(),
                    source,
                })?;
                let pose_path = base.with_extension("pose.txt");
                write_pose(&pose_path, pose).map_err(io(&pose_path))?;
                progress();
                Ok(())
            })
            .collect::<Result<Vec<()>, SceneError>>()?;
        written += poses.len();
    }
    let list = |range: std::ops::Range<usize>| -> String {
        range.map(|s| format!("sequence{}\n", s + 1)).collect()
    };
    for (name, text) in [
        ("TrainSplit.txt", list(0..config.train_sequences)),
        ("TestSplit.txt", list(config.train_sequences..sequences)),
    ] {
        let path = dir.join(name);
        std::fs::write(&path, text).map_err(io(&path))?;
    }
    // The camera in the OpenCV convention the geometry uses (pixel centres at integers: the
    // renderer's rays pass through x + 0.5, so the principal point moves half a pixel), and the
    // depth registered with it: one camera for both.
    let calibration = dir.join("calibration.json");
    let cam = serde_json::json!({
        "width": config.width, "height": config.height,
        "fx": k.fx, "fy": k.fy, "cx": k.cx - 0.5, "cy": k.cy - 0.5,
    });
    let identity = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let text = serde_json::json!({
        "comment": "posegnn synthetic scene: depth rendered exactly and registered with colour",
        "color": cam,
        "depth": cam,
        "depth_to_color": identity,
        "poses_are": "color",
    });
    std::fs::write(
        &calibration,
        serde_json::to_string_pretty(&text).unwrap_or_default(),
    )
    .map_err(io(&calibration))?;
    let readme = dir.join("README.txt");
    std::fs::write(
        &readme,
        format!(
            "posegnn synthetic scene, seed {}: {} training and {} test sequences of {} frames, \
             {}x{}, intrinsics fx=fy={:.1} cx={:.1} cy={:.1}; poses camera-to-world, metres.\n",
            config.seed,
            config.train_sequences,
            config.test_sequences,
            config.frames,
            config.width,
            config.height,
            k.fx,
            k.cx,
            k.cy
        ),
    )
    .map_err(io(&readme))?;
    Ok(written)
}

/// A depth image as 7-Scenes writes it: a 16-bit PNG of millimetres, 0 where nothing was hit.
fn write_depth(path: &Path, depth: &[f32], width: u32, height: u32) -> Result<(), SceneError> {
    let mm: Vec<u16> = depth
        .iter()
        .map(|&z| {
            if z > 0.0 {
                (z * 1000.0).round().clamp(1.0, 65534.0) as u16
            } else {
                0
            }
        })
        .collect();
    // The encoder takes 16-bit samples in native byte order (and writes PNG's big-endian itself).
    let bytes: Vec<u8> = mm.iter().flat_map(|v| v.to_ne_bytes()).collect();
    let file = std::fs::File::create(path).map_err(|source| SceneError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    image::codecs::png::PngEncoder::new_with_quality(
        std::io::BufWriter::new(file),
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    )
    .write_image(&bytes, width, height, image::ExtendedColorType::L16)
    .map_err(|source| SceneError::Encode {
        path: path.to_path_buf(),
        source,
    })
}

/// A 4x4 camera-to-world matrix as 7-Scenes writes it: four lines of four numbers.
fn write_pose(path: &Path, pose: &Pose) -> std::io::Result<()> {
    let m = pose.to_matrix();
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    for row in m {
        writeln!(
            f,
            "{:.9}\t{:.9}\t{:.9}\t{:.9}",
            row[0], row[1], row[2], row[3]
        )?;
    }
    f.flush()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trajectories_stay_inside_the_room_and_move_smoothly() {
        for seq in 0..3 {
            let poses = trajectory(7, seq, 200).unwrap();
            for p in &poses {
                assert!(p.position[0].abs() < 2.2 && p.position[1].abs() < 1.8);
                assert!((1.0..2.0).contains(&p.position[2]));
            }
            for w in poses.windows(2) {
                // Hand-held: a few centimetres and a few degrees between frames, never a jump.
                assert!(w[0].translation_error(&w[1]) < 0.12);
                assert!(w[0].rotation_error_deg(&w[1]) < 8.0);
            }
        }
        assert_ne!(trajectory(7, 0, 10).unwrap(), trajectory(7, 1, 10).unwrap());
    }

    #[test]
    fn cast_hits_the_walls_where_they_are() {
        let scene = Scene::new(1);
        // From the centre straight up: the ceiling at 2.8 m.
        let h = scene.cast([0.0, 0.0, 1.4], [0.0, 0.0, 1.0]).unwrap();
        assert!((h.point[2] - 2.8).abs() < 1e-9 && h.object == 0);
        // Straight down: the floor.
        let h = scene.cast([0.0, 0.0, 1.4], [0.0, 0.0, -1.0]).unwrap();
        assert!(h.point[2].abs() < 1e-9);
        // Towards +x at a height with nothing in front: the wall or something hung on it.
        let h = scene.cast([0.0, 0.0, 0.1], [1.0, 0.0, 0.0]).unwrap();
        assert!(h.point[0] > 2.9 && h.point[0] <= 3.0 + 1e-9);
    }

    #[test]
    fn textures_have_structure_not_flat_colour() {
        let scene = Scene::new(3);
        let pose = trajectory(3, 0, 10).unwrap()[0];
        let quarter = Intrinsics::for_size(160, 120);
        let img = scene.render(&pose, &quarter, 160, 120);
        let lum: Vec<f64> = img
            .pixels()
            .map(|p| p.0.iter().map(|&c| c as f64).sum::<f64>() / 3.0)
            .collect();
        let mean = lum.iter().sum::<f64>() / lum.len() as f64;
        let var = lum.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / lum.len() as f64;
        // Edges: horizontal neighbours differing by more than a few levels.
        let edges = img
            .rows()
            .flat_map(|r| {
                let r: Vec<_> = r.collect();
                r.windows(2)
                    .map(|w| (w[0].0[1] as i32 - w[1].0[1] as i32).abs())
                    .collect::<Vec<_>>()
            })
            .filter(|&d| d > 12)
            .count();
        assert!(var.sqrt() > 20.0, "contrast {}", var.sqrt());
        assert!(edges > 300, "{edges} edges");
    }
}
