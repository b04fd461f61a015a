//! The run configuration: one TOML file whose sections map to crates.
//!
//! Every section is `#[serde(default, deny_unknown_fields)]`, so a file names only what it
//! changes, and a misspelt key is an error rather than a silently ignored knob. The defaults
//! are the paper's (SPEC.md); they are compiled in ([`RunConfig::default`]) and shipped as
//! `assets/configs/env1.toml`. [`RunConfig::from_toml_file`] parses and validates once, at the
//! edge, and every error names the file, the field and the reason.
//!
//! The range and cross-field rules of the sections defined here are in `validate.rs`; the
//! task, PPO and remote sections keep theirs beside their types.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

mod anneal;
mod average;
mod check;
mod ppo;
mod remote;
mod task;
mod validate;
pub use anneal::{ActorLrAnneal, ActorLrSchedule};
pub use average::ActorAverage;
pub use ppo::{LagrangianConfig, PpoConfig};
pub use remote::RemoteConfig;
pub use task::{BaseAction, ObservationKind, RewardVariant, RewardWeights, Task, TaskConfig};

/// Why a config was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not valid TOML, has an unknown key or a value of the wrong type.
    #[error("config {path}: field `{field}`: {message}")]
    Parse {
        /// The file (or `<embedded>`).
        path: PathBuf,
        /// Dotted path of the offending field (`.` for the top level).
        field: String,
        /// What the parser said.
        message: String,
    },
    /// A value is out of range or inconsistent with another.
    #[error("config {path}: field `{field}`: {reason}")]
    Invalid {
        /// The file (or `<embedded>`).
        path: PathBuf,
        /// Dotted path of the offending field.
        field: String,
        /// Why the value cannot be used.
        reason: String,
    },
    /// The resolved config could not be written as TOML.
    #[error("cannot serialise config: {0}")]
    Serialise(#[from] toml::ser::Error),
}

/// The whole configuration of one training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// The run as a whole: name, seed, size (`[run]`).
    pub run: RunSection,
    /// The environment, crate `actor::sim` (`[env]`).
    pub env: TaskConfig,
    /// The actor processes (`[actor]`).
    pub actor: ActorConfig,
    /// The replay server (`[replay]`).
    pub replay: ReplayConfig,
    /// The learner and its algorithm (`[learner]`).
    pub learner: LearnerConfig,
    /// The networks shared by actor and learner (`[nets]`).
    pub nets: NetsConfig,
    /// The iceoryx2 services (`[transport]`).
    pub transport: TransportConfig,
    /// PPO and its on-policy data path (`[ppo]`), read when `learner.algorithm = "ppo"`.
    pub ppo: PpoConfig,
    /// Actors on other hosts (`[remote]`), read by the bridge.
    pub remote: RemoteConfig,
}

/// `[run]`: identity and size of the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunSection {
    /// Run name: the folder under `root_dir`, and part of every service name. ASCII letters,
    /// digits, `-` and `_`, at most 40 characters. Default: empty, meaning the launcher picks
    /// `<algorithm>-<env>-<timestamp>`.
    pub name: String,
    /// Folder that holds run directories. Default `runs`.
    pub root_dir: PathBuf,
    /// Seed of every random number generator in the run (actors derive theirs from it and
    /// their id). Default 0.
    pub seed: u64,
    /// Actor processes. Default 2.
    pub actors: u32,
    /// Stop after this many episodes in total over all environments. Default 2000 (200,000 env
    /// steps, a few hours with SAC on 2 cores; the paper trained 10,000).
    pub episodes: u64,
    /// Restarts of one child within `restart_window_secs` before the launcher gives up on it
    /// and stops the run. Default 5: a child that crashes on every start stops the run within
    /// minutes, one that crashes now and then over days is restarted each time.
    pub max_restarts: u32,
    /// The window `max_restarts` counts over, in seconds. Default 600.
    pub restart_window_secs: u64,
    /// The back-off before a child's first restart in the window, in milliseconds; it doubles
    /// with each further restart in the window, up to 32 times this. Default 500.
    pub restart_backoff_ms: u64,
}

