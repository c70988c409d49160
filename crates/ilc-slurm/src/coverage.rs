//! Coverage of a sharded run: which planned jobs are committed, once, twice or not at all, shard by
//! shard, and which shards to resubmit. Pure bookkeeping over job keys: the results store supplies
//! the committed keys (and which shard committed each), the planner the planned ones.
//!
//! Coverage is judged per key, not per shard: a job counts as done whichever shard committed it, so a
//! folder written partly under another shard count (`--shards 10`, then `--shards 20`) is judged
//! correctly against the current plan.

use std::collections::BTreeMap;
use std::fmt::Debug;

use crate::{ArrayList, SlurmError};

/// How far one shard of the current plan has got.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ShardProgress {
    /// The shard (0-based).
    pub shard: u32,
    /// Jobs the plan gives this shard.
    pub planned: usize,
    /// Of those, how many are committed (by any shard), counted once each.
    pub done: usize,
    /// Of those, how many are committed more than once.
    pub duplicated: usize,
}

/// The state of one shard, from its counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ShardState {
    /// Every planned job committed (a shard with no planned jobs is complete).
    Complete,
    /// Some planned jobs committed, not all.
    Partial,
    /// None of its planned jobs committed yet.
    NotStarted,
}

impl ShardProgress {
    /// Complete, partial or not started.
    pub fn state(&self) -> ShardState {
        if self.done == self.planned {
            ShardState::Complete
        } else if self.done == 0 {
            ShardState::NotStarted
        } else {
            ShardState::Partial
        }
    }
}

/// A job key committed more than once.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Duplicate<K> {
    /// The key.
    pub key: K,
    /// The shard the current plan gives it, or `None` when it is not in the plan.
    pub planned_shard: Option<u32>,
    /// The shard of each commit, ascending (a shard appears twice if it committed the key twice).
    pub committed_by: Vec<u32>,
}

/// A committed job key that the current plan does not have (the study changed since it was written).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Unexpected<K> {
    /// The key.
    pub key: K,
    /// The shard of each commit, ascending.
    pub committed_by: Vec<u32>,
}

/// Planned versus committed job keys, shard by shard.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Coverage<K> {
    /// One entry per shard of the current plan, in shard order.
    pub shards: Vec<ShardProgress>,
    /// Planned jobs not committed by anyone, as (planned shard, key), ordered by shard then key.
    pub missing: Vec<(u32, K)>,
    /// Keys committed more than once, ordered by key.
    pub duplicates: Vec<Duplicate<K>>,
    /// Committed keys the plan does not have, ordered by key.
    pub unexpected: Vec<Unexpected<K>>,
}

struct Entry {
    planned: Option<u32>,
    commits: Vec<u32>,
}

impl<K: Ord + Clone + Debug> Coverage<K> {
    /// Compares the plan (`(shard, key)` for every planned job, shards `0..shards`) with what was
    /// committed (`(shard that committed it, key)` for every commit, repeats included; that shard may
    /// come from an earlier shard count). Errors when the plan itself is inconsistent: a shard out of
    /// range, or a key planned twice.
    pub fn compute(
        shards: u32,
        planned: impl IntoIterator<Item = (u32, K)>,
        committed: impl IntoIterator<Item = (u32, K)>,
    ) -> Result<Self, SlurmError> {
        let mut entries: BTreeMap<K, Entry> = BTreeMap::new();
        let mut progress: Vec<ShardProgress> = (0..shards)
            .map(|shard| ShardProgress {
                shard,
                planned: 0,
                done: 0,
                duplicated: 0,
            })
            .collect();
        for (shard, key) in planned {
            let p = progress
                .get_mut(shard as usize)
                .ok_or(SlurmError::ShardOutOfRange { shard, shards })?;
            p.planned += 1;
            if let Some(prev) = entries.get(&key) {
                let first = prev.planned.unwrap_or(shard);
                return Err(if first == shard {
                    SlurmError::RepeatedPlannedKey {
                        key: format!("{key:?}"),
                        shard,
                    }
                } else {
                    SlurmError::DuplicatePlannedKey {
                        key: format!("{key:?}"),
                        first,
                        second: shard,
                    }
                });
            }
            entries.insert(
                key,
                Entry {
                    planned: Some(shard),
                    commits: Vec::new(),
                },
            );
        }
        for (shard, key) in committed {
            entries
                .entry(key)
                .or_insert(Entry {
                    planned: None,
                    commits: Vec::new(),
                })
                .commits
                .push(shard);
        }
        let mut missing = Vec::new();
        let mut duplicates = Vec::new();
        let mut unexpected = Vec::new();
        for (key, mut e) in entries {
            e.commits.sort_unstable();
            if let Some(s) = e.planned {
                let p = &mut progress[s as usize];
                match e.commits.len() {
                    0 => missing.push((s, key.clone())),
                    1 => p.done += 1,
                    _ => {
                        p.done += 1;
                        p.duplicated += 1;
                    }
                }
            }
            if e.commits.len() > 1 {
                duplicates.push(Duplicate {
                    key: key.clone(),
                    planned_shard: e.planned,
                    committed_by: e.commits.clone(),
                });
            }
            if e.planned.is_none() {
                unexpected.push(Unexpected {
                    key,
                    committed_by: e.commits,
                });
            }
        }
        missing.sort_by(|a, b| a.0.cmp(&b.0).then_with(|| a.1.cmp(&b.1)));
        Ok(Coverage {
            shards: progress,
            missing,
            duplicates,
            unexpected,
        })
    }

