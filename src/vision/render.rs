//! The synthetic camera: renders rigs at given camera_from_rig poses into 8-bit grey images
//! through the full camera model (distortion included), for tests, benchmarks and simulated
//! sessions, with ground truth that is exact by construction ([`true_corners_px`] projects the
//! rigs' corners with the same model). Pure Rust, no OpenCV.
//!
//! Per pixel inside a marker's projected outline (its white quiet zone included), S x S
//! sub-samples (default 4 x 4, placed as jittered N-rooks so that edges parallel to the pixel
//! grid are not quantised to 1/S px) are cast as rays: the pixel centre is undistorted exactly by
//! Newton's method (warm-started from the neighbouring pixel), the sub-samples use the first-
//! order expansion of that inverse about the centre (error below 1e-4 px for realistic
//! lenses; with tilted-sensor coefficients every sub-sample is inverted exactly), and each ray
//! is intersected with every front-facing marker plane, the nearest hit reading the marker's
//! cell (black border, data bits, white quiet zone). Pixel-centre convention: pixel (i, j)
//! spans [i - 0.5, i + 0.5] x [j - 0.5, j + 0.5]. Elsewhere the image is a smooth textured
//! background. Then a Gaussian blur (sigma px) of the radiance, exposure
//! (grey = gain * 255 * radiance + offset), Gaussian noise (sigma grey levels, seeded) and
//! rounding to 8 bits. The ray casting ([`render_radiance`]) and the rest
//! ([`Radiance::expose`]) can also be run apart, to see one scene through several blurs and
//! noises for the price of one ray casting.
#![allow(clippy::neg_cmp_op_on_partial_ord)] // `!(x > 0.0)` is meant: it also rejects NaN.

use nalgebra::{Point3, Vector3};

use super::camera::CameraModel;
use super::dictionary::{MarkerPattern, MarkerPatterns};
use super::image::GreyImage;
use super::rig::Rig;
use super::VisionError;
use crate::geometry::Pose;

/// A rig placed in front of the camera.
#[derive(Debug, Clone, Copy)]
pub struct RigInScene<'a> {
    pub rig: &'a Rig,
    pub camera_from_rig: Pose,
}

/// Rendering parameters, with their defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions {
    /// Sub-samples per pixel side (default 4: 16 rays per pixel).
    pub supersampling: u32,
    /// Gaussian blur of the optics, px (default 0.6).
    pub blur_sigma_px: f64,
    /// Gaussian noise, grey levels (default 2.0).
    pub noise_sigma: f64,
    /// Seed of the noise (default 1).
    pub seed: u64,
    /// Exposure gain (default 1.0) and offset in grey levels (default 0.0).
    pub gain: f64,
    pub offset: f64,
    /// Reflectance of the ink (default 0.08) and of the paper (default 0.88).
    pub black: f64,
    pub white: f64,
    /// Width of the white quiet zone around the marker, in cells (default 2.0). OpenCV 4.6's
    /// detector merges a marker with the edge of its quiet zone (and then rejects both) when
    /// the zone is narrower than about 0.2 marker sides (1.6 cells of a 6x6 marker) and the
    /// surroundings are darker, as a real print on a dark mount would be.
    pub quiet_zone_cells: f64,
    /// Whether the background is textured (default) or flat mid grey.
    pub textured_background: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            supersampling: 4,
            blur_sigma_px: 0.6,
            noise_sigma: 2.0,
            seed: 1,
            gain: 1.0,
            offset: 0.0,
            black: 0.08,
            white: 0.88,
            quiet_zone_cells: 2.0,
            textured_background: true,
        }
    }
}

