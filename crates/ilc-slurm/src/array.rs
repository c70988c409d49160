//! Array task ids: Slurm's `--array` list syntax, and the split of N shards into arrays that each fit
//! the cluster's MaxArraySize.

use std::fmt;
use std::ops::Range;

use crate::SlurmError;

/// Slurm's default MaxArraySize, assumed when the cluster cannot be asked (task ids 0..=1000).
pub const DEFAULT_MAX_ARRAY_SIZE: u32 = 1001;

/// A set of array task ids, kept sorted and without repeats; displays in `--array` syntax with runs
/// collapsed (`[1, 3, 5, 7, 8, 9, 10]` → `1,3,5,7-10`).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ArrayList {
    ids: Vec<u32>,
}

impl ArrayList {
    /// The set of the given ids (any order, repeats dropped).
    pub fn from_ids(ids: impl IntoIterator<Item = u32>) -> Self {
        let mut ids: Vec<u32> = ids.into_iter().collect();
        ids.sort_unstable();
        ids.dedup();
        ArrayList { ids }
    }

    /// The ids, ascending.
    pub fn ids(&self) -> &[u32] {
        &self.ids
    }

    /// Number of ids.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    /// True when there are no ids.
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Parses `1,3,5,7-10` and stepped ranges `0-15:4` (no `%K`; see [`ArraySpec::parse`]).
    pub fn parse(text: &str) -> Result<Self, SlurmError> {
        let bad = |reason: String| SlurmError::BadArrayList {
            value: text.to_string(),
            reason,
        };
        let num = |s: &str| -> Result<u32, SlurmError> {
            if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
                return Err(bad(format!("'{s}' is not a task id")));
            }
            s.parse::<u32>()
                .map_err(|_| bad(format!("'{s}' is too large")))
        };
        if text.trim().is_empty() {
            return Err(bad("empty".into()));
        }
        let mut ids = Vec::new();
        for item in text.trim().split(',') {
            let (range, step) = match item.split_once(':') {
                Some((r, s)) => (r, num(s)?),
                None => (item, 1),
            };
            if step == 0 {
                return Err(bad(format!("step 0 in '{item}'")));
            }
            match range.split_once('-') {
                None => {
                    if step != 1 {
                        return Err(bad(format!("a step needs a range in '{item}'")));
                    }
                    ids.push(num(range)?);
                }
                Some((a, b)) => {
                    let (a, b) = (num(a)?, num(b)?);
                    if a > b {
                        return Err(bad(format!("range '{range}' runs backwards")));
                    }
                    ids.extend((a..=b).step_by(step as usize));
                }
            }
        }
        Ok(ArrayList::from_ids(ids))
    }
}

impl fmt::Display for ArrayList {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut i = 0;
        let mut first = true;
        while i < self.ids.len() {
            let start = self.ids[i];
            let mut j = i;
            while j + 1 < self.ids.len() && self.ids[j + 1] == self.ids[j] + 1 {
                j += 1;
            }
            if !first {
                f.write_str(",")?;
            }
            first = false;
            if j > i {
                write!(f, "{start}-{}", self.ids[j])?;
            } else {
                write!(f, "{start}")?;
            }
            i = j + 1;
        }
        Ok(())
    }
}

/// A full `--array` value: ids plus an optional `%K` throttle (at most K tasks running at once).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ArraySpec {
    /// The task ids.
    pub ids: ArrayList,
    /// The `%K` suffix, if any.
    pub throttle: Option<u32>,
}

impl ArraySpec {
    /// Parses `LIST` or `LIST%K`.
    pub fn parse(text: &str) -> Result<Self, SlurmError> {
        match text.split_once('%') {
            None => Ok(ArraySpec {
                ids: ArrayList::parse(text)?,
                throttle: None,
            }),
            Some((list, k)) => {
                let throttle =
                    k.trim()
                        .parse::<u32>()
                        .ok()
                        .filter(|&k| k > 0)
                        .ok_or_else(|| SlurmError::BadArrayList {
                            value: text.to_string(),
                            reason: format!("throttle '%{k}' must be a whole number of at least 1"),
                        })?;
                Ok(ArraySpec {
                    ids: ArrayList::parse(list)?,
                    throttle: Some(throttle),
                })
            }
        }
    }
}

