//! `ilc-sweep run STUDY [--out DIR] [--shard i/n|auto] [--threads N] [--fresh]`: runs a study
//! (or one shard of it) into a Parquet results folder, resuming what an earlier run committed.
//!
//! SIGINT, SIGTERM and SIGUSR1 (Slurm's warning before the time limit) stop taking jobs; the
//! jobs already finished are committed and the exit code is 3. A second SIGINT exits at once
//! (committed results stay intact; only uncommitted work is lost).

use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use ilc_engine::{EngineOptions, Event, Executor};
use ilc_store::{NormSet, OpenMode, ResultsSpec, ResultsWriter, WriterOptions};
use ilc_study::{ShardSpec, Study};

use crate::exit::{Exit, RepeatedJobs, UsageError};
use crate::records::{job_record, norm_names, signal_layout};

/// How progress is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Progress {
    /// A progress bar on a terminal, plain lines otherwise.
    Auto,
    /// Always a progress bar.
    Bar,
    /// A plain status line every few seconds (for logs and batch jobs).
    Plain,
    /// Nothing but the final summary.
    None,
}

/// Arguments of `run`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The study file (TOML).
    #[arg(value_name = "STUDY")]
    study: PathBuf,
    /// Results folder (default: the study's `output.dir`, i.e. `results/<study name>/`).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Run one shard: `i/n` (jobs whose key is i mod n) or `auto` (from the Slurm array variables).
    #[arg(long, value_name = "i/n|auto")]
    shard: Option<ShardSpec>,
    /// Worker threads (default: all cores).
    #[arg(long, value_name = "N")]
    threads: Option<usize>,
    /// Delete the previous results in DIR and start over (only if DIR is an ilc-sweep results folder).
    #[arg(long)]
    fresh: bool,
    /// Progress display.
    #[arg(long, value_enum, default_value_t = Progress::Auto)]
    progress: Progress,
    /// Commit finished jobs at least this often (seconds); a crash loses at most this much work.
    #[arg(long, value_name = "SECONDS", default_value_t = 2.0)]
    commit_every: f64,
    /// Jobs advanced together in one batch (one GEMM per trial); does not change any result.
    #[arg(long, value_name = "JOBS", default_value_t = 64)]
    batch_jobs: usize,
}