/// The exact pixel positions of every marker corner of a rig (OpenCV order), by marker:
/// `(id, corners)`, `None` for a marker with a corner behind the camera.
pub fn true_corners_px(
    camera: &CameraModel,
    rig: &Rig,
    camera_from_rig: &Pose,
) -> Vec<(u32, Option<[[f64; 2]; 4]>)> {
    rig.markers
        .iter()
        .map(|m| {
            let mut c = [[0.0; 2]; 4];
            for (k, p) in m.corners_mm.iter().enumerate() {
                match camera.project(&(camera_from_rig * Point3::from(*p)).coords) {
                    Some(q) => c[k] = [q.x, q.y],
                    None => return (m.id, None),
                }
            }
            (m.id, Some(c))
        })
        .collect()
}

/// Whether a marker of a rig faces the camera (its printed side is visible) at this pose.
pub fn faces_camera(rig: &Rig, marker_index: usize, camera_from_rig: &Pose) -> bool {
    let m = &rig.markers[marker_index];
    let c = camera_from_rig * Point3::from(m.centre_mm());
    let n = camera_from_rig.rotation * m.front_normal();
    // The camera (origin) must be on the front side.
    (-c.coords).dot(&n) > 0.0
}

/// A marker prepared for ray casting, in the camera frame.
struct Quad<'a> {
    /// Top-left corner (mm), and the edge vectors along the rows (to top-right) and the
    /// columns (to bottom-left), each of length `side`.
    origin: Vector3<f64>,
    u: Vector3<f64>,
    v: Vector3<f64>,
    normal: Vector3<f64>,
    inv_side2: f64,
    pattern: &'a MarkerPattern,
    quiet: f64,
    bbox: [i64; 4],
}

/// Small deterministic generator (SplitMix64): the renderer's only randomness.
struct SplitMix(u64);

impl SplitMix {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// A pair of standard normal numbers (Box-Muller).
    fn normal_pair(&mut self) -> (f64, f64) {
        let (a, b) = (self.uniform(), self.uniform());
        let r = (-2.0 * a.ln()).sqrt();
        let t = std::f64::consts::TAU * b;
        (r * t.cos(), r * t.sin())
    }
}

fn hash2(x: i64, y: i64, seed: u64) -> f64 {
    let mut s = SplitMix(
        seed ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F),
    );
    s.uniform()
}

/// Smooth value-noise background texture (radiance 0.2..0.7) at a pixel position.
fn background(u: f64, v: f64, seed: u64, textured: bool) -> f64 {
    if !textured {
        return 0.45;
    }
    let mut val = 0.0;
    let mut amp = 0.5;
    let mut total = 0.0;
    for (octave, cell) in [40.0, 13.0, 4.5].iter().enumerate() {
        let (x, y) = (u / cell, v / cell);
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
        let s = seed.wrapping_add(octave as u64 * 7919);
        let (ix, iy) = (x0 as i64, y0 as i64);
        let a = hash2(ix, iy, s);
        let b = hash2(ix + 1, iy, s);
        let c = hash2(ix, iy + 1, s);
        let d = hash2(ix + 1, iy + 1, s);
        val += amp * ((a * (1.0 - sx) + b * sx) * (1.0 - sy) + (c * (1.0 - sx) + d * sx) * sy);
        total += amp;
        amp *= 0.5;
    }
    0.2 + 0.5 * val / total
}

impl<'a> Quad<'a> {
    /// Radiance at the nearest hit of a ray (camera frame, any scale), with its depth.
    #[inline]
    fn hit(&self, ray: &Vector3<f64>, white: f64, black: f64) -> Option<(f64, f64)> {
        let denom = ray.dot(&self.normal);
        if denom.abs() < 1e-12 {
            return None;
        }
        let t = self.origin.dot(&self.normal) / denom;
        if !(t > 0.0) {
            return None;
        }
        let p = ray * t - self.origin;
        let a = p.dot(&self.u) * self.inv_side2;
        let b = p.dot(&self.v) * self.inv_side2;
        let q = self.quiet;
        if a < -q || a >= 1.0 + q || b < -q || b >= 1.0 + q {
            return None;
        }
        if !(0.0..1.0).contains(&a) || !(0.0..1.0).contains(&b) {
            return Some((white, t));
        }
        let n = self.pattern.cells as f64;
        let (col, row) = ((a * n) as u32, (b * n) as u32);
        let black_cell = self.pattern.is_black(
            col.min(self.pattern.cells - 1),
            row.min(self.pattern.cells - 1),
        );
        Some((if black_cell { black } else { white }, t))
    }
}

