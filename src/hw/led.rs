//! The LED's blink patterns and the blinker that plays one on a [`Led`]. Pure apart from the
//! `Led` it is handed: time comes in as ms on the caller's monotonic clock.
//!
//! Each [`Indication`] has one [`Pattern`]: on/off durations in ms, starting with on,
//! repeating. Every pattern repeats within 3 s (a person looking at the box for 3 s sees a
//! whole period) and no two look alike (`tests`):
//!
//! | indication | pattern (ms) | looks like |
//! |---|---|---|
//! | running | on 100, off 1900 | a short heartbeat every 2 s |
//! | alarm | on 250, off 250 | fast even blinking |
//! | recalibrating | on 1000, off 1000 | slow even blinking |
//! | fault | on 150, off 150, on 150, off 150, on 150, off 1250 | three quick flashes, pause |
//! | recalibration succeeded | on 1900, off 100 | on, with a short dip every 2 s |
//! | recalibration failed | on 150, off 150, on 150, off 1550 | two quick flashes, pause |
//!
//! Which indication is shown when (and for how long a success or failure stays up) is the
//! caller's business. Must not touch: GPIO (`gpiocdev.rs`), clocks, the button.

use super::{HwError, Led};

/// What the LED tells a person standing at the cell (the appliance core decides which).
pub use crate::appliance::Indication;

impl Indication {
    /// Every indication, for documentation and tests.
    pub const ALL: [Indication; 6] = [
        Indication::Running,
        Indication::Alarm,
        Indication::Recalibrating,
        Indication::Fault,
        Indication::RecalibrationSucceeded,
        Indication::RecalibrationFailed,
    ];

    /// The indication's blink pattern.
    pub fn pattern(self) -> Pattern {
        let phases_ms: &'static [u32] = match self {
            Indication::Running => &[100, 1900],
            Indication::Alarm => &[250, 250],
            Indication::Recalibrating => &[1000, 1000],
            Indication::Fault => &[150, 150, 150, 150, 150, 1250],
            Indication::RecalibrationSucceeded => &[1900, 100],
            Indication::RecalibrationFailed => &[150, 150, 150, 1550],
        };
        Pattern { phases_ms }
    }

    /// The name used in docs and logs (snake case).
    pub fn name(self) -> &'static str {
        match self {
            Indication::Running => "running",
            Indication::Alarm => "alarm",
            Indication::Recalibrating => "recalibrating",
            Indication::Fault => "fault",
            Indication::RecalibrationSucceeded => "recalibration_succeeded",
            Indication::RecalibrationFailed => "recalibration_failed",
        }
    }
}

/// A repeating blink pattern: durations in ms, alternately on and off, starting with on. An
/// even number of phases, each more than 0 ms (the indications' patterns are fixed here).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pattern {
    phases_ms: &'static [u32],
}

impl Pattern {
    /// The durations, ms: on, off, on, off, ...
    pub fn phases_ms(&self) -> &'static [u32] {
        self.phases_ms
    }

    /// One period, ms.
    pub fn period_ms(&self) -> u64 {
        self.phases_ms.iter().map(|&d| u64::from(d)).sum()
    }

    /// Whether the LED is on `t_ms` after the pattern started.
    pub fn level_at(&self, t_ms: u64) -> bool {
        let period = self.period_ms();
        if period == 0 {
            return false;
        }
        let mut t = t_ms % period;
        for (i, &d) in self.phases_ms.iter().enumerate() {
            let d = u64::from(d);
            if t < d {
                return i % 2 == 0;
            }
            t -= d;
        }
        false
    }

    /// The ms from `t_ms` to the next change of level (the time a caller may wait before the
    /// next [`Blinker::tick`] without missing a change).
    pub fn ms_to_next_change(&self, t_ms: u64) -> u64 {
        let period = self.period_ms();
        if period == 0 {
            return u64::MAX;
        }
        let mut t = t_ms % period;
        for &d in self.phases_ms {
            let d = u64::from(d);
            if t < d {
                return d - t;
            }
            t -= d;
        }
        1
    }
}

/// Plays an indication's pattern on a LED: [`Blinker::show`] picks what to show (restarting
/// the pattern when it changes), [`Blinker::tick`] writes the level due now, and only when it
/// differs from the one last written, so a caller may tick as often as it likes.
#[derive(Debug, Clone)]
pub struct Blinker {
    indication: Indication,
    started_ms: u64,
    written: Option<bool>,
}

impl Blinker {
    /// A blinker showing `indication` from `now_ms`.
    pub fn new(indication: Indication, now_ms: u64) -> Self {
        Blinker {
            indication,
            started_ms: now_ms,
            written: None,
        }
    }

    /// What is shown.
    pub fn indication(&self) -> Indication {
        self.indication
    }

    /// Shows `indication` from `now_ms` on; the same indication again changes nothing (its
    /// pattern goes on where it is).
    pub fn show(&mut self, indication: Indication, now_ms: u64) {
        if indication != self.indication {
            self.indication = indication;
            self.started_ms = now_ms;
        }
    }

