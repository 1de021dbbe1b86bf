//! Capture: where camera frames come from. Owns the [`FrameSource`] trait, the camera source
//! specification of the configs (`[camera] source = "..."`, [`CameraSourceSpec`]) and the
//! sources that need no camera hardware:
//!
//! - [`images::ImageDirSource`], `images:<dir>`: the image files of a directory in name order,
//!   once (a recording, or a fixture in tests);
//! - [`sim::SimSource`], `sim:<scenario>`: renders the virtual cell at the robot's current
//!   joints, which it reads from a [`sim::SharedJoints`] handle the measurement loop keeps up
//!   to date, so a whole live measurement can run without a camera.
//!
//! The cameras on the box live here too: [`v4l2::V4l2Source`] (`v4l2:/dev/videoN`, any V4L2
//! capture node) and, behind the `libcamera` cargo feature, `libcamera:<index>`. [`open`] is
//! the one factory every job uses (`measure`, `run`, `record`), so each job takes every form.
//! `video:<file>` is recognised by the parser and refused with a clear message: no build
//! decodes video files.
//!
//! Must not touch: detection and rig poses (vision), sessions, the measurement protocol. A
//! source hands out a borrowed [`Frame`] and fills the same one on every call (its pixel buffer
//! and origin string are reused: `images:` decodes into it with
//! `store::image_file::load_grey_into`).

pub mod convert;
pub mod images;
#[cfg(feature = "libcamera")]
pub mod libcamera;
pub mod open;
pub mod render_thread;
pub mod scenario;
pub mod sim;
pub mod spec;
pub mod v4l2;

pub use open::{open, SourceSetup};
pub use spec::{CameraSourceSpec, SimScenario};

use crate::vision::{GreyImage, VisionError};

/// One camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// 0-based number of the frame from this source.
    pub index: u64,
    /// The pixels, 8-bit grey.
    pub image: GreyImage,
    /// Where the frame came from, for messages (the image file, `sim:default frame 12`).
    pub origin: String,
}

/// A camera, or something that stands in for one. Blocking: `next_frame` returns when a frame
/// is there. Fallible, because every real camera can fail.
pub trait FrameSource {
    /// The next frame, `Ok(None)` once a finite source (a directory of images, a video) has
    /// given its last frame. The frame is borrowed: it is valid until the next call, which
    /// refills the same one.
    fn next_frame(&mut self) -> Result<Option<&Frame>, CaptureError>;

    /// The source as the config names it (`images:/data/run1`, `sim:default`), for messages.
    fn describe(&self) -> String;

    /// What the source agreed to when it opened, for the log line at each open (a camera: its
    /// card, driver, pixel format, size and frame rate); by default [`Self::describe`].
    fn opened(&self) -> String {
        self.describe()
    }

    /// Whether the frames happen in real time, so whoever times them uses the monotonic
    /// clock: a camera; the measurement cell, which renders a live robot where it stands now;
    /// a scenario that follows a live robot or asks for it (`real_time = true`). False for a
    /// source with its own timing (a directory of images, a scenario on its frame count).
    fn on_wall_clock(&self) -> bool {
        false
    }
}

impl Frame {
    /// An empty frame (1 x 1 px) for a source to fill.
    pub fn empty() -> Self {
        Frame {
            index: 0,
            image: GreyImage::filled(1, 1, 0),
            origin: String::new(),
        }
    }

    /// Sets the origin text, reusing the string's buffer.
    pub fn set_origin(&mut self, origin: std::fmt::Arguments) {
        use std::fmt::Write;
        self.origin.clear();
        let _ = self.origin.write_fmt(origin);
    }
}

/// Every way a frame source can fail; each message names the source and what went wrong.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error("camera source '{spec}': {message}")]
    Spec { spec: String, message: String },
    #[error("{dir}: cannot list the image directory: {source}")]
    ListDir { dir: String, source: std::io::Error },
    #[error(
        "{dir}: no image files (expected .png, .jpg, .jpeg, .bmp, .pgm, .ppm, .pnm, .tif or .tiff)"
    )]
    NoImages { dir: String },
    /// One frame could not be read (a file of a recording): the source goes on with the next.
    #[error("camera source {source_name}: {error}")]
    Frame {
        source_name: String,
        error: VisionError,
    },
}

impl CaptureError {
    /// Whether the source can go on after this error (a bad frame of a recording) rather than
    /// being opened again (a camera that failed or stalled).
    pub fn source_continues(&self) -> bool {
        matches!(self, CaptureError::Frame { .. })
    }
}
