//! `cellwatch run`: the appliance's frame loop. Frames from the configured source go through
//! the frame pipeline (its steady-state path: markers tracked where they were, a full-frame
//! detection every few frames and whenever one is not found; detection and rig poses), each component's and the world rig's usable
//! pose makes the monitor's view, and the appliance core (`app::appliance`) turns the result
//! into MQTT. The loop owns the clocks: the monitor's clock is the frame time for `images:` and
//! `sim:` (a recording's `timestamps.csv` from `cellwatch record`, else frame index / fps, so a
//! recording replays with its own timing however fast it is processed), the monotonic clock for
//! a live camera, and the wall clock stamps the messages.
//!
//! Faults never end the process: a source that fails or a frame that cannot be processed puts
//! the box in the `fault` state with the reason, and the source is opened again with backoff
//! (1 s doubling to 30 s). A finite source that ends is the `fault` "source ended" (the box keeps
//! its last states and keeps answering commands) unless `--exit-at-end`, which flushes every
//! message and exits 0. SIGTERM, SIGINT and SIGHUP publish `offline` and exit 0.
//!
//! Must not touch: the monitor's decisions, payload formats, rumqttc.

use std::sync::Arc;
use std::time::{Duration, Instant};

use sha2::{Digest, Sha256};

use crate::app::appliance::{unix_now_s, Appliance, ApplianceError};
use crate::app::controls::Controls;
use crate::app::controls_thread::ControlsThread;
use crate::app::measure::tool_rig_view;
use crate::app::robot_cell::RobotCell;
use crate::app::service::{Service, StopSignal};
use crate::appliance::{ApplianceOptions, LogLevel, Now, StepReport, DEFAULT_OUTBOX_CAPACITY};
use crate::capture::sim::SharedJoints;
use crate::capture::{CaptureError, FrameSource, SourceSetup};
use crate::config::run::RunConfig;
use crate::geometry::Pose;
use crate::hw::gpiocdev::{GpioButton, GpioLed};
use crate::monitor::View;
use crate::mqtt::link::{read_pem, LinkOptions, MqttLink, TlsFiles, Will};
use crate::protocol::recalibration::RecalibrationOptions;
use crate::protocol::stillness::RigView;
use crate::publish::requests::CommandAuth;
use crate::publish::{rfc3339, LatencyMs, StatsPayload};
use crate::store::calibration::CalibrationRecord;
use crate::store::outbox::OutboxError;
use crate::store::versioned::VersionedError;
use crate::time::Backoff;
use crate::vision::tracking::marker_contrast;
use crate::vision::uncertainty::pose_sigma;
use crate::vision::{FramePipeline, VisionError};
use crate::web::live::{FrameTimes, LiveFeed, LiveView};

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Appliance(#[from] ApplianceError),
    #[error("{0}")]
    Setup(String),
    /// The machine is in the way (a read-only or full state directory): a later start may
    /// succeed.
    #[error("{0}")]
    Environment(String),
    #[error(transparent)]
    Vision(#[from] VisionError),
}

impl RunError {
    /// Whether the error is the user's input (exit status 2) rather than a failure.
    pub fn is_input_error(&self) -> bool {
        matches!(self, RunError::Setup(_) | RunError::Vision(_))
    }

    /// Whether the error is the machine's and may pass (exit status 4, restarted).
    pub fn is_environment_fault(&self) -> bool {
        use crate::store::is_environment_fault as env;
        match self {
            RunError::Environment(_) => true,
            RunError::Appliance(ApplianceError::Outbox(OutboxError::Io { source, .. })) => {
                env(source)
            }
            RunError::Appliance(ApplianceError::Store(VersionedError::Io { source, .. })) => {
                env(source)
            }
            _ => false,
        }
    }
}

/// A state directory that cannot be made or locked: the machine's fault when the file system
/// is read-only or full, else the setup's.
fn state_dir_error(e: &std::io::Error, message: String) -> RunError {
    if crate::store::is_environment_fault(e) {
        RunError::Environment(message)
    } else {
        RunError::Setup(message)
    }
}

/// How long `--exit-at-end` waits for the broker to take every message.
const EXIT_AT_END_FLUSH: Duration = Duration::from_secs(15);

/// How the run ended.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSummary {
    pub frames: u64,
    pub events: u64,
    pub ended: String,
    /// Events the broker had not acknowledged when `--exit-at-end` stopped (they stay in the
    /// outbox and go out at the next start); 0 otherwise.
    pub unsent: usize,
}

