//! `alsac train` and `alsac resume`: the run directory, the checks made before any child
//! starts, the children (replay server, learner, N actors) and their supervision, progress,
//! episode metrics, plots, and a clean stop.

use std::collections::VecDeque;
use std::fs;
use std::io::{BufRead, IsTerminal, Write};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use alsac_actor::sim::model::RobotModel;
use alsac_common::config::{AlgorithmKind, EncoderKind, RewardVariant, RunConfig, Task};
use alsac_common::transport::topology::Topology;
use alsac_common::transport::Transport;
use alsac_common::wire::{EpisodeSummary, ReplayStats};
use alsac_common::RunId;
use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::tools::resolve_asset;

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
    /// `--episodes`.
    pub episodes: Option<u64>,
    /// `--seed`.
    pub seed: Option<u64>,
    /// `--reward`.
    pub reward: Option<RewardVariant>,
    /// `--run-dir`.
    pub run_dir: Option<PathBuf>,
}

/// The config of a new run: the file (or the embedded defaults) with the options applied.
pub fn resolve_config(opts: &TrainOptions) -> Result<RunConfig> {
    let (mut config, origin) = match &opts.config {
        Some(path) => (RunConfig::from_toml_file(path)?, path.clone()),
        None => (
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
    if let Some(n) = opts.episodes {
        config.run.episodes = n;
    }
    if let Some(s) = opts.seed {
        config.run.seed = s;
    }
    if let Some(r) = opts.reward {
        config.env.reward = r;
    }
    config
        .validate(&origin)
        .with_context(|| "after applying the command-line options".to_string())?;
    Ok(config)
}

fn algo_name(config: &RunConfig) -> &'static str {
    match (config.learner.algorithm, config.nets.encoder) {
        (AlgorithmKind::Td3, _) => "td3",
        (AlgorithmKind::Sac, EncoderKind::Mlp) => "sac",
        (AlgorithmKind::Sac, EncoderKind::Lstm) => "lstm-sac",
        (AlgorithmKind::Sac, EncoderKind::AttnLstm) => "al-sac",
    }
}

/// The folders of a run directory.
#[derive(Debug, Clone)]
pub struct RunDir {
    /// The run directory.
    pub root: PathBuf,
}

impl RunDir {
    /// `config.toml`, the resolved config.
    pub fn config(&self) -> PathBuf {
        self.root.join("config.toml")
    }
    /// `checkpoints/`.
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoints")
    }
    /// `replay/`.
    pub fn replay(&self) -> PathBuf {
        self.root.join("replay")
    }
    /// `metrics/`.
    pub fn metrics(&self) -> PathBuf {
        self.root.join("metrics")
    }
    /// `plots/`.
    pub fn plots(&self) -> PathBuf {
        self.root.join("plots")
    }
    /// `logs/`.
    pub fn logs(&self) -> PathBuf {
        self.root.join("logs")
    }
    fn run_id_file(&self) -> PathBuf {
        self.root.join("run_id")
    }
    fn lock_file(&self) -> PathBuf {
        self.root.join("lock")
    }
}

/// Holds the run directory's lock while the run is live.
pub struct RunLock {
    _file: fs::File,
}

/// Takes the lock of `dir`, or says which process holds it.
pub fn lock(dir: &RunDir) -> Result<RunLock> {
    let path = dir.lock_file();
    let mut file = fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(fs::TryLockError::WouldBlock) => {
            let holder = fs::read_to_string(&path).unwrap_or_default();
            bail!(
                "{} is in use by another live alsac run (pid {}); stop it first or use another --run-dir",
                dir.root.display(),
                holder.trim()
            );
        }
        Err(fs::TryLockError::Error(e)) => {
            return Err(e).with_context(|| format!("locking {}", path.display()))
        }
    }
    file.set_len(0).ok();
    writeln!(file, "{}", std::process::id()).ok();
    Ok(RunLock { _file: file })
}

