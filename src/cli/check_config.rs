//! `cellwatch check-config FILE`: validates a config file the way the job that reads it would
//! (`run` when the file has a `device_id`, `measure` otherwise) and prints what it resolved
//! to: paths, robot, camera, rigs, joints, protocol, components, MQTT. Exit status 2 with the
//! error (file, line, key, fix) when it is not valid. Reads the files the config names; opens
//! no connection. With `--watch S` (run configs): also watches the configured camera for S
//! seconds (`app::watch_check`) and says per component the smallest move it can tell against
//! its thresholds.

use std::path::PathBuf;

use clap::Args;

use super::CliError;
use crate::config::run::RunConfig;
use crate::config::{ConfigFile, MeasureConfig};

#[derive(Debug, Args)]
pub struct CheckConfigArgs {
    /// The config file (TOML).
    pub file: PathBuf,
    /// Run configs: also watch the configured camera for this many seconds (no broker, no
    /// store) and say, per component, the smallest move its views can tell against its
    /// thresholds. 30 s shows it for a component referenced within its first 20 s.
    #[arg(long, value_name = "SECONDS")]
    pub watch: Option<f64>,
}

/// Whether the text is a `run` config: it names the box.
fn is_run_config(text: &str) -> bool {
    text.lines()
        .map(str::trim_start)
        .any(|l| l.starts_with("device_id") && l[9..].trim_start().starts_with('='))
}

pub fn run(args: &CheckConfigArgs) -> Result<String, CliError> {
    let file = ConfigFile::read(&args.file)?;
    if is_run_config(file.text()) {
        let config = RunConfig::from_file(&args.file)?;
        let watched = match args.watch {
            Some(seconds) => watch_text(&config, seconds)?,
            None => String::new(),
        };
        return Ok(format!(
            "{}{watched}ok: the run config is valid\n",
            config.describe()
        ));
    }
    if args.watch.is_some() {
        return Err(CliError::Usage(format!(
            "{}: --watch needs a run config (one with device_id): a measure config watches no \
             components",
            args.file.display()
        )));
    }
    let config = MeasureConfig::from_file(&args.file)?;
    Ok(format!("{config}ok: the config is valid\n"))
}

/// The watch's findings, a line per component (`warning:` where the verdict is one).
fn watch_text(config: &RunConfig, seconds: f64) -> Result<String, CliError> {
    if !(seconds.is_finite() && (1.0..=3600.0).contains(&seconds)) {
        return Err(CliError::Usage(format!(
            "--watch {seconds}: seconds, 1..3600"
        )));
    }
    let report = crate::app::watch_check::watch(config, seconds).map_err(|e| {
        if e.is_input_error() {
            CliError::Usage(format!("--watch: {e}"))
        } else {
            CliError::Run(e)
        }
    })?;
    let mut text = format!(
        "watched the camera for {:.1} s ({} frames):\n",
        report.seconds, report.frames
    );
    for c in &report.components {
        let (warning, line) = crate::app::watch_check::verdict(c, report.seconds);
        text.push_str(if warning { "warning: " } else { "  " });
        text.push_str(&line);
        text.push('\n');
    }
    Ok(text)
}