impl std::fmt::Display for RunSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "processed {} frames, {} events; {}",
            self.frames, self.events, self.ended
        )?;
        if self.unsent > 0 {
            write!(
                f,
                "; {} event(s) not acknowledged by the broker, kept in the outbox",
                self.unsent
            )?;
        }
        writeln!(f)
    }
}

/// Opens the configured frame source; a `sim:` cell renders its robot at the joints in
/// `joints` (the robot room sets them to its latest reading).
pub fn open_source(
    config: &RunConfig,
    joints: &SharedJoints,
) -> Result<Box<dyn FrameSource>, CaptureError> {
    let robot = config.robot.as_ref().map(|r| (&r.model, r.tool_rig));
    crate::capture::open(
        config.camera.source(),
        &SourceSetup {
            camera: config.camera.model(),
            fps: config.camera.fps(),
            exposure_us: config.camera.exposure_us(),
            pixel_format: config.camera.pixel_format(),
            rigs: config.rig_list(),
            world_rig: config.world_rig,
            robot,
            joints,
        },
    )
}

/// `[robot] calibration`: a file whose content the store has not taken yet goes into force;
/// one it took before does not, so a field recalibration stays in force across restarts
/// until the file itself changes.
fn import_calibration_file(config: &RunConfig, app: &mut Appliance) -> Result<(), RunError> {
    let Some(file) = &config.calibration_file else {
        return Ok(());
    };
    if app.core().has_calibration_file(&file.sha256) {
        return Ok(());
    }
    let record = CalibrationRecord::new(
        file.result.clone(),
        rfc3339(unix_now_s()),
        format!("file:{}", file.path.display()),
        Some(file.sha256.clone()),
    )
    .map_err(|e| RunError::Setup(format!("{}: {e}", file.path.display())))?;
    let now = Now {
        monitor_s: 0.0,
        unix_s: unix_now_s(),
    };
    app.step(|core| core.install_calibration(now, record));
    Ok(())
}

/// The button and LED of the config, opened by their GPIO line names. A line that cannot be
/// opened is a warning and the box runs without that part: watching matters more than the
/// button.
fn open_controls(config: &RunConfig, app: &mut Appliance) -> Controls {
    let button = config
        .button
        .as_ref()
        .and_then(|b| match GpioButton::open(&b.line) {
            Ok(gpio) => Some((
                Box::new(gpio) as Box<dyn crate::hw::Button + Send>,
                b.debounce_ms,
            )),
            Err(e) => {
                app.note(
                    LogLevel::Warn,
                    &format!("[button]: {e}; running without the button"),
                );
                None
            }
        });
    let led = config
        .led
        .as_ref()
        .and_then(|l| match GpioLed::open(&l.line) {
            Ok(gpio) => Some(Box::new(gpio) as Box<dyn crate::hw::Led + Send>),
            Err(e) => {
                app.note(
                    LogLevel::Warn,
                    &format!("[led]: {e}; running without the LED"),
                );
                None
            }
        });
    if button.is_none() && led.is_none() {
        return Controls::new(None, None, 0);
    }
    let has_led = led.is_some();
    match ControlsThread::spawn(button, led) {
        Ok(thread) => Controls::threaded(thread, has_led),
        Err(e) => {
            app.note(
                LogLevel::Warn,
                &format!("cannot start the button and LED thread: {e}; running without them"),
            );
            Controls::new(None, None, 0)
        }
    }
}

