//! `alsac eval`: a policy on N fresh episodes: a trained one (a run's newest checkpoint, a
//! checkpoint folder, or a shipped policy folder), deterministic, or a baseline of
//! `actor::sim::baselines`. Prints a table of success rate, safety rate and return (means and
//! spreads), writes them as JSON, and draws one episode (top and side views of the
//! end-effector path, the target path and the obstacles).
//!
//! Episode `i` is seeded with [`episode_seed`]`(seed, i)`, so the scenes do not depend on how
//! many threads share the episodes, and a seed that training never draws (training envs mix
//! the run seed with their actor and env ids in another way) gives scenes never trained on.

use std::path::{Path, PathBuf};

use alsac_actor::sim::baselines::{Baseline, Controller};
use alsac_actor::sim::env::PandaEnv;
use alsac_actor::sim::model::RobotModel;
use alsac_common::config::{embedded_origin, BaseAction, RunConfig, Task};
use alsac_common::nets::candle::{Device, Tensor};
use alsac_common::nets::candle_nn::VarMap;
use alsac_common::nets::infer::FastActor;
use alsac_common::nets::{import_safetensors, ActingPolicy};
use alsac_common::wire::{ActorId, EnvId, EpisodeSummary, ACTION_DIM, OBS_DIM};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::episode_plot::{draw_episode, Trace};
use crate::tools::resolve_asset;
use crate::train::EnvName;

/// Where the evaluated policy comes from.
#[derive(Debug, Clone)]
pub enum PolicySource {
    /// The newest complete checkpoint of a run directory.
    Run(PathBuf),
    /// One checkpoint folder (`<run>/checkpoints/ckpt-...`).
    Checkpoint(PathBuf),
    /// A shipped policy folder (`assets/policies/<algo>-<env>/`, see [`write_policy_dir`]).
    PolicyDir(PathBuf),
    /// A baseline, on the env of `EvalOptions::config`.
    Baseline(Baseline),
}

/// What `alsac eval` was asked.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// The policy.
    pub source: PolicySource,
    /// The env config for a baseline (default: the embedded one); a trained policy uses its
    /// own run's config.
    pub config: Option<PathBuf>,
    /// Override the task (env1 or env2).
    pub env: Option<EnvName>,
    /// Episodes.
    pub episodes: u64,
    /// Base seed of the scenes.
    pub seed: u64,
    /// Threads sharing the episodes.
    pub threads: usize,
    /// Where to draw episode 0 (default: the run's `plots/` folder; nothing for a policy
    /// folder, a baseline or a loose checkpoint unless given).
    pub plot: Option<PathBuf>,
    /// Evaluate a checkpoint's online actor even where it holds an averaged one
    /// (`learner.actor_average`), which is evaluated otherwise.
    pub online_actor: bool,
}

/// One episode's metrics.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EpisodeRow {
    /// Steps within the goal threshold / episode steps.
    pub success: f64,
    /// 1 - colliding steps / episode steps.
    pub safety: f64,
    /// Undiscounted return.
    #[serde(rename = "return")]
    pub episode_return: f64,
    /// Colliding steps.
    pub collision_steps: u32,
    /// End-effector-to-target distance at the end, m.
    pub final_distance_m: f64,
}

/// What `alsac eval` measured. Rates lie in [0, 1].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalReport {
    /// The policy (a baseline's name, or `sac-mlp`, `sac-attn-lstm`, ...).
    pub policy: String,
    /// The checkpoint or policy folder evaluated, if trained.
    pub source: Option<PathBuf>,
    /// The policy's update count, if trained.
    pub updates: Option<u64>,
    /// Whether the weights evaluated are the learner's averaged actor (`learner.actor_average`)
    /// rather than the online one.
    #[serde(default)]
    pub averaged_actor: bool,
    /// `env1` or `env2`.
    pub env: String,
    /// The base seed of the scenes.
    pub seed: u64,
    /// Episodes evaluated.
    pub episodes: usize,
    /// Mean success rate.
    pub success: f64,
    /// Mean safety rate.
    pub safety: f64,
    /// Mean return.
    #[serde(rename = "return")]
    pub episode_return: f64,
    /// Standard deviation of the success rate over episodes.
    pub success_std: f64,
    /// Standard deviation of the safety rate over episodes.
    pub safety_std: f64,
    /// Standard deviation of the return over episodes.
    pub return_std: f64,
    /// Every episode.
    pub per_episode: Vec<EpisodeRow>,
    /// The PNG of episode 0, if drawn.
    pub plot: Option<PathBuf>,
}

