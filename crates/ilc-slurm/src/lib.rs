//! Slurm job arrays for ilc-sweep: the sbatch scripts that run a study's shards as array tasks, the
//! split into several arrays when the shard count exceeds the cluster's MaxArraySize, `--array` lists
//! for resubmitting failed shards, and shard-by-shard coverage of what has been committed.
//!
//! Every array task runs `ilc-sweep run STUDY --shard I/N --out DIR --threads $SLURM_CPUS_PER_TASK`
//! where `I = SLURM_ARRAY_TASK_ID + offset` is the 0-based shard index (the offset is the array's first
//! shard, 0 unless the shards were split into several arrays). The batch shell `exec`s ilc-sweep, so
//! the `--signal=B:USR1@120` warning before the time limit reaches it directly and it can commit and
//! exit; a rerun of the same shard resumes from the committed job keys.
//!
//! # Running a study on a Slurm cluster
//!
//! 1. Put the study file, the `ilc-sweep` binary and the results folder on a filesystem every node
//!    mounts (home, `/shared`, `$SCRATCH`); all three paths go into the scripts as absolute paths.
//! 2. `ilc-sweep slurm STUDY --shards N --cpus-per-task C --time 04:00:00 [--partition P] [--throttle K]
//!    --out DIR` writes `DIR/_slurm/`: one `*.sbatch` script per array (several when N exceeds the
//!    cluster's MaxArraySize, read from `scontrol show config`), `submit.sh` that submits them all,
//!    `options.json` (what `collect` rebuilds the plan from) and `logs/` for the `%A_%a.out` task logs.
//! 3. `bash DIR/_slurm/submit.sh` (or `sbatch DIR/_slurm/NAME.sbatch` when there is one array).
//! 4. While it runs: `ilc-sweep status DIR`, `squeue --me`, `tail DIR/_slurm/logs/*.out`. A task nearing its
//!    time limit gets USR1 120 s before it, commits what it has finished and exits.
//! 5. `ilc-sweep collect DIR` checks that every planned job is committed exactly once and writes
//!    `DIR/_SUCCESS`; otherwise it prints one `sbatch --array=LIST SCRIPT` line per array with shards
//!    to rerun (timed out, failed, never started). Run them, then `collect` again; a rerun resumes from
//!    the jobs already committed, also under another `--shards`.
//! 6. Read the combined results straight from the folder: `pandas.read_parquet("DIR/jobs")`,
//!    `polars.scan_parquet("DIR/jobs/*.parquet")`, DuckDB `SELECT * FROM 'DIR/jobs/*.parquet'`.
//!
//! # Example
//!
//! ```
//! use ilc_slurm::{render, ArrayList, Coverage, MaxArraySizeSource, SbatchOptions, TimeLimit};
//!
//! // 2500 shards on a cluster whose MaxArraySize is 1001: three arrays.
//! let mut opts = SbatchOptions::new("/shared/studies/gains.toml", "/shared/results/gains", "/shared/bin/ilc-sweep", 2500);
//! opts.cpus_per_task = 4;
//! opts.time = Some(TimeLimit::parse("04:00:00")?);
//! opts.throttle = Some(100);
//! opts.max_array_size = Some((1001, MaxArraySizeSource::Cluster));
//! let plan = render(&opts)?;
//! assert_eq!(plan.scripts.len(), 3);
//! let second = &plan.scripts[1].text;
//! assert!(second.contains("#SBATCH --array=0-1000%100\n"));
//! assert!(second.contains("offset=1001\n"));
//! assert!(second.contains("#SBATCH --signal=B:USR1@120\n"));
//! assert!(second.contains("--shard \"$shard/$shards\""));
//!
//! // Shards 1001, 1003 and 2400 failed: one resubmission per array, with ids local to each array.
//! let cmds = plan.resubmit_commands(&[1001, 1003, 2400])?;
//! assert_eq!(cmds, [
//!     "sbatch --array=0,2%100 /shared/results/gains/_slurm/ilc-gains.1.sbatch",
//!     "sbatch --array=398%100 /shared/results/gains/_slurm/ilc-gains.2.sbatch",
//! ]);
//!
//! // Coverage: shard 1 of 3 committed nothing yet.
//! let planned = [(0, "a"), (1, "b"), (2, "c"), (2, "d")];
//! let committed = [(0, "a"), (2, "c"), (2, "d")];
//! let cov = Coverage::compute(3, planned, committed)?;
//! assert!(!cov.is_complete());
//! assert_eq!(cov.resubmit_list().to_string(), "1");
//! assert_eq!(ArrayList::from_ids([1, 3, 5, 7, 8, 9, 10]).to_string(), "1,3,5,7-10");
//! # Ok::<(), ilc_slurm::SlurmError>(())
//! ```

mod array;
mod config;
mod coverage;
mod error;
mod queue;
mod script;
mod time;

pub use array::{
    ArrayChunk, ArrayList, ArrayPlan, ArraySpec, Resubmission, DEFAULT_MAX_ARRAY_SIZE,
};
pub use config::{parse_max_array_size, query_max_array_size};
pub use coverage::{Coverage, Duplicate, ShardProgress, ShardState, Unexpected};
pub use error::SlurmError;
pub use queue::{parse_squeue, query_queue, QueuedTask, SQUEUE_ARGS};
pub use script::{
    render, sh_quote, ArrayScript, MaxArraySizeSource, SbatchOptions, SbatchPlan,
    DEFAULT_SIGNAL_LEAD_SECS, OPTIONS_FILE, SLURM_DIR_NAME,
};
pub use time::TimeLimit;
