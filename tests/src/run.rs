//! Helpers for the tests that drive whole runs: scratch folders, polling, the run's `pids`
//! file and checkpoints, signals, JSON fields.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context, Result};
use serde_json::Value;

/// A fresh folder under the system temp dir for one test's run directory.
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "alsac-e2e-{name}-{}-{}",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0)
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

/// Polls `f` every 50 ms until it returns Some, or fails after `timeout` saying `what`.
pub fn wait_for<T>(what: &str, timeout: Duration, mut f: impl FnMut() -> Option<T>) -> Result<T> {
    let start = Instant::now();
    loop {
        if let Some(v) = f() {
            return Ok(v);
        }
        if start.elapsed() > timeout {
            bail!("timed out after {timeout:?} waiting for {what}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

pub fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

/// The pid of child `name` from the run's `pids` file (0 while it waits for a restart).
pub fn pid_of(run_dir: &Path, name: &str) -> Option<i32> {
    read(&run_dir.join("pids")).lines().find_map(|l| {
        let (n, p) = l.split_once(' ')?;
        (n == name).then(|| p.trim().parse().ok()).flatten()
    })
}

pub fn alive(pid: i32) -> bool {
    // Not a zombie and still there.
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| !s.contains(") Z "))
        .unwrap_or(false)
}

pub fn sigkill(pid: i32) {
    // SAFETY: kill(2) with a pid read from the run's own pids file.
    unsafe {
        libc::kill(pid, libc::SIGKILL);
    }
}

pub fn sigint(pid: i32) {
    // SAFETY: as above.
    unsafe {
        libc::kill(pid, libc::SIGINT);
    }
}

/// Update counts of the complete checkpoints, newest first.
pub fn checkpoints(run_dir: &Path) -> Vec<u64> {
    let mut v: Vec<u64> = std::fs::read_dir(run_dir.join("checkpoints"))
        .map(|d| {
            d.flatten()
                .filter(|e| e.path().join("COMPLETE").is_file())
                .filter_map(|e| e.file_name().to_str()?.strip_prefix("ckpt-")?.parse().ok())
                .collect()
        })
        .unwrap_or_default();
    v.sort_unstable_by(|a, b| b.cmp(a));
    v
}

/// The update count of the newest complete checkpoint, if there is one.
pub fn newest_checkpoint(run_dir: &Path) -> Option<u64> {
    checkpoints(run_dir).first().copied()
}

/// The unsigned integer at `path` in `v` (panics, naming the path, when it is not one).
pub fn u(v: &Value, path: &[&str]) -> u64 {
    let mut x = v;
    for p in path {
        x = &x[*p];
    }
    x.as_u64().unwrap_or_else(|| panic!("{path:?} in {v}"))
}

/// `assets/configs/smoke.toml`: the whole system in seconds.
pub fn smoke_config() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../assets/configs/smoke.toml")
}

/// `received`, `used`, `stale`, `rejected`, `waiting` from the PPO learner's last stop line in
/// its log (`learner: PPO stopped at iteration N: segments received ..`).
pub fn ppo_segment_counts(learner_log: &str) -> Option<[u64; 5]> {
    let line = learner_log
        .lines()
        .rev()
        .find(|l| l.contains("PPO stopped at"))?;
    let mut out = [0u64; 5];
    for (i, key) in ["received ", "used ", "stale ", "rejected ", "waiting "]
        .iter()
        .enumerate()
    {
        let rest = &line[line.find(key)? + key.len()..];
        out[i] = rest
            .split(|c: char| !c.is_ascii_digit())
            .next()?
            .parse()
            .ok()?;
    }
    Some(out)
}

/// Kills the run's learner once a checkpoint at or past `min_update` exists and waits until it
/// resumes (the first line of its log containing `marker` ends with the update it resumed at)
/// and writes a checkpoint past that. Fails if it resumed before the checkpoint it had.
/// Returns the update it resumed at.
pub fn kill_learner_and_resume(run_dir: &Path, min_update: u64, marker: &str) -> Result<u64> {
    let before = wait_for(
        &format!("a checkpoint at or past update {min_update}"),
        Duration::from_secs(120),
        || newest_checkpoint(run_dir).filter(|u| *u >= min_update),
    )?;
    sigkill(pid_of(run_dir, "learner").context("learner pid")?);
    let resumed_at = wait_for("the learner to resume", Duration::from_secs(60), || {
        let log = read(&run_dir.join("logs/learner.log"));
        let line = log.lines().find(|l| l.contains(marker))?.to_string();
        line.rsplit(' ').next()?.parse::<u64>().ok()
    })?;
    ensure!(
        resumed_at >= before,
        "resumed at {resumed_at}, a checkpoint at {before} existed"
    );
    wait_for(
        "a checkpoint after the restart",
        Duration::from_secs(120),
        || newest_checkpoint(run_dir).filter(|u| *u > resumed_at),
    )?;
    Ok(resumed_at)
}
