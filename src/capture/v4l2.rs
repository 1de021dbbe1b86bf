//! `v4l2:/dev/videoN`: a V4L2 camera (USB/UVC cameras, CSI bridges with a V4L2 driver) through
//! the `v4l` crate, with mmap streaming. Opening negotiates the pixel format (GREY, then YUYV,
//! then MJPEG, then UYVY, NV12, YU12: the first the device offers at the asked size), sets the
//! size, the frame rate and, when asked, a manual exposure; every frame is converted to grey
//! ([`super::convert`]) into the one image the source keeps, so nothing is allocated per frame
//! after the first.
//!
//! A device that fails, stalls (no frame within the timeout) or hands out a frame of the wrong
//! size is an error with its reason, and the source stays failed: the caller drops it and opens
//! a new one (the appliance reports a `fault` state and retries with backoff). No OpenCV here
//! (its videoio loads 243 libraries).
//!
//! Must not touch: detection, the camera model, the clock of the measurement (frame times are
//! the caller's).

use std::fmt::Write as _;
use std::io;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use v4l::buffer::{Flags as BufferFlags, Type as BufferType};
use v4l::control::{Control, Value as ControlValue};
use v4l::framesize::FrameSizeEnum;
use v4l::io::traits::{CaptureStream, Stream as _};
use v4l::prelude::{Device, MmapStream};
use v4l::video::capture::Parameters;
use v4l::video::Capture;
use v4l::{capability::Flags as CapFlags, Format, FourCC, Fraction};

use super::convert::{ConvertError, Converter, FrameLayout, PixelFormat};
use super::{CaptureError, Frame, FrameSource};
use crate::vision::GreyImage;

/// What a camera source is asked for; the same for `v4l2:` and `libcamera:`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraOptions {
    /// Image size, px: the size the camera model was calibrated at. A camera that does not
    /// offer it is an error (no silent rescaling).
    pub width_px: u32,
    pub height_px: u32,
    /// Frames a second asked of the device (it may choose the nearest it has).
    pub fps: f64,
    /// Manual exposure time, µs; `None` leaves the device's exposure as it is (normally auto).
    pub exposure_us: Option<u32>,
    /// A frame must arrive within this time, ms, or the source has stalled (the first frame
    /// after opening gets [`FIRST_FRAME_GRACE_MS`] more: cameras take a while to start).
    pub frame_timeout_ms: u32,
    /// The one pixel format to ask for (`[camera] pixel_format`); `None`: the first of
    /// [`PixelFormat::PREFERENCE`] offered at the size. Read by `v4l2:` only.
    pub pixel_format: Option<PixelFormat>,
}

/// Default of [`CameraOptions::frame_timeout_ms`].
pub const DEFAULT_FRAME_TIMEOUT_MS: u32 = 2000;
/// Extra time the first frame after opening may take, ms.
pub const FIRST_FRAME_GRACE_MS: u32 = 3000;
/// Buffers the driver cycles through (mmap): enough to ride out a slow frame.
const BUFFER_COUNT: u32 = 4;

impl CameraOptions {
    /// `width_px` x `height_px` at `fps`, exposure left to the device, the default timeout.
    pub fn new(width_px: u32, height_px: u32, fps: f64) -> Self {
        CameraOptions {
            width_px,
            height_px,
            fps,
            exposure_us: None,
            frame_timeout_ms: DEFAULT_FRAME_TIMEOUT_MS,
            pixel_format: None,
        }
    }

    /// Refuses options no camera can meet, naming the field.
    pub fn check(&self) -> Result<(), String> {
        if self.width_px == 0 || self.height_px == 0 {
            return Err(format!(
                "width_px and height_px must be positive, got {}x{}",
                self.width_px, self.height_px
            ));
        }
        if !(self.fps.is_finite() && self.fps > 0.0 && self.fps <= 1000.0) {
            return Err(format!(
                "fps must be above 0 and at most 1000, got {}",
                self.fps
            ));
        }
        if self.exposure_us == Some(0) {
            return Err("exposure_us must be positive (leave it out for auto exposure)".into());
        }
        if self.frame_timeout_ms == 0 {
            return Err("frame_timeout_ms must be positive".into());
        }
        Ok(())
    }
}

