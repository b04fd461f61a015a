//! `alsac experiment F.toml`: a grid of algorithm x env x reward preset x seed, each a real
//! `alsac train` run with a fixed env-step budget, run one after another (each uses both
//! cores), then evaluated, with the baselines beside them, into
//! `<out_dir>/<name>/report.md`, `report.json` and PNG curves.
//!
//! Resumable: a run whose `summary.json` says it finished is kept, an interrupted one is
//! continued with `alsac resume`, evaluations and baselines already written are not redone.
//! A Ctrl-C stops the current run cleanly (the launcher's stop) and the experiment with it:
//! [`Outcome::Stopped`], which `alsac experiment` reports with exit status 0, as `alsac train` does.

use std::fs;
use std::path::{Path, PathBuf};

use alsac_actor::sim::baselines::Baseline;
use alsac_common::config::RunConfig;
use anyhow::{Context, Result};
use serde::Serialize;

use crate::eval::{EvalOptions, PolicySource};
use crate::train::{EnvName, TrainOptions};

pub mod plan;
pub mod report;

use plan::EVAL_FILE;
pub use plan::{algo_name, baseline_file, env_name, Cell, ExperimentConfig, PRESETS};

/// How [`run`] ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// Every run, evaluation and baseline is done; the report is in this folder.
    Finished(PathBuf),
    /// A stop (Ctrl-C, SIGTERM) ended the named run cleanly at its checkpoint; the report of
    /// what is done so far is in `root`, and running the experiment again continues it.
    Stopped {
        /// The report's folder.
        root: PathBuf,
        /// The run that was stopped.
        run: String,
    },
}

/// Runs (or continues) the experiment of `path`, then writes its report. A clean stop is an
/// outcome, not an error (as for `alsac train`): the runs are resumable.
pub fn run(path: &Path) -> Result<Outcome> {
    let (exp, text) = ExperimentConfig::load(path)?;
    let root = exp.root();
    fs::create_dir_all(root.join("runs"))
        .with_context(|| format!("creating {}", root.display()))?;
    fs::write(root.join("experiment.toml"), text)
        .with_context(|| format!("copying {} into {}", path.display(), root.display()))?;
    let cells = exp.cells()?;
    let base = match &exp.config {
        Some(c) => RunConfig::from_toml_file(c)?,
        None => RunConfig::embedded(),
    };
    let episode_steps = u64::from(base.env.episode_steps.max(1));
    let total: u64 = cells.iter().map(|c| exp.env_steps_for(c.algo)).sum();
    eprintln!(
        "alsac experiment {}: {} runs, {} env steps in all ({} per run unless [budgets] says), report in {}",
        exp.name,
        cells.len(),
        total,
        exp.env_steps,
        root.display()
    );
    for (i, cell) in cells.iter().enumerate() {
        let dir = root.join("runs").join(cell.name());
        eprintln!(
            "alsac experiment: run {}/{}: {}",
            i + 1,
            cells.len(),
            cell.name()
        );
        let episodes = exp.env_steps_for(cell.algo).div_ceil(episode_steps);
        if !finished(&dir, episodes) {
            let outcome = if dir.join("config.toml").is_file() {
                crate::train::resume(&dir, false)?
            } else {
                crate::train::train(&TrainOptions {
                    config: exp.config.clone(),
                    env: Some(cell.env),
                    algo: Some(cell.algo),
                    episodes: Some(episodes),
                    learner_threads: exp.learner_threads_for(cell.algo),
                    seed: Some(cell.seed),
                    reward: Some(cell.reward),
                    run_dir: Some(dir.clone()),
                    ..TrainOptions::default()
                })?
            };
            if outcome.interrupted {
                report::write(&exp, &root)?;
                return Ok(Outcome::Stopped {
                    root,
                    run: cell.name(),
                });
            }
        }
        if !dir.join(EVAL_FILE).is_file() {
            let r = crate::eval::eval(&EvalOptions {
                source: PolicySource::Run(dir.clone()),
                config: None,
                env: None,
                episodes: exp.eval_episodes,
                seed: exp.eval_seed,
                threads: exp.eval_threads,
                plot: Some(dir.join("plots").join("eval-episode0.png")),
                online_actor: false,
            })?;
            write_json(&dir.join(EVAL_FILE), &r)?;
        }
        report::write(&exp, &root)?;
    }
    let envs: Vec<EnvName> = {
        let mut v: Vec<EnvName> = cells.iter().map(|c| c.env).collect();
        v.dedup();
        v
    };
    for env in envs {
        for b in &exp.baselines {
            let file = baseline_file(&root, env, b);
            if file.is_file() {
                continue;
            }
            let kind = Baseline::parse(b).with_context(|| format!("baseline {b:?}"))?;
            if let Some(d) = file.parent() {
                fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
            }
            eprintln!("alsac experiment: baseline {b} on {}", env_name(env));
            let r = crate::eval::eval(&EvalOptions {
                source: PolicySource::Baseline(kind),
                config: exp.config.clone(),
                env: Some(env),
                episodes: exp.eval_episodes,
                seed: exp.eval_seed,
                threads: exp.eval_threads,
                plot: Some(file.with_extension("png")),
                online_actor: false,
            })?;
            write_json(&file, &r)?;
            report::write(&exp, &root)?;
        }
    }
    report::write(&exp, &root)?;
    Ok(Outcome::Finished(root))
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    if let Some(d) = path.parent() {
        fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let tmp = path.with_extension("json.tmp");
    fs::write(&tmp, serde_json::to_string_pretty(value)?)
        .with_context(|| format!("writing {}", tmp.display()))?;
    fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// True when the run in `dir` reached `episodes` and stopped by itself.
fn finished(dir: &Path, episodes: u64) -> bool {
    let Ok(text) = fs::read_to_string(dir.join("summary.json")) else {
        return false;
    };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else {
        return false;
    };
    v["interrupted"] == serde_json::Value::Bool(false)
        && v["episodes"].as_u64().is_some_and(|e| e >= episodes)
}
