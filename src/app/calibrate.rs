//! The calibration of a recorded session (`cellwatch calibrate DIR`): reads each image of the
//! session, runs it through its camera's frame pipeline and hands the observation to the pure
//! [`Calibrator`]. An image that cannot be read, or that is not the size of its camera model,
//! is rejected with the reason; the calibration goes on with the others.
//!
//! Owns: the reading of the images (one reused buffer per thread) and one pipeline per camera
//! and thread. Must not
//! touch: what counts as a usable image and the solving (`crate::calibrate`), the output
//! (`crate::report`, `crate::cli`).

use crate::calibrate::{
    CalibrateError, CalibrateOptions, Calibration, CalibrationSetup, Calibrator, ImageInfo,
    SetupCamera,
};
use crate::store::image_file::load_grey_into;
use crate::store::session::{Session, SessionFrame};
use crate::vision::{FramePipeline, GreyImage, VisionError};

#[derive(Debug, thiserror::Error)]
pub enum CalibrateJobError {
    /// A camera's frame pipeline could not be built or failed on an image (OpenCV).
    #[error("camera '{camera}': {source}")]
    Vision {
        camera: String,
        #[source]
        source: VisionError,
    },
    #[error(transparent)]
    Calibrate(#[from] CalibrateError),
}

/// The calibration setup of a session: its robot, cameras and rigs.
pub fn setup_of(session: &Session) -> CalibrationSetup {
    CalibrationSetup {
        robot: session.robot.clone(),
        cameras: session
            .cameras
            .iter()
            .map(|c| SetupCamera {
                name: c.name.clone(),
                model: c.model,
                focal_std_px: c.focal_std_px,
            })
            .collect(),
        rigs: session.rigs.clone(),
        world_rig: session.world_rig,
        tool_rig: session.tool_rig,
    }
}

/// What became of one image of a session.
enum FrameOutcome {
    Observed(Box<crate::vision::FrameObservation>),
    /// Rejected, with the reason (unreadable, not the camera's size, no such camera).
    Rejected(String),
    /// The pipeline failed (OpenCV): the calibration stops there.
    Failed(VisionError),
}

/// At most this many threads read and detect a session's images.
const MAX_IMAGE_THREADS: usize = 4;

/// Calibrates a session read with `Session::read`. `progress(done, total)` is called per
/// image. The images are read and detected on up to [`MAX_IMAGE_THREADS`] threads, a
/// pipeline and an image buffer each (an image's work is independent of the others'), and
/// handed to the calibrator in the session's order, so the result does not depend on them.
pub fn calibrate_session(
    session: &Session,
    options: &CalibrateOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Calibration, CalibrateJobError> {
    let setup = setup_of(session);
    let total = session.frames.len();
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .clamp(1, MAX_IMAGE_THREADS)
        .min(total.max(1));
    let mut workers = Vec::with_capacity(threads);
    for _ in 0..threads {
        workers.push(pipelines_of(&setup)?);
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let (sender, receiver) = std::sync::mpsc::channel::<(usize, FrameOutcome)>();
    let mut outcomes: Vec<Option<FrameOutcome>> = (0..total).map(|_| None).collect();
    std::thread::scope(|scope| {
        for mut pipelines in workers {
            let (next, sender) = (&next, sender.clone());
            scope.spawn(move || {
                let mut image = GreyImage::filled(1, 1, 0);
                loop {
                    let n = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(frame) = session.frames.get(n) else {
                        break;
                    };
                    let outcome = observe_frame(session, frame, &mut pipelines, &mut image);
                    if sender.send((n, outcome)).is_err() {
                        break;
                    }
                }
            });
        }
        drop(sender);
        progress(0, total);
        for (done, (n, outcome)) in receiver.iter().enumerate() {
            outcomes[n] = Some(outcome);
            progress(done + 1, total);
        }
    });
    let mut calibrator = Calibrator::new(&setup, options);
    for (frame, outcome) in session.frames.iter().zip(outcomes) {
        let name = frame.image.display().to_string();
        match outcome {
            Some(FrameOutcome::Observed(observation)) => {
                let info = ImageInfo {
                    image: name,
                    pose: frame.pose,
                    camera: frame.camera,
                    q_rad: frame.q_rad.clone(),
                };
                calibrator.add(info, &observation);
            }
            Some(FrameOutcome::Rejected(reason)) => calibrator.reject(name, reason),
            Some(FrameOutcome::Failed(source)) => {
                return Err(CalibrateJobError::Vision {
                    camera: setup.cameras[frame.camera].name.clone(),
                    source,
                })
            }
            None => calibrator.reject(name, "not processed: a detection thread ended".into()),
        }
    }
    Ok(calibrator.finish()?)
}

/// One frame pipeline per camera of the setup.
fn pipelines_of(setup: &CalibrationSetup) -> Result<Vec<FramePipeline>, CalibrateJobError> {
    setup
        .cameras
        .iter()
        .map(|camera| {
            FramePipeline::new(camera.model, &setup.rigs).map_err(|source| {
                CalibrateJobError::Vision {
                    camera: camera.name.clone(),
                    source,
                }
            })
        })
        .collect()
}

/// Reads one image of the session into `image` and runs it through its camera's pipeline.
fn observe_frame(
    session: &Session,
    frame: &SessionFrame,
    pipelines: &mut [FramePipeline],
    image: &mut GreyImage,
) -> FrameOutcome {
    if let Err(e) = load_grey_into(&session.dir.join(&frame.image), image) {
        return FrameOutcome::Rejected(format!("unreadable: {e}"));
    }
    let Some(pipeline) = pipelines.get_mut(frame.camera) else {
        return FrameOutcome::Rejected(format!("camera index {} out of range", frame.camera));
    };
    match pipeline.process(image) {
        Ok(observation) => FrameOutcome::Observed(Box::new(observation.clone())),
        Err(e @ VisionError::ImageSize { .. }) => FrameOutcome::Rejected(e.to_string()),
        Err(source) => FrameOutcome::Failed(source),
    }
}

/// The solve of a field recalibration: calibrates the session recorded in `dir` and checks
/// the result against `gate`. `Ok`: the `calibrate --json` object (with `held_out`) of a result
/// that passed; `Err`: why not, every broken limit named (the parameter, its value, the limit).
pub fn calibrate_and_gate(
    dir: &std::path::Path,
    gate: &crate::calibrate::gate::Gate,
) -> Result<serde_json::Value, String> {
    let session = Session::read(dir).map_err(|e| format!("the recorded session: {e}"))?;
    let result = calibrate_session(&session, &CalibrateOptions::default(), &mut |_, _| {})
        .map_err(|e| format!("the calibration of the recorded session: {e}"))?;
    let verdict = gate.check(&result);
    if !verdict.pass {
        return Err(format!(
            "the new calibration did not pass the quality gate: {}",
            verdict.failures.join("; ")
        ));
    }
    let advice = crate::calibrate::advice::advise(
        &setup_of(&session),
        &result,
        &crate::calibrate::advice::AdviceOptions::default(),
    );
    serde_json::to_value(crate::report::json::WithHeldOut {
        payload: crate::report::calibration::calibration_json(&result, advice.as_ref()),
        held_out: crate::report::json::HeldOutJson::of(&result.held_out),
    })
    .map_err(|e| format!("the calibration as JSON: {e}"))
}