/// The seed of scene `i` of an evaluation with base seed `seed`.
pub fn episode_seed(seed: u64, i: u64) -> u64 {
    (seed ^ 0x6576_616c_0000_0000).wrapping_add((i + 1).wrapping_mul(0xd1b5_4a32_d192_ed03))
}

fn mean_std(v: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = v.clone().count().max(1) as f64;
    let m = v.clone().sum::<f64>() / n;
    let var = v.map(|x| (x - m).powi(2)).sum::<f64>() / n;
    (m, var.sqrt())
}

/// A trained actor, loaded once and instantiated per thread.
pub struct Trained {
    /// The run's config (the policy's nets and the env it was trained on).
    pub config: RunConfig,
    /// The actor's safetensors.
    pub weights: Vec<u8>,
    /// The checkpoint or policy folder read.
    pub origin: PathBuf,
    /// The learner's updates at that checkpoint.
    pub updates: Option<u64>,
    /// The run's `plots/` folder, where there is one.
    pub plots: Option<PathBuf>,
    /// The weights are the learner's averaged actor (`learner.actor_average`).
    pub averaged: bool,
}

/// The manifest of a shipped policy folder.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyManifest {
    /// `sac`, `lstm-sac`, `al-sac` or `td3`.
    pub algo: String,
    /// `env1` or `env2`.
    pub env: String,
    /// The learner's updates when the checkpoint was written.
    pub updates: u64,
    /// The run it comes from, and the command that trained it.
    pub trained_by: String,
    /// The config file beside it (the run's resolved config).
    pub config: String,
    /// The actor's weights beside it.
    pub actor: String,
    /// The weights are the learner's averaged actor (`learner.actor_average`), not its online
    /// one. Absent: false.
    #[serde(default)]
    pub averaged: bool,
}

/// The manifest file of a policy folder.
pub const POLICY_MANIFEST: &str = "policy.toml";

/// The actor file of a checkpoint the evaluation reads: the averaged actor where the checkpoint
/// holds one (`learner.actor_average`) unless `online` asks for the online one, and whether it
/// is the average.
fn checkpoint_actor(
    manifest: &alsac_learner::checkpoint::Manifest,
    online: bool,
) -> (String, bool) {
    let averaged = format!("{}.safetensors", alsac_learner::average::GROUP);
    if !online && manifest.files.iter().any(|f| f.name == averaged) {
        (averaged, true)
    } else {
        ("actor.safetensors".to_string(), false)
    }
}

/// Reads a trained policy: the config and actor weights of `source` (`None` for a baseline).
/// A checkpoint's averaged actor is read where it has one, unless `online_actor`.
pub fn load_trained(source: &PolicySource, online_actor: bool) -> Result<Option<Trained>> {
    let (ckpt, config_path, plots) = match source {
        PolicySource::Baseline(_) => return Ok(None),
        PolicySource::PolicyDir(d) => {
            let path = d.join(POLICY_MANIFEST);
            let text = std::fs::read_to_string(&path).with_context(|| {
                format!("reading {} (a policy folder holds one)", path.display())
            })?;
            let m: PolicyManifest =
                toml::from_str(&text).with_context(|| format!("{}", path.display()))?;
            let config = RunConfig::from_toml_file(&d.join(&m.config))?;
            let actor = d.join(&m.actor);
            let weights =
                std::fs::read(&actor).with_context(|| format!("reading {}", actor.display()))?;
            return Ok(Some(Trained {
                config,
                weights,
                origin: d.clone(),
                updates: Some(m.updates),
                plots: None,
                averaged: m.averaged,
            }));
        }
        PolicySource::Run(d) => {
            let (newest, warnings) = alsac_learner::checkpoint::newest(&d.join("checkpoints"))?;
            for w in warnings {
                eprintln!("alsac: warning: {w}");
            }
            let c = newest.with_context(|| format!("{}: no complete checkpoint", d.display()))?;
            (c.path, d.join("config.toml"), Some(d.join("plots")))
        }
        PolicySource::Checkpoint(p) => {
            let run = p.parent().and_then(Path::parent);
            let config = run
                .map(|r| r.join("config.toml"))
                .filter(|c| c.is_file())
                .with_context(|| {
                    format!(
                        "{}: no config.toml two folders up (a checkpoint lives in <run>/checkpoints/)",
                        p.display()
                    )
                })?;
            (p.clone(), config, run.map(|r| r.join("plots")))
        }
    };
    let config = RunConfig::from_toml_file(&config_path)?;
    let manifest = alsac_learner::checkpoint::read(&ckpt)?.manifest;
    let (file, averaged) = checkpoint_actor(&manifest, online_actor);
    let actor = ckpt.join(file);
    let weights = std::fs::read(&actor).with_context(|| format!("reading {}", actor.display()))?;
    Ok(Some(Trained {
        config,
        weights,
        origin: ckpt,
        updates: Some(manifest.updates),
        plots: plots.filter(|p| p.is_dir()),
        averaged,
    }))
}

