//! `ilc-sweep check STUDY...`: validate study files.

use std::path::PathBuf;

use ilc_study::Study;

use crate::exit::Exit;

/// Arguments of `check`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Study files (TOML) to validate.
    #[arg(required = true, value_name = "STUDY")]
    studies: Vec<PathBuf>,
}

/// Validates every study: prints `STUDY: ok (N jobs)` on stdout for a valid one and its
/// diagnostics on stderr for an invalid one. Exit 0 when all are valid, 2 otherwise.
pub fn run(args: Args) -> anyhow::Result<Exit> {
    let mut worst = Exit::Ok;
    for path in &args.studies {
        match Study::from_file(path) {
            Ok(study) => match study.job_count() {
                Ok(n) => println!(
                    "{}: ok ({n} job{})",
                    path.display(),
                    if n == 1 { "" } else { "s" }
                ),
                Err(e) => {
                    eprintln!("{}: {e}", path.display());
                    worst = Exit::BadInput;
                }
            },
            Err(e) => {
                eprintln!("{e}");
                worst = Exit::BadInput;
            }
        }
    }
    Ok(worst)
}