/// Runs the study.
pub fn run(args: Args) -> anyhow::Result<Exit> {
    // Signal handlers first: a signal that arrives while the study loads must not kill us.
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [
        signal_hook::consts::SIGINT,
        signal_hook::consts::SIGTERM,
        signal_hook::consts::SIGUSR1,
    ] {
        // A second SIGINT/SIGTERM while stopping exits immediately with 130.
        if sig != signal_hook::consts::SIGUSR1 {
            signal_hook::flag::register_conditional_shutdown(sig, 130, Arc::clone(&stop))
                .context("installing signal handlers")?;
        }
        signal_hook::flag::register(sig, Arc::clone(&stop))
            .context("installing signal handlers")?;
    }
    crate::cmd::check_threads(args.threads)?;
    // `Duration` holds at most about 1.8e19 s: a larger (or non-positive, or NaN) value is refused
    // here instead of panicking where the commit interval is built.
    let every = match Duration::try_from_secs_f64(args.commit_every) {
        Ok(d) if args.commit_every > 0.0 => d,
        _ => {
            return Err(UsageError(format!(
                "--commit-every must be a positive number of seconds (at most {:?}), got {:?}",
                Duration::MAX.as_secs_f64(),
                args.commit_every
            ))
            .into())
        }
    };
    if args.batch_jobs == 0 {
        return Err(UsageError("--batch-jobs must be at least 1".into()).into());
    }
    let text =
        std::fs::read_to_string(&args.study).map_err(|source| ilc_study::StudyError::Read {
            file: args.study.clone(),
            source,
        })?;
    let study = Study::from_file(&args.study)?;
    let shard = args.shard.map(ShardSpec::resolve_from_env).transpose()?;
    let out = args.out.clone().unwrap_or_else(|| study.output.dir.clone());
    // Everything that can refuse the study or the options comes before the results folder is
    // opened, so a refused run creates or changes nothing there.
    let planned = match shard {
        None => study.job_count()?,
        Some(s) => study.jobs_in(s).count() as u64,
    };
    let exec = Executor::new(
        &study,
        EngineOptions {
            threads: args.threads.unwrap_or(0),
            batch_jobs: args.batch_jobs,
            ..EngineOptions::default()
        },
    )?;

    let names = norm_names(&study.run);
    let n_norms = names.len();
    let layout = signal_layout(&study);
    let spec = ResultsSpec {
        study_text: text.clone(),
        study_hash: study.results_hash(&text),
        tool_version: env!("CARGO_PKG_VERSION").to_string(),
        norms: NormSet::new(names).context("recorded norms")?,
        signals: layout,
    };
    let mode = if args.fresh {
        OpenMode::Fresh
    } else {
        OpenMode::Resume
    };
    // Each shard writes its own namespace of the folder, so the array tasks of a Slurm job can all
    // write one folder at once; an unsharded run is the `main` writer.
    let writer_id = shard.map_or_else(
        || ilc_store::MAIN_WRITER.to_string(),
        |s| ilc_store::shard_writer_id(s.index(), s.count()),
    );
    let (mut writer, report) =
        ResultsWriter::open_as(&out, spec, mode, WriterOptions::default(), &writer_id)
            .with_context(|| format!("opening results folder {}", out.display()))?;
    for w in &report.warnings {
        eprintln!("warning: {w}");
    }
    let committed: Arc<std::collections::HashSet<u128>> =
        Arc::new(writer.committed_keys().iter().copied().collect());

    // The folder may hold other shards' jobs too (shards run one after another into one
    // folder): count only this run's.
    let already = match shard {
        None => committed.len() as u64,
        Some(s) => committed
            .iter()
            .filter(|&&k| s.contains(ilc_study::JobKey(k)))
            .count() as u64,
    };
    let todo = planned.saturating_sub(already);
    writer.reserve(usize::try_from(todo).unwrap_or(usize::MAX));
    let shard_text = shard.map_or(String::new(), |s| format!(" shard {s}"));
    eprintln!(
        "ilc-sweep run: study {}{shard_text}: {planned} jobs, {} already committed, {todo} to run on {} threads -> {}",
        study.name,
        already,
        exec.threads(),
        out.display()
    );

    let show = Display::new(args.progress, todo);
    let start = Instant::now();
    let mut last_commit = Instant::now();
    let mut trials: u64 = 0;
    let mut failed: u64 = 0;
    let (mut converged, mut diverged, mut ill_posed) = (0u64, 0u64, 0u64);
    let jobs: Box<dyn Iterator<Item = ilc_study::Job> + Send> = match shard {
        None => Box::new(study.jobs()),
        Some(s) => Box::new(study.jobs_in(s)),
    };
    let done_set = Arc::clone(&committed);
    // Each result becomes its record on the worker that ran the job; this thread only counts and
    // stores them.
    let finished = |r: ilc_engine::JobResult| Finished {
        index: r.job.index,
        trials: r.outcome.trials_run as u64,
        termination: r.outcome.termination.code(),
        converged: r.outcome.converged,
        diverged: r.outcome.diverged,
        record: job_record(&study, layout, n_norms, r),
    };
    let stats = exec.run_mapped(
        jobs,
        move |job| done_set.contains(&job.key.0),
        &stop,
        finished,
        |ev| -> anyhow::Result<()> {
            match ev {
                Event::JobDone(r) => {
                    trials += r.trials;
                    match r.termination {
                        "invalid_input" => failed += 1,
                        "ill_posed" => ill_posed += 1,
                        _ => {}
                    }
                    converged += r.converged as u64;
                    diverged += r.diverged as u64;
                    let index = r.index;
                    match writer.push(r.record) {
                        Err(ilc_store::StoreError::DuplicateJob { job_key }) => {
                            // Keep what finished before it, then refuse the study.
                            writer.commit()?;
                            return Err(RepeatedJobs(format!(
                                "{}: the plan's job {index} (counting from 0; key {job_key}) repeats an earlier job: {REPEAT_CAUSE}. The jobs finished before it are committed.",
                                args.study.display()
                            ))
                            .into());
                        }
                        other => other?,
                    }
                    show.job_done();
                }
                Event::ChunkDone { .. } => {
                    if last_commit.elapsed() >= every {
                        writer.commit()?;
                        last_commit = Instant::now();
                    }
                    show.tick(trials, start);
                }
            }
            Ok(())
        },
    )?;
    // The last commit; the process exits soon after, so its rows are not freed.
    let manifest = writer.finish_before_exit()?;
    show.finish();
    let secs = start.elapsed().as_secs_f64();
    eprintln!(
        "ilc-sweep run: {} jobs in {secs:.2} s ({:.0} trials/s): {converged} converged, {diverged} diverged, {ill_posed} ill-posed, {failed} failed; {} jobs committed in {}",
        stats.jobs,
        trials as f64 / secs.max(1e-9),
        manifest.committed_jobs,
        out.display()
    );
    // Every planned job is either run or skipped as committed; skipping more jobs than there are
    // committed keys means a committed key is planned twice (a rerun of a study that repeats a job).
    if stats.skipped > already {
        return Err(RepeatedJobs(format!(
            "{}: {} planned jobs repeat jobs already committed: {REPEAT_CAUSE}.",
            args.study.display(),
            stats.skipped - already
        ))
        .into());
    }
    // A signal that arrives after the last job was taken stops nothing: the run is complete.
    let complete = already + stats.jobs >= planned;
    if stats.stopped && stop.load(Ordering::SeqCst) && !complete {
        eprintln!("ilc-sweep run: interrupted; finished jobs are committed. Run the same command again to resume.");
        return Ok(Exit::Interrupted);
    }
    if failed > 0 {
        eprintln!(
            "ilc-sweep run: {failed} jobs could not run; their rows' `error` column says why."
        );
        return Ok(Exit::JobFailures);
    }
    Ok(Exit::Ok)
}

