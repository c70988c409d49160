//! Writer locks: `DIR/_lock` for the `main` writer, `DIR/_lock.<id>` for writer `<id>` (one process per
//! writer namespace; several namespaces can write one folder at once). The file holds the holder's pid, host, start
//! time and (on Linux) the kernel's start tick of that pid, so a lock left by a dead process — or by a pid
//! since reused by another program — is recognised as stale and taken over.

use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::error::{io_err, Result, StoreError};
use crate::layout::{lock_file_name, MAIN_WRITER};

/// What the lock file records about its holder.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LockInfo {
    /// Process id of the holder.
    pub pid: u32,
    /// Host name of the holder.
    pub hostname: String,
    /// When the lock was taken, milliseconds since the Unix epoch.
    pub started_unix_ms: u64,
    /// Start time of the holder process in clock ticks since boot (`/proc/PID/stat` field 22), to tell a
    /// live holder from a reused pid; `None` where `/proc` is unavailable.
    pub proc_start_ticks: Option<u64>,
    /// Version of the tool that took the lock.
    pub tool_version: String,
}

impl LockInfo {
    /// The lock start time as `YYYY-MM-DD HH:MM:SS UTC`.
    pub fn started_utc(&self) -> String {
        format_utc(self.started_unix_ms)
    }

    /// Describe this lock for messages.
    pub fn describe(&self) -> String {
        format!(
            "pid {} on {}, started {}",
            self.pid,
            self.hostname,
            self.started_utc()
        )
    }

    fn current(tool_version: &str) -> Self {
        let pid = std::process::id();
        Self {
            pid,
            hostname: hostname(),
            started_unix_ms: SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map(|d| d.as_millis() as u64)
                .unwrap_or(0),
            proc_start_ticks: proc_start_ticks(pid),
            tool_version: tool_version.to_string(),
        }
    }
}

/// Format milliseconds since the epoch as a UTC date and time (civil-from-days, no time-zone database).
pub(crate) fn format_utc(unix_ms: u64) -> String {
    let secs = unix_ms / 1000;
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02} UTC",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// This machine's host name.
pub(crate) fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::fs::read_to_string("/etc/hostname"))
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "unknown-host".to_string())
}

/// Start tick of process `pid` from `/proc/PID/stat` (field 22, after the parenthesised command name).
fn proc_start_ticks(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after_comm = &stat[stat.rfind(')')? + 1..];
    after_comm.split_whitespace().nth(19)?.parse().ok()
}

/// Whether the holder of `info` (on this host) is still running. Without `/proc` liveness cannot be
/// checked and the holder is assumed alive.
fn holder_alive(info: &LockInfo) -> bool {
    if !Path::new("/proc/self").exists() {
        return true;
    }
    if !Path::new(&format!("/proc/{}", info.pid)).exists() {
        return false;
    }
    match (info.proc_start_ticks, proc_start_ticks(info.pid)) {
        (Some(recorded), Some(now)) => recorded == now,
        _ => true,
    }
}

/// An acquired folder lock; released (the file removed, if it is still ours) on drop.
#[derive(Debug)]
pub struct FolderLock {
    path: PathBuf,
    info: LockInfo,
}

impl FolderLock {
    /// Take the lock of results folder `dir` (which must exist). A stale lock (its process is gone from this
    /// host) is taken over and returned as the second value so the caller can say so; a live one, or one
    /// held on another host, is a typed error.
    pub fn acquire(dir: &Path, tool_version: &str) -> Result<(FolderLock, Option<LockInfo>)> {
        Self::acquire_writer(dir, MAIN_WRITER, tool_version)
    }

