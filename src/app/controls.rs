//! The box's one button and one LED, as the run loop sees them: a short press acknowledges the
//! standing alarms, a press of at least 3 s starts a field recalibration (or cancels the one
//! in progress), and the LED shows what the appliance says it should (running, alarm,
//! recalibrating, fault, how the last recalibration ended).
//!
//! On the box both are served on a thread of their own every 10 ms ([`Controls::threaded`],
//! `controls_thread`), so a press is timed and a blink pattern played the same however slowly
//! the loop goes (a frame can take most of a second on a slow core); presses are acted on, and
//! the indication due handed over, when the loop ticks (with every frame and every 100 ms while
//! the loop waits). [`Controls::new`] reads the button and writes the LED when the loop ticks
//! instead, for a caller whose time is injected (a test stepping frames): presses and patterns
//! are then timed at the tick's rate. A button or LED that fails to read or write is reported
//! once and tried again: the box goes on watching without it.
//!
//! Must not touch: GPIO lines (`hw`), what a press means beyond the appliance's calls, time
//! sources (`now_ms` comes in).

use crate::app::appliance::{Appliance, ApplianceError};
use crate::app::controls_thread::{ControlsNews, ControlsThread};
use crate::appliance::{LogLevel, Now};
use crate::hw::{Blinker, Button, Indication, Led, Press, PressClassifier};
use crate::protocol::recalibration::{Input, Trigger};

/// The button and the LED, and what was reported of them.
pub struct Controls {
    parts: Parts,
    /// A failure already reported (button, LED), until the part works again.
    button_failed: bool,
    led_failed: bool,
}

/// Who serves the parts.
enum Parts {
    /// The loop, at each tick: the button with its classifier, the LED with its blinker.
    Ticked {
        button: Option<(Box<dyn Button>, PressClassifier)>,
        led: Option<(Box<dyn Led>, Blinker)>,
    },
    /// Their own thread; `led` is what the LED was last told to show (`None`: no LED).
    Thread {
        thread: ControlsThread,
        led: Option<Indication>,
    },
}

impl Controls {
    /// `button` with its debounce (ms), and `led`, served at each tick; either part may be
    /// absent (no GPIO configured).
    pub fn new(
        button: Option<(Box<dyn Button>, u64)>,
        led: Option<Box<dyn Led>>,
        now_ms: u64,
    ) -> Controls {
        Controls {
            parts: Parts::Ticked {
                button: button.map(|(b, debounce_ms)| (b, PressClassifier::new(debounce_ms))),
                led: led.map(|l| (l, Blinker::new(Indication::Running, now_ms))),
            },
            button_failed: false,
            led_failed: false,
        }
    }

    /// The parts served by `thread` (the box's: see the module docs); `has_led` says whether
    /// it was given an LED.
    pub fn threaded(thread: ControlsThread, has_led: bool) -> Controls {
        Controls {
            parts: Parts::Thread {
                thread,
                led: has_led.then_some(Indication::Running),
            },
            button_failed: false,
            led_failed: false,
        }
    }

    /// What the LED shows (`None` without an LED).
    pub fn indication(&self) -> Option<Indication> {
        match &self.parts {
            Parts::Ticked { led, .. } => led.as_ref().map(|(_, b)| b.indication()),
            Parts::Thread { led, .. } => *led,
        }
    }

    /// One tick: the button's presses acted on, the recalibration's time passed, the LED told
    /// what to show. Problems of the button or LED become the appliance's notes.
    pub fn tick(
        &mut self,
        app: &mut Appliance,
        now_ms: u64,
        now: Now,
    ) -> Result<(), ApplianceError> {
        // A few at most between two ticks; what would not fit waits for the next.
        let mut news: heapless::Vec<ControlsNews, 8> = heapless::Vec::new();
        match &mut self.parts {
            Parts::Ticked { button, .. } => {
                if let Some((button, classifier)) = button.as_mut() {
                    match button.level() {
                        Ok(pressed) => {
                            if self.button_failed {
                                let _ = news.push(ControlsNews::ButtonWorks);
                            }
                            if let Some(p) = classifier.step(now_ms, pressed) {
                                let _ = news.push(ControlsNews::Press(p));
                            }
                        }
                        Err(e) => {
                            let _ = news.push(ControlsNews::ButtonFailed(e));
                        }
                    }
                }
            }
            Parts::Thread { thread, .. } => {
                for n in thread.take().take(news.capacity()) {
                    let _ = news.push(n);
                }
            }
        }
        for n in news {
            self.act(app, n, now)?;
        }
        app.step(|core| core.recalibration_input(now, Input::Tick))?;
        let due = app.core().indication(now.monitor_s);
        match &mut self.parts {
            Parts::Ticked { led, .. } => {
                if let Some((led, blinker)) = led.as_mut() {
                    blinker.show(due, now_ms);
                    let n = match blinker.tick(led.as_mut(), now_ms) {
                        Ok(()) => self.led_failed.then_some(ControlsNews::LedWorks),
                        Err(e) => Some(ControlsNews::LedFailed(e)),
                    };
                    if let Some(n) = n {
                        self.act(app, n, now)?;
                    }
                }
            }
            Parts::Thread { thread, led } => {
                if let Some(shown) = led.as_mut() {
                    thread.show(due);
                    *shown = due;
                }
            }
        }
        Ok(())
    }

    fn act(
        &mut self,
        app: &mut Appliance,
        news: ControlsNews,
        now: Now,
    ) -> Result<(), ApplianceError> {
        match news {
            ControlsNews::Press(Press::Short) => app.step(|core| core.acknowledge(now)),
            ControlsNews::Press(Press::Long) if app.core().is_recalibrating() => {
                app.step(|core| core.recalibration_input(now, Input::Cancel(Trigger::Button)))?
            }
            ControlsNews::Press(Press::Long) => {
                app.step(|core| core.recalibration_input(now, Input::Start(Trigger::Button)))?
            }
            ControlsNews::ButtonWorks => self.button_failed = false,
            ControlsNews::ButtonFailed(e) => {
                if !self.button_failed {
                    app.note(LogLevel::Warn, &format!("button: {e}; trying again"));
                    self.button_failed = true;
                }
            }
            ControlsNews::LedWorks => self.led_failed = false,
            ControlsNews::LedFailed(e) => {
                if !self.led_failed {
                    app.note(LogLevel::Warn, &format!("LED: {e}; trying again"));
                    self.led_failed = true;
                }
            }
        }
        Ok(())
    }
}
