//! The button and the LED through the public API: the fakes driven by a polling loop on
//! injected time (a long press is one `Long` at 3 s, the LED follows its pattern), the
//! gpiocdev implementation's line lookup against this machine's /dev, and the whole gpiocdev
//! path against the kernel's gpio-sim where the kernel offers it (configfs at
//! /sys/kernel/config/gpio-sim; the test says so and does nothing where it does not).

use std::path::{Path, PathBuf};

use cellwatch::hw::fake::{FakeButton, FakeLed};
use cellwatch::hw::gpiocdev::{find_line, GpioButton, GpioLed, DEV_DIR};
use cellwatch::hw::{Blinker, Button, HwError, Indication, Led, LineSpec, Press, PressClassifier};

/// Polls `button` every 10 ms from 0 to `until_ms`, calling `script(t)` first (a test moving
/// the finger); returns the presses with their times.
fn poll(
    button: &mut dyn Button,
    classifier: &mut PressClassifier,
    until_ms: u64,
    mut script: impl FnMut(u64),
) -> Vec<(u64, Press)> {
    let mut out = Vec::new();
    for t in (0..=until_ms).step_by(10) {
        script(t);
        let level = button.level().unwrap();
        if let Some(p) = classifier.step(t, level) {
            out.push((t, p));
        }
    }
    out
}

#[test]
fn a_fake_button_held_3_5_s_is_one_long_press_at_3_s_and_a_tap_is_short() {
    let mut button = FakeButton::new();
    let finger = button.handle();
    let mut c = PressClassifier::new(30);
    let presses = poll(&mut button, &mut c, 10_000, |t| match t {
        1000 => finger.press(),
        4500 => finger.release(),
        6000 => finger.press(),
        6200 => finger.release(),
        _ => {}
    });
    assert_eq!(presses, vec![(4000, Press::Long), (6230, Press::Short)]);
}

#[test]
fn the_led_plays_each_pattern_on_a_fake_led() {
    let mut led = FakeLed::new();
    let seen = led.handle();
    let mut b = Blinker::new(Indication::Recalibrating, 0);
    for t in (0..4000).step_by(10) {
        b.tick(&mut led, t).unwrap();
    }
    // 1000 on / 1000 off over 4 s: on, off, on, off.
    assert_eq!(seen.writes(), vec![true, false, true, false]);
    b.show(Indication::RecalibrationSucceeded, 4000);
    b.tick(&mut led, 4000).unwrap();
    assert!(seen.is_on());
    led.set(false).unwrap();
    assert!(!seen.is_on());
}

fn spec(line: &str, chip: Option<&str>, active_low: bool) -> LineSpec {
    LineSpec {
        line: line.into(),
        chip: chip.map(str::to_string),
        active_low,
    }
}

#[test]
fn a_line_nobody_has_is_an_error_naming_it_and_where_it_was_searched() {
    // Runs on every machine: with no GPIO chips (a container), NoChips naming /dev; with
    // chips, LineNotFound listing them.
    let s = spec("CW_NO_SUCH_LINE_HERE", None, false);
    let e = GpioButton::open(&s).unwrap_err();
    let m = e.to_string();
    assert!(m.contains("CW_NO_SUCH_LINE_HERE"), "{m}");
    match &e {
        HwError::NoChips { dir, .. } => assert_eq!(dir, DEV_DIR),
        HwError::LineNotFound { searched, .. } => assert!(searched.contains("gpiochip"), "{m}"),
        other => panic!("unexpected {other:?}"),
    }
    let e = GpioLed::open(&spec("CW_NO_SUCH_LINE_HERE", Some("gpiochip99"), false)).unwrap_err();
    let m = e.to_string();
    assert!(
        m.contains("gpiochip99") && m.contains("CW_NO_SUCH_LINE_HERE"),
        "{m}"
    );
}

/// A gpio-sim chip made through configfs, removed on drop.
struct SimChip {
    dev: PathBuf,
    bank: PathBuf,
    lines: Vec<PathBuf>,
    /// The chip's device name (gpiochipN) and the platform device holding it.
    chip_name: String,
    dev_name: String,
}

impl SimChip {
    const CONFIGFS: &'static str = "/sys/kernel/config/gpio-sim";

    fn available() -> bool {
        Path::new(Self::CONFIGFS).is_dir()
    }

