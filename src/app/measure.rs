//! The live measurement (`cellwatch measure --config FILE --out DIR`): records a session
//! directory (interfaces.md) while the robot runs its measurement path. Joint readings come
//! from a [`JointSource`], frames from a [`FrameSource`]; every decision (when a stop counts,
//! which frames to keep, when the run is over) is the pure
//! [`MeasurementMachine`](crate::protocol::measurement::MeasurementMachine); this file only does
//! the IO it asks for. The config is `crate::config::measure` ([`MeasureConfig`]).
//!
//! Owns: the session directory (lock, resume, writing frames and poses), opening the sources
//! and the loop that interleaves them on a clock. Must not touch: the wire protocols
//! (`joints`), pixels beyond handing them to the detector (`vision`), the identification
//! (`solve`, `calibrate`), decisions (`protocol`).
//!
//! # Pairing joints with frames
//!
//! A live joint source (RTDE, MQTT) is drained before every frame: every reading that arrived
//! goes to the machine in order, then one frame is grabbed (and a `sim:` camera renders the cell
//! at the latest reading, through its shared joint handle). Deadlines (the drain budget, the
//! joint timeout) are on the machine's monotonic clock, injected ([`Pacing::Live`]). A replay
//! carries its own clock, so there frame n is taken at `t0 + n / fps` on the recording's clock
//! (`crate::time::RecordingClock`), after every sample up to that time: a replay gives the same
//! session however fast it is processed.
//!
//! The tool rig's pose in each frame (camera_from_e; the camera is fixed) feeds the machine's
//! rig-stability check. Each frame the machine stores is written to `DIR/images/poseNNN_fK.png`
//! (and synced); when the pose is complete its rows are appended to poses.csv in one synced
//! write, so a crash or power cut loses at most the pose in progress.
//!
//! # Ending
//!
//! The measurement ends normally (exit 0) when the joint source ends (a replay's last sample, an
//! RTDE controller closing the connection between packages), a finite camera source runs out,
//! the session holds `max_poses` poses, or at **the end of the path: the joint feed falls silent
//! for `[joints] timeout_s` after at least one stop of this run was accepted and the last
//! reading showed the robot still** (a robot program that ran its path and stopped publishing).
//! Silence before any accepted stop, or while the robot was moving, is a failure (exit 1); so is
//! a silence during which every payload was rejected, and then the message says how many and
//! why the last one was. A capture in progress at the end is dropped.
//!
//! # One run per session, and resuming
//!
//! The session directory is locked for the whole run (`store::lock::DirLock`, an flock on
//! `DIR/.cellwatch.lock`): a second `measure` on the same DIR is refused (exit 2) with a message
//! naming the process that holds it, before it reads or writes anything in the session.
//!
//! When DIR already holds a session it is continued: it must have been measured with the same
//! robot, camera intrinsics, world/tool rigs and `frames_per_pose` (otherwise the command
//! refuses and changes nothing), a torn last line of poses.csv is dropped, and so are the rows
//! of a last pose that has fewer than `frames_per_pose` of them (a pose is complete only with
//! all its frames; it is measured again under its number, its images overwritten). Numbering
//! continues after the last complete pose, and a stop whose joints are within
//! `min_joint_change_rad` of a stored pose is skipped, so re-running the robot's whole path
//! after an interruption completes the session without duplicates. A session of the same setup
//! without any pose rows is started afresh. A non-empty DIR that holds no session is refused.
//!
//! # Output and exit status
//!
//! One line per stored pose on standard error (pose number, frames, joints, poses in the
//! session) and notes about resuming and abandoned captures; a summary on standard output
//! (new and total poses, why it ended, aborted captures, skipped stops, and a warning when
//! stored frames lack the world rig). Exit status 2 for a bad config, an unusable or busy DIR, a
//! recorded frame that cannot be read or a joint count that does not match the robot
//! ([`MeasureError::is_input_error`]); 1 for a failure while measuring (a peer that cannot be
//! reached, fails or falls silent before the end of the path, a write error).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use crate::capture::sim::SharedJoints;
use crate::capture::{CameraSourceSpec, CaptureError, Frame, FrameSource, SourceSetup};
use crate::config::ConfigError;
use crate::joints::{JointError, JointSample, JointSource, NextSample};
use crate::protocol::measurement::{
    Action, MeasurementError, MeasurementMachine, MeasurementOptions,
};
use crate::protocol::stillness::RigView;
use crate::store::atomic_file::sync_dir;
use crate::store::image_file::save_grey_png;
use crate::store::lock::{DirLock, LockError};
use crate::store::session::{self, NewFrame, SessionError};
use crate::time::{Clock, MonotonicClock, RecordingClock, SharedClock};
use crate::vision::uncertainty::pose_sigma;
use crate::vision::{CameraModel, FrameObservation, FramePipeline, RigPose, VisionError};

