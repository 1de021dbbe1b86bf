//! `check-config FILE --watch S`: the configured camera watched for S seconds through the
//! appliance's own frame work and monitor, with a scratch store and no broker, to say per
//! component how small a move its views can tell against its thresholds, before the box is
//! left to watch on its own.
//!
//! Owns: the scratch state directory (made under the system's temp directory and removed
//! afterwards; the configured `state_dir` is never touched) and the verdicts in words.

use std::path::PathBuf;

use super::appliance::Appliance;
use super::run::{appliance_options, open_source, FrameWork, LoopClock, RunError};
use crate::capture::sim::SharedJoints;
use crate::config::run::RunConfig;
use crate::monitor::{ComponentState, MIN_DETECTABLE_RMS};

/// A threshold should stand this many times above the filtered noise (the rms of a
/// component's filtered offset while it stands still): below it, noise alone crosses the
/// threshold now and then.
pub const THRESHOLD_NOISE_MARGIN: f64 = 5.0;

/// What the watch found of one component.
#[derive(Debug, Clone)]
pub struct ComponentWatch {
    pub name: String,
    pub threshold_mm: f64,
    pub threshold_deg: f64,
    /// Frames in which the component's view was usable.
    pub views: usize,
    /// Its state at the end of the watch.
    pub state: Option<ComponentState>,
}

/// The whole watch.
#[derive(Debug, Clone)]
pub struct WatchReport {
    pub frames: usize,
    pub seconds: f64,
    pub components: Vec<ComponentWatch>,
}

/// A scratch state directory under the system's temp directory, removed when dropped: the
/// monitor's store for a watch that must leave the configured `state_dir` alone.
pub(crate) struct ScratchState(PathBuf);

impl ScratchState {
    /// A new, empty one named by `tag` and the process id.
    pub(crate) fn create(tag: &str) -> Result<ScratchState, RunError> {
        let scratch = ScratchState(
            std::env::temp_dir().join(format!("cellwatch-{tag}-{}", std::process::id())),
        );
        let _ = std::fs::remove_dir_all(&scratch.0);
        std::fs::create_dir_all(&scratch.0).map_err(|e| {
            RunError::Setup(format!(
                "a scratch state directory {}: {e}",
                scratch.0.display()
            ))
        })?;
        Ok(scratch)
    }