/// V4L2 control ids (linux/v4l2-controls.h, camera class).
const CID_EXPOSURE_AUTO: u32 = 0x009a_0901;
const CID_EXPOSURE_ABSOLUTE: u32 = 0x009a_0902;
/// `V4L2_EXPOSURE_MANUAL`, a value of the exposure-auto menu.
const EXPOSURE_MANUAL: i64 = 1;
/// The unit of `V4L2_CID_EXPOSURE_ABSOLUTE`, µs.
const EXPOSURE_UNIT_US: u32 = 100;
/// `ENODEV`: the device went away (unplugged, or its bus failed).
const ENODEV: i32 = 19;
/// `EBUSY`: another process streams from the device.
const EBUSY: i32 = 16;
/// `EPERM`: a device policy (cgroup) refuses the open, whatever the file's mode.
const EPERM: i32 = 1;

/// What the device agreed to.
#[derive(Debug, Clone, PartialEq)]
pub struct V4l2Negotiated {
    pub driver: String,
    pub card: String,
    pub format: PixelFormat,
    pub width_px: u32,
    pub height_px: u32,
    /// Bytes a row of the first plane takes (may exceed the row: padding).
    pub stride_bytes: u32,
    /// The frame rate the device reports after setting it; `None` when it cannot set one.
    pub fps: Option<f64>,
    pub exposure: ExposureSetting,
}

/// How the exposure ended up.
#[derive(Debug, Clone, PartialEq)]
pub enum ExposureSetting {
    /// Not asked: left as the device had it.
    Untouched,
    /// Manual, at this time, µs (the device's value read back).
    Manual { exposure_us: u32 },
    /// Asked, but the device has no manual exposure control: left on auto.
    NoManualControl,
}

/// Every way a V4L2 camera can fail; each message names the device and what to do.
#[derive(Debug, thiserror::Error)]
pub enum V4l2Error {
    #[error("v4l2:{device}: {message}")]
    Options { device: String, message: String },
    #[error(
        "v4l2:{device}: no such device (V4L2 devices here: {found}); check that the camera is \
         plugged in and that [camera] source names it (`v4l2-ctl --list-devices` lists them)"
    )]
    Missing { device: String, found: String },
    #[error("v4l2:{device}: cannot open: {source}{hint}")]
    Open {
        device: String,
        source: io::Error,
        hint: &'static str,
    },
    #[error("v4l2:{device}: not a V4L2 device ({reason}); name a /dev/videoN camera node")]
    NotV4l2 { device: String, reason: String },
    #[error(
        "v4l2:{device}: {card} ({driver}) is not a video capture device ({what}); a USB camera \
         has a second node for metadata: try the other /dev/videoN of the same camera \
         (`v4l2-ctl --list-devices`)"
    )]
    NotCapture {
        device: String,
        driver: String,
        card: String,
        what: String,
    },
    #[error(
        "v4l2:{device}: {card} ({driver}) offers none of the formats cellwatch converts \
         (GREY, YUYV, MJPEG, UYVY, NV12, YU12); it offers: {offered}"
    )]
    NoFormat {
        device: String,
        driver: String,
        card: String,
        offered: String,
    },
    #[error(
        "v4l2:{device}: {card} does not offer [camera] pixel_format {format}; it offers: \
         {offered} (leave pixel_format out to take the first cellwatch reads)"
    )]
    FormatNotOffered {
        device: String,
        card: String,
        format: PixelFormat,
        offered: String,
    },
    #[error(
        "v4l2:{device}: {card} offers no {width_px}x{height_px} px in {formats}; its sizes: \
         {offered}; calibrate the camera at one of them (the capture size is the image size of \
         [camera] intrinsics)"
    )]
    SizeNotOffered {
        device: String,
        card: String,
        width_px: u32,
        height_px: u32,
        formats: String,
        offered: String,
    },
    #[error(
        "v4l2:{device}: cannot set the format {format} {width_px}x{height_px} px: {source}{hint}"
    )]
    SetFormat {
        device: String,
        format: PixelFormat,
        width_px: u32,
        height_px: u32,
        source: io::Error,
        hint: &'static str,
    },
    #[error(
        "v4l2:{device}: asked for {asked}, the device set {got}; the camera cannot deliver that \
         format: calibrate the camera at a size it gives (the capture size is the image size of \
         [camera] intrinsics)"
    )]
    FormatRefused {
        device: String,
        asked: String,
        got: String,
    },
    #[error("v4l2:{device}: exposure: {message}")]
    Exposure { device: String, message: String },
    #[error("v4l2:{device}: cannot set up the capture buffers: {source}{hint}")]
    Buffers {
        device: String,
        source: io::Error,
        hint: &'static str,
    },
    #[error("v4l2:{device}: the camera failed after {frames} frames: {source}{hint}")]
    Stream {
        device: String,
        frames: u64,
        source: io::Error,
        hint: &'static str,
    },
    #[error(
        "v4l2:{device}: stalled: no frame within {timeout_ms} ms after {frames} frames \
         ({corrupt} frames marked corrupt by the driver in that time); check the cable and the \
         camera's power"
    )]
    Stalled {
        device: String,
        timeout_ms: u64,
        frames: u64,
        corrupt: u32,
    },
    #[error("v4l2:{device}: frame {frame}: {error}")]
    BadFrame {
        device: String,
        frame: u64,
        error: ConvertError,
    },
    #[error("v4l2:{device}: the source failed earlier ({reason}); open it again")]
    Failed { device: String, reason: String },
}