fn new_run_id(stem: &str) -> Result<RunId> {
    let clean: String = stem
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '-'
            }
        })
        .collect();
    let clean = clean.trim_matches('-');
    let mut stem: String = clean.chars().take(28).collect();
    if stem.is_empty() {
        stem = "run".into();
    }
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    let tag = (nanos ^ (u64::from(std::process::id()) << 32)) & 0xff_ffff;
    Ok(RunId::new(&format!("{stem}-{tag:06x}"))?)
}

/// Actor processes per core at most: rate-limited actors mostly wait, free-running ones each
/// take a core; beyond this a machine only thrashes.
pub const MAX_ACTORS_PER_CORE: u32 = 16;
/// Memory one actor process needs, bytes (its env, policy and queues; about 40 MB measured).
pub const ACTOR_BYTES: u64 = 64 << 20;

/// `MemAvailable` of /proc/meminfo, bytes (None where it cannot be read).
fn available_memory() -> Option<u64> {
    let text = fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Refuses sizes this machine cannot serve, naming the field and the limit: the actor count
/// against the cores and the memory, the replay table against the memory.
pub fn check_resources(config: &RunConfig) -> Result<()> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as u32;
    let limit = MAX_ACTORS_PER_CORE * cores;
    if config.run.actors > limit {
        bail!(
            "run.actors = {}: at most {limit} on this machine ({MAX_ACTORS_PER_CORE} per core, {cores} cores)",
            config.run.actors
        );
    }
    let per_item = alsac_replay::table::Table::BYTES_PER_ITEM as u64
        + match config.replay.sampler {
            alsac_common::config::SamplerKind::Uniform => 0,
            // The sum and min trees, each 2 x capacity f64.
            alsac_common::config::SamplerKind::Prioritized => 32,
        };
    let replay = config.replay.capacity.saturating_mul(per_item);
    let actors = u64::from(config.run.actors).saturating_mul(ACTOR_BYTES);
    if let Some(free) = available_memory() {
        if replay > free {
            bail!(
                "replay.capacity = {}: the table needs {replay} bytes ({per_item} per transition), this machine has {free} available",
                config.replay.capacity
            );
        }
        if replay.saturating_add(actors) > free {
            bail!(
                "run.actors = {}: {actors} bytes of actors ({ACTOR_BYTES} each) beside the replay's {replay} exceed the {free} bytes available",
                config.run.actors
            );
        }
    }
    Ok(())
}

/// The checks made before any child starts: the URDF resolves
/// and parses, and the newest checkpoint (if any) fits the configured networks. A run whose
/// checkpoints are all damaged is refused unless `from_scratch` (its progress would be
/// silently replaced). Returns the resolved URDF path.
pub fn preflight(config: &RunConfig, dir: &RunDir, from_scratch: bool) -> Result<PathBuf> {
    let urdf = resolve_asset(&config.env.urdf).context("env.urdf")?;
    RobotModel::from_file(&urdf).with_context(|| format!("env.urdf = {}", urdf.display()))?;
    let (_, resumed, warnings) = alsac_learner::process::prepare(config, &dir.checkpoints())
        .map_err(|e| anyhow::anyhow!("{e}"))
        .context("the run's checkpoints do not fit its config")?;
    if resumed.is_none() && !warnings.is_empty() && !from_scratch {
        bail!(
            "{}: no checkpoint can be resumed:\n  {}\nrestart the learner from scratch with `alsac resume {} --from-scratch`",
            dir.checkpoints().display(),
            warnings.join("\n  "),
            dir.root.display()
        );
    }
    for w in warnings {
        eprintln!("alsac: warning: {w}");
    }
    Ok(urdf)
}

