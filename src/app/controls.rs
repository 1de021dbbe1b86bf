//! The box's one button and one LED, polled by the run loop: a short press acknowledges the
//! standing alarms, a press of at least 3 s starts a field recalibration (or cancels the one
//! in progress), and the LED shows what the appliance says it should (running, alarm,
//! recalibrating, fault, how the last recalibration ended).
//!
//! The box's button is read on a thread of its own every 10 ms ([`Controls::threaded`],
//! `button_thread`), so a press is timed the same however slowly the loop goes (a frame can
//! take most of a second on a slow core); its presses are acted on when the loop ticks (with
//! every frame and every 100 ms while the loop waits). [`Controls::new`] reads the button when
//! the loop ticks instead, for a caller whose time is injected (a test stepping frames): a
//! press is then timed at the tick's rate. A button or LED that fails to read or write is
//! reported once and tried again: the box goes on watching without it.
//!
//! Must not touch: GPIO lines (`hw`), what a press means beyond the appliance's calls, time
//! sources (`now_ms` comes in).

use crate::app::appliance::{Appliance, ApplianceError};
use crate::app::button_thread::{ButtonNews, ButtonThread};
use crate::appliance::{LogLevel, Now};
use crate::hw::{Blinker, Button, Indication, Led, Press, PressClassifier};
use crate::protocol::recalibration::{Input, Trigger};

/// The button with its classifier, the LED with its blinker.
pub struct Controls {
    button: Option<ButtonInput>,
    led: Option<(Box<dyn Led>, Blinker)>,
    /// A failure already reported (button, LED), until the part works again.
    button_failed: bool,
    led_failed: bool,
}

/// Where presses come from.
enum ButtonInput {
    /// Read at each tick, timed by the tick's `now_ms`.
    Polled(Box<dyn Button>, PressClassifier),
    /// Read and timed on its own thread.
    Thread(ButtonThread),
}

impl Controls {
    /// `button` with its debounce (ms), read at each tick; either part may be absent (no GPIO
    /// configured).
    pub fn new(
        button: Option<(Box<dyn Button>, u64)>,
        led: Option<Box<dyn Led>>,
        now_ms: u64,
    ) -> Controls {
        Controls {
            button: button
                .map(|(b, debounce_ms)| ButtonInput::Polled(b, PressClassifier::new(debounce_ms))),
            led: led.map(|l| (l, Blinker::new(Indication::Running, now_ms))),
            button_failed: false,
            led_failed: false,
        }
    }

    /// The button read on its own thread (the box's: see the module docs), the LED; either
    /// may be absent.
    pub fn threaded(
        button: Option<ButtonThread>,
        led: Option<Box<dyn Led>>,
        now_ms: u64,
    ) -> Controls {
        Controls {
            button: button.map(ButtonInput::Thread),
            ..Controls::new(None, led, now_ms)
        }
    }

    /// What the LED shows (`None` without an LED).
    pub fn indication(&self) -> Option<Indication> {
        self.led.as_ref().map(|(_, b)| b.indication())
    }

    /// One tick: the button read and acted on, the recalibration's time passed, the LED
    /// written. Problems of the button or LED become the appliance's notes.
    pub fn tick(
        &mut self,
        app: &mut Appliance,
        now_ms: u64,
        now: Now,
    ) -> Result<(), ApplianceError> {
        let mut news: heapless::Vec<ButtonNews, 8> = heapless::Vec::new();
        match self.button.as_mut() {
            None => {}
            Some(ButtonInput::Polled(button, classifier)) => {
                let n = match button.level() {
                    Ok(pressed) => classifier.step(now_ms, pressed).map(ButtonNews::Press),
                    Err(e) => Some(ButtonNews::Failed(e)),
                };
                if !matches!(n, Some(ButtonNews::Failed(_))) && self.button_failed {
                    let _ = news.push(ButtonNews::Works);
                }
                let _ = news.extend(n);
            }
            Some(ButtonInput::Thread(thread)) => {
                // A few presses at most between two ticks; what would not fit waits.
                for n in thread.take().take(news.capacity()) {
                    let _ = news.push(n);
                }
            }
        }
        for n in news {
            match n {
                ButtonNews::Press(Press::Short) => app.step(|core| core.acknowledge(now)),
                ButtonNews::Press(Press::Long) if app.core().is_recalibrating() => {
                    app.step(|core| core.recalibration_input(now, Input::Cancel(Trigger::Button)))?
                }
                ButtonNews::Press(Press::Long) => {
                    app.step(|core| core.recalibration_input(now, Input::Start(Trigger::Button)))?
                }
                ButtonNews::Works => self.button_failed = false,
                ButtonNews::Failed(e) => {
                    if !self.button_failed {
                        app.note(LogLevel::Warn, &format!("button: {e}; trying again"));
                        self.button_failed = true;
                    }
                }
            }
        }
        app.step(|core| core.recalibration_input(now, Input::Tick))?;
        if let Some((led, blinker)) = self.led.as_mut() {
            blinker.show(app.core().indication(now.monitor_s), now_ms);
            match blinker.tick(led.as_mut(), now_ms) {
                Ok(()) => self.led_failed = false,
                Err(e) => {
                    if !self.led_failed {
                        app.note(LogLevel::Warn, &format!("LED: {e}; trying again"));
                        self.led_failed = true;
                    }
                }
            }
        }
        Ok(())
    }
}
