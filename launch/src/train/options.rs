//! `alsac train`'s options: the `--algo` and `--env` names, [`TrainOptions`], the config they
//! resolve to, and the duration printed at the start.

use std::path::PathBuf;
use std::time::Duration;

use alsac_common::config::{AlgorithmKind, EncoderKind, RewardVariant, RunConfig, Task};
use anyhow::{Context, Result};

/// The algorithms of the paper as `--algo` names them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Algo {
    /// SAC with the MLP encoder.
    Sac,
    /// SAC with the LSTM encoder.
    LstmSac,
    /// SAC with the attention + LSTM encoder (the paper's).
    AlSac,
    /// TD3 with the MLP encoder.
    Td3,
    /// PPO with the MLP encoder (on-policy: no replay server).
    Ppo,
}

/// The tasks as `--env` names them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EnvName {
    /// delta = 0.1 m.
    Env1,
    /// delta = 0.05 m.
    Env2,
}

/// What `alsac train` was asked.
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    /// `--config`.
    pub config: Option<PathBuf>,
    /// `--env`.
    pub env: Option<EnvName>,
    /// `--algo`.
    pub algo: Option<Algo>,
    /// `--actors`.
    pub actors: Option<u32>,
    /// `--envs-per-actor`.
    pub envs_per_actor: Option<u32>,
    /// `--learner-threads`.
    pub learner_threads: Option<u32>,
    /// `--episodes`.
    pub episodes: Option<u64>,
    /// `--seed`.
    pub seed: Option<u64>,
    /// `--reward`.
    pub reward: Option<RewardVariant>,
    /// `--run-dir`.
    pub run_dir: Option<PathBuf>,
    /// `--listen`: accept actors of other hosts on this endpoint (sets `remote.listen`).
    pub listen: Option<String>,
    /// `--remote-actors`: how many (sets `remote.actors`; default 8 when listening).
    pub remote_actors: Option<u32>,
}

/// Remote actor slots a listening learner host opens when neither `--remote-actors` nor
/// `remote.actors` says.
pub const DEFAULT_REMOTE_ACTORS: u32 = 8;

/// `assets/configs/ppo-lagrangian.toml`, compiled in: what `alsac train` trains when no
/// `--config` is given and `--algo` is absent or `ppo`. It is the design that trains a working
/// arm in minutes here (PPO-Lagrangian at a 19.5% collision limit, 4M env steps: 81.3% success
/// and 82.1% safety over 4 seeds, RESULTS.md), where SAC's default design tracks but collides
/// (96.0% / 57.0%). Keys it does not name are [`RunConfig::embedded`]'s.
pub const DEFAULT_TRAIN_TOML: &str = include_str!("../../../assets/configs/ppo-lagrangian.toml");

/// How errors and the run's log name [`DEFAULT_TRAIN_TOML`].
pub const DEFAULT_TRAIN_ORIGIN: &str = "<embedded assets/configs/ppo-lagrangian.toml>";

/// [`DEFAULT_TRAIN_TOML`] parsed and validated.
pub fn default_train_config() -> Result<RunConfig> {
    RunConfig::from_toml_str(
        DEFAULT_TRAIN_TOML,
        std::path::Path::new(DEFAULT_TRAIN_ORIGIN),
    )
    .context("the embedded default train config")
}

/// The config of a new `alsac train` run: the file, or without one the embedded default
/// ([`DEFAULT_TRAIN_TOML`] when `--algo` is absent or `ppo`, the compiled-in defaults for the
/// other `--algo`s), with the options applied.
pub fn resolve_train_config(opts: &TrainOptions) -> Result<RunConfig> {
    resolve(opts, true)
}

/// The file (or the compiled-in defaults, [`RunConfig::embedded`]) with the options applied:
/// what the benches measure, so that their figures stay comparable whatever `train` defaults to.
pub fn resolve_config(opts: &TrainOptions) -> Result<RunConfig> {
    resolve(opts, false)
}

/// What `alsac train` says at its start about the config it took when none was given.
pub fn default_config_line(opts: &TrainOptions) -> Option<String> {
    match (&opts.config, opts.algo) {
        (Some(_), _) => None,
        (None, None | Some(Algo::Ppo)) => Some(format!(
            "no --config: the embedded default {DEFAULT_TRAIN_ORIGIN} (PPO-Lagrangian on Env1; \
             `--algo sac|al-sac|...` trains the compiled-in SAC design instead)"
        )),
        (None, Some(_)) => Some(
            "no --config: the compiled-in defaults (assets/configs/env1.toml) with --algo".into(),
        ),
    }
}

