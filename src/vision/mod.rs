//! Vision: everything between pixels and rig poses. Owns the camera model and its OpenCV
//! FileStorage YAML files (`camera`), marker rigs and their TOML tables (`rig`), the marker
//! dictionaries' bit patterns (`dictionary`), 8-bit grey images (`image`; files are
//! `crate::store::image_file`), ArUco detection (`detect`), the
//! unbiased edge-line corner refinement (`corners`) on the blurred-step profile it shares
//! with the corners' Cramér–Rao bound (`step_edge`, `corner_bound`), rig poses by PnP
//! (`pose`), the frame
//! pipeline of one camera that every consumer goes through (`pipeline`: size check, detection,
//! poses, corner identities), the pure-Rust synthetic renderer (`render`), the printable SVG
//! of a planar rig (`svg`) and OpenCV's `calibrateCamera` (`calibrate_camera`: the start of
//! `camera calibrate`'s own adjustment, and its reference in the tests).
//!
//! This is the only module that imports `opencv` (which of its files do is the one list
//! `ONE_ROOM` in `tests/it/layers.rs`, checked against the tree); the camera model, rigs,
//! corner refinement and renderer are pure Rust, and the pipeline reaches OpenCV only through
//! `detect` and `pose`. Lengths are millimetres,
//! image coordinates pixels with OpenCV's pixel-centre convention (the centre of pixel (0, 0)
//! is at (0.0, 0.0)); transforms are `a_from_b` (`crate::geometry::Pose`).

pub mod calibrate_camera;
pub mod camera;
pub mod corner_bound;
pub mod corners;
pub mod detect;
pub mod dictionary;
pub mod image;
pub mod pipeline;
pub mod pose;
pub mod render;
pub mod rig;
pub mod step_edge;
pub mod svg;
pub mod tracking;
pub mod uncertainty;

use std::path::PathBuf;

pub use camera::{CameraModel, Distortion};
pub use detect::{CornerRefinement, DetectedMarker, Detections, Detector, MAX_MARKERS};
pub use dictionary::{DictionaryKind, MarkerPatterns};
pub use image::GreyImage;
pub use pipeline::{
    check_image_size, Correspondence, FrameObservation, FramePath, FramePipeline, ObservedMarker,
    TrackingOptions, DEFAULT_FULL_DETECTION_EVERY, MAX_CORRESPONDENCES,
};
pub use pose::{PoseEstimator, PoseOptions, RigPose, RigPoses, MAX_RIGS};
pub use render::{render, true_corners_px, RenderOptions, RigInScene};
pub use rig::{Rig, RigMarker};

/// Every failure of the vision module. Messages name the file, the field or line and what is
/// wrong, so a user can fix the input without reading code.
#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    #[error("{path}: cannot read: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    CameraFile { path: PathBuf, message: String },
    #[error("camera model: {0}")]
    Camera(String),
    #[error("{path}: {message}")]
    RigFile { path: PathBuf, message: String },
    #[error("rig '{rig}': {message}")]
    Rig { rig: String, message: String },
    #[error("unknown dictionary '{0}' (expected an OpenCV predefined name such as DICT_6X6_250)")]
    UnknownDictionary(String),
    #[error("{path}: {message}")]
    Image { path: PathBuf, message: String },
    #[error("image: {0}")]
    BadImage(String),
    #[error("the image is {width}x{height} px but the camera model is {camera_width}x{camera_height} px (image_width, image_height of its camera file): an image of another camera or resolution")]
    ImageSize {
        width: u32,
        height: u32,
        camera_width: u32,
        camera_height: u32,
    },
    #[error("OpenCV {context}: {message}")]
    OpenCv {
        context: &'static str,
        message: String,
    },
    #[error("{0}")]
    Usage(String),
}

impl VisionError {
    pub(crate) fn opencv(context: &'static str, e: opencv::Error) -> Self {
        VisionError::OpenCv {
            context,
            message: e.to_string(),
        }
    }
}
