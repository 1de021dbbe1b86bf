//! `cellwatch camera calibrate --rigs FILE --board NAME --images DIR --out camera.yaml [--force]
//! [--json] [--report DIR] [--rational] [--no-held-out]`: a camera's intrinsics from images of
//! a planar board (`crate::app::camera_calibration`), written as OpenCV FileStorage YAML
//! (interfaces.md 3.12, 5.2). An existing `--out` is replaced only with `--force`; a result
//! that did not converge is printed but not written (status 1).

use std::path::PathBuf;

use clap::{Args, Subcommand};

use super::progress::Progress;
use super::{CliError, Outcome};
use crate::app::camera_calibration::{calibrate_camera_from_images, CameraCalibrationError};
use crate::app::camera_views::{take_views, LiveOptions, LiveViews, LiveViewsError};
use crate::app::service::StopSignal;
use crate::calibrate::intrinsics::view_picker::{DEFAULT_STILL_PX, TARGET_VIEWS};
use crate::calibrate::intrinsics::{self, DistortionModel, IntrinsicsOptions};
use crate::config::run::RunConfig;
use crate::report::camera::{
    camera_calibration_json, camera_calibration_text, camera_yaml, write_camera_report, LiveJson,
};
use crate::vision::Rig;

#[derive(Debug, Args)]
pub struct CameraArgs {
    #[command(subcommand)]
    pub command: CameraCommand,
}

#[derive(Debug, Subcommand)]
pub enum CameraCommand {
    /// Intrinsics (camera matrix and distortion) from images of a planar board.
    Calibrate(CalibrateCameraArgs),
}

#[derive(Debug, Args)]
pub struct CalibrateCameraArgs {
    /// TOML file with [[board]] tables (a rigs file or session.toml).
    #[arg(long, required_unless_present = "config", conflicts_with = "config")]
    pub rigs: Option<PathBuf>,
    /// The planar board the images show.
    #[arg(long)]
    pub board: String,
    /// Directory of the images (.png .jpg .jpeg .bmp .pgm .ppm .pnm), all of one camera at one
    /// resolution; with --live, the new or empty directory the views are saved into.
    #[arg(long)]
    pub images: PathBuf,
    /// Take the views live from the camera of this run config (its [camera] and rigs).
    #[arg(long, requires = "config")]
    pub live: bool,
    /// The run config of --live.
    #[arg(long, requires = "live")]
    pub config: Option<PathBuf>,
    /// --live: the largest mean corner shift between frames that counts as still, px.
    #[arg(long, default_value_t = DEFAULT_STILL_PX, requires = "live")]
    pub still_px: f64,
    /// --live: the views the coverage asks for.
    #[arg(long, default_value_t = TARGET_VIEWS, requires = "live")]
    pub target_views: usize,
    /// --live: end with this many views, targets met or not.
    #[arg(long, default_value_t = 40, requires = "live")]
    pub max_views: usize,
    /// --live: end after this many seconds, targets met or not.
    #[arg(long, requires = "live")]
    pub max_s: Option<f64>,
    /// The camera file to write (OpenCV FileStorage YAML).
    #[arg(long)]
    pub out: PathBuf,
    /// Replace an existing --out file.
    #[arg(long)]
    pub force: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// Write a small HTML report (coverage, per-view rms, parameters, findings) into this
    /// directory.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Estimate 8 distortion coefficients (k1 k2 p1 p2 k3 k4 k5 k6, OpenCV's rational model)
    /// instead of 5: for wide-angle lenses.
    #[arg(long)]
    pub rational: bool,
    /// Skip the held-out check (5 folds over the views); `held_out` is then null.
    #[arg(long)]
    pub no_held_out: bool,
}

pub fn run(args: &CameraArgs, progress: &Progress) -> Result<Outcome, CliError> {
    match &args.command {
        CameraCommand::Calibrate(a) => calibrate(a, progress),
    }
}

