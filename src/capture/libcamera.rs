//! `libcamera:<index>`: a camera through libcamera (the Raspberry Pi camera path; also UVC
//! cameras), with the cargo feature `libcamera` (needs libcamera-dev; the `libcamera` crate
//! 0.3 builds against Debian 12's libcamera 0.0.3). One video stream, in the first format of
//! R8 (grey), NV12, YUV420, YUYV, MJPEG the camera offers at the asked size; the grey image is
//! the Y plane (or the decoded MJPEG), converted by [`super::convert`] into images the source
//! reuses.
//!
//! libcamera objects borrow each other (manager, camera, active camera) and are not `Send`, so
//! one worker thread owns them all for the life of the source; the source and the worker pass
//! the same two grey images back and forth over bounded channels (no allocation per frame on
//! cellwatch's side; libcamera-rs itself allocates a small list of plane slices per frame).
//! libcamera allows one camera manager per process: a second open source is refused until the
//! first is dropped (dropping joins the worker).
//!
//! A camera that fails, stalls or hands out a bad frame is an error with its reason; after a
//! stall or a failure the source stays failed and is opened again by the caller (the
//! appliance's `fault` state and backoff).
//!
//! Must not touch: detection, the camera model, the measurement's clock.

use std::fmt::Write as _;
use std::io;
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender};
use std::sync::Mutex;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use ::libcamera::camera::CameraConfigurationStatus;
use ::libcamera::camera_manager::CameraManager;
use ::libcamera::control::ControlList;
use ::libcamera::controls;
use ::libcamera::framebuffer::{AsFrameBuffer, FrameMetadataStatus};
use ::libcamera::framebuffer_allocator::{FrameBuffer, FrameBufferAllocator};
use ::libcamera::framebuffer_map::MemoryMappedFrameBuffer;
use ::libcamera::geometry::Size;
use ::libcamera::pixel_format::PixelFormat as LcFormat;
use ::libcamera::properties;
use ::libcamera::request::{Request, RequestStatus, ReuseFlag};
use ::libcamera::stream::StreamRole;

use super::convert::{ConvertError, Converter, FrameLayout, PixelFormat};
use super::v4l2::{hint, split_source, CameraOptions, ExposureSetting, FIRST_FRAME_GRACE_MS};
use super::{CaptureError, Frame, FrameSource};
use crate::vision::GreyImage;

/// One camera manager per process (libcamera aborts on a second).
static MANAGER: Mutex<()> = Mutex::new(());

/// Time the worker may take to start the manager and configure the camera, s.
const SETUP_TIMEOUT_S: u64 = 20;

/// The libcamera formats read, in order of preference, with how their first plane converts.
const FORMATS: [([u8; 4], &str, PixelFormat); 5] = [
    (*b"R8  ", "R8", PixelFormat::Grey),
    (*b"NV12", "NV12", PixelFormat::Grey),
    (*b"YU12", "YUV420", PixelFormat::Grey),
    (*b"YUYV", "YUYV", PixelFormat::Yuyv),
    (*b"MJPG", "MJPEG", PixelFormat::Mjpeg),
];

fn lc_format(code: [u8; 4]) -> LcFormat {
    LcFormat::new(u32::from_le_bytes(code), 0)
}

fn format_name(f: LcFormat) -> String {
    FORMATS
        .iter()
        .find(|(code, _, _)| lc_format(*code) == f)
        .map(|(_, name, _)| name.to_string())
        .unwrap_or_else(|| {
            let b = f.fourcc().to_le_bytes();
            b.iter()
                .map(|&c| if c.is_ascii_graphic() { c as char } else { '?' })
                .collect()
        })
}

