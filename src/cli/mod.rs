//! The command line: one module per subcommand, each with its clap arguments and a `run` that
//! turns validated arguments into an [`Outcome`] (the text for stdout and the errors, if any)
//! or a [`CliError`] (nothing to print). Nothing here writes stdout or picks an exit status:
//! `main` writes the outcome and maps [`CliError::kind`] to the status. Progress goes to stderr
//! only through the [`progress::Progress`] that `main` passes in.
//!
//! Every error keeps its source's type (`#[from]`), so the kind of failure is decided here,
//! once, from the type: bad input, a job that ran but failed, or output that could not be
//! written.

use std::path::PathBuf;

pub mod aim;
pub mod calibrate;
pub mod camera;
pub mod check_config;
pub mod detect;
pub mod identify;
pub mod measure;
pub mod progress;
pub mod record;
pub mod rig;
pub mod run;
pub mod simulate;
pub mod simulate_log;

/// What a subcommand hands back to `main`: the text for stdout, written whole first, and the
/// errors that make the run fail, written to stderr after it. A job can print its result and
/// still fail (identify prints a result that did not converge; detect prints every image it
/// could read; calibrate prints its result when the report cannot be written).
#[derive(Debug, Default)]
pub struct Outcome {
    pub stdout: String,
    pub errors: Vec<CliError>,
}

impl Outcome {
    /// The job succeeded; `stdout` is its output.
    pub fn success(stdout: String) -> Self {
        Outcome {
            stdout,
            errors: Vec::new(),
        }
    }

    /// The job printed `stdout` and failed with `error`.
    pub fn failed(stdout: String, error: CliError) -> Self {
        Outcome {
            stdout,
            errors: vec![error],
        }
    }
}

impl From<String> for Outcome {
    fn from(stdout: String) -> Self {
        Outcome::success(stdout)
    }
}

/// What kind of failure an error is; `main` maps each to its exit status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum ErrorKind {
    /// The input was fine, but the job did not succeed (exit status 1).
    Failed,
    /// The user's input (a flag, a file) is wrong or unreadable (exit status 2).
    BadInput,
    /// Output could not be written: stdout, an output file, a report, a session (exit status 3).
    Output,
    /// The machine is in the way (a read-only or full state directory) and a later try may
    /// succeed: nothing for the user to edit (exit status 4; systemd restarts).
    Environment,
}

/// Everything a command can fail with, each with its source's type.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    #[error(transparent)]
    Log(#[from] crate::store::measurement_log::LogError),
    #[error(transparent)]
    Robot(#[from] crate::robot::RobotError),
    #[error("{0}")]
    Solve(#[from] crate::solve::SolveError),
    #[error(transparent)]
    Session(#[from] crate::store::session::SessionError),
    #[error(transparent)]
    Calibrate(#[from] crate::calibrate::CalibrateError),
    #[error(transparent)]
    Vision(#[from] crate::vision::VisionError),
    #[error(transparent)]
    CameraCalibration(#[from] crate::app::camera_calibration::CameraCalibrationError),
    #[error(transparent)]
    Measure(#[from] crate::app::measure::MeasureError),
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error(transparent)]
    Run(#[from] crate::app::run::RunError),
    #[error(transparent)]
    Report(#[from] crate::report::ReportError),
    /// Writing a simulated session (`simulate`): its write errors are output errors, the
    /// rest a failure of the job.
    #[error(transparent)]
    WriteSession(crate::store::session::SessionError),
    /// A flag's value is wrong; the message names the flag.
    #[error("{0}")]
    Usage(String),
    /// An output file could not be written (or is not one cellwatch may replace).
    #[error("{}: cannot write: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The solver ran but did not converge; the result was printed.
    #[error("the {job} did not converge: {termination}")]
    NotConverged {
        job: &'static str,
        termination: String,
    },
    /// Some images given to `detect` could not be read; the others were printed.
    #[error("{failed} of {total} images could not be read")]
    UnreadableImages { failed: usize, total: usize },
    /// The job could not be done with valid input (e.g. no visible path for a simulation).
    #[error("{0}")]
    Failed(String),
    /// Standard output could not be written (a closed pipe is not an error: see `main`).
    #[error("cannot write the output to stdout: {0}")]
    Stdout(std::io::Error),
}

impl CliError {
    /// The one classification of every error; `main` turns it into the exit status.
    pub fn kind(&self) -> ErrorKind {
        use crate::store::session::SessionError;
        match self {
            CliError::Log(_)
            | CliError::Robot(_)
            | CliError::Solve(_)
            | CliError::Calibrate(_)
            | CliError::Vision(_)
            | CliError::CameraCalibration(_)
            | CliError::Config(_)
            | CliError::Usage(_)
            | CliError::UnreadableImages { .. } => ErrorKind::BadInput,
            CliError::Session(SessionError::Write { .. }) => ErrorKind::Output,
            CliError::Session(_) => ErrorKind::BadInput,
            CliError::Measure(e) if e.is_input_error() => ErrorKind::BadInput,
            CliError::Measure(_) => ErrorKind::Failed,
            CliError::Run(e) if e.is_input_error() => ErrorKind::BadInput,
            CliError::Run(e) if e.is_environment_fault() => ErrorKind::Environment,
            CliError::Run(_) => ErrorKind::Failed,
            CliError::Report(crate::report::ReportError::Write { .. }) => ErrorKind::Output,
            CliError::Report(_) => ErrorKind::Failed,
            CliError::WriteSession(SessionError::Write { .. }) => ErrorKind::Output,
            CliError::WriteSession(_) => ErrorKind::Failed,
            CliError::Write { .. } | CliError::Stdout(_) => ErrorKind::Output,
            CliError::NotConverged { .. } | CliError::Failed(_) => ErrorKind::Failed,
        }
    }
}

/// Writes an output file through the one atomic write (`store::atomic_file`): whole or not at
/// all, never over anything but a regular file, nothing left behind on failure.
pub fn write_atomically(path: &std::path::Path, contents: &[u8]) -> Result<(), CliError> {
    crate::store::atomic_file::write_atomically(path, contents).map_err(|source| CliError::Write {
        path: path.to_path_buf(),
        source,
    })
}