/// Starts a new run: creates its directory and runs it to the end (or to Ctrl-C).
pub fn train(opts: &TrainOptions) -> Result<RunOutcome> {
    let mut config = resolve_config(opts)?;
    check_resources(&config)?;
    let root = match &opts.run_dir {
        Some(d) => d.clone(),
        None => {
            let name = if config.run.name.is_empty() {
                let stamp = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map(|d| d.as_secs())
                    .unwrap_or(0);
                format!("{}-{:?}-{stamp}", algo_name(&config), config.env.task).to_lowercase()
            } else {
                config.run.name.clone()
            };
            config.run.root_dir.join(name)
        }
    };
    let dir = RunDir { root };
    if dir.config().exists() {
        bail!(
            "{} already holds a run; continue it with `alsac resume {}` or choose another --run-dir",
            dir.root.display(),
            dir.root.display()
        );
    }
    fs::create_dir_all(&dir.root).with_context(|| format!("creating {}", dir.root.display()))?;
    let guard = lock(&dir)?;
    // Check before writing anything a resume would trust.
    let urdf = preflight(&config, &dir, false)?;
    let stem = dir
        .root
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let run_id = new_run_id(&stem)?;
    if config.run.name.is_empty() {
        config.run.name = stem;
    }
    // The run's config names every reward constant it trains with, not only the preset.
    config.env.resolve_reward();
    for d in [
        dir.checkpoints(),
        dir.replay(),
        dir.metrics(),
        dir.plots(),
        dir.logs(),
    ] {
        fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
    }
    fs::write(dir.run_id_file(), format!("{}\n", run_id.as_str()))
        .with_context(|| format!("writing {}", dir.run_id_file().display()))?;
    let text = config.to_toml_string()?;
    let tmp = dir.config().with_extension("toml.tmp");
    fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    fs::rename(&tmp, dir.config())
        .with_context(|| format!("writing {}", dir.config().display()))?;
    supervise(&dir, &config, &run_id, &urdf, guard)
}

/// Continues the run in `root` from its checkpoints and replay snapshot.
pub fn resume(root: &Path, from_scratch: bool) -> Result<RunOutcome> {
    let dir = RunDir {
        root: root.to_path_buf(),
    };
    if !dir.config().is_file() {
        bail!(
            "{} is not a run directory (no config.toml); start one with `alsac train --run-dir {}`",
            root.display(),
            root.display()
        );
    }
    let guard = lock(&dir)?;
    let config = RunConfig::from_toml_file(&dir.config())?;
    check_resources(&config)?;
    let urdf = preflight(&config, &dir, from_scratch)?;
    let id = fs::read_to_string(dir.run_id_file())
        .with_context(|| format!("reading {}", dir.run_id_file().display()))?;
    let run_id =
        RunId::new(id.trim()).with_context(|| format!("{}", dir.run_id_file().display()))?;
    for d in [
        dir.checkpoints(),
        dir.replay(),
        dir.metrics(),
        dir.plots(),
        dir.logs(),
    ] {
        fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
    }
    supervise(&dir, &config, &run_id, &urdf, guard)
}

/// How a run ended.
#[derive(Debug, Clone, Serialize)]
pub struct RunOutcome {
    /// The run directory.
    pub run_dir: PathBuf,
    /// Episodes finished in total (earlier sessions included).
    pub episodes: u64,
    /// Env steps in total (sum of episode lengths).
    pub env_steps: u64,
    /// True when stopped by a signal before the episode budget.
    pub interrupted: bool,
    /// Restarts of children, by name.
    pub restarts: Vec<(String, u32)>,
    /// The replay server's final report line.
    pub replay: Option<serde_json::Value>,
    /// The learner's final report line.
    pub learner: Option<serde_json::Value>,
    /// The actors' final report lines.
    pub actors: Vec<Option<serde_json::Value>>,
}

const MAX_RESTARTS: u32 = 5;
/// The niceness actors run at (see [`spawn_child`]).
pub const ACTOR_NICE: i32 = 19;

struct Supervised {
    name: String,
    /// argv[0] as `ps` shows it (`alsac-replay`, ...).
    arg0: String,
    command: Vec<std::ffi::OsString>,
    threads: u32,
    log: PathBuf,
    child: Option<Child>,
    restarts: u32,
    restart_at: Option<Instant>,
}

impl Supervised {
    fn spawn(&mut self) -> Result<()> {
        self.child = Some(spawn_child(
            &self.name,
            &self.arg0,
            &self.command,
            self.threads,
            &self.log,
            true,
        )?);
        Ok(())
    }

