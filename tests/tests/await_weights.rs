//! Actors that await the learner's weights (`--await-weights`, what the launcher starts): no
//! step before the first weights, and a late joiner gets them while the learner still waits
//! for its replay to fill (it publishes nothing new then).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use alsac_common::config::RunConfig;
use alsac_common::RunId;
use alsac_launch::probe::probe_transport;
use alsac_tests::run::u;
use alsac_tests::{binary, run_id, Proc};
use anyhow::{ensure, Context, Result};

const WAIT: Duration = Duration::from_secs(60);
const STEPS: u64 = 200;

fn command(bin: &str, run: &RunId, config: &Path) -> Result<Command> {
    let mut cmd = Command::new(binary(bin, bin)?);
    cmd.args(["--run", run.as_str(), "--config"]).arg(config);
    Ok(cmd)
}

fn actor(run: &RunId, config: &Path, id: u32) -> Result<Proc> {
    let urdf = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../assets/panda/panda.urdf");
    let mut cmd = command("alsac-actor", run, config)?;
    cmd.args(["--actor", &id.to_string(), "--urdf"])
        .arg(urdf)
        .args(["--max-env-steps", &STEPS.to_string(), "--await-weights"]);
    Proc::spawn(cmd)
}

/// The actor's report once it has taken its steps and exited.
fn finished(actor: &mut Proc, which: &str) -> Result<serde_json::Value> {
    let report = actor
        .json(WAIT)
        .with_context(|| format!("{which} took no steps"))?;
    ensure!(actor.wait(WAIT)? == Some(0), "{which} failed: {report}");
    Ok(report)
}

#[test]
fn an_actor_awaits_the_learners_weights_and_a_late_one_gets_them_during_the_warm_up() -> Result<()>
{
    let run = run_id("await");
    let dir = std::env::temp_dir().join(format!("alsac-{run}"));
    std::fs::create_dir_all(&dir)?;
    let mut config = RunConfig::from_toml_file(&alsac_tests::run::smoke_config())?;
    // The learner stays in its warm-up: the replay never holds enough to sample.
    config.replay.min_size = config.replay.capacity;
    let config_path = dir.join("config.toml");
    std::fs::write(&config_path, config.to_toml_string()?)?;

    let mut replay = command("alsac-replay", &run, &config_path)?;
    replay.arg("--snapshot-dir").arg(dir.join("replay"));
    let _replay = Proc::spawn(replay)?;
    let transport = probe_transport(run.as_str(), "await-client")?;
    let mut stats = transport.replay_stats_subscriber()?;

    // No learner yet: the actor takes no step (an actor without the flag inserts its random
    // warm-up at once; the replay server's stats come every 250 ms).
    let mut first = actor(&run, &config_path, 0)?;
    let quiet = Instant::now();
    let mut seen_stats = false;
    while quiet.elapsed() < Duration::from_secs(3) {
        if let Some((_, s)) = stats.latest()? {
            seen_stats = true;
            ensure!(
                s.inserted_total == 0,
                "{} transitions before any weights",
                s.inserted_total
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    ensure!(seen_stats, "the replay server sent no stats");
    ensure!(!first.exited()?, "the actor stopped without weights");

    let mut learner = command("alsac-learner", &run, &config_path)?;
    learner
        .arg("--checkpoint-dir")
        .arg(dir.join("checkpoints"))
        .arg("--metrics")
        .arg(dir.join("learner.csv"));
    let _learner = Proc::spawn(learner)?;
    let report = finished(&mut first, "the first actor")?;
    assert_eq!(u(&report, &["env_steps"]), STEPS, "{report}");
    assert_eq!(report["policy_version"], 0, "{report}");

    // A second actor joins after the learner's only publication: the learner, waiting for
    // samples, still hands it the stored weights.
    std::thread::sleep(Duration::from_secs(1));
    let mut late = actor(&run, &config_path, 1)?;
    let report = finished(&mut late, "the late actor")?;
    assert_eq!(report["policy_version"], 0, "{report}");
    let start = Instant::now();
    loop {
        if let Some((_, s)) = stats.latest()? {
            if s.inserted_total >= 2 * STEPS {
                break;
            }
        }
        ensure!(
            start.elapsed() < WAIT,
            "the replay holds fewer than {}",
            2 * STEPS
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