/// What the camera agreed to.
#[derive(Debug, Clone, PartialEq)]
pub struct LibcameraNegotiated {
    /// libcamera's id of the camera (its hardware path).
    pub id: String,
    /// The sensor model, when the camera says.
    pub model: Option<String>,
    /// The libcamera pixel format name (`R8`, `NV12`, `YUV420`, `YUYV`, `MJPEG`).
    pub format: String,
    pub width_px: u32,
    pub height_px: u32,
    pub stride_bytes: u32,
    /// The frame time the camera reports with the first frame, as a rate.
    pub fps: Option<f64>,
    /// Known from the first frame's metadata.
    pub exposure: ExposureSetting,
}

impl LibcameraNegotiated {
    /// What `cellwatch run` logs when the camera opened (`camera opened: ...`): the source,
    /// libcamera's id and the model, and the stream agreed; the rate once a frame told it.
    pub fn describe(&self, index: u32) -> String {
        let model = self
            .model
            .as_deref()
            .map_or(String::new(), |m| format!(" ({m})"));
        let rate = self
            .fps
            .map_or(String::new(), |f| format!(" at {f:.1} fps"));
        format!(
            "libcamera:{index}: {}{model}, {} {}x{} px, stride {} bytes{rate}",
            self.id, self.format, self.width_px, self.height_px, self.stride_bytes
        )
    }
}

/// Every way a libcamera camera can fail; each message names the index and what to do.
#[derive(Debug, thiserror::Error)]
pub enum LibcameraError {
    #[error("libcamera:{index}: {message}")]
    Options { index: u32, message: String },
    #[error(
        "libcamera:{index}: cannot start the libcamera camera manager: {source}; check that \
         libcamera is installed and the camera is enabled"
    )]
    Manager { index: u32, source: io::Error },
    #[error(
        "libcamera:{index}: another libcamera: source is open in this process (libcamera allows \
         one camera manager per process); close it first"
    )]
    ManagerInUse { index: u32 },
    #[error(
        "libcamera:{index}: no camera {index}; cameras found: {found}; set [camera] source to \
         libcamera:<index> of one of them (`cam --list` lists them)"
    )]
    NoCamera { index: u32, found: String },
    #[error("libcamera:{index}: cannot acquire camera {id}: {source}; another program (or a second cellwatch) is using it")]
    Acquire {
        index: u32,
        id: String,
        source: io::Error,
    },
    #[error("libcamera:{index}: camera {id}: {message}")]
    Configure {
        index: u32,
        id: String,
        message: String,
    },
    #[error("libcamera:{index}: the camera failed after {frames} frames: {message}")]
    Stream {
        index: u32,
        frames: u64,
        message: String,
    },
    #[error(
        "libcamera:{index}: stalled: no frame within {timeout_ms} ms after {frames} frames \
         ({corrupt} frames marked corrupt in that time); check the camera cable"
    )]
    Stalled {
        index: u32,
        timeout_ms: u64,
        frames: u64,
        corrupt: u32,
    },
    #[error("libcamera:{index}: frame {frame}: {error}")]
    BadFrame {
        index: u32,
        frame: u64,
        error: ConvertError,
    },
    #[error("libcamera:{index}: the source failed earlier ({reason}); open it again")]
    Failed { index: u32, reason: String },
}

/// As for V4L2: the message travels whole until the capture module has a variant for
/// device errors.
impl From<LibcameraError> for CaptureError {
    fn from(e: LibcameraError) -> Self {
        let (spec, message) = split_source(&e.to_string());
        CaptureError::Spec { spec, message }
    }
}

/// A filled image and what the worker learnt with it.
struct Done {
    image: GreyImage,
    sequence: u32,
    /// Only with the first frame: the exposure and frame time of its metadata, µs.
    first_exposure_us: Option<Option<i32>>,
    first_frame_duration_us: Option<i64>,
}

enum FromWorker {
    Ready(LibcameraNegotiated),
    Frame(Done),
    /// The error, and the image back when the stream goes on (a bad frame).
    Failed(LibcameraError, Option<GreyImage>),
}

