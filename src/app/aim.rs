//! `cellwatch aim`: the camera and the live view alone, for aiming and focusing at
//! commissioning. No MQTT and not the configured state directory: each frame goes through the
//! appliance's frame work and monitor on a scratch store (as `check-config --watch`), and
//! every second a block of lines says per rig how many markers were seen, their size in px,
//! how sharp their edges are (the 10-90 % rise across the marker's outer edge, px: smaller is
//! sharper; about 1 px is in focus) and how well the view fixes the rig's position
//! (`vision::uncertainty::pose_sigma`, mm), then per component what `check-config --watch`
//! says of it so far: the smallest move and turn its views can tell (`min_detectable`, once it
//! has had a reference for 10 s) against its thresholds.
//!
//! Must not touch: the configured state directory, the broker.

use std::time::Instant;

use crate::app::run::{open_source, FrameWork, LoopClock, RunError};
use crate::app::service::StopSignal;
use crate::app::watch_check::{scratch_appliance, seen_now, verdict, ComponentWatch, ScratchState};
use crate::capture::sim::SharedJoints;
use crate::config::run::RunConfig;
use crate::vision::uncertainty::pose_sigma;
use crate::vision::{CameraModel, FrameObservation, GreyImage, Rig, VisionError};
use crate::web::live::AimRow;

/// How often a block of lines is printed, s.
pub const REPORT_EVERY_S: f64 = 1.0;

