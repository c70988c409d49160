//! Slurm time limits (`--time`): parsed from every format sbatch accepts, rendered canonically.

use std::fmt;

use crate::SlurmError;

/// A job time limit, as given to `sbatch --time`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TimeLimit {
    /// A finite limit, in whole seconds (Slurm rounds up to minutes when it schedules).
    Seconds(u64),
    /// No limit (`UNLIMITED` / `INFINITE`); the partition's MaxTime still applies.
    Unlimited,
}

impl TimeLimit {
    /// Parses Slurm's formats: `M`, `M:S`, `H:M:S`, `D-H`, `D-H:M`, `D-H:M:S`, `UNLIMITED`, `INFINITE`.
    pub fn parse(text: &str) -> Result<Self, SlurmError> {
        let bad = |reason: &str| SlurmError::BadTime {
            value: text.to_string(),
            reason: reason.to_string(),
        };
        let t = text.trim();
        if t.is_empty() {
            return Err(bad("empty"));
        }
        if t.eq_ignore_ascii_case("unlimited") || t.eq_ignore_ascii_case("infinite") {
            return Ok(TimeLimit::Unlimited);
        }
        let num = |s: &str, what: &str| -> Result<u64, SlurmError> {
            if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
                return Err(bad(&format!("{what} '{s}' is not a whole number")));
            }
            s.parse::<u64>()
                .map_err(|_| bad(&format!("{what} '{s}' is too large")))
        };
        let (days, clock) = match t.split_once('-') {
            Some((d, rest)) => (Some(num(d, "days")?), rest),
            None => (None, t),
        };
        let parts: Vec<&str> = clock.split(':').collect();
        let (h, m, s) = match (days, parts.as_slice()) {
            (None, [m]) => (0, num(m, "minutes")?, 0),
            (None, [m, s]) => (0, num(m, "minutes")?, num(s, "seconds")?),
            (_, [h, m, s]) => (num(h, "hours")?, num(m, "minutes")?, num(s, "seconds")?),
            (Some(_), [h]) => (num(h, "hours")?, 0, 0),
            (Some(_), [h, m]) => (num(h, "hours")?, num(m, "minutes")?, 0),
            _ => return Err(bad("too many ':' fields")),
        };
        // Minutes alone may exceed 59 (`--time=90`); in the clock forms each field stays in range.
        if parts.len() > 1 && s > 59 {
            return Err(bad("seconds must be 0-59"));
        }
        if parts.len() == 3 && m > 59 {
            return Err(bad("minutes must be 0-59 in H:M:S"));
        }
        if days.is_some() && h > 23 {
            return Err(bad("hours must be 0-23 after 'D-'"));
        }
        let total = days
            .unwrap_or(0)
            .checked_mul(86_400)
            .and_then(|d| d.checked_add(h.checked_mul(3_600)?))
            .and_then(|x| x.checked_add(m.checked_mul(60)?))
            .and_then(|x| x.checked_add(s))
            .ok_or_else(|| bad("too large"))?;
        if total == 0 {
            return Err(bad("a zero time limit would never run"));
        }
        Ok(TimeLimit::Seconds(total))
    }

    /// The limit in seconds, or `None` when unlimited.
    pub fn seconds(self) -> Option<u64> {
        match self {
            TimeLimit::Seconds(s) => Some(s),
            TimeLimit::Unlimited => None,
        }
    }
}

impl serde::Serialize for TimeLimit {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for TimeLimit {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        TimeLimit::parse(&text).map_err(serde::de::Error::custom)
    }
}

impl fmt::Display for TimeLimit {
    /// `HH:MM:SS`, or `D-HH:MM:SS` from one day on, or `UNLIMITED`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            TimeLimit::Unlimited => f.write_str("UNLIMITED"),
            TimeLimit::Seconds(total) => {
                let (d, rem) = (total / 86_400, total % 86_400);
                let (h, m, s) = (rem / 3_600, rem % 3_600 / 60, rem % 60);
                if d > 0 {
                    write!(f, "{d}-{h:02}:{m:02}:{s:02}")
                } else {
                    write!(f, "{h:02}:{m:02}:{s:02}")
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn secs(t: &str) -> u64 {
        TimeLimit::parse(t).unwrap().seconds().unwrap()
    }

    #[test]
    fn every_slurm_format() {
        assert_eq!(secs("90"), 90 * 60);
        assert_eq!(secs("5:30"), 5 * 60 + 30);
        assert_eq!(secs("04:00:00"), 4 * 3600);
        assert_eq!(secs("2-00"), 2 * 86_400);
        assert_eq!(secs("1-12:30"), 86_400 + 12 * 3600 + 30 * 60);
        assert_eq!(secs("1-00:00:05"), 86_400 + 5);
        assert_eq!(TimeLimit::parse("UNLIMITED").unwrap(), TimeLimit::Unlimited);
        assert_eq!(TimeLimit::parse("infinite").unwrap(), TimeLimit::Unlimited);
    }

    #[test]
    fn rejects_bad_text_with_a_reason() {
        for (t, why) in [
            ("", "empty"),
            ("abc", "not a whole number"),
            ("1:2:3:4", "too many"),
            ("1:60", "seconds must be"),
            ("1:60:00", "minutes must be"),
            ("1-24:00:00", "hours must be"),
            ("0", "zero"),
            ("-5", "not a whole number"),
            ("1.5", "not a whole number"),
            ("99999999999999999999", "too large"),
        ] {
            let e = TimeLimit::parse(t).unwrap_err().to_string();
            assert!(e.contains(why), "{t:?}: {e}");
            assert!(e.contains("--time"), "{e}");
        }
    }

    #[test]
    fn display_is_canonical() {
        assert_eq!(TimeLimit::parse("90").unwrap().to_string(), "01:30:00");
        assert_eq!(TimeLimit::parse("1-2").unwrap().to_string(), "1-02:00:00");
        assert_eq!(TimeLimit::Unlimited.to_string(), "UNLIMITED");
    }

    proptest! {
        #[test]
        fn display_parses_back(total in 1u64..10_000_000) {
            let t = TimeLimit::Seconds(total);
            prop_assert_eq!(TimeLimit::parse(&t.to_string()).unwrap(), t);
        }
    }
}