/// A libcamera camera streaming through a worker thread.
pub struct LibcameraSource {
    index: u32,
    options: CameraOptions,
    to_worker: Option<SyncSender<GreyImage>>,
    from_worker: Receiver<FromWorker>,
    worker: Option<JoinHandle<()>>,
    negotiated: LibcameraNegotiated,
    frame: Frame,
    /// The image the worker fills next (handed over on each call).
    spare: Option<GreyImage>,
    frames: u64,
    failed: Option<String>,
}

impl std::fmt::Debug for LibcameraSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LibcameraSource")
            .field("index", &self.index)
            .field("negotiated", &self.negotiated)
            .field("frames", &self.frames)
            .finish()
    }
}

impl LibcameraSource {
    /// Opens camera `index` of libcamera's list (0 = the first), configures one stream at the
    /// options' size, frame rate and exposure, and starts it.
    pub fn open(index: u32, options: &CameraOptions) -> Result<Self, LibcameraError> {
        options
            .check()
            .map_err(|message| LibcameraError::Options { index, message })?;
        let (to_source, from_worker) = mpsc::sync_channel::<FromWorker>(1);
        let (to_worker, images) = mpsc::sync_channel::<GreyImage>(1);
        let opts = *options;
        let worker = std::thread::Builder::new()
            .name(format!("libcamera-{index}"))
            .spawn(move || run_worker(index, opts, images, to_source))
            .map_err(|e| LibcameraError::Stream {
                index,
                frames: 0,
                message: format!("cannot start the camera thread: {e}"),
            })?;
        let negotiated = match from_worker.recv_timeout(Duration::from_secs(SETUP_TIMEOUT_S)) {
            Ok(FromWorker::Ready(n)) => n,
            Ok(FromWorker::Failed(e, _)) => {
                let _ = worker.join();
                return Err(e);
            }
            Ok(FromWorker::Frame(_)) => unreachable!("no frame before the camera is ready"),
            Err(RecvTimeoutError::Timeout) => {
                drop(to_worker);
                return Err(LibcameraError::Stream {
                    index,
                    frames: 0,
                    message: format!("the camera did not start within {SETUP_TIMEOUT_S} s"),
                });
            }
            Err(RecvTimeoutError::Disconnected) => {
                let _ = worker.join();
                return Err(worker_gone(index, 0));
            }
        };
        let (w, h) = (negotiated.width_px, negotiated.height_px);
        Ok(LibcameraSource {
            index,
            options: *options,
            to_worker: Some(to_worker),
            from_worker,
            worker: Some(worker),
            negotiated,
            frame: Frame {
                index: 0,
                image: GreyImage::filled(w, h, 0),
                origin: String::with_capacity(64),
            },
            spare: Some(GreyImage::filled(w, h, 0)),
            frames: 0,
            failed: None,
        })
    }

    /// What the camera agreed to (exposure and frame rate filled in with the first frame).
    pub fn negotiated(&self) -> &LibcameraNegotiated {
        &self.negotiated
    }

