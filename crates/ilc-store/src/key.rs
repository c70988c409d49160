//! Job keys as stored: a 128-bit key (computed once by the planner) written as 32 lowercase hex digits, the
//! form that reads and joins best in pandas, Polars and DuckDB.

use crate::error::{Result, StoreError};

/// A job's 128-bit identity, as computed by the planner (ilc-study). The store never derives keys itself.
pub type JobKey = u128;

/// The `job_key` column text of a key: 32 lowercase hex digits, most significant first.
///
/// Every commit formats each job's key (the jobs and curves tables), so the digits come from a
/// table, not through `format!` (`cargo bench -p ilc-store --bench keys`).
pub fn job_key_hex(key: JobKey) -> String {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut text = [0u8; 32];
    for (i, d) in text.iter_mut().enumerate() {
        *d = DIGITS[((key >> (124 - 4 * i)) & 0xF) as usize];
    }
    // The digits are ASCII, so the bytes are UTF-8.
    String::from_utf8_lossy(&text).into_owned()
}

/// Parse the `job_key` column text back into a key (exactly 32 hex digits, either case).
///
/// Merges and resumes parse every key of a folder, so this is a branch-free pass of table
/// lookups: 21 ns per key against 163 ns for a digit check plus `u128::from_str_radix`, whose
/// per-digit branches and checked arithmetic dominate (`cargo bench -p ilc-store --bench keys`).
pub fn parse_job_key_hex(text: &str) -> Result<JobKey> {
    let b = text.as_bytes();
    match (b.len() == 32).then(|| (hex_u64(&b[..16]), hex_u64(&b[16..]))) {
        Some((Some(hi), Some(lo))) => Ok((u128::from(hi) << 64) | u128::from(lo)),
        _ => Err(StoreError::InvalidJobKey {
            value: text.to_string(),
        }),
    }
}

/// The value of each byte as a hex digit, [`INVALID`] for the bytes that are none.
const HEX_DIGIT: [u8; 256] = {
    let mut t = [INVALID; 256];
    let mut i = 0;
    while i < 16 {
        t[b"0123456789abcdef"[i] as usize] = i as u8;
        t[b"0123456789ABCDEF"[i] as usize] = i as u8;
        i += 1;
    }
    t
};

/// [`HEX_DIGIT`]'s mark of a byte that is not a hex digit (its high bit is set; no digit's is).
const INVALID: u8 = 0xFF;

/// The value of 16 hex digits, if they all are.
fn hex_u64(digits: &[u8]) -> Option<u64> {
    let (mut v, mut seen) = (0u64, 0u8);
    for &c in digits {
        let d = HEX_DIGIT[usize::from(c)];
        seen |= d;
        v = (v << 4) | u64::from(d & 0x0F);
    }
    (seen & 0x80 == 0).then_some(v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn hex_is_fixed_width_and_lowercase() {
        assert_eq!(job_key_hex(0), "0".repeat(32));
        assert_eq!(job_key_hex(0xAB), format!("{}ab", "0".repeat(30)));
        assert_eq!(job_key_hex(u128::MAX), "f".repeat(32));
    }

    #[test]
    fn rejects_bad_text() {
        for bad in [
            "",
            "abc",
            &"g".repeat(32),
            &"0".repeat(33),
            &format!("+{}", "0".repeat(31)),
        ] {
            assert!(parse_job_key_hex(bad).is_err(), "{bad:?} accepted");
        }
    }

    proptest! {
        #[test]
        fn hex_round_trips(key in any::<u128>()) {
            let text = job_key_hex(key);
            prop_assert_eq!(text.len(), 32);
            prop_assert_eq!(parse_job_key_hex(&text).unwrap(), key);
        }

        #[test]
        fn parsing_agrees_with_the_standard_library(
            digits in "[0-9a-fA-F]{30,34}",
            bad in proptest::option::of((0usize..34, "[^0-9a-fA-F]")),
        ) {
            // Texts of 32 hex digits parse as `from_str_radix` reads them; everything else
            // (other lengths, a sign, any other character anywhere) is rejected.
            let mut text = digits;
            if let Some((at, c)) = bad {
                text.insert_str(at.min(text.len()), &c);
            }
            let std = (text.len() == 32 && text.bytes().all(|c| c.is_ascii_hexdigit()))
                .then(|| u128::from_str_radix(&text, 16).unwrap());
            prop_assert_eq!(parse_job_key_hex(&text).ok(), std);
        }

        #[test]
        fn hex_is_what_format_writes(key in any::<u128>()) {
            prop_assert_eq!(job_key_hex(key), format!("{key:032x}"));
        }

        #[test]
        fn hex_of_any_case_parses(key in any::<u128>()) {
            let upper = job_key_hex(key).to_uppercase();
            prop_assert_eq!(parse_job_key_hex(&upper).unwrap(), key);
        }

        #[test]
        fn hex_order_is_key_order(a in any::<u128>(), b in any::<u128>()) {
            // Sorting the string column sorts by key: what makes `ORDER BY job_key` meaningful.
            prop_assert_eq!(job_key_hex(a).cmp(&job_key_hex(b)), a.cmp(&b));
        }
    }
}
