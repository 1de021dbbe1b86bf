//! Unbiased marker corners at the Cramér–Rao bound, by fitting the four outer border edges.
//! OpenCV's SUBPIX refinement is made for chessboard X-corners and pulls the L-corners of a
//! blurred marker about 0.2 px towards its centre; here, instead, each of the four outer
//! border lines is located sub-pixel and the corners are the intersections of adjacent lines.
//!
//! **Edge points, coarse.** From the detector's corners, per side: intensity profiles are
//! sampled (bilinear, 0.5 px steps) across the edge at up to 16 points along it, leaving out
//! the ends near the corners where the neighbouring edge's blur reaches in. The edge is
//! located by area: the position of the ideal step from the profile's dark end (inside, the
//! marker's black border) to its bright end (outside, the white quiet zone) that has the same
//! integral as the profile. That is unbiased for any symmetric blur and, unlike the half-level
//! crossing of interpolated samples, does not depend on where the edge falls between pixel
//! centres: along an edge parallel to the pixel grid that phase is the same for every profile,
//! so a crossing's error (up to 0.1 px) did not average out, and a world rig seen square by
//! the camera came out 1.2 mm off in the joint adjustment (0.01-0.04 mm by area). The
//! half-level crossing is still found, to check there is one clean edge in the window. A
//! total-least-squares line is fitted to each side's points, outliers beyond 3 robust sigmas
//! are dropped and the line refitted. The profile window is sized from the border width across
//! each side (the quad's height over it, per cell), so foreshortened markers stay inside their
//! border. This gets within about 0.1 px.
//!
//! **The blurred-step fit** (`step_fit`). From there the four sides are fitted to the pixels of
//! a band along each as Gaussian-blurred steps (offset, angle and blur per side; one dark level
//! and one contrast for the marker unless its sides disagree), by Gauss-Newton: the
//! maximum-likelihood edges under white noise, which reach the Cramér–Rao bound of the corners
//! (`corner_bound`; `tests/it/corner_bound.rs`: within 1.3 times it from 0.5 to 2.5 px of blur
//! and 1 to 8 grey levels of noise, mostly within 1.1; 1.30 at 0.5 px and 1 grey level). The profiles' area estimate left 3-5 times the bound at
//! small blur (its window's ends are noisy levels, and every sample of the window weighs
//! alike) and was biased at large blur (its window, at most 3.5 px, is narrower than the
//! blurred edge: 0.34 px rms at 2.5 px). A first round on every sixth strip of the bands finds
//! the blur; the bands are then sized by it ([`side_spans_px`]: as wide as the border and the
//! quiet zone stay flat, the stretch clear of the neighbouring edges' blur) and one warm
//! Gauss-Newton step on every pixel finishes. A smooth model fitted where the true edge has
//! another shape errs by an amount that depends on the edge's phase between pixel centres,
//! zero on average: the renderer's blur (a sampled kernel after the pixel's area) makes
//! piecewise-linear edges, on which the fit errs by up to 0.02 px at 0.5 px blur, 0.012 px at
//! 1 px and 0.004 px at 2.5 px on an edge parallel to the pixel grid (for a Gaussian blur of the
//! optics before the pixel, as in a camera, 0.0014 px at 0.5 px). That averages out along a
//! side whose phase cycles; a side whose phase cycles fewer than twice along its stretch (near a
//! pixel axis or diagonal) takes its offset by area instead (`step_fit::area_offset_correction`:
//! exact whatever the shape, noisier). If the fit fails or strays more than 3 px from the
//! coarse corners, a fine pass of edge points (0.25 px steps, 28 points per side, centred on the
//! coarse lines) gives the corners instead.
//!
//! Edge points are found in the (distorted) image; when the camera model is known they are
//! undistorted to ideal pinhole pixels before the line fit (straight lines stay straight there)
//! and the corners distorted back, because lens curvature is not negligible: a 60 px side
//! 400 px off-centre under k1 = -0.12 bows by 0.035 px, which shifted the corners by about
//! 0.02-0.04 px in the tests. The blurred-step fit takes each side's bow from the camera model
//! (the image of the ideal line through the coarse corners) and turns each fitted edge into an
//! ideal line through two of its points. Without a camera model the lines are fitted on the
//! distorted image and that curvature is accepted.
//!
//! Requires a white quiet zone of at least one cell around the marker (as OpenCV prints it).
//! Pixel-centre convention: pixel (0, 0) is centred at (0.0, 0.0). Pure, allocation-free
//! (stack buffers). Cost: about 0.17 ms per marker on the build machine (15 markers of a 720p
//! frame in 2.6 ms), against 0.09 ms for the two passes of edge points it replaces.
#![allow(clippy::neg_cmp_op_on_partial_ord)] // `!(x > 0.0)` is meant: it also rejects NaN.