mod session_dir;

use session_dir::{lock_and_prepare, Existing};

pub use crate::config::MeasureConfig;
pub use crate::protocol::measurement::EndReason;

/// How long one drain read waits for more joint readings before the next frame is taken.
const DRAIN_WAIT: Duration = Duration::from_millis(1);
/// Longest a drain of the live joint source lasts. Readings that queued while a frame was
/// processed come back at once; without this bound a feed faster than the socket timeout's
/// granularity (Linux rounds 1 ms up to a scheduler tick) would never let the loop get to
/// the next frame.
const DRAIN_BUDGET: Duration = Duration::from_millis(5);
/// How long one wait for a first reading (or a recording's next) lasts before the silence
/// budget is checked again.
const POLL_WAIT: Duration = Duration::from_millis(100);

/// Everything the measurement can fail with. [`MeasureError::is_input_error`] tells bad
/// config or input (exit status 2) from a failure while measuring (exit status 1).
#[derive(Debug, thiserror::Error)]
pub enum MeasureError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("{dir}: {message}")]
    OutDir { dir: String, message: String },
    /// The session directory is locked by another process (or cannot be locked).
    #[error(transparent)]
    Lock(#[from] LockError),
    #[error("{dir}: cannot continue the session there: {error}")]
    ExistingSession { dir: String, error: SessionError },
    #[error("joint source {source_name}: {error}")]
    Joints {
        source_name: String,
        error: JointError,
    },
    #[error("joint source {source_name}: {message}")]
    JointsSilent {
        source_name: String,
        message: String,
    },
    #[error(transparent)]
    Capture(#[from] CaptureError),
    /// A recorded frame (an `images:` file) that cannot be used: bad input, not a failure.
    #[error(transparent)]
    BadFrame(CaptureError),
    #[error("{context}: {error}")]
    Vision { context: String, error: VisionError },
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error("measurement: {0}")]
    Machine(MeasurementError),
}

impl MeasureError {
    /// Whether the user's config or input is wrong (exit status 2), rather than the
    /// measurement failing while it ran (exit status 1).
    pub fn is_input_error(&self) -> bool {
        matches!(
            self,
            MeasureError::Config(_)
                | MeasureError::OutDir { .. }
                | MeasureError::Lock(LockError::Busy { .. })
                | MeasureError::ExistingSession { .. }
                | MeasureError::BadFrame(_)
        )
    }
}