impl fmt::Display for ArraySpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.ids)?;
        if let Some(k) = self.throttle {
            write!(f, "%{k}")?;
        }
        Ok(())
    }
}

/// One Slurm array of a split plan: array task id `i` (0-based) runs shard `offset + i`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ArrayChunk {
    /// Position of this array in the plan (0, 1, ...).
    pub index: usize,
    /// The shard that array task 0 runs.
    pub offset: u32,
    /// Number of array tasks (ids `0..len`).
    pub len: u32,
}

impl ArrayChunk {
    /// The shards this array runs.
    pub fn shards(&self) -> Range<u32> {
        self.offset..self.offset + self.len
    }

    /// The array task id that runs `shard`, if this array holds it.
    pub fn task_id(&self, shard: u32) -> Option<u32> {
        self.shards().contains(&shard).then(|| shard - self.offset)
    }

    /// The `--array` ids of the whole chunk: `0-(len-1)`.
    pub fn all_ids(&self) -> ArrayList {
        ArrayList::from_ids(0..self.len)
    }
}

/// N shards split into as few arrays as MaxArraySize allows (task ids of an array must be below it),
/// each array starting at task id 0 with its own shard offset.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ArrayPlan {
    shards: u32,
    max_array_size: u32,
    chunks: Vec<ArrayChunk>,
}

/// The array tasks to resubmit in one array of a plan.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Resubmission {
    /// The array (its script) to resubmit.
    pub chunk: ArrayChunk,
    /// The array task ids, local to that array, for `sbatch --array=...`.
    pub task_ids: ArrayList,
}

impl ArrayPlan {
    /// Splits `shards` shards for a cluster whose MaxArraySize is `max_array_size`.
    pub fn new(shards: u32, max_array_size: u32) -> Result<Self, SlurmError> {
        if shards == 0 {
            return Err(SlurmError::ZeroShards);
        }
        if max_array_size == 0 {
            return Err(SlurmError::ArraysDisabled);
        }
        let chunks = (0..shards.div_ceil(max_array_size))
            .map(|index| {
                let offset = index * max_array_size;
                ArrayChunk {
                    index: index as usize,
                    offset,
                    len: max_array_size.min(shards - offset),
                }
            })
            .collect();
        Ok(ArrayPlan {
            shards,
            max_array_size,
            chunks,
        })
    }

    /// Total number of shards.
    pub fn shards(&self) -> u32 {
        self.shards
    }

    /// The MaxArraySize the plan was split for.
    pub fn max_array_size(&self) -> u32 {
        self.max_array_size
    }

    /// The arrays, in shard order.
    pub fn chunks(&self) -> &[ArrayChunk] {
        &self.chunks
    }

    /// The array and local task id that run `shard`.
    pub fn locate(&self, shard: u32) -> Result<(ArrayChunk, u32), SlurmError> {
        if shard >= self.shards {
            return Err(SlurmError::ShardOutOfRange {
                shard,
                shards: self.shards,
            });
        }
        let chunk = self.chunks[(shard / self.max_array_size) as usize];
        Ok((chunk, shard - chunk.offset))
    }