/// The frame source errors go through [`CaptureError`] whose variants are owned by the
/// capture module; until it has a variant for device errors, the message travels whole.
impl From<V4l2Error> for CaptureError {
    fn from(e: V4l2Error) -> Self {
        let (spec, message) = split_source(&e.to_string());
        CaptureError::Spec { spec, message }
    }
}

/// `"v4l2:/dev/video0: message"` -> (`"v4l2:/dev/video0"`, `"message"`), so the wrapped
/// message names the source once.
pub(crate) fn split_source(text: &str) -> (String, String) {
    match text.split_once(": ") {
        Some((spec, message)) => (spec.to_string(), message.to_string()),
        None => (String::new(), text.to_string()),
    }
}

/// What to do about an io error of the device, by its kind.
pub(super) fn hint(e: &io::Error) -> &'static str {
    match (e.kind(), e.raw_os_error()) {
        // EPERM on open is not the file's mode but a device policy (a systemd unit's
        // DevicePolicy=/DeviceAllow=, a container's device cgroup): the group would not help.
        (_, Some(EPERM)) => {
            "; this process may not open the device: a systemd unit needs DeviceAllow=char-video4linux rw \
             (cellwatch.service has it), a container the device passed through"
        }
        (io::ErrorKind::PermissionDenied, _) => {
            "; the user running cellwatch needs to be in the `video` group (or a udev rule)"
        }
        (_, Some(EBUSY)) => "; another program is using the camera: stop it",
        (_, Some(ENODEV)) => "; the camera was unplugged or its USB link failed",
        _ => "",
    }
}

/// The `/dev/video*` nodes, sorted, for messages.
fn video_nodes() -> String {
    let mut nodes: Vec<String> = std::fs::read_dir("/dev")
        .map(|entries| {
            entries
                .filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().to_string())
                .filter(|n| n.starts_with("video"))
                .map(|n| format!("/dev/{n}"))
                .collect()
        })
        .unwrap_or_default();
    nodes.sort();
    if nodes.is_empty() {
        "none".into()
    } else {
        nodes.join(", ")
    }
}

/// The preferred format of the ones offered, among those offered at the asked size when the
/// device lists its sizes (`has_size` says whether a format has the size; `None`: unknown).
pub fn choose_format(
    offered: &[[u8; 4]],
    mut has_size: impl FnMut(PixelFormat) -> Option<bool>,
) -> Result<PixelFormat, Vec<PixelFormat>> {
    let usable: Vec<PixelFormat> = PixelFormat::PREFERENCE
        .into_iter()
        .filter(|f| offered.contains(&f.fourcc()))
        .collect();
    for &f in &usable {
        if has_size(f) != Some(false) {
            return Ok(f);
        }
    }
    Err(usable)
}

/// Whether a V4L2 frame-size list holds `w` x `h`.
fn sizes_hold(sizes: &[FrameSizeEnum], w: u32, h: u32) -> bool {
    sizes.iter().any(|s| match s {
        FrameSizeEnum::Discrete(d) => d.width == w && d.height == h,
        FrameSizeEnum::Stepwise(s) => {
            let on = |v: u32, min: u32, max: u32, step: u32| {
                v >= min && v <= max && (v - min).is_multiple_of(step.max(1))
            };
            on(w, s.min_width, s.max_width, s.step_width)
                && on(h, s.min_height, s.max_height, s.step_height)
        }
    })
}

