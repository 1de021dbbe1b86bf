//! The slot between the frame loop and the live view: the loop hands over a copy of its latest
//! frame and what it saw, the web workers read it. Owns [`LiveView`] (shared, behind an `Arc`),
//! [`LiveFeed`] (the loop's side, with its own back buffer) and the slower [`Status`] the shell
//! refreshes a few times a second.
//!
//! Why a swapped back buffer: the loop must never wait for a web client and never allocate per
//! frame (tests/it/steady_state.rs). It fills its own buffer (pixels copied into a reused
//! image, the observation's fixed-capacity lists copied) and swaps it with the shared one under
//! `try_lock`: a pointer swap, skipped for this frame when a worker holds the slot. The pixels
//! are copied every frame only while someone watches (a snapshot asked for in the last
//! [`DEMAND_S`]), else once a second, so an unwatched box pays next to nothing.
//!
//! Must not touch: decisions, encoding (`snapshot`), sockets (`web::server`).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use crate::geometry::Pose;
use crate::monitor::ComponentState;
use crate::vision::{CameraModel, FrameObservation, GreyImage, Rig, MAX_RIGS};

/// While a snapshot was asked for within this long (s), every frame's pixels are copied.
pub const DEMAND_S: f64 = 5.0;
/// Otherwise the pixels are copied at most this often (s), so a first request finds a frame.
pub const IDLE_COPY_S: f64 = 1.0;
/// Recent events kept for the page.
pub const RECENT_EVENTS: usize = 20;

/// One watched component as the view shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct ComponentSetup {
    pub name: String,
    pub rig_index: usize,
    pub threshold_mm: f64,
    pub threshold_deg: f64,
}

/// What the view knows from the start and never changes.
#[derive(Debug, Clone)]
pub struct Setup {
    pub device_id: String,
    /// `run` or `aim`.
    pub mode: &'static str,
    pub camera: CameraModel,
    pub rigs: Vec<Rig>,
    pub world_rig: usize,
    pub components: Vec<ComponentSetup>,
    /// Whether `[mqtt]` is configured.
    pub mqtt: bool,
}

/// The latest frame handed over, and what the loop made of it.
#[derive(Debug, Clone)]
pub struct LiveFrame {
    /// Frames handed over so far (this one included); 0: none yet.
    pub seq: u64,
    /// The source's frame index.
    pub index: u64,
    /// The monitor's clock at this frame, s.
    pub monitor_s: f64,
    pub at: Option<Instant>,
    pub image: GreyImage,
    pub observation: FrameObservation,
    /// Per rig (index in the rig list): whether its pose was a usable view.
    pub usable: [bool; MAX_RIGS],
    /// Per component (in config order): its state, when the monitor has one.
    pub states: Vec<Option<ComponentState>>,
}

impl LiveFrame {
    fn empty(components: usize) -> LiveFrame {
        LiveFrame {
            seq: 0,
            index: 0,
            monitor_s: 0.0,
            at: None,
            image: GreyImage::filled(1, 1, 0),
            observation: FrameObservation::default(),
            usable: [false; MAX_RIGS],
            states: vec![None; components],
        }
    }

    /// The pose of rig `rig` in this frame, when one was found.
    pub fn camera_from_rig(&self, rig: usize) -> Option<&Pose> {
        self.observation.pose_of(rig).map(|p| &p.camera_from_rig)
    }
}

/// `aim`'s figures for one rig over the last second.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct AimRow {
    pub rig: String,
    /// Frames of the interval that showed one of its markers.
    pub seen_frames: u64,
    pub frames: u64,
    /// Mean markers seen per frame that showed it.
    pub markers: f64,
    /// Mean side of its markers, px.
    pub marker_side_px: Option<f64>,
    /// Median 10-90 % rise of its markers' outer edges, px (smaller is sharper).
    pub edge_px: Option<f64>,
    /// Mean position standard deviation of its pose (`vision::uncertainty::pose_sigma`), mm.
    pub position_sigma_mm: Option<f64>,
}

