//! The field recalibration machine: every decision of a recalibration started by the button's
//! long press or `request/recalibrate`, as a pure state machine. The appliance's loop passes in
//! what happened (with `now_s` on its clock) and carries out the [`Action`]s that come back:
//! rebaseline the layout, start the robot's calibration program, begin and end the recording
//! of a measurement session, solve it, put the result in force, report the outcome.
//!
//! ```text
//!  Idle --start--> (rebaseline) --no robot configured--------------------------> Idle (done)
//!                        |--program named--> StartingProgram --started--> Recording
//!                        `--no program-----> WaitingForMotion --moving--> Recording
//!  Recording --program stopped / recording ended--> Solving --passed--> Idle (installed)
//!                                                           `--failed--> Idle (old one kept)
//!  any phase --cancel / timeout / failure--> Idle (old calibration in force)
//! ```
//!
//! The calibration in force changes only on [`Input::Solved`] with a result that passed the
//! quality gate; every other way out leaves it as it was. The recording's session is kept
//! when a recalibration ends early, so the next one resumes it (the measurement job skips the
//! stops a session already holds).
//!
//! Pure: no IO, no clock (`now_s` is the caller's), no printing. Must not touch: the
//! measurement protocol's own decisions (`measurement`), the solver, the quality gate's limits,
//! MQTT, GPIO.

use std::fmt;

/// Who asked for the recalibration.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Trigger {
    /// The button's long press.
    Button,
    /// `request/recalibrate`, with the request's id.
    Request { request_id: Option<String> },
}

impl fmt::Display for Trigger {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Trigger::Button => write!(f, "the button"),
            Trigger::Request { .. } => write!(f, "an MQTT request"),
        }
    }
}

/// What the machine needs to know of the cell. Validated by [`RecalibrationMachine::new`].
#[derive(Debug, Clone, PartialEq)]
pub struct RecalibrationOptions {
    /// Whether a robot and its joint feed are configured: then a session is recorded and
    /// solved; otherwise a recalibration is a rebaseline only.
    pub robot: bool,
    /// The UR program that runs the calibration path, started through the Dashboard Server;
    /// `None`: someone starts the path on the pendant and the box waits for the motion.
    pub program: Option<String>,
    /// Without a program: how long to wait for the robot to move, s (default 300).
    pub motion_timeout_s: f64,
    /// The whole recording must be over within this, s (default 1800).
    pub recording_timeout_s: f64,
    /// Without a program: the path is over once the robot has not moved for this long after
    /// at least one pose was stored, s (default 30).
    pub path_end_s: f64,
}

impl Default for RecalibrationOptions {
    fn default() -> Self {
        RecalibrationOptions {
            robot: false,
            program: None,
            motion_timeout_s: 300.0,
            recording_timeout_s: 1800.0,
            path_end_s: 30.0,
        }
    }
}

/// Where a recalibration stands.
#[derive(Debug, Clone, PartialEq)]
pub enum Phase {
    Idle,
    /// Waiting for the Dashboard Server to say the program plays.
    StartingProgram {
        since_s: f64,
    },
    /// Waiting for the robot to start its path (no program named).
    WaitingForMotion {
        since_s: f64,
    },
    /// The measurement session is being recorded.
    Recording {
        since_s: f64,
        poses: usize,
        /// When the joints last said the robot moved, s.
        last_motion_s: f64,
    },
    /// The session is being solved and gated.
    Solving {
        since_s: f64,
    },
}

impl Phase {
    /// The phase in words, for `…/state` and the log.
    pub fn as_str(&self) -> &'static str {
        match self {
            Phase::Idle => "idle",
            Phase::StartingProgram { .. } => "starting the robot program",
            Phase::WaitingForMotion { .. } => "waiting for the robot to move",
            Phase::Recording { .. } => "recording",
            Phase::Solving { .. } => "solving",
        }
    }
}

/// What the solve and the quality gate made of the session.
#[derive(Debug, Clone, PartialEq)]
pub enum SolveOutcome {
    /// The result passed the gate: it may go into force.
    Passed,
    /// It did not (or the solve failed): why, naming the parameter or the limit.
    Failed(String),
}

/// What happened, as the loop saw it.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    Start(Trigger),
    Cancel(Trigger),
    /// Time passes (call it with every frame or tick).
    Tick,
    ProgramStarted,
    ProgramFailed(String),
    /// The program is no longer playing: the path is over.
    ProgramStopped,
    /// The joints say the robot is moving.
    RobotMoving,
    /// The recording stored a pose; `poses` in the session now.
    PoseStored {
        poses: usize,
    },
    /// The measurement job ended the recording by itself (the end of the path, the joint feed
    /// closed); `poses` in the session.
    RecordingEnded {
        poses: usize,
    },
    RecordingFailed(String),
    Solved(SolveOutcome),
}

