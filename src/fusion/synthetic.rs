//! Synthetic scenes for tests and benchmarks: analytic surfaces ray-cast into depth maps.
//!
//! Deterministic (the optional depth noise comes from a hash of seed, view and pixel).

use nalgebra::{Matrix3, Matrix4, Vector3};
use ndarray::{Array2, Array3};
use rayon::prelude::*;

use super::FusionView;
use crate::geometry::camera::Camera;

/// An analytic surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Surface {
    /// The plane through `point` with the (not necessarily unit) normal `normal`.
    Plane {
        point: Vector3<f64>,
        normal: Vector3<f64>,
    },
    Sphere {
        center: Vector3<f64>,
        radius: f64,
    },
}

impl Surface {
    /// Unsigned distance of `p` to the surface.
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        match *self {
            Surface::Plane { point, normal } => (p - point).dot(&normal.normalize()).abs(),
            Surface::Sphere { center, radius } => ((p - center).norm() - radius).abs(),
        }
    }

    /// Nearest hit `t > 0` of the ray `origin + t * dir`, with the unit surface normal there.
    pub fn intersect(&self, origin: &Vector3<f64>, dir: &Vector3<f64>) -> Option<(f64, Vector3<f64>)> {
        match *self {
            Surface::Plane { point, normal } => {
                let n = normal.normalize();
                let den = n.dot(dir);
                if den.abs() < 1e-12 {
                    return None;
                }
                let t = n.dot(&(point - origin)) / den;
                (t > 0.0).then_some((t, n))
            }
            Surface::Sphere { center, radius } => {
                let oc = origin - center;
                let a = dir.dot(dir);
                let b = oc.dot(dir);
                let c = oc.dot(&oc) - radius * radius;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                let t1 = (-b - sq) / a;
                let t2 = (-b + sq) / a;
                let t = if t1 > 0.0 {
                    t1
                } else if t2 > 0.0 {
                    t2
                } else {
                    return None;
                };
                let p = origin + dir * t;
                Some((t, (p - center) / radius))
            }
        }
    }
}

/// Distance of `p` to the nearest of `surfaces`.
pub fn distance_to_surfaces(surfaces: &[Surface], p: &Vector3<f64>) -> f64 {
    surfaces.iter().map(|s| s.distance(p)).fold(f64::INFINITY, f64::min)
}

/// `[[f, 0, cx], [0, f, cy], [0, 0, 1]]`.
pub fn intrinsics(f: f64, cx: f64, cy: f64) -> Matrix3<f64> {
    Matrix3::new(f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0)
}

/// A camera at `eye` looking at `target`; image y points along `-up` as far as possible.
pub fn look_at(k: Matrix3<f64>, eye: Vector3<f64>, target: Vector3<f64>, up: Vector3<f64>) -> Camera {
    let z = (target - eye).normalize();
    let x = z.cross(&up).normalize();
    let y = z.cross(&x);
    let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
    let t = -(r * eye);
    let mut e = Matrix4::identity();
    e.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    e.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    Camera::new(k, e)
}

/// A colour that varies smoothly over world space.
pub fn texture_color(p: &Vector3<f64>) -> [u8; 3] {
    let c = |v: f64| (127.5 + 120.0 * v.sin()).round().clamp(0.0, 255.0) as u8;
    [c(3.0 * p.x + 0.5), c(2.0 * p.y - 1.0), c(2.5 * p.z + 0.3 * p.x)]
}

fn hash_noise(seed: u64, view: u64, idx: u64) -> f64 {
    let mut z = seed ^ view.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ idx.wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
}

/// Settings of [`render_view`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions {
    /// Uniform depth noise in `[-depth_noise, depth_noise]`, in depth units.
    pub depth_noise: f64,
    pub seed: u64,
    /// Store the analytic normals (otherwise `normals` is `None` and fusion estimates them).
    pub analytic_normals: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self { depth_noise: 0.0, seed: 1, analytic_normals: false }
    }
}

/// Ray-cast `surfaces` into a depth map (depth 0 where the ray hits nothing), with colours from
/// [`texture_color`] and no confidence maps.
pub fn render_view(
    name: &str,
    view_index: u64,
    camera: &Camera,
    width: usize,
    height: usize,
    surfaces: &[Surface],
    opts: &RenderOptions,
) -> FusionView {
    let kinv = camera.k.try_inverse().unwrap_or_else(Matrix3::identity);
    let rt = camera.rotation().transpose();
    let c = camera.center();
    let mut depth = vec![0.0f32; width * height];
    let mut colors = vec![0u8; width * height * 3];
    let mut normals = vec![0.0f32; width * height * 3];
    depth
        .par_chunks_mut(width.max(1))
        .zip(colors.par_chunks_mut((width * 3).max(1)))
        .zip(normals.par_chunks_mut((width * 3).max(1)))
        .enumerate()
        .for_each(|(y, ((drow, crow), nrow))| {
            for x in 0..width {
                // Camera-frame ray with z = 1, so the ray parameter is the depth.
                let ray_c = kinv * Vector3::new(x as f64, y as f64, 1.0);
                let dir = rt * ray_c;
                let hit = surfaces
                    .iter()
                    .filter_map(|s| s.intersect(&c, &dir))
                    .min_by(|a, b| a.0.partial_cmp(&b.0).unwrap_or(std::cmp::Ordering::Equal));
                if let Some((t, n)) = hit {
                    let p = c + dir * t;
                    let noise = if opts.depth_noise > 0.0 {
                        opts.depth_noise * hash_noise(opts.seed, view_index, (y * width + x) as u64)
                    } else {
                        0.0
                    };
                    drow[x] = (t + noise) as f32;
                    crow[x * 3..x * 3 + 3].copy_from_slice(&texture_color(&p));
                    let n = if n.dot(&dir) > 0.0 { -n } else { n };
                    nrow[x * 3] = n.x as f32;
                    nrow[x * 3 + 1] = n.y as f32;
                    nrow[x * 3 + 2] = n.z as f32;
                }
            }
        });
    FusionView {
        camera: camera.clone(),
        depth: Array2::from_shape_vec((height, width), depth)
            .unwrap_or_else(|_| Array2::zeros((height, width))),
        confidence: Vec::new(),
        colors: Array3::from_shape_vec((height, width, 3), colors)
            .unwrap_or_else(|_| Array3::zeros((height, width, 3))),
        normals: if opts.analytic_normals {
            Array3::from_shape_vec((height, width, 3), normals).ok()
        } else {
            None
        },
        name: name.to_string(),
    }
}

