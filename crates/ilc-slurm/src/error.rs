//! The one error type of ilc-slurm: each variant names the option (as the CLI spells it) or input at fault
//! and says how to fix it.

use std::path::PathBuf;

/// Everything that can go wrong while planning, rendering or writing Slurm job arrays.
#[derive(Debug, thiserror::Error)]
pub enum SlurmError {
    /// `--shards 0`: an array needs at least one task.
    #[error("--shards: must be at least 1 (got 0)")]
    ZeroShards,
    /// `--throttle 0`: Slurm's `%K` must be at least 1.
    #[error("--throttle: must be at least 1 (got 0); leave it out to run as many tasks at once as Slurm allows")]
    ZeroThrottle,
    /// `--cpus-per-task 0`.
    #[error("--cpus-per-task: must be at least 1 (got 0)")]
    ZeroCpus,
    /// A time limit that is not one of Slurm's formats.
    #[error(
        "--time '{value}': not a Slurm time limit ({reason}); use minutes (90), MM:SS, HH:MM:SS (04:00:00), \
         D-HH (2-00), D-HH:MM, D-HH:MM:SS (1-12:00:00) or UNLIMITED"
    )]
    BadTime {
        /// The text given.
        value: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The warning signal would arrive before (or as) the task starts.
    #[error(
        "--time {time}: the task is signalled {lead} s before its time limit to commit and exit, so the limit must \
         be longer than {lead} s; raise --time or lower the signal lead"
    )]
    TimeShorterThanSignalLead {
        /// The time limit, as Slurm spells it.
        time: String,
        /// Seconds before the limit at which USR1 is sent.
        lead: u32,
    },
    /// Slurm accepts signal lead times of 0..=65535 s; 0 would signal at the limit itself.
    #[error("signal lead {0} s: must be between 1 and 65535 seconds")]
    BadSignalLead(u32),
    /// `MaxArraySize=0` disables job arrays on the cluster.
    #[error(
        "the cluster's MaxArraySize is 0, which disables job arrays; ask the administrators, or run shards as \
         separate jobs with `ilc-sweep run STUDY --shard i/N`"
    )]
    ArraysDisabled,
    /// A path that the job must find whatever directory sbatch is run from.
    #[error(
        "{field} '{}': must be an absolute path (a Slurm job runs in the directory sbatch was called from)",
        path.display()
    )]
    RelativePath {
        /// The option holding the path.
        field: &'static str,
        /// The path given.
        path: PathBuf,
    },
    /// A path that cannot be written into a shell script as text.
    #[error("{field} '{}': not valid UTF-8; use a path whose name is UTF-8", path.display())]
    NonUtf8Path {
        /// The option holding the path.
        field: &'static str,
        /// The path given.
        path: PathBuf,
    },
    /// A value that would break an `#SBATCH` line (sbatch splits those lines on white space and reads `%` as
    /// a file-name pattern).
    #[error("{field} '{value}': cannot contain {bad:?} in an #SBATCH line; {fix}")]
    UnsafeSbatchValue {
        /// The option holding the value.
        field: &'static str,
        /// The value given.
        value: String,
        /// The first offending character.
        bad: char,
        /// How to fix it.
        fix: &'static str,
    },
    /// An extra sbatch option that is not an option.
    #[error("--sbatch-option '{0}': must be an sbatch option starting with '-' (for example --account=abc)")]
    BadExtraOption(String),
    /// A job key or shard index that does not belong to the plan.
    #[error("shard {shard}: outside the plan's shards 0..{shards}")]
    ShardOutOfRange {
        /// The shard index given.
        shard: u32,
        /// The number of shards in the plan.
        shards: u32,
    },
    /// The study plans one job key twice within a shard: two points of its grids give the same job
    /// (grids too large for `check` to enumerate can repeat a value). A defect of the study file.
    #[error(
        "the study plans job key {key} twice (in shard {shard}): two points of its grids give the same \
         job; `check` enumerates grids only up to 1,000,000 values, so a larger random draw can repeat a \
         value. Use fewer draws, another seed or distinct values"
    )]
    RepeatedPlannedKey {
        /// The key, as Debug text.
        key: String,
        /// The shard planning it.
        shard: u32,
    },
    /// One key planned in two different shards (a planner bug: a key's shard follows from the key).
    #[error("planned job key {key} appears in shard {first} and again in shard {second}")]
    DuplicatePlannedKey {
        /// The key, as Debug text.
        key: String,
        /// The first shard planning it.
        first: u32,
        /// The second shard planning it.
        second: u32,
    },
    /// A `--array` list that cannot be parsed.
    #[error("--array '{value}': {reason}; write ids and ranges like 1,3,5,7-10 (optionally %K for a throttle)")]
    BadArrayList {
        /// The text given.
        value: String,
        /// What is wrong with it.
        reason: String,
    },
    /// `scontrol show config` printed a MaxArraySize that is not a number.
    #[error("scontrol show config: MaxArraySize '{0}' is not a number")]
    BadMaxArraySize(String),
    /// `scontrol` ran but failed (controller unreachable, bad SLURM_CONF, ...).
    #[error("scontrol show config failed ({status}): {stderr}; pass --max-array-size to skip asking the cluster")]
    Scontrol {
        /// Exit status text.
        status: String,
        /// What scontrol printed on stderr.
        stderr: String,
    },
    /// The options record written beside the scripts cannot be read back.
    #[error("{}: not an ilc-slurm options record ({reason}); rerun `ilc-sweep slurm` to rewrite it", path.display())]
    BadRecord {
        /// The record file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// `squeue` could not run or failed.
    #[error("squeue failed ({status}): {stderr}")]
    Squeue {
        /// Exit status text.
        status: String,
        /// What squeue printed on stderr.
        stderr: String,
    },
    /// A line of squeue output that is not in the expected format.
    #[error("squeue output line {line} '{text}': {reason}")]
    BadSqueueLine {
        /// 1-based line number.
        line: usize,
        /// The line.
        text: String,
        /// What is wrong with it.
        reason: String,
    },
    /// Writing a script (or creating its folder) failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder being written.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
}