/// How a recalibration ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// The layout was rebaselined; with a robot, the new calibration is in force.
    Recalibrated { calibration_changed: bool },
    /// The old calibration stays in force; why.
    Failed(String),
}

/// What the loop must do, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Answer the request that asked (accepted or refused with the reason).
    Respond {
        request_id: Option<String>,
        accepted: bool,
        message: String,
    },
    /// The box's `…/state`: `calibrating` while a recalibration runs, `running` after.
    SetState(&'static str),
    /// The components' current poses become the reference.
    Rebaseline,
    /// Load and play the program through the Dashboard Server.
    StartProgram(String),
    /// Stop the program (a cancel or a failure while it plays).
    StopProgram,
    /// Begin recording the measurement session (resuming a partial one).
    BeginRecording,
    /// Stop recording; the session stays on disk.
    EndRecording,
    /// Solve the session and gate the result; answer with [`Input::Solved`].
    Solve,
    /// Put the solved calibration in force (store, publish).
    Install,
    /// Say how it ended: the `recalibrated` or `recalibration_failed` event and the LED.
    Report(Outcome),
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("recalibration option {field}: {message}")]
pub struct OptionsError {
    pub field: &'static str,
    pub message: String,
}

/// The machine.
#[derive(Debug, Clone)]
pub struct RecalibrationMachine {
    options: RecalibrationOptions,
    phase: Phase,
    /// Whether the program was started (and so must be stopped on a cancel).
    program_playing: bool,
}

impl RecalibrationMachine {
    pub fn new(options: RecalibrationOptions) -> Result<Self, OptionsError> {
        for (field, v) in [
            ("motion_timeout_s", options.motion_timeout_s),
            ("recording_timeout_s", options.recording_timeout_s),
            ("path_end_s", options.path_end_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(OptionsError {
                    field,
                    message: format!("{v} must be a positive number of seconds"),
                });
            }
        }
        if options.program.is_some() && !options.robot {
            return Err(OptionsError {
                field: "program",
                message: "a program needs the robot and its joint feed ([robot] and [joints])"
                    .into(),
            });
        }
        Ok(RecalibrationMachine {
            options,
            phase: Phase::Idle,
            program_playing: false,
        })
    }

    pub fn phase(&self) -> &Phase {
        &self.phase
    }

    pub fn is_busy(&self) -> bool {
        self.phase != Phase::Idle
    }

    /// One input at `now_s`; the actions to carry out, in order.
    pub fn on(&mut self, now_s: f64, input: Input) -> Vec<Action> {
        let mut out = Vec::new();
        match input {
            Input::Start(trigger) => self.start(now_s, trigger, &mut out),
            Input::Cancel(trigger) => {
                let request_id = match &trigger {
                    Trigger::Request { request_id } => request_id.clone(),
                    Trigger::Button => None,
                };
                if self.phase == Phase::Idle {
                    if matches!(trigger, Trigger::Request { .. }) {
                        out.push(Action::Respond {
                            request_id,
                            accepted: false,
                            message: "no recalibration is running".into(),
                        });
                    }
                } else {
                    if matches!(trigger, Trigger::Request { .. }) {
                        out.push(Action::Respond {
                            request_id,
                            accepted: true,
                            message: format!("cancelled while {}", self.phase.as_str()),
                        });
                    }
                    let reason = format!("cancelled by {trigger} while {}", self.phase.as_str());
                    self.fail(reason, &mut out);
                }
            }
            Input::Tick => self.check_timeouts(now_s, &mut out),
            Input::ProgramStarted => {
                if let Phase::StartingProgram { .. } = self.phase {
                    self.program_playing = true;
                    self.phase = Phase::Recording {
                        since_s: now_s,
                        poses: 0,
                        last_motion_s: now_s,
                    };
                    out.push(Action::BeginRecording);
                }
            }
            Input::ProgramFailed(reason) => {
                if self.is_busy() {
                    self.program_playing = false;
                    self.fail(format!("the robot program: {reason}"), &mut out);
                }
            }
            Input::ProgramStopped => {
                if let Phase::Recording { poses, .. } = self.phase {
                    self.program_playing = false;
                    out.push(Action::EndRecording);
                    self.solve_or_fail(now_s, poses, "the robot program ended", &mut out);
                }
            }
            Input::RobotMoving => match &mut self.phase {
                Phase::WaitingForMotion { .. } => {
                    self.phase = Phase::Recording {
                        since_s: now_s,
                        poses: 0,
                        last_motion_s: now_s,
                    };
                    out.push(Action::BeginRecording);
                }
                Phase::Recording { last_motion_s, .. } => *last_motion_s = now_s,
                _ => {}
            },
            Input::PoseStored { poses: n } => {
                if let Phase::Recording { poses, .. } = &mut self.phase {
                    *poses = n;
                }
            }
            Input::RecordingEnded { poses } => {
                if let Phase::Recording { .. } = self.phase {
                    if self.program_playing {
                        out.push(Action::StopProgram);
                        self.program_playing = false;
                    }
                    self.solve_or_fail(now_s, poses, "the recording ended", &mut out);
                }
            }
            Input::RecordingFailed(reason) => {
                if let Phase::Recording { .. } = self.phase {
                    self.fail(format!("the recording failed: {reason}"), &mut out);
                }
            }
            Input::Solved(outcome) => {
                if let Phase::Solving { .. } = self.phase {
                    self.phase = Phase::Idle;
                    match outcome {
                        SolveOutcome::Passed => {
                            out.push(Action::Install);
                            out.push(Action::SetState("running"));
                            out.push(Action::Report(Outcome::Recalibrated {
                                calibration_changed: true,
                            }));
                        }
                        SolveOutcome::Failed(reason) => {
                            out.push(Action::SetState("running"));
                            out.push(Action::Report(Outcome::Failed(reason)));
                        }
                    }
                }
            }
        }
        out
    }

