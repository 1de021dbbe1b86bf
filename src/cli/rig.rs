//! `cellwatch rig print --rigs FILE [--board NAME] --out FILE.svg`: the printable SVG of a
//! planar rig at exact millimetre scale (see `vision::svg`).

use std::path::PathBuf;

use clap::{Args, Subcommand};

use super::{CliError, Outcome};
use crate::vision::dictionary::MarkerPatterns;
use crate::vision::svg::planar_rig_svg;

#[derive(Debug, Args)]
pub struct RigArgs {
    #[command(subcommand)]
    pub command: RigCommand,
}

#[derive(Debug, Subcommand)]
pub enum RigCommand {
    /// Write the SVG of a planar rig for printing at 100 % scale.
    Print(PrintArgs),
}

#[derive(Debug, Args)]
pub struct PrintArgs {
    /// TOML file with [[board]] tables (a rigs file or session.toml).
    #[arg(long)]
    pub rigs: PathBuf,
    /// Name of the rig to print (default: the only rig of the file).
    #[arg(long)]
    pub board: Option<String>,
    /// Output SVG file (default: stdout).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// White margin around the markers, mm (0 to 1000).
    #[arg(long, default_value_t = 20.0, allow_hyphen_values = true)]
    pub margin_mm: f64,
}

/// Largest margin `rig print` accepts, mm: a metre of white on each side is beyond any sheet.
pub const MAX_MARGIN_MM: f64 = 1000.0;

pub fn run(args: &RigArgs) -> Result<Outcome, CliError> {
    match &args.command {
        RigCommand::Print(p) => print(p).map(Outcome::success),
    }
}

fn print(args: &PrintArgs) -> Result<String, CliError> {
    let margin_mm = crate::limits::finite_in(args.margin_mm, 0.0, MAX_MARGIN_MM)
        .map_err(|e| CliError::Usage(format!("--margin-mm {e}: give the white margin in mm")))?;
    let rigs = crate::store::rig_file::read(&args.rigs)?;
    let rig = match &args.board {
        Some(name) => rigs.iter().find(|r| &r.name == name).ok_or_else(|| {
            let names: Vec<&str> = rigs.iter().map(|r| r.name.as_str()).collect();
            CliError::Usage(format!(
                "{}: no rig named '{name}' (rigs: {})",
                args.rigs.display(),
                names.join(", ")
            ))
        })?,
        None if rigs.len() == 1 => &rigs[0],
        None => {
            return Err(CliError::Usage(format!(
                "{}: {} rigs; choose one with --board NAME",
                args.rigs.display(),
                rigs.len()
            )))
        }
    };
    let patterns =
        MarkerPatterns::for_markers(crate::vision::rig::marker_keys(std::slice::from_ref(rig)))?;
    let svg = planar_rig_svg(rig, &patterns, margin_mm)?;
    match &args.out {
        Some(path) => {
            super::write_atomically(path, svg.as_bytes())?;
            Ok(format!(
                "wrote {} ({} markers)\n",
                path.display(),
                rig.markers.len()
            ))
        }
        None => Ok(svg),
    }
}