/// What a measurement did.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub out: PathBuf,
    /// Poses stored by this run.
    pub new_poses: usize,
    /// Poses in the session now.
    pub total_poses: usize,
    pub frames_per_pose: usize,
    /// Poses already stored before this run.
    pub resumed_poses: usize,
    /// Whether a torn last line of poses.csv was dropped.
    pub repaired_tail: bool,
    /// A last pose with too few rows that was dropped to be measured again: (pose, rows).
    pub dropped_incomplete_pose: Option<(i64, usize)>,
    /// Stops skipped because the session already holds a pose at their joints.
    pub skipped_stops: usize,
    /// Captures abandoned by the stillness machine (motion, rig lost or unstable).
    pub aborted_captures: usize,
    /// Stored frames in which the world rig was not found.
    pub frames_without_world_rig: usize,
    pub frames_seen: u64,
    pub joint_samples: u64,
    pub end: EndReason,
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "measured {} new poses x {} frames into {} ({} poses in the session); ended: {}",
            self.new_poses,
            self.frames_per_pose,
            self.out.display(),
            self.total_poses,
            self.end
        )?;
        writeln!(
            f,
            "{} joint samples, {} frames; {} captures aborted, {} stops skipped as already stored{}{}{}",
            self.joint_samples,
            self.frames_seen,
            self.aborted_captures,
            self.skipped_stops,
            if self.resumed_poses > 0 { format!("; continued after {} stored poses", self.resumed_poses) } else { String::new() },
            if self.repaired_tail { "; repaired a torn last line of poses.csv" } else { "" },
            match self.dropped_incomplete_pose {
                Some((pose, rows)) => format!("; dropped pose {pose} (only {rows} of {} rows were stored) to measure it again", self.frames_per_pose),
                None => String::new(),
            },
        )?;
        if self.frames_without_world_rig > 0 {
            writeln!(
                f,
                "warning: the world rig was not found in {} stored frames",
                self.frames_without_world_rig
            )?;
        }
        Ok(())
    }
}

/// How the loop pairs joints with frames, and on which clock.
#[derive(Debug, Clone)]
pub enum Pacing {
    /// A live feed: readings as they arrive, every deadline on `clock`.
    Live(SharedClock),
    /// A recording with its own clock: frame n at `t0 + n / fps` of the samples' time.
    Recorded { fps: f64 },
}

/// The sources of one run.
pub struct Sources {
    pub joints: Box<dyn JointSource>,
    pub camera: Box<dyn FrameSource>,
    /// Set to the latest joint reading before each frame (a `sim:` camera renders there).
    pub joint_state: Option<SharedJoints>,
    pub pacing: Pacing,
}

/// Runs a measurement into `out` (created, or continued; see the module docs) with the sources
/// the config names. `log` gets one line per accepted pose and notes about resuming.
pub fn run(
    config: &MeasureConfig,
    out: &Path,
    log: &mut dyn FnMut(&str),
) -> Result<Summary, MeasureError> {
    run_with(config, out, log, open_sources)
}

/// [`run`] with the sources `open` builds (once the session is ready and not yet full): tests
/// drive the loop with scripted sources on a fake clock.
pub fn run_with(
    config: &MeasureConfig,
    out: &Path,
    log: &mut dyn FnMut(&str),
    open: impl FnOnce(&MeasureConfig) -> Result<Sources, MeasureError>,
) -> Result<Summary, MeasureError> {
    let (lock, existing) = lock_and_prepare(config, out, log)?;
    let mut summary = Summary {
        out: out.to_path_buf(),
        new_poses: 0,
        total_poses: existing.poses.len(),
        frames_per_pose: config.stillness().frames_per_pose,
        resumed_poses: existing.poses.len(),
        repaired_tail: existing.repaired_tail,
        dropped_incomplete_pose: existing.dropped_incomplete_pose,
        skipped_stops: 0,
        aborted_captures: 0,
        frames_without_world_rig: 0,
        frames_seen: 0,
        joint_samples: 0,
        end: EndReason::JointsEnded,
    };
    if let Some(max) = config.max_poses() {
        if existing.poses.len() >= max {
            summary.end = EndReason::MaxPoses(max);
            return Ok(summary);
        }
    }
    let mut sources = open(config)?;
    let start = match &sources.pacing {
        Pacing::Live(clock) => clock.now(),
        Pacing::Recorded { .. } => Duration::ZERO,
    };
    let recording = Recording::new(config.clone(), out, lock, existing, start)?;
    let mut run = Run::new(config, log, recording)?;
    let result = match sources.pacing.clone() {
        Pacing::Live(clock) => run.live(&mut sources, clock.as_ref()),
        Pacing::Recorded { fps } => run.recorded(&mut sources, fps),
    };
    let counts = run.rec.machine.counts().clone();
    summary.new_poses = counts.new_poses;
    summary.total_poses = run.rec.machine.poses_in_session();
    summary.skipped_stops = counts.skipped_stops;
    summary.aborted_captures = counts.aborted_captures;
    summary.frames_without_world_rig = counts.frames_without_world_rig;
    summary.frames_seen = counts.frames_seen;
    summary.joint_samples = counts.joint_samples;
    result?;
    summary.end = run
        .rec
        .machine
        .ended()
        .cloned()
        .unwrap_or(EndReason::JointsEnded);
    Ok(summary)
}

