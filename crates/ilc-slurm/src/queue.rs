//! What Slurm's queue says about a plan's array tasks (for `ilc-sweep status`): `squeue` output parsed
//! into tasks, and tasks mapped back to shards through the script each one runs.

use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};
use std::process::Command;

use crate::{SbatchPlan, SlurmError};

/// The squeue arguments whose output [`parse_squeue`] reads: one line per array task (`-r`), tab-separated
/// array job id, array task id, state, reason, working directory and command (the script path, as given
/// to sbatch: relative paths stay relative to the working directory).
pub const SQUEUE_ARGS: [&str; 4] = ["-h", "-r", "-o", "%F\t%K\t%T\t%r\t%Z\t%o"];

/// One queued (pending, running, completing, ...) job or array task.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct QueuedTask {
    /// The array's job id (the job id itself for a job that is not an array).
    pub array_job_id: u64,
    /// The array task id; `None` for a job that is not an array.
    pub task_id: Option<u32>,
    /// Slurm's state name: PENDING, RUNNING, COMPLETING, SUSPENDED, ...
    pub state: String,
    /// Why it waits (`Priority`, `Resources`, `JobArrayTaskLimit`, `Dependency`, `None`, ...).
    pub reason: String,
    /// The batch script, made absolute against the working directory; `None` for `--wrap` jobs.
    pub script: Option<PathBuf>,
}

/// Parses the output of `squeue` run with [`SQUEUE_ARGS`]. Blank lines are skipped; a line with fewer
/// than six fields or a non-numeric job id is an error quoting the line.
pub fn parse_squeue(text: &str) -> Result<Vec<QueuedTask>, SlurmError> {
    let mut tasks = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let bad = |reason: &str| SlurmError::BadSqueueLine {
            line: i + 1,
            text: line.to_string(),
            reason: reason.to_string(),
        };
        let f: Vec<&str> = line.splitn(6, '\t').collect();
        if f.len() != 6 {
            return Err(bad("expected 6 tab-separated fields"));
        }
        let array_job_id = f[0]
            .trim()
            .parse::<u64>()
            .map_err(|_| bad("the array job id is not a number"))?;
        let task_id = match f[1].trim() {
            "N/A" | "" => None,
            t => Some(
                t.parse::<u32>()
                    .map_err(|_| bad("the array task id is not a number"))?,
            ),
        };
        let script = match f[5] {
            "(null)" | "" => None,
            cmd => Some(normalize(&Path::new(f[4]).join(cmd))),
        };
        tasks.push(QueuedTask {
            array_job_id,
            task_id,
            state: f[2].trim().to_string(),
            reason: f[3].trim().to_string(),
            script,
        });
    }
    Ok(tasks)
}

/// Removes `.` and resolves `..` without touching the filesystem (the script may live on another host).
fn normalize(p: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => {
                out.pop();
            }
            other => out.push(other),
        }
    }
    out
}

/// Runs `squeue --me` with [`SQUEUE_ARGS`] and parses it.
pub fn query_queue() -> Result<Vec<QueuedTask>, SlurmError> {
    let out = Command::new("squeue")
        .arg("--me")
        .args(SQUEUE_ARGS)
        .output()
        .map_err(|e| SlurmError::Squeue {
            status: "could not start".into(),
            stderr: e.to_string(),
        })?;
    if !out.status.success() {
        return Err(SlurmError::Squeue {
            status: out.status.to_string(),
            stderr: String::from_utf8_lossy(&out.stderr).trim().to_string(),
        });
    }
    parse_squeue(&String::from_utf8_lossy(&out.stdout))
}

