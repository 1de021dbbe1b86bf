//! The `cellwatch` command: parses arguments, runs one subcommand, writes its output, and maps
//! its errors to the exit status. The one place that prints results and picks exit codes; no
//! logic lives here.
//!
//! Exit status: 0 success; 1 the input was fine but the job failed (an identification that did
//! not converge: its result is still printed); 2 bad input (a flag, a file: the message names
//! it); 3 output could not be written (stdout, an output file, a report, a session); 4 the
//! machine is in the way and a later try may succeed (`run`: a read-only or full state
//! directory; systemd restarts it, unlike 2). When a run fails for several reasons, the
//! highest status wins.
//!
//! The output goes to stdout whole, before any error message goes to stderr. A failed write
//! to stdout is an error (status 3, the message names stdout), except a closed pipe
//! (`cellwatch identify ... | head -1`): as with other Unix tools, the run then ends quietly,
//! with the status of the job itself (0 when it succeeded).
//!
//! The long-running command (`run`) logs through `tracing` to stderr: one plain line
//! per record, no colours, `--log-level` or else `RUST_LOG` (default `info`). The line starts
//! with its UTC time and level; when stderr is the journal (`JOURNAL_STREAM` names it, as
//! systemd sets it) journald stamps the time itself, so the line starts with the syslog
//! priority prefix (`<4>` for a warning) that journald turns into the entry's priority.

use std::io::Write;
use std::process::ExitCode;

use cellwatch::cli::{self, progress::Progress, run::LogLevel, CliError, ErrorKind, Outcome};
use clap::{Parser, Subcommand};
use tracing_subscriber::fmt::{format::Writer, FmtContext, FormatEvent, FormatFields};
use tracing_subscriber::registry::LookupSpan;
use tracing_subscriber::EnvFilter;

#[derive(Parser)]
#[command(
    name = "cellwatch",
    version,
    about = "Camera-based identification and drift monitoring of a robotic workcell"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Identify the robot base (b_from_0) and tool offset (6_from_e) from a measurement log.
    Identify(cli::identify::IdentifyArgs),
    /// Calibrate from a session's images: base, tool and camera by one joint adjustment.
    Calibrate(cli::calibrate::CalibrateArgs),
    /// Render a complete session of the virtual cell, with truth.json.
    Simulate(cli::simulate::SimulateArgs),
    /// Write the measurement log of a synthetic cell with known truth.
    SimulateLog(cli::simulate_log::SimulateLogArgs),
    /// Detect markers and rig poses (camera_from_rig) in images.
    Detect(cli::detect::DetectArgs),
    /// The camera: intrinsics from images of a planar board.
    Camera(cli::camera::CameraArgs),
    /// Marker rigs: print a planar rig as SVG at exact millimetre scale.
    Rig(cli::rig::RigArgs),
    /// Record a session live: joints from the robot, frames from the camera, K frames per stop.
    Measure(cli::measure::MeasureArgs),
    /// The appliance: watch the cell's rigs and report drift over MQTT.
    Run(cli::run::RunArgs),
    /// Record frames of the config's camera as a recording `images:DIR` plays back.
    Record(cli::record::RecordArgs),
    /// Aim and focus the camera: per rig every second, markers seen, their size, edge
    /// sharpness and position std; the live view when [web] is configured. No MQTT, no store.
    Aim(cli::aim::AimArgs),
    /// Validate a config file and print what it resolved to (exit 2 when it is not valid).
    CheckConfig(cli::check_config::CheckConfigArgs),
}

/// The exit status of each kind of error (see the module docs).
fn exit_status(kind: ErrorKind) -> u8 {
    match kind {
        ErrorKind::Failed => 1,
        ErrorKind::BadInput => 2,
        ErrorKind::Output => 3,
        ErrorKind::Environment => 4,
    }
}

fn main() -> ExitCode {
    let args = match Cli::try_parse() {
        Ok(args) => args,
        // A usage error: clap's message on stderr, status 2.
        Err(e) if e.use_stderr() => e.exit(),
        // --help or --version: their text is the output, and a failed write is an error.
        Err(e) => {
            return match e.print() {
                Ok(()) => ExitCode::SUCCESS,
                Err(io) if io.kind() == std::io::ErrorKind::BrokenPipe => ExitCode::SUCCESS,
                Err(io) => {
                    let e = CliError::Stdout(io);
                    let _ = writeln!(std::io::stderr(), "cellwatch: {e}");
                    ExitCode::from(exit_status(e.kind()))
                }
            }
        }
    };
    if let Command::Run(a) = &args.command {
        init_logs(a.log_level);
    }
    let progress = Progress::to_stderr();
    let result = match &args.command {
        Command::Identify(a) => cli::identify::run(a),
        Command::Calibrate(a) => cli::calibrate::run(a, &progress),
        Command::Simulate(a) => cli::simulate::run(a, &progress),
        Command::SimulateLog(a) => cli::simulate_log::run(a),
        Command::Detect(a) => cli::detect::run(a),
        Command::Camera(a) => cli::camera::run(a, &progress),
        Command::Rig(a) => cli::rig::run(a),
        Command::Measure(a) => cli::measure::run(a, &progress),
        Command::Run(a) => cli::run::run(a),
        Command::Record(a) => cli::record::run(a, &progress),
        Command::Aim(a) => cli::aim::run(a, &progress),
        Command::CheckConfig(a) => cli::check_config::run(a).map(Outcome::success),
    };
    let Outcome { stdout, mut errors } =
        result.unwrap_or_else(|e| Outcome::failed(String::new(), e));
    if !stdout.is_empty() {
        let mut out = std::io::stdout().lock();
        match out.write_all(stdout.as_bytes()).and_then(|()| out.flush()) {
            Ok(()) => {}
            // The reader has gone: nothing more is wanted, and that is not a failure.
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {}
            Err(e) => errors.push(CliError::Stdout(e)),
        }
    }
    let mut err = std::io::stderr().lock();
    for e in &errors {
        let _ = writeln!(err, "cellwatch: {e}");
    }
    let status = errors
        .iter()
        .map(|e| exit_status(e.kind()))
        .max()
        .unwrap_or(0);
    ExitCode::from(status)
}