/// The sources the config names, on the machine's monotonic clock (or a replay's own).
pub fn open_sources(config: &MeasureConfig) -> Result<Sources, MeasureError> {
    let clock = MonotonicClock::shared();
    let joints_err = |error| MeasureError::Joints {
        source_name: config.joints().source().describe(),
        error,
    };
    let spec = config.joints().source();
    let joints = crate::joints::open(spec, config.joints().timeout(), clock.clone(), "measure")
        .map_err(joints_err)?;
    // A rendered cell (sim:) shows the robot at the latest reading: the loop sets these.
    let joint_state = SharedJoints::new();
    let camera = crate::capture::open(
        config.camera().source(),
        &SourceSetup {
            camera: config.camera_model(),
            fps: config.camera().fps(),
            exposure_us: config.camera().exposure_us(),
            pixel_format: config.camera().pixel_format(),
            rigs: config.rigs(),
            world_rig: config.world_rig_index(),
            robot: Some((config.robot(), config.tool_rig_index())),
            joints: &joint_state,
        },
    )?;
    let joint_state = config.camera().is_sim().then_some(joint_state);
    let pacing = if spec.is_recorded() {
        Pacing::Recorded {
            fps: config.camera().fps(),
        }
    } else {
        Pacing::Live(clock)
    };
    Ok(Sources {
        joints,
        camera,
        joint_state,
        pacing,
    })
}

// ---------------------------------------------------------------------------------------------
// The loop: IO only, every decision is the machine's

/// A session being recorded: the measurement machine and the session directory it writes,
/// fed from outside. `cellwatch measure` feeds it from its own loop ([`run`]); `cellwatch run`
/// from the appliance's loop during a field recalibration (its frames already detected).
/// Holds the session's lock while it lives.
pub struct Recording {
    config: MeasureConfig,
    out: PathBuf,
    machine: MeasurementMachine,
    notes: Vec<String>,
    _lock: DirLock,
}

impl Recording {
    /// Locks `out`, creates or continues its session (the stops it already holds are skipped)
    /// and starts the machine at `start` on the caller's monotonic clock.
    pub fn begin(
        config: MeasureConfig,
        out: &Path,
        start: Duration,
    ) -> Result<Recording, MeasureError> {
        let mut notes = Vec::new();
        let (lock, existing) = lock_and_prepare(&config, out, &mut |n| notes.push(n.to_string()))?;
        let mut recording = Recording::new(config, out, lock, existing, start)?;
        recording.notes = notes;
        Ok(recording)
    }

    fn new(
        config: MeasureConfig,
        out: &Path,
        lock: DirLock,
        existing: Existing,
        start: Duration,
    ) -> Result<Recording, MeasureError> {
        let machine = MeasurementMachine::new(
            MeasurementOptions {
                stillness: config.stillness().clone(),
                max_poses: config.max_poses(),
                joint_timeout: config.joints().timeout(),
                dof: config.robot().dof(),
            },
            existing.poses,
            existing.next_pose,
            start,
        )
        .map_err(MeasureError::Machine)?;
        Ok(Recording {
            config,
            out: out.to_path_buf(),
            machine,
            notes: Vec::new(),
            _lock: lock,
        })
    }

    /// Why the recording ended, once it has.
    pub fn ended(&self) -> Option<&EndReason> {
        self.machine.ended()
    }

    /// Whether a frame now would be used (a stop is being captured or watched for).
    pub fn wants_frame(&self) -> bool {
        self.machine.wants_frame()
    }

