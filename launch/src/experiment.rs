//! `alsac experiment F.toml`: a grid of algorithm x env x reward preset x seed, each a real
//! `alsac train` run with a fixed env-step budget, run one after another (each uses both
//! cores), then evaluated, with the baselines beside them, into
//! `<out_dir>/<name>/report.md`, `report.json` and PNG curves.
//!
//! Resumable: a run whose `summary.json` says it finished is kept, an interrupted one is
//! continued with `alsac resume`, evaluations and baselines already written are not redone.
//! A Ctrl-C stops the current run cleanly (the launcher's stop) and the experiment with it.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use alsac_actor::sim::baselines::Baseline;
use alsac_common::config::{RewardVariant, RunConfig};
use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use serde::{Deserialize, Serialize};

use crate::eval::{EvalOptions, EvalReport, PolicySource};
use crate::report::{self, RunRecord};
use crate::train::{Algo, EnvName, TrainOptions};

/// The experiment file. Every key but `name` is optional.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExperimentConfig {
    /// The experiment's folder name under `out_dir`.
    pub name: String,
    /// Folder of experiments. Default `experiments`.
    pub out_dir: PathBuf,
    /// A run config every run starts from (default: the embedded one); the grid's axes and
    /// the budget override it.
    pub config: Option<PathBuf>,
    /// Env steps per run (all actors together). Default 200_000.
    pub env_steps: u64,
    /// Env steps per run of an algorithm, overriding `env_steps` for it (`[budgets]`, e.g.
    /// `al-sac = 20000`). Default none.
    pub budgets: BTreeMap<String, u64>,
    /// `sac`, `lstm-sac`, `al-sac`, `td3`, `ppo`. Default `["sac"]`.
    pub algos: Vec<String>,
    /// `env1`, `env2`. Default `["env1"]`.
    pub envs: Vec<String>,
    /// Reward presets. Default `["additive"]`.
    pub rewards: Vec<String>,
    /// Training seeds. Default `[1, 2, 3]`.
    pub seeds: Vec<u64>,
    /// Episodes of each evaluation. Default 50.
    pub eval_episodes: u64,
    /// Base seed of the evaluation scenes (training never draws them). Default 900_001.
    pub eval_seed: u64,
    /// Threads of each evaluation. Default 2.
    pub eval_threads: usize,
    /// Baselines evaluated on every env of the grid (`random`, `scripted`, `apf:GAIN`,
    /// `oracle`, `oracle:WEIGHT`). Default random, scripted, apf at gains 1 to 4, oracle.
    pub baselines: Vec<String>,
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        Self {
            name: String::new(),
            out_dir: PathBuf::from("experiments"),
            config: None,
            env_steps: 200_000,
            budgets: BTreeMap::new(),
            algos: vec!["sac".into()],
            envs: vec!["env1".into()],
            rewards: vec!["additive".into()],
            seeds: vec![1, 2, 3],
            eval_episodes: 50,
            eval_seed: 900_001,
            eval_threads: 2,
            baselines: [
                "random", "scripted", "apf:1", "apf:2", "apf:3", "apf:4", "oracle",
            ]
            .map(String::from)
            .to_vec(),
        }
    }
}

/// One cell of the grid.
#[derive(Debug, Clone)]
pub struct Cell {
    /// The algorithm.
    pub algo: Algo,
    /// The task.
    pub env: EnvName,
    /// The reward preset.
    pub reward: RewardVariant,
    /// The training seed.
    pub seed: u64,
}

impl Cell {
    /// The run's folder name: `<algo>-<env>-<reward>-s<seed>`.
    pub fn name(&self) -> String {
        format!(
            "{}-{}-{}-s{}",
            algo_name(self.algo),
            env_name(self.env),
            self.reward.name(),
            self.seed
        )
    }
}

/// `--algo`'s name of an algorithm.
pub fn algo_name(a: Algo) -> String {
    a.to_possible_value()
        .map(|v| v.get_name().to_string())
        .unwrap_or_default()
}

/// `--env`'s name of a task.
pub fn env_name(e: EnvName) -> String {
    e.to_possible_value()
        .map(|v| v.get_name().to_string())
        .unwrap_or_default()
}

impl ExperimentConfig {
    /// Reads and checks an experiment file.
    pub fn from_file(path: &Path) -> Result<Self> {
        Ok(Self::load(path)?.0)
    }

    /// Reads and checks `arg`: an experiment file, or the name of a preset shipped with alsac
    /// (`table2`, the paper's Table 2) when no such file exists. Returns the experiment and
    /// its text.
    pub fn load(arg: &Path) -> Result<(Self, String)> {
        let text = match PRESETS.iter().find(|(name, _)| Path::new(name) == arg) {
            Some((_, text)) if !arg.exists() => (*text).to_string(),
            _ => fs::read_to_string(arg).with_context(|| {
                format!(
                    "reading {} (not a file, nor a preset: {})",
                    arg.display(),
                    PRESETS.map(|(n, _)| n).join(", ")
                )
            })?,
        };
        Ok((Self::parse(&text, arg)?, text))
    }

