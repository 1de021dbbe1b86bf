//! The Cramér–Rao lower bound of a marker corner found as the intersection of two fitted
//! straight edges: the smallest rms error (px) any unbiased estimator can reach from the pixels
//! it used, given the optics' blur, the sensor's noise, the contrast and how much of each edge
//! went into the fit. It is the yardstick of the edge fit (`corners`): how far that fit is
//! from the best the image allows. Owns the formula, the information in an edge under the
//! renderer's imaging, and the bound of each corner of a refined marker measured from its
//! image. Must not touch the refinement: it only reads where the fit looks
//! (`corners::side_spans_px`).
//!
//! # Derivation
//!
//! **The offset of one edge.** Near a straight edge with unit normal n (towards the bright
//! side) at offset d the noise-free image is I(p) = dark + C S(n.p - d): C the contrast in grey
//! levels, S the blurred step, the ideal step convolved with the imaging's point spread, whose
//! slope S' = l is the line spread function (the point spread projected on n, unit area). Every
//! pixel adds independent Gaussian noise of variance sigma_n^2. The Fisher information of d is
//! the sum over pixels of (dI/dd)^2 / sigma_n^2 = C^2 l(n.p - d)^2 / sigma_n^2. The pixels at
//! one place along the edge sample l once per px across it, and averaged over where the edge
//! falls between pixel centres that sum is the integral, so the information per px of edge
//! length is
//!
//! ```text
//! J = C^2 E / sigma_n^2,   E = integral of l(u)^2 du   (1/px)
//! ```
//!
//! For a Gaussian blur of sigma_b sampled at points, l is the normal density of sigma_b and
//! E = 1 / (2 sqrt(pi) sigma_b): J = C^2 / (2 sqrt(pi) sigma_b sigma_n^2).
//!
//! **A line.** Along the edge the offset at arc length s from the corner is d + a s (a a small
//! angle). The fit uses the stretch s in [g, g + L] (`gap_px`, `used_length_px`); its
//! information about (d, a) is J [[L, L m], [L m, L m^2 + L^3/12]], m = g + L/2 the stretch's
//! centre. Inverted, the variance of the line's offset at the corner (s = 0) is
//!
//! ```text
//! v = (1 + 12 m^2 / L^2) / (J L)
//! ```
//!
//! 1/(J L) at the stretch's centre plus its angle's variance 12/(J L^3) times the lever arm m
//! squared: 4/(J L) for a stretch reaching the corner.
//!
//! **The corner.** The two lines n_k . p = d_k come from different pixels, so their errors are
//! independent. The corner solves N p = d, N the matrix of rows n_1, n_2; its covariance is
//! N^-1 diag(v_1, v_2) N^-T, and with theta the angle between the edges its trace is
//! (v_1 + v_2) / sin^2 theta:
//!
//! ```text
//! rms = sqrt(v_1 + v_2) / |sin theta|
//! ```
//!
//! So the bound is proportional to sigma_n and to 1/C, to sqrt(sigma_b) for a point-sampled
//! Gaussian (roughly, with the pixel box), and to L^-1/2 for a stretch of fixed proportions.
//!
//! # Which imaging: the pixel box
//!
//! The renderer averages S x S rays over each pixel (supersampling): each pixel integrates the
//! radiance over its unit square, and then the pixel image is blurred by a sampled Gaussian,
//! the weights exp(-i^2 / 2 sigma_b^2) at integer offsets |i| <= ceil(3.5 sigma_b), normalised
//! (`render::blur_kernel_weights`). Its point spread is the sum of k_i k_j times the unit
//! square at (i, j), and l is that projected on n: every kernel point spread into the
//! trapezoid that is the unit square's shadow on n. [`PixelSampling::Rendered`] computes E
//! from exactly that (numerically, at 1/64 px; along a pixel axis E = sum of k_i^2, exact):
//! the model of the renderer's images, and of a real sensor too, whose pixels also integrate
//! their area. [`PixelSampling::Point`] is the textbook point-sampled Gaussian. They differ
//! most at small blur: at sigma_b = 0.5 px the sampled kernel is narrower than the Gaussian
//! (variance 0.21 px^2, not 0.25) and the box has sharp sides, so along an axis E is 0.64/px
//! against 0.56/px point-sampled, the bound 6 % lower; from 1 px on they agree within 4 %
//! (the box's variance 1/12 px^2 is then small beside sigma_b^2). The tests against rendered
//! images use `Rendered`.
//!
//! The 8-bit rounding is noise too: uniform over one grey level, variance 1/12 grey levels^2
//! (`rounding_step_grey`), added to sigma_n^2 (8 % of it at sigma_n = 1). Levels and blur are
//! taken as known: the bound of the offset alone. A fit that must find the levels from the
//! same pixels loses information wherever the blur leaves little flat ground on either side
//! (why the corner refinement pools the levels of a marker's four sides: `corners`).
//!
//! Pure; the per-marker figures sample the image bilinearly. Inputs that are not finite, not
//! positive where they must be, or parallel edges give `None`, never a panic.
#![allow(clippy::neg_cmp_op_on_partial_ord)] // `!(x > 0.0)` is meant: it also rejects NaN.

