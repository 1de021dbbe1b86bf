//! `cellwatch aim --config FILE [--frames N]`: the camera and the live view alone, for aiming
//! and focusing (`crate::app::aim`). Its per-second lines go to stderr as they come (like
//! `measure`'s progress); the summary is the output.

use std::path::PathBuf;

use clap::Args;

use super::progress::Progress;
use super::{CliError, Outcome};
use crate::app::aim::{aim, AimError};
use crate::app::service::StopSignal;
use crate::config::run::RunConfig;

#[derive(Debug, Args)]
pub struct AimArgs {
    /// A run config: its [camera], rigs and [web] are used; nothing is published or stored.
    #[arg(long)]
    pub config: PathBuf,
    /// Stop after this many frames (default: until SIGINT or SIGTERM, or the source's end).
    #[arg(long)]
    pub frames: Option<u64>,
}

pub fn run(args: &AimArgs, progress: &Progress) -> Result<Outcome, CliError> {
    let config = RunConfig::from_file(&args.config)?;
    let stop = StopSignal::install()
        .map_err(|e| CliError::Failed(format!("cannot install the signal handlers: {e}")))?;
    let summary =
        aim(&config, args.frames, &stop, &mut |l| progress.line(l)).map_err(|e| match e {
            AimError::Vision(v) => CliError::Vision(v),
            AimError::Camera(m) => CliError::Failed(m),
        })?;
    Ok(Outcome::success(format!(
        "aimed {} frames; {}\n",
        summary.frames, summary.ended
    )))
}