mod step_fit;

use super::camera::CameraModel;
use super::image::GreyImage;
use step_fit::{Band, FitOptions, Levels, Step};

/// Edge points of one side: at most 64 (see `edge_points`), kept on the stack.
type EdgePoints = heapless::Vec<[f64; 2], 64>;

/// A line n . p = d with unit normal n.
#[derive(Clone, Copy, Debug)]
struct Line {
    n: [f64; 2],
    d: f64,
}

fn intersect(a: &Line, b: &Line) -> Option<[f64; 2]> {
    let det = a.n[0] * b.n[1] - a.n[1] * b.n[0];
    if det.abs() < 1e-6 {
        return None;
    }
    Some([
        (a.d * b.n[1] - b.d * a.n[1]) / det,
        (a.n[0] * b.d - b.n[0] * a.d) / det,
    ])
}

/// Total least squares line through points; `None` for fewer than 2 distinct points.
fn fit_line(pts: &[[f64; 2]]) -> Option<Line> {
    if pts.len() < 2 {
        return None;
    }
    let n = pts.len() as f64;
    let (mx, my) = (
        pts.iter().map(|p| p[0]).sum::<f64>() / n,
        pts.iter().map(|p| p[1]).sum::<f64>() / n,
    );
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in pts {
        let (dx, dy) = (p[0] - mx, p[1] - my);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    // Direction of largest spread: the line direction; the normal is perpendicular to it.
    let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let (dir_x, dir_y) = (angle.cos(), angle.sin());
    let nrm = [-dir_y, dir_x];
    if !(sxx + syy > 1e-9) {
        return None;
    }
    Some(Line {
        n: nrm,
        d: nrm[0] * mx + nrm[1] * my,
    })
}

/// Sub-pixel edge point positions along one side. `a`, `b`: current corner estimates (px);
/// `outward`: unit normal pointing out of the marker; `half_px`: half-width of the profile.
#[allow(clippy::too_many_arguments)]
fn edge_points(
    img: &GreyImage,
    a: [f64; 2],
    b: [f64; 2],
    outward: [f64; 2],
    half_px: f64,
    margin_px: f64,
    (max_points, step_px): (usize, f64),
    out: &mut EdgePoints,
) {
    out.clear();
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len = (dx * dx + dy * dy).sqrt();
    let usable = len - 2.0 * margin_px;
    if usable < 3.0 {
        return;
    }
    let t = [dx / len, dy / len];
    let count = (usable.floor() as usize + 1).clamp(4, max_points.min(64));
    let step = step_px;
    let steps = (2.0 * half_px / step).round() as usize;
    let mut prof = [0.0f64; 64];
    let steps = steps.min(prof.len() - 1);
    let start = -(steps as f64) * step / 2.0;
    for j in 0..count {
        let s = margin_px + usable * (j as f64) / ((count - 1) as f64);
        let (px, py) = (a[0] + t[0] * s, a[1] + t[1] * s);
        let mut ok = true;
        for (k, v) in prof.iter_mut().enumerate().take(steps + 1) {
            let o = start + k as f64 * step;
            match img.bilinear(px + outward[0] * o, py + outward[1] * o) {
                Some(x) => *v = x,
                None => {
                    ok = false;
                    break;
                }
            }
        }
        if !ok {
            continue;
        }
        let p = &prof[..=steps];
        let ends = 3.min(p.len() / 3).max(1);
        let dark = p[..ends].iter().sum::<f64>() / ends as f64;
        let bright = p[p.len() - ends..].iter().sum::<f64>() / ends as f64;
        if bright - dark < 8.0 {
            continue; // no usable dark-to-bright edge here (occluded, glare, or off the marker)
        }
        let mid = 0.5 * (dark + bright);
        // The crossing of the half level with the steepest rise; noise may add shallow extra ones.
        let mut best: Option<(f64, f64)> = None;
        for k in 0..p.len() - 1 {
            if p[k] < mid && p[k + 1] >= mid {
                let rise = p[k + 1] - p[k];
                let o = start + (k as f64 + (mid - p[k]) / rise) * step;
                if best.is_none_or(|(r, _)| rise > r) {
                    best = Some((rise, o));
                }
            }
        }
        let Some((_, crossing)) = best else { continue };
        // The edge position by area: the step from `dark` to `bright` at `o` that has the same
        // integral as the profile. The half-level crossing of interpolated samples depends on
        // where the edge falls between pixel centres, and along an edge parallel to the pixel
        // grid that phase is the same for every profile, so its error (up to 0.1 px) does not
        // average out; the integral (trapezoid rule over the samples) has no such bias. The
        // crossing only vouches that a single clean edge is there.
        let length = (p.len() - 1) as f64 * step;
        let integral = step * (p.iter().sum::<f64>() - 0.5 * (p[0] + p[p.len() - 1]));
        let end = start + length;
        let o = (bright * end - dark * start - integral) / (bright - dark);
        if (o - crossing).abs() > 1.0 {
            continue; // something else in the window (a data bit, a neighbour): not a lone edge
        }
        let _ = out.push([px + outward[0] * o, py + outward[1] * o]);
    }
}

/// The stretch of one side that the final pass (the blurred-step fit) uses, and its band.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SideSpan {
    /// From the side's start corner to the stretch, px along the side.
    pub gap_start_px: f64,
    /// Length of the stretch, px.
    pub used_px: f64,
    /// From the stretch to the side's end corner, px.
    pub gap_end_px: f64,
    /// Half-width of the band of pixels across the edge, px.
    pub half_window_px: f64,
}

