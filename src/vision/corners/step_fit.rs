//! The corner refinement's last pass: the marker's four border edges fitted to the pixels
//! around them as Gaussian-blurred steps, by Gauss-Newton least squares. Each side's model
//! over a band along it is
//!
//! ```text
//! grey(p) = dark + slope (s - s_c) + contrast * Phi((u - e(s)) / sigma)
//! e(s) = d + alpha (s - s_c) + kappa (s - s_c)^2
//! ```
//!
//! with s along the side, u across it (outwards) and s_c the used stretch's centre: the
//! edge's offset d, angle alpha and blur sigma per side, the lens's bow kappa given (from the
//! camera model; 0 without one), and the levels.
//!
//! **The levels, shared unless the light says otherwise.** The mean level and an edge's offset
//! are entangled (both move every pixel of the transition alike), and so are a level that
//! changes along the side and its angle. A side that finds its own levels in a band a few
//! blurs wide loses part of its offset's information where the blur leaves little flat
//! ground (a band of width W keeps E - 1/W of E = 1/(2 sqrt(pi) sigma)); four sides pooling
//! their flat ground lose a quarter of that. So the fit first takes one dark level and one
//! contrast for the whole marker (one print under one light; `slope` 0), then asks each side
//! whether its own levels (mean level and its slope along the side, fitted with its edge)
//! would differ from the shared ones by more than [`LEVELS_AGREE`] of the contrast and four
//! of their standard deviations. If one would, the light is not uniform across the marker (a
//! 0.5 % difference would shift a side by 0.012 sigma px), and the fit is done again with
//! levels per side, `slope` included.
//!
//! The samples are the pixels themselves (at their centres, unweighted: white noise), not
//! interpolated profiles, so every pixel of the band counts once: what the Cramér–Rao bound
//! (`corner_bound`) assumes. A stretch is cut into strips along the side; a strip whose
//! residual rms is beyond 3 times the median strip's (a data bit, glare, an arm in front) is
//! left out, and the fit iterates again. Also here: a side's offset by area
//! ([`area_offset_correction`]), for the sides whose phase against the pixel grid hardly
//! changes along them (see `corners`). Pure and allocation-free: the normal equations are a
//! 24 x 24 matrix on the stack.
#![allow(clippy::neg_cmp_op_on_partial_ord)] // `!(x > 0.0)` is meant: it also rejects NaN.

use nalgebra::{SMatrix, SVector};

use crate::vision::image::GreyImage;
use crate::vision::step_edge::normal_cdf_pdf_fast;

/// Strips per side at most (each at least 1 px along the side).
const MAX_STRIPS: usize = 64;

/// Parameters of one side: d, alpha, sigma, dark, contrast, slope.
const Q: usize = 6;

/// Parameters of the system: per side d, alpha, sigma (0..12), then the levels: shared dark
/// and contrast (12, 13), or per side dark, contrast, slope (12..24).
const P: usize = 24;

/// Entries of a side's lower triangle.
const TRI: usize = Q * (Q + 1) / 2;

/// How far a side's own mean level (dark + contrast / 2), or its change over the stretch's
/// half-length, may be from the shared levels', as a fraction of the contrast.
pub(super) const LEVELS_AGREE: f64 = 0.005;

/// One side of the marker in its own frame.
#[derive(Clone, Copy, Debug)]
pub(super) struct Band {
    /// The side's start corner (px) and unit vectors along it and outwards.
    pub a: [f64; 2],
    pub t: [f64; 2],
    pub n: [f64; 2],
    /// The stretch used, px from `a` along `t`, and the band's half-width across, px.
    pub s_lo: f64,
    pub s_hi: f64,
    pub half_px: f64,
    /// The lens's bow of the edge, 1/px (see the module doc).
    pub kappa: f64,
}

impl Band {
    pub fn centre(&self) -> f64 {
        0.5 * (self.s_lo + self.s_hi)
    }

    /// The fitted edge at `s` px along the side, in image px.
    pub fn edge_at(&self, step: &Step, side: usize, s: f64) -> [f64; 2] {
        let sc = s - self.centre();
        let e = step.d[side] + step.alpha[side] * sc + self.kappa * sc * sc;
        [
            self.a[0] + self.t[0] * s + self.n[0] * e,
            self.a[1] + self.t[1] * s + self.n[1] * e,
        ]
    }
}