fn sizes_text(sizes: &[FrameSizeEnum]) -> String {
    let parts: Vec<String> = sizes
        .iter()
        .map(|s| match s {
            FrameSizeEnum::Discrete(d) => format!("{}x{}", d.width, d.height),
            FrameSizeEnum::Stepwise(s) => format!(
                "{}..{}x{}..{} (steps {}x{})",
                s.min_width, s.max_width, s.min_height, s.max_height, s.step_width, s.step_height
            ),
        })
        .collect();
    if parts.is_empty() {
        "none listed".into()
    } else {
        parts.join(", ")
    }
}

/// A pixel format's four-character code as V4L2's tools print it: padding spaces dropped
/// ("Y16 " is Y16) and the big-endian flag (bit 31, on the last byte) as "-BE", so the
/// little- and big-endian formats of one depth read apart; any other unprintable byte is '?'.
fn fourcc_text(code: [u8; 4]) -> String {
    const BIG_ENDIAN_FLAG: u8 = 0x80;
    let big_endian = code[3] & BIG_ENDIAN_FLAG != 0;
    let mut chars = code;
    chars[3] &= !BIG_ENDIAN_FLAG;
    let text: String = chars
        .iter()
        .map(|&b| {
            if b.is_ascii_graphic() || b == b' ' {
                b as char
            } else {
                '?'
            }
        })
        .collect();
    let text = text.trim_end();
    if big_endian {
        format!("{text}-BE")
    } else {
        text.to_string()
    }
}

/// Checks one dequeued buffer and converts it: `bytes` is the whole mmap buffer, `bytesused`
/// what the driver filled. A frame the driver flagged as corrupt is `Ok(false)` (skipped).
pub fn convert_buffer(
    converter: &mut Converter,
    layout: &FrameLayout,
    bytes: &[u8],
    bytesused: u32,
    flags_error: bool,
    out: &mut GreyImage,
) -> Result<bool, ConvertError> {
    if flags_error {
        return Ok(false);
    }
    let used = (bytesused as usize).min(bytes.len());
    converter.convert(layout, &bytes[..used], out)?;
    Ok(true)
}

/// A V4L2 camera streaming through mmap buffers.
pub struct V4l2Source {
    /// `None` only while dropping.
    stream: Option<MmapStream<'static>>,
    path: PathBuf,
    negotiated: V4l2Negotiated,
    layout: FrameLayout,
    converter: Converter,
    frame: Frame,
    frames: u64,
    options: CameraOptions,
    /// Set by the first stream failure; later calls return it.
    failed: Option<String>,
}

impl std::fmt::Debug for V4l2Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("V4l2Source")
            .field("path", &self.path)
            .field("negotiated", &self.negotiated)
            .field("frames", &self.frames)
            .finish()
    }
}