    pub fn poses_in_session(&self) -> usize {
        self.machine.poses_in_session()
    }

    /// The latest joint reading, rad.
    pub fn latest_q(&self) -> Option<&[f64]> {
        self.machine.latest_q()
    }

    /// Lines for the log since the last call (poses stored, resuming, abandoned captures).
    pub fn take_notes(&mut self) -> Vec<String> {
        std::mem::take(&mut self.notes)
    }

    /// One joint reading at `now` on the caller's monotonic clock.
    pub fn on_sample(&mut self, now: Duration, s: &JointSample) -> Result<(), MeasureError> {
        let actions = self.machine.on_joints(now, s).map_err(|e| match e {
            // An MQTT feed's joint count is only known at its first sample: still the config's
            // mismatch with the robot, so bad input naming the key.
            MeasurementError::JointCount { ts_s, got, dof } => self
                .config
                .key_error(
                    "[joints] source",
                    format!(
                        "{}: a sample (ts {} s) has {got} joints but [robot] has {dof}",
                        self.config.joints().source().describe(),
                        crate::limits::compact(ts_s)
                    ),
                )
                .into(),
            MeasurementError::Sample(p) => self.joints_err(JointError::Protocol(p)),
            other => MeasureError::Machine(other),
        })?;
        self.act(actions, None)
    }

    /// One frame and what its detection found: the tool rig's view (camera_from_tool and how
    /// well the frame fixes it, [`tool_rig_view`]), and whether the world rig was seen.
    pub fn on_frame(
        &mut self,
        now: Duration,
        frame: &Frame,
        camera_from_tool: Option<&RigView>,
        world_seen: bool,
    ) -> Result<(), MeasureError> {
        let actions = self.machine.on_frame(now, camera_from_tool, world_seen);
        self.act(actions, Some(frame))
    }

    /// No reading came within the wait; `rejected` payloads the source refused so far.
    /// A silence that is not the end of the path is `MeasureError::Machine(Silent)`.
    pub fn on_no_reading(&mut self, now: Duration, rejected: u64) -> Result<(), MeasureError> {
        let actions = self
            .machine
            .on_no_reading(now, rejected)
            .map_err(MeasureError::Machine)?;
        self.act(actions, None)
    }

    /// The joint feed or the camera ended.
    pub fn on_source_end(&mut self, reason: EndReason) -> Result<(), MeasureError> {
        let actions = self.machine.on_source_end(reason);
        self.act(actions, None)
    }

    /// Carries out the machine's actions; `frame` is the frame just passed in, if any.
    fn act(&mut self, actions: Vec<Action>, frame: Option<&Frame>) -> Result<(), MeasureError> {
        for a in actions {
            match a {
                Action::StoreFrame { pose, frame: k } => {
                    let Some(frame) = frame else {
                        continue;
                    };
                    let path = self.out.join(image_name(pose, k));
                    save_grey_png(&path, &frame.image).map_err(|error| MeasureError::Vision {
                        context: "storing a frame".into(),
                        error,
                    })?;
                    sync_path(&path)?;
                }
                Action::AppendPose {
                    pose,
                    frames,
                    q_rad,
                } => {
                    // The image names must be durable before the rows that point at them.
                    let images = self.out.join("images");
                    sync_dir(&images).map_err(|source| SessionError::Write {
                        path: images.display().to_string(),
                        source,
                    })?;
                    let names: Vec<String> = (0..frames).map(|k| image_name(pose, k)).collect();
                    let rows: Vec<NewFrame> = names
                        .iter()
                        .enumerate()
                        .map(|(k, image)| NewFrame {
                            pose,
                            frame: k as u32,
                            image,
                            camera: None,
                            q_rad: &q_rad,
                        })
                        .collect();
                    session::append_pose(&self.out, &rows)?;
                }
                Action::Note(note) => self.notes.push(note.to_string()),
                Action::End(_) => {}
            }
        }
        Ok(())
    }

    fn joints_err(&self, error: JointError) -> MeasureError {
        MeasureError::Joints {
            source_name: self.config.joints().source().describe(),
            error,
        }
    }
}