    fn parse(text: &str, path: &Path) -> Result<Self> {
        let c: Self = toml::from_str(text).with_context(|| format!("{}", path.display()))?;
        c.cells().with_context(|| format!("{}", path.display()))?;
        if c.name.is_empty()
            || !c
                .name
                .chars()
                .all(|ch| ch.is_ascii_alphanumeric() || "-_".contains(ch))
        {
            bail!(
                "{}: field `name`: must be a non-empty folder name of letters, digits, - and _",
                path.display()
            );
        }
        if c.env_steps == 0 {
            bail!("{}: field `env_steps`: must be positive", path.display());
        }
        for (algo, steps) in &c.budgets {
            if Algo::from_str(algo, false).is_err() {
                bail!(
                    "{}: field `budgets.{algo}`: unknown algorithm",
                    path.display()
                );
            }
            if *steps == 0 {
                bail!(
                    "{}: field `budgets.{algo}`: must be positive",
                    path.display()
                );
            }
        }
        if c.eval_episodes == 0 {
            bail!(
                "{}: field `eval_episodes`: must be positive",
                path.display()
            );
        }
        for b in &c.baselines {
            if Baseline::parse(b).is_none() {
                bail!(
                    "{}: field `baselines`: unknown baseline {b:?}",
                    path.display()
                );
            }
        }
        Ok(c)
    }

    /// The grid in run order: algorithm, env, reward, then seed.
    pub fn cells(&self) -> Result<Vec<Cell>> {
        let mut out = Vec::new();
        for a in &self.algos {
            let algo = Algo::from_str(a, false)
                .map_err(|_| anyhow::anyhow!("field `algos`: unknown algorithm {a:?}"))?;
            for e in &self.envs {
                let env = EnvName::from_str(e, false)
                    .map_err(|_| anyhow::anyhow!("field `envs`: unknown env {e:?}"))?;
                for r in &self.rewards {
                    let reward = RewardVariant::parse(r)
                        .with_context(|| format!("field `rewards`: unknown preset {r:?}"))?;
                    for seed in &self.seeds {
                        out.push(Cell {
                            algo,
                            env,
                            reward,
                            seed: *seed,
                        });
                    }
                }
            }
        }
        if out.is_empty() {
            bail!("the grid is empty (algos, envs, rewards and seeds each need one entry)");
        }
        Ok(out)
    }

    /// Env steps of each run of `algo`: its budget, else `env_steps`.
    pub fn env_steps_for(&self, algo: Algo) -> u64 {
        self.budgets
            .get(&algo_name(algo))
            .copied()
            .unwrap_or(self.env_steps)
    }

    /// `<out_dir>/<name>`.
    pub fn root(&self) -> PathBuf {
        self.out_dir.join(&self.name)
    }
}

/// The experiments shipped with alsac, by name.
pub const PRESETS: [(&str, &str); 1] = [(
    "table2",
    include_str!("../../assets/experiments/table2.toml"),
)];

/// The evaluation file of a run.
const EVAL_FILE: &str = "eval.json";

/// Runs (or continues) the experiment of `path`, then writes its report. Returns the
/// report's folder.
pub fn run(path: &Path) -> Result<PathBuf> {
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
                    seed: Some(cell.seed),
                    reward: Some(cell.reward),
                    run_dir: Some(dir.clone()),
                    ..TrainOptions::default()
                })?
            };
            if outcome.interrupted {
                report::write(&exp, &root)?;
                bail!(
                    "stopped in run {}; continue with `alsac experiment {}`",
                    cell.name(),
                    path.display()
                );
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
            })?;
            write_json(&file, &r)?;
            report::write(&exp, &root)?;
        }
    }
    report::write(&exp, &root)?;
    Ok(root)
}

/// `<root>/baselines/<env>-<baseline>.json`.
pub fn baseline_file(root: &Path, env: EnvName, baseline: &str) -> PathBuf {
    let clean: String = baseline
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '.' {
                c
            } else {
                '-'
            }
        })
        .collect();
    root.join("baselines")
        .join(format!("{}-{clean}.json", env_name(env)))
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

/// What the report needs of one run folder: its cell, metrics and evaluation.
pub fn load_run(root: &Path, cell: &Cell) -> Option<RunRecord> {
    let dir = root.join("runs").join(cell.name());
    let eval: Option<EvalReport> = fs::read_to_string(dir.join(EVAL_FILE))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let summary: Option<serde_json::Value> = fs::read_to_string(dir.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let episodes = report::read_episodes(&dir.join("metrics").join("episodes.csv")).ok()?;
    if episodes.is_empty() {
        return None;
    }
    Some(RunRecord {
        cell: cell.clone(),
        dir,
        episodes,
        summary,
        eval,
    })
}
