//! `cellwatch record --config FILE --out DIR --frames N`: writes N frames of the config's camera
//! source (`[camera]` of a run config: a V4L2 or libcamera camera, a scenario, images) as a
//! recording that `images:DIR` plays back with its own timing: `DIR/frame000000.png`, ... and
//! `DIR/timestamps.csv` (`frame,t_s`: seconds since the first frame; the frame time of a
//! scenario or a recording, the monotonic clock of a live camera). Each image and the
//! timestamps file go through the one atomic write; DIR must be empty or absent.
//!
//! Must not touch: detection, the monitor, MQTT.

use std::path::Path;
use std::time::Instant;

use crate::app::run::{open_source, RunError};
use crate::config::run::RunConfig;
use crate::store::atomic_file::write_atomically;
use crate::store::image_file::save_grey_png;
use crate::store::recording::TIMESTAMPS_FILE;

/// Records `frames` frames; returns how many were written (fewer when a finite source ends).
pub fn record(
    config: &RunConfig,
    out: &Path,
    frames: u64,
    log: &mut dyn FnMut(&str),
) -> Result<u64, RunError> {
    let setup = |m: String| RunError::Setup(format!("{}: {m}", out.display()));
    if out.exists() {
        let mut entries = std::fs::read_dir(out).map_err(|e| setup(e.to_string()))?;
        if entries.next().is_some() {
            return Err(setup(
                "not empty: record into an empty or new directory".into(),
            ));
        }
    }
    std::fs::create_dir_all(out).map_err(|e| setup(e.to_string()))?;
    let mut source = open_source(config, &crate::capture::sim::SharedJoints::new())
        .map_err(|e| RunError::Setup(e.to_string()))?;
    let live = config.camera.source().is_live();
    let fps = config.camera.fps();
    let started = Instant::now();
    let mut times = String::from("frame,t_s\n");
    let mut written = 0u64;
    while written < frames {
        let Some(frame) = source
            .next_frame()
            .map_err(|e| RunError::Setup(e.to_string()))?
        else {
            log("the source ended");
            break;
        };
        let t_s = if live {
            started.elapsed().as_secs_f64()
        } else {
            frame.index as f64 / fps
        };
        let name = format!("frame{written:06}.png");
        save_grey_png(&out.join(&name), &frame.image).map_err(RunError::Vision)?;
        times.push_str(&format!("{written},{t_s:.6}\n"));
        written += 1;
        if written % 50 == 0 {
            log(&format!("{written} frames"));
        }
    }
    write_atomically(&out.join(TIMESTAMPS_FILE), times.as_bytes())
        .map_err(|e| setup(e.to_string()))?;
    Ok(written)
}
