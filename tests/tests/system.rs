//! The whole system from `alsac train`: a short run's outputs and counters, children killed
//! mid-run, SAC-Lagrangian with and without a cost critic, a killed launcher and `alsac resume`, a truncated checkpoint, the run lock, and the
//! checks that stop a launcher before any child starts.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use alsac_tests::run::{
    alive, checkpoints, kill_learner_and_resume, newest_checkpoint, pid_of, read, scratch, sigint,
    sigkill, u, wait_for,
};
use alsac_tests::{alsac, Proc};
use anyhow::{bail, Context, Result};
use serde_json::Value;

fn smoke() -> PathBuf {
    alsac_tests::run::smoke_config()
}

fn train(run_dir: &Path, episodes: u64) -> Result<Proc> {
    train_with(&smoke(), run_dir, episodes)
}

fn train_with(config: &Path, run_dir: &Path, episodes: u64) -> Result<Proc> {
    let mut cmd = Command::new(alsac()?);
    cmd.args(["train", "--config"])
        .arg(config)
        .arg("--run-dir")
        .arg(run_dir)
        .args(["--episodes", &episodes.to_string()]);
    Proc::spawn(cmd)
}

fn resume(run_dir: &Path) -> Result<Proc> {
    let mut cmd = Command::new(alsac()?);
    cmd.arg("resume").arg(run_dir);
    Proc::spawn(cmd)
}

fn outcome(p: &mut Proc, timeout: Duration) -> Result<Value> {
    let v = p.json(timeout).context("the launcher's outcome line")?;
    let code = p.wait(Duration::from_secs(60))?;
    if code != Some(0) {
        bail!("the launcher exited with {code:?}");
    }
    Ok(v)
}

#[test]
fn a_short_run_writes_checkpoints_metrics_and_plots_and_its_counters_add_up() -> Result<()> {
    let root = scratch("short");
    let run = root.join("run");
    let mut p = train(&run, 120)?;
    let out = outcome(&mut p, Duration::from_secs(240))?;
    assert_eq!(out["interrupted"], false, "{out}");
    assert!(u(&out, &["episodes"]) >= 120, "{out}");

    // Checkpoints, complete, with their files.
    let ckpts = checkpoints(&run);
    assert!(!ckpts.is_empty(), "no checkpoint");
    assert_eq!(
        ckpts[0],
        u(&out, &["learner", "updates"]),
        "the final checkpoint is the last update"
    );
    // Metrics: one row per episode; the learner's CSV has rows.
    let rows = alsac_launch::episodes::read_episodes(&run.join("metrics/episodes.csv"))?;
    assert_eq!(rows.len() as u64, u(&out, &["episodes"]));
    let steps: u64 = rows.iter().map(|r| u64::from(r.length_steps)).sum();
    assert_eq!(steps, u(&out, &["env_steps"]));
    assert!(read(&run.join("metrics/learner.csv")).lines().count() > 1);
    // Plots are PNG files.
    for plot in ["success_rate.png", "safety_rate.png", "return.png"] {
        let bytes = std::fs::read(run.join("plots").join(plot))?;
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{plot}");
    }
    // Counters: every published transition was stored (none dropped); every sampled batch
    // was learned from; the stored ones cover every finished episode.
    let published: u64 = out["actors"]
        .as_array()
        .expect("actors")
        .iter()
        .map(|a| a["published"].as_u64().expect("published"))
        .sum();
    assert_eq!(u(&out, &["replay", "inserted"]), published, "{out}");
    assert!(published >= steps, "{out}");
    assert_eq!(
        u(&out, &["learner", "sampled_here"]),
        32 * u(&out, &["learner", "updates_here"]),
        "{out}"
    );
    assert!(
        u(&out, &["replay", "sampled"]) >= u(&out, &["learner", "sampled_here"]),
        "{out}"
    );
    assert!(u(&out, &["learner", "updates"]) > 0, "{out}");
    assert_eq!(u(&out, &["replay", "rejected_wire"]), 0);

    // The trained policy evaluates: a table, a JSON report and the episode's PNG.
    let report = root.join("eval.json");
    let o = Command::new(alsac()?)
        .args(["eval", "--run"])
        .arg(&run)
        .args(["--episodes", "3", "--json"])
        .arg(&report)
        .output()?;
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.contains("mean") && table.contains("std"), "{table}");
    let report: Value = serde_json::from_str(&read(&report))?;
    assert_eq!(u(&report, &["episodes"]), 3, "{report}");
    assert_eq!(
        report["per_episode"].as_array().map(Vec::len),
        Some(3),
        "{report}"
    );
    assert_eq!(u(&report, &["updates"]), ckpts[0]);
    for key in ["success", "safety"] {
        let rate = report[key].as_f64().expect("rate");
        assert!((0.0..=1.0).contains(&rate), "{report}");
    }
    let png = std::fs::read(report["plot"].as_str().expect("plot"))?;
    assert_eq!(&png[..4], b"\x89PNG");
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}

