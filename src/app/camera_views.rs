//! `cellwatch camera calibrate --live`'s first half: views of the board taken from the
//! configured camera. Each frame goes through the frame pipeline (the board's markers, their
//! edge-fit corners, its pose with the config's camera model, which is only a guess before the
//! calibration and good enough for the tilt); the view picker
//! (`crate::calibrate::intrinsics::view_picker`) decides which frames become views. Each view's
//! frame is saved to the session's directory as a PNG, so the calibration that follows is the
//! offline one on those images (`crate::app::camera_calibration`), and the same images can be
//! calibrated again later. Once the coverage targets are met, the calibration of the views so
//! far (the offline job's, without its held-out check) says whether the parameters' precision
//! meets its targets too; the session ends when it does.
//!
//! Must not touch: the calibration's result (the offline job makes it), the state directory,
//! the broker.

use std::path::Path;
use std::time::Instant;

use crate::app::camera_calibration::{
    calibrate_camera_from_images, plane_from_rig, push_board_corners, MIN_MARKERS_PER_VIEW,
};
use crate::app::run::open_source;
use crate::app::service::StopSignal;
use crate::calibrate::intrinsics::view_picker::{
    coverage_unmet, precision_unmet, Decision, SeenMarker, ViewPicker, ViewSpot,
};
use crate::calibrate::intrinsics::{self, DistortionModel, IntrinsicsOptions, View};
use crate::capture::sim::SharedJoints;
use crate::config::run::RunConfig;
use crate::geometry::Pose;
use crate::vision::{FramePipeline, Rig, VisionError};

/// How often a line says why no view is being taken, s.
pub const STATUS_EVERY_S: f64 = 2.0;
/// New views between two precision checks once the coverage is met.
pub const CHECK_EVERY_VIEWS: usize = 3;

/// The session's settings (the CLI's flags).
#[derive(Debug, Clone)]
pub struct LiveOptions {
    /// Largest mean corner shift between frames that counts as still, px.
    pub still_px: f64,
    /// Views the coverage asks for.
    pub target_views: usize,
    /// The session ends with this many views, targets met or not.
    pub max_views: usize,
    /// ... or after this long, s.
    pub max_s: Option<f64>,
    /// The distortion model of the precision check.
    pub model: DistortionModel,
}

#[derive(Debug, thiserror::Error)]
pub enum LiveViewsError {
    /// The config's camera or rigs do not make a pipeline: the user's input.
    #[error(transparent)]
    Vision(#[from] VisionError),
    /// The views' directory cannot be used: the user's input.
    #[error("--images {dir}: {message}")]
    Dir { dir: String, message: String },
    /// The camera could not be opened, or failed.
    #[error("{0}")]
    Camera(String),
}

/// How the session ended.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveViews {
    pub frames: u64,
    pub views: usize,
    /// Whether the coverage and precision targets were met.
    pub targets_met: bool,
    pub ended: String,
}

/// Takes views of `board` (one of the config's rigs, planar) from the config's camera into
/// `dir` (created; it must be empty), until the targets are met, a limit of `options`, a stop
/// signal or the source's end. `line` takes each progress line.
pub fn take_views(
    config: &RunConfig,
    board: &Rig,
    dir: &Path,
    options: &LiveOptions,
    stop: &StopSignal,
    line: &mut dyn FnMut(&str),
) -> Result<LiveViews, LiveViewsError> {
    prepare_dir(dir)?;
    let camera = *config.camera.model();
    let (w, h) = (camera.width_px, camera.height_px);
    let mut pipeline = FramePipeline::new(camera, std::slice::from_ref(board))?;
    let mut source = open_source(config, &SharedJoints::new())
        .map_err(|e| LiveViewsError::Camera(format!("camera: {e}")))?;
    line(&format!(
        "camera opened: {}; show board '{}' still, in turn all over the image, near and far, tilted",
        source.opened(),
        board.name
    ));
    let plane = plane_from_rig(board);
    let normal_in_rig = board.markers[0].front_normal();
    let mut picker = ViewPicker::new(w, h, options.still_px, MIN_MARKERS_PER_VIEW);
    let mut views: Vec<View> = Vec::new();
    let mut seen: Vec<SeenMarker> = Vec::new();
    let started = Instant::now();
    let mut last_status = Instant::now();
    let mut last_decision = Decision::NotSeen;
    let mut checked_at: Option<usize> = None;
    let mut frames = 0u64;
    let end = |views: &[View], targets_met, ended: String, frames| LiveViews {
        frames,
        views: views.len(),
        targets_met,
        ended,
    };
    loop {
        if stop.requested() {
            return Ok(end(&views, false, "stopped by a signal".into(), frames));
        }
        if options
            .max_s
            .is_some_and(|s| started.elapsed().as_secs_f64() >= s)
        {
            return Ok(end(&views, false, "--max-s reached".into(), frames));
        }
        let frame = match source.next_frame() {
            Ok(Some(f)) => f,
            Ok(None) => return Ok(end(&views, false, "the source ended".into(), frames)),
            Err(e) if e.source_continues() => {
                line(&format!("bad frame: {e}"));
                continue;
            }
            Err(e) => return Err(LiveViewsError::Camera(format!("camera fault: {e}"))),
        };
        frames += 1;
        let observation = match pipeline.process(&frame.image) {
            Ok(o) => o,
            Err(e) => {
                line(&format!("bad frame: {}: {e}", frame.origin));
                continue;
            }
        };
        // Only markers whose edge fit succeeded: as the offline job takes them.
        seen.clear();
        seen.extend(
            observation
                .markers
                .iter()
                .filter(|m| m.rig == Some(0) && m.refined)
                .map(|m| (m.id, m.corners_px)),
        );
        let normal = observation
            .pose_of(0)
            .map(|p| p.camera_from_rig.rotation * normal_in_rig);
        let decision = picker.on_frame(&seen, normal.as_ref());
        let Decision::Take(spot) = decision else {
            if decision != last_decision || last_status.elapsed().as_secs_f64() >= STATUS_EVERY_S {
                line(&status_line(&decision, views.len()));
                last_status = Instant::now();
            }
            last_decision = decision;
            continue;
        };
        last_decision = decision;
        let name = format!("view-{:03}.png", views.len() + 1);
        let path = dir.join(&name);
        crate::store::image_file::save_grey_png(&path, &frame.image)?;
        views.push(board_view(&seen, board, &plane, &path));
        line(&taken_line(views.len(), &spot, &name));
        let coverage = intrinsics::coverage(&views, w, h);
        let unmet = coverage_unmet(&coverage, picker.taken(), options.target_views);
        if !unmet.is_empty() {
            line(&format!("  still wanted: {}", unmet.join("; ")));
        } else if checked_at.is_none_or(|n| views.len() >= n + CHECK_EVERY_VIEWS) {
            checked_at = Some(views.len());
            let (summary, unmet) = precision_check(dir, board, options.model);
            if unmet.is_empty() {
                line(&format!(
                    "  check: {summary}: coverage and precision targets met"
                ));
                return Ok(end(&views, true, "targets met".into(), frames));
            }
            line(&format!(
                "  check: {summary}; still wanted: {}",
                unmet.join("; ")
            ));
        } else {
            line("  coverage met; the next precision check after more views");
        }
        if views.len() >= options.max_views {
            return Ok(end(
                &views,
                false,
                format!("{} views (--max-views)", views.len()),
                frames,
            ));
        }
        last_status = Instant::now();
    }
}

