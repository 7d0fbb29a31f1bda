//! Peer-supplied text made safe for logs and terminals.

/// The longest name a peer may give itself.
pub const MAX_NAME: usize = 64;

/// `s` with every control character (newlines, ANSI escapes, bidi overrides) written as
/// a `\u{..}` escape and quotes and backslashes escaped, cut to [`MAX_NAME`] characters:
/// a peer's name can then neither forge a log line nor drive a terminal.
pub fn escape(s: &str) -> String {
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i == MAX_NAME {
            out.push('…');
            break;
        }
        let bidi = matches!(c, '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}' | '\u{200e}' | '\u{200f}');
        if c.is_control() || bidi {
            out.extend(c.escape_unicode());
        } else if c == '\\' || c == '"' {
            out.push('\\');
            out.push(c);
        } else {
            out.push(c);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_characters_are_escaped_and_names_cut() {
        assert_eq!(escape("w1"), "w1");
        assert_eq!(escape("a\nb"), "a\\u{a}b");
        assert_eq!(escape("\u{1b}[31mred"), "\\u{1b}[31mred");
        assert!(!escape("x\r\n\u{202e}y")
            .chars()
            .any(|c| c.is_control() || c == '\u{202e}'));
        assert_eq!(escape(&"x".repeat(100)).chars().count(), MAX_NAME + 1);
    }
}