fn link_options(
    config: &RunConfig,
) -> Result<Option<(LinkOptions, Option<CommandAuth>)>, RunError> {
    let Some(m) = &config.mqtt else {
        return Ok(None);
    };
    let tls = match &m.ca_file {
        None => None,
        Some(ca) => Some(TlsFiles {
            ca_pem: read_pem(ca, "[mqtt] ca_file").map_err(RunError::Setup)?,
            client: match &m.client_cert {
                None => None,
                Some((c, k)) => Some((
                    read_pem(c, "[mqtt] client_cert_file").map_err(RunError::Setup)?,
                    read_pem(k, "[mqtt] client_key_file").map_err(RunError::Setup)?,
                )),
            },
        }),
    };
    let auth = match &m.command_key_file {
        None => None,
        Some(path) => {
            let bytes = crate::store::read_file::read_bytes(path).map_err(|e| {
                RunError::Setup(format!("[mqtt] command_key_file {}: {e}", path.display()))
            })?;
            Some(CommandAuth::from_key_file_bytes(&bytes).map_err(|e| {
                RunError::Setup(format!("[mqtt] command_key_file {}: {e}", path.display()))
            })?)
        }
    };
    let topics = crate::publish::Topics::new(&m.prefix, &config.device_id);
    Ok(Some((
        LinkOptions {
            url: m.url.clone(),
            client_id: m.client_id.clone(),
            credentials: m.credentials.clone(),
            tls,
            keep_alive: Duration::from_secs(15),
            last_will: Some(Will::fixed(topics.available(), b"offline", true)),
            queue: 1024,
            drop_unsent_on_disconnect: false,
        },
        auth,
    )))
}

/// Frame latency and rate over one stats interval.
#[derive(Debug, Default)]
struct Stats {
    frames: u64,
    total_frames: u64,
    dropped: u64,
    min_ms: f64,
    max_ms: f64,
    sum_ms: f64,
    since_s: f64,
}

impl Stats {
    fn add(&mut self, ms: f64) {
        if self.frames == 0 {
            (self.min_ms, self.max_ms) = (ms, ms);
        }
        self.frames += 1;
        self.total_frames += 1;
        self.sum_ms += ms;
        self.min_ms = self.min_ms.min(ms);
        self.max_ms = self.max_ms.max(ms);
    }
}

/// The appliance's options from the run config.
pub fn appliance_options(config: &RunConfig) -> ApplianceOptions {
    ApplianceOptions {
        device_id: config.device_id.clone(),
        prefix: config
            .mqtt
            .as_ref()
            .map_or("cellwatch".into(), |m| m.prefix.clone()),
        components: config.components.iter().map(|c| c.spec.clone()).collect(),
        monitor: config.monitor.clone(),
        commands: config.mqtt.as_ref().is_some_and(|m| m.commands),
        discovery_prefix: config
            .mqtt
            .as_ref()
            .and_then(|m| m.discovery_prefix.clone()),
        config_hash: Sha256::digest(config.text().as_bytes())
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect(),
        state_interval_s: config.state_interval_s,
        robot_watch: config.robot.as_ref().map(|r| r.watch.clone()),
        recalibration: match &config.robot {
            None => RecalibrationOptions::default(),
            Some(r) => RecalibrationOptions {
                robot: true,
                program: config.ur_program.as_ref().map(|p| p.program.clone()),
                motion_timeout_s: r.motion_timeout_s,
                recording_timeout_s: r.recording_timeout_s,
                path_end_s: r.path_end_s,
            },
        },
        outbox_capacity: DEFAULT_OUTBOX_CAPACITY,
        client_id: config.mqtt.as_ref().map_or_else(
            || format!("cellwatch-{}", config.device_id),
            |m| m.client_id.clone(),
        ),
    }
}

/// The per-frame work between a frame and the appliance, the same in `run` and in the tests
/// that hold it to its budget: the frame pipeline's steady-state path, the usable poses as the
/// monitor's view, and the appliance's step. Allocates nothing per frame (tests/it/steady_state.rs)
/// except when a message is published.
pub struct FrameWork {
    pipeline: FramePipeline,
    world_rig: usize,
    component_rigs: Vec<usize>,
    view_poses: Vec<Option<Pose>>,
    max_rig_rms_px: f64,
    max_view_sigma_mm: f64,
    min_marker_contrast: f64,
    /// The tool rig's index, with the robot half.
    tool_rig: Option<usize>,
    /// The last frame's world rig view (usable, as the monitor's) and tool rig pose (any
    /// unambiguous one: the recording and the stop detector judge its stability themselves).
    last_camera_from_world: Option<Pose>,
    last_camera_from_tool: Option<RigView>,
    last_world_seen: bool,
    /// The live view's slot (`[web]`): each frame handed over by a copy into reused buffers.
    live: Option<LiveFeed>,
    frame_index: u64,
}

