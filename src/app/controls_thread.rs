//! The box's button and LED served on a thread of their own, every [`TICK_MS`], so neither
//! depends on how fast the run loop goes. The loop ticks once per frame: on a slow core, or a
//! box under load, a frame can take most of a second. A 3.3 s hold read at that rate from its
//! first pressed reading lasts only 2.5-3.3 s (a field recalibration asked for, an acknowledge
//! done instead), and a fault's three 150 ms flashes blur into one. Here the classifier
//! (`hw::press`) sees the level and the blinker (`hw::led`) writes the pattern every 10 ms; the
//! loop takes the finished presses and says which indication to show when it ticks.
//!
//! Owns: the thread, its monotonic clock (ms since the thread started, fed to the pure
//! classifier and blinker) and the channel of what it saw. A button or LED that fails is told
//! once when it starts failing and once when it works again.
//!
//! Must not touch: what a press means and which indication is due (the loop's `Controls`).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, TryRecvError};
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use crate::hw::{Blinker, Button, HwError, Indication, Led, Press, PressClassifier};

/// How often the thread reads the button and writes the LED, ms: far below the debounce
/// (30 ms), the shortest LED phase (100 ms) and the long press (3000 ms), and cheap (an ioctl
/// each).
pub const TICK_MS: u64 = 10;

/// What the thread saw, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum ControlsNews {
    Press(Press),
    /// The button failed to read (told once, until it works again).
    ButtonFailed(HwError),
    /// It reads again after a failure.
    ButtonWorks,
    /// The LED failed to write (told once, until it works again).
    LedFailed(HwError),
    LedWorks,
}

/// The controls' thread; stopped and joined when dropped.
pub struct ControlsThread {
    news: Receiver<ControlsNews>,
    shown: Arc<Mutex<Indication>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

/// A part that fails is told once; `Some(works)` when its state changed.
fn changed(failing: &mut bool, ok: bool) -> Option<bool> {
    (*failing == ok).then(|| {
        *failing = !ok;
        ok
    })
}

impl ControlsThread {
    /// Starts serving `button` (with its debounce, ms) and `led` (showing `running`); either
    /// may be absent.
    pub fn spawn(
        button: Option<(Box<dyn Button + Send>, u64)>,
        led: Option<Box<dyn Led + Send>>,
    ) -> std::io::Result<Self> {
        let (tx, news) = mpsc::channel();
        let stop = Arc::new(AtomicBool::new(false));
        let shown = Arc::new(Mutex::new(Indication::Running));
        let (stopped, wanted) = (Arc::clone(&stop), Arc::clone(&shown));
        let thread = thread::Builder::new()
            .name("controls".into())
            .spawn(move || {
                let started = Instant::now();
                let mut button =
                    button.map(|(b, debounce_ms)| (b, PressClassifier::new(debounce_ms)));
                let mut led = led.map(|l| (l, Blinker::new(Indication::Running, 0)));
                let (mut button_failing, mut led_failing) = (false, false);
                while !stopped.load(Ordering::Relaxed) {
                    let now_ms = started.elapsed().as_millis() as u64;
                    let mut out: heapless::Vec<ControlsNews, 4> = heapless::Vec::new();
                    if let Some((b, classifier)) = button.as_mut() {
                        match b.level() {
                            Ok(pressed) => {
                                if changed(&mut button_failing, true).is_some() {
                                    let _ = out.push(ControlsNews::ButtonWorks);
                                }
                                if let Some(p) = classifier.step(now_ms, pressed) {
                                    let _ = out.push(ControlsNews::Press(p));
                                }
                            }
                            Err(e) => {
                                if changed(&mut button_failing, false).is_some() {
                                    let _ = out.push(ControlsNews::ButtonFailed(e));
                                }
                            }
                        }
                    }
                    if let Some((l, blinker)) = led.as_mut() {
                        let indication = *wanted.lock().unwrap_or_else(|p| p.into_inner());
                        blinker.show(indication, now_ms);
                        match blinker.tick(l.as_mut(), now_ms) {
                            Ok(()) => {
                                if changed(&mut led_failing, true).is_some() {
                                    let _ = out.push(ControlsNews::LedWorks);
                                }
                            }
                            Err(e) => {
                                if changed(&mut led_failing, false).is_some() {
                                    let _ = out.push(ControlsNews::LedFailed(e));
                                }
                            }
                        }
                    }
                    for n in out {
                        if tx.send(n).is_err() {
                            return; // the loop is gone
                        }
                    }
                    thread::sleep(Duration::from_millis(TICK_MS));
                }
            })?;
        Ok(ControlsThread {
            news,
            shown,
            stop,
            thread: Some(thread),
        })
    }

