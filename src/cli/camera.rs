//! `cellwatch camera calibrate --rigs FILE --board NAME --images DIR --out camera.yaml [--force]
//! [--json] [--report DIR] [--rational] [--no-held-out]`: a camera's intrinsics from images of
//! a planar board (`crate::app::camera_calibration`), written as OpenCV FileStorage YAML
//! (interfaces.md 3.12, 5.2). An existing `--out` is replaced only with `--force`; a result
//! that did not converge is printed but not written (status 1).

use std::path::PathBuf;

use clap::{Args, Subcommand};

use super::progress::Progress;
use super::{CliError, Outcome};
use crate::app::camera_calibration::calibrate_camera_from_images;
use crate::calibrate::intrinsics::{DistortionModel, IntrinsicsOptions};
use crate::report::camera::{
    camera_calibration_json, camera_calibration_text, camera_yaml, write_camera_report,
};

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
    #[arg(long)]
    pub rigs: PathBuf,
    /// The planar board the images show.
    #[arg(long)]
    pub board: String,
    /// Directory of the images (.png .jpg .jpeg .bmp .pgm .ppm .pnm), all of one camera at one
    /// resolution.
    #[arg(long)]
    pub images: PathBuf,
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
    let rigs = crate::store::rig_file::read(&args.rigs)?;
    let rig = rigs.iter().find(|r| r.name == args.board).ok_or_else(|| {
        let names: Vec<&str> = rigs.iter().map(|r| r.name.as_str()).collect();
        CliError::Usage(format!(
            "{}: no board named '{}' (boards: {})",
            args.rigs.display(),
            args.board,
            if names.is_empty() {
                "none".to_string()
            } else {
                names.join(", ")
            }
        ))
    })?;
    let mut options = IntrinsicsOptions::default();
    if args.rational {
        options.model = DistortionModel::Rational;
    }
    if args.no_held_out {
        options.folds = 0;
    }
    let bar = progress.bar("detecting", 0);
    let result = calibrate_camera_from_images(&args.images, rig, &options, &mut |done, total| {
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
        crate::report::to_json_pretty(&camera_calibration_json(&result, written))
    } else {
        let mut t = camera_calibration_text(&result, &args.images);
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