impl V4l2Source {
    /// Opens `device` (`/dev/video0`), negotiates format, size, frame rate and exposure, and
    /// maps the buffers. Streaming starts with the first [`FrameSource::next_frame`].
    pub fn open(device: &Path, options: &CameraOptions) -> Result<Self, V4l2Error> {
        let name = device.display().to_string();
        options.check().map_err(|message| V4l2Error::Options {
            device: name.clone(),
            message,
        })?;
        let meta = match std::fs::metadata(device) {
            Ok(m) => m,
            Err(e) if e.kind() == io::ErrorKind::NotFound => {
                return Err(V4l2Error::Missing {
                    device: name,
                    found: video_nodes(),
                })
            }
            Err(source) => {
                let hint = hint(&source);
                return Err(V4l2Error::Open {
                    device: name,
                    source,
                    hint,
                });
            }
        };
        {
            use std::os::unix::fs::FileTypeExt;
            if !meta.file_type().is_char_device() {
                return Err(V4l2Error::NotV4l2 {
                    device: name,
                    reason: "not a character device file".into(),
                });
            }
        }
        let dev = Device::with_path(device).map_err(|source| {
            let hint = hint(&source);
            V4l2Error::Open {
                device: name.clone(),
                source,
                hint,
            }
        })?;
        let caps = dev.query_caps().map_err(|e| V4l2Error::NotV4l2 {
            device: name.clone(),
            reason: format!("VIDIOC_QUERYCAP: {e}"),
        })?;
        let not_capture = |what: &str| V4l2Error::NotCapture {
            device: name.clone(),
            driver: caps.driver.clone(),
            card: caps.card.clone(),
            what: what.to_string(),
        };
        if !caps.capabilities.contains(CapFlags::VIDEO_CAPTURE) {
            if caps.capabilities.contains(CapFlags::VIDEO_CAPTURE_MPLANE) {
                return Err(not_capture(
                    "it captures multi-planar only, which this source does not read; \
                     a Raspberry Pi camera is read with libcamera:<index>",
                ));
            }
            return Err(not_capture(&format!(
                "capabilities {:?}",
                caps.capabilities
            )));
        }
        if !caps.capabilities.contains(CapFlags::STREAMING) {
            return Err(not_capture("it cannot stream (no mmap buffers)"));
        }

        let (w, h) = (options.width_px, options.height_px);
        let offered: Vec<[u8; 4]> = dev
            .enum_formats()
            .map_err(|e| V4l2Error::NotV4l2 {
                device: name.clone(),
                reason: format!("VIDIOC_ENUM_FMT: {e}"),
            })?
            .into_iter()
            .map(|d| d.fourcc.repr)
            .collect();
        if let Some(asked) = options.pixel_format {
            if !offered.contains(&asked.fourcc()) {
                return Err(V4l2Error::FormatNotOffered {
                    device: name,
                    card: caps.card,
                    format: asked,
                    offered: offered
                        .iter()
                        .map(|c| fourcc_text(*c))
                        .collect::<Vec<_>>()
                        .join(", "),
                });
            }
        }
        // With [camera] pixel_format, that format alone is a candidate.
        let candidates: Vec<[u8; 4]> = match options.pixel_format {
            Some(asked) => vec![asked.fourcc()],
            None => offered.clone(),
        };
        let mut sizes_seen: Vec<(PixelFormat, Vec<FrameSizeEnum>)> = Vec::new();
        let chosen = choose_format(&candidates, |f| {
            // Drivers that cannot list sizes (an error, or an empty list) are asked directly.
            let sizes: Vec<FrameSizeEnum> = dev
                .enum_framesizes(FourCC::new(&f.fourcc()))
                .map(|l| l.into_iter().map(|s| s.size).collect())
                .unwrap_or_default();
            if sizes.is_empty() {
                return None;
            }
            let held = sizes_hold(&sizes, w, h);
            sizes_seen.push((f, sizes));
            Some(held)
        });
        let format = match chosen {
            Ok(f) => f,
            Err(usable) if usable.is_empty() => {
                return Err(V4l2Error::NoFormat {
                    device: name,
                    driver: caps.driver,
                    card: caps.card,
                    offered: offered
                        .iter()
                        .map(|c| fourcc_text(*c))
                        .collect::<Vec<_>>()
                        .join(", "),
                })
            }
            Err(usable) => {
                return Err(V4l2Error::SizeNotOffered {
                    device: name,
                    card: caps.card,
                    width_px: w,
                    height_px: h,
                    formats: usable
                        .iter()
                        .map(|f| f.name())
                        .collect::<Vec<_>>()
                        .join(", "),
                    offered: sizes_seen
                        .iter()
                        .map(|(f, s)| format!("{f}: {}", sizes_text(s)))
                        .collect::<Vec<_>>()
                        .join("; "),
                })
            }
        };

        let set = dev
            .set_format(&Format::new(w, h, FourCC::new(&format.fourcc())))
            .map_err(|source| {
                let hint = hint(&source);
                V4l2Error::SetFormat {
                    device: name.clone(),
                    format,
                    width_px: w,
                    height_px: h,
                    source,
                    hint,
                }
            })?;
        if set.fourcc.repr != format.fourcc() || set.width != w || set.height != h {
            return Err(V4l2Error::FormatRefused {
                device: name,
                asked: format!("{format} {w}x{h} px"),
                got: format!(
                    "{} {}x{} px",
                    fourcc_text(set.fourcc.repr),
                    set.width,
                    set.height
                ),
            });
        }
        let layout = FrameLayout {
            format,
            width_px: w,
            height_px: h,
            stride_bytes: if format == PixelFormat::Mjpeg {
                0
            } else {
                set.stride
            },
        };
        layout.check().map_err(|error| V4l2Error::BadFrame {
            device: name.clone(),
            frame: 0,
            error,
        })?;

        // The frame rate: drivers without VIDIOC_S_PARM run at their own rate.
        // The frame interval as a fraction of seconds: 1000 / (1000 fps).
        let interval = Fraction::new(1000, (options.fps * 1000.0).round().max(1.0) as u32);
        let fps = dev
            .set_params(&Parameters::new(interval))
            .ok()
            .map(|p| p.interval)
            .filter(|i| i.numerator > 0)
            .map(|i| i.denominator as f64 / i.numerator as f64);

        let exposure = match options.exposure_us {
            None => ExposureSetting::Untouched,
            Some(us) => set_manual_exposure(&dev, &name, us)?,
        };

        let mut stream = MmapStream::with_buffers(&dev, BufferType::VideoCapture, BUFFER_COUNT)
            .map_err(|source| {
                let hint = hint(&source);
                V4l2Error::Buffers {
                    device: name.clone(),
                    source,
                    hint,
                }
            })?;
        stream.set_timeout(Duration::from_millis(
            (options.frame_timeout_ms + FIRST_FRAME_GRACE_MS) as u64,
        ));

        let negotiated = V4l2Negotiated {
            driver: caps.driver,
            card: caps.card,
            format,
            width_px: w,
            height_px: h,
            stride_bytes: layout.stride_bytes,
            fps,
            exposure,
        };
        Ok(V4l2Source {
            stream: Some(stream),
            path: device.to_path_buf(),
            negotiated,
            layout,
            converter: Converter::new(),
            frame: Frame {
                index: 0,
                image: GreyImage::filled(w, h, 0),
                origin: String::with_capacity(64),
            },
            frames: 0,
            options: *options,
            failed: None,
        })
    }