/// The fitted parameters, per side: offset (px, outwards, from the band's line), angle (rad),
/// blur (px), levels (grey levels) and the levels' slope along the side (grey levels per px).
#[derive(Clone, Copy, Debug)]
pub(super) struct Step {
    pub d: [f64; 4],
    pub alpha: [f64; 4],
    pub sigma: [f64; 4],
    pub dark: [f64; 4],
    pub contrast: [f64; 4],
    pub slope: [f64; 4],
}

/// Whether the four sides share one pair of levels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Levels {
    Shared,
    PerSide,
}

/// How a fit runs.
#[derive(Clone, Copy, Debug)]
pub(super) struct FitOptions {
    pub levels: Levels,
    /// Find the levels first by linear least squares (for a cold start).
    pub find_levels: bool,
    /// Gauss-Newton iterations (strips newly left out add up to two).
    pub iterations: usize,
    /// Use every `stride`-th strip only (a quick first round).
    pub stride: usize,
    /// Stop when no offset or blur changes by more than this, px.
    pub tolerance_px: f64,
    /// With shared levels: ask each side whether its own levels agree (see the module doc).
    pub check_levels: bool,
}

/// Sums of one side's pass over its band: the normal equations in the side's six
/// parameters, and per strip the residuals' sum of squares and count.
struct SideSums {
    /// The lower triangle, row by row: (0,0), (1,0), (1,1), (2,0), ...
    normal: [f64; TRI],
    rhs: [f64; Q],
    pixels: usize,
    strip_sq: [f64; MAX_STRIPS],
    strip_n: [u32; MAX_STRIPS],
    strips: usize,
}

impl SideSums {
    fn at(&self, r: usize, c: usize) -> f64 {
        let (r, c) = if r >= c { (r, c) } else { (c, r) };
        self.normal[r * (r + 1) / 2 + c]
    }
}

/// The x range of a row's pixels with lo <= c x + k <= hi, `inv_c` = 1 / c.
#[inline]
fn x_range(c: f64, inv_c: f64, k: f64, lo: f64, hi: f64) -> (f64, f64) {
    if c.abs() < 1e-12 {
        if lo <= k && k <= hi {
            (f64::NEG_INFINITY, f64::INFINITY)
        } else {
            (1.0, 0.0)
        }
    } else {
        let (a, b) = ((lo - k) * inv_c, (hi - k) * inv_c);
        (a.min(b), a.max(b))
    }
}

/// Beyond this many sigmas from the edge a pixel is flat ground: Phi is 0 or 1 to 1e-9 and
/// only the levels' sums change.
const FLAT_Z: f64 = 6.0;

