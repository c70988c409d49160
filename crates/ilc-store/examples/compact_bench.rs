//! Times [`ilc_store::compact`] (the merge `ilc-sweep collect --compact` and every writer's
//! `finish` run) on copies of a results folder: the best of `ILC_COMPACT_REPEAT` runs (default
//! 5), each on a fresh copy, so the source folder is never changed. `ILC_COMPACT_KEEP=DIR` keeps
//! the last compacted copy as DIR (to compare two builds' files).
//!
//! `cargo run --release -p ilc-store --example compact_bench -- SRC`
//!
//! A folder with something to merge: run a study's shards into one folder, e.g.
//! `for i in 0 1 2 3; do ilc-sweep run STUDY --out SRC --shard $i/4; done`.

use std::path::Path;
use std::time::Instant;

use ilc_store::{compact, WriterOptions};

fn copy_dir(from: &Path, to: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(to)?;
    for entry in std::fs::read_dir(from)? {
        let entry = entry?;
        let target = to.join(entry.file_name());
        if entry.file_type()?.is_dir() {
            copy_dir(&entry.path(), &target)?;
        } else {
            std::fs::copy(entry.path(), target)?;
        }
    }
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let Some(src) = std::env::args().nth(1) else {
        eprintln!("usage: compact_bench SRC (a results folder; it is copied, not changed)");
        std::process::exit(2);
    };
    let repeat: usize = std::env::var("ILC_COMPACT_REPEAT")
        .ok()
        .and_then(|r| r.parse().ok())
        .unwrap_or(5);
    let tmp = std::env::temp_dir().join(format!("ilc-compact-bench-{}", std::process::id()));
    let mut times = Vec::new();
    let mut report = None;
    for _ in 0..repeat.max(1) {
        let _ = std::fs::remove_dir_all(&tmp);
        copy_dir(Path::new(&src), &tmp)?;
        let t0 = Instant::now();
        report = Some(compact(&tmp, "bench", &WriterOptions::default())?);
        times.push(t0.elapsed().as_secs_f64());
    }
    match std::env::var_os("ILC_COMPACT_KEEP") {
        Some(keep) => std::fs::rename(&tmp, keep)?,
        None => std::fs::remove_dir_all(&tmp)?,
    }
    times.sort_by(f64::total_cmp);
    println!(
        "compact_bench {src}: best {:.1} ms, median {:.1} ms ({} runs); {:?}",
        times[0] * 1e3,
        times[times.len() / 2] * 1e3,
        times.len(),
        report.expect("at least one run")
    );
    Ok(())
}
