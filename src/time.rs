//! Time, injected. Everything that waits, times out or measures how long something took asks a
//! [`Clock`] instead of reading the system clock itself, so the same code runs on the device's
//! monotonic clock, on a recording's frame clock (a recording replays with the same timing
//! however fast it is processed) and on a fake clock in tests (a 5 s silence passes in
//! microseconds, with no sleeps).
//!
//! Owns: the [`Clock`] trait and its three clocks, and [`Backoff`] (retry delays). A reading is a [`Duration`] since the clock's
//! own origin; clocks are monotonic (a reading is never smaller than an earlier one) and only
//! comparable with readings of the same clock. The pure core never holds a clock: it takes
//! `now` values (`protocol::measurement`). Must not touch: wall-clock dates (RFC 3339 stamps for
//! messages are the publisher's business), sleeping.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A monotonic clock. `Send + Sync` so one clock can be shared by the threads of a job.
pub trait Clock: Send + Sync + std::fmt::Debug {
    /// Time since this clock's origin; never less than an earlier reading.
    fn now(&self) -> Duration;
}

/// A clock shared by the parts of a job (the loop, the RTDE client, the MQTT connection).
pub type SharedClock = Arc<dyn Clock>;

/// The machine's monotonic clock (`Instant`), with its origin at creation.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    origin: Instant,
}

impl MonotonicClock {
    pub fn new() -> Self {
        MonotonicClock {
            origin: Instant::now(),
        }
    }

    /// A new monotonic clock behind an `Arc`.
    pub fn shared() -> SharedClock {
        Arc::new(Self::new())
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for MonotonicClock {
    fn now(&self) -> Duration {
        self.origin.elapsed()
    }
}

/// A recording's clock: frame index / fps. The reader of the recording advances it one frame at
/// a time ([`RecordingClock::advance_frame`]); it reads `index / fps` whatever the wall time.
#[derive(Debug)]
pub struct RecordingClock {
    fps: f64,
    frame: AtomicU64,
}

impl RecordingClock {
    /// A clock at frame 0. `fps` must be a positive, finite frame rate (the config layer
    /// validates it); anything else is treated as 1 fps rather than producing NaN times.
    pub fn new(fps: f64) -> Self {
        RecordingClock {
            fps: if fps.is_finite() && fps > 0.0 {
                fps
            } else {
                1.0
            },
            frame: AtomicU64::new(0),
        }
    }

    /// The frame the clock is at.
    pub fn frame(&self) -> u64 {
        self.frame.load(Ordering::Relaxed)
    }

    /// Moves to the next frame.
    pub fn advance_frame(&self) {
        self.frame.fetch_add(1, Ordering::Relaxed);
    }

    pub fn fps(&self) -> f64 {
        self.fps
    }
}

impl Clock for RecordingClock {
    fn now(&self) -> Duration {
        Duration::from_secs_f64(self.frame() as f64 / self.fps)
    }
}

/// A clock for tests: stands still until told to move.
#[derive(Debug, Default)]
pub struct FakeClock {
    nanos: AtomicU64,
}

impl FakeClock {
    pub fn new() -> Self {
        Self::default()
    }

    /// Moves the clock forward by `d`.
    pub fn advance(&self, d: Duration) {
        let n = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        self.nanos.fetch_add(n, Ordering::Relaxed);
    }

    /// Moves the clock to `t` if that is later than now (a clock never goes back).
    pub fn advance_to(&self, t: Duration) {
        let n = u64::try_from(t.as_nanos()).unwrap_or(u64::MAX);
        self.nanos.fetch_max(n, Ordering::Relaxed);
    }
}

impl Clock for FakeClock {
    fn now(&self) -> Duration {
        Duration::from_nanos(self.nanos.load(Ordering::Relaxed))
    }
}

/// Retry delays that double after each failure up to a ceiling and start over after a
/// success: the camera's reopening, the joint feed's, the MQTT link's reconnects.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Backoff {
    first: Duration,
    max: Duration,
    next: Duration,
}

impl Backoff {
    pub fn new(first: Duration, max: Duration) -> Self {
        Backoff {
            first,
            max,
            next: first,
        }
    }

    /// The delay before the coming retry (what a message says), without using it up.
    pub fn peek(&self) -> Duration {
        self.next
    }

    /// A failure: the delay to wait now; the one after is twice as long (up to the ceiling).
    pub fn failed(&mut self) -> Duration {
        let wait = self.next;
        self.next = (self.next * 2).min(self.max);
        wait
    }

    /// A success: the next failure waits the first delay again.
    pub fn succeeded(&mut self) {
        self.next = self.first;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_backoff_doubles_to_its_ceiling_and_starts_over_after_a_success() {
        let mut b = Backoff::new(Duration::from_secs(1), Duration::from_secs(30));
        let waits: Vec<u64> = (0..7).map(|_| b.failed().as_secs()).collect();
        assert_eq!(waits, [1, 2, 4, 8, 16, 30, 30]);
        b.succeeded();
        assert_eq!(b.peek(), Duration::from_secs(1));
    }

    #[test]
    fn a_recording_clock_reads_frame_index_over_fps() {
        let c = RecordingClock::new(20.0);
        assert_eq!(c.now(), Duration::ZERO);
        for _ in 0..30 {
            c.advance_frame();
        }
        assert_eq!(c.frame(), 30);
        assert_eq!(c.now(), Duration::from_millis(1500));
        assert_eq!(RecordingClock::new(f64::NAN).fps(), 1.0);
    }

    #[test]
    fn a_fake_clock_moves_only_forward_and_only_when_told() {
        let c = FakeClock::new();
        assert_eq!(c.now(), Duration::ZERO);
        c.advance(Duration::from_secs(3600));
        assert_eq!(c.now(), Duration::from_secs(3600));
        c.advance_to(Duration::from_secs(10));
        assert_eq!(c.now(), Duration::from_secs(3600), "never back");
        c.advance_to(Duration::from_secs(3601));
        assert_eq!(c.now(), Duration::from_secs(3601));
    }

    #[test]
    fn the_monotonic_clock_never_goes_back() {
        let c = MonotonicClock::new();
        let a = c.now();
        let b = c.now();
        assert!(b >= a);
    }
}