use nalgebra::{Matrix2, Vector2};

use super::corners::{side_frame, side_spans_px, SideSpan};
use super::image::GreyImage;
use super::render::blur_kernel_weights;

/// How the image samples the blurred step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelSampling {
    /// Point samples of the Gaussian-blurred step: E = 1 / (2 sqrt(pi) sigma_b).
    Point,
    /// Each pixel integrates its unit square, then the renderer's sampled Gaussian kernel
    /// blurs the pixel image (what `render` does; see the module doc).
    Rendered,
}

/// How the pixels see an edge: the optics, the sensor and the image's sampling.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Imaging {
    /// Gaussian blur of the optics, px (sigma; `render`'s `blur_sigma_px`).
    pub blur_sigma_px: f64,
    /// Sensor noise per pixel, grey levels (sigma; `render`'s `noise_sigma`).
    pub noise_sigma_grey: f64,
    /// The step of the image's rounding, grey levels: 1 for 8-bit images, 0 for none. Adds
    /// step^2 / 12 to the noise variance.
    pub rounding_step_grey: f64,
    pub sampling: PixelSampling,
}

impl Imaging {
    /// An 8-bit image as `render` makes it: the pixel box, the sampled kernel, rounding to
    /// whole grey levels.
    pub fn rendered(blur_sigma_px: f64, noise_sigma_grey: f64) -> Self {
        Imaging {
            blur_sigma_px,
            noise_sigma_grey,
            rounding_step_grey: 1.0,
            sampling: PixelSampling::Rendered,
        }
    }

    /// The sigma of the blurred step an edge shows, px: the blur's, and with the pixel box
    /// its variance 1/12 px^2 added (of the sampled kernel for `Rendered`).
    pub fn edge_sigma_px(&self) -> f64 {
        match self.sampling {
            PixelSampling::Point => self.blur_sigma_px,
            PixelSampling::Rendered => {
                let weights: Vec<f64> = blur_kernel_weights(self.blur_sigma_px).collect();
                let total: f64 = weights.iter().sum();
                let r = (weights.len() / 2) as f64;
                let variance: f64 = weights
                    .iter()
                    .enumerate()
                    .map(|(i, w)| w / total * (i as f64 - r).powi(2))
                    .sum();
                (variance + 1.0 / 12.0).sqrt()
            }
        }
    }

    /// The noise variance a pixel carries, grey levels^2: the sensor's and the rounding's.
    pub fn noise_variance_grey2(&self) -> f64 {
        self.noise_sigma_grey * self.noise_sigma_grey
            + self.rounding_step_grey * self.rounding_step_grey / 12.0
    }
}

/// How much of one edge a corner's fit used, and what it looked like.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EdgeUse {
    /// Direction of the edge in the image, away from the corner (any length but zero).
    pub direction: [f64; 2],
    /// Bright side minus dark side, grey levels.
    pub contrast_grey: f64,
    /// From the corner to where the used stretch begins, px along the edge.
    pub gap_px: f64,
    /// Length of the stretch the fit used, px.
    pub used_length_px: f64,
}

/// The bound of one corner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CornerBound {
    /// sqrt of the covariance's trace: the smallest rms length of the corner's error, px.
    pub rms_px: f64,
    /// The corner's covariance (x, y), px^2.
    pub covariance_px2: Matrix2<f64>,
    /// Each edge's line offset at the corner, its standard deviation, px.
    pub edge_offset_sigma_px: [f64; 2],
}