    /// Take the lock of writer `writer` in results folder `dir` (`DIR/_lock.<writer>`, `DIR/_lock` for
    /// `main`), with the same stale-lock detection as [`FolderLock::acquire`].
    pub fn acquire_writer(
        dir: &Path,
        writer: &str,
        tool_version: &str,
    ) -> Result<(FolderLock, Option<LockInfo>)> {
        let path = dir.join(lock_file_name(writer));
        let info = LockInfo::current(tool_version);
        let text = serde_json::to_string_pretty(&info).expect("lock info serialises");
        let mut took_over = None;
        for _ in 0..4 {
            if create_exclusive(dir, &path, &text, info.pid)? {
                return Ok((FolderLock { path, info }, took_over));
            }
            let held = read_lock(&path)?;
            let Some((held_text, holder)) = held else {
                continue;
            };
            if holder.hostname != info.hostname {
                return Err(StoreError::LockedOnOtherHost {
                    dir: dir.to_path_buf(),
                    writer: writer.to_string(),
                    pid: holder.pid,
                    started: holder.started_utc(),
                    hostname: holder.hostname,
                });
            }
            if holder_alive(&holder) {
                return Err(StoreError::LockHeld {
                    dir: dir.to_path_buf(),
                    writer: writer.to_string(),
                    pid: holder.pid,
                    started: holder.started_utc(),
                    hostname: holder.hostname,
                });
            }
            // Stale: move it aside atomically, and make sure what we moved is the stale lock we judged (not a
            // fresh lock another process took in between); if it is not, put it back and report it as held.
            let aside = dir.join(format!(
                ".lock-stale-{}-{}.tmp",
                info.pid, info.started_unix_ms
            ));
            match std::fs::rename(&path, &aside) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
                Err(e) => return Err(io_err("move aside stale lock", &path)(e)),
            }
            let moved = std::fs::read_to_string(&aside).unwrap_or_default();
            if moved != held_text {
                let _ = std::fs::hard_link(&aside, &path);
                let _ = std::fs::remove_file(&aside);
                let other: Option<LockInfo> = serde_json::from_str(&moved).ok();
                return Err(match other {
                    Some(o) => StoreError::LockHeld {
                        dir: dir.to_path_buf(),
                        writer: writer.to_string(),
                        pid: o.pid,
                        started: o.started_utc(),
                        hostname: o.hostname,
                    },
                    None => StoreError::LockUnreadable {
                        path,
                        reason: "it changed while being taken over".into(),
                    },
                });
            }
            std::fs::remove_file(&aside).map_err(io_err("remove stale lock", &aside))?;
            took_over = Some(holder);
        }
        Err(StoreError::LockUnreadable {
            path,
            reason: "it kept changing while being acquired".into(),
        })
    }

    /// What this lock records.
    pub fn info(&self) -> &LockInfo {
        &self.info
    }

    /// Release the lock now (also done on drop).
    pub fn release(self) {}
}

impl Drop for FolderLock {
    fn drop(&mut self) {
        let ours = std::fs::read_to_string(&self.path)
            .ok()
            .and_then(|t| serde_json::from_str::<LockInfo>(&t).ok())
            .is_some_and(|held| held == self.info);
        if ours {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// Create the lock file with its full content atomically: write a temporary file, then hard-link it to
/// the lock name (which fails if the lock exists). Falls back to `create_new` where hard links are not
/// supported. Returns false if a lock file already exists.
fn create_exclusive(dir: &Path, path: &Path, text: &str, pid: u32) -> Result<bool> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let tmp = dir.join(format!(".lock-{pid}-{n}.tmp"));
    let write = |p: &Path, new: bool| -> std::io::Result<()> {
        let mut f = if new {
            OpenOptions::new().write(true).create_new(true).open(p)?
        } else {
            std::fs::File::create(p)?
        };
        f.write_all(text.as_bytes())?;
        f.sync_all()
    };
    write(&tmp, false).map_err(io_err("write", &tmp))?;
    let linked = std::fs::hard_link(&tmp, path);
    let _ = std::fs::remove_file(&tmp);
    match linked {
        Ok(()) => Ok(true),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(false),
        Err(_) => match write(path, true) {
            Ok(()) => Ok(true),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(false),
            Err(e) => Err(io_err("create", path)(e)),
        },
    }
}

/// Read and parse the lock file; `None` if it vanished meanwhile.
fn read_lock(path: &Path) -> Result<Option<(String, LockInfo)>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(io_err("read", path)(e)),
    };
    let info = serde_json::from_str(&text).map_err(|e| StoreError::LockUnreadable {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    Ok(Some((text, info)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_formatting_matches_known_dates() {
        assert_eq!(format_utc(0), "1970-01-01 00:00:00 UTC");
        assert_eq!(format_utc(951_782_400_000), "2000-02-29 00:00:00 UTC");
        assert_eq!(format_utc(1_700_000_000_123), "2023-11-14 22:13:20 UTC");
    }

    #[test]
    fn own_process_is_alive_and_has_a_start_tick() {
        let me = LockInfo::current("t");
        assert!(me.proc_start_ticks.is_some());
        assert!(holder_alive(&me));
        let reused = LockInfo {
            proc_start_ticks: me.proc_start_ticks.map(|t| t + 1),
            ..me
        };
        assert!(
            !holder_alive(&reused),
            "a different start tick means the pid was reused"
        );
    }
}