    fn capture(&mut self) -> Result<(), LibcameraError> {
        let index = self.index;
        if let Some(reason) = &self.failed {
            return Err(LibcameraError::Failed {
                index,
                reason: reason.clone(),
            });
        }
        // Home between frames unless the worker kept it when it failed.
        let Some(image) = self.spare.take() else {
            return Err(worker_gone(index, self.frames));
        };
        let sent = self.to_worker.as_ref().map(|tx| tx.send(image));
        if !matches!(sent, Some(Ok(()))) {
            return Err(worker_gone(index, self.frames));
        }
        // The worker keeps the frame timeout; this one only catches a worker stuck in libcamera.
        let backstop = Duration::from_millis(
            self.options.frame_timeout_ms as u64 + FIRST_FRAME_GRACE_MS as u64 + 2000,
        );
        match self.from_worker.recv_timeout(backstop) {
            Ok(FromWorker::Frame(done)) => {
                let old = std::mem::replace(&mut self.frame.image, done.image);
                self.spare = Some(old);
                if let Some(exposure) = done.first_exposure_us {
                    self.negotiated.exposure = match (self.options.exposure_us, exposure) {
                        (None, _) => ExposureSetting::Untouched,
                        (Some(_), Some(us)) => ExposureSetting::Manual {
                            exposure_us: us.max(0) as u32,
                        },
                        (Some(_), None) => ExposureSetting::NoManualControl,
                    };
                    self.negotiated.fps = done
                        .first_frame_duration_us
                        .filter(|&d| d > 0)
                        .map(|d| 1e6 / d as f64);
                }
                self.frame.index = self.frames;
                self.frame.origin.clear();
                let _ = write!(
                    self.frame.origin,
                    "libcamera:{index} frame {} (sequence {})",
                    self.frames, done.sequence
                );
                self.frames += 1;
                Ok(())
            }
            Ok(FromWorker::Failed(e, image)) => {
                self.spare = image;
                Err(e)
            }
            Ok(FromWorker::Ready(_)) => unreachable!("the worker is ready once"),
            Err(RecvTimeoutError::Timeout) => Err(LibcameraError::Stalled {
                index,
                timeout_ms: backstop.as_millis() as u64,
                frames: self.frames,
                corrupt: 0,
            }),
            Err(RecvTimeoutError::Disconnected) => Err(worker_gone(index, self.frames)),
        }
    }
}

/// libcamera returns a negative errno, and libcamera-rs makes an `io::Error` of it as it is,
/// which prints as "Unknown error -19 (os error -19)": the errno is its negation.
fn errno(e: io::Error) -> io::Error {
    match e.raw_os_error() {
        Some(n) if n < 0 => io::Error::from_raw_os_error(-n),
        _ => e,
    }
}

/// A libcamera call's error as text, with what it likely means (as for V4L2: ENODEV is an
/// unplugged camera, EBUSY one in use).
fn explain(e: io::Error) -> String {
    let e = errno(e);
    format!("{e}{}", hint(&e))
}

fn worker_gone(index: u32, frames: u64) -> LibcameraError {
    LibcameraError::Stream {
        index,
        frames,
        message: "the camera thread stopped unexpectedly (a libcamera failure: see the log)".into(),
    }
}

impl FrameSource for LibcameraSource {
    fn on_wall_clock(&self) -> bool {
        true
    }

    fn next_frame(&mut self) -> Result<Option<&Frame>, CaptureError> {
        match self.capture() {
            Ok(()) => Ok(Some(&self.frame)),
            Err(e) => {
                // A bad frame leaves the stream going; anything else ends the worker.
                if !matches!(e, LibcameraError::BadFrame { .. }) && self.failed.is_none() {
                    self.failed = Some(e.to_string());
                }
                Err(e.into())
            }
        }
    }

    fn describe(&self) -> String {
        format!("libcamera:{}", self.index)
    }

    fn opened(&self) -> String {
        self.negotiated.describe(self.index)
    }
}

impl Drop for LibcameraSource {
    fn drop(&mut self) {
        // Closing the channel ends the worker's loop; joining it releases the camera and the
        // manager before another source may open.
        self.to_worker = None;
        if let Some(worker) = self.worker.take() {
            let _ = worker.join();
        }
    }
}

/// The worker: owns every libcamera object; reports setup, then fills one image per request.
fn run_worker(
    index: u32,
    options: CameraOptions,
    images: Receiver<GreyImage>,
    to_source: SyncSender<FromWorker>,
) {
    let Ok(_manager_lock) = MANAGER.try_lock() else {
        let _ = to_source.send(FromWorker::Failed(
            LibcameraError::ManagerInUse { index },
            None,
        ));
        return;
    };
    if let Err(e) = stream_camera(index, options, &images, &to_source) {
        let _ = to_source.send(FromWorker::Failed(e, None));
    }
}