/// The calibration in force, as the view shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationView {
    pub id: String,
    pub ts: String,
    pub source: String,
    /// The calibration's `base` and `tool` (4.1 poses), when it holds them.
    pub base: Option<serde_json::Value>,
    pub tool: Option<serde_json::Value>,
}

/// What the shell refreshes a few times a second (its strings are cloned then, off the
/// per-frame path).
#[derive(Debug, Clone, Default)]
pub struct Status {
    /// `starting`, `running`, `calibrating`, `fault`, or `aiming`.
    pub state: String,
    pub reason: Option<String>,
    pub mqtt_connected: bool,
    pub reconnects: u64,
    pub outbox: usize,
    pub dropped_frames: u64,
    pub events_total: u64,
    /// The last events' payloads (JSON text), oldest first.
    pub events: Vec<String>,
    pub calibration: Option<CalibrationView>,
    pub aim: Vec<AimRow>,
}

/// Per-frame figures, kept as atomics (f64 bits): written by the loop, read by `/metrics`.
#[derive(Debug, Default)]
struct Figures {
    frames: AtomicU64,
    fps: AtomicU64,
    capture_ms: AtomicU64,
    vision_ms: AtomicU64,
    decide_ms: AtomicU64,
    frame_ms: AtomicU64,
}

/// Stage times of one frame, ms.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageMs {
    pub capture: f64,
    pub vision: f64,
    pub decide: f64,
    pub frame: f64,
}

/// Web request counters.
#[derive(Debug, Default)]
pub struct RequestCounters {
    pub answered: AtomicU64,
    /// Connections refused with 503 (every worker and queue place taken).
    pub busy: AtomicU64,
    pub snapshots_encoded: AtomicU64,
}

/// The shared side of the slot (see the module docs).
#[derive(Debug)]
pub struct LiveView {
    setup: Setup,
    started: Instant,
    slot: Mutex<Box<LiveFrame>>,
    status: Mutex<Status>,
    figures: Figures,
    /// When a snapshot was last asked for, ms since `started` (+1; 0: never).
    demand_ms: AtomicU64,
    pub requests: RequestCounters,
}

fn ema(cell: &AtomicU64, value: f64, first: bool) {
    let old = f64::from_bits(cell.load(Ordering::Relaxed));
    let new = if first || !old.is_finite() {
        value
    } else {
        old + 0.1 * (value - old)
    };
    cell.store(new.to_bits(), Ordering::Relaxed);
}

fn load(cell: &AtomicU64) -> f64 {
    f64::from_bits(cell.load(Ordering::Relaxed))
}

impl LiveView {
    pub fn new(setup: Setup) -> Arc<LiveView> {
        let n = setup.components.len();
        Arc::new(LiveView {
            setup,
            started: Instant::now(),
            slot: Mutex::new(Box::new(LiveFrame::empty(n))),
            status: Mutex::new(Status::default()),
            figures: Figures::default(),
            demand_ms: AtomicU64::new(0),
            requests: RequestCounters::default(),
        })
    }

    pub fn setup(&self) -> &Setup {
        &self.setup
    }

    pub fn uptime_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// A client wants pixels: copy every frame for the next [`DEMAND_S`].
    pub fn demand(&self) {
        let ms = self.started.elapsed().as_millis() as u64 + 1;
        self.demand_ms.store(ms, Ordering::Relaxed);
    }

    fn demanded(&self, now: Instant) -> bool {
        match self.demand_ms.load(Ordering::Relaxed) {
            0 => false,
            ms => {
                let since_ms = now.duration_since(self.started).as_millis() as u64;
                (since_ms + 1).saturating_sub(ms) as f64 <= DEMAND_S * 1e3
            }
        }
    }

    /// Reads the latest frame (holding the slot: be quick, clone what is needed).
    pub fn with_frame<R>(&self, read: impl FnOnce(&LiveFrame) -> R) -> R {
        let slot = self.slot.lock().unwrap_or_else(|p| p.into_inner());
        read(&slot)
    }

