//! `ilc-sweep summary DIR [--json]`: counts over a results folder's committed jobs.

use std::path::PathBuf;

use ilc_store::ResultsReader;

use crate::exit::Exit;

/// Arguments of `summary`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A results folder written by `ilc-sweep run`.
    #[arg(value_name = "DIR")]
    dir: PathBuf,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

/// Prints the summary.
pub fn run(args: Args) -> anyhow::Result<Exit> {
    let reader = ResultsReader::open(&args.dir)?;
    let s = reader.summary()?;
    if args.json {
        let by: serde_json::Map<String, serde_json::Value> = s
            .by_termination
            .iter()
            .map(|(k, v)| (k.clone(), (*v).into()))
            .collect();
        let v = serde_json::json!({
            "dir": args.dir.display().to_string(),
            "jobs": s.jobs,
            "converged": s.converged,
            "diverged": s.diverged,
            "failed": s.failed,
            "undecided": s.undecided,
            "by_termination": by,
            "theorem_holds": s.theorem_holds,
            "theorem_fails": s.theorem_fails,
            "theorem_unknown": s.theorem_unknown,
            "jobs_with_violations": s.jobs_with_violations,
            "violations": s.violations,
            "jobs_with_violations_paper": s.jobs_with_violations_paper,
            "violations_paper": s.violations_paper,
            "curve_rows": s.curve_rows,
            "signal_rows": s.signal_rows,
        });
        println!("{v}");
        return Ok(Exit::Ok);
    }
    println!("results: {}", args.dir.display());
    println!(
        "jobs: {} ({} converged, {} diverged, {} failed, {} neither)",
        s.jobs, s.converged, s.diverged, s.failed, s.undecided
    );
    for (t, n) in &s.by_termination {
        println!("  termination {t}: {n}");
    }
    println!(
        "sufficient condition (rho_minus > 0, rho_bar < 1): holds for {}, fails for {}, unknown for {}",
        s.theorem_holds, s.theorem_fails, s.theorem_unknown
    );
    println!(
        "bound violations: re-derived rho_bar {} in {} jobs; printed rho_bar {} in {} jobs",
        s.violations, s.jobs_with_violations, s.violations_paper, s.jobs_with_violations_paper
    );
    println!("rows: {} curves, {} signals", s.curve_rows, s.signal_rows);
    Ok(Exit::Ok)
}