/// Renders the rigs into a `camera.width_px` x `camera.height_px` grey image.
pub fn render(
    camera: &CameraModel,
    scene: &[RigInScene],
    patterns: &MarkerPatterns,
    options: &RenderOptions,
) -> Result<GreyImage, VisionError> {
    render_radiance(camera, scene, patterns, options).map(|r| r.expose(options))
}

/// The scene's radiance per pixel (reflectance 0..1, each pixel the mean of its sub-samples),
/// before blur, exposure and noise: the expensive ray casting, done once when the same scene
/// is to be seen through several blurs and noises ([`Radiance::expose`]; `render` is the two
/// in a row). Uses `supersampling`, `seed` (the sub-samples' jitter and the background),
/// `black`, `white`, `quiet_zone_cells` and `textured_background` of the options.
pub fn render_radiance(
    camera: &CameraModel,
    scene: &[RigInScene],
    patterns: &MarkerPatterns,
    options: &RenderOptions,
) -> Result<Radiance, VisionError> {
    camera.validate()?;
    let (w, h) = (camera.width_px as usize, camera.height_px as usize);
    let ss = options.supersampling.clamp(1, 16) as usize;
    // Prepare the front-facing markers.
    let mut quads: Vec<Quad> = Vec::new();
    for item in scene {
        for (k, m) in item.rig.markers.iter().enumerate() {
            if !faces_camera(item.rig, k, &item.camera_from_rig) {
                continue;
            }
            let pattern = patterns.get(item.rig.dictionary, m.id).ok_or_else(|| {
                VisionError::Usage(format!(
                    "render: no bit pattern loaded for {} id {}",
                    item.rig.dictionary.name, m.id
                ))
            })?;
            let c: Vec<Vector3<f64>> = m
                .corners_mm
                .iter()
                .map(|p| (item.camera_from_rig * Point3::from(*p)).coords)
                .collect();
            let (origin, u, v) = (c[0], c[1] - c[0], c[3] - c[0]);
            let side2 = 0.5 * (u.norm_squared() + v.norm_squared());
            let quiet = options.quiet_zone_cells.max(0.0) / pattern.cells as f64;
            // Bounding box from points along the quiet zone's outline (distortion bends edges).
            let mut bbox = [i64::MAX, i64::MAX, i64::MIN, i64::MIN];
            let mut behind = false;
            for e in 0..4 {
                for s in 0..=16 {
                    let f = s as f64 / 16.0 * (1.0 + 2.0 * quiet) - quiet;
                    let (a, b) = match e {
                        0 => (f, -quiet),
                        1 => (1.0 + quiet, f),
                        2 => (f, 1.0 + quiet),
                        _ => (-quiet, f),
                    };
                    match camera.project(&(origin + u * a + v * b)) {
                        Some(p)
                            if p.x.is_finite()
                                && p.y.is_finite()
                                && p.x.abs() < 1e7
                                && p.y.abs() < 1e7 =>
                        {
                            bbox[0] = bbox[0].min(p.x.floor() as i64 - 2);
                            bbox[1] = bbox[1].min(p.y.floor() as i64 - 2);
                            bbox[2] = bbox[2].max(p.x.ceil() as i64 + 2);
                            bbox[3] = bbox[3].max(p.y.ceil() as i64 + 2);
                        }
                        _ => behind = true,
                    }
                }
            }
            if behind {
                bbox = [0, 0, w as i64 - 1, h as i64 - 1];
            }
            bbox = [
                bbox[0].max(0),
                bbox[1].max(0),
                bbox[2].min(w as i64 - 1),
                bbox[3].min(h as i64 - 1),
            ];
            if bbox[0] > bbox[2] || bbox[1] > bbox[3] {
                continue;
            }
            quads.push(Quad {
                origin,
                u,
                v,
                normal: u.cross(&v),
                inv_side2: 1.0 / side2,
                pattern,
                quiet,
                bbox,
            });
        }
    }

    let (white, black) = (options.white, options.black);
    let mut radiance = vec![0f32; w * h];
    let tilt = camera.distortion.has_tilt();
    let mut active: Vec<usize> = Vec::with_capacity(quads.len());
    for y in 0..h {
        let row_quads: Vec<usize> = (0..quads.len())
            .filter(|&q| quads[q].bbox[1] <= y as i64 && y as i64 <= quads[q].bbox[3])
            .collect();
        let mut guess: Option<(f64, f64)> = None;
        for x in 0..w {
            active.clear();
            active.extend(
                row_quads
                    .iter()
                    .copied()
                    .filter(|&q| quads[q].bbox[0] <= x as i64 && x as i64 <= quads[q].bbox[2]),
            );
            let (u0, v0) = (x as f64, y as f64);
            if active.is_empty() {
                radiance[y * w + x] =
                    background(u0, v0, options.seed, options.textured_background) as f32;
                guess = None;
                continue;
            }
            // Exact inverse at the pixel centre, linearised for the sub-samples.
            let (xd, yd) = (
                (u0 - camera.cx_px) / camera.fx_px,
                (v0 - camera.cy_px) / camera.fy_px,
            );
            let lin = if tilt {
                None
            } else {
                camera
                    .distortion
                    .undistort_no_tilt_from(xd, yd, guess.unwrap_or((xd, yd)))
            };
            guess = lin.map(|l| l.0);
            let mut sum = 0.0;
            let mut count = 0usize;
            // N-rooks sub-samples with jitter: every sub-sample has its own column and row of
            // an n x n grid (n = S*S), randomly placed inside its cell. A regular S x S grid
            // quantises the position of an edge parallel to the pixel grid to 1/S px (0.25 px
            // for 4x4), a staircase the corner tests measured as 0.1 px errors; this pattern
            // makes the expected coverage the exact area.
            let n = (ss * ss) as f64;
            let mut jitter = SplitMix(
                options.seed ^ ((y as u64) << 32 | x as u64).wrapping_mul(0xA24B_AED4_963E_E407),
            );
            for sy in 0..ss {
                for sx in 0..ss {
                    let du = ((sy * ss + sx) as f64 + jitter.uniform()) / n - 0.5;
                    let dv = ((sx * ss + sy) as f64 + jitter.uniform()) / n - 0.5;
                    let ray = match lin {
                        Some(((cx, cy), j)) => {
                            let (ex, ey) = (du / camera.fx_px, dv / camera.fy_px);
                            Some(Vector3::new(
                                cx + j[0] * ex + j[1] * ey,
                                cy + j[2] * ex + j[3] * ey,
                                1.0,
                            ))
                        }
                        None => camera.pixel_to_ray(u0 + du, v0 + dv),
                    };
                    let mut best: Option<(f64, f64)> = None;
                    if let Some(ray) = ray {
                        for &q in &active {
                            if let Some((val, t)) = quads[q].hit(&ray, white, black) {
                                if best.is_none_or(|(_, bt)| t < bt) {
                                    best = Some((val, t));
                                }
                            }
                        }
                    }
                    sum += match best {
                        Some((val, _)) => val,
                        None => {
                            background(u0 + du, v0 + dv, options.seed, options.textured_background)
                        }
                    };
                    count += 1;
                }
            }
            radiance[y * w + x] = (sum / count as f64) as f32;
        }
    }
    Ok(Radiance {
        width_px: camera.width_px,
        height_px: camera.height_px,
        radiance,
    })
}