/// The log filter: `--log-level`, else `RUST_LOG`, else `info`.
fn log_filter(level: Option<LogLevel>, rust_log: Option<&str>) -> Result<EnvFilter, String> {
    match (level, rust_log.map(str::trim).filter(|v| !v.is_empty())) {
        (Some(l), _) => Ok(EnvFilter::new(l.directive())),
        (None, Some(v)) => EnvFilter::try_new(v).map_err(|e| {
            format!("RUST_LOG={v:?} is not a log filter ({e}): give a level (error, warn, info, debug, trace) or --log-level")
        }),
        (None, None) => Ok(EnvFilter::new("info")),
    }
}

/// Whether stderr is the journal: `JOURNAL_STREAM` is `DEVICE:INODE` of the stream systemd
/// connected, and only counts while stderr is still that stream (not redirected by a child).
fn stderr_is_journal(journal_stream: Option<&str>) -> bool {
    use std::os::unix::fs::MetadataExt;
    let Some((dev, ino)) = journal_stream.and_then(|v| v.trim().split_once(':')) else {
        return false;
    };
    let (Ok(dev), Ok(ino)) = (dev.parse::<u64>(), ino.parse::<u64>()) else {
        return false;
    };
    std::fs::metadata("/proc/self/fd/2").is_ok_and(|m| m.dev() == dev && m.ino() == ino)
}

/// A journal line: the syslog priority prefix journald reads, the level, the message.
struct JournalLine;

impl<S, N> FormatEvent<S, N> for JournalLine
where
    S: tracing::Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
{
    fn format_event(
        &self,
        ctx: &FmtContext<'_, S, N>,
        mut writer: Writer<'_>,
        event: &tracing::Event<'_>,
    ) -> std::fmt::Result {
        let level = *event.metadata().level();
        let priority = match level {
            tracing::Level::ERROR => 3,
            tracing::Level::WARN => 4,
            tracing::Level::INFO => 6,
            _ => 7,
        };
        write!(writer, "<{priority}>{level} ")?;
        ctx.field_format().format_fields(writer.by_ref(), event)?;
        writeln!(writer)
    }
}

/// Installs the log subscriber of `run` (see the module docs).
fn init_logs(level: Option<LogLevel>) {
    let rust_log = std::env::var("RUST_LOG").ok();
    let filter = log_filter(level, rust_log.as_deref()).unwrap_or_else(|e| {
        let _ = writeln!(std::io::stderr(), "cellwatch: {e}; logging at info");
        EnvFilter::new("info")
    });
    let journal = stderr_is_journal(std::env::var("JOURNAL_STREAM").ok().as_deref());
    let logs = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(false)
        .with_target(false);
    let _ = if journal {
        logs.event_format(JournalLine).try_init()
    } else {
        logs.try_init()
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The filter's directives, in a fixed order (its `Display` order is its own).
    fn directives(f: EnvFilter) -> Vec<String> {
        let mut d: Vec<String> = f.to_string().split(',').map(str::to_string).collect();
        d.sort();
        d
    }

    #[test]
    fn the_flag_wins_over_rust_log_and_a_bad_rust_log_names_the_fix() {
        let f = log_filter(Some(LogLevel::Warn), Some("trace")).unwrap();
        assert_eq!(directives(f), ["warn"]);
        let f = log_filter(Some(LogLevel::Debug), None).unwrap();
        assert_eq!(directives(f), ["debug"]);
        let f = log_filter(None, Some("debug")).unwrap();
        assert_eq!(directives(f), ["debug"]);
        let f = log_filter(None, None).unwrap();
        assert_eq!(directives(f), ["info"]);
        let e = log_filter(None, Some("cellwatch=loud")).unwrap_err();
        assert!(e.contains("RUST_LOG") && e.contains("--log-level"), "{e}");
    }

    #[test]
    fn journal_stream_counts_only_for_the_stream_it_names() {
        assert!(!stderr_is_journal(None));
        assert!(!stderr_is_journal(Some("not-a-stream")));
        assert!(!stderr_is_journal(Some("1:1")));
    }
}
