//! `[monitor]` of the run config: the drift monitor's options, the frame loop's view checks
//! and the publish intervals.

use serde::Deserialize;
use toml::Spanned;

use super::{ConfigError, ConfigFile};
use crate::monitor::MonitorOptions;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawMonitor {
    pub(super) window_s: Option<Spanned<f64>>,
    pub(super) min_views: Option<Spanned<f64>>,
    pub(super) persist_s: Option<Spanned<f64>>,
    pub(super) missing_after_s: Option<Spanned<f64>>,
    pub(super) hysteresis: Option<Spanned<f64>>,
    pub(super) establish_s: Option<Spanned<f64>>,
    pub(super) camera_threshold_mm: Option<Spanned<f64>>,
    pub(super) camera_threshold_deg: Option<Spanned<f64>>,
    pub(super) max_rig_rms_px: Option<Spanned<f64>>,
    pub(super) max_view_sigma_mm: Option<Spanned<f64>>,
    pub(super) min_marker_contrast: Option<Spanned<f64>>,
    pub(super) state_interval_s: Option<Spanned<f64>>,
    pub(super) stats_interval_s: Option<Spanned<f64>>,
}

/// `[monitor]`: the monitor's options and the loop's view checks and intervals.
pub(super) struct MonitorSection {
    pub(super) options: MonitorOptions,
    pub(super) max_rig_rms_px: f64,
    pub(super) max_view_sigma_mm: f64,
    pub(super) min_marker_contrast: f64,
    pub(super) state_interval_s: f64,
    pub(super) stats_interval_s: f64,
}

/// Default of `[monitor] max_view_sigma_mm`.
pub const DEFAULT_MAX_VIEW_SIGMA_MM: f64 = 5.0;

/// Default of `[monitor] min_marker_contrast`, grey levels: a printed marker in a lit cell
/// shows 150-200; at 20 (a light dimmed to a tenth) the demo's pallet read 2.6 mm moved.
pub const DEFAULT_MIN_MARKER_CONTRAST: f64 = 40.0;

pub(super) fn monitor(
    cfg: &ConfigFile,
    raw: Option<&RawMonitor>,
) -> Result<MonitorSection, ConfigError> {
    let d = MonitorOptions::default();
    let Some(r) = raw else {
        return Ok(MonitorSection {
            options: d,
            max_rig_rms_px: 1.0,
            max_view_sigma_mm: DEFAULT_MAX_VIEW_SIGMA_MM,
            min_marker_contrast: DEFAULT_MIN_MARKER_CONTRAST,
            state_interval_s: 10.0,
            stats_interval_s: 10.0,
        });
    };
    let get = |v: &Option<Spanned<f64>>, key: &str, default: f64, min: f64, max: f64| match v {
        None => Ok(default),
        Some(s) => crate::limits::finite_in(*s.get_ref(), min, max).map_err(|e| {
            cfg.key_error_at(&format!("[monitor] {key}"), s.span().start, e.to_string())
        }),
    };
    let o = MonitorOptions {
        window_s: get(&r.window_s, "window_s", d.window_s, 0.05, 60.0)?,
        min_views: match &r.min_views {
            None => d.min_views,
            Some(s) => {
                let max = crate::monitor::window::WINDOW_CAPACITY;
                // A float, so a wrong value (2.5) is named with its key as the others are.
                let v = *s.get_ref();
                Some(v)
                    .filter(|v| v.fract() == 0.0 && (1.0..=max as f64).contains(v))
                    .map(|v| v as usize)
                    .ok_or_else(|| {
                        cfg.key_error_at(
                            "[monitor] min_views",
                            s.span().start,
                            format!("{} must be a whole number in 1..={max}", s.get_ref()),
                        )
                    })?
            }
        },
        persist_s: get(&r.persist_s, "persist_s", d.persist_s, 0.0, 3600.0)?.max(1e-6),
        missing_after_s: get(
            &r.missing_after_s,
            "missing_after_s",
            d.missing_after_s,
            0.1,
            86_400.0,
        )?,
        hysteresis: get(&r.hysteresis, "hysteresis", d.hysteresis, 0.05, 1.0)?,
        establish_s: get(&r.establish_s, "establish_s", d.establish_s, 0.05, 3600.0)?,
        camera_threshold_mm: get(
            &r.camera_threshold_mm,
            "camera_threshold_mm",
            d.camera_threshold_mm,
            1e-3,
            1000.0,
        )?,
        camera_threshold_deg: get(
            &r.camera_threshold_deg,
            "camera_threshold_deg",
            d.camera_threshold_deg,
            1e-3,
            90.0,
        )?,
    };
    Ok(MonitorSection {
        options: o,
        max_rig_rms_px: get(&r.max_rig_rms_px, "max_rig_rms_px", 1.0, 0.01, 100.0)?,
        max_view_sigma_mm: get(
            &r.max_view_sigma_mm,
            "max_view_sigma_mm",
            DEFAULT_MAX_VIEW_SIGMA_MM,
            0.01,
            1000.0,
        )?,
        min_marker_contrast: get(
            &r.min_marker_contrast,
            "min_marker_contrast",
            DEFAULT_MIN_MARKER_CONTRAST,
            0.0,
            255.0,
        )?,
        state_interval_s: get(&r.state_interval_s, "state_interval_s", 10.0, 0.1, 86_400.0)?,
        stats_interval_s: get(&r.stats_interval_s, "stats_interval_s", 10.0, 0.1, 86_400.0)?,
    })
}