fn stream_camera(
    index: u32,
    options: CameraOptions,
    images: &Receiver<GreyImage>,
    to_source: &SyncSender<FromWorker>,
) -> Result<(), LibcameraError> {
    let manager = CameraManager::new().map_err(|source| LibcameraError::Manager {
        index,
        source: errno(source),
    })?;
    let cameras = manager.cameras();
    let Some(camera) = cameras.get(index as usize) else {
        let found: Vec<String> = (0..cameras.len())
            .filter_map(|i| cameras.get(i).map(|c| (i, c)))
            .map(|(i, c)| match c.properties().get::<properties::Model>() {
                Ok(model) => format!("{i}: {} ({})", c.id(), model.0),
                Err(_) => format!("{i}: {}", c.id()),
            })
            .collect();
        return Err(LibcameraError::NoCamera {
            index,
            found: if found.is_empty() {
                "none".into()
            } else {
                found.join(", ")
            },
        });
    };
    let id = camera.id().to_string();
    let model = camera
        .properties()
        .get::<properties::Model>()
        .ok()
        .map(|m| m.0);
    let configure = |message: String| LibcameraError::Configure {
        index,
        id: id.clone(),
        message,
    };
    let mut active = camera.acquire().map_err(|source| LibcameraError::Acquire {
        index,
        id: id.clone(),
        source: errno(source),
    })?;

    let mut config = active
        .generate_configuration(&[StreamRole::VideoRecording])
        .ok_or_else(|| configure("offers no video stream".into()))?;
    let (w, h) = (options.width_px, options.height_px);
    let size = Size {
        width: w,
        height: h,
    };
    let (offered, chosen) = {
        let stream_cfg = config
            .get(0)
            .ok_or_else(|| configure("the configuration has no stream".into()))?;
        let formats = stream_cfg.formats();
        let offered: Vec<LcFormat> = formats.pixel_formats().into_iter().collect();
        let chosen = FORMATS.iter().find(|(code, _, _)| {
            let f = lc_format(*code);
            offered.contains(&f) && {
                let sizes = formats.sizes(f);
                // An empty list: the camera gives a range; validate() decides.
                sizes.is_empty() || sizes.iter().any(|s| s.width == w && s.height == h)
            }
        });
        let text: Vec<String> = offered
            .iter()
            .map(|&f| {
                let sizes: Vec<String> = formats
                    .sizes(f)
                    .iter()
                    .map(|s| format!("{}x{}", s.width, s.height))
                    .collect();
                format!("{} ({})", format_name(f), sizes.join(" "))
            })
            .collect();
        (text.join(", "), chosen.copied())
    };
    let Some((code, name, convert_as)) = chosen else {
        return Err(configure(format!(
            "offers no R8, NV12, YUV420, YUYV or MJPEG stream at {w}x{h} px; it offers: \
             {offered}; calibrate the camera at one of them (the capture size is the image \
             size of [camera] intrinsics)"
        )));
    };
    {
        let mut stream_cfg = config.get_mut(0).expect("checked above");
        stream_cfg.set_pixel_format(lc_format(code));
        stream_cfg.set_size(size);
    }
    match config.validate() {
        CameraConfigurationStatus::Invalid => {
            return Err(configure(format!(
                "refuses {name} at {w}x{h} px; it offers: {offered}"
            )))
        }
        CameraConfigurationStatus::Valid | CameraConfigurationStatus::Adjusted => {}
    }
    let (stride, got_format, got_size) = {
        let s = config.get(0).expect("checked above");
        (s.get_stride(), s.get_pixel_format(), s.get_size())
    };
    if got_format != lc_format(code) || got_size.width != w || got_size.height != h {
        return Err(configure(format!(
            "asked for {name} {w}x{h} px, the camera adjusts it to {} {}x{} px; it offers: \
             {offered}",
            format_name(got_format),
            got_size.width,
            got_size.height
        )));
    }
    active.configure(&mut config).map_err(|e| {
        configure(format!(
            "cannot configure {name} {w}x{h} px: {}",
            explain(e)
        ))
    })?;
    let layout = FrameLayout {
        format: convert_as,
        width_px: w,
        height_px: h,
        stride_bytes: if convert_as == PixelFormat::Mjpeg {
            0
        } else {
            stride
        },
    };
    layout.check().map_err(|e| configure(e.to_string()))?;

    let stream = config
        .get(0)
        .and_then(|s| s.stream())
        .ok_or_else(|| configure("the configured stream has no handle".into()))?;
    let mut allocator = FrameBufferAllocator::new(&active);
    let buffers = allocator
        .alloc(&stream)
        .map_err(|e| configure(format!("cannot allocate frame buffers: {}", explain(e))))?;
    let count = buffers.len();
    let mut requests = Vec::with_capacity(count);
    for (i, buffer) in buffers.into_iter().enumerate() {
        let mapped = MemoryMappedFrameBuffer::new(buffer)
            .map_err(|e| configure(format!("cannot map frame buffer {i}: {e}")))?;
        let mut request = active
            .create_request(Some(i as u64))
            .ok_or_else(|| configure("cannot create a capture request".into()))?;
        request
            .add_buffer(&stream, mapped)
            .map_err(|e| configure(format!("cannot attach frame buffer {i}: {}", explain(e))))?;
        requests.push(request);
    }
    // Every request can be back at once: the callback never blocks in libcamera's thread.
    let (done_tx, done_rx) = mpsc::sync_channel::<Request>(count.max(1));
    active.on_request_completed(move |request| {
        let _ = done_tx.send(request);
    });

    let mut controls = ControlList::new();
    let period_us = (1e6 / options.fps).round() as i64;
    let _ = controls.set(controls::FrameDurationLimits([period_us, period_us]));
    if let Some(us) = options.exposure_us {
        let _ = controls.set(controls::AeEnable(false));
        let _ = controls.set(controls::ExposureTime(us.min(i32::MAX as u32) as i32));
    }
    active
        .start(Some(&controls))
        .map_err(|e| configure(format!("cannot start streaming: {}", explain(e))))?;
    for request in requests {
        active
            .queue_request(request)
            .map_err(|e| configure(format!("cannot queue a capture request: {}", explain(e))))?;
    }

    let negotiated = LibcameraNegotiated {
        id: id.clone(),
        model,
        format: name.to_string(),
        width_px: w,
        height_px: h,
        stride_bytes: layout.stride_bytes,
        fps: None,
        exposure: ExposureSetting::Untouched,
    };
    if to_source.send(FromWorker::Ready(negotiated)).is_err() {
        let _ = active.stop();
        return Ok(());
    }

    let mut converter = Converter::new();
    let mut frames: u64 = 0;
    // One image at a time comes from the source; a closed channel means the source is gone.
    while let Ok(mut image) = images.recv() {
        let timeout_ms = options.frame_timeout_ms as u64
            + if frames == 0 {
                FIRST_FRAME_GRACE_MS as u64
            } else {
                0
            };
        let deadline = Instant::now() + Duration::from_millis(timeout_ms);
        let mut corrupt = 0u32;
        let outcome = loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let mut request = match done_rx.recv_timeout(left) {
                Ok(r) => r,
                Err(_) => {
                    break Err(LibcameraError::Stalled {
                        index,
                        timeout_ms,
                        frames,
                        corrupt,
                    })
                }
            };
            if request.status() != RequestStatus::Complete {
                break Err(LibcameraError::Stream {
                    index,
                    frames,
                    message: format!("a capture request came back {:?}", request.status()),
                });
            }
            let converted = {
                let Some(buffer) = request.buffer::<MemoryMappedFrameBuffer<FrameBuffer>>(&stream)
                else {
                    break Err(LibcameraError::Stream {
                        index,
                        frames,
                        message: "a completed request has no frame buffer".into(),
                    });
                };
                let metadata = buffer.metadata();
                let ok = metadata
                    .as_ref()
                    .is_some_and(|m| m.status() == FrameMetadataStatus::Success);
                if ok {
                    let planes = buffer.data();
                    let plane = planes.first().copied().unwrap_or(&[]);
                    let used = metadata
                        .as_ref()
                        .and_then(|m| m.planes().get(0))
                        .map(|p| (p.bytes_used as usize).min(plane.len()))
                        .unwrap_or(plane.len());
                    Some(converter.convert(&layout, &plane[..used], &mut image))
                } else {
                    None
                }
            };
            let first = frames == 0 && converted.is_some();
            let first_exposure_us = first.then(|| {
                request
                    .metadata()
                    .get::<controls::ExposureTime>()
                    .ok()
                    .map(|e| e.0)
            });
            let first_frame_duration_us = if first {
                request
                    .metadata()
                    .get::<controls::FrameDuration>()
                    .ok()
                    .map(|d| d.0)
            } else {
                None
            };
            let sequence = request.sequence();
            request.reuse(ReuseFlag::REUSE_BUFFERS);
            if let Err(e) = active.queue_request(request) {
                break Err(LibcameraError::Stream {
                    index,
                    frames,
                    message: format!("cannot queue a capture request again: {}", explain(e)),
                });
            }
            match converted {
                None => corrupt += 1,
                Some(Err(error)) => {
                    break Err(LibcameraError::BadFrame {
                        index,
                        frame: frames,
                        error,
                    })
                }
                Some(Ok(())) => break Ok((sequence, first_exposure_us, first_frame_duration_us)),
            }
        };
        match outcome {
            Ok((sequence, first_exposure_us, first_frame_duration_us)) => {
                frames += 1;
                let done = Done {
                    image,
                    sequence,
                    first_exposure_us,
                    first_frame_duration_us,
                };
                if to_source.send(FromWorker::Frame(done)).is_err() {
                    break;
                }
            }
            Err(e @ LibcameraError::BadFrame { .. }) => {
                // The stream goes on: the image goes back with the reason.
                if to_source.send(FromWorker::Failed(e, Some(image))).is_err() {
                    break;
                }
            }
            Err(e) => {
                let _ = active.stop();
                let _ = to_source.send(FromWorker::Failed(e, None));
                return Ok(());
            }
        }
    }
    let _ = active.stop();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn uvc_camera() -> LibcameraNegotiated {
        LibcameraNegotiated {
            id: r"\_SB_.PCI0.S20-1-1d6b:0102".into(),
            model: Some("cellwatch usbredir camera".into()),
            format: "YUYV".into(),
            width_px: 640,
            height_px: 480,
            stride_bytes: 1280,
            fps: None,
            exposure: ExposureSetting::Untouched,
        }
    }

    #[test]
    fn a_libcamera_errno_reads_as_the_error_it_is() {
        // What queue_request returned when the VM stage unplugged the UVC camera.
        assert_eq!(
            explain(io::Error::from_raw_os_error(-19)),
            "No such device (os error 19); the camera was unplugged or its USB link failed"
        );
        assert_eq!(
            errno(io::Error::from_raw_os_error(-16)).raw_os_error(),
            Some(16)
        );
        assert_eq!(
            errno(io::Error::from_raw_os_error(5)).raw_os_error(),
            Some(5)
        );
        assert_eq!(errno(io::Error::other("x")).to_string(), "x");
    }

    #[test]
    fn the_opened_line_says_what_the_camera_agreed() {
        assert_eq!(
            uvc_camera().describe(0),
            r"libcamera:0: \_SB_.PCI0.S20-1-1d6b:0102 (cellwatch usbredir camera), YUYV 640x480 px, stride 1280 bytes"
        );
        let known = LibcameraNegotiated {
            model: None,
            fps: Some(10.0),
            ..uvc_camera()
        };
        assert!(known
            .describe(1)
            .ends_with("YUYV 640x480 px, stride 1280 bytes at 10.0 fps"));
        assert!(!known.describe(1).contains('('));
    }
}
