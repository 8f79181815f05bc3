//! Helpers for the line-based text inputs (correspondence CSV, batch JSON lines, pairs files):
//! a leading byte-order mark is dropped, and errors quote a short, escaped excerpt of the
//! offending line, so that a 10 MB line does not become 10 MB of stderr and invisible characters
//! (a BOM, a zero-width space, a control character) show up as escapes.

/// The UTF-8 byte-order mark some editors put at the start of a text file.
pub const BYTE_ORDER_MARK: char = '\u{feff}';

/// The most characters of a line an error message quotes.
pub const EXCERPT_CHARS: usize = 80;

/// `text` without a leading UTF-8 byte-order mark (`U+FEFF`), which is not part of the content.
pub fn strip_bom(text: &str) -> &str {
    text.strip_prefix(BYTE_ORDER_MARK).unwrap_or(text)
}

/// `s` quoted for an error message: its first [`EXCERPT_CHARS`] characters with Rust's string
/// escapes (control and invisible characters as `\u{…}`), then `…` and the full length in bytes
/// when it is longer.
pub fn excerpt(s: &str) -> String {
    match s.char_indices().nth(EXCERPT_CHARS) {
        None => format!("{s:?}"),
        Some((end, _)) => format!("{:?}… ({} bytes in all)", &s[..end], s.len()),
    }
}

/// A name read from a file (a zip entry, a tensor key) for an error message, to put between
/// quotes: its first [`EXCERPT_CHARS`] characters, control and invisible characters escaped
/// (`\u{…}`, `\n`, …), then `…` when it is longer. A short, plain name is unchanged.
pub fn clip(name: &str) -> String {
    let mut out = String::new();
    for (i, c) in name.chars().enumerate() {
        if i == EXCERPT_CHARS {
            out.push('…');
            break;
        }
        match c {
            '"' | '\'' | '\\' => out.push(c),
            _ => out.extend(c.escape_debug()),
        }
    }
    out
}

/// `message` cut to its first `max_chars` characters, then `…` and its full length in bytes, for
/// another library's error text that may quote a huge input.
pub fn shorten(message: &str, max_chars: usize) -> String {
    match message.char_indices().nth(max_chars) {
        None => message.to_string(),
        Some((end, _)) => format!("{}… ({} bytes in all)", &message[..end], message.len()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_leading_bom_is_stripped_once_and_only_at_the_start() {
        assert_eq!(strip_bom("\u{feff}1,2"), "1,2");
        assert_eq!(strip_bom("\u{feff}\u{feff}1"), "\u{feff}1");
        assert_eq!(strip_bom("1\u{feff}"), "1\u{feff}");
        assert_eq!(strip_bom(""), "");
    }

    #[test]
    fn an_excerpt_is_short_escaped_and_says_the_full_length() {
        let long = "7,".repeat(5_000_000);
        let e = excerpt(&long);
        assert!(e.chars().count() < EXCERPT_CHARS + 40, "{e}");
        assert!(e.starts_with("\"7,7,") && e.ends_with("… (10000000 bytes in all)"), "{e}");
        assert_eq!(excerpt("\u{feff}x\t\u{7}"), r#""\u{feff}x\t\u{7}""#);
        // A cut never splits a multi-byte character.
        let wide = "é".repeat(EXCERPT_CHARS + 1);
        assert_eq!(excerpt(&wide), format!("\"{}\"… ({} bytes in all)", "é".repeat(EXCERPT_CHARS), wide.len()));
        assert_eq!(excerpt(&"é".repeat(EXCERPT_CHARS)), format!("\"{}\"", "é".repeat(EXCERPT_CHARS)));
    }

    #[test]
    fn clip_leaves_plain_names_and_escapes_or_cuts_the_rest() {
        assert_eq!(clip("archive/data/0"), "archive/data/0");
        assert_eq!(clip("it's \"x\"\\y"), "it's \"x\"\\y");
        assert_eq!(clip("a\0b\u{feff}\n"), "a\\0b\\u{feff}\\n");
        let long = "n".repeat(70_000);
        assert_eq!(clip(&long), format!("{}…", "n".repeat(EXCERPT_CHARS)));
    }

    #[test]
    fn shorten_keeps_short_messages_and_cuts_long_ones() {
        assert_eq!(shorten("abc", 3), "abc");
        assert_eq!(shorten("abcd", 3), "abc… (4 bytes in all)");
    }
}