/// The policy's name in reports: `sac-mlp`, `sac-lstm`, `sac-attn-lstm`, `td3-mlp`, ...
fn trained_name(config: &RunConfig) -> String {
    let algo = format!("{:?}", config.learner.algorithm).to_lowercase();
    let enc = match config.nets.encoder {
        alsac_common::config::EncoderKind::Mlp => "mlp",
        alsac_common::config::EncoderKind::Lstm => "lstm",
        alsac_common::config::EncoderKind::AttnLstm => "attn-lstm",
    };
    format!("{algo}-{enc}")
}

/// One thread's episodes as (index, summary), with the trace of episode 0 if it ran there.
type Share = (Vec<(u64, EpisodeSummary)>, Option<Trace>);

/// What acts in one thread.
enum Agent {
    Neural {
        policy: Box<ActingPolicy>,
        /// SAC's actor without candle (`nets::infer`), which acts where there is one.
        fast: Option<Box<FastActor>>,
        k: usize,
        window: Vec<f32>,
        mask: Vec<f32>,
    },
    Baseline(Box<Controller>),
}

impl Agent {
    fn start(&mut self, obs: &[f32; OBS_DIM]) {
        if let Agent::Neural {
            k, window, mask, ..
        } = self
        {
            window.fill(0.0);
            mask.fill(0.0);
            window[(*k - 1) * OBS_DIM..].copy_from_slice(obs);
            mask[*k - 1] = 1.0;
        }
    }

    fn act(&mut self, env: &PandaEnv) -> Result<[f32; ACTION_DIM]> {
        match self {
            Agent::Baseline(c) => Ok(c.act(env)?),
            Agent::Neural {
                policy,
                fast,
                k,
                window,
                mask,
            } => {
                let a = if let Some(fast) = fast {
                    let mut a = [0.0f32; ACTION_DIM];
                    fast.act(window, mask, &mut a)?;
                    a
                } else {
                    let dev = Device::Cpu;
                    let s = Tensor::from_slice(window, (1, *k, OBS_DIM), &dev)?;
                    let m = Tensor::from_slice(mask, (1, *k), &dev)?;
                    let v = policy.act(&s, &m)?.flatten_all()?.to_vec1::<f32>()?;
                    match v.as_slice() {
                        [x, y, z] => [*x, *y, *z],
                        _ => bail!(
                            "the policy produced {} action values, not {ACTION_DIM}",
                            v.len()
                        ),
                    }
                };
                if a.iter().any(|v| !v.is_finite()) {
                    bail!("the policy produced a non-finite action {a:?}");
                }
                Ok(a)
            }
        }
    }

    fn observe(&mut self, obs: &[f32; OBS_DIM]) {
        if let Agent::Neural {
            k, window, mask, ..
        } = self
        {
            window.copy_within(OBS_DIM.., 0);
            window[(*k - 1) * OBS_DIM..].copy_from_slice(obs);
            mask.copy_within(1.., 0);
            mask[*k - 1] = 1.0;
        }
    }
}

