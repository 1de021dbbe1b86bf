//! Positions in TOML texts, for messages that name the line: every TOML file cellwatch reads
//! (configs, session.toml, rigs, scenarios) reports its errors through these.
//!
//! Must not touch: what the files mean.

/// The line (1-based) of byte `offset` in `text`.
pub fn line_of(text: &str, offset: usize) -> usize {
    text.get(..offset)
        .map_or(1, |before| before.matches('\n').count() + 1)
}

/// A TOML deserialization error of `text` as `(line, message)`: the line of its span when it
/// has one, and toml's one-line message (without the quoted source it prints otherwise).
pub fn toml_error_parts(text: &str, e: &toml::de::Error) -> (Option<usize>, String) {
    let line = e.span().map(|s| line_of(text, s.start));
    (line, e.message().trim_end().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets_become_lines() {
        assert_eq!(line_of("a\nb\nc", 0), 1);
        assert_eq!(line_of("a\nb\nc", 2), 2);
        assert_eq!(line_of("a\nb\nc", 4), 3);
        assert_eq!(line_of("a", 99), 1);
    }
}
