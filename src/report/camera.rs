//! `cellwatch camera calibrate`'s outputs: the text for people, the JSON object of
//! interfaces.md (4.8) as the payload type [`CameraCalibrationJson`], and the small HTML report
//! (`index.html` and `coverage.svg`: the image's coverage by corners, the per-view rms, the
//! parameters with their std, the findings), written whole or not at all like the calibrate
//! report. Computes nothing the calibration does not hold.

use std::path::{Path, PathBuf};

use serde::Serialize;

use super::json::NamedValues;
use super::solution::{CorrelationJson, TerminationJson};
use super::{escape, ReportError};
use crate::calibrate::intrinsics::{CameraCalibration, IntrinsicsCalibration, COVERAGE_GRID};
use crate::vision::CameraModel;

/// The camera calibrate JSON object; field order is key order.
#[derive(Debug, Clone, Serialize)]
pub struct CameraCalibrationJson {
    pub converged: bool,
    pub iterations: usize,
    pub termination: TerminationJson,
    pub image_width: u32,
    pub image_height: u32,
    /// `standard` (k1 k2 p1 p2 k3) or `rational` (k1 .. k6).
    pub model: &'static str,
    pub camera_matrix: [[f64; 3]; 3],
    pub distortion_coefficients: Vec<f64>,
    pub parameters: NamedValues<f64>,
    pub std: NamedValues<Option<f64>>,
    pub reprojection_rms_px: f64,
    pub corners: usize,
    pub images: usize,
    pub views: Vec<ViewJson>,
    pub rejected: Vec<RejectedJson>,
    pub coverage: CoverageJson,
    pub focal_distance_correlation: Option<f64>,
    pub condition_number: f64,
    pub correlation: CorrelationJson,
    pub opencv_start: OpenCvStartJson,
    pub out: Option<String>,
    pub findings: Vec<String>,
    pub held_out: Option<HeldOutViewsJson>,
    /// The live session that took the views (`--live`); `null` for images taken before.
    pub live: Option<LiveJson>,
}