    /// A chip of 4 lines, the first ones named `names`.
    fn make(names: &[&str]) -> std::io::Result<SimChip> {
        let dev = Path::new(Self::CONFIGFS).join(format!("cellwatch-{}", std::process::id()));
        std::fs::create_dir(&dev)?;
        let bank = dev.join("gpio-bank0");
        std::fs::create_dir(&bank)?;
        std::fs::write(bank.join("num_lines"), "4")?;
        let mut lines = Vec::new();
        for (i, n) in names.iter().enumerate() {
            let l = bank.join(format!("line{i}"));
            std::fs::create_dir(&l)?;
            std::fs::write(l.join("name"), n)?;
            lines.push(l);
        }
        std::fs::write(dev.join("live"), "1")?;
        let chip_name = std::fs::read_to_string(bank.join("chip_name"))?
            .trim()
            .to_string();
        let dev_name = std::fs::read_to_string(dev.join("dev_name"))?
            .trim()
            .to_string();
        Ok(SimChip {
            dev,
            bank,
            lines,
            chip_name,
            dev_name,
        })
    }

    fn attr(&self, offset: u32, name: &str) -> PathBuf {
        Path::new("/sys/devices/platform")
            .join(&self.dev_name)
            .join(&self.chip_name)
            .join(format!("sim_gpio{offset}"))
            .join(name)
    }

    /// Pulls an input line up or down (what a button does).
    fn pull(&self, offset: u32, up: bool) {
        std::fs::write(
            self.attr(offset, "pull"),
            if up { "pull-up" } else { "pull-down" },
        )
        .unwrap();
    }

    /// The level an output line is driven to.
    fn value(&self, offset: u32) -> bool {
        std::fs::read_to_string(self.attr(offset, "value"))
            .unwrap()
            .trim()
            == "1"
    }
}

impl Drop for SimChip {
    fn drop(&mut self) {
        let _ = std::fs::write(self.dev.join("live"), "0");
        for l in &self.lines {
            let _ = std::fs::remove_dir(l);
        }
        let _ = std::fs::remove_dir(&self.bank);
        let _ = std::fs::remove_dir(&self.dev);
    }
}

/// The button and LED on a gpio-sim chip. No kernel here has gpio-sim (Debian's lacks it):
/// run it on one that does, as root (`cargo test --test it hw::the_gpiocdev -- --ignored`).
#[test]
#[ignore = "needs the gpio-sim kernel module and configfs; run with --ignored where they are"]
fn the_gpiocdev_path_against_gpio_sim_where_the_kernel_has_it() {
    assert!(
        SimChip::available(),
        "gpio-sim is not available here ({} missing: no configfs or no gpio-sim module)",
        SimChip::CONFIGFS
    );
    let sim = SimChip::make(&["CW_BUTTON", "CW_LED", "CW_BUSY"]).expect("make a gpio-sim chip");
    let chip_path = format!("/dev/{}", sim.chip_name);
    // Found by name, on any chip or on the named one.
    let found = find_line(&spec("CW_LED", None, false), Path::new(DEV_DIR)).unwrap();
    assert_eq!(
        (found.offset, found.chip.display().to_string()),
        (1, chip_path.clone())
    );
    find_line(
        &spec("CW_LED", Some(&sim.chip_name), false),
        Path::new(DEV_DIR),
    )
    .unwrap();
    let e = find_line(
        &spec("CW_NOPE", Some(&sim.chip_name), false),
        Path::new(DEV_DIR),
    )
    .unwrap_err();
    assert!(e.to_string().contains(&sim.chip_name), "{e}");

    // The button, active low: pulled up = released.
    let mut button = GpioButton::open(&spec("CW_BUTTON", None, true)).unwrap();
    sim.pull(0, true);
    assert!(!button.level().unwrap());
    sim.pull(0, false);
    assert!(button.level().unwrap());
    // Busy: a second request of the same line.
    let e = GpioButton::open(&spec("CW_BUTTON", None, true)).unwrap_err();
    assert!(matches!(e, HwError::LineBusy { .. }), "{e:?}");
    assert!(e.to_string().contains("cellwatch-button"), "{e}");

    // The LED: off when opened, on and off as told, active low inverted.
    let mut led = GpioLed::open(&spec("CW_LED", Some(&chip_path), false)).unwrap();
    assert!(!sim.value(1));
    led.set(true).unwrap();
    assert!(sim.value(1));
    led.set(false).unwrap();
    assert!(!sim.value(1));
    drop(led);
    let mut led = GpioLed::open(&spec("CW_LED", None, true)).unwrap();
    assert!(sim.value(1), "active low: off drives high");
    led.set(true).unwrap();
    assert!(!sim.value(1));
}