/// The stretches the final pass fits on the four sides of a marker with these corners (px,
/// OpenCV order; side i runs from corner i to corner i + 1) and `cells` cells per side, for an
/// edge blurred by `edge_sigma_px` (the blurred step's sigma, the pixel's area included: about
/// sqrt(optics^2 + 1/12) px). The band reaches as far across as the border and the quiet zone
/// stay flat (a cell less three blurs), at least two blurs and at most three blurs and 1.5 px
/// (wider flat ground adds little and costs time); the stretch stops where the neighbouring
/// edge's blur (three blurs and a pixel) could reach the band, which an acute corner pushes
/// further out. `None` for a side too short or too foreshortened.
pub fn side_spans_px(
    corners: &[[f64; 2]; 4],
    cells: u32,
    edge_sigma_px: f64,
) -> Option<[SideSpan; 4]> {
    if cells == 0 || !(edge_sigma_px > 0.0) || !edge_sigma_px.is_finite() {
        return None;
    }
    let c = corners;
    let sigma = edge_sigma_px;
    let reach = 3.0 * sigma + 1.0;
    // Sine and |cosine| of the angle at each corner.
    let mut angle = [(0.0f64, 0.0f64); 4];
    for (k, a) in angle.iter_mut().enumerate() {
        let (p, q) = (c[(k + 1) % 4], c[(k + 3) % 4]);
        let u = [p[0] - c[k][0], p[1] - c[k][1]];
        let v = [q[0] - c[k][0], q[1] - c[k][1]];
        let (nu, nv) = (
            (u[0] * u[0] + u[1] * u[1]).sqrt(),
            (v[0] * v[0] + v[1] * v[1]).sqrt(),
        );
        if !(nu > 4.0 && nv > 4.0) {
            return None;
        }
        let cos = ((u[0] * v[0] + u[1] * v[1]) / (nu * nv)).clamp(-1.0, 1.0);
        *a = ((1.0 - cos * cos).sqrt(), cos.abs());
    }
    let mut out = [SideSpan {
        gap_start_px: 0.0,
        used_px: 0.0,
        gap_end_px: 0.0,
        half_window_px: 0.0,
    }; 4];
    for (i, span) in out.iter_mut().enumerate() {
        let (len, _, _, cell_px) = side_frame(c, i, cells)?;
        let floor = (2.0 * sigma + 0.5).min(0.9 * cell_px);
        let half = (cell_px - 3.0 * sigma - 0.5).clamp(floor, 3.0 * sigma + 1.5);
        let gap = |(sin, cos): (f64, f64)| ((reach + half * cos) / sin.max(0.3)).max(2.5);
        let (g0, g1) = (gap(angle[i]), gap(angle[(i + 1) % 4]));
        let used = len - g0 - g1;
        if !(used >= 4.0) {
            return None;
        }
        *span = SideSpan {
            gap_start_px: g0,
            used_px: used,
            gap_end_px: g1,
            half_window_px: half,
        };
    }
    Some(out)
}