    /// A copy of the status.
    pub fn status(&self) -> Status {
        self.status
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Changes the status (the shell, a few times a second).
    pub fn update_status(&self, change: impl FnOnce(&mut Status)) {
        change(&mut self.status.lock().unwrap_or_else(|p| p.into_inner()));
    }

    /// The capture time of the last frame (the loop measures it outside `FrameWork`).
    pub fn note_capture_ms(&self, ms: f64) {
        let first = self.figures.frames.load(Ordering::Relaxed) <= 1;
        ema(&self.figures.capture_ms, ms, first);
    }

    pub fn frames(&self) -> u64 {
        self.figures.frames.load(Ordering::Relaxed)
    }

    /// Frames per second (exponential average of the intervals between frames).
    pub fn fps(&self) -> f64 {
        load(&self.figures.fps)
    }

    /// The stage times (exponential averages), ms.
    pub fn stage_ms(&self) -> StageMs {
        StageMs {
            capture: load(&self.figures.capture_ms),
            vision: load(&self.figures.vision_ms),
            decide: load(&self.figures.decide_ms),
            frame: load(&self.figures.frame_ms),
        }
    }
}

/// The frame loop's side of the slot: its back buffer and the last copy's time.
#[derive(Debug)]
pub struct LiveFeed {
    view: Arc<LiveView>,
    back: Box<LiveFrame>,
    seq: u64,
    last_copy: Option<Instant>,
    last_frame: Option<Instant>,
}

/// What one frame handed over: the vision's and the decision's times, ms.
#[derive(Debug, Clone, Copy)]
pub struct FrameTimes {
    pub vision_ms: f64,
    pub decide_ms: f64,
}

impl LiveFeed {
    pub fn new(view: Arc<LiveView>) -> LiveFeed {
        let n = view.setup.components.len();
        LiveFeed {
            view,
            back: Box::new(LiveFrame::empty(n)),
            seq: 0,
            last_copy: None,
            last_frame: None,
        }
    }

    pub fn view(&self) -> &Arc<LiveView> {
        &self.view
    }

    /// Hands one frame over. `usable(rig)` says whether a rig's pose was a usable view,
    /// `state(component)` gives a component's state. Allocates nothing once the buffers have
    /// the frame's size.
    #[allow(clippy::too_many_arguments)]
    pub fn offer(
        &mut self,
        image: &GreyImage,
        observation: &FrameObservation,
        index: u64,
        monitor_s: f64,
        times: FrameTimes,
        usable: impl Fn(usize) -> bool,
        state: impl Fn(usize) -> Option<ComponentState>,
    ) {
        let now = Instant::now();
        self.seq += 1;
        let figures = &self.view.figures;
        let first = self.seq == 1;
        figures.frames.store(self.seq, Ordering::Relaxed);
        if let Some(last) = self.last_frame {
            let dt = now.duration_since(last).as_secs_f64();
            if dt > 0.0 {
                ema(&figures.fps, 1.0 / dt, self.seq == 2);
            }
        }
        self.last_frame = Some(now);
        ema(&figures.vision_ms, times.vision_ms, first);
        ema(&figures.decide_ms, times.decide_ms, first);
        ema(&figures.frame_ms, times.vision_ms + times.decide_ms, first);
        let due = self.view.demanded(now)
            || self
                .last_copy
                .is_none_or(|t| now.duration_since(t).as_secs_f64() >= IDLE_COPY_S);
        if !due {
            return;
        }
        let back = &mut *self.back;
        back.seq = self.seq;
        back.index = index;
        back.monitor_s = monitor_s;
        back.at = Some(now);
        back.image.resize_for(image.width(), image.height());
        back.image.data_mut().copy_from_slice(image.data());
        back.observation.clone_from(observation);
        for (rig, u) in back.usable.iter_mut().enumerate() {
            *u = usable(rig);
        }
        for (i, s) in back.states.iter_mut().enumerate() {
            *s = state(i);
        }
        // Never wait for a reader: a busy slot keeps its frame and this one waits for the next.
        if let Ok(mut slot) = self.view.slot.try_lock() {
            std::mem::swap(&mut *slot, &mut self.back);
            self.last_copy = Some(now);
        }
    }
}