/// A finished job as the run loop takes it: the counts it adds to the summary and its record.
struct Finished {
    /// Plan index (for the message about a repeated job).
    index: u64,
    trials: u64,
    /// ilc-core's `Termination::code`.
    termination: &'static str,
    converged: bool,
    diverged: bool,
    record: ilc_store::JobRecord,
}

/// Why a study can plan one job twice although `check` accepts it, and the fix.
const REPEAT_CAUSE: &str = "two points of its grids give the same job. `check` enumerates grids only up \
to 1,000,000 values, so a larger random draw can repeat a value, and a plant family larger than that can hold \
the same model twice. Use fewer draws, another seed or distinct values";

/// Progress: an indicatif bar, plain lines, or nothing.
enum Display {
    Bar(indicatif::ProgressBar),
    Plain {
        total: u64,
        done: std::cell::Cell<u64>,
        last: std::cell::Cell<Instant>,
    },
    None,
}

impl Display {
    fn new(mode: Progress, total: u64) -> Self {
        let bar = match mode {
            Progress::Auto => std::io::stderr().is_terminal(),
            Progress::Bar => true,
            Progress::Plain => false,
            Progress::None => return Display::None,
        };
        if bar {
            let pb = indicatif::ProgressBar::new(total);
            pb.set_style(
                indicatif::ProgressStyle::with_template(
                    "{elapsed_precise} [{bar:40}] {pos}/{len} jobs ({per_sec}, eta {eta}) {msg}",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                .progress_chars("=> "),
            );
            Display::Bar(pb)
        } else {
            Display::Plain {
                total,
                done: 0.into(),
                last: Instant::now().into(),
            }
        }
    }

    fn job_done(&self) {
        match self {
            Display::Bar(pb) => pb.inc(1),
            Display::Plain { done, .. } => done.set(done.get() + 1),
            Display::None => {}
        }
    }

    fn tick(&self, trials: u64, start: Instant) {
        let rate = trials as f64 / start.elapsed().as_secs_f64().max(1e-9);
        match self {
            Display::Bar(pb) => pb.set_message(format!("{rate:.0} trials/s")),
            Display::Plain { total, done, last } => {
                if last.get().elapsed() >= Duration::from_secs(5) {
                    last.set(Instant::now());
                    eprintln!(
                        "progress: {}/{} jobs, {rate:.0} trials/s, {:.0} s elapsed",
                        done.get(),
                        total,
                        start.elapsed().as_secs_f64()
                    );
                }
            }
            Display::None => {}
        }
    }

    fn finish(&self) {
        if let Display::Bar(pb) = self {
            pb.finish_and_clear();
        }
    }
}