impl Default for RunSection {
    fn default() -> Self {
        Self {
            name: String::new(),
            root_dir: PathBuf::from("runs"),
            seed: 0,
            actors: 2,
            episodes: 2_000,
            max_restarts: 5,
            restart_window_secs: 600,
            restart_backoff_ms: 500,
        }
    }
}

/// `[actor]`: the actor processes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActorConfig {
    /// Environments stepped by each actor (one policy call per step for all). Default 4.
    pub envs_per_actor: u32,
    /// Env steps per actor of uniform random actions before the policy acts, in a fresh run
    /// (a resumed run acts with its checkpoint's policy at once). Default 2500.
    pub warmup_steps: u64,
    /// Transitions per published batch (a partial batch is flushed at each episode end).
    /// Default 64.
    pub publish_batch_transitions: u32,
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self {
            envs_per_actor: 4,
            warmup_steps: 2_500,
            publish_batch_transitions: 64,
        }
    }
}

/// How the replay server picks items.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SamplerKind {
    /// Every stored item equally likely.
    Uniform,
    /// Proportional to priority^alpha, with importance weights (sum tree).
    Prioritized,
}

/// `[replay]`: the replay server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplayConfig {
    /// Transitions held; the oldest is evicted first. Default 1_000_000 (the paper).
    pub capacity: u64,
    /// Transitions stored before any sample is served. Default 5000.
    pub min_size: u64,
    /// `uniform` or `prioritized`. Default `uniform`.
    pub sampler: SamplerKind,
    /// Priority exponent alpha (prioritized only). Default 0.6.
    pub priority_exponent: f32,
    /// Initial importance exponent beta, annealed linearly to 1 (prioritized only). Default 0.4.
    pub importance_beta_start: f32,
    /// Learner updates over which beta reaches 1. Default 100_000.
    pub importance_beta_anneal_updates: u64,
    /// Sampled transitions per inserted transition the rate limiter holds to; 0 turns it off.
    /// Default 256: with batches of 256, one update per stored transition, SAC's ratio
    /// (Algorithm 1: one gradient step per environment step). Actors that get ahead wait,
    /// blocked on a full transitions queue, and use no CPU. Off, the actors collect as fast as
    /// they can and each transition is sampled only as often as the learner keeps up (under
    /// once with AL-SAC on 2 cores), which does not learn the task (RESULTS.md).
    pub samples_per_insert: f64,
    /// How far (in sampled transitions) the ratio may drift before one side waits. Default
    /// 25_600 (100 batches of 256).
    pub samples_per_insert_error_buffer: f64,
    /// Seconds between snapshots (also written on SIGTERM); 0 disables periodic ones. Default 300.
    pub snapshot_interval_secs: u64,
    /// Also append every received transition to a log, so a SIGKILL loses nothing. Default false.
    pub append_log: bool,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            capacity: 1_000_000,
            min_size: 5_000,
            sampler: SamplerKind::Uniform,
            priority_exponent: 0.6,
            importance_beta_start: 0.4,
            importance_beta_anneal_updates: 100_000,
            samples_per_insert: 256.0,
            samples_per_insert_error_buffer: 25_600.0,
            snapshot_interval_secs: 300,
            append_log: false,
        }
    }
}

/// The learning algorithm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AlgorithmKind {
    /// Soft Actor-Critic (with the encoder of `[nets]`: mlp = SAC, lstm = LSTM-SAC,
    /// attn-lstm = AL-SAC).
    Sac,
    /// Twin Delayed DDPG.
    Td3,
    /// Proximal Policy Optimization, on-policy (`[ppo]`): no replay server, the actors' rollout
    /// segments go straight to the learner.
    Ppo,
}

/// How the learner computes SAC's updates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LearnerEngine {
    /// Hand-written forward and backward passes over flat parameters (the fast one).
    Fused,
    /// candle's autograd over `common::nets` (the reference the fused engine is tested
    /// against). TD3 always runs on it.
    Candle,
}

