//! Shards: `i/n` keeps the jobs whose key is i modulo n, so shards are disjoint, cover the
//! plan, and do not depend on job order or thread count.

use std::fmt;
use std::str::FromStr;

use crate::error::ShardError;
use crate::key::JobKey;

/// One shard of a plan: jobs with `key mod count == index`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Shard {
    index: u64,
    count: u64,
}

impl Shard {
    /// The whole plan (0/1).
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    /// Shard `index` of `count` (`index < count`, `count >= 1`).
    pub fn new(index: u64, count: u64) -> Result<Self, ShardError> {
        let given = format!("{index}/{count}");
        if count == 0 {
            return Err(ShardError::ZeroCount { given });
        }
        if index >= count {
            return Err(ShardError::IndexOutOfRange {
                given,
                index,
                count,
            });
        }
        Ok(Self { index, count })
    }

    /// The 0-based index.
    pub fn index(self) -> u64 {
        self.index
    }

    /// The number of shards.
    pub fn count(self) -> u64 {
        self.count
    }

    /// Whether the job with this key belongs to the shard.
    pub fn contains(self, key: JobKey) -> bool {
        key.0 % u128::from(self.count) == u128::from(self.index)
    }

    /// The shard of a Slurm array task, from SLURM_ARRAY_TASK_ID with SLURM_ARRAY_TASK_COUNT,
    /// or with SLURM_ARRAY_TASK_MIN/MAX (index = ID - MIN, count = MAX - MIN + 1). `var`
    /// looks a variable up (normally `std::env::var`). An array with a step (`--array=0-15:4`)
    /// is refused: its IDs do not number the shards.
    pub fn from_slurm<F: Fn(&str) -> Option<String>>(var: F) -> Result<Self, ShardError> {
        let read =
            |name: &'static str| -> Result<Option<u64>, ShardError> {
                match var(name) {
                    None => Ok(None),
                    Some(v) => v.trim().parse::<u64>().map(Some).map_err(|_| {
                        ShardError::BadSlurmVariable {
                            variable: name,
                            value: v.clone(),
                            problem: "is not a non-negative integer".into(),
                        }
                    }),
                }
            };
        let id = read("SLURM_ARRAY_TASK_ID")?.ok_or(ShardError::NotInSlurmArray {
            missing: "SLURM_ARRAY_TASK_ID",
        })?;
        let count = read("SLURM_ARRAY_TASK_COUNT")?;
        let min = read("SLURM_ARRAY_TASK_MIN")?;
        let max = read("SLURM_ARRAY_TASK_MAX")?;
        let (index, n) = match (count, min, max) {
            (c, Some(lo), Some(hi)) => {
                if hi < lo {
                    return Err(ShardError::BadSlurmVariable {
                        variable: "SLURM_ARRAY_TASK_MAX",
                        value: hi.to_string(),
                        problem: format!("is below SLURM_ARRAY_TASK_MIN={lo}"),
                    });
                }
                let Some(span) = (hi - lo).checked_add(1) else {
                    return Err(ShardError::BadSlurmVariable {
                        variable: "SLURM_ARRAY_TASK_MAX",
                        value: hi.to_string(),
                        problem: format!(
                            "with SLURM_ARRAY_TASK_MIN={lo} gives more than 2^64 array tasks"
                        ),
                    });
                };
                if let Some(c) = c {
                    if c != span {
                        return Err(ShardError::BadSlurmVariable {
                            variable: "SLURM_ARRAY_TASK_COUNT",
                            value: c.to_string(),
                            problem: format!(
                                "differs from MAX - MIN + 1 = {span}: the array has a step or gaps, so task IDs do not number the shards"
                            ),
                        });
                    }
                }
                if id < lo || id > hi {
                    return Err(ShardError::BadSlurmVariable {
                        variable: "SLURM_ARRAY_TASK_ID",
                        value: id.to_string(),
                        problem: format!("is outside SLURM_ARRAY_TASK_MIN..=MAX = {lo}..={hi}"),
                    });
                }
                (id - lo, span)
            }
            (Some(c), None, None) => (id, c),
            (None, _, _) | (Some(_), _, _) => {
                return Err(ShardError::NotInSlurmArray {
                    missing:
                        "SLURM_ARRAY_TASK_COUNT (or SLURM_ARRAY_TASK_MIN and SLURM_ARRAY_TASK_MAX)",
                })
            }
        };
        Shard::new(index, n).map_err(|_| ShardError::BadSlurmVariable {
            variable: "SLURM_ARRAY_TASK_ID",
            value: id.to_string(),
            problem: format!("gives shard {index} of {n}"),
        })
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for Shard {
    type Err = ShardError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let syntax = || ShardError::Syntax {
            given: s.to_owned(),
        };
        let (i, n) = s.trim().split_once('/').ok_or_else(syntax)?;
        let i: u64 = i.trim().parse().map_err(|_| syntax())?;
        let n: u64 = n.trim().parse().map_err(|_| syntax())?;
        Shard::new(i, n).map_err(|e| match e {
            ShardError::ZeroCount { .. } => ShardError::ZeroCount {
                given: s.to_owned(),
            },
            ShardError::IndexOutOfRange { index, count, .. } => ShardError::IndexOutOfRange {
                given: s.to_owned(),
                index,
                count,
            },
            other => other,
        })
    }
}

