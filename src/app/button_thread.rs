//! The button read on a thread of its own, every [`POLL_MS`], so how long a press lasted does
//! not depend on how fast the run loop goes. The loop ticks once per frame: on a slow core, or a
//! box under load, a frame can take most of a second, and a 3.3 s hold read at that rate from
//! its first pressed reading lasts only 2.5-3.3 s: a field recalibration asked for and an
//! acknowledge done instead. Here the classifier (`hw::press`) sees the level every 10 ms and
//! the loop takes the finished presses when it ticks.
//!
//! Owns: the thread, its monotonic clock (ms since the thread started, fed to the pure
//! classifier) and the channel of what it saw. A failing button is told once when it starts
//! failing and once when it works again, as the loop's own polling did.
//!
//! Must not touch: what a press means (the loop's `Controls`), the LED.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, TryRecvError};
use std::sync::Arc;
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use crate::hw::{Button, HwError, Press, PressClassifier};

/// How often the thread reads the button, ms: far below the debounce (30 ms) and the long
/// press (3000 ms), and cheap (one ioctl).
pub const POLL_MS: u64 = 10;

/// What the thread saw, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum ButtonNews {
    Press(Press),
    /// The button failed to read (told once, until it works again).
    Failed(HwError),
    /// It reads again after a failure.
    Works,
}

/// The button's thread; stopped and joined when dropped.
pub struct ButtonThread {
    news: Receiver<ButtonNews>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl ButtonThread {
    /// Starts reading `button` with `debounce_ms`.
    pub fn spawn(mut button: Box<dyn Button + Send>, debounce_ms: u64) -> std::io::Result<Self> {
        let (tx, news) = mpsc::channel();
        let stop = Arc::new(AtomicBool::new(false));
        let stopped = Arc::clone(&stop);
        let thread = thread::Builder::new()
            .name("button".into())
            .spawn(move || {
                let mut classifier = PressClassifier::new(debounce_ms);
                let started = Instant::now();
                let mut failing = false;
                while !stopped.load(Ordering::Relaxed) {
                    let now_ms = started.elapsed().as_millis() as u64;
                    let news = match button.level() {
                        Ok(pressed) => {
                            let works = std::mem::take(&mut failing).then_some(ButtonNews::Works);
                            let press = classifier.step(now_ms, pressed).map(ButtonNews::Press);
                            [works, press]
                        }
                        Err(e) => [
                            (!std::mem::replace(&mut failing, true))
                                .then_some(ButtonNews::Failed(e)),
                            None,
                        ],
                    };
                    for n in news.into_iter().flatten() {
                        if tx.send(n).is_err() {
                            return; // the loop is gone
                        }
                    }
                    thread::sleep(Duration::from_millis(POLL_MS));
                }
            })?;
        Ok(ButtonThread {
            news,
            stop,
            thread: Some(thread),
        })
    }

    /// What the thread saw since the last call, oldest first.
    pub fn take(&self) -> impl Iterator<Item = ButtonNews> + '_ {
        std::iter::from_fn(|| match self.news.try_recv() {
            Ok(n) => Some(n),
            Err(TryRecvError::Empty | TryRecvError::Disconnected) => None,
        })
    }
}

impl Drop for ButtonThread {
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
    use crate::hw::fake::FakeButton;

    fn wait_for(thread: &ButtonThread, within: Duration) -> Vec<ButtonNews> {
        let until = Instant::now() + within;
        let mut seen = Vec::new();
        while Instant::now() < until && seen.is_empty() {
            seen.extend(thread.take());
            thread::sleep(Duration::from_millis(5));
        }
        seen
    }

    #[test]
    fn a_long_hold_is_a_long_press_however_rarely_the_loop_looks() {
        let button = FakeButton::new();
        let press = button.handle();
        let t = ButtonThread::spawn(Box::new(button), 30).unwrap();
        thread::sleep(Duration::from_millis(100)); // armed: released at the start
        press.press();
        // The loop looks once, 3.3 s later (a frame that slow): the press was timed anyway.
        thread::sleep(Duration::from_millis(3300));
        press.release();
        assert_eq!(
            t.take().collect::<Vec<_>>(),
            vec![ButtonNews::Press(Press::Long)]
        );
        thread::sleep(Duration::from_millis(200)); // the release holds beyond the debounce
                                                   // A short one.
        press.press();
        thread::sleep(Duration::from_millis(300));
        press.release();
        assert_eq!(
            wait_for(&t, Duration::from_secs(5)),
            vec![ButtonNews::Press(Press::Short)]
        );
    }

    #[test]
    fn a_failing_button_is_told_once_and_its_recovery_once() {
        let button = FakeButton::new();
        let handle = button.handle();
        let t = ButtonThread::spawn(Box::new(button), 30).unwrap();
        handle.fail(true);
        let seen = wait_for(&t, Duration::from_secs(5));
        assert!(matches!(seen[..], [ButtonNews::Failed(_)]), "{seen:?}");
        thread::sleep(Duration::from_millis(200));
        assert_eq!(t.take().count(), 0, "told again");
        handle.fail(false);
        assert_eq!(
            wait_for(&t, Duration::from_secs(5)),
            vec![ButtonNews::Works]
        );
    }
}
