//! The supervision under fire: one run of the smoke config (with the replay's append log on
//! and a restart budget that allows it) while 50 SIGKILLs hit random children (the replay
//! server, the learner, either actor) at random moments, seeded. The run must still reach its
//! episode budget, every kill must be answered by a restart, no process of the run may be left
//! behind, and the transitions must add up:
//!
//! - nothing stored that no actor published: the replay's final count (restored from its
//!   snapshots and append log across its own kills) is at most what the actors' ledgers say they
//!   handed to the transport (`published + uncertain`, `actor::ledger`, which outlives a kill);
//! - nothing lost beyond what the kills can take: what the ledgers published (held-back
//!   transitions were never published) and the replay did not store is at most what sat in the queues a kill cut off: an actor kill, the batch it was
//!   sending plus the transitions queue the replay held for it (`transport.transitions_buffer`
//!   batches); a replay kill, every actor's queue and the batch it was storing. What the replay
//!   had taken into its table is in its append log, so its own kills lose nothing it acknowledged.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use alsac_tests::run::{alive, pid_of, scratch, sigkill, u, wait_for};
use alsac_tests::{alsac, Proc};
use anyhow::{bail, Context, Result};

const KILLS: usize = 50;
const BATCH: u64 = 16;
const QUEUE_BATCHES: u64 = 2;
const ACTORS: u64 = 2;

/// The smoke config with the append log, short queues and a restart budget for 50 kills.
fn soak_config(dir: &Path) -> Result<PathBuf> {
    let smoke = alsac_tests::run::smoke_config();
    let text = std::fs::read_to_string(&smoke)?;
    let text = text
        .replace(
            "[run]\n",
            "[run]\nmax_restarts = 1000\nrestart_window_secs = 600\nrestart_backoff_ms = 50\n",
        )
        .replace("[replay]\n", "[replay]\nappend_log = true\n")
        .replace(
            "publish_batch_transitions = 16",
            &format!("publish_batch_transitions = {BATCH}"),
        )
        .replace(
            "transitions_buffer = 64",
            &format!("transitions_buffer = {QUEUE_BATCHES}"),
        );
    for must in ["max_restarts", "append_log", "transitions_buffer = 2"] {
        if !text.contains(must) {
            bail!("the smoke config changed: {must} could not be set");
        }
    }
    let path = dir.join("soak.toml");
    std::fs::write(&path, text)?;
    Ok(path)
}

/// xorshift64*: the kill schedule is the same on every run.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

/// Every process whose command line names `run_dir` (the launcher's children carry the run's
/// config path, which lies inside it).
fn processes_of(run_dir: &Path) -> Vec<i32> {
    let needle = run_dir.to_string_lossy().into_owned();
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    entries
        .flatten()
        .filter_map(|e| e.file_name().to_str()?.parse::<i32>().ok())
        .filter(|pid| {
            std::fs::read(format!("/proc/{pid}/cmdline"))
                .map(|c| String::from_utf8_lossy(&c).contains(&needle))
                .unwrap_or(false)
        })
        .collect()
}

/// The starts an actor's ledger (`<run>/ledger/actor-N.bin`, `actor::ledger`) has counted.
fn started_in_ledger(run_dir: &Path, actor: &str) -> Option<u64> {
    let path = run_dir.join("ledger").join(format!("{actor}.bin"));
    alsac_actor::ledger::read(&path).ok().map(|c| c.starts)
}