/// `(updates, cost_rate, multiplier)` of every row of a SAC learner's `learner.csv`.
fn constraint_rows(csv: &str) -> Result<Vec<(u64, Option<f64>, f64)>> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().context("a header")?.split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .context(name.to_string())
    };
    let (cost, mult) = (col("cost_rate")?, col("multiplier")?);
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let rate = match f[cost] {
                "" => None,
                c => Some(c.parse::<f64>()?),
            };
            Ok((f[0].parse()?, rate, f[mult].parse()?))
        })
        .collect()
}

#[test]
fn a_sac_lagrangian_run_steps_its_multiplier_on_the_episodes_and_resume_keeps_it() -> Result<()> {
    let root = scratch("lagrange");
    let config = root.join("lagrange.toml");
    // A limit no policy of the smoke scene meets and no proportional term: the multiplier can
    // only rise, by ki x (rate - limit) at every 2,048 env steps of finished episodes.
    std::fs::write(
        &config,
        read(&smoke())
            + "\n[learner.lagrangian]\ncost_limit = 0.001\nmultiplier_init = 1.0\nki = 2.0\nkp = 0.0\n",
    )?;
    let run = root.join("run");
    let out = outcome(
        &mut train_with(&config, &run, 300)?,
        Duration::from_secs(300),
    )?;
    assert_eq!(out["interrupted"], false, "{out}");
    let rows = constraint_rows(&read(&run.join("metrics/learner.csv")))?;
    assert!(!rows.is_empty());
    // Before the first full window of the trained policy's episodes (none of version 0 count)
    // the multiplier is the config's; after it, it has risen by ki x (rate - limit) for each
    // window (a window without a collision would lower it by 0.002 only), and every measured
    // rate is a rate.
    assert_eq!(rows[0].2, 1.0, "{:?}", rows[0]);
    let measured: Vec<_> = rows.iter().filter(|r| r.1.is_some()).collect();
    assert!(
        !measured.is_empty(),
        "no cost window filled in 6,000 env steps"
    );
    for (_, rate, m) in &measured {
        let rate = rate.expect("measured");
        assert!((0.0..=1.0).contains(&rate), "{rate}");
        assert!(
            *m >= 1.0 + 2.0 * (rate - 0.001) - 0.01,
            "{m} after a window at {rate}"
        );
    }
    let before = *rows.last().expect("rows");
    assert!(before.2 > 1.0, "{before:?}");

    // Resumed for 60 more episodes: the learner starts from the checkpoint's multiplier, not
    // from the config's.
    let cfg_path = run.join("config.toml");
    let text = read(&cfg_path);
    let more = text.replacen("episodes = 300", "episodes = 360", 1);
    assert_ne!(more, text, "config.toml names run.episodes");
    std::fs::write(&cfg_path, more)?;
    let out = outcome(&mut resume(&run)?, Duration::from_secs(300))?;
    assert!(u(&out, &["episodes"]) >= 360, "{out}");
    // The resumed learner says which multiplier it starts from: the checkpoint's.
    let log = read(&run.join("logs/learner.log"));
    let resumed_at = log
        .rfind("learner: resumed from")
        .context("the resumed session's log")?;
    let line = log[resumed_at..]
        .lines()
        .find(|l| l.starts_with("learner: collision constraint at most 0.001"))
        .context("the resumed learner's constraint line")?;
    let said: f64 = line
        .split("multiplier ")
        .nth(1)
        .and_then(|t| t.split_whitespace().next())
        .context("a multiplier")?
        .parse()?;
    assert!(
        said >= before.2 && said > 1.0,
        "{line}; stopped at {before:?}"
    );
    let rows = constraint_rows(&read(&run.join("metrics/learner.csv")))?;
    let first_after = rows
        .iter()
        .find(|r| r.0 > before.0)
        .context("rows after the resume")?;
    assert!(
        first_after.2 >= before.2 && first_after.2 > 1.0,
        "resumed at {first_after:?}, stopped at {before:?}"
    );
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}

