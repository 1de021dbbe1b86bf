//! The box's one button and one LED, polled by the run loop: a short press acknowledges the
//! standing alarms, a press of at least 3 s starts a field recalibration (or cancels the one
//! in progress), and the LED shows what the appliance says it should (running, alarm,
//! recalibrating, fault, how the last recalibration ended).
//!
//! The button is read when the loop ticks (with every frame and every 100 ms while the loop
//! waits), so a press is seen at that rate: a 3 s hold is always seen; a tap shorter than the
//! tick may be missed. A button or LED that fails to read or write is reported once and tried
//! again at the next tick: the box goes on watching without it.
//!
//! Must not touch: GPIO lines (`hw`), what a press means beyond the appliance's calls, time
//! sources (`now_ms` comes in).

use crate::app::appliance::{Appliance, ApplianceError};
use crate::appliance::{LogLevel, Now};
use crate::hw::{Blinker, Button, Indication, Led, Press, PressClassifier};
use crate::protocol::recalibration::{Input, Trigger};

/// The button with its classifier, the LED with its blinker.
pub struct Controls {
    button: Option<(Box<dyn Button>, PressClassifier)>,
    led: Option<(Box<dyn Led>, Blinker)>,
    /// A failure already reported (button, LED), until the part works again.
    button_failed: bool,
    led_failed: bool,
}

impl Controls {
    /// `button` with its debounce (ms); either part may be absent (no GPIO configured).
    pub fn new(
        button: Option<(Box<dyn Button>, u64)>,
        led: Option<Box<dyn Led>>,
        now_ms: u64,
    ) -> Controls {
        Controls {
            button: button.map(|(b, debounce_ms)| (b, PressClassifier::new(debounce_ms))),
            led: led.map(|l| (l, Blinker::new(Indication::Running, now_ms))),
            button_failed: false,
            led_failed: false,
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
        if let Some((button, classifier)) = self.button.as_mut() {
            match button.level() {
                Ok(pressed) => {
                    self.button_failed = false;
                    match classifier.step(now_ms, pressed) {
                        Some(Press::Short) => app.step(|core| core.acknowledge(now)),
                        Some(Press::Long) if app.core().is_recalibrating() => app.step(|core| {
                            core.recalibration_input(now, Input::Cancel(Trigger::Button))
                        })?,
                        Some(Press::Long) => app.step(|core| {
                            core.recalibration_input(now, Input::Start(Trigger::Button))
                        })?,
                        None => {}
                    }
                }
                Err(e) => {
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