/// The directory must be new or empty: views of another session must not join this one.
fn prepare_dir(dir: &Path) -> Result<(), LiveViewsError> {
    let bad = |message: String| LiveViewsError::Dir {
        dir: dir.display().to_string(),
        message,
    };
    match std::fs::read_dir(dir) {
        Ok(mut entries) => {
            if entries.next().is_some() {
                return Err(bad(
                    "not empty: the live session writes its views into a new or empty directory \
                     (calibrate images already taken without --live)"
                        .into(),
                ));
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::create_dir_all(dir).map_err(|e| bad(format!("cannot create it: {e}")))
        }
        Err(e) => Err(bad(format!("cannot read it: {e}"))),
    }
}

/// The board's corners of one frame in the board's plane, as the offline job forms them.
fn board_view(seen: &[SeenMarker], board: &Rig, plane_from_rig: &Pose, path: &Path) -> View {
    let mut corners = Vec::with_capacity(4 * seen.len());
    for (id, pixels) in seen {
        if let Some(m) = board.marker(*id) {
            push_board_corners(&mut corners, &m.corners_mm, pixels, plane_from_rig);
        }
    }
    View {
        name: path.display().to_string(),
        corners,
    }
}

fn status_line(decision: &Decision, views: usize) -> String {
    let what = match decision {
        Decision::NotSeen => {
            format!("board not seen (a view needs {MIN_MARKERS_PER_VIEW} of its markers)")
        }
        Decision::Moving => "board moving: hold it still".to_string(),
        Decision::LikeView(k) => format!(
            "board still, but where view {} was: move it elsewhere, nearer or farther, or tilt it",
            k + 1
        ),
        Decision::Take(_) => "view taken".to_string(),
    };
    format!("{what} ({views} views)")
}

fn taken_line(n: usize, spot: &ViewSpot, name: &str) -> String {
    format!(
        "view {n} taken ({name}): at {:.2}, {:.2} of the image, size {:.2}, tilt {:.0} deg",
        spot.x,
        spot.y,
        spot.size,
        spot.tilt_deg()
    )
}

/// The calibration of the views saved so far, as the offline job makes it (two rounds of
/// corners, no held-out check): a summary of fx, fy, cx, cy with their standard deviations,
/// and the precision targets not met.
fn precision_check(dir: &Path, board: &Rig, model: DistortionModel) -> (String, Vec<String>) {
    let options = IntrinsicsOptions {
        model,
        folds: 0,
        ..IntrinsicsOptions::default()
    };
    let c = match calibrate_camera_from_images(dir, board, &options, &mut |_, _| {}) {
        Ok(r) => r.calibration,
        Err(e) => return ("no result".into(), vec![e.to_string()]),
    };
    let std = |k: usize| c.std[k].map_or("not determined".to_string(), |s| format!("{s:.2}"));
    let summary = format!(
        "{} views, fx {:.1} ± {} px, fy {:.1} ± {} px, cx {:.1} ± {} px, cy {:.1} ± {} px, rms {:.3} px",
        c.views.len(),
        c.parameters[0],
        std(0),
        c.parameters[1],
        std(1),
        c.parameters[2],
        std(2),
        c.parameters[3],
        std(3),
        c.rms_px
    );
    let mut unmet = precision_unmet(&c.parameters, &c.std);
    if !c.converged() {
        unmet.insert(0, "the adjustment did not converge".into());
    }
    (summary, unmet)
}
