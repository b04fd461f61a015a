//! PPO through the whole system (`alsac train --algo ppo`): no replay server, every segment
//! the actors publish reaches the learner and is used, dropped as stale or left waiting
//! (counted), the learner killed mid-run resumes from its checkpoint's iteration, and the
//! trained policy evaluates like SAC's.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use alsac_tests::run::{
    kill_learner_and_resume, newest_checkpoint, pid_of, read, scratch, sigint, u,
};
use alsac_tests::{alsac, Proc};
use anyhow::{bail, Context, Result};

/// The smoke config with PPO's segments cut to 40 steps (2 actors x 2 envs: 160 env steps an
/// iteration).
fn ppo_smoke(root: &Path) -> Result<PathBuf> {
    let smoke = alsac_tests::run::smoke_config();
    let mut text = std::fs::read_to_string(&smoke)?;
    text.push_str("\n[ppo]\nsegment_steps = 40\nminibatch_size = 32\nepochs = 4\n");
    let path = root.join("ppo-smoke.toml");
    std::fs::write(&path, text)?;
    Ok(path)
}

/// `received = used + stale + waiting + rejected`, from the learner's last stop line.
fn segment_counts(run: &Path) -> Option<[u64; 5]> {
    alsac_tests::run::ppo_segment_counts(&read(&run.join("logs/learner.log")))
}

#[test]
fn a_ppo_run_uses_every_segment_once_resumes_its_learner_and_evaluates() -> Result<()> {
    let root = scratch("ppo");
    let run = root.join("run");
    let config = ppo_smoke(&root)?;
    let mut cmd = Command::new(alsac()?);
    cmd.args(["train", "--algo", "ppo", "--config"])
        .arg(&config)
        .arg("--run-dir")
        .arg(&run)
        .args(["--episodes", "1000000"]);
    let mut p = Proc::spawn(cmd)?;

    // The learner, killed after a checkpoint, resumes from that checkpoint's iteration.
    let resumed_at = kill_learner_and_resume(&run, 2, "PPO resumed from")?;
    assert!(
        pid_of(&run, "replay").is_none(),
        "PPO runs no replay server"
    );

    // Ctrl-C: a clean stop; the learner reports what became of every segment.
    sigint(p.pid() as i32);
    let out = p
        .json(Duration::from_secs(120))
        .context("the outcome line")?;
    if p.wait(Duration::from_secs(60))? != Some(0) {
        bail!("the launcher failed: {out}");
    }
    assert_eq!(out["interrupted"], true, "{out}");
    assert!(out["replay"].is_null(), "{out}");
    let updates = u(&out, &["learner", "updates"]);
    assert!(updates > resumed_at, "{out}");
    assert_eq!(newest_checkpoint(&run), Some(updates));
    let [received, used, stale, rejected, waiting] =
        segment_counts(&run).context("the learner's segment counts")?;
    assert_eq!(rejected, 0);
    assert_eq!(
        received,
        used + stale + waiting,
        "every segment accounted for"
    );
    // Segments used since the restart are the iterations since it, 4 segments each.
    assert_eq!(
        u(&out, &["learner", "sampled_here"]),
        u(&out, &["learner", "updates_here"]) * 4 * 40,
        "{out}"
    );
    assert!(
        used >= 4 * updates,
        "used {used} segments in {updates} iterations"
    );
    let csv = read(&run.join("metrics/learner.csv"));
    assert!(
        csv.starts_with("updates,wall_secs,policy_loss,value_loss"),
        "{csv}"
    );

    // The policy evaluates from the run.
    let o = Command::new(alsac()?)
        .args(["eval", "--run"])
        .arg(&run)
        .args(["--episodes", "2"])
        .output()?;
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}