    /// What the device agreed to.
    pub fn negotiated(&self) -> &V4l2Negotiated {
        &self.negotiated
    }

    fn capture(&mut self) -> Result<(), V4l2Error> {
        let device = || self.path.display().to_string();
        if let Some(reason) = &self.failed {
            return Err(V4l2Error::Failed {
                device: device(),
                reason: reason.clone(),
            });
        }
        let timeout_ms = self.options.frame_timeout_ms as u64
            + if self.frames == 0 {
                FIRST_FRAME_GRACE_MS as u64
            } else {
                0
            };
        let deadline = Instant::now() + Duration::from_millis(timeout_ms);
        let mut corrupt = 0u32;
        let stream = self.stream.as_mut().expect("stream present until drop");
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                // Only corrupt frames came: the stream itself is fine.
                return Err(V4l2Error::Stalled {
                    device: device(),
                    timeout_ms,
                    frames: self.frames,
                    corrupt,
                });
            }
            stream.set_timeout(left.max(Duration::from_millis(1)));
            let (bytes, meta) = match CaptureStream::next(stream) {
                Ok(got) => got,
                Err(e) if e.kind() == io::ErrorKind::TimedOut => {
                    // The stream cannot go on after a timed-out dequeue (its bookkeeping
                    // would queue a buffer twice): the source stays failed.
                    let e = V4l2Error::Stalled {
                        device: device(),
                        timeout_ms,
                        frames: self.frames,
                        corrupt,
                    };
                    self.failed = Some(e.to_string());
                    return Err(e);
                }
                Err(source) => {
                    let hint = hint(&source);
                    let e = V4l2Error::Stream {
                        device: device(),
                        frames: self.frames,
                        source,
                        hint,
                    };
                    self.failed = Some(e.to_string());
                    return Err(e);
                }
            };
            let converted = convert_buffer(
                &mut self.converter,
                &self.layout,
                bytes,
                meta.bytesused,
                meta.flags.contains(BufferFlags::ERROR),
                &mut self.frame.image,
            )
            .map_err(|error| V4l2Error::BadFrame {
                device: device(),
                frame: self.frames,
                error,
            })?;
            if !converted {
                corrupt += 1;
                continue;
            }
            self.frame.index = self.frames;
            self.frame.origin.clear();
            let _ = write!(
                self.frame.origin,
                "v4l2:{} frame {} (driver sequence {})",
                self.path.display(),
                self.frames,
                meta.sequence
            );
            self.frames += 1;
            return Ok(());
        }
    }
}