    fn signal(&self, sig: i32) {
        if let Some(c) = &self.child {
            // SAFETY: kill(2) on our own child's pid.
            unsafe {
                libc::kill(c.id() as i32, sig);
            }
        }
    }

    fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(|c| c.id())
    }
}

/// Starts `command` (argv[0] shown as `arg0`) with its output appended to `log`, compute
/// threads limited to `threads`, and SIGTERM delivered to it when the launcher dies. With
/// `pin` (a run with a learner), the learner and the rest get separate cores.
pub(crate) fn spawn_child(
    name: &str,
    arg0: &str,
    command: &[std::ffi::OsString],
    threads: u32,
    log: &Path,
    pin: bool,
) -> Result<Child> {
    // Actors yield the CPU to the learner: on 2 cores, N actors at the default priority would
    // take a learner's core share down to 2/(N+1). At nice 19 the scheduler weighs them 15/1024
    // of the learner, so the learner keeps its core and the actors share what is left (nice 10
    // left the learner 80% of a core: 79% efficiency in `alsac bench system`).
    let nice = if arg0 == "alsac-actor" { ACTOR_NICE } else { 0 };
    // And the learner gets cores of its own: with C cores and T learner threads, the learner
    // runs on cores 0..T and everything else on T..C (when C > T). Without this, 25 times a
    // second an actor took the learner's core for a time slice (72% of a core, 73% efficiency).
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let learner_cores = (threads as usize).min(cores.saturating_sub(1));
    let cpus: Option<std::ops::Range<usize>> = match arg0 {
        _ if learner_cores == 0 || !pin => None,
        "alsac-learner" => Some(0..learner_cores),
        "alsac-actor" | "alsac-replay" => Some(learner_cores..cores),
        _ => None,
    };
    let out = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    let err = out.try_clone().context("cloning a log handle")?;
    let mut cmd = Command::new(&command[0]);
    cmd.arg0(arg0)
        .args(&command[1..])
        .env("RAYON_NUM_THREADS", threads.to_string())
        .env("OMP_NUM_THREADS", threads.to_string())
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err);
    // SAFETY: prctl is async-signal-safe; the closure allocates nothing. The child gets
    // SIGTERM when the launcher dies, so none outlives it holding shared memory.
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if nice != 0 && libc::setpriority(libc::PRIO_PROCESS, 0, nice) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if let Some(range) = cpus.clone() {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                for cpu in range {
                    libc::CPU_SET(cpu, &mut set);
                }
                // Best effort: a container may forbid it; the run still works without.
                libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
            }
            Ok(())
        });
    }
    cmd.spawn()
        .with_context(|| format!("starting {name} ({:?})", command[0]))
}

/// The last line of `path` that parses as a JSON object (a child's final report).
pub(crate) fn last_json_line(path: &Path) -> Option<serde_json::Value> {
    let f = fs::File::open(path).ok()?;
    let mut last = None;
    for line in std::io::BufReader::new(f).lines().map_while(Result::ok) {
        if line.starts_with('{') {
            if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) {
                last = Some(v);
            }
        }
    }
    last
}

/// The episode metrics file: one row per finished episode, appended across sessions.
const EPISODES_HEADER: &str = "episode,actor,env,actor_episode,return,success_rate,safety_rate,collision_steps,length_steps,final_distance_m,policy_version,env_steps_total,wall_secs";

/// Appends one `episodes.csv` row (columns of [`EPISODES_HEADER`]).
fn episode_row(
    rows: &mut String,
    episode: u64,
    h: &alsac_common::wire::Header,
    s: &EpisodeSummary,
    env_steps: u64,
    wall_secs: f64,
) {
    use std::fmt::Write as _;
    let _ = writeln!(
        rows,
        "{},{},{},{},{:.4},{:.4},{:.4},{},{},{:.4},{},{},{:.3}",
        episode,
        s.actor.0,
        s.env.0,
        s.episode.0,
        s.episode_return,
        s.success_rate,
        s.safety_rate,
        s.collision_steps,
        s.length_steps,
        s.final_distance_m,
        h.policy_version.0,
        env_steps,
        wall_secs
    );
}