/// Side i of the quad (corner i to corner i + 1): its length (px), unit direction, unit
/// outward normal and the width of one cell across it (the quad's height over the side per
/// cell: foreshortening). `None` for a side of 4 px or less or a cell under 2 px.
pub(crate) fn side_frame(
    c: &[[f64; 2]; 4],
    i: usize,
    cells: u32,
) -> Option<(f64, [f64; 2], [f64; 2], f64)> {
    let centre = [
        (c[0][0] + c[1][0] + c[2][0] + c[3][0]) / 4.0,
        (c[0][1] + c[1][1] + c[2][1] + c[3][1]) / 4.0,
    ];
    let (a, b) = (c[i], c[(i + 1) % 4]);
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len = (dx * dx + dy * dy).sqrt();
    if !(len > 4.0) || cells == 0 {
        return None;
    }
    let mut outward = [dy / len, -dx / len];
    let mid = [
        (a[0] + b[0]) / 2.0 - centre[0],
        (a[1] + b[1]) / 2.0 - centre[1],
    ];
    if outward[0] * mid[0] + outward[1] * mid[1] < 0.0 {
        outward = [-outward[0], -outward[1]];
    }
    let opp = [
        (c[(i + 2) % 4][0] + c[(i + 3) % 4][0]) / 2.0,
        (c[(i + 2) % 4][1] + c[(i + 3) % 4][1]) / 2.0,
    ];
    let height = ((a[0] - opp[0]) * outward[0] + (a[1] - opp[1]) * outward[1]).abs();
    let cell_px = height / cells as f64;
    (cell_px >= 2.0).then_some((len, [dx / len, dy / len], outward, cell_px))
}