impl FrameWork {
    pub fn new(config: &RunConfig) -> Result<FrameWork, RunError> {
        let component_rigs: Vec<usize> = config.components.iter().map(|c| c.rig_index).collect();
        Ok(FrameWork {
            pipeline: FramePipeline::new(*config.camera.model(), config.rig_list())?,
            world_rig: config.world_rig,
            view_poses: vec![None; component_rigs.len()],
            component_rigs,
            max_rig_rms_px: config.max_rig_rms_px,
            max_view_sigma_mm: config.max_view_sigma_mm,
            min_marker_contrast: config.min_marker_contrast,
            tool_rig: config.robot.as_ref().map(|r| r.tool_rig),
            last_camera_from_world: None,
            last_camera_from_tool: None,
            last_world_seen: false,
            live: None,
            frame_index: 0,
        })
    }

    /// Hands every frame from now on to the live view (`crate::web`).
    pub fn attach_live(&mut self, view: Arc<LiveView>) {
        self.live = Some(LiveFeed::new(view));
    }

    /// The last frame's world rig view, when it was usable.
    pub fn camera_from_world(&self) -> Option<&Pose> {
        self.last_camera_from_world.as_ref()
    }

    /// The last frame's tool rig view (robot half only): its pose and how well it is fixed.
    pub fn camera_from_tool(&self) -> Option<&RigView> {
        self.last_camera_from_tool.as_ref()
    }

    /// Whether the last frame showed the world rig at all.
    pub fn world_seen(&self) -> bool {
        self.last_world_seen
    }

    /// How many components are watched.
    pub fn components(&self) -> usize {
        self.component_rigs.len()
    }

    /// The pipeline, e.g. to see which path the last frame took.
    pub fn pipeline(&self) -> &FramePipeline {
        &self.pipeline
    }

    /// One frame: the inner result is the frame's own problem (a wrong size: the box goes to
    /// `fault` and the loop goes on), the outer one the appliance's (the store failed).
    pub fn frame(
        &mut self,
        app: &mut Appliance,
        image: &crate::vision::GreyImage,
        now: Now,
    ) -> Result<Result<StepReport, VisionError>, ApplianceError> {
        let camera = *self.pipeline.camera();
        let started = Instant::now();
        let observation = match self.pipeline.process_tracked(image) {
            Ok(o) => o,
            Err(e) => return Ok(Err(e)),
        };
        // An ambiguous pose (a planar rig seen nearly square on can flip), one whose corners
        // fit badly, one whose markers hardly stand out (near dark), or one that does not fix
        // the rig's position (one marker, unrefined corners: `vision::uncertainty`) is no view
        // at all: better missing for a while than a false alarm.
        let (limit_px, limit_mm) = (self.max_rig_rms_px, self.max_view_sigma_mm);
        let min_contrast = self.min_marker_contrast;
        // Every marker the pose used must stand out of its quiet zone: in a dim light the edge
        // fit is biased and the pose off by millimetres (a false `moved`).
        let contrasted = |rig: usize| {
            observation
                .markers
                .iter()
                .filter(|m| m.used && m.rig == Some(rig))
                .all(|m| {
                    marker_contrast(image, &m.corners_px, m.dictionary.cells())
                        .is_some_and(|c| c >= min_contrast)
                })
        };
        let usable = |p: &crate::vision::RigPose| {
            !p.ambiguous
                && p.rms_px <= limit_px
                && contrasted(p.rig_index)
                && pose_sigma(
                    &camera,
                    &p.camera_from_rig,
                    observation.correspondences_of(p.rig_index),
                    p.rms_px,
                )
                .is_some_and(|s| s.position_mm <= limit_mm)
        };
        let world = observation
            .pose_of(self.world_rig)
            .filter(|p| usable(p))
            .map(|p| p.camera_from_rig);
        self.last_camera_from_world = world;
        self.last_world_seen = observation.pose_of(self.world_rig).is_some();
        self.last_camera_from_tool = self
            .tool_rig
            .and_then(|rig| observation.pose_of(rig))
            .filter(|p| !p.ambiguous)
            .map(|p| tool_rig_view(&camera, observation, p));
        for (slot, rig) in self.view_poses.iter_mut().zip(&self.component_rigs) {
            *slot = observation
                .pose_of(*rig)
                .filter(|p| usable(p))
                .map(|p| p.camera_from_rig);
        }
        let view = View {
            camera_from_world: world,
            camera_from_component: &self.view_poses,
        };
        let decided = Instant::now();
        let report = app.step(|core| core.on_frame(now, &view))?;
        if let Some(live) = self.live.as_mut() {
            let times = FrameTimes {
                vision_ms: (decided - started).as_secs_f64() * 1e3,
                decide_ms: decided.elapsed().as_secs_f64() * 1e3,
            };
            let (world_rig, rigs, poses) = (self.world_rig, &self.component_rigs, &self.view_poses);
            let usable = |rig: usize| {
                (rig == world_rig && world.is_some())
                    || rigs
                        .iter()
                        .zip(poses)
                        .any(|(r, p)| *r == rig && p.is_some())
            };
            let core = app.core();
            live.offer(
                image,
                observation,
                self.frame_index,
                now.monitor_s,
                times,
                usable,
                |i| core.monitor().state(i),
            );
        }
        self.frame_index += 1;
        Ok(Ok(report))
    }

