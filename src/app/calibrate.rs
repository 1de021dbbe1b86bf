//! The calibration of a recorded session (`cellwatch calibrate DIR`): reads each image of the
//! session, runs it through its camera's frame pipeline and hands the observation to the pure
//! [`Calibrator`]. An image that cannot be read, or that is not the size of its camera model,
//! is rejected with the reason; the calibration goes on with the others.
//!
//! Owns: the reading of the images (one reused buffer) and one pipeline per camera. Must not
//! touch: what counts as a usable image and the solving (`crate::calibrate`), the output
//! (`crate::report`, `crate::cli`).

use crate::calibrate::{
    CalibrateError, CalibrateOptions, Calibration, CalibrationSetup, Calibrator, ImageInfo,
    SetupCamera,
};
use crate::store::image_file::load_grey_into;
use crate::store::session::Session;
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
            })
            .collect(),
        rigs: session.rigs.clone(),
        world_rig: session.world_rig,
        tool_rig: session.tool_rig,
    }
}

/// Calibrates a session read with `Session::read`. `progress(done, total)` is called per
/// image.
pub fn calibrate_session(
    session: &Session,
    options: &CalibrateOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Calibration, CalibrateJobError> {
    let setup = setup_of(session);
    let mut pipelines = Vec::with_capacity(setup.cameras.len());
    for camera in &setup.cameras {
        pipelines.push(
            FramePipeline::new(camera.model, &setup.rigs).map_err(|source| {
                CalibrateJobError::Vision {
                    camera: camera.name.clone(),
                    source,
                }
            })?,
        );
    }
    let mut calibrator = Calibrator::new(&setup, options);
    let mut image = GreyImage::filled(1, 1, 0);
    let total = session.frames.len();
    for (n, frame) in session.frames.iter().enumerate() {
        progress(n, total);
        let name = frame.image.display().to_string();
        if let Err(e) = load_grey_into(&session.dir.join(&frame.image), &mut image) {
            calibrator.reject(name, format!("unreadable: {e}"));
            continue;
        }
        let info = ImageInfo {
            image: name,
            pose: frame.pose,
            camera: frame.camera,
            q_rad: frame.q_rad.clone(),
        };
        let Some(pipeline) = pipelines.get_mut(frame.camera) else {
            let reason = format!("camera index {} out of range", frame.camera);
            calibrator.reject(info.image, reason);
            continue;
        };
        match pipeline.process(&image) {
            Ok(observation) => calibrator.add(info, observation),
            Err(e @ VisionError::ImageSize { .. }) => {
                calibrator.reject(info.image, e.to_string());
            }
            Err(source) => {
                return Err(CalibrateJobError::Vision {
                    camera: setup.cameras[frame.camera].name.clone(),
                    source,
                })
            }
        }
    }
    progress(total, total);
    Ok(calibrator.finish()?)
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
