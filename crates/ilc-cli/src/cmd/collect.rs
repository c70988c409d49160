//! `ilc-sweep collect DIR [--compact]`: checks a results folder filled by a Slurm job array against the
//! plan (every planned job committed exactly once), prints the `sbatch --array=...` commands that rerun
//! the missing shards, and marks a complete folder with `DIR/_SUCCESS`.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use anyhow::Context;
use ilc_slurm::{render, Coverage, SbatchOptions, SbatchPlan};
use ilc_store::{parse_shard_writer_id, ResultsReader, StoreError, WriterOptions};
use ilc_study::Study;

use crate::exit::{Exit, UsageError};

/// The marker written into a complete results folder.
pub const SUCCESS_FILE: &str = "_SUCCESS";

/// Arguments of `collect`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A results folder set up by `ilc-sweep slurm` (it has `_slurm/options.json`).
    #[arg(value_name = "DIR")]
    dir: PathBuf,
    /// When complete, also merge all part files into few large sorted ones.
    #[arg(long)]
    compact: bool,
}

/// Shard label of a writer, for coverage reports: the shard index of `shard-I-of-N`, `u32::MAX` for others.
fn writer_shard(id: &str) -> u32 {
    parse_shard_writer_id(id)
        .and_then(|(i, _)| u32::try_from(i).ok())
        .unwrap_or(u32::MAX)
}

/// What `collect` and `status` need: the rendered plan, the study, and what is committed.
pub(crate) struct Collected {
    pub plan: SbatchPlan,
    pub coverage: Coverage<u128>,
    /// Committed jobs per writer id.
    pub by_writer: BTreeMap<String, usize>,
    /// Of each writer's committed jobs, how many some other commit (of it or another writer) also holds;
    /// only writers with such jobs appear.
    pub duplicated_by_writer: BTreeMap<String, usize>,
}

/// The study the folder's plan names: the study file if it still hashes to what the folder holds,
/// else the canonical study text recorded in the folder's manifest.
fn load_study(opts: &SbatchOptions, reader: Option<&ResultsReader>) -> anyhow::Result<Study> {
    let base = opts.study.parent().unwrap_or(Path::new("."));
    let text = std::fs::read_to_string(&opts.study).ok();
    if let Some(r) = reader {
        let m = r.manifest();
        let current = text.as_ref().and_then(|t| {
            Study::from_toml(t, &opts.study, base)
                .ok()
                .filter(|s| s.results_hash(t) == m.study_hash)
        });
        return match current {
            Some(s) => Ok(s),
            None => {
                eprintln!(
                    "note: {} (or a data file it reads) is missing or changed since the run; using the study text recorded in the results",
                    opts.study.display()
                );
                let recorded = Study::from_toml(&m.study_text, &opts.study, base)?;
                if recorded.results_hash(&m.study_text) != m.study_hash {
                    eprintln!(
                        "warning: the data files the study reads (next to {}) changed since the run; the jobs listed as missing are those of the current data",
                        opts.study.display()
                    );
                }
                Ok(recorded)
            }
        };
    }
    match text {
        Some(t) => Ok(Study::from_toml(&t, &opts.study, base)?),
        None => Ok(Study::from_file(&opts.study)?),
    }
}

/// The canonical path of the results folder given to `collect` or `status`; a path that does not
/// exist or is not a folder is a usage error (exit 2), not an I/O failure.
pub(crate) fn results_dir(arg: &Path) -> anyhow::Result<PathBuf> {
    let dir = arg.canonicalize().map_err(|e| {
        UsageError(format!(
            "{}: {}; give the results folder of a Slurm run (the --out given to `ilc-sweep slurm`)",
            arg.display(),
            if e.kind() == std::io::ErrorKind::NotFound {
                "no such folder".to_string()
            } else {
                e.to_string()
            }
        ))
    })?;
    if !dir.is_dir() {
        return Err(UsageError(format!(
            "{} is not a folder; give the results folder of a Slurm run (the --out given to `ilc-sweep slurm`)",
            arg.display()
        ))
        .into());
    }
    Ok(dir)
}