    /// Groups global shard indices into per-array `--array` lists of local task ids (arrays without any
    /// of the shards are left out).
    pub fn resubmissions(&self, shards: &[u32]) -> Result<Vec<Resubmission>, SlurmError> {
        let mut per_chunk: Vec<Vec<u32>> = vec![Vec::new(); self.chunks.len()];
        for &s in shards {
            let (chunk, id) = self.locate(s)?;
            per_chunk[chunk.index].push(id);
        }
        Ok(per_chunk
            .into_iter()
            .zip(&self.chunks)
            .filter(|(ids, _)| !ids.is_empty())
            .map(|(ids, &chunk)| Resubmission {
                chunk,
                task_ids: ArrayList::from_ids(ids),
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn collapses_runs() {
        let l = ArrayList::from_ids([1, 3, 5, 7, 8, 9, 10]);
        assert_eq!(l.to_string(), "1,3,5,7-10");
        assert_eq!(ArrayList::from_ids([9, 8, 8, 0]).to_string(), "0,8-9");
        assert_eq!(ArrayList::from_ids([4]).to_string(), "4");
        assert_eq!(ArrayList::from_ids([]).to_string(), "");
        assert_eq!(ArrayList::from_ids(0..1000).to_string(), "0-999");
    }

    #[test]
    fn parses_lists_ranges_steps_and_throttles() {
        assert_eq!(
            ArrayList::parse("1,3,5,7-10").unwrap().ids(),
            &[1, 3, 5, 7, 8, 9, 10]
        );
        assert_eq!(ArrayList::parse("0-15:4").unwrap().ids(), &[0, 4, 8, 12]);
        let s = ArraySpec::parse("0-3%2").unwrap();
        assert_eq!(s.ids.ids(), &[0, 1, 2, 3]);
        assert_eq!(s.throttle, Some(2));
        assert_eq!(s.to_string(), "0-3%2");
        for (t, why) in [
            ("", "empty"),
            ("1,,2", "not a task id"),
            ("5-3", "backwards"),
            ("1:2", "needs a range"),
            ("0-4:0", "step 0"),
            ("0-3%0", "throttle"),
            ("0-3%x", "throttle"),
            ("a", "not a task id"),
        ] {
            let e = ArraySpec::parse(t).unwrap_err().to_string();
            assert!(e.contains(why), "{t:?}: {e}");
        }
    }

    #[test]
    fn splits_at_max_array_size() {
        let p = ArrayPlan::new(2500, 1001).unwrap();
        let c: Vec<(u32, u32)> = p.chunks().iter().map(|c| (c.offset, c.len)).collect();
        assert_eq!(c, vec![(0, 1001), (1001, 1001), (2002, 498)]);
        assert_eq!(ArrayPlan::new(1001, 1001).unwrap().chunks().len(), 1);
        assert_eq!(ArrayPlan::new(1002, 1001).unwrap().chunks().len(), 2);
        assert_eq!(ArrayPlan::new(3, 1).unwrap().chunks().len(), 3);
        assert!(matches!(ArrayPlan::new(0, 10), Err(SlurmError::ZeroShards)));
        assert!(matches!(
            ArrayPlan::new(5, 0),
            Err(SlurmError::ArraysDisabled)
        ));
    }

    #[test]
    fn resubmissions_use_local_ids() {
        let p = ArrayPlan::new(10, 4).unwrap();
        let r = p.resubmissions(&[9, 1, 3, 8, 2]).unwrap();
        let got: Vec<(usize, String)> = r
            .iter()
            .map(|r| (r.chunk.index, r.task_ids.to_string()))
            .collect();
        assert_eq!(got, vec![(0, "1-3".to_string()), (2, "0-1".to_string())]);
        assert!(matches!(
            p.resubmissions(&[10]),
            Err(SlurmError::ShardOutOfRange {
                shard: 10,
                shards: 10
            })
        ));
    }

    proptest! {
        #[test]
        fn list_display_parses_back(ids in proptest::collection::vec(0u32..5000, 1..200)) {
            let l = ArrayList::from_ids(ids);
            prop_assert_eq!(ArrayList::parse(&l.to_string()).unwrap(), l);
        }

        #[test]
        fn chunks_cover_every_shard_once_within_limits(shards in 1u32..20_000, max in 1u32..3000) {
            let p = ArrayPlan::new(shards, max).unwrap();
            let mut next = 0;
            for c in p.chunks() {
                prop_assert_eq!(c.offset, next);
                prop_assert!(c.len >= 1 && c.len <= max);
                next += c.len;
            }
            prop_assert_eq!(next, shards);
            prop_assert_eq!(p.chunks().len() as u32, shards.div_ceil(max));
            for s in [0, shards / 2, shards - 1] {
                let (c, id) = p.locate(s).unwrap();
                prop_assert_eq!(c.offset + id, s);
                prop_assert!(id < max);
            }
        }
    }
}