    /// What the thread saw since the last call, oldest first.
    pub fn take(&self) -> impl Iterator<Item = ControlsNews> + '_ {
        std::iter::from_fn(|| match self.news.try_recv() {
            Ok(n) => Some(n),
            Err(TryRecvError::Empty | TryRecvError::Disconnected) => None,
        })
    }

    /// The LED shows `indication` from its next tick on (the same one again: its pattern goes
    /// on where it is).
    pub fn show(&self, indication: Indication) {
        *self.shown.lock().unwrap_or_else(|p| p.into_inner()) = indication;
    }
}

impl Drop for ControlsThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hw::fake::{FakeButton, FakeLed};

    fn wait_for(thread: &ControlsThread, within: Duration) -> Vec<ControlsNews> {
        let until = Instant::now() + within;
        let mut seen = Vec::new();
        while Instant::now() < until && seen.is_empty() {
            seen.extend(thread.take());
            thread::sleep(Duration::from_millis(5));
        }
        seen
    }

    fn with_button() -> (ControlsThread, crate::hw::fake::FakeButtonHandle) {
        let button = FakeButton::new();
        let handle = button.handle();
        let t = ControlsThread::spawn(Some((Box::new(button), 30)), None).unwrap();
        (t, handle)
    }

    #[test]
    fn a_long_hold_is_a_long_press_however_rarely_the_loop_looks() {
        let (t, press) = with_button();
        thread::sleep(Duration::from_millis(100)); // armed: released at the start
        press.press();
        // The loop looks once, 3.3 s later (a frame that slow): the press was timed anyway.
        thread::sleep(Duration::from_millis(3300));
        press.release();
        assert_eq!(
            t.take().collect::<Vec<_>>(),
            vec![ControlsNews::Press(Press::Long)]
        );
        thread::sleep(Duration::from_millis(200)); // the release holds beyond the debounce
        press.press();
        thread::sleep(Duration::from_millis(300));
        press.release();
        assert_eq!(
            wait_for(&t, Duration::from_secs(5)),
            vec![ControlsNews::Press(Press::Short)]
        );
    }

    #[test]
    fn a_failing_button_is_told_once_and_its_recovery_once() {
        let (t, handle) = with_button();
        handle.fail(true);
        let seen = wait_for(&t, Duration::from_secs(5));
        assert!(
            matches!(seen[..], [ControlsNews::ButtonFailed(_)]),
            "{seen:?}"
        );
        thread::sleep(Duration::from_millis(200));
        assert_eq!(t.take().count(), 0, "told again");
        handle.fail(false);
        assert_eq!(
            wait_for(&t, Duration::from_secs(5)),
            vec![ControlsNews::ButtonWorks]
        );
    }

    #[test]
    fn the_led_blinks_its_pattern_while_the_loop_sleeps() {
        let led = FakeLed::new();
        let lamp = led.handle();
        let t = ControlsThread::spawn(None, Some(Box::new(led))).unwrap();
        t.show(Indication::Alarm);
        // The loop says it once and looks 2 s later: on 250 ms, off 250 ms meanwhile, about 8
        // changes (a loop ticking once a second would have written 2). Generous bounds: a
        // loaded machine may wake the thread late now and then.
        thread::sleep(Duration::from_millis(2000));
        let writes = lamp.writes();
        assert!(
            (5..=10).contains(&writes.len()),
            "{} writes: {writes:?}",
            writes.len()
        );
        assert!(writes.windows(2).all(|w| w[0] != w[1]), "{writes:?}");
        // A failing LED is told once.
        lamp.fail(true);
        let seen = wait_for(&t, Duration::from_secs(5));
        assert!(matches!(seen[..], [ControlsNews::LedFailed(_)]), "{seen:?}");
        lamp.fail(false);
        assert_eq!(
            wait_for(&t, Duration::from_secs(5)),
            vec![ControlsNews::LedWorks]
        );
    }
}