/// The final pass: the four sides fitted as blurred steps to the pixels (`step_fit`) from the
/// edge-point corners `c`, in two rounds (the second with the bands sized by the first's
/// blur), each fitted edge turned into a line through two of its points in ideal pixels, the
/// corners their intersections. `None` when the fit fails (then a fine pass of edge points
/// gives the corners).
fn blurred_step_corners(
    img: &GreyImage,
    c: &[[f64; 2]; 4],
    cells: u32,
    to_ideal: &impl Fn([f64; 2]) -> Option<[f64; 2]>,
    from_ideal: &impl Fn([f64; 2]) -> Option<[f64; 2]>,
) -> Option<[[f64; 2]; 4]> {
    let mut step = Step {
        d: [0.0; 4],
        alpha: [0.0; 4],
        sigma: [1.5; 4],
        dark: [0.0; 4],
        contrast: [0.0; 4],
        slope: [0.0; 4],
    };
    let mut bands = [Band {
        a: [0.0; 2],
        t: [0.0; 2],
        n: [0.0; 2],
        s_lo: 0.0,
        s_hi: 0.0,
        half_px: 0.0,
        kappa: 0.0,
    }; 4];
    let ideal = [
        to_ideal(c[0])?,
        to_ideal(c[1])?,
        to_ideal(c[2])?,
        to_ideal(c[3])?,
    ];
    let mut sigma = 1.5;
    for round in 0..2 {
        let spans = side_spans_px(c, cells, sigma)?;
        for (i, band) in bands.iter_mut().enumerate() {
            let (len, t, n, _) = side_frame(c, i, cells)?;
            let span = spans[i];
            let (s_lo, s_hi) = (span.gap_start_px, len - span.gap_end_px);
            // Keep the fitted line where it was when its stretch's centre moves.
            let shift = 0.5 * (s_lo + s_hi) - 0.5 * (band.s_lo + band.s_hi);
            if round > 0 {
                step.d[i] += step.alpha[i] * shift;
            }
            *band = Band {
                a: c[i],
                t,
                n,
                s_lo,
                s_hi,
                half_px: span.half_window_px,
                kappa: 0.0,
            };
            band.kappa = lens_bow(band, ideal[i], ideal[(i + 1) % 4], len, from_ideal)?;
        }
        // A quick first round on every sixth strip finds the blur that sizes the bands; the
        // second, warm, on every strip: one Gauss-Newton step from there is converged (the
        // model is nearly linear so close to the solution).
        let opt = if round == 0 {
            FitOptions {
                levels: Levels::Shared,
                find_levels: true,
                iterations: 3,
                stride: 6,
                tolerance_px: 2e-3,
                check_levels: false,
            }
        } else {
            FitOptions {
                levels: Levels::Shared,
                find_levels: false,
                iterations: 1,
                stride: 1,
                tolerance_px: 2e-4,
                check_levels: true,
            }
        };
        let disagree = step_fit::fit(img, &bands, &mut step, opt)?;
        if round == 1 && disagree {
            // The light differs across the marker: each side its own levels.
            let opt = FitOptions {
                levels: Levels::PerSide,
                iterations: 3,
                check_levels: false,
                ..opt
            };
            step_fit::fit(img, &bands, &mut step, opt)?;
        }
        if round == 1 {
            // A side whose phase against the pixel grid hardly changes along it keeps the
            // model's phase-dependent error (see the module doc): its offset by area instead.
            for (i, band) in bands.iter().enumerate() {
                if phase_cycles(band) < MIN_PHASE_CYCLES {
                    step.d[i] += step_fit::area_offset_correction(img, band, &step, i)?;
                }
            }
        }
        let mut sorted = step.sigma;
        sorted.sort_unstable_by(|a, b| a.total_cmp(b));
        sigma = 0.5 * (sorted[1] + sorted[2]);
    }
    let mut lines = [Line {
        n: [0.0; 2],
        d: 0.0,
    }; 4];
    for (i, band) in bands.iter().enumerate() {
        let p = to_ideal(band.edge_at(&step, i, band.s_lo))?;
        let q = to_ideal(band.edge_at(&step, i, band.s_hi))?;
        lines[i] = fit_line(&[p, q])?;
    }
    let mut out = *c;
    for i in 0..4 {
        out[i] = from_ideal(intersect(&lines[(i + 3) % 4], &lines[i])?)?;
    }
    Some(out)
}

/// Below this many cycles of its phase along the stretch a side's offset is taken by area.
const MIN_PHASE_CYCLES: f64 = 2.0;

/// How many times the edge's phase against the pixel grid (where it crosses between pixel
/// centres) cycles along the band's stretch: the stretch's length times the sine of the
/// side's angle to the nearest pixel axis, over the grid's period across that direction (1 px
/// along an axis, 1/sqrt 2 px along a diagonal).
fn phase_cycles(band: &Band) -> f64 {
    let angle = band.t[1].atan2(band.t[0]);
    let quarter = std::f64::consts::FRAC_PI_4;
    let nearest = (angle / quarter).round();
    let period = if (nearest as i64).rem_euclid(2) == 0 {
        1.0
    } else {
        std::f64::consts::FRAC_1_SQRT_2
    };
    (band.s_hi - band.s_lo) * (angle - nearest * quarter).sin().abs() / period
}

/// The bow kappa (1/px) of the image of the ideal straight side from `ideal_a` to `ideal_b`
/// over the band's stretch: the second divided difference of its offset across the band at
/// the stretch's ends and centre (0 without distortion).
fn lens_bow(
    band: &Band,
    ideal_a: [f64; 2],
    ideal_b: [f64; 2],
    len: f64,
    from_ideal: &impl Fn([f64; 2]) -> Option<[f64; 2]>,
) -> Option<f64> {
    let mut su = [[0.0f64; 2]; 3];
    for (k, s) in [band.s_lo, 0.5 * (band.s_lo + band.s_hi), band.s_hi]
        .into_iter()
        .enumerate()
    {
        let f = s / len;
        let q = from_ideal([
            ideal_a[0] + f * (ideal_b[0] - ideal_a[0]),
            ideal_a[1] + f * (ideal_b[1] - ideal_a[1]),
        ])?;
        let (dx, dy) = (q[0] - band.a[0], q[1] - band.a[1]);
        su[k] = [
            band.t[0] * dx + band.t[1] * dy,
            band.n[0] * dx + band.n[1] * dy,
        ];
    }
    let slope = |p: [f64; 2], q: [f64; 2]| (q[1] - p[1]) / (q[0] - p[0]);
    let kappa = (slope(su[1], su[2]) - slope(su[0], su[1])) / (su[2][0] - su[0][0]);
    kappa.is_finite().then_some(kappa)
}