struct EpisodeRow {
    ret: f64,
    success: f64,
    safety: f64,
    /// Env steps of the run so far (0 in files written before the column counted across
    /// sessions).
    env_steps_total: u64,
    wall_secs: f64,
}

fn read_episode_rows(path: &Path) -> Vec<EpisodeRow> {
    let Ok(f) = fs::File::open(path) else {
        return Vec::new();
    };
    std::io::BufReader::new(f)
        .lines()
        .map_while(Result::ok)
        .skip(1)
        .filter_map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            Some(EpisodeRow {
                ret: c.get(4)?.parse().ok()?,
                success: c.get(5)?.parse().ok()?,
                safety: c.get(6)?.parse().ok()?,
                env_steps_total: c.get(11).and_then(|v| v.parse().ok()).unwrap_or(0),
                wall_secs: c.get(12).and_then(|v| v.parse().ok()).unwrap_or(0.0),
            })
        })
        .collect()
}

/// Writes the learning curves of `metrics/episodes.csv` to `plots/`.
pub fn write_plots(dir: &RunDir) -> Result<()> {
    let rows = read_episode_rows(&dir.metrics().join("episodes.csv"));
    let x: Vec<f64> = (1..=rows.len()).map(|i| i as f64).collect();
    let curves = [
        ("success_rate.png", "SUCCESS RATE", Some((0.0, 100.0))),
        ("safety_rate.png", "SAFETY RATE", Some((0.0, 100.0))),
        ("return.png", "RETURN", None),
    ];
    for (i, (file, title, range)) in curves.into_iter().enumerate() {
        let v: Vec<f64> = rows
            .iter()
            .map(|r| match i {
                0 => 100.0 * r.success,
                1 => 100.0 * r.safety,
                _ => r.ret,
            })
            .collect();
        let avg = crate::plot::moving_average(&v, 20);
        let raw: Vec<(f64, f64)> = x.iter().copied().zip(v).collect();
        let smooth: Vec<(f64, f64)> = x.iter().copied().zip(avg).collect();
        let yname = if range.is_some() { "%" } else { "" };
        crate::plot::line_chart(
            &dir.plots().join(file),
            title,
            "EPISODE",
            yname,
            &[("EPISODE", &raw), ("MEAN OF 20", &smooth)],
            range,
        )?;
    }
    Ok(())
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

/// "SAC (mlp) for 2000 episodes (200000 env steps, 200000 updates): about 0.9 h ..." when
/// the rate limiter sets the pace (it does by default); `None` with the limiter off.
pub fn expected_duration(config: &RunConfig) -> Option<String> {
    let spi = config.replay.samples_per_insert;
    if spi <= 0.0 {
        return None;
    }
    let steps = config.run.episodes * u64::from(config.env.episode_steps);
    let updates = steps as f64 * spi / f64::from(config.learner.batch_size.max(1));
    let rate = updates_per_sec_here(config.nets.encoder);
    let hours = updates / rate / 3600.0;
    Some(format!(
        "{} ({:?} encoder) for {} episodes ({steps} env steps, {updates:.0} updates): about \
         {hours:.1} h at {rate} updates/s, this encoder's rate on 2 cores of the machine it was \
         measured on",
        algo_name(config).to_uppercase(),
        config.nets.encoder,
        config.run.episodes,
    ))
}

/// `pids`: one `name pid` line per child (0 while it waits for a restart), for tools and tests.
fn write_pids(dir: &RunDir, children: &[Supervised]) {
    let text: String = children
        .iter()
        .map(|c| format!("{} {}\n", c.name, c.pid().unwrap_or(0)))
        .collect();
    let tmp = dir.root.join("pids.tmp");
    if fs::write(&tmp, text).is_ok() {
        let _ = fs::rename(&tmp, dir.root.join("pids"));
    }
}

fn bar(done: u64, total: u64, width: usize) -> String {
    let filled = ((done as f64 / total.max(1) as f64).min(1.0) * width as f64) as usize;
    format!("[{}{}]", "#".repeat(filled), ".".repeat(width - filled))
}

fn install_stop_flag() -> Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    for s in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(s, flag.clone()).context("installing signal handlers")?;
    }
    Ok(flag)
}