    fn start(&mut self, now_s: f64, trigger: Trigger, out: &mut Vec<Action>) {
        let request_id = match &trigger {
            Trigger::Request { request_id } => request_id.clone(),
            Trigger::Button => None,
        };
        let is_request = matches!(trigger, Trigger::Request { .. });
        if self.is_busy() {
            if is_request {
                out.push(Action::Respond {
                    request_id,
                    accepted: false,
                    message: format!(
                        "a recalibration is already running ({}); request/cancel stops it",
                        self.phase.as_str()
                    ),
                });
            }
            return;
        }
        if is_request {
            out.push(Action::Respond {
                request_id,
                accepted: true,
                message: if self.options.robot {
                    "recalibration started: rebaseline, record, solve".into()
                } else {
                    "recalibration started: rebaseline (no robot configured)".into()
                },
            });
        }
        out.push(Action::SetState("calibrating"));
        out.push(Action::Rebaseline);
        if !self.options.robot {
            out.push(Action::SetState("running"));
            out.push(Action::Report(Outcome::Recalibrated {
                calibration_changed: false,
            }));
            return;
        }
        match &self.options.program {
            Some(program) => {
                self.phase = Phase::StartingProgram { since_s: now_s };
                out.push(Action::StartProgram(program.clone()));
            }
            None => self.phase = Phase::WaitingForMotion { since_s: now_s },
        }
    }

    fn check_timeouts(&mut self, now_s: f64, out: &mut Vec<Action>) {
        match self.phase {
            Phase::WaitingForMotion { since_s }
                if now_s - since_s >= self.options.motion_timeout_s =>
            {
                let reason = format!(
                    "the robot did not move within {} s: start its calibration path, or name \
                     the program in [robot] program",
                    self.options.motion_timeout_s
                );
                self.fail(reason, out);
            }
            Phase::Recording {
                poses,
                last_motion_s,
                ..
            } if !self.program_playing
                && self.options.program.is_none()
                && poses > 0
                && now_s - last_motion_s >= self.options.path_end_s =>
            {
                out.push(Action::EndRecording);
                let why = format!("the robot stood still for {} s", self.options.path_end_s);
                self.solve_or_fail(now_s, poses, &why, out);
            }
            Phase::Recording { since_s, poses, .. }
                if now_s - since_s >= self.options.recording_timeout_s =>
            {
                let reason = format!(
                    "the recording took longer than {} s ({poses} poses stored); the session \
                     is kept and the next recalibration resumes it",
                    self.options.recording_timeout_s
                );
                self.fail(reason, out);
            }
            _ => {}
        }
    }

    fn solve_or_fail(&mut self, now_s: f64, poses: usize, why: &str, out: &mut Vec<Action>) {
        if poses == 0 {
            self.fail(format!("{why} before any pose was stored"), out);
            return;
        }
        self.phase = Phase::Solving { since_s: now_s };
        out.push(Action::Solve);
    }