/// One pass over a side's band at the current parameters, over every `stride`-th strip;
/// `with_slope`: also the sums of the levels' slope (else they stay 0).
fn side_pass(
    img: &GreyImage,
    band: &Band,
    step: &Step,
    side: usize,
    excluded: &[bool; MAX_STRIPS],
    stride: usize,
    with_slope: bool,
) -> SideSums {
    let mut sums = SideSums {
        normal: [0.0; TRI],
        rhs: [0.0; Q],
        pixels: 0,
        strip_sq: [0.0; MAX_STRIPS],
        strip_n: [0; MAX_STRIPS],
        strips: 0,
    };
    let used = band.s_hi - band.s_lo;
    if !(used >= 1.0) || !(band.half_px > 0.0) || !(step.sigma[side] > 0.0) {
        return sums;
    }
    let strips = (used.floor() as usize).clamp(1, MAX_STRIPS);
    sums.strips = strips;
    let per_px = strips as f64 / used;
    let mut skip = *excluded;
    for (k, v) in skip.iter_mut().enumerate() {
        *v |= k % stride != 0;
    }
    let (w, h) = (img.width() as i64, img.height() as i64);
    let data = img.data();
    let (d, alpha, inv_sigma) = (step.d[side], step.alpha[side], 1.0 / step.sigma[side]);
    let (dark, contrast, slope) = (step.dark[side], step.contrast[side], step.slope[side]);
    let sc0 = band.centre();
    // Rows the band covers.
    let ys = [
        band.a[1] + band.t[1] * band.s_lo + band.n[1] * band.half_px,
        band.a[1] + band.t[1] * band.s_lo - band.n[1] * band.half_px,
        band.a[1] + band.t[1] * band.s_hi + band.n[1] * band.half_px,
        band.a[1] + band.t[1] * band.s_hi - band.n[1] * band.half_px,
    ];
    let y_lo = (ys.iter().cloned().fold(f64::INFINITY, f64::min).ceil() as i64).max(0);
    let y_hi = (ys.iter().cloned().fold(f64::NEG_INFINITY, f64::max).floor() as i64).min(h - 1);
    let (inv_t0, inv_n0) = (1.0 / band.t[0], 1.0 / band.n[0]);
    let (mut n, mut g) = ([0.0f64; TRI], [0.0f64; Q]);
    for y in y_lo..=y_hi {
        let dy = y as f64 - band.a[1];
        // s = t0 (x - a0) + t1 dy, u = n0 (x - a0) + n1 dy.
        let (s0, s1) = x_range(band.t[0], inv_t0, band.t[1] * dy, band.s_lo, band.s_hi);
        let (u0, u1) = x_range(
            band.n[0],
            inv_n0,
            band.n[1] * dy,
            -band.half_px,
            band.half_px,
        );
        let x0 = ((s0.max(u0) + band.a[0]).ceil().max(0.0)) as i64;
        let x1 = ((s1.min(u1) + band.a[0]).floor().min((w - 1) as f64)) as i64;
        if x1 < x0 {
            continue;
        }
        let row = &data[(y * w) as usize..((y + 1) * w) as usize];
        let dx0 = x0 as f64 - band.a[0];
        let mut s = band.t[0] * dx0 + band.t[1] * dy;
        let mut u = band.n[0] * dx0 + band.n[1] * dy;
        for &grey in &row[x0 as usize..=x1 as usize] {
            let (ps, pu) = (s, u);
            s += band.t[0];
            u += band.n[0];
            if ps < band.s_lo || ps > band.s_hi || pu.abs() > band.half_px {
                continue; // rounding at the range's ends
            }
            let k = (((ps - band.s_lo) * per_px) as usize).min(strips - 1);
            if skip[k] {
                continue;
            }
            let sc = ps - sc0;
            let z = (pu - d - alpha * sc - band.kappa * sc * sc) * inv_sigma;
            let (cdf, pdf) = if z.abs() > FLAT_Z {
                (if z > 0.0 { 1.0 } else { 0.0 }, 0.0)
            } else {
                normal_cdf_pdf_fast(z)
            };
            let r = grey as f64 - dark - slope * sc - contrast * cdf;
            let edge = -contrast * pdf * inv_sigma;
            let j = [
                edge,
                edge * sc,
                edge * z,
                1.0,
                cdf,
                if with_slope { sc } else { 0.0 },
            ];
            let mut idx = 0;
            for a in 0..Q {
                for b in 0..=a {
                    n[idx] += j[a] * j[b];
                    idx += 1;
                }
                g[a] += j[a] * r;
            }
            sums.strip_sq[k] += r * r;
            sums.strip_n[k] += 1;
            sums.pixels += 1;
        }
    }
    sums.normal = n;
    sums.rhs = g;
    sums
}

/// Index in the system of each side's six parameters (the shared layout sends the slope to a
/// row of its own that is held at zero).
fn indices(levels: Levels, side: usize) -> [usize; Q] {
    let edge = [3 * side, 3 * side + 1, 3 * side + 2];
    match levels {
        Levels::Shared => [edge[0], edge[1], edge[2], 12, 13, 14 + side],
        Levels::PerSide => [
            edge[0],
            edge[1],
            edge[2],
            12 + 3 * side,
            13 + 3 * side,
            14 + 3 * side,
        ],
    }
}