/// A rendered scene before the optics' blur and the sensor: see [`render_radiance`].
#[derive(Debug, Clone)]
pub struct Radiance {
    width_px: u32,
    height_px: u32,
    radiance: Vec<f32>,
}

impl Radiance {
    /// This radiance through a Gaussian blur of `blur_sigma_px` (none for 0): exposing it with
    /// a blur of 0 is exposing the unblurred one with that blur, for one blur of many noises.
    pub fn blurred(&self, blur_sigma_px: f64) -> Radiance {
        let mut out = self.clone();
        if blur_sigma_px > 0.0 {
            gaussian_blur(
                &mut out.radiance,
                self.width_px as usize,
                self.height_px as usize,
                blur_sigma_px,
            );
        }
        out
    }

    /// The grey image of this radiance: the Gaussian blur (`blur_sigma_px`), the exposure
    /// (`gain`, `offset`), the noise (`noise_sigma` grey levels, drawn from `seed`) and the
    /// rounding to 8 bits of `options` (its other fields are the ray casting's).
    pub fn expose(&self, options: &RenderOptions) -> GreyImage {
        let (w, h) = (self.width_px as usize, self.height_px as usize);
        let mut blurred;
        let radiance = if options.blur_sigma_px > 0.0 {
            blurred = self.radiance.clone();
            gaussian_blur(&mut blurred, w, h, options.blur_sigma_px);
            &blurred
        } else {
            &self.radiance
        };
        expose(radiance, w, h, options)
    }
}