/// `[learner]`: the learner and its algorithm (SPEC §4, paper Table 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    /// `sac`, `td3` or `ppo`. Default `sac`.
    pub algorithm: AlgorithmKind,
    /// Actor learning rate. Default 5e-4.
    pub actor_lr: f64,
    /// `[learner.actor_lr_anneal]`: the actor's rate lowered linearly over a stretch of
    /// updates (SAC and TD3). Absent: constant. Default absent.
    pub actor_lr_anneal: Option<ActorLrAnneal>,
    /// `[learner.actor_average]`: a running average of the actor's weights, saved in the
    /// checkpoints and evaluated and shipped as the run's policy (SAC and TD3). Absent: the
    /// online actor is the policy. Default absent.
    pub actor_average: Option<ActorAverage>,
    /// Critic learning rate. Default 5e-4.
    pub critic_lr: f64,
    /// Entropy temperature learning rate (SAC). Default 5e-4.
    pub alpha_lr: f64,
    /// Initial entropy temperature alpha (SAC). Default 1.0.
    pub initial_alpha: f64,
    /// Target entropy; 0 means -|A| = -3. Default 0.
    pub target_entropy: f64,
    /// Discount gamma. Default 0.99.
    pub gamma: f64,
    /// Polyak coefficient tau of the target networks. Default 0.005.
    pub tau: f64,
    /// The learner multiplies every sampled reward by this before the update (episode
    /// returns and metrics keep the environment's rewards). Default 1 (the paper's rewards
    /// as they are). SAC's temperature and the critics' output scale both feel it (Haarnoja
    /// et al. 2018 tune it per task); the paper's Env1 rewards put Q near -10^4.
    pub reward_scale: f64,
    /// Transitions per update. Default 256.
    pub batch_size: u32,
    /// TD3: std of the target policy smoothing noise. Default 0.2.
    pub td3_policy_noise: f64,
    /// TD3: clip of the smoothing noise. Default 0.5.
    pub td3_noise_clip: f64,
    /// TD3: critic updates per actor update. Default 2.
    pub td3_policy_delay: u32,
    /// TD3: std of the actors' Gaussian exploration noise. Default 0.1.
    pub td3_exploration_noise: f64,
    /// Publish weights every this many updates. Default 100.
    pub publish_every_updates: u64,
    /// Checkpoint every this many updates. Default 10_000.
    pub checkpoint_every_updates: u64,
    /// Checkpoint at least every this many seconds. Default 600.
    pub checkpoint_every_secs: u64,
    /// Checkpoints kept. Default 3.
    pub keep_checkpoints: u32,
    /// Compute threads of the learner. Default 1 (it shares 2 cores with the actors). SAC's,
    /// TD3's and the recurrent variants' learner runs on cores `0..threads` and the rest of the
    /// run on the others; with `threads` at or above the core count nothing is pinned (an
    /// LSTM-SAC or AL-SAC run, whose actors wait on the learner, can give it both of 2 cores).
    pub threads: u32,
    /// `fused` or `candle`: how SAC's updates are computed (the same results to float
    /// rounding). Default `fused`.
    pub engine: LearnerEngine,
    /// `auto`, `bf16` or `fp32`: the fused engine's matrix-product inputs (weights, Adam and
    /// sums stay fp32). Default `fp32`, until a full training run in bf16 has been shown to
    /// learn what fp32 learns (RESULTS.md's figures are fp32); `auto` picks bf16 where the
    /// CPU has AMX tiles (BENCHMARKS.md has the speed).
    pub precision: Precision,
    /// `[learner.lagrangian]`: SAC-Lagrangian (or TD3): the same constraint on the share of
    /// colliding steps as `[ppo.lagrangian]`, its multiplier stepped once per
    /// `LAGRANGE_WINDOW_STEPS` env steps of the actors' finished episodes, and every sampled
    /// reward charged `multiplier x cost` before the update (RCPO's penalised reward).
    /// Absent: none. Default absent.
    pub lagrangian: Option<LagrangianConfig>,
    /// SAC-Lagrangian with a cost critic: instead of charging every sampled reward
    /// `multiplier x cost` (RCPO, one critic of the penalised reward), SAC learns the collision
    /// cost with its own critic (`Q_c`, a target without the entropy term) and its actor
    /// maximises `min(Q1, Q2) - multiplier x Q_c - alpha log pi`, so that a new multiplier
    /// moves the actor at once instead of after the critics have relearnt the penalised
    /// return (the Lagrangian SAC of Ha et al. 2020 and of OmniSafe). Needs
    /// `[learner.lagrangian]` and SAC. Default false.
    pub cost_critic: bool,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            algorithm: AlgorithmKind::Sac,
            actor_lr: 5e-4,
            actor_lr_anneal: None,
            actor_average: None,
            critic_lr: 5e-4,
            alpha_lr: 5e-4,
            initial_alpha: 1.0,
            target_entropy: 0.0,
            gamma: 0.99,
            tau: 0.005,
            reward_scale: 1.0,
            batch_size: 256,
            td3_policy_noise: 0.2,
            td3_noise_clip: 0.5,
            td3_policy_delay: 2,
            td3_exploration_noise: 0.1,
            publish_every_updates: 100,
            checkpoint_every_updates: 10_000,
            checkpoint_every_secs: 600,
            keep_checkpoints: 3,
            threads: 1,
            engine: LearnerEngine::Fused,
            precision: Precision::Fp32,
            lagrangian: None,
            cost_critic: false,
        }
    }
}