/// E, the integral of the squared line spread function across an edge with unit normal
/// `normal`, 1/px: the information per px of edge length is contrast^2 E / noise variance.
pub fn spread_energy_per_px(
    blur_sigma_px: f64,
    sampling: PixelSampling,
    normal: [f64; 2],
) -> Option<f64> {
    let norm = (normal[0] * normal[0] + normal[1] * normal[1]).sqrt();
    if !(norm > 1e-12) || !norm.is_finite() || !blur_sigma_px.is_finite() {
        return None;
    }
    let n = [normal[0] / norm, normal[1] / norm];
    match sampling {
        PixelSampling::Point => {
            (blur_sigma_px > 0.0).then(|| 1.0 / (2.0 * std::f64::consts::PI.sqrt() * blur_sigma_px))
        }
        PixelSampling::Rendered => {
            // A blur above 50 px is no marker edge any more (and a kernel of 10^4 taps).
            (0.0..=50.0)
                .contains(&blur_sigma_px)
                .then(|| rendered_spread_energy(blur_sigma_px, n))
        }
    }
}

/// E of the renderer's imaging: the sampled kernel's points (i, j) projected on the normal,
/// each spread into the unit square's shadow (a trapezoid), the sum squared and integrated on
/// a 1/64 px grid whose cell boundaries fall on the half-integers (so an axis-parallel edge,
/// a sum of boxes, is integrated exactly).
fn rendered_spread_energy(blur_sigma_px: f64, n: [f64; 2]) -> f64 {
    let mut weights: Vec<f64> = blur_kernel_weights(blur_sigma_px).collect();
    let total: f64 = weights.iter().sum();
    weights.iter_mut().for_each(|w| *w /= total);
    let r = (weights.len() / 2) as f64;
    let (c, s) = (n[0].abs(), n[1].abs());
    let (wide, narrow) = (c.max(s), c.min(s));
    let half_shadow = 0.5 * (wide + narrow);
    let extent = (r * (c + s) + half_shadow).ceil() + 0.5;
    const STEP: f64 = 1.0 / 64.0;
    let cells = (2.0 * extent / STEP).round() as usize;
    let mut spread = vec![0.0f64; cells];
    for (i, wi) in weights.iter().enumerate() {
        for (j, wj) in weights.iter().enumerate() {
            let centre = (i as f64 - r) * n[0] + (j as f64 - r) * n[1];
            let w = wi * wj;
            let lo = (((centre - half_shadow + extent) / STEP).floor().max(0.0)) as usize;
            let hi = (((centre + half_shadow + extent) / STEP).ceil() as usize).min(cells);
            for (g, v) in spread.iter_mut().enumerate().take(hi).skip(lo) {
                let u = -extent + (g as f64 + 0.5) * STEP - centre;
                *v += w * square_shadow(u, wide, narrow);
            }
        }
    }
    spread.iter().map(|v| v * v).sum::<f64>() * STEP
}

/// The unit square's shadow on a direction (cosines `wide` >= `narrow`): the unit-area
/// trapezoid, two boxes of widths `wide` and `narrow` convolved, at `u` px from its centre.
fn square_shadow(u: f64, wide: f64, narrow: f64) -> f64 {
    let u = u.abs();
    if u >= 0.5 * (wide + narrow) {
        0.0
    } else if u <= 0.5 * (wide - narrow) {
        1.0 / wide
    } else {
        (0.5 * (wide + narrow) - u) / (wide * narrow)
    }
}

/// Fisher information of an edge's offset per px of edge length, 1/px^2 per px: J =
/// contrast^2 E / noise variance. `normal`: the edge's normal (any length but zero).
pub fn edge_information_per_px(
    imaging: &Imaging,
    contrast_grey: f64,
    normal: [f64; 2],
) -> Option<f64> {
    let variance = imaging.noise_variance_grey2();
    if !(variance > 0.0) || !variance.is_finite() || !(contrast_grey > 0.0) {
        return None;
    }
    let e = spread_energy_per_px(imaging.blur_sigma_px, imaging.sampling, normal)?;
    let j = contrast_grey * contrast_grey * e / variance;
    j.is_finite().then_some(j)
}

/// Variance of a fitted line's offset at the corner, px^2: information `information_per_px`
/// (per px of edge) over the stretch [gap, gap + used] from the corner.
pub fn offset_variance_at_corner_px2(
    information_per_px: f64,
    gap_px: f64,
    used_length_px: f64,
) -> Option<f64> {
    if !(information_per_px > 0.0) || !(gap_px >= 0.0) || !(used_length_px > 0.0) {
        return None;
    }
    let lever = gap_px + 0.5 * used_length_px;
    let v = (1.0 + 12.0 * lever * lever / (used_length_px * used_length_px))
        / (information_per_px * used_length_px);
    v.is_finite().then_some(v)
}