/// Fits `step` (started from the caller's values) to the four bands. `None` when a band
/// holds too few pixels, the system is singular or the result is implausible (no
/// dark-to-bright edge, a blur outside 0.15 px..the band's width, an edge off the band's
/// middle half). With shared levels and `check_levels`, `Some(true)` says that a side's own
/// levels disagree with the shared ones (see the module doc): fit again with levels per side.
pub(super) fn fit(
    img: &GreyImage,
    bands: &[Band; 4],
    step: &mut Step,
    opt: FitOptions,
) -> Option<bool> {
    let mut excluded = [[false; MAX_STRIPS]; 4];
    let stride = opt.stride.max(1);
    let with_slope = opt.levels == Levels::PerSide || opt.check_levels;
    if opt.find_levels {
        // Linear given the edges: one solve of their block finds them.
        solve_levels(img, bands, step, opt.levels, &excluded, stride)?;
    }
    let mut disagree = false;
    // Strips newly left out change the data: then up to two more iterations follow.
    let (mut done, mut limit) = (0, opt.iterations);
    while done < limit {
        done += 1;
        let mut normal = SMatrix::<f64, P, P>::zeros();
        let mut rhs = SVector::<f64, P>::zeros();
        let mut strip_rms = [[0.0f64; MAX_STRIPS]; 4];
        let mut strips = [0usize; 4];
        let mut own = [None; 4];
        for (i, band) in bands.iter().enumerate() {
            let sums = side_pass(img, band, step, i, &excluded[i], stride, with_slope);
            if sums.pixels < 20 {
                return None;
            }
            if opt.levels == Levels::Shared && opt.check_levels {
                own[i] = own_levels_step(&sums, band);
            }
            let idx = indices(opt.levels, i);
            for (r, &ir) in idx.iter().enumerate() {
                rhs[ir] += sums.rhs[r];
                for (c, &ic) in idx.iter().enumerate().take(r + 1) {
                    normal[(ir, ic)] += sums.at(r, c);
                }
            }
            strips[i] = sums.strips;
            let strip_sums = sums.strip_sq.iter().zip(&sums.strip_n);
            for (rms, (&sq, &n)) in strip_rms[i].iter_mut().zip(strip_sums).take(sums.strips) {
                *rms = if n >= 3 {
                    (sq / n as f64).sqrt()
                } else {
                    f64::NAN // too few pixels to judge, left out already or by the stride
                };
            }
        }
        if opt.levels == Levels::Shared {
            // The slopes and the unused rows are held: identity, no right-hand side.
            for k in 14..P {
                for c in 0..k {
                    normal[(k, c)] = 0.0;
                }
                normal[(k, k)] = 1.0;
                rhs[k] = 0.0;
            }
        }
        let delta = normal.cholesky()?.solve(&rhs);
        if delta.iter().any(|v| !v.is_finite()) {
            return None;
        }
        if opt.levels == Levels::Shared && opt.check_levels {
            // The shared step in the mean level, against each side's own.
            let shared = delta[12] + 0.5 * delta[13];
            disagree = own.iter().enumerate().any(|(i, o)| {
                o.is_some_and(|(mean, mean_sigma, change, change_sigma)| {
                    let limit = LEVELS_AGREE * step.contrast[i];
                    (mean - shared).abs() > limit.max(4.0 * mean_sigma)
                        || change.abs() > limit.max(4.0 * change_sigma)
                })
            });
        }
        let mut largest_px: f64 = 0.0;
        for i in 0..4 {
            let idx = indices(opt.levels, i);
            let dd = delta[idx[0]].clamp(-0.5, 0.5);
            step.d[i] += dd;
            step.alpha[i] += delta[idx[1]].clamp(-0.02, 0.02);
            let ds = delta[idx[2]].clamp(-0.5 * step.sigma[i], 0.5 * step.sigma[i]);
            step.sigma[i] += ds;
            step.dark[i] += delta[idx[3]];
            step.contrast[i] += delta[idx[4]];
            if opt.levels == Levels::PerSide {
                step.slope[i] += delta[idx[5]];
            }
            largest_px = largest_px.max(dd.abs()).max(ds.abs());
        }
        if exclude_outlier_strips(&strip_rms, &strips, &mut excluded) > 0 {
            limit = (done + 1).max(limit).min(opt.iterations + 2);
        } else if largest_px < opt.tolerance_px {
            break;
        }
    }
    for (i, band) in bands.iter().enumerate() {
        // Written so that a NaN anywhere is implausible too.
        let plausible = step.contrast[i] > 8.0
            && (0.15..=2.0 * band.half_px).contains(&step.sigma[i])
            && step.d[i].abs() <= 0.5 * band.half_px;
        if !plausible {
            return None;
        }
    }
    Some(disagree)
}

