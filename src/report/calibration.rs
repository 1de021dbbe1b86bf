//! The `calibrate --json` object as a payload type: `identify`'s object ([`SolutionJson`]),
//! then the calibration's own fields in a fixed order (interfaces.md): the camera agreement
//! (several cameras), the reprojection rms, the corners, the images used and rejected, each
//! camera's c_from_b, the pose advice when it could be formed, and the initial solution. Pure.

use serde::Serialize;

use super::json::PoseJson;
use super::solution::{solution_json, SolutionJson};
use crate::calibrate::advice::Advice;
use crate::calibrate::Calibration;

#[derive(Debug, Clone, Serialize)]
pub struct CalibrationJson {
    #[serde(flatten)]
    pub solution: SolutionJson,
    /// Spread of b_from_0 estimated from each camera alone, mm (several cameras only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camera_agreement_mm: Option<f64>,
    pub reprojection_rms_px: f64,
    pub corners: usize,
    /// The images used, relative to the session directory.
    pub images: Vec<String>,
    pub rejected: Vec<RejectedJson>,
    pub cameras: Vec<CameraJson>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub suggested_poses: Option<serde_json::Value>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pose_advice: Option<serde_json::Value>,
    pub initial: InitialJson,
}

#[derive(Debug, Clone, Serialize)]
pub struct RejectedJson {
    pub image: String,
    pub reason: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct CameraJson {
    pub name: String,
    pub camera_from_b: PoseJson,
    pub std_translation_mm: [f64; 3],
    pub std_rotation_deg: [f64; 3],
    pub images: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub base_from_this_camera_alone: Option<PoseJson>,
    /// With `--refine-intrinsics`: the refined focal lengths and their std (`fx_px`, `fy_px`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub refined_intrinsics: Option<RefinedIntrinsicsJson>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RefinedIntrinsicsJson {
    pub values: serde_json::Map<String, serde_json::Value>,
    pub std: serde_json::Map<String, serde_json::Value>,
    /// The prior's std (px) and where it came from: `camera file` (its
    /// `std_deviations_intrinsics`) or `default` (2 % of each).
    pub prior_std: serde_json::Map<String, serde_json::Value>,
    pub prior_from: &'static str,
}

/// The JSON keys of the refined intrinsics, in [`crate::calibrate::INTRINSIC_NAMES`] order.
const INTRINSIC_KEYS: [&str; 2] = ["fx_px", "fy_px"];

fn refined_intrinsics_json(cam: &crate::calibrate::CameraResult) -> Option<RefinedIntrinsicsJson> {
    use crate::solve::bundle::Projection as _;
    let (model, std) = cam.refined.as_ref()?;
    let values = crate::calibrate::camera_projection(*model).intrinsics();
    let keyed = |v: &[f64]| {
        INTRINSIC_KEYS
            .iter()
            .zip(v)
            .map(|(k, x)| (k.to_string(), serde_json::json!(x)))
            .collect()
    };
    let (prior, from_file) = cam.refined_prior.clone()?;
    Some(RefinedIntrinsicsJson {
        values: keyed(&values),
        std: keyed(std),
        prior_std: keyed(&prior),
        prior_from: if from_file { "camera file" } else { "default" },
    })
}

/// The rigid solution from the per-image rig poses the adjustment started from.
#[derive(Debug, Clone, Serialize)]
pub struct InitialJson {
    pub model: &'static str,
    /// b_from_0.
    pub base: PoseJson,
    /// 6_from_e.
    pub tool: PoseJson,
}

/// The calibrate JSON object of a calibration and, when it could be formed, its advice.
pub fn calibration_json(c: &Calibration, advice: Option<&Advice>) -> CalibrationJson {
    CalibrationJson {
        solution: solution_json(&c.solution),
        camera_agreement_mm: crate::calibrate::camera_agreement_mm(&c.cameras, &c.solution),
        reprojection_rms_px: c.bundle.rms_px,
        corners: c.bundle.corners,
        images: c.used.iter().map(|u| u.image.clone()).collect(),
        rejected: c
            .rejected
            .iter()
            .map(|r| RejectedJson {
                image: r.image.clone(),
                reason: r.reason.clone(),
            })
            .collect(),
        cameras: c
            .cameras
            .iter()
            .map(|cam| CameraJson {
                name: cam.name.clone(),
                camera_from_b: PoseJson::new(&cam.camera_from_world),
                std_translation_mm: cam.std_translation_mm,
                std_rotation_deg: cam.std_rotation_deg,
                images: cam.images,
                base_from_this_camera_alone: cam.base_alone.as_ref().map(PoseJson::new),
                refined_intrinsics: refined_intrinsics_json(cam),
            })
            .collect(),
        suggested_poses: advice.map(crate::calibrate::advice::suggested_poses_json),
        pose_advice: advice.map(crate::calibrate::advice::advice_json),
        initial: InitialJson {
            model: "rigid from per-image rig poses",
            base: PoseJson::new(&c.initial.world_from_base()),
            tool: PoseJson::new(&c.initial.flange_from_tool()),
        },
    }
}