    /// The level due at `now_ms`.
    pub fn level_at(&self, now_ms: u64) -> bool {
        self.indication
            .pattern()
            .level_at(now_ms.saturating_sub(self.started_ms))
    }

    /// Writes the level due at `now_ms` to `led` when it differs from the last one written.
    /// A failed write is retried at the next tick.
    pub fn tick(&mut self, led: &mut dyn Led, now_ms: u64) -> Result<(), HwError> {
        let level = self.level_at(now_ms);
        if self.written != Some(level) {
            self.written = None;
            led.set(level)?;
            self.written = Some(level);
        }
        Ok(())
    }

    /// ms from `now_ms` until the level changes next.
    pub fn ms_to_next_change(&self, now_ms: u64) -> u64 {
        self.indication
            .pattern()
            .ms_to_next_change(now_ms.saturating_sub(self.started_ms))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hw::fake::FakeLed;

    /// The pattern sampled every 10 ms over one period of 3 s.
    fn trace(p: Pattern) -> Vec<bool> {
        (0..300).map(|i| p.level_at(i * 10)).collect()
    }

    #[test]
    fn every_pattern_is_well_formed_repeats_within_3_s_and_starts_on() {
        for ind in Indication::ALL {
            let p = ind.pattern();
            assert!(p.phases_ms().len() % 2 == 0, "{}", ind.name());
            assert!(p.phases_ms().iter().all(|&d| d > 0), "{}", ind.name());
            assert!(p.period_ms() <= 3000, "{}", ind.name());
            assert!(p.level_at(0), "{}", ind.name());
            // It is both on and off at some point: a blink, not a steady light.
            let t = trace(p);
            assert!(t.contains(&true) && t.contains(&false), "{}", ind.name());
        }
    }

    #[test]
    fn no_two_indications_look_alike() {
        // Compared over 6 s (a common multiple of the periods) at every phase offset: two
        // patterns that look alike would match at some shift.
        let look = |p: Pattern, shift: u64| -> Vec<bool> {
            (0..600).map(|i| p.level_at(shift + i * 10)).collect()
        };
        for (i, a) in Indication::ALL.iter().enumerate() {
            for b in &Indication::ALL[i + 1..] {
                let tb = look(b.pattern(), 0);
                for shift in (0..a.pattern().period_ms()).step_by(10) {
                    assert_ne!(look(a.pattern(), shift), tb, "{} vs {}", a.name(), b.name());
                }
            }
        }
    }

    #[test]
    fn levels_follow_the_phases() {
        let p = Indication::Fault.pattern();
        let on: Vec<u64> = [0, 149, 300, 449, 600, 749, 2000]
            .into_iter()
            .filter(|&t| p.level_at(t))
            .collect();
        assert_eq!(on, vec![0, 149, 300, 449, 600, 749, 2000]);
        for t in [150, 299, 450, 599, 750, 1999] {
            assert!(!p.level_at(t), "{t}");
        }
        let r = Indication::Running.pattern();
        assert!(r.level_at(99) && !r.level_at(100) && !r.level_at(1999) && r.level_at(2000));
        assert_eq!(r.ms_to_next_change(0), 100);
        assert_eq!(r.ms_to_next_change(150), 1850);
        assert_eq!(r.ms_to_next_change(1999), 1);
        // Far in the future: no overflow, still periodic.
        assert!(r.level_at(u64::MAX - (u64::MAX % 2000)));
    }

    #[test]
    fn the_blinker_writes_only_changes_and_restarts_on_a_new_indication() {
        let mut led = FakeLed::new();
        let handle = led.handle();
        let mut b = Blinker::new(Indication::Alarm, 1000);
        for t in (1000..2000).step_by(10) {
            b.tick(&mut led, t).unwrap();
        }
        // 1 s of 250/250: on, off, on, off = 4 writes.
        assert_eq!(handle.writes(), vec![true, false, true, false]);
        b.show(Indication::Alarm, 1990); // the same: no restart
        b.tick(&mut led, 2000).unwrap();
        assert_eq!(handle.writes().len(), 5);
        b.show(Indication::Running, 2100);
        b.tick(&mut led, 2100).unwrap();
        assert!(handle.is_on());
        b.tick(&mut led, 2200).unwrap();
        assert!(!handle.is_on());
        assert_eq!(b.ms_to_next_change(2200), 1900);
    }

    #[test]
    fn a_failed_write_is_retried_at_the_next_tick() {
        let mut led = FakeLed::new();
        let handle = led.handle();
        let mut b = Blinker::new(Indication::RecalibrationSucceeded, 0);
        handle.fail(true);
        assert!(b.tick(&mut led, 0).is_err());
        handle.fail(false);
        b.tick(&mut led, 10).unwrap();
        assert_eq!(handle.writes(), vec![true]);
    }
}