/// The Cramér–Rao bound of the corner where two edges meet.
pub fn corner_bound(imaging: &Imaging, edges: &[EdgeUse; 2]) -> Option<CornerBound> {
    let mut normals = [[0.0f64; 2]; 2];
    let mut variances = [0.0f64; 2];
    for (k, e) in edges.iter().enumerate() {
        let len = (e.direction[0] * e.direction[0] + e.direction[1] * e.direction[1]).sqrt();
        if !(len > 1e-12) || !len.is_finite() {
            return None;
        }
        normals[k] = [-e.direction[1] / len, e.direction[0] / len];
        let j = edge_information_per_px(imaging, e.contrast_grey, normals[k])?;
        variances[k] = offset_variance_at_corner_px2(j, e.gap_px, e.used_length_px)?;
    }
    let n = Matrix2::new(normals[0][0], normals[0][1], normals[1][0], normals[1][1]);
    // |det N| is the sine of the angle between the edges.
    if !(n.determinant().abs() > 1e-6) {
        return None;
    }
    let inv = n.try_inverse()?;
    let covariance =
        inv * Matrix2::from_diagonal(&Vector2::new(variances[0], variances[1])) * inv.transpose();
    let rms = covariance.trace().sqrt();
    rms.is_finite().then_some(CornerBound {
        rms_px: rms,
        covariance_px2: covariance,
        edge_offset_sigma_px: [variances[0].sqrt(), variances[1].sqrt()],
    })
}

/// The bound of each corner (OpenCV order TL, TR, BR, BL, as `corners_px`) of a refined
/// marker with `cells` cells per side (border included), measured from its image: each side's
/// contrast from the dark border and the white quiet zone (bilinear samples half a cell inside
/// and half a cell outside the side, over the stretch the fit uses, averaged), the stretches
/// the fit uses from `corners::side_spans_px` at the edge blur `imaging` implies (the fit
/// sizes them by its own fitted blur, which comes out within a few per cent of it), the blur
/// and noise from `imaging` (a render knows them). `None` when a side is too short, too
/// foreshortened or shows no dark-to-bright contrast.
pub fn marker_corner_bounds(
    image: &GreyImage,
    corners_px: &[[f64; 2]; 4],
    cells: u32,
    imaging: &Imaging,
) -> Option<[CornerBound; 4]> {
    if cells == 0 || corners_px.iter().flatten().any(|v| !v.is_finite()) {
        return None;
    }
    let c = corners_px;
    let spans = side_spans_px(c, cells, imaging.edge_sigma_px())?;
    // Per side i (corner i to corner i + 1): unit direction and contrast.
    let mut sides = [([0.0f64; 2], 0.0f64); 4];
    for (i, side) in sides.iter_mut().enumerate() {
        let (_, t, outward, cell_px) = side_frame(c, i, cells)?;
        let contrast = side_contrast_grey(image, c[i], t, outward, cell_px, &spans[i])?;
        *side = (t, contrast);
    }
    let mut out = [CornerBound {
        rms_px: 0.0,
        covariance_px2: Matrix2::zeros(),
        edge_offset_sigma_px: [0.0; 2],
    }; 4];
    for (i, bound) in out.iter_mut().enumerate() {
        // Corner i ends side i - 1 and starts side i.
        let prev = (i + 3) % 4;
        let ((t_prev, contrast_prev), (t_next, contrast_next)) = (sides[prev], sides[i]);
        *bound = corner_bound(
            imaging,
            &[
                EdgeUse {
                    direction: [-t_prev[0], -t_prev[1]],
                    contrast_grey: contrast_prev,
                    gap_px: spans[prev].gap_end_px,
                    used_length_px: spans[prev].used_px,
                },
                EdgeUse {
                    direction: t_next,
                    contrast_grey: contrast_next,
                    gap_px: spans[i].gap_start_px,
                    used_length_px: spans[i].used_px,
                },
            ],
        )?;
    }
    Some(out)
}

