//! `[x, y, z]`, `[r, g, b]` and `[lo, hi]` values read strictly: exactly that many
//! numbers.
//!
//! serde reads a `[f64; N]` from the first `N` elements of an array and ignores the
//! rest, so `eye = [0, 0, 5, 1]` would load as `[0, 0, 5]` and a slip go unnoticed.
//! These readers ask for a tuple of `N` and refuse more elements. A tuple is also what
//! serde writes a `[f64; N]` as, so the binary formats (postcard) read the same bytes as
//! before.

use std::fmt;

use serde::de::{Deserializer, Error, IgnoredAny, SeqAccess, Visitor};

struct Exact<const N: usize>;

impl<'de, const N: usize> Visitor<'de> for Exact<N> {
    type Value = [f64; N];

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        match N {
            2 => f.write_str("an array of exactly two numbers"),
            3 => f.write_str("an array of exactly three numbers"),
            _ => write!(f, "an array of exactly {N} numbers"),
        }
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<[f64; N], A::Error> {
        let mut out = [0.0; N];
        for (i, v) in out.iter_mut().enumerate() {
            *v = seq.next_element()?.ok_or_else(|| A::Error::invalid_length(i, &self))?;
        }
        let mut n = N;
        while seq.next_element::<IgnoredAny>()?.is_some() {
            n += 1;
        }
        if n > N {
            return Err(A::Error::invalid_length(n, &self));
        }
        Ok(out)
    }
}

/// A `[f64; N]` field: `#[serde(deserialize_with = "fixed::exact")]`.
pub fn exact<'de, D: Deserializer<'de>, const N: usize>(d: D) -> Result<[f64; N], D::Error> {
    d.deserialize_tuple(N, Exact::<N>)
}

/// A `[f64; N]` read by [`exact`], for the `Option` below.
struct Strict<const N: usize>([f64; N]);

impl<'de, const N: usize> serde::Deserialize<'de> for Strict<N> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Strict<N>, D::Error> {
        exact(d).map(Strict)
    }
}

/// An `Option<[f64; N]>` field: `#[serde(default, deserialize_with = "fixed::optional")]`.
pub fn optional<'de, D: Deserializer<'de>, const N: usize>(d: D) -> Result<Option<[f64; N]>, D::Error> {
    Ok(<Option<Strict<N>> as serde::Deserialize>::deserialize(d)?.map(|s| s.0))
}

#[cfg(test)]
mod tests {
    use serde::{Deserialize, Serialize};

    #[derive(Debug, Deserialize, Serialize, PartialEq)]
    struct T {
        #[serde(deserialize_with = "super::exact")]
        a: [f64; 3],
        #[serde(default, deserialize_with = "super::optional")]
        b: Option<[f64; 3]>,
        #[serde(default, deserialize_with = "super::optional")]
        r: Option<[f64; 2]>,
    }

    #[test]
    fn exactly_so_many_numbers() {
        let t: T = toml::from_str("a = [1, 2, 3]\nb = [4.5, 5, 6]\nr = [0, 1]").unwrap();
        assert_eq!(
            t,
            T {
                a: [1.0, 2.0, 3.0],
                b: Some([4.5, 5.0, 6.0]),
                r: Some([0.0, 1.0])
            }
        );
        let t: T = toml::from_str("a = [1, 2, 3]").unwrap();
        assert_eq!((t.b, t.r), (None, None));
        for (bad, want) in [
            ("a = [1, 2, 3, 4]", "exactly three numbers"),
            ("a = [1, 2]", "exactly three numbers"),
            ("a = [1, 2, 3]\nb = [1, 2, 3, 0]", "exactly three numbers"),
            ("a = 1", "exactly three numbers"),
            ("a = [1, 2, 3]\nr = [0, 1, 2]", "exactly two numbers"),
        ] {
            let e = toml::from_str::<T>(bad).unwrap_err().to_string();
            assert!(e.contains(want), "{bad}: {e}");
        }
        // The binary wire format and JSON read what they wrote.
        let t = T {
            a: [1.0, -2.0, 3.5],
            b: Some([0.0; 3]),
            r: None,
        };
        let bytes = postcard::to_allocvec(&t).unwrap();
        assert_eq!(postcard::from_bytes::<T>(&bytes).unwrap(), t);
        let j = serde_json::to_string(&t).unwrap();
        assert_eq!(serde_json::from_str::<T>(&j).unwrap(), t);
    }
}