    pub(crate) fn path(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for ScratchState {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The appliance on a scratch store, with no broker and no periodic state renewals: the
/// monitor of a watch (`check-config --watch`, `aim`).
pub(crate) fn scratch_appliance(
    config: &RunConfig,
    scratch: &ScratchState,
) -> Result<Appliance, RunError> {
    let mut options = appliance_options(config);
    options.state_interval_s = 1e9;
    Ok(Appliance::open(scratch.path(), options, None, None)?)
}

/// Whether component `index`'s view in the frame at `monitor_s` was usable.
pub(crate) fn seen_now(app: &Appliance, index: usize, monitor_s: f64) -> bool {
    app.core()
        .monitor()
        .state(index)
        .is_some_and(|s| s.last_seen_s == Some(monitor_s))
}

/// Watches the configured camera for `seconds` on the monitor's clock (a rendered cell's or a
/// recording's own timing, a live camera's monotonic clock).
pub fn watch(config: &RunConfig, seconds: f64) -> Result<WatchReport, RunError> {
    let scratch = ScratchState::create("check-config")?;
    let mut app = scratch_appliance(config, &scratch)?;
    let mut work = FrameWork::new(config)?;
    let camera = |e: crate::capture::CaptureError| RunError::Setup(format!("the camera: {e}"));
    let mut source = open_source(config, &SharedJoints::new()).map_err(camera)?;
    let mut clock = LoopClock::new(config);
    clock.follow(&*source);
    let mut views = vec![0usize; config.components.len()];
    let (mut frames, mut elapsed_s) = (0usize, 0.0);
    while elapsed_s < seconds {
        let Some(frame) = source.next_frame().map_err(camera)? else {
            break; // a finite source ended early: report what it showed
        };
        let now = clock.at_frame(frame.index);
        elapsed_s = now.monitor_s;
        if let Err(e) = work.frame(&mut app, &frame.image, now)? {
            return Err(RunError::Setup(format!("{}: {e}", frame.origin)));
        }
        frames += 1;
        for (i, n) in views.iter_mut().enumerate() {
            if seen_now(&app, i, now.monitor_s) {
                *n += 1;
            }
        }
    }
    let monitor = app.core().monitor();
    let components = config
        .components
        .iter()
        .enumerate()
        .map(|(i, c)| ComponentWatch {
            name: c.spec.name.clone(),
            threshold_mm: c.spec.threshold_mm,
            threshold_deg: c.spec.threshold_deg,
            views: views[i],
            state: monitor.state(i),
        })
        .collect();
    Ok(WatchReport {
        frames,
        seconds: elapsed_s,
        components,
    })
}

/// Whether a component's verdict is a warning, and the verdict in words.
pub fn verdict(c: &ComponentWatch, seconds: f64) -> (bool, String) {
    let Some(state) = c.state.filter(|_| c.views > 0) else {
        return (
            true,
            format!(
                "{}: no usable view in {seconds:.0} s: its rig was not found, or its views did \
                 not fix it well enough (max_view_sigma_mm, max_rig_rms_px); aim the camera at \
                 it, bring the camera closer or use a bigger rig, and check the rig's ids",
                c.name
            ),
        );
    };
    let noise = format!(
        "one view scatters {:.3} mm, {:.3} deg",
        state.noise_mm, state.noise_deg
    );
    if !state.has_reference {
        return (
            true,
            format!(
                "{}: no reference within {seconds:.0} s ({noise}): its views are not steady \
                 enough for threshold_mm = {} and threshold_deg = {}; raise them, or steady the \
                 view (a bigger rig, a closer camera, steadier light)",
                c.name, c.threshold_mm, c.threshold_deg
            ),
        );
    }
    let (Some(mm), Some(deg)) = (state.min_detectable_mm, state.min_detectable_deg) else {
        return (
            false,
            format!(
                "{}: referenced ({noise}); the smallest move it can tell is measured over its \
                 first 10 s with a reference: watch longer to see it",
                c.name
            ),
        );
    };
    let told = format!("it tells a move of {mm:.3} mm and a turn of {deg:.3} deg ({noise})");
    // min_detectable is MIN_DETECTABLE_RMS times the filtered noise.
    let wanted_mm = THRESHOLD_NOISE_MARGIN / MIN_DETECTABLE_RMS * mm;
    let wanted_deg = THRESHOLD_NOISE_MARGIN / MIN_DETECTABLE_RMS * deg;
    let mut short = Vec::new();
    if c.threshold_mm < wanted_mm {
        short.push(format!(
            "threshold_mm = {} is below {wanted_mm:.3} mm",
            c.threshold_mm
        ));
    }
    if c.threshold_deg < wanted_deg {
        short.push(format!(
            "threshold_deg = {} is below {wanted_deg:.3} deg",
            c.threshold_deg
        ));
    }
    let below_figure = c.threshold_mm < mm || c.threshold_deg < deg;
    if short.is_empty() {
        return (
            false,
            format!(
                "{}: ok: {told}; its thresholds stand {:.1}x and {:.1}x above that",
                c.name,
                c.threshold_mm / mm,
                c.threshold_deg / deg
            ),
        );
    }
    (
        true,
        format!(
            "{}: {told}; {} ({THRESHOLD_NOISE_MARGIN} x its filtered noise): {}; raise the \
             threshold to at least that, or steady its views (a bigger rig, a closer camera, a \
             longer [monitor] window_s or min_views)",
            c.name,
            short.join(", "),
            if below_figure {
                "below the smallest move it can tell, noise will raise false alarms"
            } else {
                "so close to the noise, an occasional false alarm is likely"
            }
        ),
    )
}
