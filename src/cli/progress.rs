//! Progress on standard error, the one way a subcommand reaches stderr before it returns:
//! `main` makes a [`Progress`] and passes it in. A bar when stderr is a terminal, silence
//! otherwise (scripts, CI); progress lines (measure's one line per pose) always. A failed
//! write to stderr is ignored: progress is never worth failing a job for.

use std::io::Write;

use indicatif::{ProgressBar, ProgressStyle};

/// Where progress goes: standard error.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    terminal: bool,
}

impl Progress {
    /// Progress to this process's standard error (bars only when it is a terminal).
    pub fn to_stderr() -> Self {
        use std::io::IsTerminal;
        Progress {
            terminal: std::io::stderr().is_terminal(),
        }
    }

    /// A bar counting `total` steps of `what`.
    pub fn bar(&self, what: &str, total: usize) -> Bar {
        if !self.terminal {
            return Bar(None);
        }
        let bar = ProgressBar::new(total as u64);
        bar.set_style(
            ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({eta})")
                .expect("valid template")
                .progress_chars("=> "),
        );
        bar.set_message(what.to_string());
        Bar(Some(bar))
    }

    /// One line of progress on stderr.
    pub fn line(&self, text: &str) {
        let _ = writeln!(std::io::stderr().lock(), "{text}");
    }
}

pub struct Bar(Option<ProgressBar>);

impl Bar {
    /// Changes the total (a job that learns it only once it starts).
    pub fn set_length(&self, total: usize) {
        if let Some(b) = &self.0 {
            b.set_length(total as u64);
        }
    }

    pub fn set(&self, done: usize) {
        if let Some(b) = &self.0 {
            b.set_position(done as u64);
        }
    }

    pub fn finish(&self) {
        if let Some(b) = &self.0 {
            b.finish_and_clear();
        }
    }
}