/// Starts the children, supervises them until the episode budget is reached or a signal
/// arrives, then stops them cleanly.
fn supervise(
    dir: &RunDir,
    config: &RunConfig,
    run_id: &RunId,
    urdf: &Path,
    _lock: RunLock,
) -> Result<RunOutcome> {
    let stop = install_stop_flag()?;
    let log_path = dir.logs().join("launcher.log");
    let mut log = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let mut event = |text: &str| {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0);
        let _ = writeln!(log, "{now:.3} {text}");
    };
    event(&format!(
        "start run {} in {}",
        run_id.as_str(),
        dir.root.display()
    ));
    if let Some(line) = expected_duration(config) {
        eprintln!("alsac: {line}");
        event(&line);
    }

    // Stale shared memory of a crashed earlier session of this run.
    let transport = Transport::connect(
        run_id,
        Topology::new(config),
        Duration::from_secs(config.transport.send_timeout_secs),
        "launcher",
    )?;
    let cleaned = transport.cleanup_dead_nodes();
    if cleaned.cleaned > 0 {
        eprintln!(
            "alsac: cleaned {} dead nodes left by an earlier session",
            cleaned.cleaned
        );
        event(&format!("cleaned {} dead nodes", cleaned.cleaned));
    }
    let mut episodes_in = transport.episodes_subscriber()?;
    let mut replay_stats_in = transport.replay_stats_subscriber()?;
    let mut learner_stats_in = transport.learner_stats_subscriber()?;

    let config_path = dir.config();
    let os = |s: &str| std::ffi::OsString::from(s);
    // The children are this binary's hidden subcommands: never a stale build of another package.
    let exe = std::env::current_exe().context("locating the alsac binary")?;
    let common = |role: &str| -> Vec<std::ffi::OsString> {
        vec![
            exe.as_os_str().to_owned(),
            os(role),
            os("--run"),
            os(run_id.as_str()),
            os("--config"),
            config_path.as_os_str().to_owned(),
        ]
    };
    let mut children = Vec::new();
    let mut replay_cmd = common("child-replay");
    replay_cmd.extend([os("--snapshot-dir"), dir.replay().into_os_string()]);
    children.push(Supervised {
        name: "replay".into(),
        arg0: "alsac-replay".into(),
        command: replay_cmd,
        threads: 1,
        log: dir.logs().join("replay.log"),
        child: None,
        restarts: 0,
        restart_at: None,
    });
    let mut learner_cmd = common("child-learner");
    learner_cmd.extend([
        os("--checkpoint-dir"),
        dir.checkpoints().into_os_string(),
        os("--metrics"),
        dir.metrics().join("learner.csv").into_os_string(),
    ]);
    children.push(Supervised {
        name: "learner".into(),
        arg0: "alsac-learner".into(),
        command: learner_cmd,
        threads: config.learner.threads.max(1),
        log: dir.logs().join("learner.log"),
        child: None,
        restarts: 0,
        restart_at: None,
    });
    for a in 0..config.run.actors {
        let mut cmd = common("child-actor");
        cmd.extend([
            os("--actor"),
            os(&a.to_string()),
            os("--urdf"),
            urdf.as_os_str().to_owned(),
        ]);
        children.push(Supervised {
            name: format!("actor-{a}"),
            arg0: "alsac-actor".into(),
            command: cmd,
            threads: 1,
            log: dir.logs().join(format!("actor-{a}.log")),
            child: None,
            restarts: 0,
            restart_at: None,
        });
    }
    for c in &mut children {
        c.spawn()?;
        event(&format!("started {} (pid {:?})", c.name, c.pid()));
    }
    write_pids(dir, &children);

    // Episode metrics, continued across sessions.
    let episodes_path = dir.metrics().join("episodes.csv");
    let previous = read_episode_rows(&episodes_path);
    let mut episodes_done = previous.len() as u64;
    let mut recent: VecDeque<(f64, f64, f64)> = previous
        .iter()
        .rev()
        .take(20)
        .rev()
        .map(|r| (r.success, r.safety, r.ret))
        .collect();
    // Env steps and wall time continue the earlier sessions' counts, so that a resumed run's
    // rows read as one run.
    let mut env_steps: u64 = previous.last().map_or(0, |r| r.env_steps_total);
    let wall_before = previous.last().map_or(0.0, |r| r.wall_secs);
    let fresh = !episodes_path.exists();
    let mut episodes_csv = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&episodes_path)
        .with_context(|| format!("opening {}", episodes_path.display()))?;
    if fresh {
        writeln!(episodes_csv, "{EPISODES_HEADER}")?;
    }

    let started = Instant::now();
    let session_start_episodes = episodes_done;
    let tty = std::io::stderr().is_terminal();
    let (mut last_progress, mut last_plot) = (Instant::now(), Instant::now());
    let mut replay_stats = ReplayStats::default();
    let mut learner_updates = 0u64;
    let mut updates_per_sec = 0.0f32;
    let mut policy_lag = 0u64;
    let mut failure: Option<String> = None;
    let target = config.run.episodes;

    while episodes_done < target && !stop.load(Ordering::Relaxed) && failure.is_none() {
        std::thread::sleep(Duration::from_millis(50));
        // Children.
        let mut respawned = false;
        for c in &mut children {
            if let Some(at) = c.restart_at {
                if Instant::now() >= at {
                    c.restart_at = None;
                    c.spawn()?;
                    event(&format!(
                        "restarted {} (pid {:?}, restart {})",
                        c.name,
                        c.pid(),
                        c.restarts
                    ));
                    respawned = true;
                }
                continue;
            }
            let status = match c.child.as_mut().map(|ch| ch.try_wait()) {
                Some(Ok(Some(s))) => s,
                Some(Ok(None)) | None => continue,
                Some(Err(e)) => {
                    failure = Some(format!("{}: {e}", c.name));
                    break;
                }
            };
            c.child = None;
            let msg = format!("{} exited ({status}); see {}", c.name, c.log.display());
            event(&msg);
            if c.restarts >= MAX_RESTARTS {
                failure = Some(format!("{msg}; restart budget of {MAX_RESTARTS} spent"));
                break;
            }
            let backoff = Duration::from_millis(500 * (1 << c.restarts.min(5)));
            c.restarts += 1;
            c.restart_at = Some(Instant::now() + backoff);
            eprintln!(
                "\nalsac: {msg}; restarting in {:.1} s",
                backoff.as_secs_f64()
            );
        }
        if respawned {
            write_pids(dir, &children);
        }
        // Metrics.
        let now_secs = started.elapsed().as_secs_f64();
        let mut rows = String::new();
        episodes_in.drain(usize::MAX, |h, s: &EpisodeSummary| {
            episodes_done += 1;
            env_steps += u64::from(s.length_steps);
            policy_lag = learner_updates.saturating_sub(h.policy_version.0);
            recent.push_back((
                f64::from(s.success_rate),
                f64::from(s.safety_rate),
                s.episode_return,
            ));
            if recent.len() > 20 {
                recent.pop_front();
            }
            episode_row(
                &mut rows,
                episodes_done,
                h,
                s,
                env_steps,
                wall_before + now_secs,
            );
        })?;
        if !rows.is_empty() {
            episodes_csv.write_all(rows.as_bytes())?;
        }
        if let Some((_, s)) = replay_stats_in.latest()? {
            replay_stats = s;
        }
        if let Some((_, s)) = learner_stats_in.latest()? {
            learner_updates = s.updates;
            updates_per_sec = s.updates_per_sec;
        }
        let period = if tty {
            Duration::from_millis(500)
        } else {
            Duration::from_secs(10)
        };
        if last_progress.elapsed() >= period {
            last_progress = Instant::now();
            let n = recent.len().max(1) as f64;
            let success = 100.0 * recent.iter().map(|r| r.0).sum::<f64>() / n;
            let safety = 100.0 * recent.iter().map(|r| r.1).sum::<f64>() / n;
            let rate = (episodes_done - session_start_episodes) as f64 / now_secs.max(1e-3);
            let eta = if rate > 0.0 {
                format!(
                    "{:.0} s",
                    (target - episodes_done.min(target)) as f64 / rate
                )
            } else {
                "-".into()
            };
            let line = format!(
                "{} {}/{} episodes | {} env steps | success {success:.1}% safety {safety:.1}% (last 20) | {updates_per_sec:.1} updates/s | {:.0} samples/s | lag {policy_lag} | ETA {eta}",
                bar(episodes_done, target, 20),
                episodes_done,
                target,
                replay_stats.inserted_total,
                replay_stats.samples_per_sec,
            );
            if tty {
                eprint!("\r{line}\x1b[K");
            } else {
                eprintln!("{line}");
            }
        }
        if last_plot.elapsed() >= Duration::from_secs(30) {
            last_plot = Instant::now();
            if let Err(e) = write_plots(dir) {
                event(&format!("plots: {e:#}"));
            }
        }
    }
    if tty {
        eprintln!();
    }
    let interrupted = episodes_done < target;
    event(&format!(
        "stopping after {episodes_done} episodes ({})",
        failure.as_deref().unwrap_or(if interrupted {
            "signal"
        } else {
            "episode budget reached"
        })
    ));

    // Clean stop: actors first (their last batches reach the replay server), then the
    // learner (final checkpoint) and the replay server (final snapshot).
    let stop_group = |group: &mut [Supervised], grace: Duration| {
        for c in group.iter() {
            c.signal(libc::SIGTERM);
        }
        let deadline = Instant::now() + grace;
        for c in group.iter_mut() {
            if let Some(child) = c.child.as_mut() {
                loop {
                    match child.try_wait() {
                        Ok(Some(_)) | Err(_) => break,
                        Ok(None) if Instant::now() >= deadline => {
                            let _ = child.kill();
                            let _ = child.wait();
                            break;
                        }
                        Ok(None) => std::thread::sleep(Duration::from_millis(20)),
                    }
                }
            }
        }
    };
    let (services, actors) = children.split_at_mut(2);
    stop_group(actors, Duration::from_secs(20));
    // Episodes the actors finished while stopping.
    let mut rows = String::new();
    episodes_in.drain(usize::MAX, |h, s: &EpisodeSummary| {
        episodes_done += 1;
        env_steps += u64::from(s.length_steps);
        let now_secs = started.elapsed().as_secs_f64();
        episode_row(
            &mut rows,
            episodes_done,
            h,
            s,
            env_steps,
            wall_before + now_secs,
        );
    })?;
    episodes_csv.write_all(rows.as_bytes())?;
    episodes_csv.flush()?;
    stop_group(services, Duration::from_secs(60));
    write_plots(dir)?;

    let outcome = RunOutcome {
        run_dir: dir.root.clone(),
        episodes: episodes_done,
        env_steps,
        interrupted,
        restarts: children
            .iter()
            .map(|c| (c.name.clone(), c.restarts))
            .collect(),
        replay: last_json_line(&children[0].log),
        learner: last_json_line(&children[1].log),
        actors: children[2..]
            .iter()
            .map(|c| last_json_line(&c.log))
            .collect(),
    };
    fs::write(
        dir.root.join("summary.json"),
        serde_json::to_string_pretty(&outcome)?,
    )
    .ok();
    event("stopped");
    if let Some(f) = failure {
        bail!(
            "{f}; the run can be continued with `alsac resume {}`",
            dir.root.display()
        );
    }
    Ok(outcome)
}