/// Fits one side's line with one round of outlier removal.
fn robust_line(pts: &mut EdgePoints) -> Option<Line> {
    if pts.len() < 4 {
        return None;
    }
    let line = fit_line(pts)?;
    let resid = |p: &[f64; 2]| (line.n[0] * p[0] + line.n[1] * p[1] - line.d).abs();
    // At most 64 points per side: a stack buffer keeps the per-frame path allocation-free.
    let mut sorted = [0.0f64; 64];
    let n = pts.len().min(64);
    for (s, p) in sorted.iter_mut().zip(pts.iter()) {
        *s = resid(p);
    }
    sorted[..n].sort_unstable_by(|a, b| a.total_cmp(b));
    let mad = sorted[n / 2];
    let limit = (3.0 * 1.4826 * mad).max(0.05);
    pts.retain(|p| resid(p) <= limit);
    if pts.len() < 4 {
        return None;
    }
    fit_line(pts)
}

/// Refines the four corners (px, OpenCV order TL, TR, BR, BL) of a detected marker with
/// `cells` cells per side (border included) by edge-line fitting. `None` when a side gives too
/// few edge points or the result moves implausibly far from the input (then the caller keeps
/// the detector's corners).
pub fn refine_corners(
    img: &GreyImage,
    corners: &[[f64; 2]; 4],
    cells: u32,
    camera: Option<&CameraModel>,
) -> Option<[[f64; 2]; 4]> {
    // Distorted pixel -> ideal pinhole pixel, and back.
    let to_ideal = |p: [f64; 2]| -> Option<[f64; 2]> {
        match camera {
            None => Some(p),
            Some(cam) => {
                let r = cam.pixel_to_ray(p[0], p[1])?;
                Some([cam.fx_px * r.x + cam.cx_px, cam.fy_px * r.y + cam.cy_px])
            }
        }
    };
    let from_ideal = |p: [f64; 2]| -> Option<[f64; 2]> {
        match camera {
            None => Some(p),
            Some(cam) => {
                let q = cam.project(&nalgebra::Vector3::new(
                    (p[0] - cam.cx_px) / cam.fx_px,
                    (p[1] - cam.cy_px) / cam.fy_px,
                    1.0,
                ))?;
                Some([q.x, q.y])
            }
        }
    };
    let mut pts = EdgePoints::new();
    let coarse = edge_point_pass(img, corners, cells, 0, &to_ideal, &from_ideal, &mut pts)?;
    // The blurred-step fit, unless it fails or strays from the coarse corners; then the fine
    // pass of edge points.
    let c = match blurred_step_corners(img, &coarse, cells, &to_ideal, &from_ideal) {
        Some(fitted) if largest_move_px(&fitted, &coarse) < 3.0 => fitted,
        _ => edge_point_pass(img, &coarse, cells, 1, &to_ideal, &from_ideal, &mut pts)?,
    };
    (largest_move_px(&c, corners) < 4.0).then_some(c)
}

