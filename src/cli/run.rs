//! `cellwatch run --config FILE [--exit-at-end] [--log-level L]`: the appliance
//! (`crate::app::run`). Its log goes through `tracing` to standard error, one line per record
//! (`main` sets the format: journald stamps the time itself); the summary is the output.

use std::path::PathBuf;

use clap::{Args, ValueEnum};

use super::{CliError, Outcome};
use crate::app::run;
use crate::app::service::StopSignal;
use crate::config::run::RunConfig;

#[derive(Debug, Args)]
pub struct RunArgs {
    /// The appliance config (TOML; see the README's `cellwatch run` section).
    #[arg(long)]
    pub config: PathBuf,
    /// Exit 0 once a finite source (images:, a sim: scenario with a duration) is exhausted and
    /// every message has been published.
    #[arg(long)]
    pub exit_at_end: bool,
    /// The least severe log records shown on stderr; without it RUST_LOG, else info.
    #[arg(long, value_enum)]
    pub log_level: Option<LogLevel>,
}

/// The least severe log records shown (`--log-level`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogLevel {
    Error,
    Warn,
    Info,
    Debug,
    Trace,
}

impl LogLevel {
    /// The level's name as a `RUST_LOG` directive spells it.
    pub fn directive(self) -> &'static str {
        match self {
            LogLevel::Error => "error",
            LogLevel::Warn => "warn",
            LogLevel::Info => "info",
            LogLevel::Debug => "debug",
            LogLevel::Trace => "trace",
        }
    }
}

pub fn run(args: &RunArgs) -> Result<Outcome, CliError> {
    let config = RunConfig::from_file(&args.config)?;
    let stop = StopSignal::install()
        .map_err(|e| CliError::Failed(format!("cannot install the signal handlers: {e}")))?;
    let summary = run::run(&config, args.exit_at_end, &stop)?;
    if summary.unsent > 0 {
        // A script that waits for `--exit-at-end` must not take it for delivered.
        return Err(CliError::Failed(summary.to_string().trim_end().to_string()));
    }
    Ok(Outcome::success(summary.to_string()))
}