/// The names of a safetensors file's tensors, from its header (8 bytes of length, JSON).
fn tensor_names(file: &Path) -> Result<Vec<String>> {
    let bytes = std::fs::read(file)?;
    let len = u64::from_le_bytes(bytes.get(..8).context("a header")?.try_into()?) as usize;
    let header: Value = serde_json::from_slice(bytes.get(8..8 + len).context("the header")?)?;
    Ok(header
        .as_object()
        .context("a JSON object")?
        .keys()
        .filter(|k| *k != "__metadata__")
        .cloned()
        .collect())
}

#[test]
fn a_sac_lagrangian_run_with_a_cost_critic_trains_and_checkpoints_it() -> Result<()> {
    let root = scratch("cost-critic");
    let config = root.join("cost.toml");
    let text = read(&smoke()).replacen("[learner]\n", "[learner]\ncost_critic = true\n", 1);
    assert!(
        text.contains("cost_critic = true"),
        "the smoke config has a [learner] table"
    );
    std::fs::write(
        &config,
        text + "\n[learner.lagrangian]\ncost_limit = 0.1\nmultiplier_init = 2.0\n",
    )?;
    let run = root.join("run");
    let out = outcome(
        &mut train_with(&config, &run, 60)?,
        Duration::from_secs(300),
    )?;
    assert_eq!(out["interrupted"], false, "{out}");
    assert!(u(&out, &["learner", "updates"]) > 0, "{out}");
    let log = read(&run.join("logs/learner.log"));
    assert!(
        log.contains("charged to the actor on a critic of the cost"),
        "{log}"
    );
    // The checkpoint holds the cost critic beside the reward critics, and its target.
    let newest = run
        .join("checkpoints")
        .join(format!("ckpt-{:012}", checkpoints(&run)[0]));
    for group in ["critics", "targets"] {
        let names = tensor_names(&newest.join(format!("{group}.safetensors")))?;
        assert!(
            names.iter().any(|n| n.starts_with("qc.")),
            "{group}: {names:?}"
        );
        assert!(
            names.iter().any(|n| n.starts_with("q2.")),
            "{group}: {names:?}"
        );
    }
    let names = tensor_names(&newest.join("optimizer.safetensors"))?;
    assert!(
        names.iter().any(|n| n.starts_with("cost.adam.m.qc.")),
        "{names:?}"
    );
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}

#[test]
fn a_rate_limited_run_stops_cleanly_with_its_actors_blocked() -> Result<()> {
    // The smoke config with the limiter holding the actors back hard: 100 updates of 32 per
    // stored transition and a queue of 4 batches per actor, so after the first few hundred
    // inserts the actors wait on a full queue almost all the time.
    let root = scratch("limited");
    let run = root.join("run");
    let smoke = read(&smoke());
    let limited = smoke
        .replace("samples_per_insert = 0.0", "samples_per_insert = 3200.0")
        .replace("transitions_buffer = 64", "transitions_buffer = 4");
    assert_eq!(
        limited.matches("3200.0").count() + limited.matches("transitions_buffer = 4").count(),
        2,
        "smoke.toml names samples_per_insert and transitions_buffer"
    );
    let config = root.join("limited.toml");
    std::fs::write(&config, limited)?;
    let mut cmd = Command::new(alsac()?);
    cmd.args(["train", "--config"])
        .arg(&config)
        .arg("--run-dir")
        .arg(&run)
        .args(["--episodes", "100000"]);
    let mut p = Proc::spawn(cmd)?;
    // The learner is well past its first updates, the actors blocked behind the limiter.
    wait_for(
        "a checkpoint past 100 updates",
        Duration::from_secs(120),
        || newest_checkpoint(&run).filter(|u| *u >= 100),
    )?;
    std::thread::sleep(Duration::from_secs(1));
    sigint(p.pid() as i32);
    let out = outcome(&mut p, Duration::from_secs(120))?;
    assert_eq!(out["interrupted"], true, "{out}");
    // Every actor stopped by itself (a SIGKILLed one prints no report): the blocked send gave
    // up on the stop signal, and at least one actor was blocked when it came.
    let actors = out["actors"].as_array().context("actors")?;
    assert_eq!(actors.len(), 2, "{out}");
    for r in out["restarts"].as_array().context("restarts")? {
        assert_eq!(r[1].as_u64(), Some(0), "a child died in a clean run: {out}");
    }
    let mut held_back = 0;
    let mut published = 0;
    for a in actors {
        held_back += a["held_back"]
            .as_u64()
            .with_context(|| format!("an actor without its report: {out}"))?;
        published += a["published"].as_u64().context("published")?;
    }
    assert!(held_back > 0, "no actor was waiting on the limiter: {out}");
    // The limiter held: inserts are far below what the actors stepped, and every
    // transition that was delivered was stored.
    assert_eq!(u(&out, &["replay", "inserted"]), published, "{out}");
    let steps: u64 = actors.iter().map(|a| u(a, &["env_steps"])).sum();
    assert!(published < steps, "{out}");
    let updates = u(&out, &["learner", "updates"]);
    assert!(
        (u(&out, &["replay", "sampled"]) as f64) <= 3200.0 * published as f64 + 25_600.0,
        "the limiter let the learner run ahead: {out}"
    );
    assert!(updates >= 100, "{out}");
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}

