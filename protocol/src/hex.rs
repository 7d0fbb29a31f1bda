//! Hexadecimal for hashes and ids in logs, manifests and journals.

/// Lower-case hexadecimal.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Parse lower- or upper-case hexadecimal into exactly `N` bytes.
pub fn parse_hex<const N: usize>(s: &str) -> Option<[u8; N]> {
    if s.len() != 2 * N || !s.is_ascii() {
        return None;
    }
    let mut out = [0u8; N];
    for (i, o) in out.iter_mut().enumerate() {
        *o = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hex_round_trips() {
        let b = [0x5au8, 0, 1, 0xff, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 0xa5];
        assert_eq!(parse_hex::<16>(&hex(&b)), Some(b));
        assert_eq!(parse_hex::<2>("zz00"), None);
    }
}