fn resolve(opts: &TrainOptions, train_default: bool) -> Result<RunConfig> {
    let (mut config, origin) = match (&opts.config, opts.algo) {
        (Some(path), _) => (RunConfig::from_toml_file(path)?, path.clone()),
        (None, None | Some(Algo::Ppo)) if train_default => {
            (default_train_config()?, PathBuf::from(DEFAULT_TRAIN_ORIGIN))
        }
        (None, _) => (
            RunConfig::embedded(),
            alsac_common::config::embedded_origin().to_path_buf(),
        ),
    };
    if let Some(env) = opts.env {
        config.env.task = match env {
            EnvName::Env1 => Task::Env1,
            EnvName::Env2 => Task::Env2,
        };
    }
    if let Some(algo) = opts.algo {
        let (algorithm, encoder) = match algo {
            Algo::Sac => (AlgorithmKind::Sac, EncoderKind::Mlp),
            Algo::LstmSac => (AlgorithmKind::Sac, EncoderKind::Lstm),
            Algo::AlSac => (AlgorithmKind::Sac, EncoderKind::AttnLstm),
            Algo::Td3 => (AlgorithmKind::Td3, EncoderKind::Mlp),
            Algo::Ppo => (AlgorithmKind::Ppo, EncoderKind::Mlp),
        };
        config.learner.algorithm = algorithm;
        config.nets.encoder = encoder;
    }
    if let Some(n) = opts.actors {
        config.run.actors = n;
    }
    if let Some(n) = opts.envs_per_actor {
        config.actor.envs_per_actor = n;
    }
    if let Some(n) = opts.learner_threads {
        config.learner.threads = n;
    }
    if let Some(n) = opts.episodes {
        config.run.episodes = n;
    }
    if let Some(s) = opts.seed {
        config.run.seed = s;
    }
    if let Some(r) = opts.reward {
        config.env.reward = r;
    }
    if let Some(l) = &opts.listen {
        config.remote.listen = Some(l.clone());
        if config.remote.actors == 0 {
            config.remote.actors = DEFAULT_REMOTE_ACTORS;
        }
    }
    if let Some(n) = opts.remote_actors {
        config.remote.actors = n;
    }
    config
        .validate(&origin)
        .with_context(|| "after applying the command-line options".to_string())?;
    Ok(config)
}

pub(super) fn algo_name(config: &RunConfig) -> &'static str {
    match (config.learner.algorithm, config.nets.encoder) {
        (AlgorithmKind::Td3, _) => "td3",
        (AlgorithmKind::Ppo, EncoderKind::Mlp) => "ppo",
        (AlgorithmKind::Ppo, EncoderKind::Lstm) => "lstm-ppo",
        (AlgorithmKind::Ppo, EncoderKind::AttnLstm) => "al-ppo",
        (AlgorithmKind::Sac, EncoderKind::Mlp) => "sac",
        (AlgorithmKind::Sac, EncoderKind::Lstm) => "lstm-sac",
        (AlgorithmKind::Sac, EncoderKind::AttnLstm) => "al-sac",
    }
}

/// Learner updates per second of each encoder in the whole system on the 2 cores here
/// (BENCHMARKS.md and RESULTS.md: SAC's MLP 55-70, LSTM-SAC about 8, AL-SAC about 2.5), for the
/// duration printed at the start. Another machine will differ; the progress line's ETA
/// measures.
fn updates_per_sec_here(encoder: EncoderKind) -> f64 {
    match encoder {
        EncoderKind::Mlp => 60.0,
        EncoderKind::Lstm => 8.0,
        EncoderKind::AttnLstm => 2.5,
    }
}

/// PPO's env steps per second in the whole system on the 2 cores here with the MLP networks
/// (BENCHMARKS.md: `bench system --algo ppo`, 4,381 the median of four pairs; 4M-step runs took
/// 15-20 min), for the duration printed at the start. The recurrent encoders are not measured
/// for PPO here, so no duration is printed for them.
const PPO_MLP_ENV_STEPS_PER_SEC_HERE: f64 = 4_000.0;

/// "SAC (mlp) for 2000 episodes (200000 env steps, 200000 updates): about 0.9 h ..." when
/// the rate limiter sets the pace (it does by default); `None` with the limiter off. For PPO
/// (MLP) the pace is its measured collection rate.
pub fn expected_duration(config: &RunConfig) -> Option<String> {
    let spi = config.replay.samples_per_insert;
    let steps = config.run.episodes * u64::from(config.env.episode_steps);
    if config.learner.algorithm == AlgorithmKind::Ppo {
        if config.nets.encoder != EncoderKind::Mlp {
            return None;
        }
        let rate = PPO_MLP_ENV_STEPS_PER_SEC_HERE;
        return Some(format!(
            "{} ({:?} encoder) for {} episodes ({steps} env steps): about {} at {rate} env \
             steps/s, PPO's rate in the whole system on 2 cores of the machine it was measured on",
            algo_name(config).to_uppercase(),
            config.nets.encoder,
            config.run.episodes,
            crate::progress::human(Duration::from_secs_f64(steps as f64 / rate)),
        ));
    }
    if spi <= 0.0 {
        return None;
    }
    let updates = steps as f64 * spi / f64::from(config.learner.batch_size.max(1));
    let rate = updates_per_sec_here(config.nets.encoder);
    let secs = updates / rate;
    let mut line = format!(
        "{} ({:?} encoder) for {} episodes ({steps} env steps, {updates:.0} updates): about \
         {} at {rate} updates/s, this encoder's rate on 2 cores of the machine it was \
         measured on",
        algo_name(config).to_uppercase(),
        config.nets.encoder,
        config.run.episodes,
        crate::progress::human(Duration::from_secs_f64(secs)),
    );
    if secs > 86_400.0 {
        line.push_str(
            "; more than a day: fewer episodes (--episodes), fewer updates per env step \
             (replay.samples_per_insert) or SAC's MLP (--algo sac) shorten it",
        );
    }
    Some(line)
}