fn calibrate(args: &CalibrateCameraArgs, progress: &Progress) -> Result<Outcome, CliError> {
    // Refused before any work: the user's camera file is never replaced by accident.
    match std::fs::symlink_metadata(&args.out) {
        Ok(_) if !args.force => {
            return Err(CliError::Usage(format!(
                "--out {}: the file exists; choose another name or give --force to replace it",
                args.out.display()
            )))
        }
        Ok(m) if !m.is_file() => {
            return Err(CliError::Usage(format!(
                "--out {}: not a regular file ({}); it is never replaced",
                args.out.display(),
                crate::store::atomic_file::describe_file_type(m.file_type())
            )))
        }
        _ => {}
    }
    let mut options = IntrinsicsOptions::default();
    if args.rational {
        options.model = DistortionModel::Rational;
    }
    if args.no_held_out {
        options.folds = 0;
    }
    let (rig, live) = match (&args.config, &args.rigs) {
        (Some(config), _) => {
            let config = RunConfig::from_file(config)?;
            let origin = format!("{} (its rigs)", config.path().display());
            let rig = find_board(config.rig_list(), &args.board, &origin)?;
            let live = take_live_views(args, &config, &rig, options.model, progress)?;
            (rig, Some(live))
        }
        (None, Some(rigs)) => {
            let list = crate::store::rig_file::read(rigs)?;
            (
                find_board(&list, &args.board, &rigs.display().to_string())?,
                None,
            )
        }
        (None, None) => return Err(CliError::Usage("--rigs or --config is needed".into())),
    };
    let bar = progress.bar("detecting", 0);
    let result = calibrate_camera_from_images(&args.images, &rig, &options, &mut |done, total| {
        bar.set_length(total);
        bar.set(done)
    })?;
    bar.finish();

    let mut errors = Vec::new();
    let converged = result.calibration.converged();
    let written = if converged {
        match super::write_atomically(&args.out, camera_yaml(&result.calibration).as_bytes()) {
            Ok(()) => Some(args.out.as_path()),
            Err(e) => {
                errors.push(e);
                None
            }
        }
    } else {
        errors.push(CliError::NotConverged {
            job: "camera calibration",
            termination: format!(
                "{} ({} not written)",
                result.calibration.termination.describe(),
                args.out.display()
            ),
        });
        None
    };
    let report = match &args.report {
        Some(dir) => match write_camera_report(dir, &result, &args.images) {
            Ok(index) => Some(index),
            Err(e) => {
                errors.push(CliError::Report(e));
                None
            }
        },
        None => None,
    };
    let text = if args.json {
        let mut json = camera_calibration_json(&result, written);
        json.live = live.as_ref().map(|l| LiveJson {
            frames: l.frames,
            views: l.views,
            targets_met: l.targets_met,
            ended: l.ended.clone(),
        });
        crate::report::to_json_pretty(&json)
    } else {
        let mut t = String::new();
        if let Some(l) = &live {
            t.push_str(&live_line(l));
        }
        t.push_str(&camera_calibration_text(&result, &args.images));
        if let Some(out) = written {
            t.push_str(&format!("wrote {}\n", out.display()));
        }
        if let Some(index) = report {
            t.push_str(&format!("report: {}\n", index.display()));
        }
        t
    };
    Ok(Outcome {
        stdout: text,
        errors,
    })
}

/// The board named `name` of `rigs` (`origin`: where they were read, for the message).
fn find_board(rigs: &[Rig], name: &str, origin: &str) -> Result<Rig, CliError> {
    rigs.iter()
        .find(|r| r.name == name)
        .cloned()
        .ok_or_else(|| {
            let names: Vec<&str> = rigs.iter().map(|r| r.name.as_str()).collect();
            CliError::Usage(format!(
                "{origin}: no board named '{name}' (boards: {})",
                if names.is_empty() {
                    "none".to_string()
                } else {
                    names.join(", ")
                }
            ))
        })
}

/// `--live`: the views taken from the config's camera into `--images`; fewer than a
/// calibration needs is a failure (status 1) that says how the session ended.
fn take_live_views(
    args: &CalibrateCameraArgs,
    config: &RunConfig,
    board: &Rig,
    model: DistortionModel,
    progress: &Progress,
) -> Result<LiveViews, CliError> {
    if !board.is_planar() {
        return Err(CameraCalibrationError::NotPlanar {
            board: board.name.clone(),
        }
        .into());
    }
    if !(args.still_px > 0.0 && args.still_px.is_finite()) {
        return Err(CliError::Usage(format!(
            "--still-px {}: must be a number of px above 0",
            args.still_px
        )));
    }
    if args.max_s.is_some_and(|s| !(s > 0.0 && s.is_finite())) {
        return Err(CliError::Usage(
            "--max-s: must be a number of seconds above 0".into(),
        ));
    }
    if args.max_views < intrinsics::MIN_VIEWS {
        return Err(CliError::Usage(format!(
            "--max-views {}: a calibration needs at least {} views",
            args.max_views,
            intrinsics::MIN_VIEWS
        )));
    }
    let stop = StopSignal::install()
        .map_err(|e| CliError::Failed(format!("cannot install the signal handlers: {e}")))?;
    let options = LiveOptions {
        still_px: args.still_px,
        target_views: args.target_views,
        max_views: args.max_views,
        max_s: args.max_s,
        model,
    };
    let live = take_views(config, board, &args.images, &options, &stop, &mut |l| {
        progress.line(l)
    })
    .map_err(|e| match e {
        LiveViewsError::Vision(v) => CliError::Vision(v),
        LiveViewsError::Dir { .. } => CliError::Usage(e.to_string()),
        LiveViewsError::Camera(m) => CliError::Failed(m),
    })?;
    if live.views < intrinsics::MIN_VIEWS {
        return Err(CliError::Failed(format!(
            "the live session ended ({}) with {} views of board '{}' in {} frames; a calibration needs at least {} (the views taken are in {})",
            live.ended,
            live.views,
            board.name,
            live.frames,
            intrinsics::MIN_VIEWS,
            args.images.display()
        )));
    }
    Ok(live)
}

fn live_line(l: &LiveViews) -> String {
    format!(
        "live: {} views taken in {} frames; ended: {}; {}\n",
        l.views,
        l.frames,
        l.ended,
        if l.targets_met {
            "coverage and precision targets met"
        } else {
            "the targets were not all met (see the findings)"
        }
    )
}