/// `--live`: how the session that took the views went.
#[derive(Debug, Clone, Serialize)]
pub struct LiveJson {
    pub frames: u64,
    pub views: usize,
    /// Whether the coverage and precision targets were met before it ended.
    pub targets_met: bool,
    pub ended: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct ViewJson {
    pub image: String,
    pub corners: usize,
    pub rms_px: f64,
    pub tilt_deg: f64,
    pub distance_mm: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct RejectedJson {
    pub image: String,
    pub reason: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct CoverageJson {
    pub cells_pct: f64,
    pub radius_pct: f64,
    pub grid: [usize; 2],
}

#[derive(Debug, Clone, Serialize)]
pub struct OpenCvStartJson {
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    pub distortion_coefficients: Vec<f64>,
    pub rms_px: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct HeldOutViewsJson {
    pub folds: Vec<FoldJson>,
    pub rms_px: f64,
    pub corners: usize,
    pub views: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct FoldJson {
    pub views: Vec<String>,
    pub corners: usize,
    pub rms_px: f64,
}

fn model_name(c: &IntrinsicsCalibration) -> &'static str {
    match c.model {
        crate::calibrate::intrinsics::DistortionModel::Standard => "standard",
        crate::calibrate::intrinsics::DistortionModel::Rational => "rational",
    }
}

/// The JSON payload; `out` is the camera file written, if any.
pub fn camera_calibration_json(r: &CameraCalibration, out: Option<&Path>) -> CameraCalibrationJson {
    let c = &r.calibration;
    let names = c.model.names();
    let (value, threshold) = c.termination.value_and_threshold();
    let cam = &c.camera;
    let n = names.len();
    CameraCalibrationJson {
        converged: c.converged(),
        iterations: c.iterations,
        termination: TerminationJson {
            reason: c.termination.reason(),
            value,
            threshold,
            description: c.termination.describe(),
        },
        image_width: cam.width_px,
        image_height: cam.height_px,
        model: model_name(c),
        camera_matrix: [
            [cam.fx_px, 0.0, cam.cx_px],
            [0.0, cam.fy_px, cam.cy_px],
            [0.0, 0.0, 1.0],
        ],
        distortion_coefficients: cam.distortion.coefficients().to_vec(),
        parameters: NamedValues(names.iter().copied().zip(c.parameters.clone()).collect()),
        std: NamedValues(names.iter().copied().zip(c.std.clone()).collect()),
        reprojection_rms_px: c.rms_px,
        corners: c.corners,
        images: r.images,
        views: c
            .views
            .iter()
            .map(|v| ViewJson {
                image: v.name.clone(),
                corners: v.corners,
                rms_px: v.rms_px,
                tilt_deg: v.tilt_deg,
                distance_mm: v.distance_mm,
            })
            .collect(),
        rejected: r
            .rejected
            .iter()
            .map(|x| RejectedJson {
                image: x.image.clone(),
                reason: x.reason.clone(),
            })
            .collect(),
        coverage: CoverageJson {
            cells_pct: c.coverage.cells_pct,
            radius_pct: c.coverage.radius_pct,
            grid: [COVERAGE_GRID.0, COVERAGE_GRID.1],
        },
        focal_distance_correlation: c.focal_distance_correlation,
        condition_number: c.condition_number,
        correlation: CorrelationJson {
            names: names.to_vec(),
            matrix: (0..n)
                .map(|i| (0..n).map(|j| c.correlation[(i, j)]).collect())
                .collect(),
        },
        opencv_start: OpenCvStartJson {
            fx_px: r.opencv_start.fx_px,
            fy_px: r.opencv_start.fy_px,
            cx_px: r.opencv_start.cx_px,
            cy_px: r.opencv_start.cy_px,
            distortion_coefficients: r.opencv_start.distortion.coefficients().to_vec(),
            rms_px: r.opencv_rms_px,
        },
        out: out.map(|p| p.display().to_string()),
        findings: c.findings.clone(),
        held_out: c.held_out.as_ref().map(|h| HeldOutViewsJson {
            folds: h
                .folds
                .iter()
                .map(|f| FoldJson {
                    views: f.views.iter().map(|&i| c.views[i].name.clone()).collect(),
                    corners: f.corners,
                    rms_px: f.rms_px,
                })
                .collect(),
            rms_px: h.rms_px,
            corners: h.corners,
            views: c.views.len(),
        }),
        live: None,
    }
}

fn std_text(std: Option<f64>) -> String {
    std.map_or("not determined".into(), |s| format!("{s:.3e}"))
}

/// The text output.
pub fn camera_calibration_text(r: &CameraCalibration, dir: &Path) -> String {
    let c = &r.calibration;
    let mut t = format!(
        "cellwatch camera calibrate: {} views of {} images in {} ({} corners, {} x {} px)\n",
        c.views.len(),
        r.images,
        dir.display(),
        c.corners,
        c.camera.width_px,
        c.camera.height_px
    );
    t.push_str(&format!(
        "{} after {} iterations ({})\n",
        if c.converged() {
            "converged"
        } else {
            "NOT converged"
        },
        c.iterations,
        c.termination.describe()
    ));
    for (i, name) in c.model.names().iter().enumerate() {
        t.push_str(&format!(
            "  {name:<6} {:>14.6}  std {}\n",
            c.parameters[i],
            std_text(c.std[i])
        ));
    }
    t.push_str(&format!(
        "reprojection rms {:.4} px over {} corners (OpenCV's calibrateCamera start: {:.4} px)\n",
        c.rms_px, c.corners, r.opencv_rms_px
    ));
    match &c.held_out {
        Some(h) => t.push_str(&format!(
            "held-out reprojection rms {:.4} px ({} folds over views, {} corners)\n",
            h.rms_px,
            h.folds.len(),
            h.corners
        )),
        None => t.push_str("held-out reprojection: not formed\n"),
    }
    t.push_str(&format!(
        "coverage: {:.0} % of the image's {} x {} cells, {:.0} % of the way to its corners; tilt {:.0} to {:.0} deg; fx-distance correlation {}\n",
        c.coverage.cells_pct,
        COVERAGE_GRID.0,
        COVERAGE_GRID.1,
        c.coverage.radius_pct,
        c.views.iter().map(|v| v.tilt_deg).fold(f64::INFINITY, f64::min),
        c.views.iter().map(|v| v.tilt_deg).fold(0.0, f64::max),
        c.focal_distance_correlation.map_or("not determined".into(), |v| format!("{v:.3}"))
    ));
    for x in &r.rejected {
        t.push_str(&format!("  rejected {}: {}\n", x.image, x.reason));
    }
    for f in &c.findings {
        t.push_str(&format!("finding: {f}\n"));
    }
    t
}

/// The camera file: OpenCV FileStorage YAML as `cv::FileStorage` writes it, with the fit's rms,
/// the number of views and, when every one is determined, the parameters' std
/// (`std_deviations_intrinsics`, in the order of OpenCV's `calibrateCamera` output of that name).
pub fn camera_yaml(c: &IntrinsicsCalibration) -> String {
    let std: Option<Vec<f64>> = c.std.iter().copied().collect();
    c.camera
        .to_yaml_string_with_fit(c.rms_px, c.views.len(), std.as_deref())
}

/// The files of a camera report, `index.html` last.
pub const CAMERA_REPORT_FILES: [&str; 2] = ["coverage.svg", "index.html"];
const TITLE_START: &str = "<title>cellwatch camera calibration: ";

/// Whether `dir` holds nothing but a previous camera report (so a new one may replace it).
fn holds_only_a_camera_report(dir: &Path) -> bool {
    let gone = |e: &std::io::Error| e.kind() == std::io::ErrorKind::NotFound;
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) => return gone(&e),
    };
    for entry in entries {
        let Ok(entry) = entry else { return false };
        if !CAMERA_REPORT_FILES.iter().any(|f| entry.file_name() == *f) {
            return false;
        }
    }
    match std::fs::read_to_string(dir.join("index.html")) {
        Ok(html) => html.contains(TITLE_START),
        Err(e) => gone(&e),
    }
}

/// The coverage plot: every corner of every view as a dot on the image's outline, the grid's
/// cells that hold a corner shaded.
fn coverage_svg(r: &CameraCalibration) -> String {
    let views = &r.views;
    let cam: &CameraModel = &r.calibration.camera;
    let (w, h) = (cam.width_px as f64, cam.height_px as f64);
    let scale = 640.0 / w;
    let (sw, sh) = (w * scale, h * scale);
    let mut svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{sw:.0}\" height=\"{sh:.0}\" viewBox=\"0 0 {sw:.1} {sh:.1}\">\n<rect x=\"0\" y=\"0\" width=\"{sw:.1}\" height=\"{sh:.1}\" fill=\"#fafafa\" stroke=\"#444\"/>\n"
    );
    let (cols, rows) = COVERAGE_GRID;
    let mut hit = vec![false; cols * rows];
    for c in views.iter().flat_map(|v| &v.corners) {
        let i = ((c.pixel[0] + 0.5) / w * cols as f64)
            .floor()
            .clamp(0.0, cols as f64 - 1.0) as usize;
        let j = ((c.pixel[1] + 0.5) / h * rows as f64)
            .floor()
            .clamp(0.0, rows as f64 - 1.0) as usize;
        hit[j * cols + i] = true;
    }
    let (cw, ch) = (sw / cols as f64, sh / rows as f64);
    for j in 0..rows {
        for i in 0..cols {
            svg.push_str(&format!(
                "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{cw:.1}\" height=\"{ch:.1}\" fill=\"{}\" stroke=\"#ccc\"/>\n",
                i as f64 * cw,
                j as f64 * ch,
                if hit[j * cols + i] { "#dde8f6" } else { "#f6dede" }
            ));
        }
    }
    for c in views.iter().flat_map(|v| &v.corners) {
        svg.push_str(&format!(
            "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"1.2\" fill=\"#1f4e9c\"/>\n",
            c.pixel[0] * scale,
            c.pixel[1] * scale
        ));
    }
    svg.push_str("</svg>\n");
    svg
}

fn report_html(r: &CameraCalibration, dir: &Path) -> String {
    let c = &r.calibration;
    let mut html = format!(
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\">{TITLE_START}{}</title><style>{}</style></head><body>\n<h1>Camera calibration: {}</h1>\n",
        escape(&dir.display().to_string()),
        super::STYLE,
        escape(&dir.display().to_string())
    );
    html.push_str(&format!(
        "<p>{} views of {} images, {} corners, {} x {} px; reprojection rms <b>{:.4} px</b>{}; {}.</p>\n",
        c.views.len(),
        r.images,
        c.corners,
        c.camera.width_px,
        c.camera.height_px,
        c.rms_px,
        c.held_out
            .as_ref()
            .map_or(String::new(), |h| format!(", held out over views {:.4} px", h.rms_px)),
        escape(&c.termination.describe())
    ));
    html.push_str("<h2>Findings</h2>\n<ul>\n");
    if c.findings.is_empty() {
        html.push_str("<li>none</li>\n");
    }
    for f in &c.findings {
        html.push_str(&format!("<li class=\"warn\">{}</li>\n", escape(f)));
    }
    html.push_str("</ul>\n<h2>Parameters</h2>\n<table><tr><th class=\"l\">parameter</th><th>value</th><th>std (1 sigma)</th></tr>\n");
    for (i, name) in c.model.names().iter().enumerate() {
        html.push_str(&format!(
            "<tr><td class=\"l\">{name}</td><td>{:.6}</td><td>{}</td></tr>\n",
            c.parameters[i],
            std_text(c.std[i])
        ));
    }
    html.push_str(&format!(
        "</table>\n<h2>Coverage</h2>\n<p>Corners covered {:.0} % of the image's {} x {} cells (blue: holds a corner) and reached {:.0} % of the way from its centre to its corners.</p>\n<p><img src=\"coverage.svg\" alt=\"coverage of the image by corners\"></p>\n",
        c.coverage.cells_pct, COVERAGE_GRID.0, COVERAGE_GRID.1, c.coverage.radius_pct
    ));
    html.push_str("<h2>Views</h2>\n<table><tr><th class=\"l\">image</th><th>corners</th><th>rms px</th><th>tilt deg</th><th>distance mm</th></tr>\n");
    for v in &c.views {
        html.push_str(&format!(
            "<tr><td class=\"l\">{}</td><td>{}</td><td>{:.4}</td><td>{:.1}</td><td>{:.0}</td></tr>\n",
            escape(&v.name),
            v.corners,
            v.rms_px,
            v.tilt_deg,
            v.distance_mm
        ));
    }
    html.push_str("</table>\n");
    if !r.rejected.is_empty() {
        html.push_str("<h2>Rejected images</h2>\n<ul>\n");
        for x in &r.rejected {
            html.push_str(&format!(
                "<li>{}: {}</li>\n",
                escape(&x.image),
                escape(&x.reason)
            ));
        }
        html.push_str("</ul>\n");
    }
    html.push_str("</body></html>\n");
    html
}

/// Writes the report into `out_dir` whole (a previous camera report there is replaced; any
/// other content refuses) and returns the path of `index.html`.
pub fn write_camera_report(
    out_dir: &Path,
    r: &CameraCalibration,
    images_dir: &Path,
) -> Result<PathBuf, ReportError> {
    let files = [
        ("coverage.svg", coverage_svg(r)),
        ("index.html", report_html(r, images_dir)),
    ];
    super::write_report_dir(out_dir, &files, holds_only_a_camera_report)
}
