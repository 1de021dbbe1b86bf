//! `cellwatch rig print --rigs FILE [--board NAME] --out FILE.svg`: the printable SVG of a
//! planar rig at exact millimetre scale (see `vision::svg`).
//!
//! `cellwatch rig new --rigs FILE --name NAME [--dictionary D] [--first-id N] grid|three-face
//! ...`: designs a rig (a planar grid, or three faces of a cube for the flange) and appends it
//! to the rigs file (created when missing), keeping what the file holds; a name or a marker id
//! another rig of the file already uses is refused.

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
    /// Design a rig and append it to a rigs file.
    New(NewArgs),
}

#[derive(Debug, Args)]
pub struct NewArgs {
    /// The rigs file to add the rig to (created when missing).
    #[arg(long)]
    pub rigs: PathBuf,
    /// The new rig's name (letters, digits, '-' and '_').
    #[arg(long)]
    pub name: String,
    /// The ArUco dictionary of its markers.
    #[arg(long, default_value = "DICT_6X6_250")]
    pub dictionary: String,
    /// The first marker id (default: the one after the largest the file uses in this
    /// dictionary).
    #[arg(long)]
    pub first_id: Option<u32>,
    #[command(subcommand)]
    pub shape: RigShape,
}

#[derive(Debug, Subcommand)]
pub enum RigShape {
    /// A planar grid of COLS x ROWS square markers (a component's or the world's rig).
    Grid {
        #[arg(long)]
        cols: u32,
        #[arg(long)]
        rows: u32,
        /// Marker side, mm.
        #[arg(long)]
        marker_mm: f64,
        /// White gap between neighbouring markers, mm.
        #[arg(long, default_value_t = 10.0)]
        gap_mm: f64,
    },
    /// Three faces of a cube meeting at a corner, a marker centred on each (a tool rig).
    ThreeFace {
        /// The cube's edge, mm.
        #[arg(long)]
        edge_mm: f64,
        /// Marker side, mm (at most the edge).
        #[arg(long)]
        marker_mm: f64,
    },
}

/// Most markers a side of a grid takes.
pub const MAX_GRID_SIDE: u32 = 32;
/// Marker sides `rig new` takes, mm: smaller is not printable sharply enough, larger is no
/// sheet.
pub const MARKER_MM: (f64, f64) = (5.0, 2000.0);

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
        RigCommand::New(n) => new_rig(n).map(Outcome::success),
    }
}

fn new_rig(args: &NewArgs) -> Result<String, CliError> {
    use crate::vision::rig::{rigs_from_toml_str, rigs_to_toml, Rig};
    let usage = |m: String| CliError::Usage(m);
    let name = args.name.trim();
    if name.is_empty()
        || name.len() > 64
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        return Err(usage(format!(
            "--name '{}': 1 to 64 letters, digits, '-' or '_'",
            args.name.escape_debug()
        )));
    }
    let dictionary = crate::vision::DictionaryKind::from_name(&args.dictionary)
        .map_err(|e| usage(format!("--dictionary: {e}")))?;
    let mm = |flag: &str, v: f64, (lo, hi): (f64, f64)| {
        crate::limits::finite_in(v, lo, hi).map_err(|e| usage(format!("{flag} {e}")))
    };
    let (text, existing) = match crate::store::read_file::read_text(&args.rigs) {
        Ok(text) => {
            let rigs = rigs_from_toml_str(&text, &args.rigs)?;
            (text, rigs)
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => (String::new(), Vec::new()),
        Err(source) => {
            return Err(crate::vision::VisionError::Io {
                path: args.rigs.clone(),
                source,
            }
            .into())
        }
    };
    let first_id = args.first_id.unwrap_or_else(|| {
        existing
            .iter()
            .filter(|r| r.dictionary.opencv_id == dictionary.opencv_id)
            .flat_map(|r| r.markers.iter().map(|m| m.id + 1))
            .max()
            .unwrap_or(0)
    });
    let (rig, size) = match &args.shape {
        RigShape::Grid {
            cols,
            rows,
            marker_mm,
            gap_mm,
        } => {
            for (flag, n) in [("--cols", cols), ("--rows", rows)] {
                if !(1..=MAX_GRID_SIDE).contains(n) {
                    return Err(usage(format!("{flag} {n}: 1 to {MAX_GRID_SIDE}")));
                }
            }
            let marker = mm("--marker-mm", *marker_mm, MARKER_MM)?;
            let gap = mm("--gap-mm", *gap_mm, (0.0, 1000.0))?;
            let w = *cols as f64 * marker + (*cols as f64 - 1.0) * gap;
            let h = *rows as f64 * marker + (*rows as f64 - 1.0) * gap;
            let rig = Rig::planar_grid(name, dictionary, *cols, *rows, marker, gap, first_id);
            (
                rig,
                format!("{w} x {h} mm, {cols} x {rows} markers of {marker} mm, {gap} mm apart"),
            )
        }
        RigShape::ThreeFace { edge_mm, marker_mm } => {
            let edge = mm("--edge-mm", *edge_mm, MARKER_MM)?;
            let marker = mm("--marker-mm", *marker_mm, (MARKER_MM.0, edge))?;
            let rig = Rig::three_face(name, dictionary, edge, marker, first_id);
            (
                rig,
                format!("a {edge} mm cube's three faces, markers of {marker} mm"),
            )
        }
    };
    let rig = rig.map_err(|e| usage(format!("{e} (--first-id, --dictionary)")))?;
    let mut combined = text.clone();
    if !combined.is_empty() && !combined.ends_with("\n\n") {
        combined.push_str(if combined.ends_with('\n') {
            "\n"
        } else {
            "\n\n"
        });
    }
    combined.push_str(&rigs_to_toml(std::slice::from_ref(&rig)));
    // The whole file as it will be: a name or an id used twice is refused before writing.
    rigs_from_toml_str(&combined, &args.rigs)?;
    super::write_atomically(&args.rigs, combined.as_bytes())?;
    let ids = rig.markers.iter().map(|m| m.id);
    let (lo, hi) = (ids.clone().min().unwrap_or(0), ids.max().unwrap_or(0));
    let next = match &args.shape {
        RigShape::Grid { .. } => format!(
            "print it: cellwatch rig print --rigs {} --board {name} --out {name}.svg (at 100 %)",
            args.rigs.display()
        ),
        RigShape::ThreeFace { .. } => format!(
            "mount it: marker {lo} centred on the top face (+z, its top edge towards +y), {} on \
             the +x face and {hi} on the +y face (their top edges up, towards +z)",
            lo + 1
        ),
    };
    Ok(format!(
        "added rig {name} to {}: ids {lo}..{hi} of {}, {size}\n{next}\n",
        args.rigs.display(),
        dictionary.name,
    ))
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