    /// Ends the recalibration without touching the calibration in force.
    fn fail(&mut self, reason: String, out: &mut Vec<Action>) {
        if self.program_playing {
            out.push(Action::StopProgram);
            self.program_playing = false;
        }
        if let Phase::Recording { .. } = self.phase {
            out.push(Action::EndRecording);
        }
        self.phase = Phase::Idle;
        out.push(Action::SetState("running"));
        out.push(Action::Report(Outcome::Failed(reason)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn machine(robot: bool, program: Option<&str>) -> RecalibrationMachine {
        RecalibrationMachine::new(RecalibrationOptions {
            robot,
            program: program.map(str::to_string),
            ..RecalibrationOptions::default()
        })
        .unwrap()
    }

    fn request(id: &str) -> Trigger {
        Trigger::Request {
            request_id: Some(id.into()),
        }
    }

    fn failed(actions: &[Action]) -> Option<&str> {
        actions.iter().find_map(|a| match a {
            Action::Report(Outcome::Failed(r)) => Some(r.as_str()),
            _ => None,
        })
    }

    #[test]
    fn without_a_robot_a_recalibration_is_a_rebaseline() {
        let mut m = machine(false, None);
        let a = m.on(0.0, Input::Start(Trigger::Button));
        assert_eq!(
            a,
            [
                Action::SetState("calibrating"),
                Action::Rebaseline,
                Action::SetState("running"),
                Action::Report(Outcome::Recalibrated {
                    calibration_changed: false
                })
            ]
        );
        assert!(!m.is_busy());
    }

    #[test]
    fn with_a_program_the_path_is_started_recorded_solved_and_installed() {
        let mut m = machine(true, Some("cellwatch_path.urp"));
        let a = m.on(0.0, Input::Start(request("r1")));
        assert!(matches!(&a[0], Action::Respond { accepted: true, .. }));
        assert!(a.contains(&Action::Rebaseline));
        assert_eq!(
            a.last(),
            Some(&Action::StartProgram("cellwatch_path.urp".into()))
        );
        assert_eq!(m.on(1.0, Input::ProgramStarted), [Action::BeginRecording]);
        assert!(m.on(5.0, Input::PoseStored { poses: 1 }).is_empty());
        assert!(m.on(60.0, Input::PoseStored { poses: 12 }).is_empty());
        assert_eq!(
            m.phase(),
            &Phase::Recording {
                since_s: 1.0,
                poses: 12,
                last_motion_s: 1.0,
            }
        );
        assert_eq!(
            m.on(90.0, Input::ProgramStopped),
            [Action::EndRecording, Action::Solve]
        );
        assert_eq!(
            m.on(91.0, Input::Solved(SolveOutcome::Passed)),
            [
                Action::Install,
                Action::SetState("running"),
                Action::Report(Outcome::Recalibrated {
                    calibration_changed: true
                })
            ]
        );
        assert!(!m.is_busy());
    }

    #[test]
    fn a_failed_gate_reports_the_reason_and_installs_nothing() {
        let mut m = machine(true, None);
        m.on(0.0, Input::Start(Trigger::Button));
        assert_eq!(m.on(3.0, Input::RobotMoving), [Action::BeginRecording]);
        m.on(10.0, Input::PoseStored { poses: 3 });
        assert_eq!(
            m.on(20.0, Input::RecordingEnded { poses: 3 }),
            [Action::Solve]
        );
        let a = m.on(
            21.0,
            Input::Solved(SolveOutcome::Failed("z0 not determined".into())),
        );
        assert!(!a.contains(&Action::Install));
        assert_eq!(failed(&a), Some("z0 not determined"));
    }

    #[test]
    fn cancel_stops_the_program_and_the_recording_and_keeps_the_old_calibration() {
        let mut m = machine(true, Some("p.urp"));
        m.on(0.0, Input::Start(Trigger::Button));
        m.on(1.0, Input::ProgramStarted);
        let a = m.on(5.0, Input::Cancel(Trigger::Button));
        assert_eq!(&a[..2], &[Action::StopProgram, Action::EndRecording]);
        assert!(!a.contains(&Action::Install));
        assert!(failed(&a)
            .unwrap()
            .contains("cancelled by the button while recording"));
        // A cancel request with nothing running is refused.
        let a = m.on(6.0, Input::Cancel(request("c1")));
        assert!(matches!(
            &a[..],
            [Action::Respond {
                accepted: false,
                ..
            }]
        ));
    }

    #[test]
    fn a_second_start_is_refused_while_one_runs() {
        let mut m = machine(true, None);
        m.on(0.0, Input::Start(Trigger::Button));
        let a = m.on(1.0, Input::Start(request("r2")));
        match &a[..] {
            [Action::Respond {
                accepted: false,
                message,
                request_id,
            }] => {
                assert!(message.contains("already running"), "{message}");
                assert_eq!(request_id.as_deref(), Some("r2"));
            }
            other => panic!("{other:?}"),
        }
        // The button's second start is ignored silently (its long press is a cancel upstream).
        assert!(m.on(1.0, Input::Start(Trigger::Button)).is_empty());
    }

    #[test]
    fn waiting_for_motion_and_recording_time_out() {
        let mut m = machine(true, None);
        m.on(0.0, Input::Start(Trigger::Button));
        assert!(m.on(299.0, Input::Tick).is_empty());
        let a = m.on(300.0, Input::Tick);
        assert!(failed(&a).unwrap().contains("did not move within 300 s"));
        m.on(400.0, Input::Start(Trigger::Button));
        m.on(401.0, Input::RobotMoving);
        m.on(500.0, Input::PoseStored { poses: 4 });
        // Still moving near the end: the path is not over, it took too long.
        m.on(2190.0, Input::RobotMoving);
        let a = m.on(2201.0, Input::Tick);
        assert_eq!(a[0], Action::EndRecording);
        assert!(failed(&a).unwrap().contains("4 poses stored"));
    }

    #[test]
    fn a_program_that_fails_to_start_or_a_path_without_poses_fails() {
        let mut m = machine(true, Some("p.urp"));
        m.on(0.0, Input::Start(Trigger::Button));
        let a = m.on(1.0, Input::ProgramFailed("File not found: p.urp".into()));
        assert!(!a.contains(&Action::StopProgram));
        assert!(failed(&a).unwrap().contains("File not found"));
        m.on(2.0, Input::Start(Trigger::Button));
        m.on(3.0, Input::ProgramStarted);
        let a = m.on(4.0, Input::ProgramStopped);
        assert_eq!(a[0], Action::EndRecording);
        assert!(failed(&a).unwrap().contains("before any pose was stored"));
    }

    #[test]
    fn inputs_out_of_phase_change_nothing() {
        let mut m = machine(true, None);
        for input in [
            Input::ProgramStarted,
            Input::ProgramStopped,
            Input::RobotMoving,
            Input::PoseStored { poses: 3 },
            Input::RecordingEnded { poses: 3 },
            Input::RecordingFailed("x".into()),
            Input::Solved(SolveOutcome::Passed),
            Input::Tick,
        ] {
            assert!(m.on(0.0, input.clone()).is_empty(), "{input:?}");
            assert_eq!(m.phase(), &Phase::Idle);
        }
    }

    #[test]
    fn without_a_program_the_path_ends_when_the_robot_stands_still() {
        let mut m = machine(true, None);
        m.on(0.0, Input::Start(Trigger::Button));
        m.on(1.0, Input::RobotMoving);
        // Still before any pose: not the end (the robot may be settling at its first stop).
        assert!(m.on(40.0, Input::Tick).is_empty());
        m.on(41.0, Input::PoseStored { poses: 1 });
        m.on(50.0, Input::RobotMoving);
        assert!(m.on(79.0, Input::Tick).is_empty());
        assert_eq!(
            m.on(80.0, Input::Tick),
            [Action::EndRecording, Action::Solve]
        );
        // With a program the program's end ends the path, however long the robot stands.
        let mut m = machine(true, Some("p.urp"));
        m.on(0.0, Input::Start(Trigger::Button));
        m.on(1.0, Input::ProgramStarted);
        m.on(2.0, Input::PoseStored { poses: 3 });
        assert!(m.on(100.0, Input::Tick).is_empty());
    }

    #[test]
    fn bad_options_name_the_field() {
        let e = RecalibrationMachine::new(RecalibrationOptions {
            motion_timeout_s: 0.0,
            ..RecalibrationOptions::default()
        })
        .unwrap_err();
        assert_eq!(e.field, "motion_timeout_s");
        let e = RecalibrationMachine::new(RecalibrationOptions {
            program: Some("p.urp".into()),
            ..RecalibrationOptions::default()
        })
        .unwrap_err();
        assert!(e.to_string().contains("[joints]"), "{e}");
    }
}
