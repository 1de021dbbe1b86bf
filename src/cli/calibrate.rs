//! `cellwatch calibrate DIR`: base, tool and camera(s) from a session's images.

use std::path::PathBuf;

use clap::Args;
use serde_json::Value;

use super::identify::{held_out_line, with_line_after_residual};
use super::progress::Progress;
use super::{CliError, Outcome};
use crate::app::calibrate::{calibrate_session, setup_of, CalibrateJobError};
use crate::calibrate::advice::{advise, AdviceOptions};
use crate::calibrate::{CalibrateOptions, Calibration};
use crate::report::calibration::calibration_json;
use crate::report::json::{HeldOutJson, WithHeldOut};
use crate::store::session::Session;

#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// The session directory (session.toml, camera.yaml, poses.csv, images/).
    pub dir: PathBuf,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// Write a human report (HTML with plots) into this directory.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Skip the held-out check (k-fold over the poses: 5 more adjustments); `held_out` is then
    /// null.
    #[arg(long)]
    pub no_held_out: bool,
    /// Refine each camera's focal lengths in the adjustment, its camera file as the prior; the
    /// refined values are printed, the file is not changed.
    #[arg(long)]
    pub refine_intrinsics: bool,
}

/// The calibration as text or JSON. It is printed even when the report cannot be written
/// (then the run fails with that write error) or the adjustment did not converge.
pub fn run(args: &CalibrateArgs, progress: &Progress) -> Result<Outcome, CliError> {
    let session = Session::read(&args.dir)?;
    let bar = progress.bar("detecting", session.frames.len());
    let mut options = CalibrateOptions::default();
    if args.no_held_out {
        options.held_out.folds = 0;
    }
    options.refine_intrinsics = args.refine_intrinsics;
    let result = calibrate_session(&session, &options, &mut |done, _| bar.set(done)).map_err(
        |e| match e {
            CalibrateJobError::Calibrate(e) => CliError::Calibrate(e),
            other => CliError::Usage(other.to_string()),
        },
    )?;
    bar.finish();
    let advice = advise(&setup_of(&session), &result, &AdviceOptions::default());
    let mut errors = Vec::new();
    let report = match &args.report {
        Some(dir) => match crate::report::write_report(dir, &session, &result, advice.as_ref()) {
            Ok(index) => Some(index),
            Err(e) => {
                errors.push(CliError::Report(e));
                None
            }
        },
        None => None,
    };
    let text = if args.json {
        crate::report::to_json_pretty(&WithHeldOut {
            payload: calibration_json(&result, advice.as_ref()),
            held_out: HeldOutJson::of(&result.held_out),
        })
    } else {
        let mut t = with_line_after_residual(
            &crate::report::solution::solution_text(
                &result.solution,
                &format!("cellwatch calibrate: session {}", args.dir.display()),
            ),
            &held_out_line(&result.held_out),
        );
        t.push_str(&format!(
            "\nreprojection rms {:.3} px over {} corners (world rig {:.3} px, tool rig {:.3} px)\n",
            result.bundle.rms_px,
            result.bundle.corners,
            result.bundle.world_rms_px,
            result.bundle.tool_rms_px
        ));
        t.push_str(&format!(
            "images: {} used, {} rejected\n",
            result.used.len(),
            result.rejected.len()
        ));
        for r in &result.rejected {
            t.push_str(&format!("  rejected {}: {}\n", r.image, r.reason));
        }
        if let Some(a) = &advice {
            for w in &a.weak {
                t.push_str(&format!("weak: {w}\n"));
            }
            for (k, s) in a.suggestions.iter().enumerate() {
                let q: Vec<String> = s.q_rad.iter().map(|v| format!("{v:.4}")).collect();
                t.push_str(&format!("suggested pose {}: q_rad [{}] (from pose {}: {}), worst direction {:.3} -> {:.3}\n", k + 1, q.join(", "), s.near_pose, s.change, a.current.worst_direction, s.predicted.worst_direction));
            }
        }
        if let Some(index) = &report {
            t.push_str(&format!("report: {}\n", index.display()));
        }
        if let Some(line) = truth_comparison(&args.dir, &result) {
            t.push_str(&line);
        }
        for cam in &result.cameras {
            let p = cam.camera_from_world.translation.vector;
            t.push_str(&format!(
                "camera {}: c_from_b translation ({:.2}, {:.2}, {:.2}) mm from {} images\n",
                cam.name, p.x, p.y, p.z, cam.images
            ));
        }
        for (cam, file) in result.cameras.iter().zip(&setup_of(&session).cameras) {
            if let Some(line) = refined_intrinsics_text(cam, &file.model) {
                t.push_str(&line);
            }
        }
        t
    };
    if !result.solution.converged() {
        errors.push(CliError::NotConverged {
            job: "joint adjustment",
            termination: result.solution.termination.describe(),
        });
    }
    Ok(Outcome {
        stdout: text,
        errors,
    })
}

/// For a simulated session (it holds `truth.json`): how far the estimate is from the truth.
fn truth_comparison(dir: &std::path::Path, c: &Calibration) -> Option<String> {
    let text = std::fs::read_to_string(dir.join("truth.json")).ok()?;
    let truth: Value = serde_json::from_str(&text).ok()?;
    let base = crate::sim::virtual_cell::pose_from_json(&truth["base"])?;
    let tool = crate::sim::virtual_cell::pose_from_json(&truth["tool"])?;
    let (b, t) = (base.translation.vector, tool.translation.vector);
    let s = &c.solution;
    let base_deg = crate::geometry::rotation_angle_deg(
        &(s.base_rotation.transpose() * crate::geometry::rotation_matrix(&base)),
    );
    Some(format!(
        "truth (truth.json): base ({:.3}, {:.3}, {:.3}) mm, tool ({:.3}, {:.3}, {:.3}) mm; \
         the estimate is {:.3} mm and {:.4} deg off for the base, {:.3} mm for the tool\n",
        b.x,
        b.y,
        b.z,
        t.x,
        t.y,
        t.z,
        (s.base_translation_mm - b).norm(),
        base_deg,
        (s.tool_translation_mm - t).norm()
    ))
}

/// A camera's refined intrinsics against its camera file's, with their std.
fn refined_intrinsics_text(
    cam: &crate::calibrate::CameraResult,
    file: &crate::vision::CameraModel,
) -> Option<String> {
    use crate::solve::bundle::Projection as _;
    let (refined, std) = cam.refined.as_ref()?;
    let values =
        |c: &crate::vision::CameraModel| crate::calibrate::camera_projection(*c).intrinsics();
    let (before, after) = (values(file), values(refined));
    let mut line = format!(
        "camera {}: intrinsics refined (camera file -> refined +- std):",
        cam.name
    );
    for (i, name) in crate::calibrate::INTRINSIC_NAMES.iter().enumerate() {
        line.push_str(&format!(
            "{} {name} {:.3} -> {:.3} +- {:.3} px",
            if i == 0 { "" } else { "," },
            before[i],
            after[i],
            std[i],
        ));
    }
    if let Some((prior, from_file)) = &cam.refined_prior {
        let p: Vec<String> = prior.iter().map(|v| format!("{v:.3}")).collect();
        line.push_str(&format!(
            " (prior std {} px, {})",
            p.join(", "),
            if *from_file {
                "the camera file's"
            } else {
                "2 %: the camera file gives none"
            }
        ));
    }
    line.push('\n');
    Some(line)
}