#[derive(Debug, thiserror::Error)]
pub enum AimError {
    /// The config's camera or rigs do not make a pipeline: the user's input.
    #[error(transparent)]
    Vision(#[from] VisionError),
    /// The camera could not be opened, or failed.
    #[error("{0}")]
    Camera(String),
}

impl From<RunError> for AimError {
    fn from(e: RunError) -> Self {
        match e {
            RunError::Vision(v) => AimError::Vision(v),
            other => AimError::Camera(other.to_string()),
        }
    }
}

/// How aiming ended.
#[derive(Debug, Clone, PartialEq)]
pub struct AimSummary {
    pub frames: u64,
    pub ended: String,
}

/// The 10-90 % rise across a marker's outer edges, px: at the middle of each edge, the
/// intensity is sampled along the edge's normal from inside the black border to the quiet
/// zone outside, and the distance over which it climbs from 10 % to 90 % of the step is
/// taken; the median of the four edges. `None` when the step is too faint to measure (less
/// than 20 grey levels) or the edge leaves the image.
pub fn edge_rise_px(image: &GreyImage, corners: &[[f64; 2]; 4], cells: u32) -> Option<f64> {
    let centre = [
        corners.iter().map(|c| c[0]).sum::<f64>() / 4.0,
        corners.iter().map(|c| c[1]).sum::<f64>() / 4.0,
    ];
    let mut rises = [f64::NAN; 4];
    for (k, rise) in rises.iter_mut().enumerate() {
        let (a, b) = (corners[k], corners[(k + 1) % 4]);
        let length = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        if length < 4.0 {
            return None;
        }
        let mid = [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0];
        let mut n = [-(b[1] - a[1]) / length, (b[0] - a[0]) / length];
        if n[0] * (mid[0] - centre[0]) + n[1] * (mid[1] - centre[1]) < 0.0 {
            n = [-n[0], -n[1]];
        }
        // Within one border cell inside, and as far outside (the quiet zone).
        let reach = (0.8 * length / (cells as f64 + 2.0)).clamp(1.5, 8.0);
        const STEP: f64 = 0.25;
        let samples = (2.0 * reach / STEP) as usize + 1;
        let mut profile = [0.0f64; 65];
        let samples = samples.min(profile.len());
        for (i, p) in profile.iter_mut().take(samples).enumerate() {
            let t = -reach + i as f64 * STEP;
            *p = image.bilinear(mid[0] + t * n[0], mid[1] + t * n[1])?;
        }
        let profile = &profile[..samples];
        let low = profile[..3].iter().sum::<f64>() / 3.0;
        let high = profile[samples - 3..].iter().sum::<f64>() / 3.0;
        let step = high - low;
        if step < 20.0 {
            return None;
        }
        let crossing = |level: f64| {
            profile.windows(2).enumerate().find_map(|(i, w)| {
                (w[0] < level && w[1] >= level)
                    .then(|| (i as f64 + (level - w[0]) / (w[1] - w[0])) * STEP)
            })
        };
        let (t10, t90) = (crossing(low + 0.1 * step)?, crossing(low + 0.9 * step)?);
        *rise = (t90 - t10).max(0.0);
    }
    rises.sort_by(f64::total_cmp);
    Some((rises[1] + rises[2]) / 2.0)
}

/// One rig's sums over an interval.
#[derive(Debug, Clone, Default)]
struct RigSums {
    seen_frames: u64,
    markers: u64,
    side_px: (f64, u64),
    edge_px: (f64, u64),
    sigma_mm: (f64, u64),
}

fn mean((sum, n): (f64, u64)) -> Option<f64> {
    (n > 0).then(|| sum / n as f64)
}

fn add(
    sums: &mut [RigSums],
    camera: &CameraModel,
    rigs: &[Rig],
    image: &GreyImage,
    observation: &FrameObservation,
) {
    for (rig_index, (s, rig)) in sums.iter_mut().zip(rigs).enumerate() {
        let markers: Vec<_> = observation
            .markers
            .iter()
            .filter(|m| m.rig == Some(rig_index))
            .collect();
        if markers.is_empty() {
            continue;
        }
        s.seen_frames += 1;
        s.markers += markers.len() as u64;
        let mut edges = Vec::new();
        for m in &markers {
            let c = &m.corners_px;
            let side = (0..4)
                .map(|k| {
                    let (a, b) = (c[k], c[(k + 1) % 4]);
                    ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt()
                })
                .sum::<f64>()
                / 4.0;
            s.side_px.0 += side;
            s.side_px.1 += 1;
            if let Some(e) = edge_rise_px(image, c, rig.dictionary.cells()) {
                edges.push(e);
            }
        }
        if !edges.is_empty() {
            edges.sort_by(f64::total_cmp);
            s.edge_px.0 += edges[edges.len() / 2];
            s.edge_px.1 += 1;
        }
        if let Some(p) = observation.pose_of(rig_index) {
            if let Some(sigma) = pose_sigma(
                camera,
                &p.camera_from_rig,
                observation.correspondences_of(rig_index),
                p.rms_px,
            ) {
                s.sigma_mm.0 += sigma.position_mm;
                s.sigma_mm.1 += 1;
            }
        }
    }
}

fn rows(sums: &[RigSums], rigs: &[Rig], frames: u64) -> Vec<AimRow> {
    sums.iter()
        .zip(rigs)
        .map(|(s, rig)| AimRow {
            rig: rig.name.clone(),
            seen_frames: s.seen_frames,
            frames,
            markers: if s.seen_frames > 0 {
                s.markers as f64 / s.seen_frames as f64
            } else {
                0.0
            },
            marker_side_px: mean(s.side_px),
            edge_px: mean(s.edge_px),
            position_sigma_mm: mean(s.sigma_mm),
        })
        .collect()
}

/// The lines of one block.
pub fn block(rows: &[AimRow], elapsed_s: f64, frames: u64, span_s: f64) -> Vec<String> {
    let mut lines = vec![format!(
        "aim t {elapsed_s:.1} s: {frames} frames ({:.1} fps)",
        frames as f64 / span_s.max(1e-9)
    )];
    let opt = |v: Option<f64>, digits: usize, unit: &str| {
        v.map_or("-".to_string(), |v| format!("{v:.digits$} {unit}"))
    };
    for r in rows {
        if r.seen_frames == 0 {
            lines.push(format!("  {}: not seen", r.rig));
            continue;
        }
        lines.push(format!(
            "  {}: seen {}/{} frames, {:.1} markers, side {}, edge {}, position std {}",
            r.rig,
            r.seen_frames,
            r.frames,
            r.markers,
            opt(r.marker_side_px, 1, "px"),
            opt(r.edge_px, 2, "px"),
            opt(r.position_sigma_mm, 3, "mm"),
        ));
    }
    lines
}

/// Prints one block for the interval since `start` (and hands its rows to the view), then
/// starts the next interval.
fn report(
    line: &mut dyn FnMut(&str),
    live: Option<&crate::app::live_view::Live>,
    rigs: &[Rig],
    sums: &mut [RigSums],
    started: Instant,
    interval_frames: &mut u64,
    start: &mut Instant,
) {
    let rows = rows(sums, rigs, *interval_frames);
    for l in block(
        &rows,
        started.elapsed().as_secs_f64(),
        *interval_frames,
        start.elapsed().as_secs_f64(),
    ) {
        line(&l);
    }
    if let Some(l) = live {
        l.view.update_status(|s| s.aim = rows.clone());
    }
    sums.iter_mut().for_each(|s| *s = RigSums::default());
    *interval_frames = 0;
    *start = Instant::now();
}

/// Each component's verdict so far, as `check-config --watch` words it.
fn component_lines(
    config: &RunConfig,
    app: &crate::app::appliance::Appliance,
    views: &[usize],
    seconds: f64,
) -> Vec<String> {
    let monitor = app.core().monitor();
    config
        .components
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let watch = ComponentWatch {
                name: c.spec.name.clone(),
                threshold_mm: c.spec.threshold_mm,
                threshold_deg: c.spec.threshold_deg,
                views: views[i],
                state: monitor.state(i),
            };
            verdict(&watch, seconds).1
        })
        .collect()
}