#[test]
fn killed_children_are_restarted_and_continue_from_their_state() -> Result<()> {
    let root = scratch("kill");
    let run = root.join("run");
    let mut p = train(&run, 1_000_000)?;
    wait_for("the children", Duration::from_secs(60), || {
        pid_of(&run, "actor-1").filter(|p| *p != 0)
    })?;

    // A second live run on the same directory is refused.
    let second = Command::new(alsac()?).arg("resume").arg(&run).output()?;
    let text = String::from_utf8_lossy(&second.stderr);
    assert!(
        !second.status.success() && text.contains("in use"),
        "{text}"
    );
    let again = Command::new(alsac()?)
        .args(["train", "--run-dir"])
        .arg(&run)
        .output()?;
    let text = String::from_utf8_lossy(&again.stderr);
    assert!(
        !again.status.success() && text.contains("already holds a run"),
        "{text}"
    );

    // The learner: killed after a checkpoint, it resumes from it, never from zero.
    kill_learner_and_resume(&run, 100, "resumed from")?;

    // An actor.
    let actor = pid_of(&run, "actor-0").context("actor pid")?;
    sigkill(actor);
    wait_for("actor-0 restarted", Duration::from_secs(30), || {
        pid_of(&run, "actor-0").filter(|p| *p != actor && *p != 0 && alive(*p))
    })?;

    // The replay server: it restores its newest snapshot. Only a finished one counts: the file
    // being written is `snapshot-N.bin.tmp`, and a kill while only that exists leaves nothing
    // to restore (this test once timed out so).
    wait_for("a replay snapshot", Duration::from_secs(30), || {
        std::fs::read_dir(run.join("replay"))
            .ok()?
            .flatten()
            .any(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                name.starts_with("snapshot-") && name.ends_with(".bin")
            })
            .then_some(())
    })?;
    let replay = pid_of(&run, "replay").context("replay pid")?;
    sigkill(replay);
    wait_for(
        "the replay server to restore",
        Duration::from_secs(60),
        || {
            read(&run.join("logs/replay.log"))
                .contains("restored")
                .then_some(())
        },
    )?;
    // The run goes on: the learner checkpoints past where it was.
    let now = newest_checkpoint(&run).unwrap_or(0);
    wait_for(
        "learning to go on after the replay restart",
        Duration::from_secs(120),
        || newest_checkpoint(&run).filter(|u| *u > now),
    )?;

    // Ctrl-C: a clean stop that says it was interrupted.
    sigint(p.pid() as i32);
    let out = outcome(&mut p, Duration::from_secs(120))?;
    assert_eq!(out["interrupted"], true, "{out}");
    let restarts: Vec<(String, u64)> = out["restarts"]
        .as_array()
        .expect("restarts")
        .iter()
        .map(|r| {
            (
                r[0].as_str().unwrap_or("").to_string(),
                r[1].as_u64().unwrap_or(0),
            )
        })
        .collect();
    for name in ["learner", "actor-0", "replay"] {
        assert!(
            restarts.iter().any(|(n, c)| n == name && *c >= 1),
            "{name} was not restarted: {restarts:?}"
        );
    }
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}