/// One pass of edge points (`pass` 0: coarse, from the detector's corners; 1: fine) from the
/// corners `c`: each side's points, undistorted, a robust line through them, the corners
/// their intersections.
fn edge_point_pass(
    img: &GreyImage,
    c: &[[f64; 2]; 4],
    cells: u32,
    pass: usize,
    to_ideal: &impl Fn([f64; 2]) -> Option<[f64; 2]>,
    from_ideal: &impl Fn([f64; 2]) -> Option<[f64; 2]>,
    pts: &mut EdgePoints,
) -> Option<[[f64; 2]; 4]> {
    let mut lines = [Line {
        n: [0.0, 0.0],
        d: 0.0,
    }; 4];
    for (i, line) in lines.iter_mut().enumerate() {
        let (len, _, outward, cell_px) = side_frame(c, i, cells)?;
        // The window must stay inside the black border (one cell) and the quiet zone; the
        // first pass also has to cover the detector's ~1 px corner error.
        // The first pass only has to get within ~0.1 px: coarser and sparser samples.
        let (half, margin, sampling) = if pass == 0 {
            (
                (0.75 * cell_px).clamp(1.5, 4.0),
                (0.1 * len).max(3.5),
                (16, 0.5),
            )
        } else {
            (
                (0.6 * cell_px).clamp(1.5, 3.5),
                (0.1 * len).max(2.5),
                (28, 0.25),
            )
        };
        edge_points(
            img,
            c[i],
            c[(i + 1) % 4],
            outward,
            half,
            margin,
            sampling,
            pts,
        );
        for p in pts.iter_mut() {
            *p = to_ideal(*p)?;
        }
        *line = robust_line(pts)?;
    }
    let mut next = *c;
    for (i, corner) in next.iter_mut().enumerate() {
        *corner = from_ideal(intersect(&lines[(i + 3) % 4], &lines[i])?)?;
    }
    Some(next)
}