/// A `--shard` argument: an explicit shard or `auto` (from the Slurm array environment).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ShardSpec {
    /// `i/n`.
    Explicit(Shard),
    /// `auto`.
    Auto,
}

impl ShardSpec {
    /// The shard, reading the Slurm variables through `var` for `auto`.
    pub fn resolve<F: Fn(&str) -> Option<String>>(self, var: F) -> Result<Shard, ShardError> {
        match self {
            ShardSpec::Explicit(s) => Ok(s),
            ShardSpec::Auto => Shard::from_slurm(var),
        }
    }

    /// The shard, reading the process environment for `auto`.
    pub fn resolve_from_env(self) -> Result<Shard, ShardError> {
        self.resolve(|k| std::env::var(k).ok())
    }
}

impl fmt::Display for ShardSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ShardSpec::Explicit(s) => s.fmt(f),
            ShardSpec::Auto => f.write_str("auto"),
        }
    }
}

impl FromStr for ShardSpec {
    type Err = ShardError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.trim().eq_ignore_ascii_case("auto") {
            Ok(ShardSpec::Auto)
        } else {
            s.parse().map(ShardSpec::Explicit)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn env(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let m: HashMap<String, String> = pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        move |k| m.get(k).cloned()
    }

    #[test]
    fn parses_explicit_shards() {
        assert_eq!("1/4".parse::<Shard>().unwrap(), Shard::new(1, 4).unwrap());
        assert!(matches!(
            "5/4".parse::<Shard>(),
            Err(ShardError::IndexOutOfRange { .. })
        ));
        assert!(matches!(
            "0/0".parse::<Shard>(),
            Err(ShardError::ZeroCount { .. })
        ));
        assert!(matches!(
            "x".parse::<Shard>(),
            Err(ShardError::Syntax { .. })
        ));
        assert!(matches!(
            "-1/4".parse::<Shard>(),
            Err(ShardError::Syntax { .. })
        ));
        assert_eq!("auto".parse::<ShardSpec>().unwrap(), ShardSpec::Auto);
    }

    #[test]
    fn slurm_environment() {
        let s = Shard::from_slurm(env(&[
            ("SLURM_ARRAY_TASK_ID", "3"),
            ("SLURM_ARRAY_TASK_COUNT", "8"),
        ]))
        .unwrap();
        assert_eq!((s.index(), s.count()), (3, 8));
        let s = Shard::from_slurm(env(&[
            ("SLURM_ARRAY_TASK_ID", "12"),
            ("SLURM_ARRAY_TASK_MIN", "10"),
            ("SLURM_ARRAY_TASK_MAX", "13"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
        ]))
        .unwrap();
        assert_eq!((s.index(), s.count()), (2, 4));
        assert!(matches!(
            Shard::from_slurm(env(&[])),
            Err(ShardError::NotInSlurmArray { .. })
        ));
        assert!(matches!(
            Shard::from_slurm(env(&[("SLURM_ARRAY_TASK_ID", "3")])),
            Err(ShardError::NotInSlurmArray { .. })
        ));
        // stepped array 0-12:4 has COUNT 4 but MAX - MIN + 1 = 13
        assert!(matches!(
            Shard::from_slurm(env(&[
                ("SLURM_ARRAY_TASK_ID", "4"),
                ("SLURM_ARRAY_TASK_MIN", "0"),
                ("SLURM_ARRAY_TASK_MAX", "12"),
                ("SLURM_ARRAY_TASK_COUNT", "4"),
            ])),
            Err(ShardError::BadSlurmVariable { .. })
        ));
        assert!(matches!(
            Shard::from_slurm(env(&[
                ("SLURM_ARRAY_TASK_ID", "8"),
                ("SLURM_ARRAY_TASK_COUNT", "8")
            ])),
            Err(ShardError::BadSlurmVariable { .. })
        ));
    }
}