fn expose(radiance: &[f32], w: usize, h: usize, options: &RenderOptions) -> GreyImage {
    let mut rng = SplitMix(options.seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ 0x5DEE_CE66);
    let mut image = GreyImage::filled(w as u32, h as u32, 0);
    let mut spare: Option<f64> = None;
    for (d, r) in image.data_mut().iter_mut().zip(radiance) {
        let n = if options.noise_sigma > 0.0 {
            match spare.take() {
                Some(v) => v,
                None => {
                    let (a, b) = rng.normal_pair();
                    spare = Some(b);
                    a
                }
            }
        } else {
            0.0
        };
        let g = options.gain * 255.0 * *r as f64 + options.offset + options.noise_sigma * n;
        *d = g.round().clamp(0.0, 255.0) as u8;
    }
    image
}

/// The blur kernel's weights before normalisation, exp(-i^2 / (2 sigma^2)) at the integer
/// offsets i = -r..=r, r = ceil(3.5 sigma) px: the one definition of the renderer's blur
/// (`corner_bound` computes the information in an edge from it).
pub fn blur_kernel_weights(sigma_px: f64) -> impl Iterator<Item = f64> {
    let r = (3.5 * sigma_px).ceil().max(0.0) as isize;
    (-r..=r).map(move |i| {
        if i == 0 {
            1.0 // also for sigma 0 (no blur): the kernel is then this one weight
        } else {
            (-(i as f64).powi(2) / (2.0 * sigma_px * sigma_px)).exp()
        }
    })
}

/// Separable Gaussian blur in place, borders clamped.
fn gaussian_blur(img: &mut [f32], w: usize, h: usize, sigma: f64) {
    let r = (3.5 * sigma).ceil() as isize;
    let mut k: Vec<f32> = blur_kernel_weights(sigma).map(|v| v as f32).collect();
    let s: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    let mut tmp = vec![0f32; w * h];
    for y in 0..h {
        let row = &img[y * w..(y + 1) * w];
        for x in 0..w {
            let mut acc = 0.0;
            for (j, kv) in k.iter().enumerate() {
                let xx = (x as isize + j as isize - r).clamp(0, w as isize - 1) as usize;
                acc += kv * row[xx];
            }
            tmp[y * w + x] = acc;
        }
    }
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (j, kv) in k.iter().enumerate() {
                let yy = (y as isize + j as isize - r).clamp(0, h as isize - 1) as usize;
                acc += kv * tmp[yy * w + x];
            }
            img[y * w + x] = acc;
        }
    }
}
