//! What an experiment is: its file ([`ExperimentConfig`], with the presets), the grid's cells
//! and where each run, evaluation and baseline lives under the experiment's folder. Read by
//! the runner (`experiment`) and the report (`experiment::report`) alike.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use alsac_actor::sim::baselines::Baseline;
use alsac_common::config::RewardVariant;
use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use serde::{Deserialize, Serialize};

use crate::train::{Algo, EnvName};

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
    /// The learner's threads for an algorithm, overriding the config's `learner.threads` for
    /// it (`[learner_threads]`, e.g. `lstm-sac = 2`). Default none.
    pub learner_threads: BTreeMap<String, u32>,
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
    /// `oracle`, `oracle:WEIGHT`, `oracle:WEIGHT:HORIZON`). Default random, scripted, apf at
    /// gains 1 to 4, oracle.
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
            learner_threads: BTreeMap::new(),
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

/// The most `[learner_threads]` an experiment may ask for.
const MAX_LEARNER_THREADS: u32 = 256;

/// Checks a table of per-algorithm values (`[budgets]`, `[learner_threads]`): every key an
/// algorithm, every value passing `bad` (which says what is wrong, if anything).
fn per_algo<T>(
    path: &Path,
    field: &str,
    table: &BTreeMap<String, T>,
    bad: impl Fn(&T) -> Option<&'static str>,
) -> Result<()> {
    for (algo, value) in table {
        if Algo::from_str(algo, false).is_err() {
            bail!(
                "{}: field `{field}.{algo}`: unknown algorithm",
                path.display()
            );
        }
        if let Some(why) = bad(value) {
            bail!("{}: field `{field}.{algo}`: {why}", path.display());
        }
    }
    Ok(())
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
        per_algo(path, "budgets", &c.budgets, |steps| {
            (*steps == 0).then_some("must be positive")
        })?;
        per_algo(path, "learner_threads", &c.learner_threads, |t| {
            (!(1..=MAX_LEARNER_THREADS).contains(t)).then_some("must be 1 to 256")
        })?;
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

    /// `[learner_threads]`'s entry for `algo`, if any.
    pub fn learner_threads_for(&self, algo: Algo) -> Option<u32> {
        self.learner_threads.get(&algo_name(algo)).copied()
    }

    /// `<out_dir>/<name>`.
    pub fn root(&self) -> PathBuf {
        self.out_dir.join(&self.name)
    }
}

/// The experiments shipped with alsac, by name.
pub const PRESETS: [(&str, &str); 1] = [(
    "table2",
    include_str!("../../../assets/experiments/table2.toml"),
)];

/// The evaluation file of a run.
pub(crate) const EVAL_FILE: &str = "eval.json";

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
