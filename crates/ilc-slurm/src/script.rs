//! sbatch scripts for running a study as Slurm job arrays, one script per array, plus a submit script.
//!
//! Each array task runs
//! `ilc-sweep run STUDY --shard $((SLURM_ARRAY_TASK_ID + OFFSET))/N --out DIR --threads ${SLURM_CPUS_PER_TASK:-1}`
//! with an explicit, 0-based shard index rather than `--shard auto`: the offset makes split arrays work,
//! and a resubmission of a few tasks (`sbatch --array=3,7 SCRIPT`, whose SLURM_ARRAY_TASK_COUNT is 2)
//! still runs shards 3 and 7 of N.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::array::{ArrayChunk, ArrayPlan, ArraySpec, DEFAULT_MAX_ARRAY_SIZE};
use crate::{SlurmError, TimeLimit};

/// Seconds before the time limit at which Slurm sends USR1 to the batch shell (`--signal=B:USR1@120`).
pub const DEFAULT_SIGNAL_LEAD_SECS: u32 = 120;

/// The folder, under the results folder, that holds the scripts (`_` keeps dataset readers such as
/// pyarrow from reading it as data).
pub const SLURM_DIR_NAME: &str = "_slurm";

/// The file, in the script folder, recording the options the scripts were rendered from, so that
/// `collect` can rebuild the plan and print resubmission commands.
pub const OPTIONS_FILE: &str = "options.json";

/// Version of the options record's layout.
const OPTIONS_FORMAT: u32 = 1;

/// Where a MaxArraySize came from, for the script header.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MaxArraySizeSource {
    /// Read from `scontrol show config` on the cluster.
    Cluster,
    /// Given by the user.
    User,
    /// Not known: Slurm's default ([`DEFAULT_MAX_ARRAY_SIZE`]) was assumed.
    Assumed,
}

/// What to run and how to ask Slurm for it.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SbatchOptions {
    /// The study file (absolute).
    pub study: PathBuf,
    /// The results folder every task writes into (absolute, on a filesystem shared by all nodes).
    pub out_dir: PathBuf,
    /// The `ilc-sweep` binary the tasks run (absolute, visible from every node).
    pub binary: PathBuf,
    /// Number of shards N (array tasks in all).
    pub shards: u32,
    /// At most this many tasks at once (`%K`); with several arrays they are chained so the bound holds overall.
    pub throttle: Option<u32>,
    /// CPUs per task; the task runs that many worker threads.
    pub cpus_per_task: u32,
    /// Time limit per task (`--time`); `None` leaves the partition's default.
    pub time: Option<TimeLimit>,
    /// Partition (`--partition`); `None` leaves the cluster's default.
    pub partition: Option<String>,
    /// Job name; `None` derives `ilc-<study file stem>`.
    pub job_name: Option<String>,
    /// Seconds before the limit at which the task is told (USR1) to commit and exit.
    pub signal_lead_secs: u32,
    /// MaxArraySize and where it came from; `None` assumes Slurm's default.
    pub max_array_size: Option<(u32, MaxArraySizeSource)>,
    /// Further sbatch options, one `#SBATCH` line each (for example `--account=abc`, `--mem=8G`).
    pub extra: Vec<String>,
    /// Where the scripts and logs go; `None` means `OUT/_slurm`.
    pub script_dir: Option<PathBuf>,
}

impl SbatchOptions {
    /// Options with the defaults: 1 CPU per task, no throttle, no time limit or partition, USR1 120 s
    /// before the limit, MaxArraySize assumed to be Slurm's default.
    pub fn new(
        study: impl Into<PathBuf>,
        out_dir: impl Into<PathBuf>,
        binary: impl Into<PathBuf>,
        shards: u32,
    ) -> Self {
        SbatchOptions {
            study: study.into(),
            out_dir: out_dir.into(),
            binary: binary.into(),
            shards,
            throttle: None,
            cpus_per_task: 1,
            time: None,
            partition: None,
            job_name: None,
            signal_lead_secs: DEFAULT_SIGNAL_LEAD_SECS,
            max_array_size: None,
            extra: Vec::new(),
            script_dir: None,
        }
    }

    /// Where the scripts of results folder `out_dir` go by default (`OUT/_slurm`).
    pub fn default_script_dir(out_dir: &Path) -> PathBuf {
        out_dir.join(SLURM_DIR_NAME)
    }

