//! Merging committed part files into fewer, larger ones. Every part is sorted by (job key, trial), so a
//! k-way merge keeps that order; the merged files replace their sources in one manifest commit, after which
//! the sources are deleted and the merged files renamed into place (a crash in between is finished by the
//! next open).

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::path::Path;

use crate::error::{Result, StoreError};
use crate::key::JobKey;
use crate::layout::{remove_file, table_dir};
use crate::manifest::{write_manifest, Manifest, PartEntry};
use crate::record::{CurveRows, JobRow, SignalRows};
use crate::rows::{PartRows, TableRow};
use crate::schema::Table;
use crate::sink::{discard, publish, sync_staging, PartSink, StagedPart, WriteCtx};

/// Merge `victims` (committed parts of `T`'s table, by file name) into files of about `split_rows` rows,
/// commit the replacement and publish it. `manifest` is updated in place only once the commit is durable.
pub(crate) fn merge_parts<T: TableRow>(
    dir: &Path,
    ctx: &WriteCtx,
    manifest: &mut Manifest,
    victims: &[PartEntry],
    split_rows: u64,
) -> Result<()> {
    let table = T::TABLE;
    if victims.len() < 2 && victims.iter().all(|v| v.rows <= split_rows) {
        return Ok(());
    }
    let tdir = table_dir(dir, table);
    let mut sources = Vec::with_capacity(victims.len());
    for v in victims {
        sources.push(PartRows::<T>::open(
            tdir.join(&v.file),
            &ctx.schemas,
            ctx.batch_rows,
        )?);
    }
    let mut next_part = manifest.next_part;
    let staged = {
        let mut sink = PartSink::<T>::new(ctx, dir, &mut next_part, split_rows);
        let mut heads: Vec<Option<T>> = Vec::with_capacity(sources.len());
        let mut heap: BinaryHeap<Reverse<((JobKey, u32), usize)>> = BinaryHeap::new();
        for (i, src) in sources.iter_mut().enumerate() {
            let head = src.next().transpose()?;
            if let Some(row) = &head {
                heap.push(Reverse((row.sort_key(), i)));
            }
            heads.push(head);
        }
        while let Some(Reverse((_, i))) = heap.pop() {
            if let Some(row) = heads[i].take() {
                sink.push(row)?;
            }
            if let Some(row) = sources[i].next().transpose()? {
                heap.push(Reverse((row.sort_key(), i)));
                heads[i] = Some(row);
            }
        }
        sink.finish()?
    };
    let rows_in: u64 = victims.iter().map(|v| v.rows).sum();
    let rows_out: u64 = staged.iter().map(|s| s.entry.rows).sum();
    if rows_in != rows_out {
        discard(&staged);
        return Err(StoreError::BadPart {
            path: tdir,
            table: table.name(),
            reason: format!(
                "merging {} parts read {rows_out} rows, the manifest lists {rows_in}",
                victims.len()
            ),
        });
    }
    let mut next = manifest.clone();
    next.generation += 1;
    next.next_part = next_part;
    let parts = next.parts_mut(table);
    parts.retain(|p| !victims.iter().any(|v| v.file == p.file));
    parts.extend(staged.iter().map(|s| s.entry.clone()));
    if let Err(e) =
        sync_staging(dir, &ctx.writer).and_then(|()| write_manifest(dir, &ctx.writer, &next))
    {
        discard(&staged);
        return Err(e);
    }
    *manifest = next;
    finish_replacement(dir, table, victims, &staged)
}

/// After the commit: delete the merged-away sources, then rename the merged files into place.
fn finish_replacement(
    dir: &Path,
    table: Table,
    victims: &[PartEntry],
    staged: &[StagedPart],
) -> Result<()> {
    let tdir = table_dir(dir, table);
    for v in victims {
        remove_file(&tdir.join(&v.file))?;
    }
    publish(staged)
}

/// Size tier of a part: floor(log_fan_in(rows)); parts of one tier are merged together once there are
/// `fan_in` of them, so each row is rewritten about log_fan_in(target / commit size) times.
fn tier(rows: u64, fan_in: usize) -> u32 {
    let fan = fan_in.max(2) as u64;
    let mut t = 0;
    let mut r = rows.max(1);
    while r >= fan {
        r /= fan;
        t += 1;
    }
    t
}

/// Which parts of `table` to merge now, if any: the parts below `target_rows` of the first tier holding at
/// least `fan_in` of them.
pub(crate) fn tiered_victims(
    manifest: &Manifest,
    table: Table,
    fan_in: usize,
    target_rows: u64,
) -> Vec<PartEntry> {
    let small: Vec<&PartEntry> = manifest
        .parts(table)
        .iter()
        .filter(|p| p.rows < target_rows)
        .collect();
    let mut tiers: Vec<u32> = small.iter().map(|p| tier(p.rows, fan_in)).collect();
    tiers.sort_unstable();
    tiers.dedup();
    for t in tiers {
        let group: Vec<PartEntry> = small
            .iter()
            .filter(|p| tier(p.rows, fan_in) == t)
            .map(|p| (*p).clone())
            .collect();
        if group.len() >= fan_in.max(2) {
            return group;
        }
    }
    Vec::new()
}

/// Merge `victims` of `table`, dispatching on the table's record type.
pub(crate) fn merge_table(
    dir: &Path,
    ctx: &WriteCtx,
    manifest: &mut Manifest,
    table: Table,
    victims: &[PartEntry],
    split_rows: u64,
) -> Result<()> {
    match table {
        Table::Jobs => merge_parts::<JobRow>(dir, ctx, manifest, victims, split_rows),
        Table::Curves => merge_parts::<CurveRows>(dir, ctx, manifest, victims, split_rows),
        Table::Signals => merge_parts::<SignalRows>(dir, ctx, manifest, victims, split_rows),
    }
}

#[cfg(test)]
mod tests {
    use super::tier;

    #[test]
    fn tiers_are_logarithmic() {
        assert_eq!(tier(0, 16), 0);
        assert_eq!(tier(15, 16), 0);
        assert_eq!(tier(16, 16), 1);
        assert_eq!(tier(255, 16), 1);
        assert_eq!(tier(256, 16), 2);
        assert_eq!(tier(5000, 16), 3);
    }
}