/// The step a side's own fit (its six parameters alone) would take from the current
/// parameters in its mean level (dark + contrast / 2) and in that level's change over half
/// the stretch (slope * used / 2), each with its standard deviation, grey levels. `None`
/// when the side alone does not determine them.
fn own_levels_step(sums: &SideSums, band: &Band) -> Option<(f64, f64, f64, f64)> {
    let m = SMatrix::<f64, Q, Q>::from_fn(|r, c| sums.at(r, c));
    let rhs = SVector::<f64, Q>::from_column_slice(&sums.rhs);
    let chol = m.cholesky()?;
    let step = chol.solve(&rhs);
    let dof = sums.pixels.saturating_sub(Q).max(1) as f64;
    let noise2 = sums.strip_sq[..sums.strips].iter().sum::<f64>() / dof;
    let half = 0.5 * (band.s_hi - band.s_lo);
    let sigma_of = |w: SVector<f64, Q>| (noise2 * w.dot(&chol.solve(&w))).sqrt();
    let mean_w = SVector::<f64, Q>::from_column_slice(&[0.0, 0.0, 0.0, 1.0, 0.5, 0.0]);
    let change_w = SVector::<f64, Q>::from_column_slice(&[0.0, 0.0, 0.0, 0.0, 0.0, half]);
    let out = (
        step[3] + 0.5 * step[4],
        sigma_of(mean_w),
        step[5] * half,
        sigma_of(change_w),
    );
    (out.0.is_finite() && out.1.is_finite() && out.2.is_finite() && out.3.is_finite())
        .then_some(out)
}

/// The levels by linear least squares at the current edges and blurs (slopes kept).
fn solve_levels(
    img: &GreyImage,
    bands: &[Band; 4],
    step: &mut Step,
    levels: Levels,
    excluded: &[[bool; MAX_STRIPS]; 4],
    stride: usize,
) -> Option<()> {
    let mut pooled = (SMatrix::<f64, 2, 2>::zeros(), SVector::<f64, 2>::zeros());
    let mut per_side = [(SMatrix::<f64, 2, 2>::zeros(), SVector::<f64, 2>::zeros()); 4];
    for (i, band) in bands.iter().enumerate() {
        let sums = side_pass(img, band, step, i, &excluded[i], stride, false);
        if sums.pixels < 20 {
            return None;
        }
        let m =
            SMatrix::<f64, 2, 2>::new(sums.at(3, 3), sums.at(3, 4), sums.at(4, 3), sums.at(4, 4));
        let r = SVector::<f64, 2>::new(sums.rhs[3], sums.rhs[4]);
        per_side[i] = (m, r);
        pooled.0 += m;
        pooled.1 += r;
    }
    for (i, own) in per_side.iter().enumerate() {
        let (m, r) = if levels == Levels::Shared {
            pooled
        } else {
            *own
        };
        let delta = m.try_inverse()? * r;
        step.dark[i] += delta[0];
        step.contrast[i] += delta[1];
    }
    Some(())
}

/// Marks the strips whose residual rms is beyond 3 times the median strip's as left out;
/// how many it newly marked.
fn exclude_outlier_strips(
    strip_rms: &[[f64; MAX_STRIPS]; 4],
    strips: &[usize; 4],
    excluded: &mut [[bool; MAX_STRIPS]; 4],
) -> usize {
    let mut all = [0.0f64; 4 * MAX_STRIPS];
    let mut n = 0;
    for i in 0..4 {
        for &v in &strip_rms[i][..strips[i]] {
            if v.is_finite() {
                all[n] = v;
                n += 1;
            }
        }
    }
    if n < 8 {
        return 0;
    }
    let (_, median, _) = all[..n].select_nth_unstable_by(n / 2, |a, b| a.total_cmp(b));
    let limit = 3.0 * *median;
    let mut marked = 0;
    for i in 0..4 {
        for k in 0..strips[i] {
            if strip_rms[i][k] > limit && !excluded[i][k] {
                excluded[i][k] = true;
                marked += 1;
            }
        }
    }
    marked
}