#[cfg(test)]
mod tests {
    use super::*;
    use alsac_common::config::EncoderKind;

    #[test]
    fn train_without_a_config_takes_the_ppo_lagrangian_default_and_benches_keep_theirs() {
        let c = resolve_train_config(&TrainOptions::default()).expect("the default resolves");
        assert_eq!(c.learner.algorithm, AlgorithmKind::Ppo);
        assert_eq!(c.nets.encoder, EncoderKind::Mlp);
        assert_eq!(c.run.episodes, 40_000);
        let l = c.ppo.lagrangian.as_ref().expect("PPO-Lagrangian");
        assert_eq!((l.cost_limit, l.ki, l.kp), (0.195, 0.2, 5.0));
        assert!(c.ppo.normalize_observations);
        assert_eq!(c.env.reward_distance_outside_goal, Some(true));
        // Keys the file does not name are the compiled-in defaults.
        let base = RunConfig::embedded();
        assert_eq!(
            (c.replay.clone(), c.actor.clone()),
            (base.replay.clone(), base.actor.clone())
        );
        assert_eq!(c.run.actors, base.run.actors);
        // `--algo ppo` is the same design; another `--algo` the compiled-in defaults.
        let ppo = resolve_train_config(&TrainOptions {
            algo: Some(Algo::Ppo),
            ..Default::default()
        })
        .expect("resolves");
        assert_eq!(ppo, c);
        let sac = resolve_train_config(&TrainOptions {
            algo: Some(Algo::Sac),
            ..Default::default()
        })
        .expect("resolves");
        assert_eq!(sac, base);
        // The benches measure the compiled-in defaults, as before.
        assert_eq!(
            resolve_config(&TrainOptions::default()).expect("resolves"),
            base
        );
        let line = expected_duration(&c).expect("PPO (MLP) has a measured rate");
        assert!(
            line.contains("4000000 env steps") && line.contains("about 16 min"),
            "{line}"
        );
        let said = default_config_line(&TrainOptions::default()).expect("no --config");
        assert!(said.contains("ppo-lagrangian.toml"), "{said}");
    }

    #[test]
    fn learner_threads_set_the_learners_threads_and_zero_is_refused() {
        let c = resolve_train_config(&TrainOptions {
            algo: Some(Algo::LstmSac),
            learner_threads: Some(2),
            ..Default::default()
        })
        .expect("resolves");
        assert_eq!((c.learner.threads, c.nets.encoder), (2, EncoderKind::Lstm));
        let err = resolve_train_config(&TrainOptions {
            algo: Some(Algo::LstmSac),
            learner_threads: Some(0),
            ..Default::default()
        })
        .expect_err("no threads");
        assert!(format!("{err:#}").contains("learner.threads"), "{err:#}");
    }

    #[test]
    fn the_ppo_default_listens_for_remote_actors() {
        let c = resolve_train_config(&TrainOptions {
            listen: Some("tcp/192.0.2.1:7447".to_string()),
            ..Default::default()
        })
        .expect("PPO's segments cross hosts");
        assert_eq!(c.learner.algorithm, AlgorithmKind::Ppo);
        assert_eq!(c.remote.actors, DEFAULT_REMOTE_ACTORS);
    }

    #[test]
    fn the_expected_duration_reads_in_human_units_and_warns_past_a_day() {
        let mut c = RunConfig::default();
        let line = expected_duration(&c).expect("the limiter is on by default");
        assert!(line.contains("about 55 min"), "{line}");
        assert!(!line.contains("more than a day"), "{line}");
        // The paper's AL-SAC budget: 10,000 episodes at 2.5 updates/s.
        c.nets.encoder = EncoderKind::AttnLstm;
        c.run.episodes = 10_000;
        let line = expected_duration(&c).expect("limiter on");
        assert!(line.contains("about 4 d 15 h"), "{line}");
        assert!(
            line.contains("more than a day") && line.contains("--episodes"),
            "{line}"
        );
        c.replay.samples_per_insert = 0.0;
        assert!(
            expected_duration(&c).is_none(),
            "no estimate with the limiter off"
        );
    }
}
