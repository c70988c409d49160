//! `ilc-sweep slurm STUDY --shards N [--out DIR] ...`: writes the sbatch scripts that run a study as a
//! Slurm job array (one task per shard, all writing into one results folder) and prints how to submit.

use std::path::{Component, Path, PathBuf};

use anyhow::Context;
use ilc_slurm::{query_max_array_size, render, MaxArraySizeSource, SbatchOptions, TimeLimit};
use ilc_study::Study;

use crate::exit::{Exit, UsageError};

/// Arguments of `slurm`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The study file (TOML); must be on a filesystem every node sees.
    #[arg(value_name = "STUDY")]
    study: PathBuf,
    /// Number of shards (array tasks); each task runs `ilc-sweep run STUDY --shard I/N`.
    #[arg(long, value_name = "N")]
    shards: u32,
    /// Results folder shared by all tasks (default: the study's `output.dir`); the scripts go to DIR/_slurm/.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// At most K tasks at once (`--array=...%K`; chained across split arrays).
    #[arg(long, value_name = "K")]
    throttle: Option<u32>,
    /// CPUs per task; each task runs that many worker threads.
    #[arg(long, value_name = "C", default_value_t = 1)]
    cpus_per_task: u32,
    /// Time limit per task, in any sbatch format (`30` minutes, `4:00:00`, `1-12:00:00`); the task gets
    /// USR1 120 s before it, commits and exits.
    #[arg(long, value_name = "T", value_parser = parse_time)]
    time: Option<TimeLimit>,
    /// Partition to submit to (default: the cluster's default).
    #[arg(long, value_name = "P", value_parser = parse_partition)]
    partition: Option<String>,
    /// The cluster's MaxArraySize (default: read from `scontrol show config`, else Slurm's 1001).
    #[arg(long, value_name = "M")]
    max_array_size: Option<u32>,
}

/// Most job arrays (sbatch scripts) one `ilc-sweep slurm` writes.
const MAX_ARRAYS: u32 = 1000;

/// `--time`: one of sbatch's time formats (refused while parsing the command line, before anything
/// is written).
fn parse_time(text: &str) -> Result<TimeLimit, String> {
    TimeLimit::parse(text).map_err(|e| {
        // clap names the option and the value itself
        let msg = e.to_string();
        msg.strip_prefix(&format!("--time '{text}': "))
            .map_or(msg.clone(), str::to_string)
    })
}

/// `--partition`: a partition name, not empty or white space only (`--partition ''` would write
/// `#SBATCH --partition=`, which sbatch rejects at submission).
fn parse_partition(text: &str) -> Result<String, String> {
    if text.trim().is_empty() {
        return Err(
            "expected a partition name as `sinfo -s` lists it (for example `compute`); \
                    leave --partition out to use the cluster's default partition"
                .to_string(),
        );
    }
    Ok(text.to_string())
}

