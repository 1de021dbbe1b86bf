//! `[button]` and `[led]`: the box's button and LED on GPIO lines (`crate::hw`).

use serde::Deserialize;

use super::typed::{typed_bool, typed_int, typed_str, RawValue};
use crate::config::{ConfigError, ConfigFile};
use crate::hw::{press, LineSpec, MAX_LINE_NAME_BYTES};

/// `[button]`: the box's one button on a GPIO line (`crate::hw`). Optional: without the table
/// there is no button.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawButton {
    pub line: Option<RawValue>,
    pub chip: Option<RawValue>,
    pub active_low: Option<RawValue>,
    pub debounce_ms: Option<RawValue>,
}

/// `[led]`: the box's one LED on a GPIO line. Optional: without the table there is no LED.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawLed {
    pub line: Option<RawValue>,
    pub chip: Option<RawValue>,
    pub active_low: Option<RawValue>,
}

/// A validated `[button]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ButtonConfig {
    pub line: LineSpec,
    /// A level must hold this long to count, ms; 0 to [`press::MAX_DEBOUNCE_MS`], default
    /// [`press::DEFAULT_DEBOUNCE_MS`].
    pub debounce_ms: u64,
}

/// A validated `[led]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LedConfig {
    pub line: LineSpec,
}

/// `line`, `chip` and `active_low` (default false), in that order, of a `[table]` naming a
/// GPIO line.
fn gpio_line(
    cfg: &ConfigFile,
    table: &str,
    [line, chip, active_low]: [&Option<RawValue>; 3],
) -> Result<LineSpec, ConfigError> {
    let key = |k: &str| format!("[{table}] {k}");
    let example = if table == "led" {
        "line = \"CW_LED\""
    } else {
        "line = \"CW_BUTTON\""
    };
    let line = line.as_ref().ok_or_else(|| {
        cfg.key_error(
            &key("line"),
            format!(
                "missing key: the GPIO line's name as `gpioinfo` shows it, e.g. {example} \
                 (or remove [{table}] for no {table})"
            ),
        )
    })?;
    let name = typed_str(cfg, &key("line"), line, example)?;
    if name.trim().is_empty() || name.len() > MAX_LINE_NAME_BYTES || name.contains(['\n', '\0']) {
        return Err(cfg.key_error_at(
            &key("line"),
            line.span().start,
            format!(
                "\"{}\" is not a GPIO line name: give 1 to {MAX_LINE_NAME_BYTES} bytes (the \
                 kernel's limit), as `gpioinfo` shows it",
                name.escape_debug()
            ),
        ));
    }
    let chip = match chip.as_ref() {
        None => None,
        Some(c) => {
            let v = typed_str(cfg, &key("chip"), c, "chip = \"gpiochip0\"")?;
            if v.trim().is_empty() || v.trim() != v || v.contains(['\n', '\0']) {
                return Err(cfg.key_error_at(
                    &key("chip"),
                    c.span().start,
                    format!(
                        "\"{}\" names no chip: give a path (/dev/gpiochip0), a device name \
                         (gpiochip0), a number (0) or a label (`gpiodetect` lists them), or \
                         leave chip out to search every chip",
                        v.escape_debug()
                    ),
                ));
            }
            Some(v.to_string())
        }
    };
    let active_low = match active_low.as_ref() {
        None => false,
        Some(a) => typed_bool(cfg, &key("active_low"), a)?,
    };
    Ok(LineSpec {
        line: name.to_string(),
        chip,
        active_low,
    })
}

/// `[button]` of a config file: optional.
pub fn button(
    cfg: &ConfigFile,
    raw: Option<&RawButton>,
) -> Result<Option<ButtonConfig>, ConfigError> {
    let Some(raw) = raw else {
        return Ok(None);
    };
    let line = gpio_line(cfg, "button", [&raw.line, &raw.chip, &raw.active_low])?;
    let key = "[button] debounce_ms";
    let debounce_ms = match &raw.debounce_ms {
        None => press::DEFAULT_DEBOUNCE_MS,
        Some(d) => {
            let v = typed_int(cfg, key, d, "debounce_ms = 30")?;
            match u64::try_from(v) {
                Ok(v) if v <= press::MAX_DEBOUNCE_MS => v,
                _ => {
                    return Err(cfg.key_error_at(
                        key,
                        d.span().start,
                        format!(
                            "{v} is not a debounce: give 0 to {} ms (default {})",
                            press::MAX_DEBOUNCE_MS,
                            press::DEFAULT_DEBOUNCE_MS
                        ),
                    ))
                }
            }
        }
    };
    Ok(Some(ButtonConfig { line, debounce_ms }))
}

/// `[led]` of a config file: optional. `button` is the validated `[button]`, which may not
/// use the same line.
pub fn led(
    cfg: &ConfigFile,
    raw: Option<&RawLed>,
    button: Option<&ButtonConfig>,
) -> Result<Option<LedConfig>, ConfigError> {
    let Some(raw) = raw else {
        return Ok(None);
    };
    let line = gpio_line(cfg, "led", [&raw.line, &raw.chip, &raw.active_low])?;
    if let Some(b) = button {
        if b.line.line == line.line
            && (b.line.chip == line.chip || b.line.chip.is_none() || line.chip.is_none())
        {
            let at = raw.line.as_ref().map_or(0, |l| l.span().start);
            return Err(cfg.key_error_at(
                "[led] line",
                at,
                format!(
                    "\"{}\" is the button's line: the LED needs a line of its own",
                    line.line
                ),
            ));
        }
    }
    Ok(Some(LedConfig { line }))
}
