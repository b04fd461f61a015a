//! `alsac experiment` end to end on the smoke config: a one-cell grid trains, is evaluated and
//! reported beside its baselines; a second call redoes nothing; the run's policy ships as a
//! policy folder that `alsac eval --policy-dir` loads; a Ctrl-C stops the experiment with exit
//! status 0 and the next call continues the stopped run from its checkpoint.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use alsac_tests::alsac;
use alsac_tests::run::{checkpoints, newest_checkpoint, read, sigint, wait_for};
use anyhow::{ensure, Context, Result};
use serde_json::Value;

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("alsac-exp-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

fn run(args: &[&str]) -> Result<String> {
    let out = Command::new(alsac()?)
        .args(args)
        .output()
        .context("running alsac")?;
    ensure!(
        out.status.success(),
        "alsac {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

#[test]
fn an_experiment_trains_evaluates_and_reports_and_a_second_call_redoes_nothing() -> Result<()> {
    let root = scratch("grid");
    let smoke = alsac_tests::run::smoke_config();
    let file = root.join("e.toml");
    std::fs::write(
        &file,
        format!(
            "name = \"smoke\"\nout_dir = \"{}\"\nconfig = \"{}\"\nenv_steps = 800\nalgos = [\"al-sac\"]\nseeds = [3]\neval_episodes = 3\nbaselines = [\"random\", \"apf:2\"]\n",
            root.display(),
            smoke.display()
        ),
    )?;
    run(&["experiment", file.to_str().context("path")?])?;
    let exp = root.join("smoke");
    let report: Value = serde_json::from_str(&std::fs::read_to_string(exp.join("report.json"))?)?;
    let runs = report["runs"].as_array().context("runs")?;
    assert_eq!(runs.len(), 1, "{report}");
    assert_eq!(runs[0]["algo"], "al-sac");
    assert_eq!(runs[0]["seed"], 3);
    assert_eq!(runs[0]["finished"], true);
    // 800 env steps of 20-step episodes: 40 episodes.
    assert!(
        runs[0]["env_steps"].as_u64().context("steps")? >= 800,
        "{report}"
    );
    for key in ["success", "safety", "return"] {
        let v = runs[0]["eval"][key].as_f64().context("eval")?;
        assert!(v.is_finite(), "{key}: {v}");
    }
    let random = report["baselines"]["random"]["success"]
        .as_f64()
        .context("random baseline")?;
    assert!((0.0..=1.0).contains(&random));
    assert_eq!(report["baselines"]["apf"][0]["gain"], 2.0);
    let md = std::fs::read_to_string(exp.join("report.md"))?;
    assert!(md.contains("al-sac | env1 | additive | 1/1"), "{md}");
    assert!(exp.join("curves/al-sac-env1-additive.png").is_file());

    // Nothing is redone: the finished run, its evaluation and the baselines are kept.
    let summary = exp.join("runs/al-sac-env1-additive-s3/summary.json");
    let before = std::fs::metadata(&summary)?.modified()?;
    let eval_before = std::fs::read_to_string(exp.join("runs/al-sac-env1-additive-s3/eval.json"))?;
    run(&["experiment", file.to_str().context("path")?])?;
    assert_eq!(std::fs::metadata(&summary)?.modified()?, before);
    assert_eq!(
        std::fs::read_to_string(exp.join("runs/al-sac-env1-additive-s3/eval.json"))?,
        eval_before
    );

    // The run's policy as a shipped folder, evaluated without the run.
    let policy = root.join("policy");
    run(&[
        "ship-policy",
        "--run",
        exp.join("runs/al-sac-env1-additive-s3")
            .to_str()
            .context("path")?,
        "--out",
        policy.to_str().context("path")?,
        "--algo",
        "al-sac",
        "--trained-by",
        "the smoke experiment",
    ])?;
    let json = root.join("eval.json");
    run(&[
        "eval",
        "--policy-dir",
        policy.to_str().context("path")?,
        "--episodes",
        "4",
        "--seed",
        "5",
        "--json",
        json.to_str().context("path")?,
    ])?;
    let e: Value = serde_json::from_str(&std::fs::read_to_string(&json)?)?;
    assert_eq!(e["episodes"], 4);
    for key in ["success", "safety", "return"] {
        assert!(e[key].as_f64().is_some(), "{e}");
    }
    assert!((0.0..=1.0).contains(&e["safety"].as_f64().context("safety")?));
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}

fn experiment_file(root: &Path, env_steps: u64) -> Result<PathBuf> {
    let file = root.join("e.toml");
    std::fs::write(
        &file,
        format!(
            "name = \"stop\"\nout_dir = \"{}\"\nconfig = \"{}\"\nenv_steps = {env_steps}\nalgos = [\"sac\"]\nseeds = [4]\neval_episodes = 2\nbaselines = []\n",
            root.display(),
            alsac_tests::run::smoke_config().display()
        ),
    )?;
    Ok(file)
}

#[test]
fn a_stopped_experiment_exits_cleanly_and_the_next_call_resumes_its_run() -> Result<()> {
    let root = scratch("stop");
    // A budget the run cannot reach before the stop.
    let file = experiment_file(&root, 1_000_000)?;
    let err = root.join("stderr.txt");
    let mut child = Command::new(alsac()?)
        .arg("experiment")
        .arg(&file)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&err)?)
        .spawn()
        .context("spawning alsac experiment")?;
    let run_dir = root.join("stop/runs/sac-env1-additive-s4");
    let first = wait_for(
        "the run's first checkpoint",
        Duration::from_secs(180),
        || newest_checkpoint(&run_dir).filter(|u| *u > 0),
    );
    if first.is_err() {
        let _ = child.kill();
    }
    first?;
    sigint(i32::try_from(child.id())?);
    let status = wait_for(
        "alsac experiment to stop after SIGINT",
        Duration::from_secs(120),
        || child.try_wait().ok().flatten(),
    );
    if status.is_err() {
        let _ = child.kill();
    }
    let status = status?;
    let stderr = read(&err);
    assert_eq!(status.code(), Some(0), "{stderr}");
    assert!(
        stderr.contains("stopped in run sac-env1-additive-s4") && !stderr.contains("Error"),
        "{stderr}"
    );
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("stop/report.json"))?)?;
    assert_eq!(report["runs"][0]["finished"], false, "{report}");
    assert!(
        !run_dir.join("eval.json").exists(),
        "a stopped run is not evaluated"
    );
    let stopped_at = checkpoints(&run_dir)[0];
    let episodes_before =
        alsac_launch::episodes::read_episodes(&run_dir.join("metrics/episodes.csv"))?.len() as u64;

    // A smaller budget, for the run and the experiment alike, so the continuation ends soon.
    let episodes = episodes_before + 60;
    let mut config = alsac_common::config::RunConfig::from_toml_file(&run_dir.join("config.toml"))?;
    config.run.episodes = episodes;
    std::fs::write(run_dir.join("config.toml"), config.to_toml_string()?)?;
    let env_steps = episodes * u64::from(config.env.episode_steps);
    let file = experiment_file(&root, env_steps)?;
    run(&["experiment", file.to_str().context("path")?])?;
    let log = read(&run_dir.join("logs/learner.log"));
    let resumed = log
        .lines()
        .find(|l| l.contains("resumed from"))
        .context("the learner did not resume")?;
    assert!(
        resumed.contains(&format!("ckpt-{stopped_at:012}")),
        "{resumed}"
    );
    // The actors waited for the resumed learner's weights: no episode of the continuation
    // was played by the random warm-up policy (version 0) or an older one.
    let rows = alsac_launch::episodes::read_episodes(&run_dir.join("metrics/episodes.csv"))?;
    let continued = &rows[usize::try_from(episodes_before)?..];
    assert!(!continued.is_empty());
    for r in continued {
        assert!(
            r.policy_version >= stopped_at,
            "episode {} of the continuation was played by policy {}, the run resumed at {stopped_at}",
            r.episode,
            r.policy_version
        );
    }
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("stop/report.json"))?)?;
    let r = &report["runs"][0];
    assert_eq!(r["finished"], true, "{report}");
    assert!(
        r["updates"].as_u64().context("updates")? > stopped_at,
        "{report}"
    );
    assert!(
        r["env_steps"].as_u64().context("steps")? >= env_steps,
        "{report}"
    );
    assert!(r["eval"]["success"].as_f64().is_some(), "{report}");
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}