/// Mean bright (half a cell outside) minus mean dark (half a cell inside) along the stretch
/// of the side the fit uses, from `a` along `t`, sampled every px; `None` without a positive
/// contrast or with a sample off the image.
fn side_contrast_grey(
    image: &GreyImage,
    a: [f64; 2],
    t: [f64; 2],
    outward: [f64; 2],
    cell_px: f64,
    span: &SideSpan,
) -> Option<f64> {
    if !(cell_px > 0.0) {
        return None;
    }
    let count = (span.used_px.floor() as usize).max(1) + 1;
    let (mut dark, mut bright) = (0.0, 0.0);
    let half = 0.5 * cell_px;
    for k in 0..count {
        let s = span.gap_start_px + span.used_px * k as f64 / (count - 1) as f64;
        let p = [a[0] + t[0] * s, a[1] + t[1] * s];
        dark += image.bilinear(p[0] - outward[0] * half, p[1] - outward[1] * half)?;
        bright += image.bilinear(p[0] + outward[0] * half, p[1] + outward[1] * half)?;
    }
    let contrast = (bright - dark) / count as f64;
    (contrast > 0.0).then_some(contrast)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::step_edge::normal_cdf_pdf;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    fn point(blur_sigma_px: f64, noise_sigma_grey: f64) -> Imaging {
        Imaging {
            blur_sigma_px,
            noise_sigma_grey,
            rounding_step_grey: 0.0,
            sampling: PixelSampling::Point,
        }
    }

    fn square_corner(contrast_grey: f64, used_length_px: f64, gap_px: f64) -> [EdgeUse; 2] {
        [
            EdgeUse {
                direction: [1.0, 0.0],
                contrast_grey,
                gap_px,
                used_length_px,
            },
            EdgeUse {
                direction: [0.0, 1.0],
                contrast_grey,
                gap_px,
                used_length_px,
            },
        ]
    }

    fn rms(imaging: &Imaging, edges: &[EdgeUse; 2]) -> f64 {
        corner_bound(imaging, edges).unwrap().rms_px
    }

    #[test]
    fn the_bound_scales_with_noise_blur_contrast_and_length() {
        let base = rms(&point(1.0, 2.0), &square_corner(200.0, 40.0, 5.0));
        let close = |a: f64, b: f64| (a / b - 1.0).abs() < 1e-9;
        // Proportional to the noise and inverse to the contrast.
        assert!(close(
            rms(&point(1.0, 6.0), &square_corner(200.0, 40.0, 5.0)),
            3.0 * base
        ));
        assert!(close(
            rms(&point(1.0, 2.0), &square_corner(50.0, 40.0, 5.0)),
            4.0 * base
        ));
        // sqrt(blur) for point samples of a Gaussian.
        assert!(close(
            rms(&point(4.0, 2.0), &square_corner(200.0, 40.0, 5.0)),
            2.0 * base
        ));
        // length^-1/2 for a stretch of the same proportions (the gap scales with it).
        assert!(close(
            rms(&point(1.0, 2.0), &square_corner(200.0, 160.0, 20.0)),
            0.5 * base
        ));
        // The closed form: v = (1 + 12 m^2 / L^2) / (J L), rms = sqrt(2 v) at a right angle.
        let j = 200.0f64.powi(2) / (2.0 * std::f64::consts::PI.sqrt() * 1.0 * 4.0);
        let m: f64 = 5.0 + 20.0;
        let v = (1.0 + 12.0 * m * m / 1600.0) / (j * 40.0);
        assert!(close(base, (2.0 * v).sqrt()));
        // With the pixel box, roughly sqrt(blur) once the blur is wider than the pixel.
        let rendered = |blur: f64| {
            rms(
                &Imaging::rendered(blur, 2.0),
                &square_corner(200.0, 40.0, 5.0),
            )
        };
        let ratio = rendered(2.0) / rendered(1.0);
        assert!((ratio / 2f64.sqrt() - 1.0).abs() < 0.05, "ratio {ratio}");
        // Steeper below 1 px: the kernel sampled at 0.5 px is narrower than the Gaussian, so
        // the renderer's edge at 0.5 px is sharper than sqrt(blur) predicts (sqrt 2.27 along an
        // axis, E = 0.641 against 0.282 per px).
        let ratio = rendered(1.0) / rendered(0.5);
        assert!(ratio > 1.45 && ratio < 1.56, "ratio {ratio}");
    }

    #[test]
    fn the_angle_between_the_edges_divides_by_its_sine() {
        let imaging = point(1.5, 4.0);
        let square = rms(&imaging, &square_corner(180.0, 30.0, 3.0));
        let mut edges = square_corner(180.0, 30.0, 3.0);
        let theta = 50f64.to_radians();
        edges[1].direction = [theta.cos(), theta.sin()];
        let acute = corner_bound(&imaging, &edges).unwrap();
        assert!((acute.rms_px * theta.sin() / square - 1.0).abs() < 1e-9);
        // The covariance is symmetric and positive definite; its trace is rms^2.
        let c = acute.covariance_px2;
        assert!((c[(0, 1)] - c[(1, 0)]).abs() < 1e-15 && c.determinant() > 0.0);
        assert!((c.trace() - acute.rms_px.powi(2)).abs() < 1e-15);
    }

    #[test]
    fn the_rendered_spread_matches_the_kernel_along_an_axis() {
        for blur in [0.0, 0.5, 1.0, 2.5] {
            let k: Vec<f64> = blur_kernel_weights(blur).collect();
            let total: f64 = k.iter().sum();
            let want: f64 = k.iter().map(|w| (w / total).powi(2)).sum();
            for normal in [[1.0, 0.0], [0.0, -3.0]] {
                let e = spread_energy_per_px(blur, PixelSampling::Rendered, normal).unwrap();
                assert!((e / want - 1.0).abs() < 1e-9, "blur {blur}: {e} vs {want}");
            }
        }
        // No blur, 45 degrees: the square's shadow is a triangle of half-width 1/sqrt 2, whose
        // squared integral is 2 / (3 (1/sqrt 2)) = 0.9428.
        let e = spread_energy_per_px(0.0, PixelSampling::Rendered, [1.0, 1.0]).unwrap();
        assert!((e - 2.0 * 2f64.sqrt() / 3.0).abs() < 1e-3, "{e}");
        // Wider blur: close to a Gaussian of variance sigma^2 + 1/12 at any angle (the box's
        // flat top keeps it 1 % above along an axis).
        for angle in [0.0f64, 0.3, 0.785] {
            let n = [angle.cos(), angle.sin()];
            let e = spread_energy_per_px(2.0, PixelSampling::Rendered, n).unwrap();
            let gauss = 1.0 / (2.0 * std::f64::consts::PI.sqrt() * (4.0f64 + 1.0 / 12.0).sqrt());
            assert!(
                (e / gauss - 1.0).abs() < 0.02,
                "angle {angle}: {e} vs {gauss}"
            );
        }
        // At 0.5 px the renderer's edge holds more information than the point model's.
        let e = spread_energy_per_px(0.5, PixelSampling::Rendered, [1.0, 0.0]).unwrap();
        let p = spread_energy_per_px(0.5, PixelSampling::Point, [1.0, 0.0]).unwrap();
        assert!(e > 1.1 * p, "{e} vs {p}");
    }

    #[test]
    fn bad_input_gives_none() {
        let good = square_corner(200.0, 40.0, 5.0);
        assert!(corner_bound(&point(0.0, 2.0), &good).is_none());
        assert!(corner_bound(&point(1.0, 0.0), &good).is_none());
        assert!(corner_bound(&point(f64::NAN, 2.0), &good).is_none());
        assert!(corner_bound(&point(1.0, 2.0), &square_corner(0.0, 40.0, 5.0)).is_none());
        assert!(corner_bound(&point(1.0, 2.0), &square_corner(200.0, 0.0, 5.0)).is_none());
        assert!(corner_bound(&point(1.0, 2.0), &square_corner(200.0, 40.0, -1.0)).is_none());
        let mut parallel = good;
        parallel[1].direction = [-1.0, 0.0];
        assert!(corner_bound(&point(1.0, 2.0), &parallel).is_none());
        parallel[1].direction = [0.0, 0.0];
        assert!(corner_bound(&point(1.0, 2.0), &parallel).is_none());
        // No noise at all: no bound to speak of (infinite information).
        let exact = Imaging {
            rounding_step_grey: 0.0,
            ..Imaging::rendered(1.0, 0.0)
        };
        assert!(corner_bound(&exact, &good).is_none());
        let image = GreyImage::filled(64, 64, 128);
        let quad = [[10.0, 10.0], [50.0, 10.0], [50.0, 50.0], [10.0, 50.0]];
        assert!(marker_corner_bounds(&image, &quad, 6, &Imaging::rendered(1.0, 2.0)).is_none());
        assert!(
            marker_corner_bounds(&image, &[[f64::NAN; 2]; 4], 6, &Imaging::rendered(1.0, 2.0))
                .is_none()
        );
    }

    /// Monte Carlo, independent of the corner refinement: rows of point samples of a
    /// Gaussian-blurred step along a slightly tilted straight edge, white Gaussian noise, a
    /// least-squares fit of the line (offset and angle, levels and blur known) by Gauss-Newton;
    /// the spread of the fitted offset at a corner beyond the rows' end against the bound's v,
    /// then two such lines intersected against the corner's rms.
    #[test]
    fn a_least_squares_line_fit_on_a_blurred_step_reaches_the_bound() {
        let (contrast, blur, noise) = (120.0, 0.9, 6.0);
        let (rows, gap) = (24usize, 4.0);
        let imaging = point(blur, noise);
        let j = edge_information_per_px(&imaging, contrast, [1.0, 0.0]).unwrap();
        let v = offset_variance_at_corner_px2(j, gap, rows as f64).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(19);
        let trials = 1500;
        let mut offsets = Vec::with_capacity(trials);
        for _ in 0..trials {
            // Row k sits at s = gap + 0.5 + k from the corner (its px of edge length); its
            // samples across the edge at integer x; the edge at x = d + a s.
            let (d, a) = (rng.gen_range(-0.5..0.5), rng.gen_range(-0.05..0.05));
            let mut samples = [[0.0f64; 17]; 24];
            for (k, row) in samples.iter_mut().enumerate() {
                let s = gap + 0.5 + k as f64;
                for (i, v) in row.iter_mut().enumerate() {
                    let x = i as f64 - 8.0;
                    let n: f64 = rng.sample(StandardNormal);
                    *v = contrast * normal_cdf_pdf((x - d - a * s) / blur).0 + noise * n;
                }
            }
            let (mut dh, mut ah) = (0.0, 0.0);
            for _ in 0..6 {
                let mut m = Matrix2::zeros();
                let mut g = Vector2::zeros();
                for (k, row) in samples.iter().enumerate() {
                    let s = gap + 0.5 + k as f64;
                    for (i, v) in row.iter().enumerate() {
                        let z = (i as f64 - 8.0 - dh - ah * s) / blur;
                        let (cdf, pdf) = normal_cdf_pdf(z);
                        let r = v - contrast * cdf;
                        let slope = -contrast * pdf / blur;
                        let jac = Vector2::new(slope, slope * s);
                        m += jac * jac.transpose();
                        g += jac * r;
                    }
                }
                let step = m.try_inverse().unwrap() * g;
                dh += step[0];
                ah += step[1];
            }
            offsets.push(dh - d);
        }
        let var = offsets.iter().map(|e| e * e).sum::<f64>() / trials as f64;
        let ratio = (var / v).sqrt();
        eprintln!("line offset at the corner: fitted sigma / bound = {ratio:.3}");
        // 1500 trials: the variance is known to about 4 % (1 sigma).
        assert!(
            (ratio - 1.0).abs() < 0.08,
            "fitted sigma / bound = {ratio:.3}"
        );

        // Two independent lines with that offset variance at 70 degrees: the rms of their
        // intersection against the corner bound.
        let theta = 70f64.to_radians();
        let mut edges = [EdgeUse {
            direction: [1.0, 0.0],
            contrast_grey: contrast,
            gap_px: gap,
            used_length_px: rows as f64,
        }; 2];
        edges[1].direction = [theta.cos(), theta.sin()];
        let bound = corner_bound(&imaging, &edges).unwrap();
        let n1 = [0.0, 1.0];
        let n2 = [-theta.sin(), theta.cos()];
        let det = n1[0] * n2[1] - n1[1] * n2[0];
        let mut sum = 0.0;
        for e in offsets.chunks_exact(2) {
            // n1.p = e0, n2.p = e1
            let x = (e[0] * n2[1] - e[1] * n1[1]) / det;
            let y = (n1[0] * e[1] - n2[0] * e[0]) / det;
            sum += x * x + y * y;
        }
        let corner_rms = (sum / (trials / 2) as f64).sqrt();
        let ratio = corner_rms / bound.rms_px;
        eprintln!("corner: rms / bound = {ratio:.3}");
        assert!((ratio - 1.0).abs() < 0.1, "corner rms / bound = {ratio:.3}");
    }
}