/// The unit square's area beyond a line at signed distance `x` from its centre, for a line
/// whose normal has |cosines| `wide` >= `narrow`.
fn square_area_beyond(x: f64, wide: f64, narrow: f64) -> f64 {
    if narrow < 1e-9 {
        return ((x + 0.5 * wide) / wide).clamp(0.0, 1.0);
    }
    let (lo, fl) = (0.5 * (wide + narrow), 0.5 * (wide - narrow));
    if x <= -lo {
        0.0
    } else if x <= -fl {
        (x + lo).powi(2) / (2.0 * wide * narrow)
    } else if x <= fl {
        narrow / (2.0 * wide) + (x + fl) / wide
    } else if x < lo {
        1.0 - (lo - x).powi(2) / (2.0 * wide * narrow)
    } else {
        1.0
    }
}

/// The correction (px, outwards) to side `side`'s fitted offset by area: the band's grey
/// levels, less the fitted levels, summed against the fitted edge's ideal step integrated
/// over each pixel (its area beyond the line), per px of stretch and contrast. The sum of an
/// area-sampled image's pixels does not depend on where the edge falls between pixel
/// centres, whatever the blur, so neither does this: exact where the model's shape is not
/// (see `corners`), at the price of every band pixel's noise counting alike.
pub(super) fn area_offset_correction(
    img: &GreyImage,
    band: &Band,
    step: &Step,
    side: usize,
) -> Option<f64> {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let data = img.data();
    let (n0, n1) = (band.n[0].abs(), band.n[1].abs());
    let (wide, narrow) = (n0.max(n1), n0.min(n1));
    let sc0 = band.centre();
    let ys = [
        band.a[1] + band.t[1] * band.s_lo + band.n[1] * band.half_px,
        band.a[1] + band.t[1] * band.s_lo - band.n[1] * band.half_px,
        band.a[1] + band.t[1] * band.s_hi + band.n[1] * band.half_px,
        band.a[1] + band.t[1] * band.s_hi - band.n[1] * band.half_px,
    ];
    let y_lo = (ys.iter().cloned().fold(f64::INFINITY, f64::min).ceil() as i64).max(0);
    let y_hi = (ys.iter().cloned().fold(f64::NEG_INFINITY, f64::max).floor() as i64).min(h - 1);
    let (inv_t0, inv_n0) = (1.0 / band.t[0], 1.0 / band.n[0]);
    let mut sum = 0.0;
    for y in y_lo..=y_hi {
        let dy = y as f64 - band.a[1];
        let (s0, s1) = x_range(band.t[0], inv_t0, band.t[1] * dy, band.s_lo, band.s_hi);
        let (u0, u1) = x_range(
            band.n[0],
            inv_n0,
            band.n[1] * dy,
            -band.half_px,
            band.half_px,
        );
        let x0 = ((s0.max(u0) + band.a[0]).ceil().max(0.0)) as i64;
        let x1 = ((s1.min(u1) + band.a[0]).floor().min((w - 1) as f64)) as i64;
        for x in x0..=x1 {
            let dx = x as f64 - band.a[0];
            let s = band.t[0] * dx + band.t[1] * dy;
            let u = band.n[0] * dx + band.n[1] * dy;
            if s < band.s_lo || s > band.s_hi || u.abs() > band.half_px {
                continue;
            }
            let sc = s - sc0;
            let e = step.d[side] + step.alpha[side] * sc + band.kappa * sc * sc;
            let beyond = square_area_beyond(u - e, wide, narrow);
            let grey = data[(y * w + x) as usize] as f64;
            sum += grey - step.dark[side] - step.slope[side] * sc - step.contrast[side] * beyond;
        }
    }
    let correction = -sum / (step.contrast[side] * (band.s_hi - band.s_lo));
    // Beyond the band's middle half it is no correction but another edge in the band.
    (correction.abs() <= 0.25 * band.half_px).then_some(correction)
}