    /// The options as the JSON record [`SbatchPlan::write`] leaves beside the scripts.
    pub fn to_record(&self) -> String {
        let rec = OptionsRecord {
            format: OPTIONS_FORMAT,
            options: self.clone(),
        };
        // Serialising plain data with string keys cannot fail.
        serde_json::to_string_pretty(&rec).unwrap_or_default() + "\n"
    }

    /// Reads back a record written by [`SbatchPlan::write`] (`path` names it in errors).
    pub fn from_record(text: &str, path: &Path) -> Result<Self, SlurmError> {
        let bad = |reason: String| SlurmError::BadRecord {
            path: path.to_path_buf(),
            reason,
        };
        let rec: OptionsRecord = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
        if rec.format != OPTIONS_FORMAT {
            return Err(bad(format!(
                "format {} is not {OPTIONS_FORMAT}",
                rec.format
            )));
        }
        Ok(rec.options)
    }

    /// Loads the options that scripts for results folder `out_dir` were written with (from
    /// `OUT/_slurm/options.json`); `Ok(None)` when no scripts were written there.
    pub fn load(out_dir: &Path) -> Result<Option<Self>, SlurmError> {
        let path = Self::default_script_dir(out_dir).join(OPTIONS_FILE);
        match std::fs::read_to_string(&path) {
            Ok(text) => Self::from_record(&text, &path).map(Some),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(source) => Err(SlurmError::Io { path, source }),
        }
    }
}

#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct OptionsRecord {
    format: u32,
    options: SbatchOptions,
}

/// One array's sbatch script.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ArrayScript {
    /// The array (shard offset and task count).
    pub chunk: ArrayChunk,
    /// Where the script is meant to be written.
    pub path: PathBuf,
    /// The script.
    pub text: String,
}

/// The rendered scripts of a study: one per array, and a submit script that submits them all.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SbatchPlan {
    /// How the shards were split into arrays.
    pub arrays: ArrayPlan,
    /// The array scripts, in shard order.
    pub scripts: Vec<ArrayScript>,
    /// Path of the submit script.
    pub submit_path: PathBuf,
    /// The submit script: runs sbatch on each array script (chained with `afterany` when throttled).
    pub submit_text: String,
    /// The folder holding the scripts.
    pub script_dir: PathBuf,
    /// The folder the tasks' `%A_%a.out` logs go to; it must exist before the jobs start.
    pub log_dir: PathBuf,
    /// The options the plan was rendered from (recorded beside the scripts by [`SbatchPlan::write`]).
    pub options: SbatchOptions,
}

impl SbatchPlan {
    /// Creates the script and log folders, writes every script (mode 0755 on Unix) and the options
    /// record ([`OPTIONS_FILE`]); returns the paths of the scripts written, the submit script last.
    pub fn write(&self) -> Result<Vec<PathBuf>, SlurmError> {
        for dir in [&self.script_dir, &self.log_dir] {
            std::fs::create_dir_all(dir).map_err(|source| SlurmError::Io {
                path: dir.clone(),
                source,
            })?;
        }
        let mut written = Vec::new();
        let files = self
            .scripts
            .iter()
            .map(|s| (&s.path, &s.text))
            .chain(std::iter::once((&self.submit_path, &self.submit_text)));
        for (path, text) in files {
            write_executable(path, text)?;
            written.push(path.clone());
        }
        let record = self.script_dir.join(OPTIONS_FILE);
        let io = |source| SlurmError::Io {
            path: record.clone(),
            source,
        };
        let tmp = record.with_extension("tmp");
        std::fs::write(&tmp, self.options.to_record()).map_err(io)?;
        std::fs::rename(&tmp, &record).map_err(io)?;
        Ok(written)
    }

    /// `sbatch --array=... SCRIPT` commands that rerun the given (global, 0-based) shards, one per array
    /// holding any of them; the task ids are local to each array and keep the throttle.
    pub fn resubmit_commands(&self, shards: &[u32]) -> Result<Vec<String>, SlurmError> {
        Ok(self
            .arrays
            .resubmissions(shards)?
            .into_iter()
            .map(|r| {
                let spec = ArraySpec {
                    ids: r.task_ids,
                    throttle: self.options.throttle,
                };
                format!(
                    "sbatch --array={spec} {}",
                    sh_quote(&lossy(&self.scripts[r.chunk.index].path))
                )
            })
            .collect())
    }
}