/// The largest distance between corresponding corners, px (NaN-safe: NaN gives infinity).
fn largest_move_px(a: &[[f64; 2]; 4], b: &[[f64; 2]; 4]) -> f64 {
    (0..4)
        .map(|i| ((a[i][0] - b[i][0]).powi(2) + (a[i][1] - b[i][1]).powi(2)).sqrt())
        .map(|d| if d.is_finite() { d } else { f64::INFINITY })
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{exp_so3, pose_from_parts};
    use crate::vision::camera::Distortion;
    use crate::vision::dictionary::{DictionaryKind, MarkerPatterns};
    use crate::vision::render::{render, true_corners_px, RenderOptions, RigInScene};
    use crate::vision::rig::{marker_keys, Rig};
    use nalgebra::Vector3;

    /// One DICT_4X4_50 marker of about 120 px (20 px cells) in a 360 x 360 pinhole image,
    /// turned by 20 deg and tilted by 12 deg: the image and its true corners.
    fn marker(blur_sigma_px: f64, noise_sigma: f64) -> (GreyImage, [[f64; 2]; 4]) {
        let camera =
            CameraModel::new(360, 360, 900.0, 900.0, 179.6, 180.3, Distortion::none()).unwrap();
        let dict = DictionaryKind::from_name("DICT_4X4_50").unwrap();
        let rig = Rig::planar_grid("m", dict, 1, 1, 80.0, 0.0, 3).unwrap();
        let facing = exp_so3(&Vector3::new(std::f64::consts::PI, 0.0, 0.0));
        let r = facing
            * exp_so3(&Vector3::new(0.12, 0.17, 0.0))
            * exp_so3(&Vector3::new(0.0, 0.0, 0.35));
        let pose = pose_from_parts(&r, &Vector3::new(3.1, -2.2, 600.0));
        let rigs = [rig];
        let patterns = MarkerPatterns::for_markers(marker_keys(&rigs)).unwrap();
        let scene = [RigInScene {
            rig: &rigs[0],
            camera_from_rig: pose,
        }];
        let options = RenderOptions {
            supersampling: 8,
            blur_sigma_px,
            noise_sigma,
            seed: 5,
            ..RenderOptions::default()
        };
        let image = render(&camera, &scene, &patterns, &options).unwrap();
        let truth = true_corners_px(&camera, &rigs[0], &pose)[0].1.unwrap();
        (image, truth)
    }

    /// A detector's corners: the truth moved by up to 0.7 px.
    fn detected(truth: &[[f64; 2]; 4]) -> [[f64; 2]; 4] {
        let shifts = [[0.6, -0.3], [-0.4, 0.5], [0.2, 0.7], [-0.7, -0.2]];
        let mut c = *truth;
        for (p, s) in c.iter_mut().zip(shifts) {
            p[0] += s[0];
            p[1] += s[1];
        }
        c
    }

    fn rms_px(a: &[[f64; 2]; 4], b: &[[f64; 2]; 4]) -> f64 {
        let sum: f64 = (0..4)
            .map(|i| (a[i][0] - b[i][0]).powi(2) + (a[i][1] - b[i][1]).powi(2))
            .sum();
        (sum / 4.0).sqrt()
    }

    #[test]
    fn a_rendered_marker_is_refined_to_a_hundredth_of_a_pixel() {
        // The bound here is about 0.007 px (tests/it/corner_bound.rs has the whole grid).
        let (image, truth) = marker(1.5, 2.0);
        let got = refine_corners(&image, &detected(&truth), 6, None).unwrap();
        let rms = rms_px(&got, &truth);
        assert!(rms < 0.02, "rms {rms} px");
    }

    #[test]
    fn a_light_falling_off_across_the_marker_does_not_bias_the_corners() {
        // 30 % darker at the image's right edge: about 10 % across the marker. With one pair
        // of levels for the whole marker the corners came out 0.28 px off (0.08 px at 10 %
        // across the image); the sides' own levels disagree, so each side gets its own.
        let (mut image, truth) = marker(1.5, 2.0);
        let w = image.width() as usize;
        for (k, v) in image.data_mut().iter_mut().enumerate() {
            *v = (*v as f64 * (1.0 - 0.3 * (k % w) as f64 / 360.0)).round() as u8;
        }
        let got = refine_corners(&image, &detected(&truth), 6, None).unwrap();
        let rms = rms_px(&got, &truth);
        assert!(rms < 0.025, "rms {rms} px");
    }

    #[test]
    fn a_bar_across_one_side_is_left_out() {
        // A grey bar 5 px wide across the middle of the first side (a cable, an arm's edge).
        let (mut image, truth) = marker(1.0, 2.0);
        let (a, b) = (truth[0], truth[1]);
        let mid = [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1])];
        let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        let t = [(b[0] - a[0]) / len, (b[1] - a[1]) / len];
        let w = image.width() as usize;
        for (k, v) in image.data_mut().iter_mut().enumerate() {
            let (x, y) = ((k % w) as f64 - mid[0], (k / w) as f64 - mid[1]);
            let (along, across) = (x * t[0] + y * t[1], -x * t[1] + y * t[0]);
            if along.abs() < 2.5 && across.abs() < 15.0 {
                *v = 128;
            }
        }
        let got = refine_corners(&image, &detected(&truth), 6, None).unwrap();
        let rms = rms_px(&got, &truth);
        assert!(rms < 0.03, "rms {rms} px");
    }

    #[test]
    fn nonsense_gives_none_not_a_panic() {
        let (image, truth) = marker(1.0, 2.0);
        assert!(refine_corners(&image, &[[f64::NAN; 2]; 4], 6, None).is_none());
        assert!(refine_corners(&image, &[[10.0, 10.0]; 4], 6, None).is_none());
        let far = truth.map(|p| [p[0] + 1e6, p[1]]);
        assert!(refine_corners(&image, &far, 6, None).is_none());
        let blank = GreyImage::filled(360, 360, 90);
        assert!(refine_corners(&blank, &truth, 6, None).is_none());
        assert!(refine_corners(&image, &truth, 0, None).is_none());
        assert!(side_spans_px(&truth, 6, f64::NAN).is_none());
        assert!(side_spans_px(&truth, 6, -1.0).is_none());
    }

    #[test]
    fn the_stretch_keeps_clear_of_the_corners_by_the_blur_and_more_at_acute_ones() {
        let square = [[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]];
        let s = side_spans_px(&square, 6, 1.0).unwrap();
        // Right angles: three blurs and a pixel (the neighbour's reach) or 2.5 px.
        assert!((s[0].gap_start_px - 4.0).abs() < 1e-9 && (s[0].gap_end_px - 4.0).abs() < 1e-9);
        assert!((s[0].used_px - 92.0).abs() < 1e-9);
        // The band: a cell (16.7 px) less three blurs and half a pixel, at most 3 blurs + 1.5.
        assert!((s[0].half_window_px - 4.5).abs() < 1e-9);
        let sheared = [[0.0, 0.0], [100.0, 0.0], [140.0, 100.0], [40.0, 100.0]];
        let s = side_spans_px(&sheared, 6, 1.0).unwrap();
        assert!(s[0].gap_end_px > 5.0 && s[0].gap_start_px > 5.0);
        // A side too short for the stretch.
        let small = [[0.0, 0.0], [12.0, 0.0], [12.0, 12.0], [0.0, 12.0]];
        assert!(side_spans_px(&small, 6, 2.0).is_none());
    }
}
