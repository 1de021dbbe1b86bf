//! The calibration report: one self-contained HTML page (`index.html`, inline CSS, no scripts)
//! with its SVG plots beside it in one directory.
//!
//! Owns what a person looks at after `cellwatch calibrate --report OUT_DIR`: the measured
//! against the model tool path in three projections, the residuals per image (px and mm), box
//! plots of the position errors per axis, the rejected images and why, the parameter table with
//! 1-sigma uncertainties, the observability warnings, and the pose advice ([`crate::calibrate::advice`]).
//! It computes nothing the calibration does not already hold, apart from the model tool path
//! (forward kinematics at the estimate).
//!
//! The report directory is written whole or not at all: every file goes into a fresh
//! temporary directory beside the target, which then replaces the target in one rename
//! (`store::atomic_file::replace_dir`). A reader sees the previous report or the new one,
//! concurrent runs each leave a whole report, and a failed write leaves the previous report
//! and no temporary directory. An existing directory is replaced only when it holds nothing
//! but a previous cellwatch report ([`holds_only_a_report`]); the user's own files are never
//! removed.
//!
//! The JSON payload types of the other outputs live beside it: [`solution`] (identify),
//! [`calibration`] (calibrate), [`log_truth`] (simulate-log), built from [`json`]'s pieces.

pub mod calibration;
pub mod camera;
pub mod detect;
pub mod json;
pub mod log_truth;
pub mod plots;
pub mod solution;

pub use json::to_json_pretty;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use plotters::style::RGBColor;

use crate::calibrate::advice::Advice;
use crate::calibrate::Calibration;
use crate::solve::bundle::BASE_TOOL_NAMES;
use crate::solve::stats::CORRELATION_WARNING;
use crate::store::session::Session;

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{path}: cannot write the report: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("report plot {file}: {message}")]
    Plot { file: String, message: String },
}

/// HTML-escapes text for element content and attribute values.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// Per-image tool position: measured b_from_e against the model's b_from_0 * 0_from_6(q) * 6_from_e, mm.
struct PathPoint {
    measured_mm: [f64; 3],
    model_mm: [f64; 3],
}

fn path_points(session: &Session, c: &Calibration) -> Vec<PathPoint> {
    let s = &c.bundle.state;
    c.used
        .iter()
        .map(|u| {
            let model =
                s.world_from_base * session.robot.base_from_flange(&u.q_rad) * s.flange_from_tool;
            let (m, p) = (
                u.world_from_tool.translation.vector,
                model.translation.vector,
            );
            PathPoint {
                measured_mm: [m.x, m.y, m.z],
                model_mm: [p.x, p.y, p.z],
            }
        })
        .collect()
}

const STYLE: &str = "body{font-family:sans-serif;margin:1.5em;max-width:1200px;color:#222}\
table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}\
th{background:#eee}td.l,th.l{text-align:left}.warn{color:#a40000}.plots img{margin:4px;border:1px solid #ddd}\
code{font-size:90%}";

/// The files of a report, `index.html` last; nothing else is ever in a report directory.
pub const REPORT_FILES: [&str; 7] = [
    "path_xy.svg",
    "path_xz.svg",
    "path_yz.svg",
    "residuals_px.svg",
    "residuals_mm.svg",
    "errors_box.svg",
    "index.html",
];

/// How every report page begins its title (reports of earlier versions too): what
/// [`holds_only_a_report`] recognises.
const TITLE_START: &str = "<title>cellwatch calibration: ";

/// Whether `dir` holds nothing but (part of) a cellwatch report, so a new report may replace
/// it: every entry is one of [`REPORT_FILES`] and its `index.html`, if any, is a report page.
/// A directory that is gone by now (a concurrent run replaced it) holds nothing to protect.
pub fn holds_only_a_report(dir: &Path) -> bool {
    let gone = |e: &std::io::Error| e.kind() == std::io::ErrorKind::NotFound;
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) => return gone(&e),
    };
    for entry in entries {
        let Ok(entry) = entry else { return false };
        let name = entry.file_name();
        if !REPORT_FILES.iter().any(|f| name == *f) {
            return false;
        }
    }
    match std::fs::read_to_string(dir.join("index.html")) {
        Ok(html) => html.contains(TITLE_START),
        Err(e) => gone(&e),
    }
}