impl SbatchPlan {
    /// The queued tasks that run this plan's shards, by shard: a task belongs to the plan when its script
    /// is one of the plan's scripts, and runs shard `offset + task id` of that script's array.
    pub fn queued_shards<'q>(&self, queue: &'q [QueuedTask]) -> BTreeMap<u32, &'q QueuedTask> {
        let mut by_shard = BTreeMap::new();
        for t in queue {
            let (Some(script), Some(id)) = (&t.script, t.task_id) else {
                continue;
            };
            let Some(s) = self.scripts.iter().find(|s| normalize(&s.path) == *script) else {
                continue;
            };
            if id < s.chunk.len {
                by_shard.insert(s.chunk.offset + id, t);
            }
        }
        by_shard
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{render, MaxArraySizeSource, SbatchOptions};

    /// Real `squeue --me -h -r -o '%F\t%K\t%T\t%r\t%Z\t%o'` output (Slurm 22.05, localhost cluster): a
    /// throttled array, a resubmission by relative path, a `--wrap` job.
    const QUEUE: &str = "13\t1\tPENDING\tPriority\t/tmp/q\t/tmp/q/my script.sbatch\n\
                         14\t4\tRUNNING\tNone\t/tmp/q\t../q/my script.sbatch\n\
                         8\tN/A\tPENDING\tResources\t/root\t(null)\n\
                         7\t5\tPENDING\tJobArrayTaskLimit\t/tmp/q\t/tmp/q/my script.sbatch\n";

    #[test]
    fn parses_real_output() {
        let q = parse_squeue(QUEUE).unwrap();
        assert_eq!(q.len(), 4);
        assert_eq!(
            q[1],
            QueuedTask {
                array_job_id: 14,
                task_id: Some(4),
                state: "RUNNING".into(),
                reason: "None".into(),
                script: Some(PathBuf::from("/tmp/q/my script.sbatch")),
            }
        );
        assert_eq!(q[2].task_id, None);
        assert_eq!(q[2].script, None);
        assert_eq!(q[3].reason, "JobArrayTaskLimit");
        assert!(parse_squeue("\n\n").unwrap().is_empty());
    }

    #[test]
    fn bad_lines_are_errors_with_their_number() {
        let e = parse_squeue("1\t2\tRUNNING\n").unwrap_err().to_string();
        assert!(e.contains("line 1") && e.contains("6 tab-separated"), "{e}");
        let e = parse_squeue("\nx\t1\tR\tNone\t/\t/s\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 2") && e.contains("array job id"), "{e}");
        let e = parse_squeue("1\t1-3\tR\tNone\t/\t/s\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("array task id"), "{e}");
    }

    #[test]
    fn maps_tasks_to_shards_through_their_script() {
        let mut o = SbatchOptions::new("/s/study.toml", "/tmp/res", "/b/ilc-sweep", 10);
        o.max_array_size = Some((4, MaxArraySizeSource::User));
        let plan = render(&o).unwrap();
        let queue = "20\t0\tRUNNING\tNone\t/x\t/tmp/res/_slurm/ilc-study.0.sbatch\n\
                     21\t3\tPENDING\tPriority\t/tmp/res/_slurm\tilc-study.1.sbatch\n\
                     22\t1\tPENDING\tDependency\t/tmp/res\t./_slurm/../_slurm/ilc-study.2.sbatch\n\
                     23\t2\tRUNNING\tNone\t/tmp\tother.sbatch\n\
                     24\t3\tPENDING\tNone\t/x\t/tmp/res/_slurm/ilc-study.2.sbatch\n";
        let q = parse_squeue(queue).unwrap();
        let m = plan.queued_shards(&q);
        let got: Vec<(u32, u64, &str)> = m
            .iter()
            .map(|(s, t)| (*s, t.array_job_id, t.state.as_str()))
            .collect();
        // Shard 0 (array 0, task 0), shard 7 (array 1, task 3), shard 9 (array 2, task 1). Task 3 of the
        // last array (2 tasks) is not a shard of this plan, nor is the other script's task.
        assert_eq!(
            got,
            [(0, 20, "RUNNING"), (7, 21, "PENDING"), (9, 22, "PENDING")]
        );
    }
}
