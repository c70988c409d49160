//! What the cluster allows, read from `scontrol show config`.

use std::process::Command;

use crate::SlurmError;

/// Reads `MaxArraySize` from the text that `scontrol show config` prints
/// (`MaxArraySize            = 1001`); `Ok(None)` when the text has no such line.
pub fn parse_max_array_size(scontrol_show_config: &str) -> Result<Option<u32>, SlurmError> {
    for line in scontrol_show_config.lines() {
        let Some((key, value)) = line.split_once('=') else {
            continue;
        };
        if key.trim() == "MaxArraySize" {
            let v = value.trim();
            return v
                .parse::<u32>()
                .map(Some)
                .map_err(|_| SlurmError::BadMaxArraySize(v.to_string()));
        }
    }
    Ok(None)
}

/// Asks the cluster for its MaxArraySize by running `scontrol show config` (honouring `SLURM_CONF`).
/// `Ok(None)` when `scontrol` is not installed here (generating scripts away from the cluster) or says
/// nothing about it; an error when scontrol runs but fails.
pub fn query_max_array_size() -> Result<Option<u32>, SlurmError> {
    let out = match Command::new("scontrol").args(["show", "config"]).output() {
        Ok(out) => out,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => {
            return Err(SlurmError::Scontrol {
                status: "could not start".into(),
                stderr: e.to_string(),
            })
        }
    };
    if !out.status.success() {
        return Err(SlurmError::Scontrol {
            status: out.status.to_string(),
            stderr: String::from_utf8_lossy(&out.stderr).trim().to_string(),
        });
    }
    parse_max_array_size(&String::from_utf8_lossy(&out.stdout))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An excerpt of real `scontrol show config` output (Slurm 22.05, the localhost test cluster).
    const SHOW_CONFIG: &str = "\
Configuration data as of 2026-12-14T19:00:02
AccountingStorageBackupHost = (null)
AccountingStorageEnforce = none
MaxArraySize            = 1001
MaxDBDMsgs              = 0
MaxJobCount             = 10000
MaxStepCount            = 40000
SchedulerParameters     = batch_sched_delay=0
X11Parameters           = (null)

Slurmctld(primary) at vm is UP
";

    #[test]
    fn reads_max_array_size() {
        assert_eq!(parse_max_array_size(SHOW_CONFIG).unwrap(), Some(1001));
        let big = SHOW_CONFIG.replace("= 1001", "= 4000001");
        assert_eq!(parse_max_array_size(&big).unwrap(), Some(4_000_001));
    }

    #[test]
    fn absent_is_none_and_garbage_is_an_error() {
        assert_eq!(parse_max_array_size("MaxJobCount = 10000\n").unwrap(), None);
        assert_eq!(parse_max_array_size("").unwrap(), None);
        let e = parse_max_array_size("MaxArraySize = lots\n").unwrap_err();
        assert!(e.to_string().contains("'lots'"), "{e}");
        // A key that merely starts with the name is another setting.
        assert_eq!(parse_max_array_size("MaxArraySizeX = 5\n").unwrap(), None);
    }
}