/// Sets manual exposure where the device has the controls; reads the value back.
fn set_manual_exposure(dev: &Device, name: &str, us: u32) -> Result<ExposureSetting, V4l2Error> {
    let err = |message: String| V4l2Error::Exposure {
        device: name.to_string(),
        message,
    };
    // A device without these controls (or where reading them fails) keeps its auto exposure.
    if dev.control(CID_EXPOSURE_AUTO).is_err() || dev.control(CID_EXPOSURE_ABSOLUTE).is_err() {
        return Ok(ExposureSetting::NoManualControl);
    }
    dev.set_control(Control {
        id: CID_EXPOSURE_AUTO,
        value: ControlValue::Integer(EXPOSURE_MANUAL),
    })
    .map_err(|e| {
        err(format!(
            "cannot switch to manual exposure: {e}; leave [camera] exposure_us out to keep auto \
             exposure"
        ))
    })?;
    let units = us.div_ceil(EXPOSURE_UNIT_US).max(1) as i64;
    dev.set_control(Control {
        id: CID_EXPOSURE_ABSOLUTE,
        value: ControlValue::Integer(units),
    })
    .map_err(|e| err(format!("cannot set {us} µs: {e}")))?;
    // Drivers clamp to their range and step: read back what it took.
    let got = match dev.control(CID_EXPOSURE_ABSOLUTE).map(|c| c.value) {
        Ok(ControlValue::Integer(v)) => v,
        Ok(other) => return Err(err(format!("the exposure control reads back as {other:?}"))),
        Err(e) => return Err(err(format!("cannot read the exposure back: {e}"))),
    };
    let got_us = (got.max(0) as u64 * EXPOSURE_UNIT_US as u64) as u32;
    let tolerance_us = EXPOSURE_UNIT_US.max(us / 20);
    if got_us.abs_diff(us) > tolerance_us {
        return Err(err(format!(
            "asked for {us} µs, the device set {got_us} µs (the nearest it offers); set \
             [camera] exposure_us within its range, or leave it out for auto exposure"
        )));
    }
    Ok(ExposureSetting::Manual {
        exposure_us: got_us,
    })
}

impl FrameSource for V4l2Source {
    fn on_wall_clock(&self) -> bool {
        true
    }

    fn next_frame(&mut self) -> Result<Option<&Frame>, CaptureError> {
        self.capture()?;
        Ok(Some(&self.frame))
    }

    fn describe(&self) -> String {
        format!("v4l2:{}", self.path.display())
    }

    fn opened(&self) -> String {
        let n = &self.negotiated;
        let fps = n
            .fps
            .map_or("the device's rate".to_string(), |f| format!("{f:.1} fps"));
        format!(
            "v4l2:{}: {} ({}), {} {}x{} px at {fps}",
            self.path.display(),
            n.card,
            n.driver,
            n.format,
            n.width_px,
            n.height_px
        )
    }
}