    /// True when every planned job is committed exactly once and nothing else is committed.
    pub fn is_complete(&self) -> bool {
        self.missing.is_empty() && self.duplicates.is_empty() && self.unexpected.is_empty()
    }

    /// Shards with planned jobs that nobody committed, ascending.
    pub fn incomplete_shards(&self) -> Vec<u32> {
        self.shards
            .iter()
            .filter(|p| p.state() != ShardState::Complete)
            .map(|p| p.shard)
            .collect()
    }

    /// The incomplete shards as an `--array` list of global shard indices (`1,3,5,7-10`); for split
    /// arrays map them to per-array task ids with [`crate::ArrayPlan::resubmissions`].
    pub fn resubmit_list(&self) -> ArrayList {
        ArrayList::from_ids(self.incomplete_shards())
    }

    /// (planned, done) summed over all shards.
    pub fn totals(&self) -> (usize, usize) {
        self.shards
            .iter()
            .fold((0, 0), |(p, d), s| (p + s.planned, d + s.done))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A plan of 12 keys "k0".."k11" over 4 shards (key i in shard i % 4).
    fn plan() -> Vec<(u32, String)> {
        (0..12u32).map(|i| (i % 4, format!("k{i:02}"))).collect()
    }

    #[test]
    fn complete_when_every_key_committed_once() {
        let c = Coverage::compute(4, plan(), plan()).unwrap();
        assert!(c.is_complete());
        assert!(c.incomplete_shards().is_empty());
        assert_eq!(c.totals(), (12, 12));
        assert!(c
            .shards
            .iter()
            .all(|s| s.state() == ShardState::Complete && s.planned == 3));
    }

    #[test]
    fn a_key_planned_twice_is_the_studys_repeat_in_one_shard_and_a_planner_bug_across_two() {
        let mut same = plan();
        same.push((1, "k01".to_string()));
        let err = Coverage::compute(4, same, plan()).unwrap_err();
        assert!(
            matches!(&err, SlurmError::RepeatedPlannedKey { shard: 1, .. }),
            "{err:?}"
        );
        assert!(err.to_string().contains("twice"), "{err}");
        let mut across = plan();
        across.push((2, "k01".to_string()));
        let err = Coverage::compute(4, across, plan()).unwrap_err();
        assert!(
            matches!(
                &err,
                SlurmError::DuplicatePlannedKey {
                    first: 1,
                    second: 2,
                    ..
                }
            ),
            "{err:?}"
        );
    }

    #[test]
    fn missing_shards_and_partial_ones() {
        // Shard 1 never ran; shard 3 committed one of its three keys.
        let committed: Vec<_> = plan()
            .into_iter()
            .filter(|(s, k)| *s == 0 || *s == 2 || k == "k03")
            .collect();
        let c = Coverage::compute(4, plan(), committed).unwrap();
        assert!(!c.is_complete());
        assert_eq!(c.incomplete_shards(), vec![1, 3]);
        assert_eq!(c.resubmit_list().to_string(), "1,3");
        assert_eq!(c.shards[1].state(), ShardState::NotStarted);
        assert_eq!(c.shards[3].state(), ShardState::Partial);
        assert_eq!(c.shards[3].done, 1);
        let missing: Vec<_> = c.missing.iter().map(|(s, k)| format!("{s}:{k}")).collect();
        assert_eq!(missing, ["1:k01", "1:k05", "1:k09", "3:k07", "3:k11"]);
        assert_eq!(c.totals(), (12, 7));
    }

    #[test]
    fn duplicates_and_unexpected_keys_are_reported() {
        let mut committed = plan();
        committed.push((2, "k02".into())); // shard 2 committed k02 twice
        committed.push((7, "k05".into())); // an old 8-shard run also committed k05
        committed.push((0, "old".into())); // a key from an earlier version of the study
        let c = Coverage::compute(4, plan(), committed).unwrap();
        assert!(!c.is_complete());
        assert!(
            c.incomplete_shards().is_empty(),
            "every planned key is there"
        );
        assert_eq!(
            c.duplicates,
            vec![
                Duplicate {
                    key: "k02".to_string(),
                    planned_shard: Some(2),
                    committed_by: vec![2, 2]
                },
                Duplicate {
                    key: "k05".to_string(),
                    planned_shard: Some(1),
                    committed_by: vec![1, 7]
                },
            ]
        );
        assert_eq!(
            c.unexpected,
            vec![Unexpected {
                key: "old".to_string(),
                committed_by: vec![0]
            }]
        );
        assert_eq!(c.shards[2].duplicated, 1);
        assert_eq!(c.shards[1].duplicated, 1);
    }

    #[test]
    fn changed_shard_count_is_judged_by_key() {
        // Committed under 2 shards; checked against the 4-shard plan.
        let committed: Vec<_> = (0..12u32).map(|i| (i % 2, format!("k{i:02}"))).collect();
        let c = Coverage::compute(4, plan(), committed).unwrap();
        assert!(c.is_complete());
    }

    #[test]
    fn inconsistent_plans_are_errors() {
        let e = Coverage::compute(2, vec![(2u32, "a")], Vec::new()).unwrap_err();
        assert!(matches!(
            e,
            SlurmError::ShardOutOfRange {
                shard: 2,
                shards: 2
            }
        ));
        let e = Coverage::compute(2, vec![(0u32, "a"), (1, "a")], Vec::new()).unwrap_err();
        assert!(
            e.to_string().contains("shard 0 and again in shard 1"),
            "{e}"
        );
    }

    #[test]
    fn empty_shards_are_complete() {
        let c = Coverage::compute(3, vec![(0u32, 1u64)], vec![(0u32, 1u64)]).unwrap();
        assert_eq!(c.shards[2].state(), ShardState::Complete);
        assert!(c.is_complete());
    }

    proptest! {
        /// Counting by brute force agrees: done + missing = planned per shard; complete iff each planned
        /// key has exactly one commit and no other key has any.
        #[test]
        fn agrees_with_brute_force(
            n_keys in 1usize..60,
            shards in 1u32..8,
            commits in proptest::collection::vec((0u32..10, 0usize..80), 0..150),
        ) {
            let planned: Vec<(u32, usize)> = (0..n_keys).map(|k| ((k as u32 * 7) % shards, k)).collect();
            let c = Coverage::compute(shards, planned.clone(), commits.clone()).unwrap();
            let count = |k: usize| commits.iter().filter(|(_, c)| *c == k).count();
            for p in &c.shards {
                let mine: Vec<usize> = planned.iter().filter(|(s, _)| *s == p.shard).map(|(_, k)| *k).collect();
                prop_assert_eq!(p.planned, mine.len());
                prop_assert_eq!(p.done, mine.iter().filter(|&&k| count(k) >= 1).count());
                prop_assert_eq!(p.duplicated, mine.iter().filter(|&&k| count(k) >= 2).count());
            }
            let exact = (0..n_keys).all(|k| count(k) == 1) && commits.iter().all(|(_, k)| *k < n_keys);
            prop_assert_eq!(c.is_complete(), exact);
            prop_assert_eq!(c.missing.len(), (0..n_keys).filter(|&k| count(k) == 0).count());
        }
    }
}