#[test]
fn fifty_random_kills_and_the_run_still_finishes_with_its_counts_adding_up() -> Result<()> {
    let root = scratch("soak");
    let run = root.join("run");
    let config = soak_config(&root)?;
    // Twice what outlasts the kills here (50 kills took 65 s of a 110 s run of 4,000 episodes
    // beside a training run): the run must not end before the last kill.
    let episodes = 8_000;
    let mut cmd = Command::new(alsac()?);
    cmd.args(["train", "--config"])
        .arg(&config)
        .arg("--run-dir")
        .arg(&run)
        .args(["--episodes", &episodes.to_string()]);
    let mut launcher = Proc::spawn(cmd)?;
    let names = ["replay", "learner", "actor-0", "actor-1"];
    wait_for("the children", Duration::from_secs(60), || {
        names
            .iter()
            .all(|n| pid_of(&run, n).is_some_and(|p| p != 0 && alive(p)))
            .then_some(())
    })?;

    let mut rng = Rng(0x5eed_50a6);
    let mut kills: BTreeMap<&str, u64> = BTreeMap::new();
    let mut last_killed: BTreeMap<&str, i32> = BTreeMap::new();
    let mut ledger_starts: BTreeMap<&str, u64> = BTreeMap::new();
    let started = Instant::now();
    for k in 0..KILLS {
        let name = names[rng.below(names.len() as u64) as usize];
        // The child as restarted after its last kill (a new pid, alive).
        let pid = wait_for(
            &format!("{name} running again before kill {k}"),
            Duration::from_secs(90),
            || {
                pid_of(&run, name).filter(|p| {
                    *p != 0 && alive(*p) && last_killed.get(name).is_none_or(|l| l != p)
                })
            },
        )?;
        if name.starts_with("actor-") {
            // The new actor has counted its start in its ledger (it opens it after building
            // its envs): a kill before that would be a start the ledger cannot see, and the
            // starts check below would fail on a slow machine (it did in a CI run: 21 starts
            // for 21 kills).
            let before = ledger_starts.get(name).copied().unwrap_or(0);
            let now = wait_for(
                &format!("{name} counting its start in its ledger before kill {k}"),
                Duration::from_secs(90),
                || started_in_ledger(&run, name).filter(|n| *n > before),
            )?;
            ledger_starts.insert(name, now);
        }
        std::thread::sleep(Duration::from_millis(50 + rng.below(700)));
        if launcher.exited()? {
            bail!(
                "the run ended after {k} of {KILLS} kills ({:.0} s): raise its episode budget",
                started.elapsed().as_secs_f64()
            );
        }
        sigkill(pid);
        last_killed.insert(name, pid);
        *kills.entry(name).or_default() += 1;
    }

    let out = launcher
        .json(Duration::from_secs(600))
        .context("the outcome line")?;
    let code = launcher.wait(Duration::from_secs(60))?;
    assert_eq!(code, Some(0), "the launcher failed: {out}");
    assert_eq!(out["interrupted"], false, "{out}");
    assert!(u(&out, &["episodes"]) >= episodes, "{out}");

    // Every kill was answered by a restart.
    for (name, n) in &kills {
        let restarts = out["restarts"]
            .as_array()
            .context("restarts")?
            .iter()
            .find(|r| r[0] == *name)
            .and_then(|r| r[1].as_u64())
            .unwrap_or(0);
        assert!(
            restarts >= *n,
            "{name}: {n} kills, {restarts} restarts: {out}"
        );
    }

    // No process of the run is left behind.
    wait_for(
        "every process of the run to exit",
        Duration::from_secs(10),
        || processes_of(&run).is_empty().then_some(()),
    )?;

    // The transitions add up.
    let ledgers = out["ledgers"].as_array().context("ledgers")?;
    assert_eq!(ledgers.len() as u64, ACTORS, "{out}");
    let sum = |field: &str| -> u64 { ledgers.iter().map(|l| l[field].as_u64().unwrap_or(0)).sum() };
    let (published, uncertain, held_back) = (sum("published"), sum("uncertain"), sum("held_back"));
    let starts = sum("starts");
    let actor_kills =
        kills.get("actor-0").copied().unwrap_or(0) + kills.get("actor-1").copied().unwrap_or(0);
    let replay_kills = kills.get("replay").copied().unwrap_or(0);
    assert!(
        starts > actor_kills,
        "{starts} actor starts for {actor_kills} actor kills"
    );
    let inserted = u(&out, &["replay", "inserted"]);
    assert!(
        inserted <= published + uncertain,
        "the replay stored {inserted}, the actors handed over only {published} + {uncertain} uncertain"
    );
    let lost = published.saturating_sub(inserted);
    let bound = actor_kills * (1 + QUEUE_BATCHES) * BATCH
        + replay_kills * (ACTORS * QUEUE_BATCHES + 1) * BATCH;
    assert!(
        lost <= bound,
        "{lost} transitions published and not stored, more than {actor_kills} actor kills and \
         {replay_kills} replay kills can take ({bound}): published {published}, held back \
         {held_back}, uncertain {uncertain}, stored {inserted}"
    );
    eprintln!(
        "soak: {KILLS} kills {kills:?} in {:.0} s; published {published}, uncertain {uncertain}, \
         held back {held_back}, stored {inserted}, lost {lost} (bound {bound})",
        started.elapsed().as_secs_f64()
    );
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}

#[test]
fn a_launcher_killed_while_it_starts_many_actors_leaves_no_process_behind() -> Result<()> {
    let root = scratch("orphans");
    let run = root.join("run");
    let config = soak_config(&root)?;
    // As many actors as this machine allows (preflight's per-core bound), so that the kill
    // lands while the launcher is still starting them.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as u32;
    let actors = alsac_launch::preflight::MAX_ACTORS_PER_CORE * cores;
    let mut cmd = Command::new(alsac()?);
    cmd.args(["train", "--config"])
        .arg(&config)
        .arg("--run-dir")
        .arg(&run)
        .args(["--episodes", "1000000", "--actors", &actors.to_string()]);
    let mut launcher = Proc::spawn(cmd)?;
    // The launcher and its first children are up (the launcher's own command line names the
    // run too): it is starting the rest, and those started are still in their own start-up.
    let started_before_kill = wait_for("the first children", Duration::from_secs(60), || {
        let n = processes_of(&run).len();
        (n >= 3).then_some(n)
    })?;
    launcher.kill()?;
    let gone = Instant::now();
    wait_for(
        "every child of the killed launcher to exit",
        Duration::from_secs(5),
        || processes_of(&run).is_empty().then_some(()),
    )
    .with_context(|| {
        format!(
            "{started_before_kill} processes of the run when the launcher was killed, {:?} left \
             after {:.1} s",
            processes_of(&run),
            gone.elapsed().as_secs_f64()
        )
    })?;
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}
