//! Camera files: the OpenCV FileStorage YAML (`camera.yaml`, as OpenCV's calibration tools
//! write it) read from and written to disk. The format itself is the pure
//! `vision::camera` module's ([`CameraModel::from_yaml_str`], [`CameraModel::to_yaml_string`]);
//! this room owns the file access only: the checked read and the one atomic write.
//!
//! Must not touch: the camera model's maths, detection.

use std::path::Path;

use crate::vision::{CameraModel, VisionError};

/// Reads an OpenCV FileStorage YAML camera file; errors name the file.
pub fn read(path: &Path) -> Result<CameraModel, VisionError> {
    let text = super::read_file::read_text(path).map_err(|source| VisionError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    CameraModel::from_yaml_str(&text, path)
}

/// [`read`], and the std of fx and fy (px) the file gives (`std_deviations_intrinsics`, as
/// `cellwatch camera calibrate` and OpenCV's calibration write it), if any.
pub fn read_with_focal_std(path: &Path) -> Result<(CameraModel, Option<[f64; 2]>), VisionError> {
    let text = super::read_file::read_text(path).map_err(|source| VisionError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    Ok((
        CameraModel::from_yaml_str(&text, path)?,
        CameraModel::focal_std_from_yaml_str(&text, path)?,
    ))
}

/// Writes `camera` as OpenCV FileStorage YAML, whole or not at all.
pub fn write(path: &Path, camera: &CameraModel) -> Result<(), VisionError> {
    super::atomic_file::write_atomically(path, camera.to_yaml_string().as_bytes()).map_err(
        |source| VisionError::Io {
            path: path.to_path_buf(),
            source,
        },
    )
}