impl Drop for V4l2Source {
    fn drop(&mut self) {
        // The v4l stream panics in its own drop when VIDIOC_STREAMOFF fails for any reason
        // but a vanished device; stop it here first, and on such a failure leak its buffers
        // and descriptor instead of panicking in the middle of a retry.
        if let Some(mut stream) = self.stream.take() {
            match stream.stop() {
                Ok(()) => drop(stream),
                Err(e) if e.raw_os_error() == Some(ENODEV) => drop(stream),
                Err(_) => std::mem::forget(stream),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use v4l::framesize::{Discrete, Stepwise};

    /// Found on a real kernel (tests/vm, stage service): without DeviceAllow= the open fails
    /// with EPERM, which the group hint did not explain.
    #[test]
    fn a_refused_open_says_whether_the_group_or_the_device_policy_is_missing() {
        let eperm = hint(&io::Error::from_raw_os_error(EPERM));
        assert!(eperm.contains("DeviceAllow=char-video4linux"), "{eperm}");
        let eacces = hint(&io::Error::from_raw_os_error(13));
        assert!(eacces.contains("`video` group"), "{eacces}");
        assert!(hint(&io::Error::from_raw_os_error(ENODEV)).contains("unplugged"));
    }

    #[test]
    fn fourccs_print_as_v4l2_tools_print_them() {
        assert_eq!(fourcc_text(*b"GREY"), "GREY");
        // Padding dropped; the big-endian flag (bit 31) read apart from the little-endian one,
        // where both printed "Y16?" before.
        assert_eq!(fourcc_text(*b"Y16 "), "Y16");
        assert_eq!(fourcc_text([b'Y', b'1', b'6', b' ' | 0x80]), "Y16-BE");
        assert_eq!(fourcc_text([b'X', b'R', b'1', b'5' | 0x80]), "XR15-BE");
        assert_eq!(fourcc_text([b'A', 0x01, b'B', b'C']), "A?BC");
    }

    #[test]
    fn formats_are_chosen_by_preference_and_size() {
        let offered = [*b"MJPG", *b"YUYV"];
        assert_eq!(choose_format(&offered, |_| None), Ok(PixelFormat::Yuyv));
        // YUYV lacks the size: MJPEG has it.
        let by_size = |f: PixelFormat| Some(f == PixelFormat::Mjpeg);
        assert_eq!(choose_format(&offered, by_size), Ok(PixelFormat::Mjpeg));
        assert_eq!(
            choose_format(&offered, |_| Some(false)),
            Err(vec![PixelFormat::Yuyv, PixelFormat::Mjpeg])
        );
        assert_eq!(choose_format(&[*b"RGB3"], |_| None), Err(vec![]));
        assert_eq!(
            choose_format(&[*b"YUYV", *b"GREY"], |_| None),
            Ok(PixelFormat::Grey)
        );
    }

    #[test]
    fn frame_sizes_discrete_and_stepwise() {
        let sizes = [
            FrameSizeEnum::Discrete(Discrete {
                width: 640,
                height: 480,
            }),
            FrameSizeEnum::Stepwise(Stepwise {
                min_width: 16,
                max_width: 1920,
                step_width: 16,
                min_height: 16,
                max_height: 1080,
                step_height: 0,
            }),
        ];
        assert!(sizes_hold(&sizes, 640, 480));
        assert!(sizes_hold(&sizes, 1280, 720));
        assert!(!sizes_hold(&sizes, 1281, 720));
        assert!(!sizes_hold(&sizes, 3840, 2160));
        assert_eq!(
            sizes_text(&sizes),
            "640x480, 16..1920x16..1080 (steps 16x0)"
        );
    }

    #[test]
    fn short_and_flagged_buffers() {
        let layout = FrameLayout::packed(PixelFormat::Yuyv, 4, 2);
        let mut conv = Converter::new();
        let mut out = GreyImage::filled(1, 1, 0);
        let buffer = [7u8; 64];
        // The driver filled 10 of the 16 bytes needed.
        let e = convert_buffer(&mut conv, &layout, &buffer, 10, false, &mut out).unwrap_err();
        assert!(
            e.to_string().contains("needs at least 16 bytes, got 10"),
            "{e}"
        );
        assert_eq!(
            convert_buffer(&mut conv, &layout, &buffer, 16, true, &mut out),
            Ok(false)
        );
        assert_eq!(
            convert_buffer(&mut conv, &layout, &buffer, 16, false, &mut out),
            Ok(true)
        );
        assert_eq!(out.data(), &[7u8; 8]);
    }

    #[test]
    fn options_are_checked() {
        let mut o = CameraOptions::new(1280, 720, 10.0);
        assert!(o.check().is_ok());
        for bad in [0.0, -1.0, f64::NAN, 5000.0] {
            o.fps = bad;
            assert!(o.check().unwrap_err().contains("fps"), "{bad}");
        }
        o.fps = 7.5;
        assert!(o.check().is_ok());
        o.exposure_us = Some(0);
        assert!(o.check().unwrap_err().contains("exposure_us"));
    }

    #[test]
    fn wrapped_errors_name_the_source_once() {
        let e = V4l2Error::Missing {
            device: "/dev/video99".into(),
            found: "none".into(),
        };
        let c: CaptureError = e.into();
        let text = c.to_string();
        assert!(
            text.starts_with("camera source 'v4l2:/dev/video99': no such device"),
            "{text}"
        );
        assert_eq!(text.matches("/dev/video99").count(), 1, "{text}");
    }
}