#[test]
fn a_killed_launcher_leaves_no_process_and_resume_skips_a_truncated_checkpoint() -> Result<()> {
    let root = scratch("launcher");
    let run = root.join("run");
    let p = train(&run, 1_000_000)?;
    wait_for("two checkpoints", Duration::from_secs(120), || {
        (checkpoints(&run).len() >= 2).then_some(())
    })?;
    let children: Vec<i32> = ["replay", "learner", "actor-0", "actor-1"]
        .iter()
        .map(|n| pid_of(&run, n).expect("pid"))
        .collect();
    // Each child's process name is its role, as `top` and `pgrep` show it.
    for (pid, name) in children.iter().zip([
        "alsac-replay",
        "alsac-learner",
        "alsac-actor-0",
        "alsac-actor-1",
    ]) {
        let comm = read(Path::new(&format!("/proc/{pid}/comm")));
        assert_eq!(comm.trim(), name, "pid {pid}");
    }
    let episodes_before = read(&run.join("metrics/episodes.csv")).lines().count();
    drop(p); // SIGKILL
    wait_for(
        "every child to exit with the launcher",
        Duration::from_secs(60),
        || children.iter().all(|pid| !alive(*pid)).then_some(()),
    )?;

    // Resume to 100 episodes past where the first session stopped.
    let mut config = alsac_common::config::RunConfig::from_toml_file(&run.join("config.toml"))?;
    config.run.episodes = episodes_before as u64 + 100;
    std::fs::write(run.join("config.toml"), config.to_toml_string()?)?;

    // Truncate the newest checkpoint: resume must use the one before it.
    let ckpts = checkpoints(&run);
    let newest = run
        .join("checkpoints")
        .join(format!("ckpt-{:012}", ckpts[0]));
    let file = newest.join("actor.safetensors");
    let len = std::fs::metadata(&file)?.len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&file)?
        .set_len(len / 3)?;

    let mut r = resume(&run)?;
    let out = outcome(&mut r, Duration::from_secs(300))?;
    assert_eq!(out["interrupted"], false, "{out}");
    assert!(
        u(&out, &["episodes"]) >= episodes_before as u64 + 100,
        "{out}"
    );
    let log = read(&run.join("logs/learner.log"));
    assert!(
        log.contains("skipping checkpoint") && log.contains("truncated"),
        "no warning about the truncated checkpoint:\n{log}"
    );
    let resumed = log
        .lines()
        .find(|l| l.contains("resumed from"))
        .context("the learner did not resume")?;
    assert!(
        resumed.contains(&format!("ckpt-{:012}", ckpts[1])),
        "{resumed}"
    );
    // The episode metrics continue the first session's.
    let rows = alsac_launch::episodes::read_episodes(&run.join("metrics/episodes.csv"))?;
    assert!(rows.len() + 1 > episodes_before);
    // Env steps and wall time count on across the sessions, and the outcome's total is the
    // last row's.
    let totals: Vec<(u64, f64)> = rows
        .iter()
        .map(|r| (r.env_steps_total, r.wall_secs))
        .collect();
    for w in totals.windows(2) {
        assert!(
            w[1].0 >= w[0].0 && w[1].1 >= w[0].1,
            "counts went back: {w:?}"
        );
    }
    assert_eq!(
        totals.last().map(|t| t.0),
        Some(u(&out, &["env_steps"])),
        "{out}"
    );
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}

#[test]
fn bad_input_stops_the_launcher_before_any_child_starts() -> Result<()> {
    let root = scratch("bad");
    // A malformed config names the field.
    let bad = root.join("bad.toml");
    std::fs::write(&bad, "[learner]\nbatch_sise = 3\n")?;
    let o = Command::new(alsac()?)
        .args(["train", "--config"])
        .arg(&bad)
        .arg("--run-dir")
        .arg(root.join("run-bad"))
        .output()?;
    let text = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && text.contains("batch_sise"), "{text}");
    assert!(!root.join("run-bad").exists(), "a run dir was created");

    // A missing URDF names env.urdf.
    let missing = root.join("missing.toml");
    std::fs::write(&missing, "[env]\nurdf = \"no/such/panda.urdf\"\n")?;
    let o = Command::new(alsac()?)
        .args(["train", "--config"])
        .arg(&missing)
        .arg("--run-dir")
        .arg(root.join("run-missing"))
        .output()?;
    let text = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && text.contains("env.urdf") && text.contains("no/such/panda.urdf"),
        "{text}"
    );
    assert!(
        !root.join("run-missing/logs").exists(),
        "children were prepared"
    );

    // A checkpoint of another network shape names the tensor and both shapes.
    let run = root.join("run");
    let mut p = train(&run, 60)?;
    outcome(&mut p, Duration::from_secs(240))?;
    let mut config = alsac_common::config::RunConfig::from_toml_file(&run.join("config.toml"))?;
    assert_eq!(config.nets.hidden, vec![32, 32]);
    config.nets.hidden = vec![48, 32];
    std::fs::write(run.join("config.toml"), config.to_toml_string()?)?;
    let starts_before = read(&run.join("logs/launcher.log"))
        .matches("start run")
        .count();
    let o = Command::new(alsac()?).arg("resume").arg(&run).output()?;
    let text = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{text}");
    assert!(
        text.contains("trunk.0") && text.contains("[32]") && text.contains("[48]"),
        "{text}"
    );
    let starts_after = read(&run.join("logs/launcher.log"))
        .matches("start run")
        .count();
    assert_eq!(starts_before, starts_after, "children were started");
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}