fn write_executable(path: &Path, text: &str) -> Result<(), SlurmError> {
    let io = |source| SlurmError::Io {
        path: path.to_path_buf(),
        source,
    };
    // Write beside, then rename: a reader (or sbatch) never sees half a script.
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).map_err(io)?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&tmp, std::fs::Permissions::from_mode(0o755)).map_err(io)?;
    }
    std::fs::rename(&tmp, path).map_err(io)
}

fn lossy(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

/// Quotes `s` for a POSIX shell: unchanged when it is made only of safe characters, else in single quotes.
pub fn sh_quote(s: &str) -> String {
    let safe = |c: char| c.is_ascii_alphanumeric() || "/._-+,:@=%".contains(c);
    if !s.is_empty() && s.chars().all(safe) {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

fn absolute_utf8(field: &'static str, path: &Path) -> Result<String, SlurmError> {
    if !path.is_absolute() {
        return Err(SlurmError::RelativePath {
            field,
            path: path.to_path_buf(),
        });
    }
    path.to_str()
        .map(str::to_string)
        .ok_or_else(|| SlurmError::NonUtf8Path {
            field,
            path: path.to_path_buf(),
        })
}

/// Checks a value that goes into an `#SBATCH` line: no white space, quotes, backslashes or (where it
/// is a file-name pattern) `%`.
fn sbatch_safe(
    field: &'static str,
    value: &str,
    allow_percent: bool,
    fix: &'static str,
) -> Result<(), SlurmError> {
    let bad = value.chars().find(|&c| {
        c.is_whitespace() || c.is_control() || "\"'\\".contains(c) || (!allow_percent && c == '%')
    });
    match bad {
        Some(bad) => Err(SlurmError::UnsafeSbatchValue {
            field,
            value: value.to_string(),
            bad,
            fix,
        }),
        None => Ok(()),
    }
}

fn default_job_name(study: &Path) -> String {
    let stem = study
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let clean: String = stem
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "._-".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    if clean.is_empty() {
        "ilc-sweep".to_string()
    } else {
        format!("ilc-{clean}")
    }
}

/// Validates the options and renders the scripts (nothing is written; see [`SbatchPlan::write`]).
pub fn render(opts: &SbatchOptions) -> Result<SbatchPlan, SlurmError> {
    if opts.throttle == Some(0) {
        return Err(SlurmError::ZeroThrottle);
    }
    if opts.cpus_per_task == 0 {
        return Err(SlurmError::ZeroCpus);
    }
    if opts.signal_lead_secs == 0 || opts.signal_lead_secs > 65_535 {
        return Err(SlurmError::BadSignalLead(opts.signal_lead_secs));
    }
    if let Some(TimeLimit::Seconds(s)) = opts.time {
        if s <= u64::from(opts.signal_lead_secs) {
            return Err(SlurmError::TimeShorterThanSignalLead {
                time: TimeLimit::Seconds(s).to_string(),
                lead: opts.signal_lead_secs,
            });
        }
    }
    let study = absolute_utf8("STUDY", &opts.study)?;
    let out = absolute_utf8("--out", &opts.out_dir)?;
    let binary = absolute_utf8("binary", &opts.binary)?;
    let script_dir = opts
        .script_dir
        .clone()
        .unwrap_or_else(|| opts.out_dir.join(SLURM_DIR_NAME));
    let script_dir_text = absolute_utf8("script folder", &script_dir)?;
    let log_dir = script_dir.join("logs");
    let log_pattern = format!("{}/%A_%a.out", absolute_utf8("log folder", &log_dir)?);
    sbatch_safe(
        "--out",
        &script_dir_text,
        false,
        "the task logs go under the results folder: choose one without spaces, quotes or '%'",
    )?;
    if let Some(p) = &opts.partition {
        sbatch_safe(
            "--partition",
            p,
            false,
            "give a partition name as `sinfo -s` lists it",
        )?;
    }
    let job_name = match &opts.job_name {
        Some(n) => {
            sbatch_safe(
                "--job-name",
                n,
                false,
                "use letters, digits, '.', '_' and '-'",
            )?;
            n.clone()
        }
        None => default_job_name(&opts.study),
    };
    for e in &opts.extra {
        if !e.starts_with('-') {
            return Err(SlurmError::BadExtraOption(e.clone()));
        }
        sbatch_safe(
            "--sbatch-option",
            e,
            true,
            "give one option per --sbatch-option, without spaces",
        )?;
    }

    let (max, max_source) = opts
        .max_array_size
        .unwrap_or((DEFAULT_MAX_ARRAY_SIZE, MaxArraySizeSource::Assumed));
    let arrays = ArrayPlan::new(opts.shards, max)?;
    let n_arrays = arrays.chunks().len();
    let file_name = |c: &ArrayChunk| {
        if n_arrays == 1 {
            format!("{job_name}.sbatch")
        } else {
            format!("{job_name}.{}.sbatch", c.index)
        }
    };
    let submit_path = script_dir.join("submit.sh");
    let submit_text_path = sh_quote(&lossy(&submit_path));
    let max_note = match max_source {
        MaxArraySizeSource::Cluster => format!("MaxArraySize {max} from scontrol show config"),
        MaxArraySizeSource::User => format!("MaxArraySize {max} as given"),
        MaxArraySizeSource::Assumed => format!("MaxArraySize {max} assumed, Slurm's default"),
    };

    let scripts = arrays
        .chunks()
        .iter()
        .map(|c| {
            let path = script_dir.join(file_name(c));
            let text = render_array(&ArrayParts {
                opts,
                chunk: c,
                n_arrays,
                study: &study,
                out: &out,
                binary: &binary,
                job_name: &job_name,
                log_pattern: &log_pattern,
                path_text: &sh_quote(&lossy(&path)),
                submit_text_path: &submit_text_path,
                max_note: &max_note,
            });
            ArrayScript {
                chunk: *c,
                path,
                text,
            }
        })
        .collect::<Vec<_>>();
    let submit_text = render_submit(opts, &scripts, &study, &max_note);
    Ok(SbatchPlan {
        arrays,
        scripts,
        submit_path,
        submit_text,
        script_dir,
        log_dir,
        options: opts.clone(),
    })
}

struct ArrayParts<'a> {
    opts: &'a SbatchOptions,
    chunk: &'a ArrayChunk,
    n_arrays: usize,
    study: &'a str,
    out: &'a str,
    binary: &'a str,
    job_name: &'a str,
    log_pattern: &'a str,
    path_text: &'a str,
    submit_text_path: &'a str,
    max_note: &'a str,
}

fn shard_range(c: &ArrayChunk) -> String {
    if c.len == 1 {
        format!("shard {}", c.offset)
    } else {
        format!("shards {}-{}", c.offset, c.offset + c.len - 1)
    }
}

fn render_array(p: &ArrayParts<'_>) -> String {
    let o = p.opts;
    let c = p.chunk;
    let n = o.shards;
    let lead = o.signal_lead_secs;
    let mut s = String::new();
    let spec = ArraySpec {
        ids: c.all_ids(),
        throttle: o.throttle,
    };
    let mut line = |t: &str| {
        s.push_str(t);
        s.push('\n');
    };
    line("#!/bin/bash");
    line(&format!(
        "# ilc-sweep study {}: {} of {n} (array {} of {}; {}).",
        p.study,
        shard_range(c),
        c.index + 1,
        p.n_arrays,
        p.max_note
    ));
    line(&format!(
        "# Written by `ilc-sweep slurm`. Array task i runs shard i + {} (0-based).",
        c.offset
    ));
    if p.n_arrays > 1 {
        line(&format!(
            "# Submit every array with: bash {}",
            p.submit_text_path
        ));
    }
    line(&format!("# Submit: sbatch {}", p.path_text));
    line(&format!(
        "# Rerun some tasks (ids local to this array, as `ilc-sweep collect` prints them): sbatch --array=3,7-9 {}",
        p.path_text
    ));
    line(&format!("#SBATCH --job-name={}", p.job_name));
    line(&format!("#SBATCH --array={spec}"));
    line("#SBATCH --ntasks=1");
    line(&format!("#SBATCH --cpus-per-task={}", o.cpus_per_task));
    if let Some(t) = o.time {
        line(&format!("#SBATCH --time={t}"));
    }
    if let Some(part) = &o.partition {
        line(&format!("#SBATCH --partition={part}"));
    }
    line(&format!("#SBATCH --output={}", p.log_pattern));
    line("#SBATCH --open-mode=append");
    line(&format!("#SBATCH --signal=B:USR1@{lead}"));
    line("#SBATCH --requeue");
    for e in &o.extra {
        line(&format!("#SBATCH {e}"));
    }
    line("set -u");
    line(&format!("shards={n}"));
    line(&format!("offset={}", c.offset));
    line("if [ -z \"${SLURM_ARRAY_TASK_ID:-}\" ]; then");
    line("  echo \"ilc-sweep: $0 is a Slurm array job script: submit it with sbatch\" >&2");
    line("  exit 2");
    line("fi");
    line("shard=$((SLURM_ARRAY_TASK_ID + offset))");
    line("if [ \"$shard\" -ge \"$shards\" ]; then");
    line(&format!(
        "  echo \"ilc-sweep: array task $SLURM_ARRAY_TASK_ID is shard $shard, outside this array's {}: resubmit with the --array list that ilc-sweep collect prints\" >&2",
        shard_range(c)
    ));
    line("  exit 2");
    line("fi");
    line("echo \"ilc-sweep: shard $shard/$shards as ${SLURM_ARRAY_JOB_ID:-?}_${SLURM_ARRAY_TASK_ID} (job ${SLURM_JOB_ID:-?}, restart ${SLURM_RESTART_COUNT:-0}) on $(hostname) at $(date '+%Y-%m-%dT%H:%M:%S%z')\"");
    line(&format!(
        "# exec: the batch shell becomes ilc-sweep, so the USR1 that Slurm sends the batch shell {lead} s before the"
    ));
    line("# time limit reaches ilc-sweep itself, which commits the jobs it has finished and exits; a rerun resumes.");
    let mut exec = String::new();
    let _ = write!(
        exec,
        "exec {} run {} --shard \"$shard/$shards\" --out {} --threads \"${{SLURM_CPUS_PER_TASK:-1}}\"",
        sh_quote(p.binary),
        sh_quote(p.study),
        sh_quote(p.out)
    );
    line(&exec);
    s
}

fn render_submit(
    opts: &SbatchOptions,
    scripts: &[ArrayScript],
    study: &str,
    max_note: &str,
) -> String {
    let mut s = String::new();
    let chained = opts.throttle.is_some() && scripts.len() > 1;
    let _ = writeln!(s, "#!/bin/bash");
    let _ = writeln!(
        s,
        "# Submits ilc-sweep study {study}: {} shards in {} array(s) ({max_note}).",
        opts.shards,
        scripts.len()
    );
    if chained {
        let _ = writeln!(
            s,
            "# Throttled to {} tasks at once: each array starts after the previous one ends (afterany).",
            opts.throttle.unwrap_or(1)
        );
    }
    let _ = writeln!(s, "set -euo pipefail");
    let _ = writeln!(s, "prev=");
    for sc in scripts {
        let dep = if chained {
            "${prev:+--dependency=afterany:$prev} "
        } else {
            ""
        };
        let _ = writeln!(
            s,
            "prev=$(sbatch --parsable {dep}{})",
            sh_quote(&lossy(&sc.path))
        );
        let _ = writeln!(s, "prev=${{prev%%;*}}");
        let _ = writeln!(s, "echo \"{}: array job $prev\"", shard_range(&sc.chunk));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quoting() {
        assert_eq!(sh_quote("/a/b-c_d.toml"), "/a/b-c_d.toml");
        assert_eq!(sh_quote("/my dir/x"), "'/my dir/x'");
        assert_eq!(sh_quote("it's"), r"'it'\''s'");
        assert_eq!(sh_quote(""), "''");
        assert_eq!(sh_quote("$HOME"), "'$HOME'");
    }

    #[test]
    fn job_name_from_study_stem() {
        assert_eq!(
            default_job_name(Path::new("/s/gain sweep.toml")),
            "ilc-gain_sweep"
        );
        assert_eq!(default_job_name(Path::new("/s/quick.toml")), "ilc-quick");
        assert_eq!(default_job_name(Path::new("/")), "ilc-sweep");
    }
}
