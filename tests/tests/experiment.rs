//! `alsac experiment` end to end on the smoke config: a one-cell grid trains, is evaluated and
//! reported beside its baselines; a second call redoes nothing; the run's policy ships as a
//! policy folder that `alsac eval --policy-dir` loads.

use std::path::PathBuf;
use std::process::Command;

use alsac_tests::alsac;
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
