//! The live view's wiring for `run` and `aim`: the view's setup from the run config, the
//! server started on `[web] listen`, and the status (state, link, events, calibration)
//! refreshed from the appliance a few times a second, off the per-frame path.
//!
//! Must not touch: the appliance's decisions (read only), HTTP (`crate::web`).

use std::cell::Cell;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::app::appliance::Appliance;
use crate::config::run::RunConfig;
use crate::web::live::{CalibrationView, ComponentSetup, LiveView, Setup};
use crate::web::{WebOptions, WebServer};

/// How often the status is refreshed.
pub const STATUS_EVERY: Duration = Duration::from_millis(500);

/// The view and its server, while the job runs.
#[derive(Debug)]
pub struct Live {
    pub view: Arc<LiveView>,
    pub server: WebServer,
    last_refresh: Cell<Option<Instant>>,
    events_seen: Cell<u64>,
}

/// The view's fixed part from the config; `mode` is `run` or `aim`.
pub fn setup(config: &RunConfig, mode: &'static str) -> Setup {
    Setup {
        device_id: config.device_id.clone(),
        mode,
        camera: *config.camera.model(),
        rigs: config.rig_list().to_vec(),
        world_rig: config.world_rig,
        components: config
            .components
            .iter()
            .map(|c| ComponentSetup {
                name: c.spec.name.clone(),
                rig_index: c.rig_index,
                threshold_mm: c.spec.threshold_mm,
                threshold_deg: c.spec.threshold_deg,
            })
            .collect(),
        mqtt: mode == "run" && config.mqtt.is_some(),
    }
}

/// Starts the view when `[web]` is configured: `Ok(None)` without it, `Err` (a sentence for
/// the log) when the address cannot be listened on.
pub fn start(config: &RunConfig, mode: &'static str) -> Result<Option<Live>, String> {
    let Some(web) = &config.web else {
        return Ok(None);
    };
    let view = LiveView::new(setup(config, mode));
    let server = WebServer::start(
        WebOptions {
            listen: web.listen,
            token: web.token.as_ref().map(|(t, _)| t.clone()),
        },
        view.clone(),
    )
    .map_err(|e| e.to_string())?;
    Ok(Some(Live {
        view,
        server,
        last_refresh: Cell::new(None),
        events_seen: Cell::new(u64::MAX),
    }))
}

impl Live {
    /// The address to tell the user.
    pub fn url(&self) -> String {
        format!("http://{}/", self.server.local_addr())
    }

    /// Whether the status is due for a refresh (every [`STATUS_EVERY`]).
    fn due(&self) -> bool {
        let now = Instant::now();
        match self.last_refresh.get() {
            Some(t) if now.duration_since(t) < STATUS_EVERY => false,
            _ => {
                self.last_refresh.set(Some(now));
                true
            }
        }
    }

    /// The status from the appliance, when due; `dropped_frames` `None` keeps the last count.
    pub fn refresh(&self, app: &Appliance, dropped_frames: Option<u64>) {
        if !self.due() {
            return;
        }
        let core = app.core();
        let (state, reason) = core.state();
        let calibration = core.calibration().map(|c| CalibrationView {
            id: c.id.clone(),
            ts: c.ts.clone(),
            source: c.source.clone(),
            base: c.result.get("base").cloned(),
            tool: c.result.get("tool").cloned(),
        });
        let raised = app.events_raised();
        let events = (raised != self.events_seen.get())
            .then(|| app.recent_events().map(str::to_string).collect::<Vec<_>>());
        self.events_seen.set(raised);
        self.view.update_status(|s| {
            s.state = state.to_string();
            s.reason = reason;
            s.mqtt_connected = core.is_connected();
            s.reconnects = core.reconnects();
            s.outbox = core.outbox_len();
            if let Some(d) = dropped_frames {
                s.dropped_frames = d;
            }
            s.events_total = raised;
            if let Some(events) = events {
                s.events = events;
            }
            s.calibration = calibration;
        });
    }
}