/// Rebuild the plan of `dir` and compute its coverage.
pub(crate) fn collect_state(dir: &Path) -> anyhow::Result<Collected> {
    let opts = SbatchOptions::load(dir)?.ok_or_else(|| {
        UsageError(format!(
            "{} has no {}/_slurm/options.json: it was not set up by `ilc-sweep slurm` (use `ilc-sweep summary` for other results folders)",
            dir.display(),
            dir.display()
        ))
    })?;
    let plan = render(&opts)?;
    let reader = match ResultsReader::open(dir) {
        Ok(r) => Some(r),
        Err(StoreError::NoResults { .. }) => None,
        Err(e) => return Err(e).with_context(|| format!("reading {}", dir.display())),
    };
    let study = load_study(&opts, reader.as_ref())?;
    let shards = opts.shards;
    let planned = study
        .jobs()
        .map(|j| ((j.key.0 % u128::from(shards)) as u32, j.key.0));
    let per_writer = match &reader {
        Some(r) => r.committed_keys_by_writer()?,
        None => Vec::new(),
    };
    let mut committed = Vec::new();
    let mut by_writer = BTreeMap::new();
    for (id, keys) in &per_writer {
        by_writer.insert(id.clone(), keys.len());
        let s = writer_shard(id);
        committed.extend(keys.iter().map(|&k| (s, k)));
    }
    let coverage = Coverage::compute(shards, planned, committed)?;
    let dup_keys: HashSet<u128> = coverage.duplicates.iter().map(|d| d.key).collect();
    let mut duplicated_by_writer = BTreeMap::new();
    if !dup_keys.is_empty() {
        for (id, keys) in &per_writer {
            let n = keys.iter().filter(|k| dup_keys.contains(k)).count();
            if n > 0 {
                duplicated_by_writer.insert(id.clone(), n);
            }
        }
    }
    Ok(Collected {
        plan,
        coverage,
        by_writer,
        duplicated_by_writer,
    })
}

/// Checks coverage, prints resubmissions or marks the folder complete.
pub fn run(args: Args) -> anyhow::Result<Exit> {
    let dir = results_dir(&args.dir)?;
    let c = collect_state(&dir)?;
    let (planned, done) = c.coverage.totals();
    let success = dir.join(SUCCESS_FILE);
    println!(
        "{}: {done} of {planned} planned jobs committed, {} shards",
        dir.display(),
        c.plan.options.shards
    );
    if !c.coverage.is_complete() {
        let _ = std::fs::remove_file(&success);
        let incomplete = c.coverage.incomplete_shards();
        if !incomplete.is_empty() {
            let show: Vec<String> = c
                .coverage
                .shards
                .iter()
                .filter(|p| incomplete.contains(&p.shard))
                .take(20)
                .map(|p| format!("{} ({}/{})", p.shard, p.done, p.planned))
                .collect();
            println!(
                "incomplete shards ({} of {}): {}{}",
                incomplete.len(),
                c.plan.options.shards,
                show.join(", "),
                if incomplete.len() > 20 { ", ..." } else { "" }
            );
            println!("rerun them (they resume from the jobs already committed):");
            for cmd in c.plan.resubmit_commands(&incomplete)? {
                println!("{cmd}");
            }
        }
        if !c.coverage.duplicates.is_empty() {
            let writers: Vec<String> = c
                .duplicated_by_writer
                .iter()
                .map(|(w, n)| format!("{w} {n}"))
                .collect();
            println!(
                "{} jobs are committed more than once (two runs of different shard counts overlapped); \
                 readers see them twice. Run `ilc-sweep run STUDY --fresh --out {}` to redo the study cleanly",
                c.coverage.duplicates.len(),
                dir.display()
            );
            println!("doubly committed jobs by writer: {}", writers.join(", "));
        }
        if !c.coverage.unexpected.is_empty() {
            println!(
                "{} committed jobs are not in the study's plan (the folder mixes another study's results)",
                c.coverage.unexpected.len()
            );
        }
        return Ok(Exit::Incomplete);
    }
    // Complete: no writer may still be running; clean every writer's leftovers.
    let version = env!("CARGO_PKG_VERSION");
    let rec = ilc_store::recover_all(&dir, version)
        .with_context(|| format!("tidying {}", dir.display()))?;
    if !rec.removed.is_empty() {
        println!(
            "removed {} crash leftovers (files no manifest lists; never counted or read):",
            rec.removed.len()
        );
        for p in rec.removed.iter().take(20) {
            println!("  {}", p.strip_prefix(&dir).unwrap_or(p).display());
        }
        if rec.removed.len() > 20 {
            println!("  ...");
        }
    }
    if !rec.rolled_forward.is_empty() {
        println!(
            "moved {} committed parts out of staging (a writer stopped between its commit and the move)",
            rec.rolled_forward.len()
        );
    }
    if args.compact {
        let r = ilc_store::compact(&dir, version, &WriterOptions::default())
            .with_context(|| format!("compacting {}", dir.display()))?;
        println!(
            "compacted: jobs {} -> {} files, curves {} -> {}, signals {} -> {}",
            r.files_before[0],
            r.files_after[0],
            r.files_before[1],
            r.files_after[1],
            r.files_before[2],
            r.files_after[2]
        );
    }
    std::fs::write(&success, format!("{done} jobs\n"))
        .with_context(|| format!("writing {}", success.display()))?;
    println!(
        "complete: every planned job committed exactly once; wrote {}",
        success.display()
    );
    Ok(Exit::Ok)
}