/// Evaluates the policy of `opts` on `opts.episodes` fresh episodes.
pub fn eval(opts: &EvalOptions) -> Result<EvalReport> {
    let trained = load_trained(&opts.source, opts.online_actor)?;
    let mut config = match (&trained, &opts.config) {
        (Some(t), None) => t.config.clone(),
        (Some(_), Some(c)) => bail!(
            "--config {}: a trained policy runs on its own run's config (use --env to change the task)",
            c.display()
        ),
        (None, Some(c)) => RunConfig::from_toml_file(c)?,
        (None, None) => {
            let c = RunConfig::default();
            c.validate(embedded_origin())?;
            c
        }
    };
    if let Some(e) = opts.env {
        config.env.task = match e {
            EnvName::Env1 => Task::Env1,
            EnvName::Env2 => Task::Env2,
        };
    }
    if matches!(opts.source, PolicySource::Baseline(_)) {
        // A baseline is a whole policy, never a residual on the config's base action.
        config.env.base_action = BaseAction::None;
    }
    let urdf = resolve_asset(&config.env.urdf).context("env.urdf")?;
    let model = RobotModel::from_file(&urdf)?;
    let episodes = opts.episodes.max(1);
    let threads = opts.threads.clamp(1, episodes as usize);
    let make_agent = |env: &PandaEnv| -> Result<Agent> {
        Ok(match (&opts.source, &trained) {
            (PolicySource::Baseline(b), _) => {
                Agent::Baseline(Box::new(Controller::new(*b, env, &model, opts.seed)?))
            }
            (_, Some(t)) => {
                let varmap = VarMap::new();
                let policy =
                    ActingPolicy::new(t.config.learner.algorithm, 0.0, &t.config.nets, &varmap)?;
                import_safetensors(&varmap, &t.weights)
                    .with_context(|| format!("{}", t.origin.display()))?;
                let k = t.config.nets.history_len as usize;
                let fast = match t.config.learner.algorithm {
                    alsac_common::config::AlgorithmKind::Sac => {
                        Some(Box::new(FastActor::new(&t.config.nets, 1, &varmap)?))
                    }
                    _ => None,
                };
                Agent::Neural {
                    policy: Box::new(policy),
                    fast,
                    k,
                    window: vec![0.0; k * OBS_DIM],
                    mask: vec![0.0; k],
                }
            }
            (_, None) => bail!("no policy to evaluate"),
        })
    };
    // Episodes i = t, t + threads, ... run in thread t; thread 0 records episode 0.
    let run_share = |t: usize| -> Result<Share> {
        let mut env = PandaEnv::new(&config.env, &model, 0, ActorId(0), EnvId(t as u32))?;
        let mut agent = make_agent(&env)?;
        let mut out = Vec::new();
        let mut trace = None;
        let mut obs = [0.0f32; OBS_DIM];
        for i in (t as u64..episodes).step_by(threads) {
            env.reseed(episode_seed(opts.seed, i));
            env.reset(&mut obs);
            agent.start(&obs);
            let mut tr = (i == 0).then(|| Trace::new(&env));
            if let Some(tr) = tr.as_mut() {
                tr.record(&env);
            }
            loop {
                let a = agent.act(&env)?;
                let step = env.step(a, &mut obs)?;
                agent.observe(&obs);
                if let Some(tr) = tr.as_mut() {
                    tr.record(&env);
                }
                if step.done() {
                    break;
                }
            }
            out.push((i, env.summary()));
            if tr.is_some() {
                trace = tr;
            }
        }
        Ok((out, trace))
    };
    let results: Vec<Result<Share>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let run_share = &run_share;
                s.spawn(move || run_share(t))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("an evaluation thread panicked")))
            })
            .collect()
    });
    let mut summaries = Vec::new();
    let mut trace = None;
    for r in results {
        let (s, t) = r?;
        summaries.extend(s);
        if t.is_some() {
            trace = t;
        }
    }
    summaries.sort_by_key(|(i, _)| *i);
    let rows: Vec<EpisodeRow> = summaries
        .iter()
        .map(|(_, s)| EpisodeRow {
            success: f64::from(s.success_rate),
            safety: f64::from(s.safety_rate),
            episode_return: s.episode_return,
            collision_steps: s.collision_steps,
            final_distance_m: f64::from(s.final_distance_m),
        })
        .collect();
    let name = match (&opts.source, &trained) {
        (PolicySource::Baseline(b), _) => b.name(),
        (_, Some(t)) => trained_name(&t.config),
        (_, None) => String::new(),
    };
    // Episode 0 is drawn into a run's `plots/` folder, or where `--plot` says; never into
    // the working folder unasked.
    let plot = opts
        .plot
        .clone()
        .or_else(|| match (&opts.source, &trained) {
            (PolicySource::PolicyDir(_) | PolicySource::Baseline(_), _) => None,
            (_, Some(t)) => t
                .plots
                .as_ref()
                .map(|p| p.join(format!("eval-{}-episode0.png", t.updates.unwrap_or(0)))),
            (_, None) => None,
        });
    if let (Some(p), Some(t)) = (&plot, &trace) {
        draw_episode(p, t)?;
    }
    let (success, success_std) = mean_std(rows.iter().map(|r| r.success));
    let (safety, safety_std) = mean_std(rows.iter().map(|r| r.safety));
    let (episode_return, return_std) = mean_std(rows.iter().map(|r| r.episode_return));
    Ok(EvalReport {
        policy: name,
        source: trained.as_ref().map(|t| t.origin.clone()),
        updates: trained.as_ref().and_then(|t| t.updates),
        averaged_actor: trained.as_ref().is_some_and(|t| t.averaged),
        env: format!("{:?}", config.env.task).to_lowercase(),
        seed: opts.seed,
        episodes: rows.len(),
        success,
        safety,
        episode_return,
        success_std,
        safety_std,
        return_std,
        per_episode: rows,
        plot: plot.filter(|_| trace.is_some()),
    })
}

