//! Running as a service: systemd's notify protocol and the stop signals, for `cellwatch run`.
//!
//! - `READY=1` once the first frame has been processed (not merely when the process starts,
//!   so `systemctl start` returns when the box really watches);
//! - `WATCHDOG=1` only while frames are being processed: the frame loop calls
//!   [`Service::frame_processed`], and the ping goes out at most every half watchdog interval
//!   (`WatchdogSec=`), so a stalled loop is restarted by systemd;
//! - `STATUS=` in words ("watching 3 components at 10.0 fps", "camera fault: ...");
//! - `STOPPING=1` on a clean stop. SIGTERM and SIGINT set a flag the loop checks
//!   ([`StopSignal`]), so it can publish `offline` and exit 0.
//!
//! Without `NOTIFY_SOCKET` (not under systemd) every call is a no-op.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use sd_notify::NotifyState;

/// The service manager's side of the appliance.
#[derive(Debug)]
pub struct Service {
    watchdog: Option<Duration>,
    last_ping: Option<Instant>,
    ready: bool,
    last_status: String,
}

impl Default for Service {
    fn default() -> Self {
        Service::from_env()
    }
}

impl Service {
    /// Reads `NOTIFY_SOCKET` and `WATCHDOG_USEC` from the environment systemd gives.
    pub fn from_env() -> Service {
        Service {
            watchdog: sd_notify::watchdog_enabled(),
            last_ping: None,
            ready: false,
            last_status: String::new(),
        }
    }

    /// The watchdog interval systemd asked for, if any.
    pub fn watchdog_interval(&self) -> Option<Duration> {
        self.watchdog
    }

    /// Called after each processed frame: the first call says READY=1, later ones keep the
    /// watchdog fed.
    pub fn frame_processed(&mut self, now: Instant) {
        if !self.ready {
            self.ready = true;
            let _ = sd_notify::notify(&[NotifyState::Ready]);
        }
        if let Some(interval) = self.watchdog {
            if self
                .last_ping
                .is_none_or(|t| now.duration_since(t) >= interval / 2)
            {
                self.last_ping = Some(now);
                let _ = sd_notify::notify(&[NotifyState::Watchdog]);
            }
        }
    }

    /// Says what the box is doing, in words (sent only when it changes).
    pub fn status(&mut self, text: &str) {
        if text != self.last_status {
            self.last_status = text.to_string();
            let _ = sd_notify::notify(&[NotifyState::Status(text)]);
        }
    }

    /// Says the service is stopping.
    pub fn stopping(&mut self) {
        let _ = sd_notify::notify(&[NotifyState::Stopping]);
    }
}

/// Set once SIGTERM, SIGINT or SIGHUP has arrived: each is a clean stop (a hang-up is the
/// terminal `run` was started from going away; cellwatch reads its config only at start, so
/// there is nothing to reload).
#[derive(Debug, Clone)]
pub struct StopSignal(Arc<AtomicBool>);

impl StopSignal {
    /// Registers the handlers for SIGTERM, SIGINT and SIGHUP.
    pub fn install() -> std::io::Result<StopSignal> {
        let flag = Arc::new(AtomicBool::new(false));
        signal_hook::flag::register(signal_hook::consts::SIGTERM, flag.clone())?;
        signal_hook::flag::register(signal_hook::consts::SIGINT, flag.clone())?;
        signal_hook::flag::register(signal_hook::consts::SIGHUP, flag.clone())?;
        Ok(StopSignal(flag))
    }

    /// A flag no signal sets (tests, and callers that stop by other means).
    pub fn never() -> StopSignal {
        StopSignal(Arc::new(AtomicBool::new(false)))
    }

    pub fn requested(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// Requests a stop as a signal would.
    pub fn request(&self) {
        self.0.store(true, Ordering::Relaxed);
    }
}
