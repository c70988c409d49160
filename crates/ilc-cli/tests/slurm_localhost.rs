//! The real-cluster tests: tests/slurm/smoke.sh (the cluster and the generated scripts) and
//! tests/slurm/e2e.sh (this binary's `slurm`, `run --shard`, `status` and `collect` on a one-node Slurm
//! on localhost, compared with a single-machine run). Both need root (they install and start slurmctld,
//! slurmd and munged); not root, the test prints a loud SKIP and passes. CI runs as root.

use std::path::PathBuf;
use std::process::Command;

fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
}

fn run_script(root: &PathBuf, script: &str) {
    let bin = env!("CARGO_BIN_EXE_ilc-sweep");
    let started = std::time::Instant::now();
    let out = Command::new("bash")
        .arg(script)
        .current_dir(root)
        // e2e.sh uses this binary instead of building a release one, and sizes its signal study to
        // how the binary was built (an optimised one, under `cargo test --release`, gets a longer one).
        .env("ILC_E2E_BIN", bin)
        .env(
            "ILC_E2E_PROFILE",
            if cfg!(debug_assertions) {
                "debug"
            } else {
                "release"
            },
        )
        .output()
        .unwrap_or_else(|e| panic!("cannot start bash {script}: {e}"));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    println!("{stdout}");
    eprintln!("{stderr}");
    assert!(
        out.status.success(),
        "bash {script} failed ({}) after {:.0} s; see its output above",
        out.status,
        started.elapsed().as_secs_f64()
    );
    assert!(
        !stdout.contains("FAILED") && !stderr.contains("FAILED:"),
        "{script} reported a failed check"
    );
    println!(
        "{script}: passed in {:.0} s",
        started.elapsed().as_secs_f64()
    );
}

#[test]
fn smoke_and_end_to_end_on_a_localhost_slurm_cluster() {
    if !is_root() {
        eprintln!(
            "!!!!!!!! SKIPPED slurm_localhost: the localhost Slurm cluster needs root (CI runs as root) !!!!!!!!"
        );
        return;
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    // One cluster at a time: both scripts start slurmd on this host's ports.
    run_script(&root, "tests/slurm/smoke.sh");
    run_script(&root, "tests/slurm/e2e.sh");
}
