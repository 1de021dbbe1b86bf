//! `cellwatch detect IMAGE... (--session DIR | --camera FILE --rigs FILE) [--json]`: the
//! markers of each image (id, corners in px, whether they were refined and whether their rig's
//! pose used them) and each rig's camera_from_rig, rms and markers used, as text or as the JSON
//! of interfaces.md (`crate::report::detect`), through the camera's frame pipeline. An
//! unreadable image, or one of another size than the camera model's, becomes an entry with
//! "error"; the others are still processed, and the exit status is then 2.

use std::path::{Path, PathBuf};

use clap::Args;

use super::{CliError, Outcome};
use crate::report::detect::{detected_text, DetectOutput, DetectedImage, FailedImage, ImageEntry};
use crate::store::image_file::load_grey_into;
use crate::vision::{CameraModel, FramePipeline, GreyImage, Rig, VisionError};

#[derive(Debug, Args)]
pub struct DetectArgs {
    /// Image files (PNG, JPEG, ...; 16-bit is scaled to 8-bit, colour converted to grey).
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// Session directory: reads DIR/session.toml ([camera] intrinsics and the [[board]] rigs).
    #[arg(long, conflicts_with_all = ["camera", "rigs"])]
    pub session: Option<PathBuf>,
    /// Camera intrinsics (OpenCV FileStorage YAML).
    #[arg(long, requires = "rigs")]
    pub camera: Option<PathBuf>,
    /// TOML file of [[board]] rig tables.
    #[arg(long, requires = "camera")]
    pub rigs: Option<PathBuf>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

fn vision(e: VisionError) -> CliError {
    CliError::Vision(e)
}

/// The camera and rigs of a session directory (session.toml and its camera file).
pub fn session_camera_and_rigs(dir: &Path) -> Result<(CameraModel, Vec<Rig>), CliError> {
    let session = crate::store::session::Session::read_setup(dir)?;
    match session.cameras.as_slice() {
        [one] => Ok((one.model, session.rigs)),
        _ => Err(CliError::Usage(format!(
            "{}: the session has several cameras; name one with --camera FILE --rigs FILE",
            dir.join(crate::store::session::SESSION_FILE).display()
        ))),
    }
}

pub fn run(args: &DetectArgs) -> Result<Outcome, CliError> {
    let (camera, rigs) = match (&args.session, &args.camera, &args.rigs) {
        (Some(dir), _, _) => session_camera_and_rigs(dir)?,
        (None, Some(c), Some(r)) => {
            let camera = crate::store::camera_file::read(c).map_err(vision)?;
            let rigs = crate::store::rig_file::read(r).map_err(vision)?;
            if rigs.is_empty() {
                return Err(CliError::Usage(format!(
                    "{}: no [[board]] rigs",
                    r.display()
                )));
            }
            (camera, rigs)
        }
        _ => {
            return Err(CliError::Usage(
                "give --session DIR, or --camera FILE and --rigs FILE".into(),
            ))
        }
    };
    let mut pipeline = FramePipeline::new(camera, &rigs).map_err(vision)?;
    let mut entries = Vec::new();
    let mut text = String::new();
    let mut failed = 0usize;
    let mut img = GreyImage::filled(1, 1, 0);
    for image in &args.images {
        let shown = image.display().to_string();
        let observation = load_grey_into(image, &mut img).and_then(|()| {
            pipeline.process(&img).map_err(|e| match e {
                e @ VisionError::ImageSize { .. } => VisionError::Image {
                    path: image.clone(),
                    message: e.to_string(),
                },
                other => other,
            })
        });
        match observation {
            Ok(observation) => {
                text.push_str(&detected_text(&shown, observation, &rigs));
                entries.push(ImageEntry::Detected(DetectedImage::new(
                    shown,
                    observation,
                    &rigs,
                )));
            }
            Err(e) => {
                failed += 1;
                text.push_str(&format!("{shown}: error: {e}\n"));
                entries.push(ImageEntry::Failed(FailedImage {
                    image: shown,
                    error: e.to_string(),
                }));
            }
        }
    }
    let out = if args.json {
        let output = DetectOutput { images: entries };
        format!("{}\n", serde_json::to_string(&output).expect("JSON"))
    } else {
        text
    };
    if failed > 0 {
        // The others were processed: they are printed, then the run fails with status 2.
        return Ok(Outcome::failed(
            out,
            CliError::UnreadableImages {
                failed,
                total: args.images.len(),
            },
        ));
    }
    Ok(Outcome::success(out))
}