/// Writes the report into `out_dir` whole (see the module docs), creating its parent if
/// missing, and returns the path of `index.html`. Nothing is written when a plot cannot be
/// rendered; a previous report stays as it was when anything fails.
pub fn write_report(
    out_dir: &Path,
    session: &Session,
    c: &Calibration,
    advice: Option<&Advice>,
) -> Result<PathBuf, ReportError> {
    let files = render_report(session, c, advice)?;
    write_report_dir(out_dir, &files, holds_only_a_report)
}

/// Writes `files` (name, contents) into `out_dir` whole: staged in a directory beside it, then
/// swapped in, replacing a previous one only where `may_replace` says it holds nothing else;
/// returns the path of `index.html`. A previous report stays as it was when anything fails.
pub(crate) fn write_report_dir<S: AsRef<str>>(
    out_dir: &Path,
    files: &[(&str, S)],
    may_replace: fn(&Path) -> bool,
) -> Result<PathBuf, ReportError> {
    let write_error = |path: PathBuf| move |source| ReportError::Write { path, source };
    if out_dir.file_name().is_none() {
        return Err(write_error(out_dir.to_path_buf())(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "name the report directory itself (not . or ..); it is replaced whole",
        )));
    }
    if let Some(parent) = out_dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(write_error(out_dir.to_path_buf()))?;
    }
    let staged = crate::store::atomic_file::temp_path_beside(out_dir);
    std::fs::create_dir(&staged).map_err(write_error(out_dir.to_path_buf()))?;
    let written = files
        .iter()
        .try_for_each(|(name, contents)| {
            crate::store::atomic_file::write_atomically(
                &staged.join(name),
                contents.as_ref().as_bytes(),
            )
            .map_err(write_error(out_dir.join(name)))
        })
        .and_then(|()| {
            crate::store::atomic_file::replace_dir(&staged, out_dir, may_replace)
                .map_err(write_error(out_dir.to_path_buf()))
        });
    if written.is_err() {
        let _ = std::fs::remove_dir_all(&staged);
    }
    written?;
    Ok(out_dir.join("index.html"))
}

