//! Unbiased marker corners by local edge-line fitting. OpenCV's SUBPIX refinement is made for
//! chessboard X-corners and pulls the L-corners of a blurred marker about 0.2 px towards its
//! centre; here, instead, each of the four outer border lines is located sub-pixel and the
//! corners are the intersections of adjacent lines.
//!
//! Per side: intensity profiles are sampled (bilinear, 0.25 px steps; 0.5 px in the coarse
//! first pass) across the edge at up to 28 points along it (16 in the first pass), leaving out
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
//! are dropped and the line refitted; two passes, the second with the window centred on the
//! first pass's lines. The profile window is sized from the border width across each side (the
//! quad's height over it, per cell), so foreshortened markers stay inside their border.
//!
//! Edge points are found in the (distorted) image; when the camera model is known they are
//! undistorted to ideal pinhole pixels before the line fit (straight lines stay straight there)
//! and the corners distorted back, because lens curvature is not negligible: a 60 px side
//! 400 px off-centre under k1 = -0.12 bows by 0.035 px, which shifted the corners by about
//! 0.02-0.04 px in the tests. Without a camera model the lines are fitted on the distorted
//! image and that curvature is accepted.
//!
//! Requires a white quiet zone of at least one cell around the marker (as OpenCV prints it).
//! Pixel-centre convention: pixel (0, 0) is centred at (0.0, 0.0). Pure, allocation-free
//! (stack buffers); about 6000 bilinear samples per marker (~0.1 ms).
#![allow(clippy::neg_cmp_op_on_partial_ord)] // `!(x > 0.0)` is meant: it also rejects NaN.

use super::camera::CameraModel;
use super::image::GreyImage;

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
                if best.map_or(true, |(r, _)| rise > r) {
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
    let mut c = *corners;
    let mut pts = EdgePoints::new();
    for pass in 0..2 {
        let centre = [
            (c[0][0] + c[1][0] + c[2][0] + c[3][0]) / 4.0,
            (c[0][1] + c[1][1] + c[2][1] + c[3][1]) / 4.0,
        ];
        let mut lines = [Line {
            n: [0.0, 0.0],
            d: 0.0,
        }; 4];
        for i in 0..4 {
            let (a, b) = (c[i], c[(i + 1) % 4]);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let len = (dx * dx + dy * dy).sqrt();
            if !(len > 4.0) {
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
            // Border width across this side: the quad's height over it (foreshortening), per cell.
            let opp = [
                (c[(i + 2) % 4][0] + c[(i + 3) % 4][0]) / 2.0,
                (c[(i + 2) % 4][1] + c[(i + 3) % 4][1]) / 2.0,
            ];
            let height = ((a[0] - opp[0]) * outward[0] + (a[1] - opp[1]) * outward[1]).abs();
            let cell_px = height / cells as f64;
            if cell_px < 2.0 {
                return None; // too foreshortened for a window inside the border
            }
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
            edge_points(img, a, b, outward, half, margin, sampling, &mut pts);
            for p in pts.iter_mut() {
                *p = to_ideal(*p)?;
            }
            lines[i] = robust_line(&mut pts)?;
        }
        let mut next = c;
        for i in 0..4 {
            next[i] = from_ideal(intersect(&lines[(i + 3) % 4], &lines[i])?)?;
        }
        c = next;
    }
    let moved = (0..4)
        .map(|i| ((c[i][0] - corners[i][0]).powi(2) + (c[i][1] - corners[i][1]).powi(2)).sqrt())
        .fold(0.0, f64::max);
    (moved.is_finite() && moved < 4.0).then_some(c)
}