struct Run<'a> {
    config: &'a MeasureConfig,
    log: &'a mut dyn FnMut(&str),
    rec: Recording,
    /// Detection and rig poses, built once (the one frame pipeline of `vision`).
    pipeline: FramePipeline,
}

impl<'a> Run<'a> {
    fn new(
        config: &'a MeasureConfig,
        log: &'a mut dyn FnMut(&str),
        rec: Recording,
    ) -> Result<Self, MeasureError> {
        let pipeline =
            FramePipeline::new(*config.camera_model(), config.rigs()).map_err(|error| {
                MeasureError::Vision {
                    context: "frame pipeline".into(),
                    error,
                }
            })?;
        Ok(Run {
            config,
            log,
            rec,
            pipeline,
        })
    }

    fn ended(&self) -> bool {
        self.rec.ended().is_some()
    }

    /// The recording's notes to the log.
    fn flush_notes(&mut self) {
        for note in self.rec.take_notes() {
            (self.log)(&note);
        }
    }

    /// A live feed: drain the readings that arrived, then one frame.
    fn live(&mut self, sources: &mut Sources, clock: &dyn Clock) -> Result<(), MeasureError> {
        while !self.ended() {
            self.drain_live(sources.joints.as_mut(), clock)?;
            self.flush_notes();
            if self.ended() || !self.rec.wants_frame() {
                continue;
            }
            self.frame(sources, clock.now())?;
            self.flush_notes();
        }
        Ok(())
    }

    fn drain_live(
        &mut self,
        joints: &mut dyn JointSource,
        clock: &dyn Clock,
    ) -> Result<(), MeasureError> {
        let started = clock.now();
        let mut got = 0usize;
        loop {
            if got > 0 && clock.now().saturating_sub(started) >= DRAIN_BUDGET {
                return Ok(());
            }
            // Before the very first reading there is nothing to pair a frame with: wait.
            let wait = if self.rec.wants_frame() {
                DRAIN_WAIT
            } else {
                POLL_WAIT
            };
            match joints.next_sample(wait) {
                Ok(NextSample::Sample(s)) => {
                    got += 1;
                    self.rec.on_sample(clock.now(), &s)?;
                    if self.ended() {
                        return Ok(());
                    }
                }
                Ok(NextSample::Timeout) => {
                    if got > 0 {
                        return Ok(());
                    }
                    let rejected = joints.rejections().map_or(0, |r| r.count);
                    self.rec
                        .on_no_reading(clock.now(), rejected)
                        .map_err(|e| self.silence_error(e, joints))?;
                    if self.ended() || self.rec.wants_frame() {
                        return Ok(());
                    }
                }
                Ok(NextSample::Ended) => return self.rec.on_source_end(EndReason::JointsEnded),
                // RTDE has no "end of stream": a controller that closes the connection between
                // packages has finished (the robot program ended). Closing mid-package is a
                // broken peer and stays an error.
                Err(JointError::Closed {
                    peer,
                    mid_package: false,
                    ..
                }) => return self.rec.on_source_end(EndReason::PeerClosed(peer)),
                Err(e) => return Err(self.rec.joints_err(e)),
            }
        }
    }