    /// The source's index of the next frame (the live view shows it); without it, frames are
    /// counted from 0.
    pub fn set_frame_index(&mut self, index: u64) {
        self.frame_index = index;
    }
}

/// Runs the appliance until a stop signal (or the end of a finite source with `exit_at_end`).
pub fn run(
    config: &RunConfig,
    exit_at_end: bool,
    stop: &StopSignal,
) -> Result<RunSummary, RunError> {
    run_with_controls(config, exit_at_end, stop, None)
}

/// The clocks of the run loop: the monitor's and the wall clock. The monitor's is the source's
/// own timing (a recording's times, a rendered cell's `index / fps`) unless the source says
/// its frames happen in real time ([`FrameSource::on_wall_clock`]: a camera, a rendered cell
/// that shows a live robot or asks for real time): then the monotonic clock, so that the
/// stillness rule's `settle_s` and the robot's holds are measured on one clock however fast
/// the frames come. [`LoopClock::follow`] takes it from each source opened.
pub(crate) struct LoopClock {
    started: Instant,
    live: bool,
    fps: f64,
    /// A recording's frame times (`timestamps.csv` of `cellwatch record`), by frame index.
    recorded_s: Option<Vec<f64>>,
    /// The monitor's clock at the last frame.
    monitor_s: f64,
}

impl LoopClock {
    pub(crate) fn new(config: &RunConfig) -> LoopClock {
        let recorded_s = match config.camera.source() {
            crate::capture::CameraSourceSpec::Images(dir) => {
                match crate::store::recording::read_timestamps(dir) {
                    Ok(times) => times,
                    Err(e) => {
                        tracing::warn!("{e}; the frames are timed at [camera] fps instead");
                        None
                    }
                }
            }
            _ => None,
        };
        LoopClock {
            started: Instant::now(),
            live: false,
            fps: config.camera.fps(),
            recorded_s,
            monitor_s: 0.0,
        }
    }

    /// Takes the timing of a source just opened: its own (frame index, recorded times) or,
    /// when its frames happen in real time, the monotonic clock.
    pub(crate) fn follow(&mut self, source: &dyn FrameSource) {
        self.live = source.on_wall_clock();
    }

    /// Now, between frames (the monitor's clock stands at the last frame's).
    fn now(&self) -> Now {
        Now {
            monitor_s: self.monitor_s,
            unix_s: unix_now_s(),
        }
    }

    /// Now, for frame `index`: recordings and rendered cells keep their own timing; a live
    /// camera's frames are timed by the monotonic clock (a dropped frame must not slow the
    /// clock down).
    pub(crate) fn at_frame(&mut self, index: u64) -> Now {
        self.monitor_s = if self.live {
            self.started.elapsed().as_secs_f64()
        } else {
            match &self.recorded_s {
                Some(times) => crate::store::recording::frame_time_s(times, index, self.fps),
                None => index as f64 / self.fps,
            }
        };
        self.now()
    }

    fn ms_since_start(&self) -> u64 {
        self.started.elapsed().as_millis() as u64
    }
}