/// Copies the newest checkpoint's actor of run `run` (its averaged actor where it holds one,
/// `learner.actor_average`, unless `online` asks for the online one) and the run's config into
/// `dir` with a [`PolicyManifest`], so that `alsac eval --policy-dir dir` can load it without
/// the run.
pub fn write_policy_dir(
    run: &Path,
    dir: &Path,
    algo: &str,
    trained_by: &str,
    online: bool,
) -> Result<()> {
    let (newest, _) = alsac_learner::checkpoint::newest(&run.join("checkpoints"))?;
    let c = newest.with_context(|| format!("{}: no complete checkpoint", run.display()))?;
    let config = RunConfig::from_toml_file(&run.join("config.toml"))?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let (file, averaged) = checkpoint_actor(&c.manifest, online);
    std::fs::copy(c.path.join(file), dir.join("actor.safetensors"))
        .with_context(|| format!("copying the actor into {}", dir.display()))?;
    std::fs::write(dir.join("config.toml"), config.to_toml_string()?)?;
    let manifest = PolicyManifest {
        algo: algo.to_string(),
        env: format!("{:?}", config.env.task).to_lowercase(),
        updates: c.manifest.updates,
        trained_by: trained_by.to_string(),
        config: "config.toml".into(),
        actor: "actor.safetensors".into(),
        averaged,
    };
    std::fs::write(
        dir.join(POLICY_MANIFEST),
        toml::to_string_pretty(&manifest)?,
    )?;
    Ok(())
}

/// Prints the report as a table.
pub fn print(report: &EvalReport) {
    let actor = if report.averaged_actor {
        " (the averaged actor)"
    } else {
        ""
    };
    match (&report.source, report.updates) {
        (Some(s), Some(u)) => {
            println!("{}{actor} from {} (update {u})", report.policy, s.display())
        }
        _ => println!("{}{actor}", report.policy),
    }
    println!(
        "{:>8} {:>9} {:>9} {:>11}",
        "episode", "success", "safety", "return"
    );
    for (i, r) in report.per_episode.iter().enumerate() {
        println!(
            "{:>8} {:>8.1}% {:>8.1}% {:>11.1}",
            i,
            100.0 * r.success,
            100.0 * r.safety,
            r.episode_return
        );
    }
    println!(
        "{:>8} {:>8.1}% {:>8.1}% {:>11.1}\n{:>8} {:>8.1}% {:>8.1}% {:>11.1}",
        "mean",
        100.0 * report.success,
        100.0 * report.safety,
        report.episode_return,
        "std",
        100.0 * report.success_std,
        100.0 * report.safety_std,
        report.return_std
    );
    if let Some(p) = &report.plot {
        println!("episode 0: {}", p.display());
    }
}