/// The number format of the fused learner's matrix products (SAC and its encoders).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Precision {
    /// bf16 where the CPU and the OS allow AMX tiles, else fp32.
    Auto,
    /// bf16 products (fp32 sums, fp32 weights, Adam and everything else): on AMX tiles, else
    /// on AVX512-BF16 (slower than fp32, said at start), else fp32 with a notice.
    Bf16,
    /// fp32 everywhere.
    Fp32,
}

/// The state encoder in front of the actor and critic heads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EncoderKind {
    /// The current state only (plain SAC).
    Mlp,
    /// Linear embedding and an LSTM over the last K states (LSTM-SAC).
    Lstm,
    /// Entity attention, pooled, then an LSTM over the last K steps (AL-SAC).
    AttnLstm,
}

/// `[nets]`: the networks actor and learner share (SPEC §3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NetsConfig {
    /// `mlp`, `lstm` or `attn-lstm`. Default `mlp` (SAC: it trains a working arm in hours on
    /// 2 cores; AL-SAC's `attn-lstm` is `--algo al-sac` away).
    pub encoder: EncoderKind,
    /// History length K: states seen by the lstm encoders. Default 4.
    pub history_len: u32,
    /// Width of the token / state embedding and the attention. Default 256.
    pub embed_dim: u32,
    /// LSTM hidden size. Default 256.
    pub lstm_hidden: u32,
    /// Hidden layers of the actor and critic heads. Default [512, 256].
    pub hidden: Vec<u32>,
    /// Lower clamp of the policy's log-std. Default -5 (cleanrl's bound; SPEC section 3).
    pub log_std_min: f32,
    /// Upper clamp of the policy's log-std. Default 2.
    pub log_std_max: f32,
}

impl Default for NetsConfig {
    fn default() -> Self {
        Self {
            encoder: EncoderKind::Mlp,
            history_len: 4,
            embed_dim: 256,
            lstm_hidden: 256,
            hidden: vec![512, 256],
            log_std_min: -5.0,
            log_std_max: 2.0,
        }
    }
}

/// `[transport]`: sizes of the iceoryx2 services.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TransportConfig {
    /// Publisher slots beyond the actors, for restarted actors whose dead predecessor is not
    /// yet cleaned up. Default 4.
    pub spare_publishers: u32,
    /// Batches a transitions subscriber buffers per actor before the actor waits. Default 8
    /// (512 transitions at the default batch): with the rate limiter on, this queue is how far
    /// an actor runs ahead of what the replay server admits, so a long one fills the replay
    /// with stale transitions; 8 costs the free-running collection nothing measurable
    /// (BENCHMARKS.md).
    pub transitions_buffer: u32,
    /// Episode summaries a subscriber buffers. Default 1024.
    pub episodes_buffer: u32,
    /// Initial size of a weights message, bytes; it grows as needed. Default 4 MiB.
    pub weights_initial_bytes: u64,
    /// Largest batch a sample request may ask for. Default 4096.
    pub max_batch: u32,
    /// How long a publisher waits for a subscriber to take a message before it fails, s.
    /// Default 60.
    pub send_timeout_secs: u64,
    /// Seconds between dead-node cleanups in the long-lived processes. Default 1.
    pub cleanup_interval_secs: u64,
}