/// `n` cameras on a cap of the sphere of radius `distance` around `target`, all looking at it:
/// azimuths spread over `[-spread, spread]` degrees, in rows of elevations `elevations_deg`.
pub fn cap_cameras(
    k: Matrix3<f64>,
    target: Vector3<f64>,
    distance: f64,
    azimuth_spread_deg: f64,
    elevations_deg: &[f64],
    per_row: usize,
) -> Vec<Camera> {
    let mut out = Vec::new();
    for &el in elevations_deg {
        for i in 0..per_row {
            let az = if per_row > 1 {
                -azimuth_spread_deg + 2.0 * azimuth_spread_deg * i as f64 / (per_row - 1) as f64
            } else {
                0.0
            };
            let (az, el) = (az.to_radians(), el.to_radians());
            // Looking down -z from above (+z), the scene's up is +y.
            let dir = Vector3::new(el.cos() * az.sin(), -el.cos() * az.cos(), el.sin());
            let eye = target + dir * distance;
            out.push(look_at(k, eye, target, Vector3::new(0.0, 0.0, 1.0)));
        }
    }
    out
}

/// The fusion benchmarks' scene: a plane with a sphere on it seen by 49 cameras on a 7 x 7 cap,
/// DTU-like (f = 2892 px at 1600 wide, scaled with `w`; 6 units away; every pixel has a depth).
pub fn dtu_like_cap(w: usize, h: usize) -> Vec<FusionView> {
    let surfaces = [
        Surface::Plane { point: Vector3::zeros(), normal: Vector3::new(0.0, 0.0, 1.0) },
        Surface::Sphere { center: Vector3::new(0.0, 0.0, 0.3), radius: 1.0 },
    ];
    let s = w as f64 / 1600.0;
    let k = intrinsics(2892.0 * s, w as f64 / 2.0, h as f64 / 2.0);
    let cams = cap_cameras(k, Vector3::zeros(), 6.0, 30.0, &[40.0, 47.0, 54.0, 61.0, 68.0, 75.0, 82.0], 7);
    let opts = RenderOptions { depth_noise: 0.0, seed: 3, analytic_normals: false };
    cams.iter()
        .enumerate()
        .map(|(i, c)| render_view(&format!("{i:08}"), i as u64, c, w, h, &surfaces, &opts))
        .collect()
}

/// An aerial survey of any size: `n` oblique cameras (f = 1600 px at `w` = 1600, looking 22 degrees
/// off nadir, 10 units above the ground) in rows 3 units apart, 3 units between shots, so that a
/// view overlaps a dozen others whatever `n` is (as in a real survey; the all-views fusion then
/// checks mostly views that see nothing of the reference).
pub fn survey_cameras(n: usize, w: usize, h: usize) -> Vec<Camera> {
    let s = w as f64 / 1600.0;
    let k = intrinsics(1600.0 * s, w as f64 / 2.0, h as f64 / 2.0);
    let per_row = ((n as f64).sqrt().ceil() as usize).max(1);
    (0..n)
        .map(|i| {
            let (row, col) = (i / per_row, i % per_row);
            let eye = Vector3::new(3.0 * col as f64, 3.0 * row as f64, 10.0);
            look_at(k, eye, eye + Vector3::new(0.0, 4.0, -10.0), Vector3::new(0.0, 0.0, 1.0))
        })
        .collect()
}

/// The ground of [`survey_cameras`]: a plane with spheres on the camera lattice (every 3 units),
/// those around the first camera's view only. The scene repeats with the lattice, so every
/// survey camera sees what the first one sees: one ray-cast gives every view's depth map
/// (colours, from world positions, still differ), which keeps a 500-view scene quick to make.
pub fn survey_surfaces() -> Vec<Surface> {
    let mut out = vec![Surface::Plane { point: Vector3::zeros(), normal: Vector3::new(0.0, 0.0, 1.0) }];
    for a in -6..=6 {
        for b in -2..=10 {
            let c = Vector3::new(3.0 * a as f64, 3.0 * b as f64, 0.4);
            out.push(Surface::Sphere { center: c, radius: 0.9 });
        }
    }
    out
}
