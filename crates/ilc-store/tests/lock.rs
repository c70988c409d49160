//! The folder lock: a live holder is refused with a typed error naming it; a dead holder's (or a reused
//! pid's) lock is taken over and reported; another host's lock is refused with instructions.

mod common;

use std::path::Path;
use std::process::Command;

use common::{small_options, spec};
use ilc_store::{LockInfo, OpenMode, ResultsWriter, SignalLayout, StoreError};

fn open(dir: &Path) -> ilc_store::Result<(ResultsWriter, ilc_store::OpenReport)> {
    ResultsWriter::open(
        dir,
        spec("h", SignalLayout::SISO),
        OpenMode::Resume,
        small_options(),
    )
}

fn start_ticks(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    stat[stat.rfind(')')? + 1..]
        .split_whitespace()
        .nth(19)?
        .parse()
        .ok()
}

fn plant_lock(dir: &Path, info: &LockInfo) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("_lock"), serde_json::to_string(info).unwrap()).unwrap();
}

fn this_host() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .unwrap()
        .trim()
        .to_string()
}

#[test]
fn a_second_writer_is_refused_while_the_first_lives_and_admitted_after() {
    let tmp = tempfile::tempdir().unwrap();
    let (w, _) = open(tmp.path()).unwrap();
    let lock: LockInfo =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("_lock")).unwrap()).unwrap();
    assert_eq!(lock.pid, std::process::id());
    assert_eq!(&lock, w.lock_info());
    assert_eq!(
        (lock.hostname.as_str(), lock.proc_start_ticks),
        (this_host().as_str(), start_ticks(lock.pid))
    );
    match open(tmp.path()) {
        Err(StoreError::LockHeld { pid, .. }) => assert_eq!(pid, std::process::id()),
        other => panic!("expected LockHeld, got {:?}", other.map(|_| ())),
    }
    w.finish().unwrap();
    assert!(
        !tmp.path().join("_lock").exists(),
        "finish releases the lock"
    );
    let (_w, report) = open(tmp.path()).unwrap();
    assert!(report.took_over_lock.is_none());
}

#[test]
fn a_live_foreign_holder_is_refused_with_its_pid_and_start() {
    let tmp = tempfile::tempdir().unwrap();
    let mut child = Command::new("sleep").arg("30").spawn().unwrap();
    let info = LockInfo {
        pid: child.id(),
        hostname: this_host(),
        started_unix_ms: 1_700_000_000_000,
        proc_start_ticks: start_ticks(child.id()),
        tool_version: "x".into(),
    };
    plant_lock(tmp.path(), &info);
    let result = open(tmp.path());
    child.kill().unwrap();
    child.wait().unwrap();
    let err = result.map(|_| ()).unwrap_err();
    assert!(matches!(err, StoreError::LockHeld { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains(&format!("pid {}", info.pid)) && msg.contains("2023-11-14 22:13:20 UTC"),
        "{msg}"
    );
    assert!(
        tmp.path().join("_lock").exists(),
        "a live holder's lock is left alone"
    );
}

#[test]
fn a_dead_holders_lock_is_taken_over_and_reported() {
    let tmp = tempfile::tempdir().unwrap();
    let mut child = Command::new("true").spawn().unwrap();
    let pid = child.id();
    child.wait().unwrap();
    assert!(!Path::new(&format!("/proc/{pid}")).exists());
    let info = LockInfo {
        pid,
        hostname: this_host(),
        started_unix_ms: 1,
        proc_start_ticks: Some(12345),
        tool_version: "x".into(),
    };
    plant_lock(tmp.path(), &info);
    let (w, report) = open(tmp.path()).unwrap();
    assert_eq!(report.took_over_lock, Some(info));
    drop(w);
    assert!(!tmp.path().join("_lock").exists());
}

#[test]
fn a_reused_pid_is_recognised_by_its_start_tick() {
    let tmp = tempfile::tempdir().unwrap();
    let me = std::process::id();
    let info = LockInfo {
        pid: me,
        hostname: this_host(),
        started_unix_ms: 1,
        proc_start_ticks: start_ticks(me).map(|t| t + 7),
        tool_version: "x".into(),
    };
    plant_lock(tmp.path(), &info);
    let (_w, report) = open(tmp.path()).unwrap();
    assert_eq!(report.took_over_lock, Some(info));
}

#[test]
fn another_hosts_lock_is_refused_with_instructions() {
    let tmp = tempfile::tempdir().unwrap();
    let info = LockInfo {
        pid: 1,
        hostname: "node-17.cluster".into(),
        started_unix_ms: 1,
        proc_start_ticks: None,
        tool_version: "x".into(),
    };
    plant_lock(tmp.path(), &info);
    let err = open(tmp.path()).map(|_| ()).unwrap_err();
    assert!(matches!(err, StoreError::LockedOnOtherHost { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("node-17.cluster") && msg.contains("delete") && msg.contains("_lock"),
        "{msg}"
    );
}

#[test]
fn an_unreadable_lock_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("_lock"), b"garbage").unwrap();
    let err = open(tmp.path()).map(|_| ()).unwrap_err();
    assert!(matches!(err, StoreError::LockUnreadable { .. }), "{err}");
}