    /// A recording: the samples up to the next frame's time on its clock, then that frame.
    fn recorded(&mut self, sources: &mut Sources, fps: f64) -> Result<(), MeasureError> {
        let clock = Arc::new(RecordingClock::new(fps));
        let mut pending: Option<JointSample> = None;
        let mut t0: Option<f64> = None;
        while !self.ended() {
            let frame_ts = t0.map(|t| t + clock.now().as_secs_f64());
            loop {
                let s = match pending.take() {
                    Some(s) => s,
                    None => match sources
                        .joints
                        .next_sample(POLL_WAIT)
                        .map_err(|e| self.rec.joints_err(e))?
                    {
                        NextSample::Sample(s) => s,
                        NextSample::Ended => {
                            self.rec.on_source_end(EndReason::JointsEnded)?;
                            self.flush_notes();
                            return Ok(());
                        }
                        NextSample::Timeout => {
                            return Err(MeasureError::JointsSilent {
                                source_name: self.config.joints().source().describe(),
                                message: "a recording waited for its next sample; a recording \
                                          has every sample at once"
                                    .into(),
                            })
                        }
                    },
                };
                let first = *t0.get_or_insert(s.ts_s);
                if s.ts_s > frame_ts.unwrap_or(first) && self.rec.wants_frame() {
                    pending = Some(s);
                    break;
                }
                self.rec.on_sample(clock.now(), &s)?;
                self.flush_notes();
                if self.ended() {
                    return Ok(());
                }
            }
            self.frame(sources, clock.now())?;
            self.flush_notes();
            clock.advance_frame();
        }
        Ok(())
    }

    /// One frame from the camera, paired with the latest joint reading.
    fn frame(&mut self, sources: &mut Sources, now: Duration) -> Result<(), MeasureError> {
        if let (Some(state), Some(q)) = (&sources.joint_state, self.rec.latest_q()) {
            state.set(q);
        }
        let next =
            sources
                .camera
                .next_frame()
                .map_err(|e| match self.config.camera().source() {
                    CameraSourceSpec::Images(_) => MeasureError::BadFrame(e),
                    _ => MeasureError::Capture(e),
                })?;
        let Some(frame) = next else {
            return self.rec.on_source_end(EndReason::CameraEnded);
        };
        // The pipeline's size check is the one check; a frame of another size means the
        // intrinsics do not belong to this camera, a config error.
        let camera = *self.pipeline.camera();
        let observation = self
            .pipeline
            .process(&frame.image)
            .map_err(|error| match error {
                error @ VisionError::ImageSize { .. } => self
                    .config
                    .key_error("[camera] intrinsics", format!("{}: {error}", frame.origin))
                    .into(),
                error => MeasureError::Vision {
                    context: frame.origin.clone(),
                    error,
                },
            })?;
        let tool = observation
            .pose_of(self.config.tool_rig_index())
            .map(|p| tool_rig_view(&camera, observation, p));
        let world_seen = observation.pose_of(self.config.world_rig_index()).is_some();
        self.rec.on_frame(now, frame, tool.as_ref(), world_seen)
    }

    /// A silence that is not the end of the path, with the source's rejections when it has any.
    fn silence_error(&self, e: MeasureError, joints: &dyn JointSource) -> MeasureError {
        let MeasureError::Machine(e @ MeasurementError::Silent { .. }) = e else {
            return e;
        };
        let mut message = e.to_string();
        if let Some(r) = joints.rejections() {
            message = format!("{message}; the last rejected: {}", r.last);
        }
        MeasureError::JointsSilent {
            source_name: self.config.joints().source().describe(),
            message,
        }
    }
}

/// The name of frame `k` of pose `pose`, relative to the session directory.
fn image_name(pose: i64, k: u32) -> String {
    format!("images/pose{pose:03}_f{k}.png")
}

/// fsyncs a file.
fn sync_path(path: &Path) -> Result<(), MeasureError> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|source| {
            MeasureError::Session(SessionError::Write {
                path: path.display().to_string(),
                source,
            })
        })
}

/// The tool rig's view for the stillness rule: its camera pose and how well this frame fixes it
/// (`vision::uncertainty`, from the corners the pose used). A pose whose corners do not fix it
/// has no sigma, and only the configured spread floors hold it.
pub fn tool_rig_view(
    camera: &CameraModel,
    observation: &FrameObservation,
    pose: &RigPose,
) -> RigView {
    let view = RigView::without_sigma(pose.camera_from_rig);
    match pose_sigma(
        camera,
        &pose.camera_from_rig,
        observation.correspondences_of(pose.rig_index),
        pose.rms_px,
    ) {
        Some(sigma) => RigView {
            position_sigma_mm: sigma.position_mm,
            rotation_sigma_deg: sigma.rotation_deg,
            ..view
        },
        None => view,
    }
}