/// Canonical absolute form of results folder `dir`, which need not exist yet (nothing is created):
/// the longest existing ancestor canonicalised, followed by the rest of `dir` with `.` and `..`
/// resolved (they name folders that do not exist, so no symbolic link can be involved). This is
/// the path that `dir.canonicalize()` gives once the folder is created.
fn absolute_dir(dir: &Path) -> anyhow::Result<PathBuf> {
    let base = if dir.is_absolute() {
        dir.to_path_buf()
    } else {
        std::env::current_dir()
            .context("finding the current folder")?
            .join(dir)
    };
    // The longest prefix of `base` that exists (the root always does), canonicalised.
    let comps: Vec<Component> = base.components().collect();
    let mut found = None;
    for k in (1..=comps.len()).rev() {
        let prefix: PathBuf = comps[..k].iter().collect();
        match prefix.canonicalize() {
            Ok(c) => {
                found = Some((c, k));
                break;
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotADirectory => {
                return Err(not_a_folder(dir))
            }
            Err(e) => return Err(e).with_context(|| format!("resolving {}", dir.display())),
        }
    }
    let (canonical, k) =
        found.with_context(|| format!("resolving {}: no part of it exists", dir.display()))?;
    if !canonical.is_dir() {
        return Err(not_a_folder(dir));
    }
    let mut out = canonical;
    for c in &comps[k..] {
        match c {
            Component::CurDir => {}
            Component::ParentDir => {
                out.pop();
            }
            c => out.push(c),
        }
    }
    Ok(out)
}

/// The store's error for a results path that is (or lies under) a file: exit 2, one message.
fn not_a_folder(path: &Path) -> anyhow::Error {
    ilc_store::StoreError::NotAFolder {
        path: path.to_path_buf(),
    }
    .into()
}

/// Create results folder `out` (an absolute path from [`absolute_dir`]).
fn create_dir(out: &Path) -> anyhow::Result<()> {
    if let Err(e) = std::fs::create_dir_all(out) {
        if matches!(
            e.kind(),
            std::io::ErrorKind::NotADirectory | std::io::ErrorKind::AlreadyExists
        ) {
            return Err(not_a_folder(out));
        }
        return Err(e).with_context(|| format!("creating {}", out.display()));
    }
    Ok(())
}

/// Writes the scripts.
pub fn run(args: Args) -> anyhow::Result<Exit> {
    if args.shards == 0 {
        return Err(UsageError("--shards must be at least 1".into()).into());
    }
    if args.cpus_per_task == 0 {
        return Err(UsageError("--cpus-per-task must be at least 1".into()).into());
    }
    // each task runs `ilc-sweep run --threads $SLURM_CPUS_PER_TASK`, which takes at most this many
    if args.cpus_per_task as usize > crate::cmd::MAX_THREADS {
        return Err(UsageError(format!(
            "--cpus-per-task {} is more than the {} worker threads a task's `ilc-sweep run` starts",
            args.cpus_per_task,
            crate::cmd::MAX_THREADS
        ))
        .into());
    }
    if args.throttle == Some(0) {
        return Err(UsageError("--throttle must be at least 1".into()).into());
    }
    // Validate the study before writing anything.
    let study = Study::from_file(&args.study)?;
    let jobs = study.job_count()?;
    let study_path = args
        .study
        .canonicalize()
        .with_context(|| format!("resolving {}", args.study.display()))?;
    let out = absolute_dir(args.out.as_deref().unwrap_or(&study.output.dir))?;
    let binary = std::env::current_exe()
        .and_then(|p| p.canonicalize())
        .context("finding the path of this ilc-sweep binary")?;
    let mut opts = SbatchOptions::new(study_path, &out, binary, args.shards);
    opts.throttle = args.throttle;
    opts.cpus_per_task = args.cpus_per_task;
    opts.time = args.time;
    opts.partition = args.partition;
    opts.max_array_size = match args.max_array_size {
        Some(m) => Some((m, MaxArraySizeSource::User)),
        None => match query_max_array_size() {
            Ok(found) => found.map(|m| (m, MaxArraySizeSource::Cluster)),
            Err(e) => {
                eprintln!("warning: could not read MaxArraySize ({e}); assuming Slurm's default");
                None
            }
        },
    };
    // one sbatch script per array of at most MaxArraySize tasks: a mistyped shard count
    // (`--shards 4294967295`) would render and write millions of scripts (gigabytes) first
    let max = opts
        .max_array_size
        .map_or(ilc_slurm::DEFAULT_MAX_ARRAY_SIZE, |(m, _)| m);
    if max > 0 && args.shards.div_ceil(max) > MAX_ARRAYS {
        return Err(UsageError(format!(
            "--shards {} needs {} job arrays of at most {max} tasks (MaxArraySize); ilc-sweep writes at most {MAX_ARRAYS}: use fewer shards",
            args.shards,
            args.shards.div_ceil(max)
        ))
        .into());
    }
    if u64::from(args.shards) > jobs {
        return Err(UsageError(format!(
            "--shards {} is more than the study's {jobs} jobs; use at most {jobs} (more shards would only add empty tasks)",
            args.shards
        ))
        .into());
    }
    // Every check is done (render refuses paths and values sbatch cannot take): only now is
    // anything created, so a refused invocation leaves no trace.
    let plan = render(&opts)?;
    create_dir(&out)?;
    let written = plan.write()?;
    println!(
        "study {}: {jobs} jobs in {} shards, {} array(s) (MaxArraySize {}), results -> {}",
        study.name,
        args.shards,
        plan.scripts.len(),
        plan.arrays.max_array_size(),
        out.display()
    );
    for p in &written {
        println!("wrote {}", p.display());
    }
    println!("submit with:\n  bash {}", plan.submit_path.display());
    println!(
        "then: ilc-sweep status {0}   (while it runs)\n      ilc-sweep collect {0}  (when it is done)",
        out.display()
    );
    Ok(Exit::Ok)
}