impl Default for TransportConfig {
    fn default() -> Self {
        Self {
            spare_publishers: 4,
            transitions_buffer: 8,
            episodes_buffer: 1024,
            weights_initial_bytes: 4 << 20,
            max_batch: 4096,
            send_timeout_secs: 60,
            cleanup_interval_secs: 1,
        }
    }
}

impl ReplayConfig {
    /// The importance exponent beta after `updates` learner updates: linear from
    /// `importance_beta_start` to 1 over `importance_beta_anneal_updates` (Schaul et al. 2016).
    pub fn importance_beta(&self, updates: u64) -> f32 {
        let span = self.importance_beta_anneal_updates.max(1) as f64;
        let progress = (updates as f64 / span).min(1.0);
        let start = self.importance_beta_start as f64;
        (start + (1.0 - start) * progress) as f32
    }
}

const EMBEDDED: &str = "<embedded>";

impl RunConfig {
    /// Reads, parses and validates a config file.
    pub fn from_toml_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text, path)
    }

    /// Parses and validates TOML text; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &Path) -> Result<Self, ConfigError> {
        let de = toml::Deserializer::new(text);
        let config: RunConfig = serde_path_to_error::deserialize(de).map_err(|e| {
            let field = e.path().to_string();
            ConfigError::Parse {
                path: origin.to_path_buf(),
                field,
                message: e.into_inner().message().trim().to_string(),
            }
        })?;
        config.validate(origin)?;
        Ok(config)
    }

    /// The compiled-in defaults, validated (they are the paper's).
    pub fn embedded() -> Self {
        Self::default()
    }

    /// The resolved config as TOML, for the run directory.
    pub fn to_toml_string(&self) -> Result<String, ConfigError> {
        Ok(toml::to_string_pretty(self)?)
    }
}

/// The origin name used for the compiled-in config in errors.
pub fn embedded_origin() -> &'static Path {
    Path::new(EMBEDDED)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_the_papers() {
        let c = RunConfig::default();
        c.validate(embedded_origin()).expect("defaults validate");
        assert_eq!(c.learner.actor_lr, 5e-4);
        assert_eq!(c.learner.batch_size, 256);
        assert_eq!(c.replay.capacity, 1_000_000);
        assert_eq!(c.env.delta_m(), 0.1);
    }

    #[test]
    fn beta_anneals_linearly_to_one() {
        let r = ReplayConfig {
            importance_beta_start: 0.4,
            importance_beta_anneal_updates: 1000,
            ..ReplayConfig::default()
        };
        assert!((r.importance_beta(0) - 0.4).abs() < 1e-6);
        assert!((r.importance_beta(500) - 0.7).abs() < 1e-6);
        assert_eq!(r.importance_beta(1000), 1.0);
        assert_eq!(r.importance_beta(5000), 1.0);
    }

    #[test]
    fn round_trips_through_toml() {
        let mut c = RunConfig::default();
        c.run.seed = 42;
        c.env.task = Task::Env2;
        let text = c.to_toml_string().expect("serialises");
        let back = RunConfig::from_toml_str(&text, Path::new("x.toml")).expect("parses");
        assert_eq!(back, c);
    }

    #[test]
    fn nested_wrong_type_names_the_field() {
        let err =
            RunConfig::from_toml_str("[learner]\nbatch_size = \"big\"\n", Path::new("a.toml"))
                .expect_err("must fail");
        let msg = err.to_string();
        assert!(
            msg.contains("a.toml") && msg.contains("learner.batch_size"),
            "{msg}"
        );
    }
}