/// [`run`] with the button and LED given (tests: `hw::fake`) instead of the config's GPIO
/// lines (`None`: the config's).
pub fn run_with_controls(
    config: &RunConfig,
    exit_at_end: bool,
    stop: &StopSignal,
    controls: Option<Controls>,
) -> Result<RunSummary, RunError> {
    std::fs::create_dir_all(&config.state_dir).map_err(|e| {
        state_dir_error(&e, format!("state_dir {}: {e}", config.state_dir.display()))
    })?;
    let _lock =
        crate::store::lock::DirLock::acquire(&config.state_dir, "run").map_err(|e| match &e {
            crate::store::lock::LockError::Io { source, .. } => {
                state_dir_error(source, e.to_string())
            }
            _ => RunError::Setup(e.to_string()),
        })?;
    let (link, auth, sparkplug) = match link_options(config)? {
        None => (None, None, None),
        Some((opts, auth)) => {
            let sparkplug = match &config.sparkplug {
                None => None,
                Some(sp) => Some(
                    crate::app::sparkplug_edge::SparkplugEdge::start(config, sp, &opts)
                        .map_err(RunError::Setup)?,
                ),
            };
            let link = MqttLink::start(opts).map_err(|e| RunError::Setup(e.to_string()))?;
            (Some(link), auth, sparkplug)
        }
    };
    let mut app = Appliance::open(&config.state_dir, appliance_options(config), link, auth)?;
    if let Some(edge) = sparkplug {
        app.attach_sparkplug(edge);
    }
    let mut service = Service::from_env();
    import_calibration_file(config, &mut app)?;
    let mut controls = match controls {
        Some(c) => c,
        None => open_controls(config, &mut app),
    };
    let mut work = FrameWork::new(config)?;
    // The live view is optional and never in the way: an address that cannot be listened on
    // is a warning and the box watches without it (like the button).
    let live = match crate::app::live_view::start(config, "run") {
        Ok(Some(live)) => {
            tracing::info!("live view on {}", live.url());
            work.attach_live(live.view.clone());
            Some(live)
        }
        Ok(None) => None,
        Err(e) => {
            tracing::warn!("{e}; running without the live view");
            None
        }
    };
    let sim_joints = SharedJoints::new();
    let mut robot = RobotCell::new(config, Some(sim_joints.clone()));
    let mut clock = LoopClock::new(config);
    let mut stats = Stats::default();
    let mut events = 0u64;
    let mut unsent = 0usize;
    let mut backoff = Backoff::new(Duration::from_secs(1), Duration::from_secs(30));
    tracing::info!(
        "cellwatch {} watching {} component(s) as {}",
        env!("CARGO_PKG_VERSION"),
        work.components(),
        config.device_id
    );
    // Between frames (a source being reopened, a source that ended): the link, the button and
    // the robot room are served every 100 ms.
    let serve = |app: &mut Appliance,
                 controls: &mut Controls,
                 robot: &mut Option<RobotCell>,
                 clock: &LoopClock|
     -> Result<(), RunError> {
        if let Some(l) = &live {
            l.refresh(app, None);
        }
        app.service_link(Duration::from_millis(100), clock.now())?;
        controls.tick(app, clock.ms_since_start(), clock.now())?;
        if let Some(r) = robot.as_mut() {
            r.before_frame(app, clock.now())?;
        }
        Ok(())
    };
    // After a source failed (opening it, or mid-stream): wait this long before opening it
    // again, serving the link meanwhile; doubles up to 30 s while it keeps failing.
    let mut wait_before_open: Option<Duration> = None;
    let ended = 'outer: loop {
        if let Some(wait) = wait_before_open.take() {
            let until = Instant::now() + wait;
            while Instant::now() < until {
                if stop.requested() {
                    break 'outer "stopped by a signal".to_string();
                }
                serve(&mut app, &mut controls, &mut robot, &clock)?;
            }
        }
        let mut source = match open_source(config, &sim_joints) {
            Ok(s) => {
                tracing::info!("camera opened: {}", s.opened());
                clock.follow(&*s);
                s
            }
            Err(e) => {
                let reason = e.to_string();
                tracing::warn!(
                    "camera fault: {reason}; retrying in {} s",
                    backoff.peek().as_secs()
                );
                service.status(&format!("camera fault: {reason}"));
                app.step(|core| core.source_failed(clock.now(), reason));
                wait_before_open = Some(backoff.failed());
                continue;
            }
        };
        loop {
            if stop.requested() {
                break 'outer "stopped by a signal".to_string();
            }
            if let Some(r) = robot.as_mut() {
                r.before_frame(&mut app, clock.now())?;
            }
            let t0 = Instant::now();
            let frame = match source.next_frame() {
                Ok(Some(f)) => f,
                Ok(None) => {
                    if exit_at_end {
                        if !app.flush(EXIT_AT_END_FLUSH, clock.now())? {
                            unsent = app.core().outbox_len();
                            tracing::warn!(
                                "{unsent} event(s) not acknowledged by the broker within {} s; \
                                 they stay in the outbox and go out at the next start",
                                EXIT_AT_END_FLUSH.as_secs()
                            );
                        }
                        break 'outer "the source ended (--exit-at-end)".to_string();
                    }
                    tracing::warn!("the source ended; keeping the last states and serving commands until stopped");
                    service.status("source ended");
                    app.step(|core| core.source_failed(clock.now(), "source ended".into()));
                    while !stop.requested() {
                        serve(&mut app, &mut controls, &mut robot, &clock)?;
                    }
                    break 'outer "stopped by a signal after the source ended".to_string();
                }
                // A file of a recording that cannot be read: that frame is lost, the
                // recording goes on.
                Err(e) if e.source_continues() => {
                    let reason = e.to_string();
                    tracing::warn!("bad frame: {reason}");
                    app.step(|core| core.source_failed(clock.now(), reason));
                    stats.dropped += 1;
                    continue;
                }
                Err(e) => {
                    let reason = e.to_string();
                    tracing::warn!(
                        "camera fault: {reason}; reopening in {} s",
                        backoff.peek().as_secs()
                    );
                    service.status(&format!("camera fault: {reason}"));
                    app.step(|core| core.source_failed(clock.now(), reason));
                    stats.dropped += 1;
                    wait_before_open = Some(backoff.failed());
                    break;
                }
            };
            if let Some(l) = &live {
                l.view.note_capture_ms(t0.elapsed().as_secs_f64() * 1e3);
            }
            let now = clock.at_frame(frame.index);
            work.set_frame_index(frame.index);
            let report = match work.frame(&mut app, &frame.image, now)? {
                Ok(r) => r,
                Err(e) => {
                    let reason = format!("{}: {e}", frame.origin);
                    tracing::warn!("bad frame: {reason}");
                    app.step(|core| core.source_failed(now, reason));
                    stats.dropped += 1;
                    continue;
                }
            };
            if let Some(r) = robot.as_mut() {
                r.after_frame(
                    &mut app,
                    frame,
                    work.camera_from_world(),
                    work.camera_from_tool(),
                    work.world_seen(),
                    now,
                )?;
            }
            events += report.events as u64;
            backoff.succeeded();
            service.frame_processed(Instant::now());
            stats.add(t0.elapsed().as_secs_f64() * 1e3);
            if now.monitor_s - stats.since_s >= config.stats_interval_s {
                let span = (now.monitor_s - stats.since_s).max(1e-9);
                let payload = StatsPayload {
                    fps: stats.frames as f64 / span,
                    latency_ms: LatencyMs {
                        min: stats.min_ms,
                        avg: stats.sum_ms / stats.frames.max(1) as f64,
                        max: stats.max_ms,
                    },
                    frames: stats.total_frames,
                    dropped_frames: stats.dropped,
                    reconnects: app.core().reconnects(),
                    outbox: app.core().outbox_len(),
                    uptime_s: clock.started.elapsed().as_secs_f64(),
                    ts: rfc3339(now.unix_s),
                };
                app.step(|core| core.publish_stats(&payload));
                service.status(&format!(
                    "watching {} component(s) at {:.1} fps",
                    work.components(),
                    payload.fps
                ));
                stats = Stats {
                    total_frames: stats.total_frames,
                    dropped: stats.dropped,
                    since_s: now.monitor_s,
                    ..Stats::default()
                };
            }
            app.service_link(Duration::ZERO, now)?;
            controls.tick(&mut app, clock.ms_since_start(), now)?;
            if let Some(l) = &live {
                l.refresh(&app, Some(stats.dropped));
            }
        }
    };
    service.stopping();
    app.shutdown(clock.now());
    tracing::info!("stopped: {ended}");
    Ok(RunSummary {
        frames: stats.total_frames,
        events,
        ended,
        unsent,
    })
}