/// Renders one plot into `files`; returns its file name for the page.
fn plot(
    files: &mut Vec<(&'static str, String)>,
    file: &'static str,
    svg: Result<String, String>,
) -> Result<String, ReportError> {
    let svg = svg.map_err(|message| ReportError::Plot {
        file: file.to_string(),
        message,
    })?;
    files.push((file, svg));
    Ok(file.to_string())
}

/// Every file of the report as (name, contents), in [`REPORT_FILES`] order.
fn render_report(
    session: &Session,
    c: &Calibration,
    advice: Option<&Advice>,
) -> Result<Vec<(&'static str, String)>, ReportError> {
    let mut files = Vec::with_capacity(REPORT_FILES.len());
    let points = path_points(session, c);
    let mut path_plots = Vec::new();
    for (file, title, (a, b), (na, nb)) in [
        (
            "path_xy.svg",
            "tool path, top view (x-y)",
            (0, 1),
            ("x", "y"),
        ),
        (
            "path_xz.svg",
            "tool path, side view (x-z)",
            (0, 2),
            ("x", "z"),
        ),
        (
            "path_yz.svg",
            "tool path, side view (y-z)",
            (1, 2),
            ("y", "z"),
        ),
    ] {
        let measured: Vec<(f64, f64)> = points
            .iter()
            .map(|p| (p.measured_mm[a], p.measured_mm[b]))
            .collect();
        let model: Vec<(f64, f64)> = points
            .iter()
            .map(|p| (p.model_mm[a], p.model_mm[b]))
            .collect();
        path_plots.push(plot(
            &mut files,
            file,
            plots::path_view(title, (na, nb), &measured, &model),
        )?);
    }
    let tool_px: Vec<f64> = c.bundle.image_rms_px.iter().map(|r| r.0).collect();
    let world_px: Vec<f64> = c.bundle.image_rms_px.iter().map(|r| r.1).collect();
    let residual_px = plot(
        &mut files,
        "residuals_px.svg",
        plots::per_image(
            "reprojection rms per image",
            "rms (px)",
            &[
                ("tool rig", RGBColor(200, 30, 30), tool_px),
                ("world rig", RGBColor(30, 30, 200), world_px),
            ],
        ),
    )?;
    let error_mm: Vec<f64> = points
        .iter()
        .map(|p| {
            (0..3)
                .map(|k| (p.measured_mm[k] - p.model_mm[k]).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .collect();
    let residual_mm = plot(
        &mut files,
        "residuals_mm.svg",
        plots::per_image(
            "tool position error per image |measured - model|",
            "error (mm)",
            &[(
                "|b_from_e measured - model|",
                RGBColor(30, 130, 30),
                error_mm.clone(),
            )],
        ),
    )?;
    let axis_errors: Vec<(&str, Vec<f64>)> = ["x", "y", "z"]
        .iter()
        .enumerate()
        .map(|(k, n)| {
            (
                *n,
                points
                    .iter()
                    .map(|p| p.measured_mm[k] - p.model_mm[k])
                    .collect(),
            )
        })
        .collect();
    let boxes = plot(
        &mut files,
        "errors_box.svg",
        plots::box_plots(
            "tool position error per axis (measured - model)",
            "error (mm)",
            &axis_errors,
        ),
    )?;

    let html = page(
        session,
        c,
        advice,
        &path_plots,
        &residual_px,
        &residual_mm,
        &boxes,
        &error_mm,
    );
    files.push(("index.html", html));
    debug_assert!(files.iter().map(|f| f.0).eq(REPORT_FILES));
    Ok(files)
}

fn img(file: &str, alt: &str) -> String {
    format!(
        "<img src=\"{}\" alt=\"{}\" width=\"560\" height=\"420\">",
        escape(file),
        escape(alt)
    )
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("undetermined".to_string(), |v| format!("{v:.digits$}"))
}

#[allow(clippy::too_many_arguments)]
fn page(
    session: &Session,
    c: &Calibration,
    advice: Option<&Advice>,
    path_plots: &[String],
    residual_px: &str,
    residual_mm: &str,
    boxes: &str,
    error_mm: &[f64],
) -> String {
    let s = &c.solution;
    let mut h = String::new();
    let title = format!("cellwatch calibration: {}", session.dir.display());
    let _ = write!(h, "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title><style>{STYLE}</style></head><body>\n", escape(&title));
    let _ = writeln!(h, "<h1>{}</h1>", escape(&title));
    let _ = writeln!(
        h,
        "<p>Robot <code>{}</code>, model <code>{}</code>: {} ({} iterations). Reprojection rms {:.3} px over {} corners (world rig {:.3} px, tool rig {:.3} px). Images: {} used over {} poses, {} rejected.</p>",
        escape(&session.robot.name),
        escape(s.model.name()),
        escape(&s.termination.describe()),
        s.iterations,
        c.bundle.rms_px,
        c.bundle.corners,
        c.bundle.world_rms_px,
        c.bundle.tool_rms_px,
        c.used.len(),
        s.stops,
        c.rejected.len()
    );
    let held_out = match &c.held_out {
        Ok(o) => format!(
            "held-out rms {:.3} mm, max {:.3} mm (each of the {} poses predicted by an adjustment that did not see it, {} folds)",
            o.rms_mm,
            o.max_mm,
            o.poses,
            o.folds.len()
        ),
        Err(e) => format!("no held-out error ({e})"),
    };
    let _ = writeln!(
        h,
        "<p>Tool position: residual rms {:.3} mm; {}.</p>",
        s.rms_mm,
        escape(&held_out)
    );

    // Parameters.
    let _ = writeln!(h, "<h2 id=\"parameters\">Parameters (1 sigma)</h2>\n<table id=\"parameter-table\"><tr><th class=\"l\">parameter</th><th>value</th><th>std (1 sigma)</th><th class=\"l\">unit</th></tr>");
    for p in &s.parameters {
        let _ = writeln!(
            h,
            "<tr><td class=\"l\">{}</td><td>{:.4}</td><td>{}</td><td class=\"l\">{}</td></tr>",
            escape(p.name),
            p.value,
            fmt_opt(p.std, 4),
            escape(p.unit)
        );
    }
    let _ = writeln!(h, "</table>\n<p>Translations of b_from_0 (x0 y0 z0) and 6_from_e (xe ye ze) in mm; rotations as rotation vectors in deg. Condition number of the information: {:.3e}.</p>", s.covariance.condition_number);
    for cam in &c.cameras {
        let t = cam.camera_from_world.translation.vector;
        let _ = writeln!(
            h,
            "<p>Camera <code>{}</code>: c_from_b translation ({:.2}, {:.2}, {:.2}) mm, std ({:.3}, {:.3}, {:.3}) mm, rotation std ({:.4}, {:.4}, {:.4}) deg, {} images.</p>",
            escape(&cam.name),
            t.x,
            t.y,
            t.z,
            cam.std_translation_mm[0],
            cam.std_translation_mm[1],
            cam.std_translation_mm[2],
            cam.std_rotation_deg[0],
            cam.std_rotation_deg[1],
            cam.std_rotation_deg[2],
            cam.images
        );
    }

    // Observability.
    let _ = writeln!(
        h,
        "<h2 id=\"warnings\">Observability and correlation warnings</h2>"
    );
    let strong = s.covariance.strong_correlations();
    if s.findings.is_empty() && strong.is_empty() {
        let _ = writeln!(h, "<p>No parameter pair is correlated beyond {CORRELATION_WARNING}; every std is within its limit.</p>");
    } else {
        let _ = writeln!(h, "<ul>");
        for f in &s.findings {
            let _ = writeln!(h, "<li class=\"warn\">{}</li>", escape(f));
        }
        let _ = writeln!(h, "</ul>");
    }
    let _ = writeln!(
        h,
        "<details><summary>correlation matrix (base and tool)</summary><table><tr><th></th>"
    );
    for n in BASE_TOOL_NAMES {
        let _ = write!(h, "<th>{n}</th>");
    }
    let _ = writeln!(h, "</tr>");
    let corr = &s.covariance.correlation;
    for (i, n) in BASE_TOOL_NAMES.iter().enumerate() {
        let _ = write!(h, "<tr><th>{n}</th>");
        for j in 0..BASE_TOOL_NAMES.len().min(corr.ncols()) {
            let r = if i < corr.nrows() {
                corr[(i, j)]
            } else {
                f64::NAN
            };
            let class = if i != j && r.abs() >= CORRELATION_WARNING {
                " class=\"warn\""
            } else {
                ""
            };
            let _ = write!(h, "<td{class}>{r:.2}</td>");
        }
        let _ = writeln!(h, "</tr>");
    }
    let _ = writeln!(h, "</table></details>");

    // Plots.
    let _ = writeln!(h, "<h2 id=\"path\">Tool path: measured against model</h2>\n<p>Measured b_from_e per image (from the per-image rig poses) against the model b_from_0 * 0_from_6(q) * 6_from_e at the adjusted base and tool.</p>\n<div class=\"plots\">");
    for (file, alt) in path_plots
        .iter()
        .zip(["tool path x-y", "tool path x-z", "tool path y-z"])
    {
        let _ = writeln!(h, "{}", img(file, alt));
    }
    let _ = writeln!(h, "</div>\n<h2 id=\"residuals\">Residuals per image</h2>\n<div class=\"plots\">{}\n{}\n{}</div>", img(residual_px, "reprojection rms per image"), img(residual_mm, "tool position error per image"), img(boxes, "box plots of the error per axis"));
    let _ = writeln!(h, "<details><summary>residuals per image (table)</summary><table><tr><th class=\"l\">image</th><th>pose</th><th>tool rms (px)</th><th>world rms (px)</th><th>|measured - model| (mm)</th></tr>");
    for (k, u) in c.used.iter().enumerate() {
        let (t, w) = c
            .bundle
            .image_rms_px
            .get(k)
            .copied()
            .unwrap_or((f64::NAN, f64::NAN));
        let _ = writeln!(h, "<tr><td class=\"l\">{}</td><td>{}</td><td>{t:.3}</td><td>{w:.3}</td><td>{:.3}</td></tr>", escape(&u.image), u.pose, error_mm.get(k).copied().unwrap_or(f64::NAN));
    }
    let _ = writeln!(h, "</table></details>");

    // Rejected.
    let _ = writeln!(
        h,
        "<h2 id=\"rejected\">Rejected images ({})</h2>",
        c.rejected.len()
    );
    if c.rejected.is_empty() {
        let _ = writeln!(h, "<p>None: every image was used.</p>");
    } else {
        let _ = writeln!(h, "<table id=\"rejected-table\"><tr><th class=\"l\">image</th><th class=\"l\">reason</th></tr>");
        for r in &c.rejected {
            let _ = writeln!(
                h,
                "<tr><td class=\"l\">{}</td><td class=\"l\">{}</td></tr>",
                escape(&r.image),
                escape(&r.reason)
            );
        }
        let _ = writeln!(h, "</table>");
    }

    // Advice.
    let _ = writeln!(h, "<h2 id=\"advice\">Advice: poses that would help</h2>");
    match advice {
        None => {
            let _ = writeln!(h, "<p>No advice: the information of the recorded images could not be formed at the estimate.</p>");
        }
        Some(a) => advice_section(&mut h, a),
    }
    let _ = writeln!(h, "</body></html>");
    h
}

fn advice_section(h: &mut String, a: &Advice) {
    if a.weak.is_empty() {
        let _ = writeln!(
            h,
            "<p>Every base and tool parameter is well determined by this data.</p>"
        );
    } else {
        let _ = writeln!(h, "<p>Weakly determined:</p><ul>");
        for w in &a.weak {
            let _ = writeln!(h, "<li class=\"warn\">{}</li>", escape(w));
        }
        let _ = writeln!(h, "</ul>");
    }
    let dir: Vec<String> = a
        .worst_direction_parameters
        .iter()
        .map(|(n, v)| format!("{v:+.2} {n}"))
        .collect();
    let _ = writeln!(
        h,
        "<p>Worst-determined direction (unit-free, normalised by the current std): {} (eigenvalue {:.3}; 1 means uncorrelated).</p>",
        escape(&dir.join(", ")),
        a.current.worst_direction
    );
    let _ = writeln!(h, "<p>{} candidate joint sets generated around the recorded poses (wrist joints tilted, and random moves); {} of them show both rigs whole and apart to every camera at the calibrated c_from_b.</p>", a.candidates, a.visible_candidates);
    if a.suggestions.is_empty() {
        let _ = writeln!(h, "<p>No visible candidate to suggest.</p>");
        return;
    }
    let flagged: Vec<String> = a
        .flagged_pairs
        .iter()
        .map(|&(i, j)| format!("|corr({}, {})|", BASE_TOOL_NAMES[i], BASE_TOOL_NAMES[j]))
        .collect();
    let _ = write!(h, "<p>Suggested poses, best first; predictions after adding each pose and those above it, linearised at the current estimate. The numbers come from the advice's uncertainty model: independent noise on every corner ({:.2e} px^2) plus an error of each world-rig corner shared by all its images ({:.2e} px^2), fitted to the reported covariance; the row 'now' is that model for the recorded images. The shared part does not shrink with more poses.</p>\n<table id=\"suggestions\"><tr><th>#</th><th class=\"l\">q (rad)</th><th class=\"l\">from</th><th>worst direction</th>", a.noise_variance_px2, a.shared_variance_px2);
    for f in &flagged {
        let _ = write!(h, "<th>{}</th>", escape(f));
    }
    let _ = writeln!(h, "<th class=\"l\">std now &rarr; predicted</th></tr>");
    let std_cells = |p: &crate::calibrate::advice::Prediction| -> String {
        // The four largest relative improvements, so the table stays readable.
        let mut v: Vec<(usize, f64, f64)> = (0..12)
            .filter_map(|i| Some((i, a.current.std[i]?, p.std[i]?)))
            .collect();
        v.sort_by(|x, y| (x.2 / x.1).total_cmp(&(y.2 / y.1)));
        v.iter()
            .take(4)
            .map(|(i, now, new)| {
                let unit = if matches!(i, 3..=5 | 9..=11) {
                    "deg"
                } else {
                    "mm"
                };
                format!("{} {now:.3} &rarr; {new:.3} {unit}", BASE_TOOL_NAMES[*i])
            })
            .collect::<Vec<_>>()
            .join("; ")
    };
    let _ = write!(
        h,
        "<tr><td>now</td><td class=\"l\"></td><td class=\"l\">as recorded</td><td>{:.3}</td>",
        a.current.worst_direction
    );
    for (_, _, r) in &a.current.flagged_correlations {
        let _ = write!(h, "<td>{:.3}</td>", r.abs());
    }
    let _ = writeln!(h, "<td class=\"l\"></td></tr>");
    for (k, sug) in a.suggestions.iter().enumerate() {
        let q: Vec<String> = sug.q_rad.iter().map(|v| format!("{v:.4}")).collect();
        let _ = write!(h, "<tr><td>{}</td><td class=\"l\"><code>[{}]</code></td><td class=\"l\">pose {}: {}</td><td>{:.3}</td>", k + 1, q.join(", "), sug.near_pose, escape(&sug.change), sug.predicted.worst_direction);
        for (_, _, r) in &sug.predicted.flagged_correlations {
            let _ = write!(h, "<td>{:.3}</td>", r.abs());
        }
        let _ = writeln!(h, "<td class=\"l\">{}</td></tr>", std_cells(&sug.predicted));
    }
    let _ = writeln!(h, "</table>");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_directory_holding_nothing_but_a_report_may_be_replaced() {
        let d = std::env::temp_dir().join(format!("cw-report-owned-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        assert!(holds_only_a_report(&d), "a directory that is not there");
        std::fs::create_dir_all(&d).unwrap();
        assert!(holds_only_a_report(&d), "an empty directory");
        std::fs::write(d.join("path_xy.svg"), "<svg/>").unwrap();
        assert!(holds_only_a_report(&d), "part of a report");
        std::fs::write(d.join("index.html"), "<html>the user's page</html>").unwrap();
        assert!(!holds_only_a_report(&d), "someone else's index.html");
        std::fs::write(
            d.join("index.html"),
            format!("<!DOCTYPE html>\n<html><head>{TITLE_START}x</title>"),
        )
        .unwrap();
        assert!(holds_only_a_report(&d));
        std::fs::write(d.join("notes.txt"), "mine").unwrap();
        assert!(!holds_only_a_report(&d), "a file a report never holds");
        let _ = std::fs::remove_dir_all(&d);
    }
}