/// Aims until a stop signal, the end of a finite source, or `max_frames` frames; `line`
/// takes each printed line (the CLI puts them on stderr as they come).
pub fn aim(
    config: &RunConfig,
    max_frames: Option<u64>,
    stop: &StopSignal,
    line: &mut dyn FnMut(&str),
) -> Result<AimSummary, AimError> {
    let mut work = FrameWork::new(config)?;
    let scratch = ScratchState::create("aim")?;
    let mut app = scratch_appliance(config, &scratch)?;
    let mut clock = LoopClock::new(config);
    let mut views = vec![0usize; config.components.len()];
    let live = match crate::app::live_view::start(config, "aim") {
        Ok(Some(live)) => {
            line(&format!("live view on {}", live.url()));
            Some(live)
        }
        Ok(None) => None,
        Err(e) => {
            line(&format!("{e}; aiming without the live view"));
            None
        }
    };
    // The frame work feeds the view as in `run`: the frame, the usable views and the states.
    if let Some(l) = &live {
        work.attach_live(l.view.clone());
    }
    if let Some(l) = &live {
        l.view.update_status(|s| s.state = "aiming".into());
    }
    let joints = SharedJoints::new();
    let mut source =
        open_source(config, &joints).map_err(|e| AimError::Camera(format!("camera: {e}")))?;
    line(&format!("camera opened: {}", source.opened()));
    clock.follow(&*source);
    let started = Instant::now();
    let (camera, rigs) = (*config.camera.model(), config.rig_list());
    let mut sums = vec![RigSums::default(); rigs.len()];
    let (mut frames, mut interval_frames) = (0u64, 0u64);
    let mut interval_start = Instant::now();
    let ended = loop {
        if stop.requested() {
            break "stopped by a signal".to_string();
        }
        if max_frames.is_some_and(|n| frames >= n) {
            break format!("{frames} frames (--frames)");
        }
        let t0 = Instant::now();
        let frame = match source.next_frame() {
            Ok(Some(f)) => f,
            Ok(None) => break "the source ended".to_string(),
            Err(e) if e.source_continues() => {
                line(&format!("bad frame: {e}"));
                continue;
            }
            Err(e) => return Err(AimError::Camera(format!("camera fault: {e}"))),
        };
        if let Some(l) = &live {
            l.view.note_capture_ms(t0.elapsed().as_secs_f64() * 1e3);
        }
        let now = clock.at_frame(frame.index);
        match work.frame(&mut app, &frame.image, now) {
            Ok(Ok(_)) => {}
            Ok(Err(e)) => {
                line(&format!("bad frame: {}: {e}", frame.origin));
                continue;
            }
            Err(e) => return Err(AimError::Camera(format!("the scratch store: {e}"))),
        }
        for (i, n) in views.iter_mut().enumerate() {
            if seen_now(&app, i, now.monitor_s) {
                *n += 1;
            }
        }
        let observation = work.pipeline().observation();
        frames += 1;
        interval_frames += 1;
        add(&mut sums, &camera, rigs, &frame.image, observation);
        if interval_start.elapsed().as_secs_f64() >= REPORT_EVERY_S {
            report(
                line,
                live.as_ref(),
                rigs,
                &mut sums,
                started,
                &mut interval_frames,
                &mut interval_start,
            );
            for l in component_lines(config, &app, &views, started.elapsed().as_secs_f64()) {
                line(&format!("  component {l}"));
            }
        }
    };
    if interval_frames > 0 {
        report(
            line,
            live.as_ref(),
            rigs,
            &mut sums,
            started,
            &mut interval_frames,
            &mut interval_start,
        );
        for l in component_lines(config, &app, &views, started.elapsed().as_secs_f64()) {
            line(&format!("  component {l}"));
        }
    }
    Ok(AimSummary { frames, ended })
}
