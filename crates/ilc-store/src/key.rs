//! Job keys as stored: a 128-bit key (computed once by the planner) written as 32 lowercase hex digits, the
//! form that reads and joins best in pandas, Polars and DuckDB.

use crate::error::{Result, StoreError};

/// A job's 128-bit identity, as computed by the planner (ilc-study). The store never derives keys itself.
pub type JobKey = u128;

/// The `job_key` column text of a key: 32 lowercase hex digits, most significant first.
pub fn job_key_hex(key: JobKey) -> String {
    format!("{key:032x}")
}

/// Parse the `job_key` column text back into a key (exactly 32 hex digits).
pub fn parse_job_key_hex(text: &str) -> Result<JobKey> {
    if text.len() != 32 || !text.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(StoreError::InvalidJobKey {
            value: text.to_string(),
        });
    }
    u128::from_str_radix(text, 16).map_err(|_| StoreError::InvalidJobKey {
        value: text.to_string(),
    })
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
        fn hex_order_is_key_order(a in any::<u128>(), b in any::<u128>()) {
            // Sorting the string column sorts by key: what makes `ORDER BY job_key` meaningful.
            prop_assert_eq!(job_key_hex(a).cmp(&job_key_hex(b)), a.cmp(&b));
        }
    }
}
